"""The expression evaluator: syntax-tree expressions to values with a dimension.

``evaluate(expr, env)`` walks the tree itself (never Python's ``eval``) and returns a
:class:`Value`: a float, vector or matrix in SI units with its :class:`~dmdl.parser.units.Dimension`
and the span it came from.  The ``as_*`` methods take the value out in the form a place needs
(``as_time()`` for ``for 2 s``, ``as_frequency()`` for ``rate 60 Hz``, ``as_matrix(4, 4)`` for an
LQR weight) and raise :class:`ExpressionError`, located at the expression, with a hint, when it
does not fit: ``for 2 Hz`` -> "expected a time, got a frequency (Hz)".

Names are looked up in ``env`` first (the checker puts state coordinates, ``energy``, ``u``...
there), then the constant ``pi``, then the unit names (so ``2 rad / s`` written with spaces still
means 2 rad/s).  Functions: ``diag``, ``eye``, ``zeros``, ``ones``, ``abs``, ``sqrt``, ``sin``,
``cos``, ``tan``, ``exp``, ``log``.
"""

from __future__ import annotations

__all__ = ["Value", "ExpressionError", "evaluate", "FUNCTIONS", "CONSTANTS", "EnvValue"]

import math
from collections.abc import Callable, Mapping
from typing import Union

import numpy as np

from dmdl.errors import did_you_mean, plural
from dmdl.parser import ast
from dmdl.parser.ast import Span
from dmdl.parser.diagnostics import Diagnostic, ScriptErrors
from dmdl.parser.units import (
    FREQUENCY,
    MAX_UNIT_EXPONENT,
    PLAIN,
    TIME,
    UNITS,
    Dimension,
    UnitSyntaxError,
    parse_unit,
)

EnvValue = Union["Value", float, int, np.ndarray]

CONSTANTS: dict[str, float] = {"pi": math.pi}

#: the largest eye(n) / zeros(n) a script may ask for (a guard against eye(1e9))
_MAX_SIZE = 1000
#: the most entries a vector or matrix may have (written out, or made by diag/eye/zeros/ones or
#: an operation): a guard of time and memory (``diag`` of 15,000 entries would be 1.8 GB); the
#: plants have at most a few states, so no real weight comes near it
MAX_ENTRIES = 10_000


def _check_entries(n: int, what: str, span: Span | None) -> None:
    if n > MAX_ENTRIES:
        raise _fail("too-many-entries", f"{what} would have {n:,} entries, more than the {MAX_ENTRIES:,} "
                    "a value may have", span, "the plants have a few states: their weights are small matrices")


class ExpressionError(ScriptErrors):
    """An expression that cannot be evaluated, or whose value does not fit where it stands."""


def _fail(code: str, message: str, span: Span | None, hint: str | None = None) -> ExpressionError:
    if span is None:
        span = Span("<expression>", 1, 1, 1, 1, 0, 0)
    return ExpressionError([Diagnostic(code, message, span, hint)])


def _fmt(x: float) -> str:
    return f"{x:.6g}"


class Value:
    """A scalar, vector or matrix in SI units, with its dimension and its source span.

    ``data`` is a float for a scalar and a float ndarray otherwise.
    """

    __slots__ = ("data", "dim", "span")

    def __init__(self, data: float | np.ndarray, dim: Dimension = PLAIN, span: Span | None = None):
        self.data = data
        self.dim = dim
        self.span = span

    # -- shape
    @property
    def shape(self) -> tuple[int, ...]:
        """() for a scalar, (n,) for a vector, (r, c) for a matrix."""
        return () if isinstance(self.data, float) else tuple(self.data.shape)

    @property
    def is_scalar(self) -> bool:
        return isinstance(self.data, float)

    def __repr__(self) -> str:
        unit = self.dim.unit()
        body = _fmt(self.data) if isinstance(self.data, float) else np.array2string(self.data)
        return f"Value({body}{' ' + unit if unit else ''})"

    def describe(self) -> str:
        """"a frequency (Hz) 2" / "a 3-vector" / "a 2x2 matrix" for messages."""
        if isinstance(self.data, float):
            unit = self.dim.unit()
            return f"{self.dim.describe()}, {_fmt(self.data)}{' ' + unit if unit else ''}"
        if self.data.ndim == 1:
            return f"a vector of {plural(self.data.shape[0], 'entry', 'entries')}"
        return f"a {self.data.shape[0]}x{self.data.shape[1]} matrix"

    # -- conversions
    def _scalar(self, what: str, hint: str | None = None) -> float:
        if not isinstance(self.data, float):
            raise _fail("wrong-shape", f"expected {what}, got {self.describe()}", self.span, hint)
        return self.data

    def as_time(self) -> float:
        """Seconds; ``2 s``, ``500 ms``.  A plain number or a frequency is an error."""
        v = self._scalar("a time")
        if self.dim == TIME:
            return v
        if self.dim == FREQUENCY:
            hint = ("a duration is a time such as `2 s` or `500 ms`"
                    + (f"; one period of {_fmt(v)} Hz is `{_fmt(1 / v)} s`" if v else ""))
        elif self.dim.is_plain:
            hint = f"add a unit: `{_fmt(v)} s` or `{_fmt(v)} ms`"
        else:
            hint = "a duration is a time such as `2 s` or `500 ms`"
        raise _fail("wrong-dimension", f"expected a time, got {self.describe()}", self.span, hint)

    def as_frequency(self) -> float:
        """Hz; ``60 Hz``.  A time or a plain number is an error."""
        v = self._scalar("a frequency")
        if self.dim == FREQUENCY:
            return v
        if self.dim == TIME:
            hint = "a rate is a frequency such as `60 Hz`" + (
                f"; a period of {_fmt(v)} s is `{_fmt(1 / v)} Hz`" if v else "")
        elif self.dim.is_plain:
            hint = f"add a unit: `{_fmt(v)} Hz`"
        else:
            hint = "a rate is a frequency such as `60 Hz`"
        raise _fail("wrong-dimension", f"expected a frequency, got {self.describe()}", self.span, hint)

    def as_angle(self) -> float:
        """Radians; a plain number, ``pi / 2``, ``0.1 rad`` or ``5 deg``."""
        v = self._scalar("an angle")
        if self.dim.time == 0:
            return v
        raise _fail("wrong-dimension", f"expected an angle, got {self.describe()}", self.span,
                    "an angle is a plain number (radians) or has the unit rad or deg: `0.1`, `5 deg`")

    def as_number(self) -> float:
        """A plain number (an angle is accepted: the radian is dimensionless)."""
        v = self._scalar("a number")
        if self.dim.time == 0:
            return v
        raise _fail("wrong-dimension", f"expected a plain number, got {self.describe()}", self.span,
                    "remove the unit")

    def as_integer(self, minimum: int | None = None) -> int:
        """A plain whole number (a turn count, a repeat count), at least ``minimum``."""
        v = self.as_number()
        if not float(v).is_integer():
            raise _fail("not-integer", f"expected a whole number, got {_fmt(v)}", self.span,
                        f"write {round(v)}" if math.isfinite(v) else None)
        n = int(v)
        if minimum is not None and n < minimum:
            raise _fail("out-of-range", f"expected a whole number >= {minimum}, got {n}", self.span)
        return n

    def as_scalar(self, dim: Dimension, *, plain_ok: bool = False) -> float:
        """A scalar of dimension ``dim`` (time exponent must match; angle is free); with
        ``plain_ok`` a plain number is also accepted (e.g. an input bound in plant units)."""
        v = self._scalar(f"a scalar in {dim.unit() or 'plain units'}")
        if self.dim.compatible(dim) or (plain_ok and self.dim.time == 0):
            return v
        want = dim.describe()
        raise _fail("wrong-dimension", f"expected {want}, got {self.describe()}", self.span,
                    f"write the value in {dim.unit()}" if dim.unit() else "remove the unit")

    def as_vector(self, n: int | None = None, dim: Dimension = PLAIN) -> np.ndarray:
        """A float vector of ``n`` entries (any length if None); a scalar counts as a 1-vector."""
        if isinstance(self.data, float):
            arr = np.array([self.data])
        elif self.data.ndim == 1:
            arr = self.data
        else:
            raise _fail("wrong-shape", f"expected a vector{_of(n)}, got {self.describe()}", self.span,
                        "write a vector as [a, b, ...]")
        if n is not None and arr.shape[0] != n:
            raise _fail("wrong-shape", f"expected a vector of {plural(n, 'entry', 'entries')}, got {arr.shape[0]}",
                        self.span, f"write {plural(n, 'entry', 'entries')}: [{', '.join(['0'] * n)}]" if n <= 8 else None)
        self._check_dim(dim, "vector")
        return arr.copy()

    def as_matrix(self, rows: int | None = None, cols: int | None = None,
                  dim: Dimension = PLAIN) -> np.ndarray:
        """A float matrix ``rows x cols`` (either None = any); a vector counts as one row and a
        scalar as 1x1."""
        if isinstance(self.data, float):
            arr = np.array([[self.data]])
        elif self.data.ndim == 1:
            arr = self.data[None, :]
        else:
            arr = self.data
        want_r = rows if rows is not None else arr.shape[0]
        want_c = cols if cols is not None else arr.shape[1]
        if arr.shape != (want_r, want_c):
            got = (f"a {arr.shape[0]}x{arr.shape[1]} matrix" if not isinstance(self.data, float)
                   else "a scalar")
            if isinstance(self.data, np.ndarray) and self.data.ndim == 1:
                got = f"a vector of {plural(self.data.shape[0], 'entry', 'entries')}"
            hint = None
            if want_r == want_c:
                hint = f"`diag(...)` with {plural(want_r, 'entry', 'entries')} or `eye({want_r})` give a {want_r}x{want_r} matrix"
            raise _fail("wrong-shape", f"expected a {want_r}x{want_c} matrix, got {got}", self.span, hint)
        self._check_dim(dim, "matrix")
        return arr.copy()

    def _check_dim(self, dim: Dimension, what: str) -> None:
        if not self.dim.compatible(dim):
            raise _fail("wrong-dimension", f"expected a {what} of {dim.describe()}, got entries of "
                        f"{self.dim.describe()}", self.span, "remove the unit" if dim.is_plain else None)


def _of(n: int | None) -> str:
    return f" of {plural(n, 'entry', 'entries')}" if n is not None else ""


# ---------------------------------------------------------------- evaluation

_unit_cache: dict[str, tuple[float, Dimension]] = {}


def evaluate(expr: ast.Expr, env: Mapping[str, EnvValue] | None = None) -> Value:
    """The value of ``expr``, names looked up in ``env``, then constants, then units.

    Raises :class:`ExpressionError` (a located :class:`~dmdl.parser.diagnostics.ScriptErrors`)
    for unknown names or functions, mismatched dimensions (``2 s + 1 Hz``), shapes that do not
    fit, division by zero and non-finite results.
    """
    try:
        return _eval(expr, env if env is not None else {})
    except RecursionError:
        raise _fail("too-deep", "expression nested too deeply to evaluate", getattr(expr, "span", None),
                    "split it into simpler parts") from None


def _eval(e: ast.Expr, env: Mapping[str, EnvValue]) -> Value:
    fn = _DISPATCH.get(type(e))
    if fn is None:
        raise _fail("not-an-expression", f"expected an expression, got {type(e).__name__}",
                    getattr(e, "span", None))
    return fn(e, env)


def _number(e: ast.Number, env: Mapping[str, EnvValue]) -> Value:
    if e.unit is None:
        if not math.isfinite(e.value):
            raise _bad_number(e)
        return Value(e.value, PLAIN, e.span)
    cached = _unit_cache.get(e.unit)
    if cached is None:
        try:
            cached = parse_unit(e.unit)
        except UnitSyntaxError as err:
            hint = (f"write an exponent from -{MAX_UNIT_EXPONENT} to {MAX_UNIT_EXPONENT}: `s^2`, `rad/s^2`"
                    if err.code == "bad-unit" else f"units are {', '.join(UNITS)}")
            raise _fail(err.code, str(err), e.span, hint) from None
        if len(_unit_cache) < 1000:
            _unit_cache[e.unit] = cached
    factor, dim = cached
    v = e.value * factor
    if not math.isfinite(v):
        raise _bad_number(e)
    return Value(v, dim, e.span)


def _bad_number(e: ast.Number) -> ExpressionError:
    """A literal that is not a finite float (``1e309``; ``1e300 ms^-12`` after its unit)."""
    text = e.text if len(e.text) <= 24 else e.text[:20] + "..."
    unit = f" {e.unit}" if e.unit else ""
    return _fail("bad-number", f"the number `{text}`{unit} is out of range: it overflows to infinity",
                 e.span, "numbers must be finite: floats reach about 1.8e308")


def _to_value(v: EnvValue, span: Span) -> Value:
    if isinstance(v, Value):
        return Value(v.data, v.dim, span)
    if isinstance(v, (int, float, np.floating, np.integer)):
        return Value(float(v), PLAIN, span)
    arr = np.asarray(v, dtype=float)
    if arr.ndim == 0:
        return Value(float(arr), PLAIN, span)
    return Value(arr, PLAIN, span)


def _name(e: ast.Name, env: Mapping[str, EnvValue]) -> Value:
    if e.id in env:
        return _to_value(env[e.id], e.span)
    if e.id in CONSTANTS:
        return Value(CONSTANTS[e.id], PLAIN, e.span)
    if e.id in UNITS:
        factor, dim = UNITS[e.id]
        return Value(factor, dim, e.span)
    known = [*env, *CONSTANTS, *UNITS]
    guess = did_you_mean(e.id, known)
    hint = f"did you mean `{guess}`?" if guess else None
    if e.id in FUNCTIONS:
        hint = f"`{e.id}` is a function: write `{e.id}(...)`"
    raise _fail("unknown-name", f"unknown name `{e.id}` in an expression", e.span, hint)


def _finite(v: Value) -> Value:
    d = v.data
    ok = math.isfinite(d) if isinstance(d, float) else bool(np.all(np.isfinite(d)))
    if not ok:
        raise _fail("not-finite", "the value is not finite (overflow or NaN)", v.span)
    return v


def _combine_dim(a: Dimension, b: Dimension) -> Dimension:
    # angle is dimensionless-compatible: a plain number added to an angle gives an angle
    return Dimension(a.time, a.angle if a.angle else b.angle)


def _binop(e: ast.BinOp, env: Mapping[str, EnvValue]) -> Value:
    a = _eval(e.left, env)
    b = _eval(e.right, env)
    op = e.op
    if op in "+-":
        if not a.dim.compatible(b.dim):
            raise _fail("wrong-dimension", f"cannot {'add' if op == '+' else 'subtract'} "
                        f"{b.dim.describe()} {'to' if op == '+' else 'from'} {a.dim.describe()}",
                        e.span, "both sides need the same unit kind (times with times...)")
        _same_shape(a, b, e)
        with np.errstate(all="ignore"):
            data = a.data + b.data if op == "+" else a.data - b.data
        return _finite(Value(_norm(data), _combine_dim(a.dim, b.dim), e.span))
    if op == "*":
        dim = a.dim * b.dim
        if a.is_scalar or b.is_scalar:
            with np.errstate(all="ignore"):
                data = a.data * b.data
            return _finite(Value(_norm(data), dim, e.span))
        ad, bd = np.asarray(a.data), np.asarray(b.data)
        if ad.ndim == 2 and ad.shape[1] == bd.shape[0]:
            _check_entries(ad.shape[0] * (bd.shape[1] if bd.ndim == 2 else 1), "the product", e.span)
            return _finite(Value(_norm(ad @ bd), dim, e.span))
        raise _fail("wrong-shape", f"cannot multiply {a.describe()} by {b.describe()}", e.span,
                    "`*` is scalar times anything, or matrix times vector/matrix with matching sizes")
    if op == "/":
        if not b.is_scalar:
            raise _fail("wrong-shape", f"cannot divide by {b.describe()}", e.span, "divide by a scalar")
        if b.data == 0.0:
            raise _fail("division-by-zero", "division by zero", e.right.span)
        with np.errstate(all="ignore"):
            data = a.data / b.data
        return _finite(Value(_norm(data), a.dim / b.dim, e.span))
    if op == "^":
        if not b.is_scalar or b.dim.time != 0:
            raise _fail("wrong-dimension", f"an exponent is a plain number, got {b.describe()}", e.right.span)
        if not a.is_scalar:
            raise _fail("wrong-shape", f"cannot raise {a.describe()} to a power", e.span,
                        "powers apply to scalars")
        p = b.data
        assert isinstance(p, float)  # b.is_scalar
        if (a.dim.time or a.dim.angle) and not float(p).is_integer():
            raise _fail("wrong-dimension", f"a quantity with a unit ({a.dim.unit()}) can only be raised "
                        f"to a whole power, got {_fmt(p)}", e.right.span)
        try:
            data = float(a.data) ** p
        except (OverflowError, ZeroDivisionError):
            raise _fail("not-finite", "the power overflows or divides by zero", e.span) from None
        if isinstance(data, complex):
            raise _fail("not-finite", f"a negative number to a fractional power ({_fmt(float(a.data))}^{_fmt(p)})",
                        e.span)
        dim = a.dim ** int(p) if (a.dim.time or a.dim.angle) else PLAIN
        return _finite(Value(float(data), dim, e.span))
    raise _fail("unknown-operator", f"unknown operator {op!r}", e.span)


def _norm(data: float | np.ndarray) -> float | np.ndarray:
    if isinstance(data, np.ndarray):
        return float(data) if data.ndim == 0 else data
    return float(data)


def _same_shape(a: Value, b: Value, e: ast.BinOp) -> None:
    if a.is_scalar or b.is_scalar or a.shape == b.shape:
        return
    raise _fail("wrong-shape", f"cannot combine {a.describe()} with {b.describe()}", e.span,
                "both sides need the same shape (or one side a scalar)")


def _unary(e: ast.UnaryOp, env: Mapping[str, EnvValue]) -> Value:
    v = _eval(e.operand, env)
    data = -v.data if e.op == "-" else v.data
    return Value(_norm(data), v.dim, e.span)


def _entries(items: tuple[ast.Expr, ...], env: Mapping[str, EnvValue], what: str) -> tuple[list[float], Dimension]:
    vals: list[float] = []
    dim: Dimension | None = None
    for it in items:
        v = _eval(it, env)
        if not v.is_scalar:
            raise _fail("wrong-shape", f"an entry of a {what} must be a number, got {v.describe()}", it.span,
                        "a matrix is written [[a, b], [c, d]]" if what == "vector" else None)
        if dim is None:
            dim = v.dim
        elif not dim.compatible(v.dim):
            raise _fail("wrong-dimension", f"the entries of a {what} must have one unit kind: "
                        f"{v.dim.describe()} after {dim.describe()}", it.span)
        elif v.dim.angle and not dim.angle:
            dim = v.dim
        vals.append(float(v.data))  # type: ignore[arg-type]
    return vals, (dim if dim is not None else PLAIN)


def _vector(e: ast.Vector, env: Mapping[str, EnvValue]) -> Value:
    _check_entries(len(e.items), "this vector", e.span)
    vals, dim = _entries(e.items, env, "vector")
    return Value(np.array(vals, dtype=float), dim, e.span)


def _matrix(e: ast.Matrix, env: Mapping[str, EnvValue]) -> Value:
    width = len(e.rows[0])
    _check_entries(sum(len(r) for r in e.rows), "this matrix", e.span)
    rows: list[list[float]] = []
    dim: Dimension | None = None
    for i, (row, rspan) in enumerate(zip(e.rows, e.row_spans)):
        if len(row) != width:
            raise _fail("ragged-matrix", f"row {i + 1} of the matrix has {plural(len(row), 'entry', 'entries')}, "
                        f"row 1 has {width}", rspan, "every row of a matrix has the same length")
        vals, rdim = _entries(row, env, "matrix")
        if dim is None:
            dim = rdim
        elif not dim.compatible(rdim):
            raise _fail("wrong-dimension", "the rows of a matrix must have one unit kind", rspan)
        rows.append(vals)
    if width == 0:
        raise _fail("wrong-shape", "a matrix needs at least one column", e.span)
    return Value(np.array(rows, dtype=float), dim or PLAIN, e.span)


def _tuple(e: ast.Tuple, env: Mapping[str, EnvValue]) -> Value:
    raise _fail("tuple-not-value", "a tuple `(a, b)` is not a value", e.span,
                "tuples are only used for the output map of an affine atom, `y = (theta1, theta2)`; "
                "write a vector as [a, b]")


# -- functions: each takes (values, call node) and returns a Value

def _size(v: Value, what: str) -> int:
    n = v.as_number()
    if not float(n).is_integer() or not 1 <= n <= _MAX_SIZE:
        raise _fail("out-of-range", f"{what} must be a whole number from 1 to {_MAX_SIZE}, got {_fmt(n)}",
                    v.span)
    return int(n)


def _f_diag(args: list[Value], e: ast.Call) -> Value:
    if not args:
        raise _fail("wrong-arguments", "diag() needs its diagonal entries", e.span, "write diag(1, 1, 10, 1)")
    if len(args) == 1 and not args[0].is_scalar:
        v = args[0]
        if np.ndim(v.data) != 1:
            raise _fail("wrong-shape", f"diag() takes scalars or one vector, got {v.describe()}", v.span)
        n = int(np.shape(v.data)[0])
        _check_entries(n * n, f"diag() of {n:,} entries", e.span)
        return Value(np.diag(v.data), v.dim, e.span)
    _check_entries(len(args) ** 2, f"diag() of {len(args):,} entries", e.span)
    vals: list[float] = []
    dim_seen: Dimension | None = None
    for v in args:
        if not v.is_scalar:
            raise _fail("wrong-shape", f"diag() takes scalars or one vector, got {v.describe()}", v.span)
        if dim_seen is None:
            dim_seen = v.dim
        elif not dim_seen.compatible(v.dim):
            raise _fail("wrong-dimension", "the entries of diag() must have one unit kind", v.span)
        vals.append(float(v.data))  # type: ignore[arg-type]
    return Value(np.diag(np.array(vals)), dim_seen or PLAIN, e.span)


def _nargs(name: str, args: list[Value], e: ast.Call, lo: int, hi: int) -> None:
    if not lo <= len(args) <= hi:
        want = str(lo) if lo == hi else f"{lo} or {hi}"
        raise _fail("wrong-arguments", f"{name}() takes {want} argument{'s' if hi > 1 else ''}, "
                    f"got {len(args)}", e.span)


def _f_eye(args: list[Value], e: ast.Call) -> Value:
    _nargs("eye", args, e, 1, 1)
    n = _size(args[0], "the size of eye()")
    _check_entries(n * n, f"eye({n})", e.span)
    return Value(np.eye(n), PLAIN, e.span)


def _filled(value: float) -> Callable[[list[Value], ast.Call], Value]:
    def f(args: list[Value], e: ast.Call) -> Value:
        name = "zeros" if value == 0.0 else "ones"
        _nargs(name, args, e, 1, 2)
        r = _size(args[0], f"the size of {name}()")
        if len(args) == 1:
            return Value(np.full(r, value), PLAIN, e.span)
        c = _size(args[1], f"the size of {name}()")
        _check_entries(r * c, f"{name}({r}, {c})", e.span)
        return Value(np.full((r, c), value), PLAIN, e.span)

    return f


def _f_abs(args: list[Value], e: ast.Call) -> Value:
    _nargs("abs", args, e, 1, 1)
    v = args[0]
    return Value(_norm(np.abs(v.data)) if not v.is_scalar else abs(v.data), v.dim, e.span)  # type: ignore[arg-type]


def _f_sqrt(args: list[Value], e: ast.Call) -> Value:
    _nargs("sqrt", args, e, 1, 1)
    v = args[0]
    if v.dim.time % 2 or v.dim.angle % 2:
        raise _fail("wrong-dimension", f"cannot take the square root of {v.dim.describe()}", v.span)
    if np.any(np.asarray(v.data) < 0):
        raise _fail("not-finite", "square root of a negative number", v.span)
    return Value(_norm(np.sqrt(v.data)), Dimension(v.dim.time // 2, v.dim.angle // 2), e.span)


def _plain_fn(name: str, fn: Callable[[np.ndarray], np.ndarray]) -> Callable[[list[Value], ast.Call], Value]:
    def f(args: list[Value], e: ast.Call) -> Value:
        _nargs(name, args, e, 1, 1)
        v = args[0]
        if v.dim.time != 0:
            raise _fail("wrong-dimension", f"{name}() takes an angle or a plain number, got "
                        f"{v.dim.describe()}", v.span)
        with np.errstate(all="ignore"):
            data = fn(np.asarray(v.data, dtype=float))
        return _finite(Value(_norm(data), PLAIN, e.span))

    return f


FUNCTIONS: dict[str, Callable[[list[Value], ast.Call], Value]] = {
    "diag": _f_diag,
    "eye": _f_eye,
    "zeros": _filled(0.0),
    "ones": _filled(1.0),
    "abs": _f_abs,
    "sqrt": _f_sqrt,
    "sin": _plain_fn("sin", np.sin),
    "cos": _plain_fn("cos", np.cos),
    "tan": _plain_fn("tan", np.tan),
    "exp": _plain_fn("exp", np.exp),
    "log": _plain_fn("log", np.log),
}


def _call(e: ast.Call, env: Mapping[str, EnvValue]) -> Value:
    fn = FUNCTIONS.get(e.func.id)
    if fn is None:
        guess = did_you_mean(e.func.id, FUNCTIONS)
        raise _fail("unknown-function", f"unknown function `{e.func.id}`", e.func.span,
                    f"did you mean `{guess}`?" if guess else f"functions: {', '.join(FUNCTIONS)}")
    args = [_eval(a, env) for a in e.args]
    return fn(args, e)


_DISPATCH: dict[type, Callable[[ast.Expr, Mapping[str, EnvValue]], Value]] = {
    ast.Number: _number,  # type: ignore[dict-item]
    ast.Name: _name,  # type: ignore[dict-item]
    ast.BinOp: _binop,  # type: ignore[dict-item]
    ast.UnaryOp: _unary,  # type: ignore[dict-item]
    ast.Vector: _vector,  # type: ignore[dict-item]
    ast.Matrix: _matrix,  # type: ignore[dict-item]
    ast.Tuple: _tuple,  # type: ignore[dict-item]
    ast.Call: _call,  # type: ignore[dict-item]
}

