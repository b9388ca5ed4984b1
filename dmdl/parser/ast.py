"""The syntax tree of a choreography script: frozen dataclasses, each with its source span.

The tree is what the parser saw, not yet what it means: names are not resolved (beyond telling
a choreography's name from an atom's), expressions are not evaluated, duplicates are kept (the
checker reports them, with both places).  The language follows the thesis's Chapter 2:

* MDL (Section 2.1, Brockett): an atom ``(u, k, T)``; the affine atom ``v = u + K (y - d)``
  held for ``T`` (:class:`AffineAtom`);
* MDLe (Manikonda et al. 1998): the atom ``(u, k, xi, T)`` ends at ``T`` or when the trigger
  ``xi: Y -> {0, 1}`` fires (``until`` on any atom, :data:`Trigger`);
* DMDL (Section 2.2, Def. 2.2.1/2.2.2, Fig. 2.3): atoms are classes of trajectory segments between
  stationary points: stay at ``p_i`` (:class:`HoldAtom`), change from ``p_i`` to ``p_j``
  (:class:`MoveAtom`), circle a periodic orbit (:class:`CircleAtom`), and the pulse-train turns of
  Section 2.3 (Def. 2.3.1/2.3.2) from ``P`` to ``P + 2 pi n`` (:class:`TurnAtom`).
"""

from __future__ import annotations

__all__ = [
    "Span",
    "Node",
    # expressions
    "Number",
    "Name",
    "BinOp",
    "UnaryOp",
    "Call",
    "Vector",
    "Matrix",
    "Tuple",
    "Expr",
    # declarations
    "Kwarg",
    "ControllerCall",
    "StateLiteral",
    "Coord",
    "InputBound",
    "PlantDecl",
    "PointDecl",
    "OrbitDecl",
    "Duration",
    # triggers
    "After",
    "Compare",
    "Crosses",
    "InRoa",
    "Near",
    "And",
    "Or",
    "Not",
    "Trigger",
    # atoms
    "HoldAtom",
    "MoveAtom",
    "TurnAtom",
    "CircleAtom",
    "AffineAtom",
    "Atom",
    # composition
    "AtomRef",
    "ChoreoRef",
    "Repeat",
    "Item",
    "ChoreographyDecl",
    "RunDecl",
    "Declaration",
    "Script",
]

from dataclasses import dataclass, fields
from typing import Any, Literal, Union

# The nodes are frozen, slotted dataclasses.  Their __eq__, __hash__ and __repr__ are the
# dataclass ones written once here (on Span and Node) rather than generated for each of the 38
# classes: generating them costs ~10 ms at every start of dmdl, the same semantics cost nothing.
_FIELDS: dict[type, tuple[str, ...]] = {}


def _names(cls: type) -> tuple[str, ...]:
    names = _FIELDS.get(cls)
    if names is None:
        names = _FIELDS[cls] = tuple(f.name for f in fields(cls))  # type: ignore[arg-type]
    return names


class _DataclassMethods:
    """``__eq__``, ``__hash__`` and ``__repr__`` exactly as ``@dataclass(frozen=True)`` makes
    them: fields compared and hashed as a tuple, in order, for the same class only."""

    __slots__ = ()

    def _astuple(self) -> tuple[Any, ...]:
        return tuple(getattr(self, n) for n in _names(type(self)))

    def __eq__(self, other: object) -> bool:
        if other.__class__ is not self.__class__:
            return NotImplemented
        return self._astuple() == other._astuple()  # type: ignore[attr-defined, no-any-return]

    def __hash__(self) -> int:
        return hash(self._astuple())

    def __repr__(self) -> str:
        inner = ", ".join(f"{n}={getattr(self, n)!r}" for n in _names(type(self)))
        return f"{type(self).__qualname__}({inner})"


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Span(_DataclassMethods):
    """Where a node stands in its source.

    Lines and columns count from 1; ``end_column`` is one past the last character (so a
    one-character token at column 5 has ``end_column == 6``); ``start_pos``/``end_pos`` are
    0-based offsets into the text, ``end_pos`` exclusive.
    """

    file: str
    line: int
    column: int
    end_line: int
    end_column: int
    start_pos: int
    end_pos: int

    def to(self, other: Span) -> Span:
        """The span from the start of ``self`` to the end of ``other``."""
        return Span(
            self.file,
            self.line,
            self.column,
            other.end_line,
            other.end_column,
            self.start_pos,
            other.end_pos,
        )

    def text(self, source: str) -> str:
        """The source text this span covers."""
        return source[self.start_pos : self.end_pos]

    def __str__(self) -> str:
        return f"{self.file}:{self.line}:{self.column}"


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Node(_DataclassMethods):
    """Base of every syntax node: it knows its :class:`Span`."""

    span: Span


# ---------------------------------------------------------------- expressions


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Number(Node):
    """A numeric literal with an optional unit written right after it: ``2 s``, ``20 rad/s^2``.

    ``text`` is the number as written; ``unit`` the unit as written (``"rad/s^2"``) or None.
    """

    value: float
    unit: str | None
    text: str


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Name(Node):
    """An identifier: a state or input coordinate, a point, an atom, ``pi``, ``energy``..."""

    id: str


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class BinOp(Node):
    """``left op right`` with ``op`` one of ``+ - * / ^``."""

    op: str
    left: Expr
    right: Expr


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class UnaryOp(Node):
    """``-x`` or ``+x``."""

    op: str
    operand: Expr


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Call(Node):
    """A function in an expression: ``diag(1, 1, 10, 1)``, ``eye(4)``, ``abs(u)``."""

    func: Name
    args: tuple[Expr, ...]


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Vector(Node):
    """``[a, b, c]``."""

    items: tuple[Expr, ...]


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Matrix(Node):
    """``[[a, b], [c, d]]``: a vector whose entries are all vectors (rows may be ragged here;
    the evaluator reports it)."""

    rows: tuple[tuple[Expr, ...], ...]
    row_spans: tuple[Span, ...]


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Tuple(Node):
    """``(a, b)``: only meaningful as the output map of an affine atom, ``y = (theta1, theta2)``."""

    items: tuple[Expr, ...]


Expr = Union[Number, Name, BinOp, UnaryOp, Call, Vector, Matrix, Tuple]


# ---------------------------------------------------------------- plant, points, orbits


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Kwarg(Node):
    """``name = value`` in a plant's or a controller's parameter list."""

    name: Name
    value: Expr


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class ControllerCall(Node):
    """A controller by name with keyword parameters: ``lqr(Q = diag(1, 1, 10, 1), R = 1)``.

    The parser accepts any identifier; the checker validates the name and the parameters.
    """

    name: Name
    kwargs: tuple[Kwarg, ...]

    def kwarg(self, key: str) -> Kwarg | None:
        """The first parameter named ``key``, or None."""
        for kw in self.kwargs:
            if kw.name.id == key:
                return kw
        return None


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Coord(Node):
    """``theta2: pi`` in a state literal."""

    name: Name
    value: Expr


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class StateLiteral(Node):
    """``{theta2: pi}``: coordinates not named are 0."""

    coords: tuple[Coord, ...]


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class InputBound(Node):
    """``|u| <= 20 rad/s^2``: the bound on one input."""

    input: Name
    bound: Expr


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class PlantDecl(Node):
    """``plant rotary_pendulum(L1 = 0.452) input |u| <= 20 rate 60 Hz start at down``.

    ``rate`` and ``start`` are None when not given; ``start`` is a point's name or a state.
    """

    name: Name
    params: tuple[Kwarg, ...]
    inputs: tuple[InputBound, ...]
    rate: Expr | None
    start: Name | StateLiteral | None


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class PointDecl(Node):
    """``point up = {theta2: 0}`` (or a full state vector ``[0, 0, 0, 0]``): a stationary point
    (the checker verifies ``f(x, 0) = 0``)."""

    name: Name
    value: StateLiteral | Expr


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class OrbitDecl(Node):
    """``orbit spin = circling(gamma = 2) around up_down``: a periodic orbit, named with the
    controller that keeps it (Section 6.2) and optionally the point it circles."""

    name: Name
    controller: ControllerCall
    around: Name | None


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Duration(Node):
    """``for 2 s``: the span covers the keyword and the value."""

    value: Expr


# ---------------------------------------------------------------- triggers


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class After(Node):
    """``after 2 s``: time elapsed since the atom began."""

    duration: Expr


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Compare(Node):
    """``theta2 > 0.5``, ``energy >= 0.98``, ``abs(u) < 1``."""

    op: Literal["<", "<=", ">", ">=", "==", "!="]
    left: Expr
    right: Expr


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Crosses(Node):
    """``theta2 crosses pi upward``: an angle passing a value, wrapping aware.

    ``direction`` is ``"upward"`` (increasing through the value), ``"downward"``, or None (either).
    """

    coord: Name
    value: Expr
    direction: Literal["upward", "downward"] | None


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class InRoa(Node):
    """``in roa(balance)``: the state entered the region of attraction of an atom's controller."""

    atom: Name


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Near(Node):
    """``near up within 0.1``: the state within a radius of a point."""

    point: Name
    radius: Expr


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class And(Node):
    """``a and b and c``."""

    operands: tuple[Trigger, ...]


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Or(Node):
    """``a or b or c``."""

    operands: tuple[Trigger, ...]


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Not(Node):
    """``not a``."""

    operand: Trigger


Trigger = Union[After, Compare, Crosses, InRoa, Near, And, Or, Not]


# ---------------------------------------------------------------- atoms


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class HoldAtom(Node):
    """``atom settle = hold down with lqr(...) [for T] [until G]``: stay at a point."""

    name: Name
    point: Name
    controller: ControllerCall
    duration: Duration | None
    until: Trigger | None


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class MoveAtom(Node):
    """``atom pump = move down -> up with swingup(...) until G``: from one stationary point to
    another (Fig. 2.3), ending on a guard."""

    name: Name
    source: Name
    target: Name
    controller: ControllerCall
    duration: Duration | None
    until: Trigger | None


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class TurnAtom(Node):
    """``atom t = turn 2 times at down with dumbbell(w = 20)``: pulse trains on the damped
    pendulum (Def. 2.3.1/2.3.2) from ``P`` to ``P + 2 pi n``."""

    name: Name
    count: Expr
    point: Name
    controller: ControllerCall
    duration: Duration | None
    until: Trigger | None


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class CircleAtom(Node):
    """``atom c = circle spin with circling(gamma = 2) [for T]``: follow a periodic orbit."""

    name: Name
    orbit: Name
    controller: ControllerCall
    duration: Duration | None
    until: Trigger | None


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class AffineAtom(Node):
    """An MDL affine atom ``v = u + K (y - d)`` for ``T`` (Section 2.1), with ``y = h(x)``:
    ``atom a = affine(u = [1, 0], K = [[0, 0], [0, 0]], d = [0, 0], y = (theta1, theta2)) for 2 s``.

    ``u``, ``K``, ``d`` are None when not written; ``output`` is None when ``y`` is not given
    (then ``y`` is the whole state).  ``call`` keeps every parameter as written.
    """

    name: Name
    call: ControllerCall
    u: Expr | None
    K: Expr | None
    d: Expr | None
    output: tuple[Name, ...] | None
    duration: Duration | None
    until: Trigger | None


Atom = Union[HoldAtom, MoveAtom, TurnAtom, CircleAtom, AffineAtom]


# ---------------------------------------------------------------- composition


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class AtomRef(Node):
    """An atom used in a sequence, with an optional per-use duration: ``settle for 2 s``."""

    name: Name
    duration: Duration | None


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class ChoreoRef(Node):
    """A named choreography used in a sequence (the name of a ``choreography`` declaration)."""

    name: Name
    duration: Duration | None


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Repeat(Node):
    """``repeat 3 (a, b)`` (``times`` optional), with an optional limit on the whole block."""

    count: Number
    items: tuple[Item, ...]
    duration: Duration | None


Item = Union[AtomRef, ChoreoRef, Repeat]


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class ChoreographyDecl(Node):
    """``choreography up_and_back = pump, balance for 3 s, drop``."""

    name: Name
    items: tuple[Item, ...]


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class RunDecl(Node):
    """``run settle, pump, balance for 10 s``: the string to execute.

    A ``for T`` after the last item of a ``run`` line limits the whole run (``duration``); to
    give the last item its own duration, parenthesise it: ``run a, (b for 2 s)``.
    """

    items: tuple[Item, ...]
    duration: Duration | None


Declaration = Union[PlantDecl, PointDecl, OrbitDecl, HoldAtom, MoveAtom, TurnAtom, CircleAtom,
                    AffineAtom, ChoreographyDecl, RunDecl]


@dataclass(frozen=True, slots=True, eq=False, repr=False)
class Script:
    """A parsed script: every declaration, in source order, duplicates kept.

    ``declarations`` is the whole list in order; the other fields sort it by kind.  ``source`` is
    the text that was parsed (for rendering diagnostics with their source lines).
    """

    plant: PlantDecl
    points: tuple[PointDecl, ...]
    orbits: tuple[OrbitDecl, ...]
    atoms: tuple[Atom, ...]
    choreographies: tuple[ChoreographyDecl, ...]
    run: RunDecl | None
    declarations: tuple[Declaration, ...]
    source: str
    filename: str
