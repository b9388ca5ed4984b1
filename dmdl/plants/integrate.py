"""Error-controlled integration of a plant between control samples.

The executor holds the input constant over each sample interval (zero-order hold, as on the
rig), so each interval is an autonomous ODE ``xdot = f(x, u_k)``.  :class:`SampleIntegrator`
advances it with the Dormand-Prince 8(5,3) pair (the tableau of ``scipy.integrate.DOP853``),
keeping the adaptive step size across samples and landing exactly on each sample instant.

Why not ``solve_ivp`` per sample: it re-validates, re-allocates and restarts its step-size
selection on every call, which costs more than the integration itself at control rates; the
benchmark in ``bench/`` compares the two side by side.  The steps of the last interval are kept,
so a guard that fired within it can be located in continuous time on the 7th-order dense
output (the same interpolant as scipy's).

:class:`NativeIntegrator` is the same integrator compiled (the C extension
:mod:`dmdl.plants._native`), calling the plant's vector field as C: a catalogue model's from
``_models.h``, generated from its equations, or a user plant's compiled on first use
(:func:`native_model` says which, :func:`native_reason` why not); when there is one,
:class:`~dmdl.plants.sim.SimBackend` does a whole sample in one C call.  Its kept steps are
turned into :class:`StepRecord` objects only when asked for (a guard being located).
"""

from __future__ import annotations

__all__ = [
    "NativeIntegrator",
    "NativeSpec",
    "SampleIntegrator",
    "StepRecord",
    "STATUS_DIVERGED",
    "STATUS_ERROR_NOT_FINITE",
    "STATUS_OK",
    "STATUS_STATE_NOT_FINITE",
    "STATUS_STEP_UNDERFLOW",
    "STATUS_STEP_BUDGET",
    "MAX_STEPS_PER_SAMPLE",
    "StepBudgetExceeded",
    "native_available",
    "native_model",
    "native_wanted",
    "native_reason",
]

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Generic, TypeVar

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.plants import _dop853 as DOP853
from dmdl.errors import PlantFault

if TYPE_CHECKING:
    from dmdl.plants.base import Plant

try:  # the compiled core; absent when the package was installed without a C compiler
    from dmdl.plants import _native
except ImportError:  # pragma: no cover - depends on the build
    _native = None  # type: ignore[assignment]  # _native.pyi types the module; mypy has no "module or None"

_T = TypeVar("_T")

_A = DOP853.A
_B = DOP853.B
_C = DOP853.C
_E3 = DOP853.E3
_E5 = DOP853.E5
_D = DOP853.D
_A_EXTRA = DOP853.A_EXTRA
_C_EXTRA = DOP853.C_EXTRA
_N_STAGES = DOP853.N_STAGES
_ERR_EXP = -1.0 / (DOP853.ERROR_ESTIMATOR_ORDER + 1)
_SAFETY, _MIN_FACTOR, _MAX_FACTOR = 0.9, 0.2, 10.0
# the stage rows of A, trimmed once so the inner loop does no slicing of the tableau
_A_ROWS = [np.ascontiguousarray(_A[s, :s]) for s in range(_N_STAGES)]


@dataclass(frozen=True)
class NativeSpec:
    """How the compiled integrator evaluates a plant's vector field.

    ``model_id`` indexes the compiled catalogue (``_native.MODELS``, generated from the models'
    equations into ``_models.h``), or is -1 for a user plant compiled on first use, whose C
    function is at ``address``; ``params`` is the constant vector ``k`` (:meth:`Plant.constants`);
    ``origin`` says which: ``"catalogue"`` or the compiled library's path.
    """

    model_id: int
    params: tuple[float, ...]
    address: int = 0
    origin: str = "catalogue"


# Return codes of ``_native.Integrator.advance`` / ``.sample`` (the C enum of the same names).
STATUS_OK = 0
STATUS_ERROR_NOT_FINITE = 1  # the local error estimate is not finite
STATUS_STEP_UNDERFLOW = 2  # the step size underflowed
STATUS_STATE_NOT_FINITE = 3  # sample(): the state at the sample is not finite
STATUS_DIVERGED = 4  # sample(): max |x_i| at the sample exceeds the divergence bound
STATUS_STEP_BUDGET = 5  # more than max_steps step attempts in one interval (a stiff plant)

MAX_STEPS_PER_SAMPLE = 5000
"""Step attempts one sample interval may take before the run faults (see StepBudgetExceeded).

The catalogue's scripts take 1 to 5 steps per sample; a plant that needs thousands is stiff for
an explicit integrator (its fastest mode is far faster than the sample rate) and would run far
slower than real time: a fault that says so beats a run that stalls.  At this budget one
sample costs at most ~30 ms on the compiled path and ~1 s on the Python one."""


class StepBudgetExceeded(PlantFault):
    """The integrator took more than its step budget in one sample interval (a stiff plant)."""

    def __init__(self, t: float, max_steps: int) -> None:
        super().__init__(
            f"integration needed more than {max_steps} steps in one sample interval at t = {t:.6g} s: "
            "the plant is too stiff for an explicit integrator"
        )
        self.t, self.max_steps = t, max_steps


def _error_not_finite(t: float) -> PlantFault:
    return PlantFault(f"integration failed near t = {t:.6g} s: the state is not finite")


def _step_underflow(t: float) -> PlantFault:
    return PlantFault(f"integration step size underflow at t = {t:.6g} s (stiff or divergent state)")


@dataclass
class StepRecord:
    """One accepted step: enough to rebuild its dense output on demand."""

    t_old: float
    t: float
    y_old: NDArray
    y: NDArray
    K: NDArray  # stages, shape (n_stages + 1, n)

    def dense(self, fun: Callable[[float, NDArray], NDArray]) -> Callable[[float], NDArray]:
        """The 7th-order interpolant of the step (scipy's ``Dop853DenseOutput``)."""
        h = self.t - self.t_old
        K = np.empty((_N_STAGES + 1 + len(_C_EXTRA), self.y.size))
        K[: _N_STAGES + 1] = self.K
        for s, (a, c) in enumerate(zip(_A_EXTRA, _C_EXTRA), start=_N_STAGES + 1):
            K[s] = fun(self.t_old + c * h, self.y_old + h * (K[:s].T @ a[:s]))
        dy = self.y - self.y_old
        f_old, f_new = K[0], self.K[-1]
        F = np.empty((7, self.y.size))
        F[0] = dy
        F[1] = h * f_old - dy
        F[2] = 2 * dy - h * (f_new + f_old)
        F[3:] = h * (_D @ K)
        t_old, y_old = self.t_old, self.y_old

        def at(t: float) -> NDArray:
            x = (t - t_old) / h
            y = np.zeros_like(y_old)
            for i, f in enumerate(F[::-1]):
                y += f
                y *= x if i % 2 == 0 else 1 - x
            return y + y_old

        return at


class SampleIntegrator:
    """Integrate ``xdot = rhs(x, u)`` over sample intervals with ``u`` held.

    Parameters
    ----------
    rhs : callable ``(x (n,), u (m,)) -> (n,)``
    rtol, atol : local error tolerances of the embedded pair
    max_step : largest internal step (s)
    max_steps : step attempts allowed in one interval (:data:`MAX_STEPS_PER_SAMPLE`); more is
        a :class:`StepBudgetExceeded` fault
    """

    def __init__(
        self,
        rhs: Callable[[NDArray, NDArray], NDArray],
        *,
        rtol: float = 1e-9,
        atol: float = 1e-11,
        max_step: float = np.inf,
        max_steps: int = MAX_STEPS_PER_SAMPLE,
    ) -> None:
        self.rhs = rhs
        self.rtol, self.atol, self.max_step = rtol, atol, max_step
        if not max_steps >= 1:
            raise ValueError(f"max_steps: expected a positive number of steps, got {max_steps!r}")
        self.max_steps = int(max_steps)
        self.h: float | None = None
        self.steps: list[StepRecord] = []  # the accepted steps of the last interval
        self.n_evals = 0

    def _fun(self, u: NDArray) -> Callable[[float, NDArray], NDArray]:
        rhs = self.rhs

        def fun(t: float, y: NDArray) -> NDArray:
            return rhs(y, u)

        return fun

    def advance(self, t0: float, y0: NDArray, t1: float, u: NDArray, *, keep: bool = False) -> NDArray:
        """The state at ``t1`` from ``y0`` at ``t0`` with ``u`` held; ``keep`` stores the steps."""
        if not t1 > t0:
            # an empty interval: nothing to integrate, and no step size to learn from it
            # (an initial step of 0 would be carried into the next interval and never grow)
            self.steps = []
            return np.array(y0, dtype=float)
        try:
            return self._advance(t0, y0, t1, u, keep)
        except (ValueError, OverflowError) as exc:
            # math.sin(inf) and friends in a model's scalar fast path: the state has blown up
            if isinstance(exc, OverflowError) or "math domain" in str(exc):
                raise _error_not_finite(t0) from None
            raise

    def _advance(self, t0: float, y0: NDArray, t1: float, u: NDArray, keep: bool) -> NDArray:
        rhs = self.rhs
        y = np.array(y0, dtype=float)
        t = float(t0)
        n = y.size
        K = np.empty((_N_STAGES + 1, n))
        f = rhs(y, u)
        self.n_evals += 1
        span = t1 - t
        if self.h is None:
            self.h = self._initial_step(y, f, u, span)
        h_cap = min(self.max_step, 4.0 * span) if span > 0 else self.max_step
        h_abs = min(self.h, h_cap)
        self.steps = []
        rtol, atol = self.rtol, self.atol
        attempts, budget = 0, self.max_steps
        while t < t1:
            attempts += 1
            if attempts > budget:
                raise StepBudgetExceeded(t, budget)
            last = t + h_abs >= t1 - 1e-14 * max(1.0, abs(t1))
            h = (t1 - t) if last else h_abs
            # one Dormand-Prince 8(5,3) step
            K[0] = f
            for s in range(1, _N_STAGES):
                K[s] = rhs(y + h * (_A_ROWS[s] @ K[:s]), u)
            y_new = y + h * (_B @ K[:_N_STAGES])
            f_new = rhs(y_new, u)
            K[-1] = f_new
            self.n_evals += _N_STAGES
            scale = atol + np.maximum(np.abs(y), np.abs(y_new)) * rtol
            err5 = (_E5 @ K) / scale
            err3 = (_E3 @ K) / scale
            e5, e3 = float(err5 @ err5), float(err3 @ err3)
            # as scipy: a denominator that underflows to 0 (every error term subnormal, a state
            # decaying to rest) is taken as 1, never 0/0
            denom = (e5 + 0.01 * e3) * n
            err = abs(h) * e5 / math.sqrt(denom if denom > 0.0 else 1.0)
            if not np.isfinite(err):
                raise _error_not_finite(t)
            if err <= 1.0:
                if keep:
                    self.steps.append(StepRecord(t, t + h, y, y_new, K.copy()))
                factor = _MAX_FACTOR if err == 0 else min(_MAX_FACTOR, _SAFETY * err**_ERR_EXP)
                if not last:
                    h_abs = min(h_abs * factor, h_cap)
                elif err > 0:
                    # carry the natural step into the next interval, not the clipped one
                    h_abs = min(max(h_abs, h) * factor, h_cap)
                t = t1 if last else t + h
                y, f = y_new, f_new
            else:
                h_abs *= max(_MIN_FACTOR, _SAFETY * err**_ERR_EXP)
                if h_abs < 1e-12 * max(1.0, abs(t)):
                    raise _step_underflow(t)
        self.h = h_abs
        return y

    def _initial_step(self, y: NDArray, f: NDArray, u: NDArray, span: float) -> float:
        # Hairer-Norsett-Wanner's starting step, as in scipy's select_initial_step
        scale = self.atol + np.abs(y) * self.rtol
        d0 = np.linalg.norm(y / scale) / np.sqrt(y.size)
        d1 = np.linalg.norm(f / scale) / np.sqrt(y.size)
        h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
        h0 = min(h0, span)
        y1 = y + h0 * f
        f1 = self.rhs(y1, u)
        d2 = np.linalg.norm((f1 - f) / scale) / np.sqrt(y.size) / h0
        if d1 <= 1e-15 and d2 <= 1e-15:
            h1 = max(1e-6, h0 * 1e-3)
        else:
            h1 = (0.01 / max(d1, d2)) ** (1.0 / 8)
        return min(100 * h0, h1, span)

    def dense(self, u: NDArray) -> Callable[[float], NDArray]:
        """Dense output over the kept steps of the last interval."""
        return _dense_over(self.steps, self._fun(u))


def _dense_over(steps: Sequence[StepRecord], fun: Callable[[float, NDArray], NDArray]) -> Callable[[float], NDArray]:
    """The piecewise interpolant of consecutive steps (the last piece extrapolates beyond them)."""
    pieces = [(s.t_old, s.t, s.dense(fun)) for s in steps]

    def at(t: float) -> NDArray:
        for _t_old, t_new, p in pieces:
            if t <= t_new:
                return p(t)
        return pieces[-1][2](t)

    return at


def native_available() -> bool:
    """True when the compiled core :mod:`dmdl.plants._native` was built and imports."""
    return _native is not None


def native_wanted() -> bool:
    """False when the environment sets ``DMDL_NATIVE=0`` (the Python paths everywhere, e.g. to
    compare them with the compiled ones); the default for every ``native=None``."""
    return os.environ.get("DMDL_NATIVE", "1").strip() != "0"


def native_model(plant: Plant) -> NativeSpec | None:
    """How the compiled integrator evaluates ``plant`` (see :class:`NativeSpec`), or None when it
    must be integrated in Python (:func:`native_reason` says why)."""
    spec = _resolve(plant)
    return spec if isinstance(spec, NativeSpec) else None


def native_reason(plant: Plant) -> str:
    """Which integrator runs ``plant`` and why, in words (for ``dmdl plants NAME``)."""
    if not native_wanted():
        return "Python (DMDL_NATIVE=0)"
    spec = _resolve(plant)
    if isinstance(spec, NativeSpec):
        return ("compiled (the catalogue's C, generated from its equations)" if spec.model_id >= 0
                else f"compiled on first use from its equations ({spec.origin})")
    return f"Python ({spec})"


def _resolve(plant: Plant) -> NativeSpec | str:
    from dmdl.plants.base import _overrides

    if _native is None:
        return "the compiled core dmdl.plants._native is not built"
    cls = type(plant)
    if getattr(cls, "equations", None) is None:
        return "the plant has no equations (it gives its own _f)"
    if _overrides(cls) or any(a in getattr(plant, "__dict__", {}) for a in ("_f", "_f1", "rhs", "equations")):
        # the compiled model would integrate the equations, not what this plant's f says
        return "the plant overrides _f, _f1 or rhs"
    from dmdl.plants.codegen import compiled_model, model_key

    params = plant._kvalues
    entry = _native.MODELS.get(model_key(cls))
    if entry is not None:
        model_id, n, m, n_params, names = entry
        if (n, m) == (plant.n_states, plant.n_inputs) and tuple(names.split()) == tuple(plant.constants()):
            return NativeSpec(int(model_id), params)
        return "the compiled catalogue is stale (run `python -m dmdl.plants.codegen` and reinstall)"
    compiled = compiled_model(plant)
    if isinstance(compiled, str):
        return compiled
    return NativeSpec(-1, params, compiled.address, str(compiled.path))


def _bounds(u_max: ArrayLike, m: int) -> list[float]:
    return np.broadcast_to(np.asarray(u_max, dtype=float), (m,)).tolist()


class _CField(Generic[_T]):
    """An attribute of :class:`NativeIntegrator` that is the same-named field of its C object."""

    def __init__(self, name: str, doc: str) -> None:
        self.name, self.__doc__ = name, doc

    def __get__(self, obj: NativeIntegrator | None, owner: type | None = None) -> _T:
        if obj is None:
            return self  # type: ignore[return-value]  # the class attribute: the descriptor itself
        return getattr(obj._c, self.name)

    def __set__(self, obj: NativeIntegrator, value: _T) -> None:
        setattr(obj._c, self.name, value)


class NativeIntegrator:
    """:class:`SampleIntegrator` compiled: DOP853 over sample intervals on a C vector field.

    The same public interface (``advance``, ``h``, ``steps``, ``n_evals``, ``dense``), the
    same algorithm step for step and the same faults, with the plant's vector field evaluated
    in C.  Not bit-identical to the Python path: the error estimate cancels, so the order of
    its sums (a C loop here, the run-time BLAS kernel there) moves step sizes by up to ~1e-6
    relative; the states agree to the integration tolerance (docs/plants.md has the figures).
    Build one with :meth:`for_plant`.  :attr:`sample` is the fused per-sample call that
    :class:`~dmdl.plants.sim.SimBackend` uses: clip the input to ``u_max``, integrate keeping the
    steps, check the result against ``divergence``; it returns a ``STATUS_*`` code.

    Parameters
    ----------
    model_id, params : the C model and its constant vector (see :class:`NativeSpec`)
    n, m : numbers of states and inputs
    rtol, atol, max_step, max_steps : as for :class:`SampleIntegrator`
    u_max : input bounds applied by :attr:`sample` (None: none)
    divergence : :attr:`sample` reports ``STATUS_DIVERGED`` beyond this ``max |x_i|``
    """

    def __init__(
        self,
        model_id: int,
        params: Sequence[float],
        n: int,
        m: int,
        *,
        rtol: float = 1e-9,
        atol: float = 1e-11,
        max_step: float = np.inf,
        u_max: ArrayLike | None = None,
        divergence: float = np.inf,
        max_steps: int = MAX_STEPS_PER_SAMPLE,
        address: int = 0,
    ) -> None:
        if _native is None:
            raise RuntimeError("the compiled integrator dmdl.plants._native is not built")
        bounds = None if u_max is None else _bounds(u_max, m)
        self._c = _native.Integrator(int(model_id), tuple(params), n, m, rtol, atol, max_step, bounds, divergence,
                                     int(max_steps), int(address))
        self.model_id, self.params = int(model_id), self._c.params
        self.n, self.m = n, m
        #: ``sample(t0, t1, y, u, out) -> status``: one whole sample in one C call
        self.sample: Callable[[float, float, NDArray, NDArray, NDArray], int] = self._c.sample
        self._steps: list[StepRecord] = []
        self._steps_of = -1  # the C call count the cached steps belong to

    @classmethod
    def for_plant(cls, plant: Plant, **kwargs: object) -> NativeIntegrator | None:
        """The native integrator of ``plant``, or None (no extension, or no C model)."""
        if _native is None:
            return None
        spec = native_model(plant)
        if spec is None:
            return None
        return cls(spec.model_id, spec.params, plant.n_states, plant.n_inputs, address=spec.address,
                   **kwargs)  # type: ignore[arg-type]

    # -- the SampleIntegrator interface ----------------------------------------------------

    # the integrator's settings and counters live in the C object; these read and write them
    h = _CField[float | None]("h", "The step size carried into the next interval (None before the first one).")
    n_evals = _CField[int]("n_evals", "Evaluations of the vector field, counted as SampleIntegrator counts them.")
    rtol = _CField[float]("rtol", "Relative tolerance of the embedded pair.")
    atol = _CField[float]("atol", "Absolute tolerance of the embedded pair.")
    max_step = _CField[float]("max_step", "Largest internal step (s).")
    max_steps = _CField[int]("max_steps", "Step attempts allowed in one interval (then STATUS_STEP_BUDGET).")
    divergence = _CField[float]("divergence", "sample() reports STATUS_DIVERGED beyond this max |x_i|.")

    @property
    def u_max(self) -> tuple[float, ...]:
        """The bounds :attr:`sample` clips the input to (inf: none)."""
        return self._c.u_max

    @u_max.setter
    def u_max(self, value: ArrayLike | None) -> None:
        self._c.u_max = None if value is None else _bounds(value, self.m)

    @property
    def last_u(self) -> NDArray:
        """The clipped input of the last successful :attr:`sample`."""
        return np.array(self._c.last_u)

    def rhs(self, x: NDArray, u: NDArray) -> NDArray:
        """The C vector field at one state and input."""
        out = np.empty(self.n)
        self._c.rhs(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(u, dtype=float), out)
        return out

    def advance(self, t0: float, y0: NDArray, t1: float, u: NDArray, *, keep: bool = False) -> NDArray:
        """The state at ``t1`` from ``y0`` at ``t0`` with ``u`` held; ``keep`` stores the steps."""
        y = np.ascontiguousarray(y0, dtype=float)
        u = np.ascontiguousarray(u, dtype=float)
        out = np.empty(self.n)
        status = self._c.advance(float(t0), float(t1), y, u, out, bool(keep))
        if status:
            raise self.fault(status)
        return out

    def fault(self, status: int) -> PlantFault:
        """The :class:`PlantFault` of an integration status (as :class:`SampleIntegrator` raises it)."""
        if status == STATUS_ERROR_NOT_FINITE:
            return _error_not_finite(self._c.fault_t)
        if status == STATUS_STEP_UNDERFLOW:
            return _step_underflow(self._c.fault_t)
        if status == STATUS_STEP_BUDGET:
            return StepBudgetExceeded(self._c.fault_t, self._c.max_steps)
        raise ValueError(f"not an integration fault status: {status!r}")

    @property
    def steps(self) -> list[StepRecord]:
        """The accepted steps of the last interval (built from the C records on first access)."""
        calls = self._c.calls
        if self._steps_of != calls:
            n, rows = self.n, _N_STAGES + 1
            self._steps = [
                StepRecord(t_old, t_new, np.frombuffer(y_old).copy(), np.frombuffer(y_new).copy(),
                           np.frombuffer(K).reshape(rows, n).copy())
                for t_old, t_new, y_old, y_new, K in self._c.kept()
            ]
            self._steps_of = calls
        return self._steps

    def dense(self, u: NDArray | None = None) -> Callable[[float], NDArray]:
        """Dense output over the kept steps of the last interval (``u``: the held input,
        by default that of the last :attr:`sample`)."""
        u = self.last_u if u is None else np.ascontiguousarray(u, dtype=float)
        rhs = self.rhs

        def fun(t: float, y: NDArray) -> NDArray:
            return rhs(y, u)

        return _dense_over(self.steps, fun)
