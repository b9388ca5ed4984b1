"""Link velocities from sampled link angles: a critically damped alpha-beta tracker, driven by
the model's acceleration when it is known.

The rig measures the link angles only (12-bit resolvers on the double-pendulum rig, Section
3.2; the vision system on the single one, Section 3.1); the motor's angle and velocity come
from the board.  A raw difference ``(theta_k - theta_{k-1}) / T`` of 12-bit counts at 50 Hz
has a noise of ``sqrt(2) (2 pi / 4096) / sqrt(12) * 50 = 0.031 rad/s`` and jumps by a whole
count step (0.077 rad/s) at random; the thesis replaces missing measurements by a
second-order estimator (Section 3.1) for the same reason.

The tracker is the steady-state Kalman filter of a constant-velocity model (the alpha-beta
filter), with an optional known acceleration ``acc`` (the plant's, from ``f(x, u)``)::

    predict:  a- = a + T v + T^2 acc / 2,   v- = v + T acc
    correct:  r = y - a-,  a = a- + alpha r,  v = v- + (beta / T) r

Its estimation error obeys ``e_{k+1} = M e_k`` with characteristic polynomial
``z^2 - (2 - alpha - beta) z + (1 - alpha)``; both roots are placed at ``p = exp(-omega T)``,
``omega = 2 pi bandwidth_hz`` (critical damping, no ringing), which gives

    alpha = 1 - p^2,   beta = (1 - p)^2.

Without ``acc`` the velocity estimate is a low-passed derivative: a ramp is tracked exactly
(type-2 loop), but a slow sinusoid comes out late by ``T (alpha / beta - 1/2)`` (55 ms at the
default 5 Hz and 50 samples/s, about ``2 / omega``) and slightly attenuated.  With the model's
acceleration the error is driven only by the model's error, so the lag applies to that error
alone: this is the observer "on the model" that the rig backend uses.  The steady-state
velocity noise for white measurement noise of variance ``s^2`` is
``s_v^2 = s^2 / T^2 * 2 beta^2 / (alpha (4 - 2 alpha - beta))`` (Kalata 1984): at 5 Hz and
50 samples/s six times less than a raw difference.  The rig's structural modes at 6-8 Hz
(Section 3.2) argue against a wider band.

Each update uses the actual time step (the device's clock), so a dropped sample is bridged by
a longer prediction with gains recomputed for that step.
"""

from __future__ import annotations

__all__ = ["AlphaBetaVelocity", "alpha_beta_gains", "DEFAULT_BANDWIDTH_HZ"]

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.errors import ParameterError, ShapeError

DEFAULT_BANDWIDTH_HZ = 5.0


def alpha_beta_gains(bandwidth_hz: float, dt: float) -> tuple[float, float]:
    """``(alpha, beta)`` of the critically damped tracker: ``p = exp(-2 pi bandwidth dt)``,
    ``alpha = 1 - p^2``, ``beta = (1 - p)^2``."""
    p = math.exp(-2.0 * math.pi * bandwidth_hz * dt)
    return 1.0 - p * p, (1.0 - p) ** 2


class AlphaBetaVelocity:
    """Velocity estimates of ``n`` angles sampled at irregular or regular times.

    Parameters
    ----------
    n : number of angles (channels).
    bandwidth_hz : the tracker's bandwidth (> 0); see the module docstring.

    The angles fed to :meth:`update` must be continuous (unwrapped); the rig backend unwraps
    the raw counts before it gets here.
    """

    def __init__(self, n: int = 1, bandwidth_hz: float = DEFAULT_BANDWIDTH_HZ) -> None:
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ParameterError(f"velocity estimator: expected a channel count >= 0, got {n!r}")
        try:
            bw = float(bandwidth_hz)
        except (TypeError, ValueError):
            raise ParameterError(f"velocity estimator bandwidth: expected a number of Hz, got {bandwidth_hz!r}") from None
        if not math.isfinite(bw) or bw <= 0:
            raise ParameterError(f"velocity estimator bandwidth: expected a finite value > 0 Hz, got {bw}")
        self.n = n
        self.bandwidth_hz = bw
        self._a = np.zeros(n)
        self._v = np.zeros(n)
        self._t: float | None = None

    @property
    def started(self) -> bool:
        return self._t is not None

    @property
    def velocity(self) -> NDArray[np.float64]:
        """The current velocity estimates (rad/s)."""
        return self._v.copy()

    @property
    def angle(self) -> NDArray[np.float64]:
        """The current filtered angles (rad); the backend reports the measured ones instead."""
        return self._a.copy()

    def reset(self, angles: ArrayLike, t: float, velocity: ArrayLike | None = None) -> None:
        """Start at measured ``angles`` at time ``t`` (s), with ``velocity`` (default: at rest)."""
        self._a = self._check(angles, "angles")
        self._v = np.zeros(self.n) if velocity is None else self._check(velocity, "velocity")
        self._t = float(t)

    def update(self, angles: ArrayLike, t: float, acc: ArrayLike | None = None) -> NDArray[np.float64]:
        """Take the angles measured at time ``t`` (s) and return the velocity estimates.

        ``acc`` is the angular acceleration (rad/s^2) over the interval since the last update,
        as the model predicts it; None for the constant-velocity model.  The first call starts
        the tracker at rest.  A time that does not advance (a repeated sample) leaves the
        estimate as it is.
        """
        y = self._check(angles, "angles")
        t = float(t)
        if self._t is None:
            self.reset(y, t)
            return self._v.copy()
        dt = t - self._t
        if not dt > 0:
            return self._v.copy()
        alpha, beta = alpha_beta_gains(self.bandwidth_hz, dt)
        if acc is None:
            pred, vpred = self._a + dt * self._v, self._v
        else:
            g = self._check(acc, "acc")
            pred, vpred = self._a + dt * self._v + 0.5 * dt * dt * g, self._v + dt * g
        r = y - pred
        self._a = pred + alpha * r
        self._v = vpred + (beta / dt) * r
        self._t = t
        return self._v.copy()

    def _check(self, a: ArrayLike, what: str) -> NDArray[np.float64]:
        arr = np.asarray(a, dtype=float).reshape(-1)
        if arr.shape != (self.n,):
            raise ShapeError(f"velocity estimator {what}: expected shape ({self.n},), got {np.shape(a)}")
        if not np.all(np.isfinite(arr)):
            raise ParameterError(f"velocity estimator {what}: expected finite values, got {arr.tolist()}")
        return arr
