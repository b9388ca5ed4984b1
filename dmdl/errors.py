"""The one error hierarchy of dmdl.

Every error a user can cause derives from :class:`DmdlError` and also from the built-in
that fits it, so ``except ValueError`` in user code keeps working.  Messages say what was
expected and what came (python-control's style): "expected x of shape (4,) or (N, 4), got (3,)".
"""

from __future__ import annotations

__all__ = [
    "DmdlError",
    "ParameterError",
    "ShapeError",
    "UnknownNameError",
    "ControlDesignError",
    "ScriptError",
    "PlantFault",
    "LinkError",
    "did_you_mean",
    "positive",
    "plural",
]

import math
from collections.abc import Iterable


class DmdlError(Exception):
    """Root of every dmdl error.

    ``code`` is the stable diagnostic code the checker reports for it (``bad-parameter``,
    ``not-stabilisable``...; docs/language.md lists them) and ``param`` the controller or plant
    parameter at fault, when there is one.  Both are keyword-only, so that a subclass keeps the
    built-in's signature; the checker uses them instead of reading the message.
    """

    #: the default diagnostic code of the class (a subclass sets its own)
    default_code = "error"

    def __init__(self, *args: object, code: str | None = None, param: str | None = None) -> None:
        super().__init__(*args)
        self.code = code or self.default_code
        self.param = param


class ParameterError(DmdlError, ValueError):
    """A parameter is missing, non-finite, out of range or of the wrong kind."""

    default_code = "bad-parameter"


class ShapeError(DmdlError, ValueError):
    """An array has the wrong shape."""

    default_code = "wrong-shape"


class UnknownNameError(DmdlError, ValueError):
    """A name (plant, parameter, controller, point...) that is not known.

    Parameters
    ----------
    kind : what was looked up ("plant", "parameter of pendulum", ...)
    name : the name that came
    valid : the names that would have been accepted
    """

    default_code = "unknown-name"

    def __init__(self, kind: str, name: str, valid: Iterable[str]):
        self.kind = kind
        self.name = name
        self.valid = sorted(valid)
        msg = f"unknown {kind} {name!r}"
        hint = did_you_mean(name, self.valid)
        if hint:
            msg += f"; did you mean {hint!r}?"
        if self.valid:
            msg += f" (valid: {', '.join(self.valid)})"
        super().__init__(msg)


class ControlDesignError(DmdlError, ValueError):
    """A design that cannot be carried out: a pair that is not stabilisable, an empty region..."""

    default_code = "design-failed"


class ScriptError(DmdlError, ValueError):
    """An error in a choreography script, located in its source (see :mod:`dmdl.parser`)."""


class PlantFault(DmdlError, RuntimeError):
    """A plant backend stopped for a reason outside the script (divergence, NaN, link loss)."""


class LinkError(DmdlError, OSError):
    """The serial link to a rig failed (cannot open, no answer, hang-up, protocol violation)."""


def did_you_mean(name: str, candidates: Iterable[str]) -> str | None:
    """The closest candidate to ``name`` by edit similarity, or None if none is close."""
    import difflib  # only when a name is wrong: not on every start

    matches = difflib.get_close_matches(name, list(candidates), n=1, cutoff=0.6)
    return matches[0] if matches else None


def plural(n: int, noun: str, nouns: str | None = None) -> str:
    """``n`` and the noun, singular for exactly one: ``plural(1, "atom use")`` is "1 atom use",
    ``plural(3, "entry", "entries")`` is "3 entries" (the plural defaults to ``noun + "s"``)."""
    return f"{n} {noun if n == 1 else (nouns if nouns is not None else noun + 's')}"


def positive(name: str, value: object) -> float:
    """``value`` as a finite float > 0, or a :class:`ParameterError` naming ``name``."""
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ParameterError(f"{name}: expected a real number > 0, got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ParameterError(f"{name}: expected a finite number > 0, got {v}")
    return v
