"""The one definition of a model: ``equations(x, u, k, m)``, evaluated three ways.

A plant's vector field is written once, as a plain function of

- ``x``: the state, a sequence of ``n`` numbers (unpack it: ``th, thd = x``),
- ``u``: the input, a sequence of ``m`` numbers,
- ``k``: the model's constants by attribute (``k.damping``), from :meth:`Plant.constants`,
- ``m``: a math namespace with ``sin cos tan asin acos atan atan2 sinh cosh tanh exp log sqrt``
  and ``pi``,

using only ``+ - * / **``, unary minus and the functions of ``m``; it returns the ``n``
derivatives as a tuple.  No ``if`` on the state, no ``abs``, no comparisons: the function must
be one straight-line formula (it is traced into C).  The same function is then

1. the **scalar path**: called with Python floats and :mod:`math` (the Python integrator's hot
   path, :meth:`Plant.rhs`);
2. the **batch path**: called with the columns of an ``(N, n)`` array and numpy functions (the
   public :meth:`Plant.f`, and, with complex arrays, the complex-step linearisation
   :meth:`Plant.linearize`);
3. the **compiled path**: traced with :class:`Expr` symbols into a C function, operation for
   operation in the order Python evaluates them (:mod:`dmdl.plants.codegen`), built with
   ``-ffp-contract=off`` (no fused multiply-adds).  A user plant's C calls libm and returns the
   scalar path's bits.  The catalogue's calls dmdl's own sine and cosine
   (``dmdl/plants/dmdl_math.h``, within an ulp of libm's), whose bits do not change when the
   batch engine vectorises the field over 8 rows: it returns the bits of the scalar path
   evaluated with that sine and cosine (``tests/trig_reference.py``), and agrees with the plain
   scalar path to rounding.

So a change to a model is one edit: ``python -m dmdl.plants.codegen`` regenerates the compiled
catalogue models (``dmdl/plants/_models.h``; a test fails when it is stale), and a user's plant in
this form is compiled on first use (see :func:`dmdl.plants.codegen.compiled_model`).
"""

from __future__ import annotations

__all__ = ["Expr", "MATH_FUNCTIONS", "ModelFormError", "NUMPY_MATH", "SCALAR_MATH", "TRACE_MATH", "trace"]

import math
from collections.abc import Callable, Sequence
from types import SimpleNamespace
from typing import Any

from dmdl.errors import DmdlError

#: The functions a model may call through ``m`` (their C names are the same).
MATH_FUNCTIONS: tuple[str, ...] = (
    "sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "tanh", "exp", "log", "sqrt",
)


class ModelFormError(DmdlError, TypeError):
    """A model's ``equations`` is not in the traceable one-definition form."""

    default_code = "bad-model"


SCALAR_MATH = SimpleNamespace(pi=math.pi, **{name: getattr(math, name) for name in MATH_FUNCTIONS})
"""The scalar namespace: :mod:`math`'s functions (the integrator's hot path)."""


def _numpy_math() -> SimpleNamespace:
    import numpy as np

    def atan2(y: Any, x: Any) -> Any:
        # numpy's arctan2 is real only; the complex-step linearisation needs its analytic
        # extension to first order: atan2(y, x) + i (x dy - y dx) / (x^2 + y^2)
        if not (np.iscomplexobj(y) or np.iscomplexobj(x)):
            return np.arctan2(y, x)
        yr, xr = np.real(y), np.real(x)
        return np.arctan2(yr, xr) + 1j * (xr * np.imag(y) - yr * np.imag(x)) / (xr * xr + yr * yr)

    aliases = {"asin": "arcsin", "acos": "arccos", "atan": "arctan"}
    ns = {name: getattr(np, aliases.get(name, name)) for name in MATH_FUNCTIONS if name != "atan2"}
    return SimpleNamespace(pi=math.pi, atan2=atan2, **ns)


class _LazyNumpyMath:
    """numpy's functions under :data:`MATH_FUNCTIONS`' names, resolved on first use."""

    _ns: SimpleNamespace | None = None

    def __getattr__(self, name: str) -> Any:
        if type(self)._ns is None:
            type(self)._ns = _numpy_math()
        return getattr(type(self)._ns, name)


NUMPY_MATH: Any = _LazyNumpyMath()
"""The batch namespace: numpy's ufuncs (``asin`` is ``numpy.arcsin``, ...), complex-safe."""


# -- tracing -----------------------------------------------------------------------------------


class Expr:
    """A node of a traced model: a leaf (``x[i]``, ``u[j]``, ``k[c]``, a literal) or an operation.

    Arithmetic on nodes records new nodes in creation order, which is the order Python evaluates
    the model's formula; :mod:`dmdl.plants.codegen` writes them out in that order and with that
    association, so the C code performs the same floating-point operations.
    """

    __slots__ = ("op", "args", "value", "index", "tape")

    def __init__(self, tape: list[Expr], op: str, args: tuple[Expr, ...] = (), value: Any = None) -> None:
        self.op, self.args, self.value, self.tape = op, args, value, tape
        self.index = len(tape)
        tape.append(self)

    # literals ------------------------------------------------------------------------------
    def _lift(self, other: object) -> Expr:
        if isinstance(other, Expr):
            if other.tape is not self.tape:
                raise ModelFormError("a traced model mixed two traces")
            return other
        if isinstance(other, bool) or not isinstance(other, (int, float)):
            raise ModelFormError(
                f"a model's equations may combine the state only with numbers, got {type(other).__name__} "
                f"{other!r}")
        return Expr(self.tape, "const", value=float(other))

    def _bin(self, op: str, other: object, swap: bool = False) -> Expr:
        o = self._lift(other)
        return Expr(self.tape, op, (o, self) if swap else (self, o))

    def __add__(self, o: object) -> Expr: return self._bin("+", o)
    def __radd__(self, o: object) -> Expr: return self._bin("+", o, True)
    def __sub__(self, o: object) -> Expr: return self._bin("-", o)
    def __rsub__(self, o: object) -> Expr: return self._bin("-", o, True)
    def __mul__(self, o: object) -> Expr: return self._bin("*", o)
    def __rmul__(self, o: object) -> Expr: return self._bin("*", o, True)
    def __truediv__(self, o: object) -> Expr: return self._bin("/", o)
    def __rtruediv__(self, o: object) -> Expr: return self._bin("/", o, True)
    def __pow__(self, o: object) -> Expr: return self._bin("pow", o)
    def __rpow__(self, o: object) -> Expr: return self._bin("pow", o, True)
    def __neg__(self) -> Expr: return Expr(self.tape, "neg", (self,))
    def __pos__(self) -> Expr: return self

    def _refuse(self, *_: object) -> Any:
        raise ModelFormError(
            "a model's equations must be one straight-line formula: no comparisons, if, abs, "
            "min/max or rounding on the state (give the plant its own _f instead)")

    __bool__ = __lt__ = __le__ = __gt__ = __ge__ = __abs__ = __floor__ = __ceil__ = __round__ = _refuse
    __float__ = __int__ = __index__ = _refuse
    __hash__ = object.__hash__

    def __eq__(self, other: object) -> bool:  # type: ignore[override]  # nodes compare by identity
        return self is other

    def __repr__(self) -> str:
        return f"Expr({self.op}, #{self.index})"


def _function(name: str) -> Callable[..., Expr]:
    arity = 2 if name == "atan2" else 1

    def call(*args: object) -> Expr:
        if len(args) != arity:
            raise ModelFormError(f"m.{name} takes {arity} argument(s), got {len(args)}")
        tape = next((a.tape for a in args if isinstance(a, Expr)), None)
        if tape is None:  # a function of constants only: evaluate it now, as the scalar path does
            return getattr(math, name)(*args)  # type: ignore[no-any-return]
        lifted = tuple(a if isinstance(a, Expr) else Expr(tape, "const", value=float(a))  # type: ignore[arg-type]
                       for a in args)
        return Expr(tape, name, lifted)

    call.__name__ = name
    return call


TRACE_MATH = SimpleNamespace(pi=math.pi, **{name: _function(name) for name in MATH_FUNCTIONS})
"""The tracing namespace: each function records a node."""


class Trace(SimpleNamespace):
    """The traced model: ``tape`` (every node in evaluation order) and ``outputs`` (n nodes)."""

    tape: list[Expr]
    outputs: tuple[Expr, ...]
    n: int
    m: int
    constants: tuple[str, ...]


def trace(equations: Callable[..., Sequence[object]], n: int, m: int, constants: Sequence[str]) -> Trace:
    """Trace ``equations(x, u, k, m)`` with symbolic ``x`` (n), ``u`` (m) and constants.

    Raises :class:`ModelFormError` when the function does not return ``n`` outputs or uses
    something a straight-line formula cannot (a comparison, a call outside ``m``, ...).
    """
    tape: list[Expr] = []
    x = [Expr(tape, "x", value=i) for i in range(n)]
    u = [Expr(tape, "u", value=j) for j in range(m)]
    k = SimpleNamespace(**{name: Expr(tape, "k", value=c) for c, name in enumerate(constants)})
    try:
        out = equations(x, u, k, TRACE_MATH)
    except ModelFormError:
        raise
    except (TypeError, AttributeError, ValueError, ZeroDivisionError) as exc:
        raise ModelFormError(f"the model's equations cannot be traced: {type(exc).__name__}: {exc}") from None
    try:
        outputs = tuple(out)
    except TypeError:
        raise ModelFormError(f"the model's equations must return a tuple of {n} derivatives, "
                             f"got {type(out).__name__}") from None
    if len(outputs) != n:
        raise ModelFormError(f"the model's equations must return {n} derivatives (one per state), got {len(outputs)}")
    lifted = []
    for i, o in enumerate(outputs):
        if not isinstance(o, Expr):
            if isinstance(o, bool) or not isinstance(o, (int, float)):
                raise ModelFormError(f"derivative {i} of the model's equations: expected a formula of the state "
                                     f"and numbers only, got {type(o).__name__} {o!r}")
            o = Expr(tape, "const", value=float(o))
        lifted.append(o)
    return Trace(tape=tape, outputs=tuple(lifted), n=n, m=m, constants=tuple(constants))
