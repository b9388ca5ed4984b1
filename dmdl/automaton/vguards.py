"""Guards on a batch of trajectories: the vectorised twins of :mod:`dmdl.automaton.guards`.

The batch engine (:mod:`dmdl.automaton.batch`) runs one checked plan for N trajectories at
once; each atom's ``until`` guard and invariant are lowered from the same specification as a
single run's (:func:`lower_batch`), into objects that keep one guard's memory per trajectory
(a crossing's previous value and its arming) and evaluate every trajectory of a group in one
numpy expression.  Each mirrors its scalar twin operation for operation, so that a batch fires
at the same samples as :class:`~dmdl.automaton.executor.Executor` does (the test suite checks
this on every script in ``scripts/``).

A comparison guard (``until theta1 >= 2``, the expression language of the checker) is
evaluated trajectory by trajectory with the scalar compiled expression: correct, slower, and
reported (:attr:`BatchGuard.vectorised`).  A value that is undefined at a sample (a
:class:`~dmdl.automaton.guards.GuardError`) is recorded in :attr:`BatchGuard.errors` for that
trajectory, which then faults with kind ``trigger`` as a single run does.
"""

from __future__ import annotations

__all__ = ["BatchGuard", "lower_batch", "quadratic_form", "region_margin"]

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmdl.automaton.guards import (
    CROSSING_HYSTERESIS,
    AfterSpec,
    AllSpec,
    AnySpec,
    CompareSpec,
    CrossingSpec,
    GuardContext,
    GuardError,
    GuardSpec,
    InRegionSpec,
    NearSpec,
    NotSpec,
    lower,
)
from dmdl.control.base import wrap_pi
from dmdl.plants.base import Plant, wrap_angle


class BatchGuard:
    """A guard over ``N`` trajectories; ``rows`` index them (an int array), ``tau`` is each
    row's time in its mode, ``X`` and ``U`` its state and held input (``(k, n)``, ``(k, m)``).

    ``errors`` maps a row to the message of a value that could not be evaluated there (the
    engine faults that trajectory with kind ``trigger`` and clears the entry).
    """

    description: str = ""
    vectorised: bool = True

    def __init__(self, size: int) -> None:
        self.size = size
        self.errors: dict[int, str] = {}

    def value(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> NDArray:  # pragma: no cover
        raise NotImplementedError

    def reset(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> None:
        """The modes of ``rows`` start now (edge guards remember the first value)."""

    def fires(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> NDArray[np.bool_]:
        """Whether the guard fires for each row at this sample; updates edge memory."""
        v = self.value(rows, tau, X, U)
        return v >= 0.0  # NaN compares False, as the scalar Level's ``not isnan``


class _Level(BatchGuard):
    def __init__(self, size: int, fn: Any, description: str) -> None:
        super().__init__(size)
        self.fn, self.description = fn, description

    def value(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> NDArray:
        return np.asarray(self.fn(tau, X, U), dtype=float)


class _PerRow(BatchGuard):
    """The scalar guard evaluated row by row (memoryless: one lowered guard serves every row)."""

    vectorised = False

    def __init__(self, size: int, spec: GuardSpec, plant: Plant | None) -> None:
        super().__init__(size)
        self.guard = lower(spec, plant)
        self.description = self.guard.description

    def value(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> NDArray:
        out = np.empty(len(rows))
        g = self.guard
        for k, r in enumerate(rows.tolist()):
            try:
                out[k] = g.value(GuardContext(float(tau[k]), X[k], U[k]))
            except GuardError as exc:
                self.errors[r] = str(exc)
                out[k] = math.nan
        return out


class _Crossing(BatchGuard):
    """:class:`~dmdl.automaton.guards.Crossing` with a previous value and an arming per row."""

    def __init__(self, size: int, spec: CrossingSpec) -> None:
        super().__init__(size)
        self.i, self.v0, self.angle = spec.index, spec.value, spec.angle
        self.direction = spec.direction
        self.jump = math.pi if spec.angle else math.inf
        self.hysteresis = CROSSING_HYSTERESIS  # as guards.lower gives the scalar guard
        self.description = spec.text
        self.prev = np.full(size, math.nan)
        self.armed = np.ones(size, bool)

    def _fn(self, X: NDArray) -> NDArray:
        d = X[:, self.i] - self.v0
        return wrap_angle(d) if self.angle else d

    def value(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> NDArray:
        v = self._fn(X)
        return -v if self.direction < 0 else v

    def reset(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> None:
        v = self._fn(X)
        self.prev[rows] = v
        self.armed[rows] = np.abs(v) >= self.hysteresis

    def fires(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> NDArray[np.bool_]:
        v = self._fn(X)
        prev = self.prev[rows]
        self.prev[rows] = v
        valid = ~(np.isnan(prev) | np.isnan(v))
        armed = self.armed[rows] | (valid & (np.abs(v) >= self.hysteresis))
        with np.errstate(invalid="ignore"):
            blocked = (np.abs(v - prev) > self.jump) | ~armed
            up = (prev < 0.0) & (v >= 0.0)
            down = (prev > 0.0) & (v <= 0.0)
        hit = up if self.direction > 0 else down if self.direction < 0 else (up | down)
        hit = hit & valid & ~blocked
        # a hit disarms (hysteresis > 0) until the value has been away from zero again
        self.armed[rows] = armed & ~hit
        return hit


class _Composite(BatchGuard):
    def __init__(self, size: int, parts: list[BatchGuard], description: str) -> None:
        super().__init__(size)
        self.parts, self.description = parts, description
        self.vectorised = all(p.vectorised for p in parts)

    def reset(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> None:
        for p in self.parts:
            p.reset(rows, tau, X, U)

    def _collect(self) -> None:
        for p in self.parts:
            if p.errors:
                self.errors.update(p.errors)
                p.errors.clear()


class _All(_Composite):
    def value(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> NDArray:
        out = np.minimum.reduce([p.value(rows, tau, X, U) for p in self.parts])
        self._collect()
        return out

    def fires(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> NDArray[np.bool_]:
        results = [p.fires(rows, tau, X, U) for p in self.parts]  # every part updates its memory
        self._collect()
        return np.logical_and.reduce(results)


class _Any(_Composite):
    def value(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> NDArray:
        out = np.maximum.reduce([p.value(rows, tau, X, U) for p in self.parts])
        self._collect()
        return out

    def fires(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> NDArray[np.bool_]:
        results = [p.fires(rows, tau, X, U) for p in self.parts]
        self._collect()
        return np.logical_or.reduce(results)


class _Not(_Composite):
    def value(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> NDArray:
        v = self.parts[0].value(rows, tau, X, U)
        self._collect()
        return np.where(v != 0, -v, -1e-300)

    def fires(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> NDArray[np.bool_]:
        f = self.parts[0].fires(rows, tau, X, U)
        self._collect()
        return ~f


def _quadratic(X: NDArray, c: NDArray, ang_i: list[int], MT: NDArray) -> tuple[NDArray, NDArray]:
    """``dx' M dx`` per row of ``X (k, n)`` and ``dx``: ``dx = X - c`` with the angles ``ang_i``
    wrapped to ``[-pi, pi)``, ``MT = M'``.  The numpy form (without the compiled core, or with
    ``DMDL_NATIVE=0``): each step works on contiguous columns, a third less time than the plain
    expression ``np.sum((dx @ M.T) * dx, axis=1)``, whose row sums it adds in the same order."""
    dx = X - c
    for i in ang_i:
        dx[:, i] = wrap_pi(dx[:, i])
    p = dx @ MT
    p *= dx
    q = p[:, 0].copy()
    for j in range(1, p.shape[1]):
        q += p[:, j]
    return q, dx


def quadratic_form(M: NDArray, c: NDArray, ang_i: list[int]) -> Any:
    """``X (k, n) -> (q, dx)``, :func:`_quadratic` for one region: in C when the compiled core is
    there (``dmdl.plants._native.quadratic``: the same wrap, to the bit, and the sums in index
    order, not in whichever order a BLAS kernel picks), 20 to 40 us for 4000 rows against numpy's
    150 us on the hot path of every hold's region guard; else in numpy."""
    from dmdl.plants import integrate

    M = np.ascontiguousarray(M, dtype=float)
    c = np.ascontiguousarray(c, dtype=float)
    native = integrate._native
    if native is None or not integrate.native_wanted():
        MT = np.ascontiguousarray(M.T)
        return lambda X: _quadratic(X, c, ang_i, MT)
    angles = tuple(ang_i)

    def compiled(X: NDArray) -> tuple[NDArray, NDArray]:
        X = np.ascontiguousarray(X, dtype=float)
        q, dx = np.empty(X.shape[0]), np.empty_like(X)
        native.quadratic(X, c, M, angles, q, dx)
        return q, dx

    return compiled


def region_margin(region: Any) -> Any:
    """``region.guard_margin`` on a batch ``X (k, n) -> (k,)``: the closed forms of
    :meth:`dmdl.control.certify.CertifiedRegion.guard_margin` and
    :meth:`dmdl.control.roa.Region.guard_margin`, term for term; other regions (a segment's)
    through their batched ``margin(X, normalized=True)``."""
    from dmdl.control.certify import CertifiedRegion

    if isinstance(region, CertifiedRegion) and not region.empty:
        M, r0, ang, c0 = region._fast
        quad = quadratic_form(M, c0, list(ang))

        def certified(X: NDArray) -> NDArray:
            q = quad(X)[0]
            np.maximum(q, 0.0, out=q)
            np.sqrt(q, out=q)
            m = r0 - q
            m /= r0
            return m

        return certified
    if (not isinstance(region, CertifiedRegion) and hasattr(region, "stationary") and not region.empty
            and (region.stationary is None or region.stationary.kind == "line")):
        region.guard_margin(np.asarray(region.center, dtype=float))  # builds region._fast
        M, r0, ang, c = region._fast
        quad = quadratic_form(M, c, list(ang))
        limit = region.limit
        box = getattr(region, "_box_scale", None)

        def linear(X: NDArray) -> NDArray:
            q, dx = quad(X)
            m = r0 - np.sqrt(np.maximum(q, 0.0))
            if limit is not None:
                m = np.minimum(m, np.min(box * (limit - np.abs(dx)), axis=1))
            return m / r0

        return linear

    def general(X: NDArray) -> NDArray:
        return np.array([region.guard_margin(np.ascontiguousarray(x)) for x in X], dtype=float)

    return general


def lower_batch(spec: GuardSpec, plant: Plant | None, size: int) -> BatchGuard:
    """A fresh :class:`BatchGuard` over ``size`` trajectories for ``spec`` (as
    :func:`dmdl.automaton.guards.lower` makes one guard for one run)."""
    if isinstance(spec, AfterSpec):
        T = spec.T
        return _Level(size, lambda tau, X, U: tau - T + 1e-12, f"after {T:g} s")
    if isinstance(spec, CrossingSpec):
        return _Crossing(size, spec)
    if isinstance(spec, InRegionSpec):
        margin = region_margin(spec.region)
        return _Level(size, lambda tau, X, U: margin(X), spec.text)
    if isinstance(spec, NearSpec):
        if plant is None:
            raise ValueError("a `near` guard needs the plant to measure the distance")
        x0 = np.asarray(spec.state, dtype=float)
        r = spec.radius
        return _Level(size, lambda tau, X, U: r - np.sqrt(np.sum(plant.difference(X, x0) ** 2, axis=1)), spec.text)
    if isinstance(spec, AllSpec):
        return _All(size, [lower_batch(p, plant, size) for p in spec.parts], spec.text)
    if isinstance(spec, AnySpec):
        return _Any(size, [lower_batch(p, plant, size) for p in spec.parts], spec.text)
    if isinstance(spec, NotSpec):
        return _Not(size, [lower_batch(p, plant, size) for p in spec.parts], spec.text)
    if isinstance(spec, CompareSpec):
        return _PerRow(size, spec, plant)
    raise TypeError(f"not a guard specification: {spec!r}")
