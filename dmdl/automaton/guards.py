"""Guards as witness functions (Drake's idea): a signed function of the state, a direction,
hysteresis or a minimum dwell, and a description that appears in logs and errors.

A guard's :meth:`Guard.value` is >= 0 where the condition holds.  A *level* guard fires when
its value is >= 0 at a sample (an MDLe interrupt that holds on entry fires at once); an *edge*
guard fires when the value crosses zero in its direction between two consecutive samples of
the same mode (an angle crossing), re-armed only after it has been at least ``hysteresis`` on
the other side.  Composite guards (``and``, ``or``, ``not``) combine the values by min, max and
negation, so every guard, however built, has one signed function that the simulator can
locate in continuous time.
"""

from __future__ import annotations

__all__ = [
    "CROSSING_HYSTERESIS",
    "GuardContext",
    "GuardError",
    "Guard",
    "Level",
    "Crossing",
    "AllOf",
    "AnyOf",
    "Negation",
    "after",
    "AfterSpec",
    "CompareSpec",
    "CrossingSpec",
    "InRegionSpec",
    "NearSpec",
    "AllSpec",
    "AnySpec",
    "NotSpec",
    "GuardSpec",
    "lower",
    "brentq",
]

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from dmdl.errors import DmdlError

if TYPE_CHECKING:
    from dmdl.parser import ast
    from dmdl.plants.base import Plant


#: how far (in the guard value) a crossing guard must be from zero before it re-arms
CROSSING_HYSTERESIS = 1e-3

class GuardError(DmdlError, ArithmeticError):
    """A guard whose value is undefined at a sample (a trigger such as ``theta1 ^ 0.5`` with
    ``theta1 < 0``): the run cannot tell whether it fires, so it faults (kind ``trigger``)."""


@dataclass
class GuardContext:
    """What a guard may look at: time in the mode, the state and the held input."""

    t_mode: float
    x: NDArray
    u: NDArray


class Guard:
    """Base guard: ``value(ctx)`` signed, ``fires(ctx)`` with memory, ``description``."""

    description: str = ""
    min_dwell: float = 0.0
    # True when the value depends on (t_mode, x, u) only and can be located between samples
    locatable: bool = True

    def value(self, ctx: GuardContext) -> float:  # pragma: no cover - abstract
        raise NotImplementedError

    def reset(self, ctx: GuardContext) -> None:
        """Called when the mode starts (edge guards remember the first value)."""

    def fires(self, ctx: GuardContext) -> bool:
        """Whether the guard fires at this sample; updates edge memory."""
        raise NotImplementedError  # pragma: no cover - abstract

    def __str__(self) -> str:
        return self.description


class Level(Guard):
    """Fires when ``fn(ctx) >= 0`` (a comparison, entry into a region, time elapsed)."""

    def __init__(self, fn: Callable[[GuardContext], float], description: str, *, min_dwell: float = 0.0):
        self.fn = fn
        self.description = description
        self.min_dwell = min_dwell

    def value(self, ctx: GuardContext) -> float:
        return float(self.fn(ctx))

    def fires(self, ctx: GuardContext) -> bool:
        if ctx.t_mode < self.min_dwell:
            return False
        v = self.value(ctx)
        return v >= 0.0 and not math.isnan(v)


class Crossing(Guard):
    """Fires when ``fn`` crosses zero in ``direction`` (+1 upward, -1 downward, 0 either).

    ``fn`` is typically a wrapped angle difference, which jumps by 2 pi on the far side of the
    circle: a change of more than ``jump`` between two samples is such a wrap, not a crossing.
    The guard re-arms only after the value has been at least ``hysteresis`` away from zero on
    the starting side, so noise around the crossing cannot fire it twice.
    """

    def __init__(
        self,
        fn: Callable[[GuardContext], float],
        description: str,
        *,
        direction: int = 0,
        hysteresis: float = 0.0,
        jump: float = math.pi,
        min_dwell: float = 0.0,
    ):
        self.fn = fn
        self.description = description
        self.direction = direction
        self.hysteresis = hysteresis
        self.jump = jump
        self.min_dwell = min_dwell
        self._prev: float | None = None
        self._armed = True

    def value(self, ctx: GuardContext) -> float:
        v = float(self.fn(ctx))
        # oriented so that the firing side is >= 0
        return -v if self.direction < 0 else v

    def reset(self, ctx: GuardContext) -> None:
        self._prev = float(self.fn(ctx))
        self._armed = abs(self._prev) >= self.hysteresis

    def fires(self, ctx: GuardContext) -> bool:
        v = float(self.fn(ctx))
        prev, self._prev = self._prev, v
        if prev is None or math.isnan(v):
            return False
        if abs(v) >= self.hysteresis:
            self._armed = True
        if abs(v - prev) > self.jump or not self._armed or ctx.t_mode < self.min_dwell:
            return False
        up = prev < 0.0 <= v
        down = prev > 0.0 >= v
        hit = up if self.direction > 0 else down if self.direction < 0 else (up or down)
        if hit:
            self._armed = self.hysteresis <= 0.0
        return hit


@dataclass
class _Composite(Guard):
    parts: list[Guard] = field(default_factory=list)
    description: str = ""

    def reset(self, ctx: GuardContext) -> None:
        for p in self.parts:
            p.reset(ctx)

    @property
    def locatable(self) -> bool:  # type: ignore[override]
        return all(p.locatable for p in self.parts)


class AllOf(_Composite):
    """``a and b``: fires when every part fires at the same sample; value = min."""

    def value(self, ctx: GuardContext) -> float:
        return min(p.value(ctx) for p in self.parts)

    def fires(self, ctx: GuardContext) -> bool:
        results = [p.fires(ctx) for p in self.parts]  # every part updates its memory
        return all(results)


class AnyOf(_Composite):
    """``a or b``: fires when any part fires; value = max."""

    def value(self, ctx: GuardContext) -> float:
        return max(p.value(ctx) for p in self.parts)

    def fires(self, ctx: GuardContext) -> bool:
        results = [p.fires(ctx) for p in self.parts]
        return any(results)


class Negation(_Composite):
    """``not a`` of a level guard: fires when the part does not; value negated."""

    def value(self, ctx: GuardContext) -> float:
        v = self.parts[0].value(ctx)
        return -v if v != 0 else -1e-300

    def fires(self, ctx: GuardContext) -> bool:
        return not self.parts[0].fires(ctx)


def after(T: float) -> Level:
    """Time elapsed in the mode: fires at ``t_mode >= T``."""
    return Level(lambda c: c.t_mode - T + 1e-12, f"after {T:g} s")




# ---------------------------------------------------------------------------------------------
# Guard specifications: what the checker emits, as plain (frozen, hashable) data.  Guards carry
# memory (a crossing's previous value), so each atom use lowers its spec to fresh guards.


@dataclass(frozen=True)
class AfterSpec:
    """``after T s``: time elapsed in the mode."""

    T: float

    @property
    def text(self) -> str:
        return f"after {self.T:g} s"


@dataclass(frozen=True)
class CompareSpec:
    """``left op right`` over the trigger expression language (dmdl.checker.runtime).

    ``left`` and ``right`` are the parsed expressions (frozen syntax nodes); ``states``,
    ``inputs`` and ``energy`` are the names table they are compiled against.  The checker has
    compiled them once already (a compile error is a located check error); lowering compiles
    them again, through a cache, since a compiled expression has no memory.  ``energy`` is the
    plant's link-energy function (compared by identity), the one part that is not data.
    """

    left: ast.Expr
    op: str
    right: ast.Expr
    text: str
    states: tuple[str, ...] = ()
    inputs: tuple[str, ...] = ()
    energy: Callable[[Any], float] | None = None


@dataclass(frozen=True)
class CrossingSpec:
    """``x[index] crosses value`` (``direction`` +1 upward, -1 downward, 0 either); ``angle``:
    the coordinate is an angle, the difference is wrapped and a jump of pi is a wrap."""

    index: int
    value: float
    angle: bool
    direction: int
    text: str


@dataclass(frozen=True)
class InRegionSpec:
    """The state is in ``region`` (a hold's region of attraction, produced by its design, kept
    by reference: compared and hashed by identity), the region of hold ``atom``."""

    atom: str
    region: Any
    text: str


@dataclass(frozen=True)
class NearSpec:
    """``near point within radius``: the plant's distance to ``state`` is at most ``radius``."""

    point: str
    state: tuple[float, ...]
    radius: float
    text: str


@dataclass(frozen=True)
class AllSpec:
    """``a and b ...``."""

    parts: tuple[GuardSpec, ...]
    text: str


@dataclass(frozen=True)
class AnySpec:
    """``a or b ...``."""

    parts: tuple[GuardSpec, ...]
    text: str


@dataclass(frozen=True)
class NotSpec:
    """``not a`` (``parts`` has one element)."""

    parts: tuple[GuardSpec, ...]
    text: str


#: any guard specification
GuardSpec = AfterSpec | CompareSpec | CrossingSpec | InRegionSpec | NearSpec | AllSpec | AnySpec | NotSpec


@functools.lru_cache(maxsize=4096)
def _compiled(e: ast.Expr, states: tuple[str, ...], inputs: tuple[str, ...],
              energy: Callable[[Any], float] | None) -> Callable[[GuardContext], float]:
    from dmdl.checker.runtime import RuntimeNames, compile_expr  # the expression language's compiler

    return compile_expr(e, RuntimeNames(states, inputs, energy))


def _compare_fn(s: CompareSpec) -> Callable[[GuardContext], float]:
    from dmdl.checker.runtime import defined

    lf = _compiled(s.left, s.states, s.inputs, s.energy)
    rf = _compiled(s.right, s.states, s.inputs, s.energy)
    op = s.op
    fn: Callable[[GuardContext], float]
    if op == ">=":
        fn = lambda c: lf(c) - rf(c)  # noqa: E731
    elif op == ">":
        fn = lambda c: lf(c) - rf(c) - 1e-12  # noqa: E731
    elif op == "<=":
        fn = lambda c: rf(c) - lf(c)  # noqa: E731
    elif op == "<":
        fn = lambda c: rf(c) - lf(c) - 1e-12  # noqa: E731
    elif op == "==":
        fn = lambda c: 1e-9 - abs(lf(c) - rf(c))  # noqa: E731
    else:
        fn = lambda c: abs(lf(c) - rf(c)) - 1e-9  # noqa: E731
    return defined(fn, s.text)


def _crossing_fn(i: int, v: float, angle: bool) -> Callable[[GuardContext], float]:
    if angle:
        from dmdl.plants.base import wrap_angle

        return lambda c: float(wrap_angle(c.x[i] - v))
    return lambda c: float(c.x[i] - v)


def _region_fn(region: Any) -> Callable[[GuardContext], float]:
    return lambda c: region.guard_margin(c.x)


def _near_fn(plant: Plant | None, state: tuple[float, ...], r: float) -> Callable[[GuardContext], float]:
    if plant is None:
        raise ValueError("a `near` guard needs the plant to measure the distance")
    x0 = np.asarray(state, dtype=float)
    return lambda c: r - float(np.linalg.norm(plant.difference(c.x, x0)))


def lower(spec: GuardSpec, plant: Plant | None = None) -> Guard:
    """A fresh :class:`Guard` for ``spec`` (``plant``: for ``near``, the plant's distance)."""
    if isinstance(spec, AfterSpec):
        return after(spec.T)
    if isinstance(spec, CompareSpec):
        return Level(_compare_fn(spec), spec.text)
    if isinstance(spec, CrossingSpec):
        return Crossing(_crossing_fn(spec.index, spec.value, spec.angle), spec.text, direction=spec.direction,
                        jump=math.pi if spec.angle else math.inf, hysteresis=CROSSING_HYSTERESIS)
    if isinstance(spec, InRegionSpec):
        return Level(_region_fn(spec.region), spec.text)
    if isinstance(spec, NearSpec):
        return Level(_near_fn(plant, spec.state, spec.radius), spec.text)
    if isinstance(spec, AllSpec):
        return AllOf([lower(p, plant) for p in spec.parts], spec.text)
    if isinstance(spec, AnySpec):
        return AnyOf([lower(p, plant) for p in spec.parts], spec.text)
    if isinstance(spec, NotSpec):
        return Negation([lower(p, plant) for p in spec.parts], spec.text)
    raise TypeError(f"not a guard specification: {spec!r}")


# -- locating a guard's zero in continuous time --------------------------------------------------

_BRENTQ_RTOL = 4 * 2.220446049250313e-16  # scipy's least rtol: 4 machine epsilons


def brentq(f: Callable[[float], float], a: float, b: float, xtol: float = 2e-12,
           rtol: float = _BRENTQ_RTOL, maxiter: int = 100) -> float:
    """A zero of ``f`` in ``[a, b]`` (``f(a)`` and ``f(b)`` of opposite signs): the very steps
    of ``scipy.optimize.brentq`` (scipy/optimize/Zeros/brentq.c, Brent's method by Charles
    Harris), so the executor locates a guard without importing scipy.optimize (some 350
    modules, a third of a second) and every located time stays bitwise what scipy gives:
    Python floats are C doubles and each operation below is one of the C code's, in its order
    (tests/test_guards_brentq.py compares the two on many functions).

    Raises ValueError for a bad tolerance, for ``f(a)``, ``f(b)`` of the same sign and for a
    NaN value of ``f``; RuntimeError if ``maxiter`` iterations do not converge.
    """
    if xtol <= 0:
        raise ValueError(f"xtol too small ({xtol:g} <= 0)")
    if rtol < _BRENTQ_RTOL:
        raise ValueError(f"rtol too small ({rtol:g} < {_BRENTQ_RTOL:g})")

    def value(x: float) -> float:
        fx = float(f(x))
        if fx != fx:
            raise ValueError(f"The function value at x={x} is NaN; solver cannot continue.")
        return fx

    fabs, copysign = math.fabs, math.copysign
    xpre, xcur = float(a), float(b)
    xblk = fblk = spre = scur = 0.0
    fpre = value(xpre)
    fcur = value(xcur)
    if fpre == 0:
        return xpre
    if fcur == 0:
        return xcur
    if (copysign(1.0, fpre) < 0) == (copysign(1.0, fcur) < 0):  # C's signbit()
        raise ValueError("f(a) and f(b) must have different signs")
    for _ in range(maxiter):
        if fpre != 0 and fcur != 0 and (copysign(1.0, fpre) < 0) != (copysign(1.0, fcur) < 0):
            xblk = xpre
            fblk = fpre
            spre = scur = xcur - xpre
        if fabs(fblk) < fabs(fcur):
            xpre, xcur, xblk = xcur, xblk, xcur
            fpre, fcur, fblk = fcur, fblk, fcur
        delta = (xtol + rtol * fabs(xcur)) / 2
        sbis = (xblk - xcur) / 2
        if fcur == 0 or fabs(sbis) < delta:
            return xcur
        if fabs(spre) > delta and fabs(fcur) < fabs(fpre):
            if xpre == xblk:  # interpolate
                stry = -fcur * (xcur - xpre) / (fcur - fpre)
            else:  # extrapolate
                dpre = (fpre - fcur) / (xpre - xcur)
                dblk = (fblk - fcur) / (xblk - xcur)
                stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre))
            if 2 * fabs(stry) < min(fabs(spre), 3 * fabs(sbis) - delta):  # a good short step
                spre = scur
                scur = stry
            else:  # bisect
                spre = sbis
                scur = sbis
        else:  # bisect
            spre = sbis
            scur = sbis
        xpre = xcur
        fpre = fcur
        if fabs(scur) > delta:
            xcur += scur
        else:
            xcur += delta if sbis > 0 else -delta
        fcur = value(xcur)
    raise RuntimeError(f"Failed to converge after {maxiter} iterations, value is {xcur}")
