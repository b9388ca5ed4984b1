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
    "GuardContext",
    "GuardError",
    "Guard",
    "Level",
    "Crossing",
    "AllOf",
    "AnyOf",
    "Negation",
    "after",
]

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from numpy.typing import NDArray

from dmdl.errors import DmdlError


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


