"""Error-controlled integration of a plant between control samples.

The executor holds the input constant over each sample interval (zero-order hold, as on the
rig), so each interval is an autonomous ODE ``xdot = f(x, u_k)``.  :class:`SampleIntegrator`
advances it with the Dormand-Prince 8(5,3) pair (the tableau of ``scipy.integrate.DOP853``),
keeping the adaptive step size across samples and landing exactly on each sample instant.

Why not ``solve_ivp`` per sample: it re-validates, re-allocates and restarts its step-size
selection on every call, which costs more than the integration itself at control rates; the
benchmark in ``bench/`` compares the two side by side.  The steps of the last interval are kept,
so a guard that fired within it can be located in continuous time on the 7th-order dense
output (the same interpolant as scipy's).
"""

from __future__ import annotations

__all__ = ["SampleIntegrator", "StepRecord"]

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import DOP853

from dmdl.errors import PlantFault

_A = DOP853.A[: DOP853.n_stages, : DOP853.n_stages]
_B = DOP853.B
_C = DOP853.C[: DOP853.n_stages]
_E3 = DOP853.E3
_E5 = DOP853.E5
_D = DOP853.D
_A_EXTRA = DOP853.A_EXTRA
_C_EXTRA = DOP853.C_EXTRA
_N_STAGES = DOP853.n_stages
_ERR_EXP = -1.0 / (DOP853.error_estimator_order + 1)
_SAFETY, _MIN_FACTOR, _MAX_FACTOR = 0.9, 0.2, 10.0
# the stage rows of A, trimmed once so the inner loop does no slicing of the tableau
_A_ROWS = [np.ascontiguousarray(_A[s, :s]) for s in range(_N_STAGES)]


@dataclass
class StepRecord:
    """One accepted step: enough to rebuild its dense output on demand."""

    t_old: float
    t: float
    y_old: NDArray
    y: NDArray
    K: NDArray  # stages, shape (n_stages + 1, n)

    def dense(self, fun: Callable[[float, NDArray], NDArray]) -> Callable[[float], NDArray]:
        """The 7th-order interpolant of the step (scipy's ``Dop853DenseOutput``)."""
        h = self.t - self.t_old
        K = np.empty((_N_STAGES + 1 + len(_C_EXTRA), self.y.size))
        K[: _N_STAGES + 1] = self.K
        for s, (a, c) in enumerate(zip(_A_EXTRA, _C_EXTRA), start=_N_STAGES + 1):
            K[s] = fun(self.t_old + c * h, self.y_old + h * (K[:s].T @ a[:s]))
        dy = self.y - self.y_old
        f_old, f_new = K[0], self.K[-1]
        F = np.empty((7, self.y.size))
        F[0] = dy
        F[1] = h * f_old - dy
        F[2] = 2 * dy - h * (f_new + f_old)
        F[3:] = h * (_D @ K)
        t_old, y_old = self.t_old, self.y_old

        def at(t: float) -> NDArray:
            x = (t - t_old) / h
            y = np.zeros_like(y_old)
            for i, f in enumerate(F[::-1]):
                y += f
                y *= x if i % 2 == 0 else 1 - x
            return y + y_old

        return at


class SampleIntegrator:
    """Integrate ``xdot = rhs(x, u)`` over sample intervals with ``u`` held.

    Parameters
    ----------
    rhs : callable ``(x (n,), u (m,)) -> (n,)``
    rtol, atol : local error tolerances of the embedded pair
    max_step : largest internal step (s)
    """

    def __init__(
        self,
        rhs: Callable[[NDArray, NDArray], NDArray],
        *,
        rtol: float = 1e-9,
        atol: float = 1e-11,
        max_step: float = np.inf,
    ) -> None:
        self.rhs = rhs
        self.rtol, self.atol, self.max_step = rtol, atol, max_step
        self.h: float | None = None
        self.steps: list[StepRecord] = []  # the accepted steps of the last interval
        self.n_evals = 0

    def _fun(self, u: NDArray) -> Callable[[float, NDArray], NDArray]:
        rhs = self.rhs

        def fun(t: float, y: NDArray) -> NDArray:
            return rhs(y, u)

        return fun

    def advance(self, t0: float, y0: NDArray, t1: float, u: NDArray, *, keep: bool = False) -> NDArray:
        """The state at ``t1`` from ``y0`` at ``t0`` with ``u`` held; ``keep`` stores the steps."""
        rhs = self.rhs
        y = np.array(y0, dtype=float)
        t = float(t0)
        n = y.size
        K = np.empty((_N_STAGES + 1, n))
        f = rhs(y, u)
        self.n_evals += 1
        span = t1 - t
        if self.h is None:
            self.h = self._initial_step(y, f, u, span)
        h_cap = min(self.max_step, 4.0 * span) if span > 0 else self.max_step
        h_abs = min(self.h, h_cap)
        self.steps = []
        rtol, atol = self.rtol, self.atol
        while t < t1:
            last = t + h_abs >= t1 - 1e-14 * max(1.0, abs(t1))
            h = (t1 - t) if last else h_abs
            # one Dormand-Prince 8(5,3) step
            K[0] = f
            for s in range(1, _N_STAGES):
                K[s] = rhs(y + h * (_A_ROWS[s] @ K[:s]), u)
            y_new = y + h * (_B @ K[:_N_STAGES])
            f_new = rhs(y_new, u)
            K[-1] = f_new
            self.n_evals += _N_STAGES
            scale = atol + np.maximum(np.abs(y), np.abs(y_new)) * rtol
            err5 = (_E5 @ K) / scale
            err3 = (_E3 @ K) / scale
            e5, e3 = float(err5 @ err5), float(err3 @ err3)
            if e5 == 0.0 and e3 == 0.0:
                err = 0.0
            else:
                err = abs(h) * e5 / np.sqrt((e5 + 0.01 * e3) * n)
            if not np.isfinite(err):
                raise PlantFault(f"integration failed near t = {t:.6g} s: the state is not finite")
            if err <= 1.0:
                if keep:
                    self.steps.append(StepRecord(t, t + h, y, y_new, K.copy()))
                factor = _MAX_FACTOR if err == 0 else min(_MAX_FACTOR, _SAFETY * err**_ERR_EXP)
                if not last:
                    h_abs = min(h_abs * factor, h_cap)
                elif err > 0:
                    # carry the natural step into the next interval, not the clipped one
                    h_abs = min(max(h_abs, h) * factor, h_cap)
                t = t1 if last else t + h
                y, f = y_new, f_new
            else:
                h_abs *= max(_MIN_FACTOR, _SAFETY * err**_ERR_EXP)
                if h_abs < 1e-12 * max(1.0, abs(t)):
                    raise PlantFault(f"integration step size underflow at t = {t:.6g} s (stiff or divergent state)")
        self.h = h_abs
        return y

    def _initial_step(self, y: NDArray, f: NDArray, u: NDArray, span: float) -> float:
        # Hairer-Norsett-Wanner's starting step, as in scipy's select_initial_step
        scale = self.atol + np.abs(y) * self.rtol
        d0 = np.linalg.norm(y / scale) / np.sqrt(y.size)
        d1 = np.linalg.norm(f / scale) / np.sqrt(y.size)
        h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
        h0 = min(h0, span)
        y1 = y + h0 * f
        f1 = self.rhs(y1, u)
        d2 = np.linalg.norm((f1 - f) / scale) / np.sqrt(y.size) / h0
        if d1 <= 1e-15 and d2 <= 1e-15:
            h1 = max(1e-6, h0 * 1e-3)
        else:
            h1 = (0.01 / max(d1, d2)) ** (1.0 / 8)
        return min(100 * h0, h1, span)

    def dense(self, u: NDArray) -> Callable[[float], NDArray]:
        """Dense output over the kept steps of the last interval."""
        fun = self._fun(u)
        pieces = [(s.t_old, s.t, s.dense(fun)) for s in self.steps]

        def at(t: float) -> NDArray:
            for t_old, t_new, p in pieces:
                if t <= t_new:
                    return p(t)
            return pieces[-1][2](t)

        return at
