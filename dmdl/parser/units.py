"""Units of the choreography language: a dimension is a pair of exponents (time, angle).

Only time and angle appear in a script: durations (``2 s``, ``500 ms``), rates (``60 Hz``),
angles (``5 deg``, ``pi``), angular velocities and accelerations (``20 rad/s^2``, the input of
the rotary pendulums, thesis (3.11)/(3.15)).  Values are kept in SI (seconds, radians): ``deg``
converts to rad, ``ms`` to s, ``Hz`` is 1/s.

The radian is dimensionless in SI, and the language follows that: an angle is compatible with a
plain number (``pi - 0.05`` is an angle; ``theta2 > 0.5`` compares an angle with a number).  The
angle exponent is kept only to describe values in messages ("an angular velocity (rad/s)").
The time exponent is strict: ``for 2 Hz`` and ``rate 3 s`` are errors.
"""

from __future__ import annotations

__all__ = ["Dimension", "PLAIN", "TIME", "FREQUENCY", "ANGLE", "UNITS", "parse_unit", "UnitSyntaxError",
           "MAX_UNIT_EXPONENT"]

import math
import re
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Dimension:
    """Exponents of time and angle: ``Dimension(-2, 1)`` is rad/s^2."""

    time: int = 0
    angle: int = 0

    def __mul__(self, other: Dimension) -> Dimension:
        return Dimension(self.time + other.time, self.angle + other.angle)

    def __truediv__(self, other: Dimension) -> Dimension:
        return Dimension(self.time - other.time, self.angle - other.angle)

    def __pow__(self, p: int) -> Dimension:
        return Dimension(self.time * p, self.angle * p)

    def compatible(self, other: Dimension) -> bool:
        """Whether two quantities can be added or compared: same time exponent (angles are
        dimensionless-compatible)."""
        return self.time == other.time

    @property
    def is_plain(self) -> bool:
        """No time and no angle."""
        return self.time == 0 and self.angle == 0

    def unit(self) -> str:
        """The SI unit text: ``""``, ``"s"``, ``"Hz"``, ``"rad"``, ``"rad/s^2"``, ``"s^2"``..."""
        num: list[str] = []
        den: list[str] = []
        if self.angle:
            (num if self.angle > 0 else den).append(_power("rad", abs(self.angle)))
        if self.time > 0:
            num.append(_power("s", self.time))
        elif self.time < 0:
            if not num and self.time == -1 and not den:
                return "Hz"
            den.append(_power("s", -self.time))
        top = " ".join(num) if num else ("1" if den else "")
        return top + ("/" + " ".join(den) if den else "")

    def describe(self) -> str:
        """Words for messages: "a time (s)", "a frequency (Hz)", "a plain number"..."""
        named = _NAMES.get((self.time, self.angle))
        if named:
            return named
        return f"a quantity in {self.unit()}"


def _power(u: str, p: int) -> str:
    return u if p == 1 else f"{u}^{p}"


PLAIN = Dimension(0, 0)
TIME = Dimension(1, 0)
FREQUENCY = Dimension(-1, 0)
ANGLE = Dimension(0, 1)

_NAMES: dict[tuple[int, int], str] = {
    (0, 0): "a plain number",
    (1, 0): "a time (s)",
    (-1, 0): "a frequency (Hz)",
    (0, 1): "an angle (rad)",
    (-1, 1): "an angular velocity (rad/s)",
    (-2, 1): "an angular acceleration (rad/s^2)",
    (-2, 0): "a quantity in 1/s^2",
    (2, 0): "a quantity in s^2",
}

#: unit name -> (factor to SI, dimension)
UNITS: dict[str, tuple[float, Dimension]] = {
    "s": (1.0, TIME),
    "ms": (1e-3, TIME),
    "Hz": (1.0, FREQUENCY),
    "rad": (1.0, ANGLE),
    "deg": (math.pi / 180.0, ANGLE),
}

# The same shapes as the UNIT terminal of grammar/dmdl.lark: "u", "u^p", "u/v", "u/v^p".
_UNIT_RE = re.compile(r"^([A-Za-z]+)(?:\^(-?[0-9]+))?(?:/([A-Za-z]+)(?:\^([0-9]+))?)?$")


#: the largest exponent a unit may carry (``s^12``, ``rad/s^12``): far beyond any physical use
#: (the language needs at most ``s^2``), and small enough that every unit factor is a finite,
#: nonzero float (``ms^-400`` would overflow, ``s/ms^400`` underflow to 0)
MAX_UNIT_EXPONENT = 12


class UnitSyntaxError(ValueError):
    """A unit text that is not a known unit (the parser turns it into a located diagnostic).

    ``code`` is the diagnostic's code: ``unknown-unit``, or ``bad-unit`` for a known unit with an
    exponent beyond :data:`MAX_UNIT_EXPONENT`."""

    def __init__(self, message: str, code: str = "unknown-unit"):
        super().__init__(message)
        self.code = code


def _exponent(digits: str, text: str) -> int:
    """The exponent written ``digits`` (``"2"``, ``"-1"``), at most :data:`MAX_UNIT_EXPONENT`
    in size (the length is checked before ``int``: Python refuses to convert 4,301 digits)."""
    body = digits.lstrip("-").lstrip("0") or "0"
    p = int(body) if len(body) <= 3 else MAX_UNIT_EXPONENT + 1
    if p > MAX_UNIT_EXPONENT:
        raise UnitSyntaxError(f"the exponent of the unit {_clip(text)} is too large (at most "
                              f"{MAX_UNIT_EXPONENT} in size)", "bad-unit")
    return -p if digits.startswith("-") else p


def _clip(text: str, n: int = 40) -> str:
    return repr(text) if len(text) <= n else repr(text[:n]) + "..."


def parse_unit(text: str) -> tuple[float, Dimension]:
    """The factor to SI and the dimension of a unit text such as ``"rad/s^2"`` or ``"ms"``.

    >>> parse_unit("deg")[1] == ANGLE
    True
    """
    m = _UNIT_RE.match(text)
    if m is None:
        raise UnitSyntaxError(f"malformed unit {_clip(text)}")
    num, p_num, den, p_den = m.groups()
    factor, dim = _lookup(num)
    if p_num is not None:
        p = _exponent(p_num, text)
        factor, dim = factor**p, dim**p
    if den is not None:
        f2, d2 = _lookup(den)
        p = _exponent(p_den, text) if p_den is not None else 1
        factor, dim = factor / f2**p, dim / d2**p
    return factor, dim


def _lookup(name: str) -> tuple[float, Dimension]:
    try:
        return UNITS[name]
    except KeyError:
        raise UnitSyntaxError(f"unknown unit {name!r} (units: {', '.join(UNITS)})") from None
