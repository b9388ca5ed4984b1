"""Build the syntax tree while Lark parses (an inline transformer: no parse tree in between).

Lark runs the parser with ``keep_all_tokens=True``, so every callback below sees the keyword and
bracket tokens of its rule: spans start at the keyword and end at the closing bracket.  The
callbacks never raise (Lark's ``match_examples`` re-parses fragments through them): problems
that are syntax but not grammar (a positional controller parameter, an unknown atom kind) are
collected in :attr:`AstBuilder.diagnostics` and reported after the parse.
"""

from __future__ import annotations

__all__ = ["AstBuilder", "Tok", "token_span"]

from dataclasses import replace
from typing import TYPE_CHECKING, Any, cast

from dmdl.errors import did_you_mean
from dmdl.parser import ast
from dmdl.parser.ast import Span
from dmdl.parser.diagnostics import Diagnostic

if TYPE_CHECKING:
    from lark import Token

ATOM_KINDS = ("hold", "move", "turn", "circle", "affine")
AFFINE_PARAMS = ("u", "K", "d", "y")


class Tok:
    """A token: the attributes of ``lark.Token`` that the AST builder reads."""

    __slots__ = ("type", "value", "line", "column", "end_line", "end_column", "start_pos", "end_pos")

    def __init__(self, type: str, value: str, line: int, column: int, end_line: int, end_column: int,
                 start_pos: int, end_pos: int):
        self.type = type
        self.value = value
        self.line = line
        self.column = column
        self.end_line = end_line
        self.end_column = end_column
        self.start_pos = start_pos
        self.end_pos = end_pos

    def __repr__(self) -> str:
        return f"Tok({self.type}, {self.value!r}, {self.line}:{self.column})"

    def __str__(self) -> str:
        return self.value


#: The token types the callbacks meet: the fast path's :class:`Tok`, and ``lark.Token`` once
#: Lark parses (:func:`dmdl.parser.loader.get_parser` adds it: lark is not imported before).
_TOKENS: tuple[type, ...] = (Tok,)


def register_token_type(cls: type) -> None:
    """Let the callbacks treat ``cls`` (``lark.Token``) as a token."""
    global _TOKENS
    if cls not in _TOKENS:
        _TOKENS = (*_TOKENS, cls)


def token_span(file: str, tok: Token | Tok) -> Span:
    """The span of one token."""
    t = cast(Tok, tok)  # a lexed token has its position (lark's Token types it Optional)
    return Span(file, t.line, t.column, t.end_line, t.end_column, t.start_pos, t.end_pos)


class _Pos:
    """A positional argument where only keyword arguments belong (reported after the parse)."""

    __slots__ = ("value",)

    def __init__(self, value: ast.Expr):
        self.value = value


class _Args:
    """The inside of ``( ... )`` after a controller or plant name."""

    __slots__ = ("items", "span")

    def __init__(self, items: list[Any], span: Span):
        self.items = items
        self.span = span


class _Clause:
    """``rate ...`` / ``start at ...`` / ``input ...`` inside a plant declaration."""

    __slots__ = ("kind", "value", "span")

    def __init__(self, kind: str, value: Any, span: Span):
        self.kind = kind
        self.value = value
        self.span = span


class _Body:
    """An atom's body before the atom's name and modifiers are known."""

    __slots__ = ("kind", "fields", "span", "head")

    def __init__(self, kind: str, fields: tuple[Any, ...], span: Span, head: ast.Name | None = None):
        self.kind = kind
        self.fields = fields
        self.span = span
        self.head = head


class _Until:
    __slots__ = ("trigger", "span")

    def __init__(self, trigger: ast.Trigger, span: Span):
        self.trigger = trigger
        self.span = span


class _Paren:
    """A parenthesised sequence item: ``(balance for 2 s)`` keeps its duration in a run line."""

    __slots__ = ("item", "span")

    def __init__(self, item: Any, span: Span):
        self.item = item
        self.span = span


def _unparen(item: Any) -> ast.Item:
    while isinstance(item, _Paren):
        item = item.item
    return item  # type: ignore[no-any-return]


class AstBuilder:
    """Lark callbacks: one method per rule (or alias) of grammar/dmdl.lark.

    ``file`` is set by the parser before each parse (under its lock); spans name it.  A plain
    class, not a ``lark.Transformer``: the fast path runs without importing lark, and Lark's
    inline transformer needs only the methods (a rule without one becomes a ``Tree``, as
    ``Transformer.__default__`` would make it).
    """

    def __init__(self) -> None:
        self.file = "<string>"
        self.diagnostics: list[Diagnostic] = []

    # -- helpers
    def _span(self, first: Any, last: Any) -> Span:
        # the hot path of the parser: no intermediate Span for tokens (and no cast: a token and
        # a Span have the same position fields, which lark's Token types as Optional)
        a: Any = first if type(first) is Tok or isinstance(first, _TOKENS) else first.span
        b: Any = last if type(last) is Tok or isinstance(last, _TOKENS) else last.span
        return Span(self.file, a.line, a.column, b.end_line, b.end_column, a.start_pos, b.end_pos)

    def _sp(self, x: Any) -> Span:
        if isinstance(x, _TOKENS):
            t = cast(Tok, x)  # a lexed token has its position (lark's Token types it Optional)
            return Span(self.file, t.line, t.column, t.end_line, t.end_column, t.start_pos, t.end_pos)
        return x.span  # type: ignore[no-any-return]

    def _name(self, tok: Token | Tok) -> ast.Name:
        t = cast(Tok, tok)  # a lexed token has its position (lark's Token types it Optional)
        return ast.Name(Span(self.file, t.line, t.column, t.end_line, t.end_column,
                             t.start_pos, t.end_pos), t.value)

    def _kwargs(self, args: _Args | None, owner: str) -> tuple[ast.Kwarg, ...]:
        if args is None:
            return ()
        out: list[ast.Kwarg] = []
        seen: dict[str, ast.Kwarg] = {}
        for it in args.items:
            if isinstance(it, _Pos):
                self.diagnostics.append(Diagnostic(
                    "positional-parameter",
                    f"the parameters of {owner} are named: expected `name = value`",
                    it.value.span,
                    "write e.g. `lqr(Q = diag(1, 1, 10, 1), R = 1)`",
                ))
                continue
            first = seen.get(it.name.id)
            if first is not None:
                self.diagnostics.append(Diagnostic(
                    "duplicate-parameter", f"parameter `{it.name.id}` given twice", it.name.span,
                    "keep one of them", ((first.name.span, "first given here"),),
                ))
            else:
                seen[it.name.id] = it
            out.append(it)
        return tuple(out)

    # -- top level
    def start(self, c: list[Any]) -> list[Any]:
        return c

    def plant_decl(self, c: list[Any]) -> ast.PlantDecl:
        name = self._name(c[1])
        args: _Args | None = None
        inputs: list[ast.InputBound] = []
        rate: ast.Expr | None = None
        start: ast.Name | ast.StateLiteral | None = None
        first: dict[str, _Clause] = {}
        for x in c[2:]:
            if isinstance(x, _Args):
                args = x
                continue
            assert isinstance(x, _Clause)
            if x.kind in ("rate", "start"):
                prev = first.get(x.kind)
                if prev is not None:
                    self.diagnostics.append(Diagnostic(
                        f"duplicate-{x.kind}", f"the plant's `{x.kind}` is given twice", x.span,
                        "keep one of them", ((prev.span, "first given here"),)))
                    continue
                first[x.kind] = x
            if x.kind == "input":
                inputs.extend(x.value)
            elif x.kind == "rate":
                rate = x.value
            else:
                start = x.value
        return ast.PlantDecl(self._span(c[0], c[-1]), name, self._kwargs(args, f"plant `{name.id}`"),
                             tuple(inputs), rate, start)

    def input_clause(self, c: list[Any]) -> _Clause:
        return _Clause("input", [x for x in c[1:] if isinstance(x, ast.InputBound)], self._span(c[0], c[-1]))

    def input_bound(self, c: list[Any]) -> ast.InputBound:
        return ast.InputBound(self._span(c[0], c[-1]), self._name(c[1]), c[4])

    def rate_clause(self, c: list[Any]) -> _Clause:
        return _Clause("rate", c[1], self._span(c[0], c[-1]))

    def start_clause(self, c: list[Any]) -> _Clause:
        target = c[2]
        value = self._name(cast(Tok, target)) if isinstance(target, _TOKENS) else target
        return _Clause("start", value, self._span(c[0], c[-1]))

    def point_decl(self, c: list[Any]) -> ast.PointDecl:
        return ast.PointDecl(self._span(c[0], c[-1]), self._name(c[1]), c[3])

    def state(self, c: list[Any]) -> ast.StateLiteral:
        return ast.StateLiteral(self._span(c[0], c[-1]), tuple(x for x in c if isinstance(x, ast.Coord)))

    def coord(self, c: list[Any]) -> ast.Coord:
        return ast.Coord(self._span(c[0], c[-1]), self._name(c[0]), c[2])

    def orbit_decl(self, c: list[Any]) -> ast.OrbitDecl:
        around = self._name(c[5]) if len(c) > 5 else None
        return ast.OrbitDecl(self._span(c[0], c[-1]), self._name(c[1]), c[3], around)

    # -- atoms
    def atom_decl(self, c: list[Any]) -> ast.Atom:
        span = self._span(c[0], c[-1])
        name = self._name(c[1])
        body: _Body = c[3]
        duration: ast.Duration | None = None
        until: ast.Trigger | None = None
        for m in c[4:]:
            if isinstance(m, ast.Duration):
                duration = m
            else:
                until = m.trigger
        f = body.fields
        if body.kind == "hold":
            return ast.HoldAtom(span, name, f[0], f[1], duration, until)
        if body.kind == "move":
            return ast.MoveAtom(span, name, f[0], f[1], f[2], duration, until)
        if body.kind == "turn":
            return ast.TurnAtom(span, name, f[0], f[1], f[2], duration, until)
        if body.kind == "circle":
            return ast.CircleAtom(span, name, f[0], f[1], duration, until)
        return self._affine(span, name, body, duration, until)

    def _affine(self, span: Span, name: ast.Name, body: _Body, duration: ast.Duration | None,
                until: ast.Trigger | None) -> ast.AffineAtom:
        call: ast.ControllerCall = body.fields[0]
        head = call.name
        if head.id != "affine":
            guess = did_you_mean(head.id, ATOM_KINDS)
            self.diagnostics.append(Diagnostic(
                "unknown-atom-kind",
                f"expected an atom kind (hold, move, turn, circle or affine(...)), got `{head.id}`",
                head.span,
                f"did you mean `{guess}`?" if guess else
                "write e.g. `hold down with lqr(...)` or `affine(u = [1], K = [[0, 0]], d = [0, 0])`",
            ))
        u = k = d = None
        output: tuple[ast.Name, ...] | None = None
        for kw in call.kwargs:
            key = kw.name.id
            if key == "u":
                u = kw.value
            elif key == "K":
                k = kw.value
            elif key == "d":
                d = kw.value
            elif key == "y":
                output = self._output_map(kw.value)
            else:
                guess = did_you_mean(key, AFFINE_PARAMS)
                self.diagnostics.append(Diagnostic(
                    "unknown-parameter",
                    f"an affine atom takes u, K, d and y, got `{key}`", kw.name.span,
                    f"did you mean `{guess}`?" if guess else
                    "v = u + K (y - d) (thesis Section 2.1): u (m), K (m x p), d (p), y = (names)",
                ))
        return ast.AffineAtom(span, name, call, u, k, d, output, duration, until)

    def _output_map(self, value: ast.Expr) -> tuple[ast.Name, ...] | None:
        items: tuple[Any, ...]
        if isinstance(value, ast.Name):
            items = (value,)
        elif isinstance(value, (ast.Tuple, ast.Vector)):
            items = value.items
        else:
            items = (value,)
        names = [x for x in items if isinstance(x, ast.Name)]
        bad = [x for x in items if not isinstance(x, ast.Name)]
        if bad or not items:
            self.diagnostics.append(Diagnostic(
                "bad-output-map", "the output map y of an affine atom is a list of state names",
                bad[0].span if bad else value.span, "write `y = (theta1, theta2)`"))
            return None
        return tuple(names)

    def hold(self, c: list[Any]) -> _Body:
        return _Body("hold", (self._name(c[1]), c[3]), self._span(c[0], c[-1]))

    def move(self, c: list[Any]) -> _Body:
        return _Body("move", (self._name(c[1]), self._name(c[3]), c[5]), self._span(c[0], c[-1]))

    def turn(self, c: list[Any]) -> _Body:
        # turn EXPR [times] at NAME with CONTROLLER
        count = c[1]
        point = self._name(c[-3])
        return _Body("turn", (count, point, c[-1]), self._span(c[0], c[-1]))

    def circle(self, c: list[Any]) -> _Body:
        return _Body("circle", (self._name(c[1]), c[3]), self._span(c[0], c[-1]))

    def affine(self, c: list[Any]) -> _Body:
        head = self._name(c[0])
        args: _Args = c[1]
        call = ast.ControllerCall(self._span(c[0], c[1]), head, self._kwargs(args, "an affine atom"))
        return _Body("affine", (call,), call.span, head)

    def for_clause(self, c: list[Any]) -> ast.Duration:
        return ast.Duration(self._span(c[0], c[-1]), c[1])

    def until_clause(self, c: list[Any]) -> _Until:
        return _Until(c[1], self._span(c[0], c[-1]))

    def controller(self, c: list[Any]) -> ast.ControllerCall:
        name = self._name(c[0])
        args = c[1] if len(c) > 1 else None
        return ast.ControllerCall(self._span(c[0], c[-1]), name, self._kwargs(args, f"`{name.id}`"))

    def arglist(self, c: list[Any]) -> _Args:
        return _Args([x for x in c[1:-1] if not isinstance(x, _TOKENS)], self._span(c[0], c[-1]))

    def kwarg(self, c: list[Any]) -> ast.Kwarg:
        return ast.Kwarg(self._span(c[0], c[-1]), self._name(c[0]), c[2])

    def posarg(self, c: list[Any]) -> _Pos:
        return _Pos(c[0])

    # -- composition
    def choreo_decl(self, c: list[Any]) -> ast.ChoreographyDecl:
        items = tuple(_unparen(x) for x in c[3])
        return ast.ChoreographyDecl(self._span(c[0], c[3][-1]), self._name(c[1]), items)

    def run_decl(self, c: list[Any]) -> ast.RunDecl:
        raw: list[Any] = c[1]
        duration: ast.Duration | None = None
        last = raw[-1]
        # A `for` after the last item of a run line limits the whole run (RunDecl docstring);
        # a parenthesised last item keeps its own.
        if not isinstance(last, _Paren) and last.duration is not None:
            duration = last.duration
            trimmed = (replace(last, duration=None, span=last.name.span) if isinstance(last, ast.AtomRef)
                       else replace(last, duration=None))
            raw = [*raw[:-1], trimmed]
        items = tuple(_unparen(x) for x in raw)
        return ast.RunDecl(self._span(c[0], c[1][-1]), items, duration)

    def sequence(self, c: list[Any]) -> list[Any]:
        return [x for x in c if not isinstance(x, _TOKENS)]

    def ref(self, c: list[Any]) -> ast.AtomRef:
        return ast.AtomRef(self._span(c[0], c[-1]), self._name(c[0]), c[1] if len(c) > 1 else None)

    def paren_item(self, c: list[Any]) -> _Paren:
        return _Paren(c[1], self._span(c[0], c[-1]))

    def repeat(self, c: list[Any]) -> ast.Repeat:
        count = self._number_tok(c[1], None)
        duration = c[-1] if isinstance(c[-1], ast.Duration) else None
        seq = next(x for x in c if isinstance(x, list))
        items = tuple(_unparen(x) for x in seq)
        return ast.Repeat(self._span(c[0], c[-1]), count, items, duration)

    # -- triggers
    def or_t(self, c: list[Any]) -> ast.Or:
        ops = tuple(x for x in c if not isinstance(x, _TOKENS))
        return ast.Or(self._span(c[0], c[-1]), ops)

    def and_t(self, c: list[Any]) -> ast.And:
        ops = tuple(x for x in c if not isinstance(x, _TOKENS))
        return ast.And(self._span(c[0], c[-1]), ops)

    def not_t(self, c: list[Any]) -> ast.Not:
        return ast.Not(self._span(c[0], c[-1]), c[1])

    def after(self, c: list[Any]) -> ast.After:
        return ast.After(self._span(c[0], c[-1]), c[1])

    def compare(self, c: list[Any]) -> ast.Compare:
        return ast.Compare(self._span(c[0], c[-1]), c[1].value, c[0], c[2])  # type: ignore[arg-type]

    def cmp_op(self, c: list[Any]) -> Token:
        return c[0]  # type: ignore[no-any-return]

    def direction(self, c: list[Any]) -> Token:
        return c[0]  # type: ignore[no-any-return]

    def crosses(self, c: list[Any]) -> ast.Crosses:
        direction = c[3].value if len(c) > 3 else None
        return ast.Crosses(self._span(c[0], c[-1]), self._name(c[0]), c[2], direction)  # type: ignore[arg-type]

    def in_roa(self, c: list[Any]) -> ast.InRoa:
        return ast.InRoa(self._span(c[0], c[-1]), self._name(c[3]))

    def near(self, c: list[Any]) -> ast.Near:
        return ast.Near(self._span(c[0], c[-1]), self._name(c[1]), c[3])

    def paren_t(self, c: list[Any]) -> ast.Trigger:
        return replace(c[1], span=self._span(c[0], c[-1]))  # type: ignore[no-any-return]

    # -- expressions
    def _number_tok(self, tok: Token, unit: Token | None) -> ast.Number:
        span = self._span(tok, unit if unit is not None else tok)
        return ast.Number(span, float(tok.value), unit.value if unit is not None else None, tok.value)

    def number(self, c: list[Any]) -> ast.Number:
        return self._number_tok(c[0], c[1] if len(c) > 1 else None)

    def name(self, c: list[Any]) -> ast.Name:
        return self._name(c[0])

    def binop(self, c: list[Any]) -> ast.BinOp:
        a, op, b = c
        sa, sb = a.span, b.span
        return ast.BinOp(Span(self.file, sa.line, sa.column, sb.end_line, sb.end_column, sa.start_pos,
                              sb.end_pos), op.value, a, b)

    def unary(self, c: list[Any]) -> ast.UnaryOp:
        return ast.UnaryOp(self._span(c[0], c[1]), c[0].value, c[1])

    def call(self, c: list[Any]) -> ast.Call:
        args = tuple(x for x in c[2:-1] if not isinstance(x, _TOKENS))
        return ast.Call(self._span(c[0], c[-1]), self._name(c[0]), args)

    def paren(self, c: list[Any]) -> ast.Expr:
        return replace(c[1], span=self._span(c[0], c[-1]))  # type: ignore[no-any-return]

    def tuple(self, c: list[Any]) -> ast.Tuple:
        return ast.Tuple(self._span(c[0], c[-1]), tuple(x for x in c[1:-1] if not isinstance(x, _TOKENS)))

    def vector(self, c: list[Any]) -> ast.Vector | ast.Matrix:
        items = tuple(x for x in c[1:-1] if not isinstance(x, _TOKENS))
        span = self._span(c[0], c[-1])
        if items and all(isinstance(x, ast.Vector) for x in items):
            return ast.Matrix(span, tuple(x.items for x in items), tuple(x.span for x in items))
        return ast.Vector(span, items)
