"""Compile trigger expressions (``theta2 > 0.5``, ``energy >= 0.98``, ``abs(u) < 1``) into
fast closures over the guard context, without Python ``eval``.

Names: the plant's state names (the measured state), its input names (the held input), ``t``
(time since the atom began, s), ``energy`` (the link energy of Section 4.2, where the plant has
one), ``pi``.  Functions: abs, sin, cos, sqrt, wrap (to ``[-pi, pi)``).  Numbers may carry
units (converted to SI).  Unknown names raise :class:`CompileError` with did-you-mean.
"""

from __future__ import annotations

__all__ = ["compile_expr", "CompileError", "RuntimeNames"]

import math
from collections.abc import Callable
from dataclasses import dataclass

from dmdl.automaton.guards import GuardContext
from dmdl.errors import did_you_mean
from dmdl.parser import ast
from dmdl.parser.units import UnitSyntaxError, parse_unit

Fn = Callable[[GuardContext], float]


class CompileError(Exception):
    """A trigger expression that cannot be compiled; carries the span and a hint."""

    def __init__(self, code: str, message: str, span: ast.Span, hint: str | None = None):
        super().__init__(message)
        self.code, self.message, self.span, self.hint = code, message, span, hint


@dataclass
class RuntimeNames:
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    energy: Callable[[object], float] | None


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# closures over one value each (typed: mypy cannot infer a lambda with default arguments)
def _constant(v: float) -> Fn:
    return lambda c: v


def _state(i: int) -> Fn:
    return lambda c: float(c.x[i])


def _input(i: int) -> Fn:
    return lambda c: float(c.u[i])


_FUNCS: dict[str, Callable[[float], float]] = {
    "abs": abs,
    "sin": math.sin,
    "cos": math.cos,
    "sqrt": lambda v: math.sqrt(v) if v >= 0 else math.nan,
    "wrap": _wrap,
}


def compile_expr(e: ast.Expr, names: RuntimeNames) -> Fn:
    """A closure computing ``e`` from a :class:`GuardContext`."""
    if isinstance(e, ast.Number):
        value = e.value
        if e.unit is not None:
            try:
                factor, _ = parse_unit(e.unit)
            except UnitSyntaxError as exc:
                raise CompileError("unknown-unit", str(exc), e.span) from None
            value *= factor
        return _constant(value)
    if isinstance(e, ast.Name):
        n = e.id
        if n in names.states:
            return _state(names.states.index(n))
        if n in names.inputs:
            return _input(names.inputs.index(n))
        if n == "t":
            return lambda c: c.t_mode
        if n == "pi":
            return lambda c: math.pi
        if n == "energy":
            if names.energy is None:
                raise CompileError("no-energy", "this plant has no link energy to compare", e.span,
                                   "energy is defined for cart_pendulum and rotary_pendulum (Section 4.2)")
            en = names.energy
            return lambda c: float(en(c.x))
        valid = [*names.states, *names.inputs, "t", "pi"] + (["energy"] if names.energy else [])
        guess = did_you_mean(n, valid)
        raise CompileError("unknown-name", f"unknown name {n!r} in a trigger", e.span,
                           f"did you mean {guess!r}?" if guess else f"names here: {', '.join(valid)}")
    if isinstance(e, ast.UnaryOp):
        f = compile_expr(e.operand, names)
        return (lambda c: -f(c)) if e.op == "-" else f
    if isinstance(e, ast.BinOp):
        a, b = compile_expr(e.left, names), compile_expr(e.right, names)
        op = e.op
        if op == "+":
            return lambda c: a(c) + b(c)
        if op == "-":
            return lambda c: a(c) - b(c)
        if op == "*":
            return lambda c: a(c) * b(c)
        if op == "/":
            return lambda c: (a(c) / bv) if (bv := b(c)) != 0 else math.nan
        if op == "^":
            return lambda c: a(c) ** b(c)
        raise CompileError("bad-operator", f"unknown operator {op!r}", e.span)
    if isinstance(e, ast.Call):
        fname = e.func.id
        if fname not in _FUNCS:
            guess = did_you_mean(fname, _FUNCS)
            raise CompileError("unknown-function", f"unknown function {fname!r} in a trigger", e.span,
                               f"did you mean {guess!r}?" if guess else f"functions: {', '.join(_FUNCS)}")
        if len(e.args) != 1:
            raise CompileError("bad-arguments", f"{fname} takes one argument, got {len(e.args)}", e.span)
        fn, arg = _FUNCS[fname], compile_expr(e.args[0], names)
        return lambda c: fn(arg(c))
    raise CompileError("not-scalar", "a trigger compares scalars: vectors and matrices are not allowed here",
                       e.span, "compare one state at a time, e.g. `theta2 > 0.1`")
