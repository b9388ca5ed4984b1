"""Integrate many copies of a plant over one sample interval at once, each with its own error
control: the integrator of the batch engine (:mod:`dmdl.automaton.batch`, ``dmdl verify``).

:class:`BatchIntegrator` is :class:`~dmdl.plants.integrate.SampleIntegrator` on an ``(N, n)``
array: the same Dormand-Prince 8(5,3) pair, the same step-size rule and the same landing on the
sample instant, but every row has its own step size, accepts or rejects its own steps and takes
as many as it needs; rows that have reached the sample instant wait for the others.  So each
row follows the steps a single run of that trajectory takes (the sums of a stage are ordered as
numpy orders them, not as the single run's dot products, so states agree to rounding, not bit
for bit).  The vector field is the plant's one definition (``equations``) on numpy columns,
with constants that may differ per row (``dmdl verify --param``): each row is its own plant.

:class:`NativeBatchIntegrator` does the same in the compiled core (one C call per sample for
all rows, :meth:`dmdl.plants._native.Integrator.sample_batch`), when the plant has a C model.
"""

from __future__ import annotations

__all__ = ["BatchIntegrator", "NativeBatchIntegrator", "batch_integrator", "row_constants"]

import math
from collections.abc import Sequence
from types import SimpleNamespace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmdl.plants import _dop853 as DOP853
from dmdl.plants.base import Plant
from dmdl.plants.integrate import (
    MAX_STEPS_PER_SAMPLE,
    STATUS_DIVERGED,
    STATUS_ERROR_NOT_FINITE,
    STATUS_OK,
    STATUS_STATE_NOT_FINITE,
    STATUS_STEP_BUDGET,
    STATUS_STEP_UNDERFLOW,
    _ERR_EXP,
    _MAX_FACTOR,
    _MIN_FACTOR,
    _SAFETY,
    native_model,
    native_wanted,
)
from dmdl.plants.model import NUMPY_MATH

try:
    from dmdl.plants import _native
except ImportError:  # pragma: no cover - depends on the build
    _native = None  # type: ignore[assignment]

_A, _B, _E3, _E5 = DOP853.A, DOP853.B, DOP853.E3, DOP853.E5
_S = DOP853.N_STAGES


def row_constants(plants: Sequence[Plant]) -> NDArray:
    """The constants ``k`` of each plant (``plant.constants()``, in order), one row per plant:
    the per-trajectory plants of a batch whose parameters are perturbed."""
    return np.array([[float(v) for v in p.constants().values()] for p in plants], dtype=float)


class BatchIntegrator:
    """DOP853 over one sample interval for ``N`` rows at once, per-row error control.

    Parameters
    ----------
    plant : the model (its ``equations`` are evaluated on numpy columns)
    constants : ``(N, p)`` per-row constants in the order of ``plant.constants()``, or None
        for the plant's own (every row the same plant)
    rtol, atol, max_steps : as :class:`~dmdl.plants.integrate.SampleIntegrator`'s
    u_max : the bound each row's input is clipped to (as ``SimBackend.step`` clips)
    divergence : a row with any ``|x_i|`` beyond this ends with ``STATUS_DIVERGED``
    """

    kind = "numpy"

    def __init__(self, plant: Plant, constants: NDArray | None = None, *, rtol: float = 1e-9,
                 atol: float = 1e-11, max_steps: int = MAX_STEPS_PER_SAMPLE, u_max: Any = None,
                 divergence: float = 1e6) -> None:
        eqs = type(plant).equations
        self.plant, self.n, self.m = plant, plant.n_states, plant.n_inputs
        self.rtol, self.atol, self.max_steps = rtol, atol, int(max_steps)
        self.u_max = plant.u_max if u_max is None else np.broadcast_to(np.asarray(u_max, float), (self.m,))
        self.divergence = divergence
        self._names = list(plant.constants().keys())
        self._const = None if constants is None else np.asarray(constants, dtype=float)
        if eqs is None and self._const is not None:
            raise ValueError(f"{plant.name}: per-trajectory parameters need a plant written as `equations`")
        self._eqs = eqs
        self._k_all = plant._k
        self.h: NDArray | None = None  # per row, carried into the next interval
        self.fault_t: NDArray | None = None

    def _k(self, rows: NDArray | None) -> Any:
        if self._const is None:
            return self._k_all
        C = self._const if rows is None else self._const[rows]
        return SimpleNamespace(**{name: C[:, i] for i, name in enumerate(self._names)})

    def _f(self, X: NDArray, U: NDArray, rows: NDArray | None) -> NDArray:
        if self._eqs is None:
            return self.plant._f(X, U)
        out = self._eqs(list(X.T), list(U.T), self._k(rows), NUMPY_MATH)
        N = X.shape[0]
        return np.stack([np.broadcast_to(o, (N,)) for o in out], axis=1)

    def start(self, N: int) -> None:
        """Forget the step sizes (a new batch of ``N`` rows)."""
        self.h = np.full(N, np.nan)
        self.fault_t = np.zeros(N)

    def sample(self, t0: float, t1: float, Y: NDArray, U: NDArray, rows: NDArray) -> tuple[NDArray, NDArray]:
        """Advance rows ``rows`` (of the batch) from ``Y`` at ``t0`` to ``t1`` holding ``U``
        (clipped to ``u_max``); returns the new states and a ``STATUS_*`` per row."""
        assert self.h is not None and self.fault_t is not None
        U = np.clip(U, -self.u_max, self.u_max)
        k = len(rows)
        status = np.zeros(k, dtype=np.int64)
        Y = np.array(Y, dtype=float)
        if k == 0:
            return Y, status
        same_rows = rows if self._const is not None else None
        F = self._f(Y, U, same_rows)
        span = t1 - t0
        h = self.h[rows]
        fresh = np.isnan(h)
        if fresh.any():
            h[fresh] = self._initial_step(Y[fresh], F[fresh], U[fresh], span,
                                          None if same_rows is None else same_rows[fresh])
        h_cap = 4.0 * span
        h_abs = np.minimum(h, h_cap)
        t = np.full(k, float(t0))
        attempts = np.zeros(k, dtype=np.int64)
        going = np.ones(k, bool)
        rtol, atol, n = self.rtol, self.atol, self.n
        edge = t1 - 1e-14 * max(1.0, abs(t1))
        while going.any():
            idx = np.flatnonzero(going)
            whole = idx.size == k
            y, f, ha, tt = (Y, F, h_abs, t) if whole else (Y[idx], F[idx], h_abs[idx], t[idx])
            u = U if whole else U[idx]
            r = same_rows if (whole or same_rows is None) else same_rows[idx]
            attempts[idx] += 1
            over = attempts[idx] > self.max_steps
            if over.any():
                status[idx[over]] = STATUS_STEP_BUDGET
                self.fault_t[rows[idx[over]]] = tt[over]
                going[idx[over]] = False
                continue
            last = tt + ha >= edge
            hh = np.where(last, t1 - tt, ha)
            K = np.empty((_S + 1,) + y.shape)
            K[0] = f
            hc = hh[:, None]
            for s in range(1, _S):
                K[s] = self._f(y + hc * np.tensordot(_A[s, :s], K[:s], axes=1), u, r)
            y_new = y + hc * np.tensordot(_B, K[:_S], axes=1)
            f_new = self._f(y_new, u, r)
            K[-1] = f_new
            scale = atol + np.maximum(np.abs(y), np.abs(y_new)) * rtol
            err5 = np.tensordot(_E5, K, axes=1) / scale
            err3 = np.tensordot(_E3, K, axes=1) / scale
            e5 = np.einsum("ij,ij->i", err5, err5)
            e3 = np.einsum("ij,ij->i", err3, err3)
            denom = (e5 + 0.01 * e3) * n
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                err = np.abs(hh) * e5 / np.sqrt(np.where(denom > 0.0, denom, 1.0))
            bad = ~np.isfinite(err)
            ok = (err <= 1.0) & ~bad
            with np.errstate(divide="ignore", over="ignore"):
                factor = np.where(err == 0, _MAX_FACTOR, np.minimum(_MAX_FACTOR, _SAFETY * err ** _ERR_EXP))
                shrink = np.maximum(_MIN_FACTOR, _SAFETY * err ** _ERR_EXP)
            # accepted: grow the step (a last step carries its natural size into the next sample)
            grown = np.where(last, np.where(err > 0, np.minimum(np.maximum(ha, hh) * factor, h_cap), ha),
                             np.minimum(ha * factor, h_cap))
            new_ha = np.where(ok, grown, ha * shrink)
            new_t = np.where(ok, np.where(last, t1, tt + hh), tt)
            under = ~ok & ~bad & (new_ha < 1e-12 * np.maximum(1.0, np.abs(tt)))
            h_abs[idx], t[idx] = new_ha, new_t
            Y[idx[ok]] = y_new[ok]
            F[idx[ok]] = f_new[ok]
            if bad.any():
                status[idx[bad]] = STATUS_ERROR_NOT_FINITE
                self.fault_t[rows[idx[bad]]] = tt[bad]
            if under.any():
                status[idx[under]] = STATUS_STEP_UNDERFLOW
                self.fault_t[rows[idx[under]]] = tt[under]
            going[idx] = ~(bad | under | (ok & last))
        self.h[rows] = h_abs
        finite = np.all(np.isfinite(Y), axis=1)
        fine = status == STATUS_OK
        status[fine & ~finite] = STATUS_STATE_NOT_FINITE
        with np.errstate(invalid="ignore"):
            status[fine & finite & (np.max(np.abs(Y), axis=1) > self.divergence)] = STATUS_DIVERGED
        return Y, status

    def _initial_step(self, y: NDArray, f: NDArray, u: NDArray, span: float, rows: NDArray | None) -> NDArray:
        # Hairer-Norsett-Wanner's starting step, as SampleIntegrator._initial_step, per row
        n = y.shape[1]
        scale = self.atol + np.abs(y) * self.rtol
        d0 = np.sqrt(np.sum((y / scale) ** 2, axis=1)) / math.sqrt(n)
        d1 = np.sqrt(np.sum((f / scale) ** 2, axis=1)) / math.sqrt(n)
        with np.errstate(divide="ignore", invalid="ignore"):
            h0 = np.where((d0 < 1e-5) | (d1 < 1e-5), 1e-6, 0.01 * d0 / d1)
        h0 = np.minimum(h0, span)
        f1 = self._f(y + h0[:, None] * f, u, rows)
        d2 = np.sqrt(np.sum(((f1 - f) / scale) ** 2, axis=1)) / math.sqrt(n) / h0
        with np.errstate(divide="ignore"):
            h1 = np.where((d1 <= 1e-15) & (d2 <= 1e-15), np.maximum(1e-6, h0 * 1e-3),
                          (0.01 / np.maximum(d1, d2)) ** (1.0 / 8))
        return np.minimum(np.minimum(100 * h0, h1), span)


class NativeBatchIntegrator:
    """:class:`BatchIntegrator` in the compiled core: every row's sample in one C call, each
    row the single run's integrator (the same code, so the same bits as ``dmdl run``)."""

    kind = "native"

    def __init__(self, plant: Plant, constants: NDArray | None = None, *, rtol: float = 1e-9,
                 atol: float = 1e-11, max_steps: int = MAX_STEPS_PER_SAMPLE, u_max: Any = None,
                 divergence: float = 1e6) -> None:
        spec = native_model(plant)
        if _native is None or spec is None or not hasattr(_native.Integrator, "sample_batch"):
            raise ValueError("no compiled model for this plant")
        self.n, self.m = plant.n_states, plant.n_inputs
        bounds = list(np.broadcast_to(np.asarray(plant.u_max if u_max is None else u_max, float), (self.m,)))
        self._c = _native.Integrator(int(spec.model_id), tuple(spec.params), self.n, self.m, rtol, atol,
                                     math.inf, bounds, divergence, int(max_steps), int(spec.address))
        self._const = None if constants is None else np.ascontiguousarray(constants, dtype=float)
        if self._const is not None and self._const.shape[1] != len(spec.params):
            raise ValueError("per-row constants do not match the compiled model")
        self.max_steps = int(max_steps)
        self.h: NDArray | None = None
        self.fault_t: NDArray | None = None

    def start(self, N: int) -> None:
        self.h = np.full(N, np.nan)
        self.fault_t = np.zeros(N)

    def sample(self, t0: float, t1: float, Y: NDArray, U: NDArray, rows: NDArray) -> tuple[NDArray, NDArray]:
        assert self.h is not None and self.fault_t is not None
        k = len(rows)
        Y = np.ascontiguousarray(Y, dtype=float)
        U = np.ascontiguousarray(U, dtype=float)
        out = np.empty_like(Y)
        status = np.zeros(k, dtype=np.int64)
        if k == len(self.h):
            # every row (rows are sorted and distinct): the C call updates the step sizes and
            # fault times in place, with no gathering and scattering
            P = self._const
            self._c.sample_batch(float(t0), float(t1), Y, U, out, self.h, status, self.fault_t, P)
            return out, status
        h = np.ascontiguousarray(self.h[rows])
        ft = np.zeros(k)
        P = None if self._const is None else np.ascontiguousarray(self._const[rows])
        self._c.sample_batch(float(t0), float(t1), Y, U, out, h, status, ft, P)
        self.h[rows] = h
        self.fault_t[rows] = ft
        return out, status


def batch_integrator(plant: Plant, constants: NDArray | None = None, *, native: bool | None = None,
                     **kwargs: Any) -> BatchIntegrator | NativeBatchIntegrator:
    """The fastest batch integrator available for ``plant``: compiled when the plant has a C
    model (and ``native`` is not False, nor ``DMDL_NATIVE=0``), else numpy."""
    if native is None:
        native = native_wanted()
    if native:
        try:
            return NativeBatchIntegrator(plant, constants, **kwargs)
        except ValueError:
            pass
    return BatchIntegrator(plant, constants, **kwargs)


