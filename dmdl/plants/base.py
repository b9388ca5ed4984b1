"""The plant base class: a checked public API over a fast private path.

A :class:`Plant` is a model ``xdot = f(x, u)`` with named states and inputs, bounded inputs,
named equilibria and an accurate linearisation.  Subclasses are small and data-like (see
:mod:`dmdl.plants.models`); the base does the checking and reshaping once, so that a model's
``_f`` only ever sees arrays of shape ``(N, n)`` and ``(N, m)``.

A subclass provides, in the manner of scipy's ``OdeSolver``:

1. ``name`` (catalogue key), ``source`` (the thesis's equation), ``description``;
2. ``state_names``, ``angles`` (the states that live on the circle), ``input_names`` and
   ``input_dimension`` (the input's unit);
3. ``defaults``: the thesis's parameter values, every one overridable by name, and
   ``positive``: the parameters that must be > 0;
4. ``default_u_max``: one bound per input;
5. ``equations(x, u, k, m)``: the vector field, written once (see :mod:`dmdl.plants.model`),
   with ``constants()`` the numbers it reads as ``k`` (by default the parameters).  From it come
   the batch path ``_f`` (numpy, complex-safe), the scalar path ``_f1`` (math), the
   linearisation (complex step) and the compiled path (C, generated into ``_models.h`` for the
   catalogue, compiled on first use for a user plant);
6. ``_equilibria()``: named equilibrium states (with ``u = 0``);
7. optionally the physics controllers ask of a plant: :meth:`vertical_link`,
   :meth:`pendulum_damping`.

A plant that cannot be written as one straight-line formula may instead override ``_f`` (and
``_f1``, optionally ``_jacobian``); it then runs on the Python integrator.
"""

from __future__ import annotations

__all__ = ["Plant", "VerticalLink", "wrap_angle"]

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType, SimpleNamespace
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.errors import ParameterError, ShapeError, UnknownNameError
from dmdl.plants.model import NUMPY_MATH, SCALAR_MATH

FloatArray = NDArray[np.float64]


def _overrides(cls: type) -> set[str]:
    """The names among ``_f``, ``_f1``, ``rhs`` that ``cls`` defines below :class:`Plant`."""
    out: set[str] = set()
    for k in cls.__mro__:
        if k is Plant:
            break
        out.update(a for a in ("_f", "_f1", "rhs") if a in vars(k))
    return out


def _box_least_squares(B: FloatArray, r: FloatArray, bound: FloatArray) -> FloatArray:
    """``argmin ||B u - r||`` over ``|u_i| <= bound_i``, exactly, for the few inputs of a plant.

    The problem is convex, so its minimum is the least-squares point of one face of the box (each
    input free, at its lower or at its upper bound) that lies inside that face: every face is
    tried (3^m of them) and the best feasible candidate kept.  Exact up to rounding, and with no
    scipy.optimize import (hundreds of modules) on the checker's path; more than six inputs go
    to ``scipy.optimize.lsq_linear``.
    """
    m = B.shape[1]
    if m > 6:
        from scipy.optimize import lsq_linear

        return np.asarray(lsq_linear(B, r, bounds=(-bound, bound)).x, dtype=float)
    import itertools

    best, best_u = math.inf, np.zeros(m)
    for face in itertools.product((0, -1, 1), repeat=m):  # 0 free, -1 lower, +1 upper
        u = np.array([s * b for s, b in zip(face, bound)], dtype=float)
        free = [i for i, s in enumerate(face) if s == 0]
        if free:
            rest = r - B @ u
            sol = np.linalg.lstsq(B[:, free], rest, rcond=None)[0]
            if np.any(np.abs(sol) > bound[free] * (1 + 1e-12)):
                continue  # its least-squares point leaves the face: a smaller face holds the minimum
            u[free] = np.clip(sol, -bound[free], bound[free])  # rounding: never beyond the bound
        value = float(np.linalg.norm(B @ u - r))
        if value < best:
            best, best_u = value, u
    return best_u


def wrap_angle(a: ArrayLike) -> FloatArray:
    """Wrap angles to ``[-pi, pi)``."""
    a = np.asarray(a, dtype=float)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class VerticalLink:
    """A plant's single vertical link, as the energy swing-up of Chapter 4 sees it (4.35).

    ``angle`` and ``rate`` index the link's angle (0 up, pi down) and angular velocity in the
    state; ``w0sq`` is the square of its natural frequency (the time normalisation of (4.35)), so
    that the normalised energy ``E = (1/2) (rate / w0)^2 + cos(angle)`` is 1 upright at rest and
    -1 hanging at rest; ``up`` and ``down`` name the plant's equilibria with the link upright and
    hanging.
    """

    angle: int
    rate: int
    w0sq: float
    up: str = "up"
    down: str = "down"


class Plant:
    """A control-affine or general model ``xdot = f(x, u)`` of the thesis.

    Parameters
    ----------
    u_max : float or sequence of float, optional
        The input bound ``|u_i| <= u_max[i]``; defaults to the model's ``default_u_max``.
    **params : float
        Overrides of the model's parameters, by name (``load("pendulum", damping=0.5)``).
    """

    name: ClassVar[str] = ""
    source: ClassVar[str] = ""
    description: ClassVar[str] = ""
    state_names: ClassVar[tuple[str, ...]] = ()
    angles: ClassVar[tuple[str, ...]] = ()
    input_names: ClassVar[tuple[str, ...]] = ("u",)
    defaults: ClassVar[Mapping[str, float]] = {}
    positive: ClassVar[frozenset[str]] = frozenset()
    param_doc: ClassVar[Mapping[str, str]] = {}
    default_u_max: ClassVar[tuple[float, ...]] = (1.0,)
    input_dimension: ClassVar[tuple[int, int] | None] = None
    """The physical dimension of the inputs as (time, angle) exponents, ``(-2, 1)`` for an
    acceleration in rad/s^2; None for a normalised model whose inputs are plain numbers.  A
    script's input bound must have this dimension or be a plain number (in the plant's units)."""
    input_unit: ClassVar[str] = ""
    """The inputs' unit as people write it (``"V"``, ``"N m"``), for `dmdl plants`; by default the
    unit of ``input_dimension`` (``"rad/s^2"``), or none for a normalised model."""
    departures: ClassVar[tuple[str, ...]] = ()
    """Where the model departs from the printed thesis, for docs and `dmdl plants` (listed in
    docs/plants.md, "Departures from the printed thesis")."""

    def __init__(self, *, u_max: float | ArrayLike | None = None, **params: float) -> None:
        unknown = [k for k in params if k not in self.defaults]
        if unknown:
            raise UnknownNameError(f"parameter of {self.name}", unknown[0], self.defaults)
        merged: dict[str, float] = {}
        for key, default in self.defaults.items():
            value = params.get(key, default)
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise ParameterError(
                    f"parameter {key} of {self.name}: expected a real number, got {value!r}"
                ) from None
            if not math.isfinite(value):
                raise ParameterError(f"parameter {key} of {self.name}: expected a finite number, got {value}")
            if key in self.positive and value <= 0:
                raise ParameterError(f"parameter {key} of {self.name}: expected a value > 0, got {value}")
            merged[key] = value
        self.params: Mapping[str, float] = MappingProxyType(merged)
        self.u_max: FloatArray = self._check_bound(self.default_u_max if u_max is None else u_max)
        self._angle_mask = np.array([s in self.angles for s in self.state_names], dtype=bool)
        self._setup()
        consts = self.constants()
        self._kvalues: tuple[float, ...] = tuple(float(v) for v in consts.values())
        self._k = SimpleNamespace(**dict(zip(consts, self._kvalues)))
        # the scalar path runs the equations, unless a subclass gave its own batch _f (decided
        # once here: _f1 is the Python integrator's hot path)
        eqs = type(self).equations
        self._scalar_equations: Callable[..., Any] | None = None if eqs is None or "_f" in _overrides(type(self)) else eqs
        self._eq: dict[str, FloatArray] = {k: np.asarray(v, dtype=float) for k, v in self._equilibria().items()}

    # -- what a model provides -------------------------------------------------------------

    def _setup(self) -> None:
        """Derive constants from ``self.params`` (called once by ``__init__``)."""

    equations: ClassVar[Callable[..., Any] | None] = None
    """The one definition of the vector field, ``equations(x, u, k, m) -> (xdot_0, ...)`` (a
    staticmethod; see :mod:`dmdl.plants.model`)."""

    def constants(self) -> Mapping[str, float]:
        """The numbers ``equations`` reads as ``k``, derived once from ``self.params`` (default:
        the parameters themselves).  Their order is the order of the compiled model's ``k``."""
        return self.params

    def _f(self, x: NDArray, u: NDArray) -> NDArray:
        """``f`` on a batch: ``equations`` on the columns, with numpy (and complex arrays)."""
        eqs = type(self).equations
        if eqs is None:
            raise NotImplementedError(f"{type(self).__name__} must define equations (or _f)")
        out = eqs(list(x.T), list(u.T), self._k, NUMPY_MATH)
        N = x.shape[0]
        return np.stack([np.broadcast_to(o, (N,)) for o in out], axis=1)

    def _equilibria(self) -> dict[str, ArrayLike]:
        return {}

    _jacobian = None  # optionally a method (x, u) -> (A, B)

    # -- physics that controllers ask of a plant (instead of branching on its name) --------

    def vertical_link(self) -> VerticalLink | None:
        """The single vertical link that energy swing-up (4.35) drives, or None (the default)."""
        return None

    def pendulum_damping(self) -> float | None:
        """The damping ``c`` when this plant is the damped pendulum ``xddot + c xdot + sin x = u``
        of (2.5), the model the pulse trains of Chapter 2 are derived on; None otherwise."""
        return None

    def _f1(self, x: NDArray, u: NDArray) -> NDArray:
        """``f`` at one real state ``(n,)`` and input ``(m,)``: the integrator's hot path.

        ``equations`` with Python floats and :mod:`math`, several times faster than the batched
        numpy path for the small states of the thesis.  The compiled path is this one traced
        into C: the same bits for a user plant, and within rounding for a catalogue model (whose C
        has dmdl's own sine and cosine; see :mod:`dmdl.plants.model`).
        """
        eqs = self._scalar_equations
        if eqs is None:
            return self._f(x[None, :], u[None, :])[0]
        return np.array(eqs(x.tolist(), u.tolist(), self._k, SCALAR_MATH), dtype=float)

    # -- sizes and names -------------------------------------------------------------------

    def rhs(self) -> Callable[[NDArray, NDArray], NDArray]:
        """The unchecked single-state vector field ``(x, u) -> xdot`` for integrators."""
        return self._f1

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def n_inputs(self) -> int:
        return len(self.input_names)

    @property
    def angle_mask(self) -> NDArray[np.bool_]:
        """Boolean mask of the states that are angles (live on the circle)."""
        return self._angle_mask.copy()

    @property
    def equilibria(self) -> dict[str, FloatArray]:
        """Named equilibria (state vectors, held with ``u = 0``)."""
        return {k: v.copy() for k, v in self._eq.items()}

    def state_index(self, name: str) -> int:
        """Index of a state by name, with a did-you-mean error."""
        try:
            return self.state_names.index(name)
        except ValueError:
            raise UnknownNameError(f"state of {self.name}", name, self.state_names) from None

    # -- the checked public path -----------------------------------------------------------

    def f(self, x: ArrayLike, u: ArrayLike | float | None = None) -> FloatArray:
        """The vector field ``f(x, u)``.

        ``x`` has shape ``(n,)`` or ``(N, n)``; ``u`` shape ``(m,)`` (a scalar when m = 1),
        or ``(N, m)`` with a batch of states, or None for zero input.  The result has the shape
        of ``x``.  Inputs are *not* saturated here: saturation is the executor's job and is
        always applied there (see :meth:`saturate`).
        """
        xb, ub, single = self._batch(x, u)
        out = self._f(xb, ub)
        return out[0] if single else out

    def linearize(self, x: ArrayLike | str, u: ArrayLike | float | None = None) -> tuple[FloatArray, FloatArray]:
        """Jacobians ``A = df/dx``, ``B = df/du`` at ``(x, u)``; ``x`` may name an equilibrium.

        Analytic where the model gives ``_jacobian``; otherwise the complex-step derivative,
        which is exact to rounding for the analytic models of the thesis (no subtractive
        cancellation, unlike finite differences).
        """
        if isinstance(x, str):
            x = self.equilibrium(x)
        xb, ub, _ = self._batch(x, u, allow_batch=False)
        x0, u0 = xb[0], ub[0]
        if self._jacobian is not None:
            A, B = self._jacobian(x0, u0)
            return np.asarray(A, dtype=float), np.asarray(B, dtype=float)
        return self._complex_step(x0, u0)

    def equilibrium(self, name: str) -> FloatArray:
        """The equilibrium state called ``name``."""
        try:
            return self._eq[name].copy()
        except KeyError:
            raise UnknownNameError(f"equilibrium of {self.name}", name, self._eq) from None

    def saturate(self, u: ArrayLike) -> FloatArray:
        """Clip an input to the bound ``|u_i| <= u_max[i]`` (shape ``(m,)`` or ``(N, m)``)."""
        u = np.asarray(u, dtype=float)
        return np.clip(u, -self.u_max, self.u_max)

    def wrap(self, x: ArrayLike) -> FloatArray:
        """Wrap the angle coordinates of ``x`` (shape ``(n,)`` or ``(N, n)``) to ``[-pi, pi)``."""
        x = np.array(x, dtype=float, copy=True)
        x[..., self._angle_mask] = wrap_angle(x[..., self._angle_mask])
        return x

    def difference(self, x: ArrayLike, y: ArrayLike) -> FloatArray:
        """``x - y`` with angle coordinates compared modulo 2 pi (wrapped to ``[-pi, pi)``)."""
        d = np.asarray(x, dtype=float) - np.asarray(y, dtype=float)
        d[..., self._angle_mask] = wrap_angle(d[..., self._angle_mask])
        return d

    def stationary_residual(self, x: ArrayLike, u_max: ArrayLike | None = None) -> tuple[float, FloatArray]:
        """How far ``x`` is from being stationary under some admissible input.

        Returns ``(r, u)``: the smallest ``||f(x, u)||`` over ``|u| <= u_max`` and the input that
        attains it.  The models are control affine, so this is a box-constrained linear least
        squares problem in ``u``, solved exactly (:func:`_box_least_squares`).
        """
        bound = self.u_max if u_max is None else self._check_bound(u_max)
        xb, _, _ = self._batch(x, None, allow_batch=False)
        f0 = self._f(xb, np.zeros((1, self.n_inputs)))[0]
        _, B = self.linearize(xb[0], np.zeros(self.n_inputs))
        if not np.any(B):
            return float(np.linalg.norm(f0)), np.zeros(self.n_inputs)
        u = _box_least_squares(B, -f0, bound)
        return float(np.linalg.norm(f0 + B @ u)), u

    def unit_of_input(self) -> str:
        """:attr:`input_unit`, else the SI unit of :attr:`input_dimension` (``""`` if normalised)."""
        if self.input_unit or self.input_dimension is None:
            return self.input_unit
        from dmdl.parser.units import Dimension

        return Dimension(*self.input_dimension).unit()

    def describe(self) -> dict[str, object]:
        """A plain summary (for `dmdl plants` and JSON)."""
        return {
            "name": self.name,
            "source": self.source,
            "description": self.description,
            "states": list(self.state_names),
            "angles": list(self.angles),
            "inputs": list(self.input_names),
            "input_unit": self.unit_of_input(),
            "u_max": self.u_max.tolist(),
            "params": dict(self.params),
            "equilibria": {k: v.tolist() for k, v in self._eq.items()},
            "departures": list(self.departures),
        }

    def __repr__(self) -> str:
        changed = {k: v for k, v in self.params.items() if v != self.defaults[k]}
        args = "".join(f", {k}={v!r}" for k, v in changed.items())
        return f"load({self.name!r}{args})"

    # -- internals -------------------------------------------------------------------------

    def _check_bound(self, u_max: ArrayLike) -> FloatArray:
        try:
            b = np.asarray(u_max, dtype=float)
        except (TypeError, ValueError):
            raise ParameterError(f"input bound of {self.name}: expected numbers, got {u_max!r}") from None
        if b.ndim == 0:
            b = np.full(self.n_inputs, float(b))
        if b.shape != (self.n_inputs,):
            raise ShapeError(
                f"input bound of {self.name}: expected one bound per input ({self.n_inputs}), got shape {b.shape}"
            )
        if not np.all(np.isfinite(b)) or np.any(b <= 0):
            raise ParameterError(f"input bound of {self.name}: expected finite bounds > 0, got {b.tolist()}")
        return b

    def _batch(
        self, x: ArrayLike, u: ArrayLike | float | None, allow_batch: bool = True
    ) -> tuple[NDArray, NDArray, bool]:
        n, m = self.n_states, self.n_inputs
        try:
            xa = np.asarray(x)
            if not np.iscomplexobj(xa):
                xa = xa.astype(float)
        except (TypeError, ValueError):
            raise ShapeError(f"{self.name}: expected a numeric state, got {x!r}") from None
        if xa.ndim == 1 and xa.shape[0] == n:
            single, xb = True, xa[None, :]
        elif xa.ndim == 2 and xa.shape[1] == n and allow_batch:
            single, xb = False, xa
        else:
            want = f"({n},) or (N, {n})" if allow_batch else f"({n},)"
            raise ShapeError(f"{self.name}: expected x of shape {want}, got {xa.shape}")
        N = xb.shape[0]
        if u is None:
            ub = np.zeros((N, m))
        else:
            try:
                ua = np.asarray(u)
                if not np.iscomplexobj(ua):
                    ua = ua.astype(float)
            except (TypeError, ValueError):
                raise ShapeError(f"{self.name}: expected a numeric input, got {u!r}") from None
            if ua.ndim == 0 and m == 1:
                ub = np.full((N, 1), ua[()])
            elif ua.shape == (m,):
                ub = np.broadcast_to(ua, (N, m))
            elif ua.ndim == 2 and ua.shape == (N, m) and not single:
                ub = ua
            else:
                want = f"({m},)" + (f" or ({N}, {m})" if not single else "")
                raise ShapeError(f"{self.name}: expected u of shape {want}, got {ua.shape}")
        return xb, ub, single

    def _complex_step(self, x0: FloatArray, u0: FloatArray) -> tuple[FloatArray, FloatArray]:
        n, m = self.n_states, self.n_inputs
        h = 1e-30
        z = np.concatenate([x0, u0]).astype(complex)
        Z = np.tile(z, (n + m, 1)) + 1j * h * np.eye(n + m)
        F = self._f(Z[:, :n], Z[:, n:])  # row i: f perturbed along coordinate i
        J = np.imag(F).T / h
        return J[:, :n].copy(), J[:, n:].copy()
