"""The simulated plant backend: the embedded model a newcomer runs without hardware.

It implements the interface every backend has (:class:`~dmdl.automaton.backend.Backend`):
``start`` returns the first measured sample, ``step(u)`` applies ``u`` for one sample period and
returns the next sample, ``safe_stop`` and ``stop`` give the plant its safe behaviour (u = 0).
Between samples the model is integrated with error control
(:class:`~dmdl.plants.integrate.SampleIntegrator`); the steps of the last interval are kept so
that the executor can locate a guard's crossing in continuous time (``dense``, ``rewind``: its
:class:`~dmdl.automaton.backend.Capabilities` say ``can_locate``).

When the compiled core is built and the plant has a C model, a whole sample (saturation,
integration, the finiteness and divergence checks) is one call into
:class:`~dmdl.plants.integrate.NativeIntegrator`; ``DMDL_NATIVE=0`` in the environment forces
the pure-Python path.  Both give the same states to rounding and the same faults.
"""

from __future__ import annotations

# Backend is the interface (dmdl.automaton.backend), re-exported where it used to live
__all__ = ["Backend", "SimBackend", "quantize_angles", "sample_fault", "too_stiff"]

from collections import deque
from collections.abc import Callable
from dataclasses import replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.automaton.backend import Backend, Capabilities, CapabilityError
from dmdl.errors import PlantFault
from dmdl.plants.base import Plant
from dmdl.plants.integrate import (
    MAX_STEPS_PER_SAMPLE,
    STATUS_DIVERGED,
    STATUS_ERROR_NOT_FINITE,
    STATUS_STATE_NOT_FINITE,
    STATUS_STEP_BUDGET,
    STATUS_STEP_UNDERFLOW,
    NativeIntegrator,
    SampleIntegrator,
    StepBudgetExceeded,
    _error_not_finite,
    _step_underflow,
    native_available,
    native_wanted,
)


def _not_finite(t1: float) -> PlantFault:
    return PlantFault(f"the simulated state is not finite at t = {t1:.4f} s")


def _diverged(divergence: float, t1: float) -> PlantFault:
    return PlantFault(f"the simulated state diverged (|x| > {divergence:g}) at t = {t1:.4f} s")


def too_stiff(plant: Plant, x: NDArray, u: NDArray, t0: float, dt: float, max_steps: int) -> PlantFault:
    """The step-budget fault of the sample that starts at ``t0`` in state ``x`` under ``u``, with
    the stiffness that caused it: the fastest mode of the linearisation at ``x``."""
    name = plant.name or type(plant).__name__
    try:
        A, _ = plant.linearize(x, u)
        fastest = float(np.max(np.abs(np.linalg.eigvals(A))))
    except Exception:  # noqa: BLE001 - the message is the fault; a failed estimate must not mask it
        fastest = float("nan")
    params = ", ".join(f"{k} = {v:g}" for k, v in getattr(plant, "params", {}).items())
    stiff = (f"its fastest mode at that state is |lambda| = {fastest:.3g} 1/s against a sample period of "
             f"{dt * 1e3:g} ms" if np.isfinite(fastest) else "its modes could not be evaluated")
    return PlantFault(
        f"the simulated plant {name}{f'({params})' if params else ''} is too stiff to simulate: more than "
        f"{max_steps} integration steps in the sample starting at t = {t0:.4f} s ({stiff}); "
        "check the plant's parameters (a very large damping or stiffness?)"
    )


def sample_fault(status: int, *, plant: Plant, x: NDArray, u: NDArray, t0: float, t1: float, dt: float,
                 fault_t: float, divergence: float, max_steps: int) -> PlantFault:
    """The :class:`PlantFault` of a compiled sample's nonzero ``status`` (the sample from ``t0``
    to ``t1`` in state ``x`` under ``u``; ``fault_t`` the integrator's fault time), as a single
    run raises it; the batch engine's records use the same text."""
    if status == STATUS_STATE_NOT_FINITE:
        return _not_finite(t1)
    if status == STATUS_DIVERGED:
        return _diverged(divergence, t1)
    if status == STATUS_ERROR_NOT_FINITE:
        return _error_not_finite(fault_t)
    if status == STATUS_STEP_UNDERFLOW:
        return _step_underflow(fault_t)
    if status == STATUS_STEP_BUDGET:
        return too_stiff(plant, x, u, t0, dt, max_steps)
    return PlantFault(f"integration status {status}")


def quantize_angles(X: NDArray, angles: NDArray[np.bool_], bits: int) -> NDArray:
    """``X`` (``(n,)`` or ``(k, n)``) with the coordinates in the mask ``angles`` read through a
    resolver of ``2**bits`` steps per turn (rounded to the nearest step); a new array.  The one
    rule of ``--quantize`` for a single run (:class:`SimBackend`) and a batch
    (:class:`dmdl.automaton.batch.Sensor`)."""
    q = 2.0 * np.pi / (1 << bits)
    X = np.array(X, dtype=float)
    X[..., angles] = np.round(X[..., angles] / q) * q
    return X


class SimBackend(Backend):
    """Simulate ``plant`` at ``rate_hz``; inputs are saturated to ``u_max`` before integration.

    Parameters
    ----------
    divergence : a state with any ``|x_i|`` beyond this is a fault (the model has left
        any region where it means anything)
    noise : standard deviation of additive measurement noise on every state (0 = exact)
    seed : seed of the noise generator, or the generator itself (``dmdl run --sample K``
        passes the noise stream of sample K of ``dmdl verify``)
    quantize_bits : the angles are read through a resolver of this many bits per turn
        (rounded to the nearest step, after the noise); None: exact
    delay_samples : samples of input delay: the plant gets the input sent that many samples
        before (zero before that), as ``dmdl verify --delay`` simulates a slower loop
    max_steps : integration steps one sample may take (:data:`~dmdl.plants.integrate.MAX_STEPS_PER_SAMPLE`);
        a plant that needs more is too stiff for the sample rate, and the step faults saying so
    native : None (default) integrates with the compiled core when it is built and the plant
        has a C model, unless the environment sets ``DMDL_NATIVE=0``; False always uses the
        Python integrator; True requires the compiled one (ValueError if unavailable)
    """

    #: what the simulation can do: locate guards between samples, no link, no command delay
    CAPABILITIES = Capabilities(kind="simulated", can_locate=True, realtime=False, split_step=False,
                                input_delay_samples=0, link=False)
    #: the dense output of the last interval is kept (:meth:`dense`, :meth:`rewind`); a subclass
    #: that integrates otherwise sets it False, and its :attr:`capabilities` follow
    can_locate: bool = True
    #: which integrator runs the samples: "native" (compiled) or "python"
    integrator_kind: Literal["native", "python"]
    integrator: SampleIntegrator | NativeIntegrator
    _u_max: NDArray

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
        seed: int | np.random.Generator | None = None,
        native: bool | None = None,
        max_steps: int = MAX_STEPS_PER_SAMPLE,
        quantize_bits: int | None = None,
        delay_samples: int = 0,
    ) -> None:
        self.plant = plant
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self._sample: Callable[[float, float, NDArray, NDArray, NDArray], int] | None = None
        self.u_max = plant.u_max if u_max is None else np.broadcast_to(np.asarray(u_max, float), plant.u_max.shape)
        self.divergence = divergence
        required = bool(native)
        if native is None:
            native = native_wanted()
        fast = None
        if native:
            fast = NativeIntegrator.for_plant(plant, rtol=rtol, atol=atol, u_max=self._u_max, divergence=divergence,
                                              max_steps=max_steps)
            if fast is None and required:
                why = ("the compiled integrator dmdl.plants._native is not built" if not native_available()
                       else f"the plant {plant.name or type(plant).__name__} has no C model")
                raise ValueError(f"native=True: {why}")
        if fast is not None:
            self.integrator, self.integrator_kind = fast, "native"
            self._sample = fast.sample
        else:
            self.integrator = SampleIntegrator(plant.rhs(), rtol=rtol, atol=atol, max_steps=max_steps)
            self.integrator_kind = "python"
        self._n = plant.n_states
        self.noise = noise
        self._seed = seed
        self._rng: np.random.Generator | None = None
        self.quantize_bits = quantize_bits
        self._angles = plant.angle_mask
        self.delay_samples = int(delay_samples)
        self._fifo: deque[NDArray] = deque()
        self.t = 0.0
        self.x = np.zeros(plant.n_states)
        self._u_last = np.zeros(plant.n_inputs)
        self._u_sent: NDArray = np.zeros(plant.n_inputs)  # send_command's u, for await_sample
        self._zero_u = np.zeros(plant.n_inputs)
        self.stopped = False
        #: True between :meth:`safe_stop` and :meth:`resume`: every step applies u = 0
        self.safe_stopped = False

    @property
    def rng(self) -> np.random.Generator:
        """The sensor noise's generator (seeded with ``seed``), made on first use: a run without
        noise does not import numpy.random."""
        if self._rng is None:
            self._rng = np.random.default_rng(self._seed)  # (a Generator given is used as it is)
        return self._rng

    @property
    def capabilities(self) -> Capabilities:
        """:attr:`CAPABILITIES`, with ``can_locate`` as this backend's :attr:`can_locate`."""
        caps = self.CAPABILITIES
        return caps if caps.can_locate == self.can_locate else replace(caps, can_locate=bool(self.can_locate))

    # the bounds live in the compiled integrator too: keep it in step when they are reassigned
    @property
    def u_max(self) -> NDArray:
        """The input bound applied before integration, one per input."""
        return self._u_max

    @u_max.setter
    def u_max(self, value: NDArray) -> None:
        self._u_max = value
        if self._sample is not None:
            # the compiled path (see __init__): the integrator is the native one
            assert isinstance(self.integrator, NativeIntegrator)
            self.integrator.u_max = value

    @property
    def divergence(self) -> float:
        """A state with any ``|x_i|`` beyond this is a fault."""
        return self._divergence

    @divergence.setter
    def divergence(self, value: float) -> None:
        self._divergence = value
        if self._sample is not None:
            self.integrator.divergence = value  # type: ignore[union-attr]

    def _measure(self) -> NDArray:
        x = self.x + self.rng.normal(0.0, self.noise, self.x.shape) if self.noise > 0 else self.x.copy()
        if self.quantize_bits is not None:
            x = quantize_angles(x, self._angles, self.quantize_bits)
        return x

    def start(self, x0: NDArray) -> tuple[float, NDArray]:
        """Start the plant at ``x0`` at time 0; the first measured sample."""
        self.t, self.x = 0.0, np.array(x0, dtype=float)
        self._fifo = deque(np.zeros(self.plant.n_inputs) for _ in range(self.delay_samples))
        self.stopped = False
        self.safe_stopped = False
        return self.t, self._measure()

    def send_command(self, u: ArrayLike) -> None:
        """The first half of :meth:`step`: remember ``u`` for :meth:`await_sample`."""
        self._u_sent = np.asarray(u, dtype=float)

    def await_sample(self) -> tuple[float, NDArray]:
        """The second half of :meth:`step`: integrate the sample period under the ``u`` sent."""
        return self.step(self._u_sent)

    def safe_stop(self) -> None:
        """The simulated plant's safe behaviour: u = 0 on every step until :meth:`resume`."""
        self.safe_stopped = True

    def resume(self) -> tuple[float, NDArray] | None:
        """Inputs act again from the next step; no new measurement (None)."""
        self.safe_stopped = False
        return None

    def link_stats(self) -> dict[str, Any] | None:
        """None: a simulation has no link."""
        return None

    def perturb(self, dx: ArrayLike) -> tuple[float, NDArray]:
        """Kick the plant's state by ``dx`` now (the REPL's demonstrations of a fault); returns
        the time and the new (exact, not measured) state."""
        self.x = self.x + np.asarray(dx, dtype=float)
        return self.t, self.x.copy()

    def step(self, u: NDArray) -> tuple[float, NDArray]:
        """Hold ``u`` (saturated to :attr:`u_max`) for one sample period; the next measured sample."""
        if self.safe_stopped:
            u = self._zero_u
        if self.delay_samples:
            # the input sent now acts `delay_samples` samples later
            self._fifo.append(np.array(u, dtype=float).reshape(self.plant.n_inputs))
            u = self._fifo.popleft()
        sample = self._sample
        if sample is not None:
            # the compiled path: clip, integrate, check, all in one call
            t1 = self.t + self.dt
            x1 = np.empty(self._n)
            try:
                status = sample(self.t, t1, self.x, u, x1)
            except TypeError:
                # not a contiguous float64 array of n_inputs values: convert as below
                u = np.asarray(u, dtype=float).reshape(self.plant.n_inputs)
                status = sample(self.t, t1, np.ascontiguousarray(self.x, dtype=float), u, x1)
            if status:
                fault = self._fault(status, t1)
                if isinstance(fault, StepBudgetExceeded):
                    fault = self._too_stiff(fault, np.asarray(self.integrator.last_u))  # type: ignore[union-attr]
                raise fault
            self.t, self.x = t1, x1
            return t1, self._measure()
        u = np.clip(np.asarray(u, dtype=float).reshape(self.plant.n_inputs), -self.u_max, self.u_max)
        t1 = self.t + self.dt
        try:
            x1 = self.integrator.advance(self.t, self.x, t1, u, keep=True)
        except StepBudgetExceeded as e:
            raise self._too_stiff(e, u) from None
        if not np.all(np.isfinite(x1)):
            raise _not_finite(t1)
        if np.max(np.abs(x1)) > self.divergence:
            raise _diverged(self.divergence, t1)
        self._u_last = u
        self.t, self.x = t1, x1
        return self.t, self._measure()

    def _too_stiff(self, e: StepBudgetExceeded, u: NDArray) -> PlantFault:
        return too_stiff(self.plant, self.x, u, self.t, self.dt, e.max_steps)

    def _fault(self, status: int, t1: float) -> PlantFault:
        if status == STATUS_STATE_NOT_FINITE:
            return _not_finite(t1)
        if status == STATUS_DIVERGED:
            return _diverged(self.divergence, t1)
        return self.integrator.fault(status)  # type: ignore[union-attr]

    def dense(self) -> Callable[[float], NDArray]:
        """The continuous state over the last sample interval."""
        if not self.can_locate:
            raise CapabilityError(f"{type(self).__name__} keeps no dense output (can_locate is False)")
        if self._sample is not None:
            return self.integrator.dense(self.integrator.last_u)  # type: ignore[union-attr]
        return self.integrator.dense(self._u_last)

    def rewind(self, t: float, x: NDArray) -> None:
        """Restart the plant at ``(t, x)`` (``--continuous``: a mode starting at a located time)."""
        if not self.can_locate:
            raise CapabilityError(f"{type(self).__name__} cannot rewind (can_locate is False)")
        self.t, self.x = float(t), np.array(x, dtype=float)

    def stop(self) -> None:
        """The end: the simulated plant's safe behaviour is u = 0; nothing is left running."""
        self.stopped = True
