"""Compile trigger expressions (``theta2 > 0.5``, ``energy >= 0.98``, ``abs(u) < 1``) into
fast closures over the guard context, without Python ``eval``.

Names: the plant's state names (the measured state), its input names (the held input), ``t``
(time since the atom began, s), ``energy`` (the link energy of Section 4.2, where the plant has
one), ``pi``.  Functions: abs, sin, cos, sqrt, wrap (to ``[-pi, pi)``).  Numbers may carry
units (converted to SI).  Unknown names raise :class:`CompileError` with did-you-mean.

The arithmetic is total: an overflow is +-inf (a comparison with it is simply true or false),
and a value that is undefined at a sample (the square root or a non-integer power of a negative
number, the sine of an infinite value, a division by zero, inf - inf) raises
:class:`~dmdl.automaton.guards.GuardError`, which the executor turns into a clean fault
(kind ``trigger``).  A part of a trigger that depends on no state is evaluated at check time,
so ``theta1 >= 1e308^2`` or ``t > 1/0`` is a located check error, not a run-time surprise.
"""

from __future__ import annotations

__all__ = ["compile_expr", "defined", "CompileError", "RuntimeNames"]

import math
from collections.abc import Callable
from dataclasses import dataclass

from dmdl.automaton.guards import GuardContext, GuardError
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


def _defined(v: float, what: str) -> float:
    if v != v:  # NaN
        raise GuardError(f"{what} is undefined")
    return v


def _sqrt(v: float) -> float:
    if v < 0:
        raise GuardError(f"sqrt({v:.6g}) is undefined: the square root of a negative number")
    return math.sqrt(v)


def _periodic(name: str, fn: Callable[[float], float]) -> Callable[[float], float]:
    def f(v: float) -> float:
        if math.isinf(v):
            raise GuardError(f"{name}({v}) is undefined")
        return fn(v)

    return f


def _pow(a: float, b: float) -> float:
    try:
        r = a**b
    except OverflowError:
        # |a| > 1 raised to a large power: the magnitude is beyond floats
        return math.inf if a > 0 or float(b).is_integer() and b % 2 == 0 else -math.inf
    except ZeroDivisionError:
        raise GuardError(f"{a:.6g} ^ {b:.6g} is undefined: zero to a negative power") from None
    if isinstance(r, complex):
        raise GuardError(f"{a:.6g} ^ {b:.6g} is not a real number: a negative base to a non-integer power")
    return _defined(float(r), f"{a:.6g} ^ {b:.6g}")


def _div(a: float, b: float) -> float:
    if b == 0:
        raise GuardError(f"{a:.6g} / 0 is undefined: a division by zero")
    return _defined(a / b, f"{a:.6g} / {b:.6g}")


_FUNCS: dict[str, Callable[[float], float]] = {
    "abs": abs,
    "sin": _periodic("sin", math.sin),
    "cos": _periodic("cos", math.cos),
    "sqrt": _sqrt,
    "wrap": _periodic("wrap", _wrap),
}


def _free(e: ast.Expr) -> bool:
    """True when ``e`` depends on the state, the input, the time or the energy."""
    if isinstance(e, ast.Name):
        return e.id != "pi"
    if isinstance(e, ast.UnaryOp):
        return _free(e.operand)
    if isinstance(e, ast.BinOp):
        return _free(e.left) or _free(e.right)
    if isinstance(e, ast.Call):
        return any(_free(a) for a in e.args)
    return False


_NO_CONTEXT = GuardContext(0.0, None, None)  # type: ignore[arg-type]  # a constant reads no context


def defined(fn: Fn, text: str) -> Fn:
    """``fn`` that raises :class:`GuardError` naming the trigger ``text`` where its value is NaN
    (``inf - inf``, ``0 * inf``): a guard that cannot tell whether it fires."""

    def checked(c: GuardContext) -> float:
        v = fn(c)
        if v != v:
            raise GuardError(f"the trigger `{text}` is undefined (NaN) at this state")
        return v

    return checked


def compile_expr(e: ast.Expr, names: RuntimeNames) -> Fn:
    """A closure computing ``e`` from a :class:`GuardContext`.

    A part that depends on no state is evaluated now; one that is undefined or not finite
    (``1e308^2``, ``1/0``, ``sqrt(-1)``) is a :class:`CompileError` located at that part
    (code ``bad-number``).
    """
    fn = _compile(e, names)
    if not isinstance(e, ast.Number) and not _free(e):
        try:
            v = float(fn(_NO_CONTEXT))
        except GuardError as exc:
            raise CompileError("bad-number", f"this part of the trigger is undefined: {exc}", e.span,
                               "a trigger compares finite numbers") from None
        if not math.isfinite(v):
            raise CompileError("bad-number", f"this part of the trigger is not finite (it evaluates to {v})",
                               e.span, "a trigger compares finite numbers")
        return _constant(v)
    return fn


def _compile(e: ast.Expr, names: RuntimeNames) -> Fn:
    # sub-expressions go through compile_expr, so each constant part is folded and checked
    if isinstance(e, ast.Number):
        value = e.value
        if e.unit is not None:
            try:
                factor, _ = parse_unit(e.unit)
            except UnitSyntaxError as exc:
                raise CompileError("unknown-unit", str(exc), e.span) from None
            value *= factor
        if not math.isfinite(value):
            raise CompileError("bad-number", f"this number is not finite ({value})", e.span,
                               "a trigger compares finite numbers")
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
            return lambda c: _div(a(c), b(c))
        if op == "^":
            return lambda c: _pow(a(c), b(c))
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
