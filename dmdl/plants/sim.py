"""The simulated plant backend: the embedded model a newcomer runs without hardware.

It has the interface every backend has (:class:`Backend`): ``start`` returns the first
measured sample, ``step(u)`` applies ``u`` for one sample period and returns the next sample,
``stop`` brings the plant to its safe behaviour.  Between samples the model is integrated
with error control (:class:`~dmdl.plants.integrate.SampleIntegrator`); the steps of the last
interval are kept so that the executor can locate a guard's crossing in continuous time.
"""

from __future__ import annotations

__all__ = ["Backend", "SimBackend"]

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.errors import PlantFault
from dmdl.plants.base import Plant
from dmdl.plants.integrate import SampleIntegrator


class Backend:
    """What the executor drives: a plant sampled at ``rate_hz`` with input held between samples."""

    plant: Plant
    rate_hz: float
    #: True when the backend can locate guard crossings between samples (simulation)
    can_locate: bool = False

    def start(self, x0: NDArray) -> tuple[float, NDArray]:  # pragma: no cover - interface
        raise NotImplementedError

    def step(self, u: NDArray) -> tuple[float, NDArray]:  # pragma: no cover - interface
        raise NotImplementedError

    def stop(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def link_stats(self) -> dict | None:
        return None


class SimBackend(Backend):
    """Simulate ``plant`` at ``rate_hz``; inputs are saturated to ``u_max`` before integration.

    Parameters
    ----------
    divergence : a state with any ``|x_i|`` beyond this is a fault (the model has left
        any region where it means anything)
    noise : standard deviation of additive measurement noise on every state (0 = exact)
    seed : seed of the noise generator
    """

    can_locate = True

    def __init__(
        self,
        plant: Plant,
        rate_hz: float,
        *,
        u_max: ArrayLike | None = None,
        rtol: float = 1e-9,
        atol: float = 1e-11,
        divergence: float = 1e6,
        noise: float = 0.0,
        seed: int | None = None,
    ) -> None:
        self.plant = plant
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.u_max = plant.u_max if u_max is None else np.broadcast_to(np.asarray(u_max, float), plant.u_max.shape)
        self.integrator = SampleIntegrator(plant.rhs(), rtol=rtol, atol=atol)
        self.divergence = divergence
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.t = 0.0
        self.x = np.zeros(plant.n_states)
        self._u_last = np.zeros(plant.n_inputs)
        self.stopped = False

    def _measure(self) -> NDArray:
        if self.noise > 0:
            return self.x + self.rng.normal(0.0, self.noise, self.x.shape)
        return self.x.copy()

    def start(self, x0: NDArray) -> tuple[float, NDArray]:
        self.t, self.x = 0.0, np.array(x0, dtype=float)
        self.stopped = False
        return self.t, self._measure()

    def step(self, u: NDArray) -> tuple[float, NDArray]:
        u = np.clip(np.asarray(u, dtype=float).reshape(self.plant.n_inputs), -self.u_max, self.u_max)
        t1 = self.t + self.dt
        x1 = self.integrator.advance(self.t, self.x, t1, u, keep=True)
        if not np.all(np.isfinite(x1)):
            raise PlantFault(f"the simulated state is not finite at t = {t1:.4f} s")
        if np.max(np.abs(x1)) > self.divergence:
            raise PlantFault(f"the simulated state diverged (|x| > {self.divergence:g}) at t = {t1:.4f} s")
        self._u_last = u
        self.t, self.x = t1, x1
        return self.t, self._measure()

    def dense(self) -> Callable[[float], NDArray]:
        """The continuous state over the last sample interval."""
        return self.integrator.dense(self._u_last)

    def rewind(self, t: float, x: NDArray) -> None:
        """Restart the plant at ``(t, x)`` (``--continuous``: a mode starting at a located time)."""
        self.t, self.x = float(t), np.array(x, dtype=float)

    def stop(self) -> None:
        # the simulated plant's safe behaviour is u = 0; nothing is left running
        self.stopped = True
