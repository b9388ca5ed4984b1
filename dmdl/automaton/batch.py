"""The batch engine: one checked plan run for N trajectories at once (``dmdl verify``, ``sweep``).

:class:`BatchExecutor` is :class:`~dmdl.automaton.executor.Executor` on the simulated plant for
``N`` trajectories that each carry their own state, mode, guard memory, controller memory, input
history, sensor noise and (with perturbed parameters) their own plant.  One control sample is,
for every trajectory still running, the five steps of a single run in the same order
(invariant and the run's end, transitions, input, publish, advance), each step one array
operation per *group* of trajectories in the same atom; the rare events (an atom's start, a
transition, a fault) are handled trajectory by trajectory with the single run's own rules, so
that a batch gives the statuses, transitions and faults a loop of single runs gives (the test
suite checks it on random samples of every script in ``scripts/``).

Vectorised parts: the guards of every specification (:mod:`dmdl.automaton.vguards`; a
comparison of the expression language is evaluated per trajectory), the controllers that have a
batch form (:meth:`dmdl.control.base.Controller.batch`: LQR and every hold law, the affine atom,
the swing-up pulses); any other controller runs one copy per trajectory, correctly and slower,
and :attr:`BatchResult.fallbacks` names it.  The plant is integrated by
:func:`dmdl.plants.batch.batch_integrator`: every trajectory with its own error control, landing
on every sample instant.

What a batch does not do that a single run does: it does not locate guards between samples (the
transitions are at the same samples; ``t_located`` is not reported) and has no ``continuous``
mode, no log, no observer and no rig.
"""

from __future__ import annotations

__all__ = ["BatchExecutor", "BatchResult", "Sensor"]

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmdl.automaton.executor import never_caught_message, never_ended_message
from dmdl.automaton.plan import AtomPlan, Plan
from dmdl.automaton.vguards import BatchGuard, lower_batch
from dmdl.control.base import BatchController, Controller
from dmdl.plants.batch import batch_integrator
from dmdl.plants.sim import quantize_angles, sample_fault

#: how many samples of sensor noise are drawn at once for each trajectory (one generator call)
_NOISE_BLOCK = 64


def _at(A: NDArray, rows: NDArray) -> NDArray:
    """``A[rows]`` to read; ``A`` itself when ``rows`` are all of its rows (they are sorted and
    distinct wherever the engine makes them), the common case that needs no copy."""
    return A if len(rows) == len(A) else A[rows]


@dataclass(frozen=True)
class Sensor:
    """What the simulated plant's measurement adds to the state: Gaussian noise of standard
    deviation ``noise`` on every coordinate, then the angles read through a ``bits``-bit
    resolver (rounded to the nearest of ``2**bits`` steps per turn; None: exact)."""

    noise: float = 0.0
    bits: int | None = None

    def quantize(self, X: NDArray, angles: NDArray) -> NDArray:
        """``X`` (``(n,)`` or ``(k, n)``) with the coordinates in ``angles`` (a mask) quantized."""
        if self.bits is None or not angles.any():
            return X
        return quantize_angles(X, angles, self.bits)


class _PerTrajectory(BatchController):
    """A controller with no batch form: one scalar copy per trajectory (made at its start)."""

    def __init__(self, make: Any, template: Controller, size: int) -> None:
        super().__init__(size, template.n_inputs)
        self.make = make
        self.phases = tuple(template.phases)
        self.duration = template.duration
        self.copies: dict[int, Controller] = {}

    def _reset(self, rows: NDArray, X: NDArray) -> None:
        for k, r in enumerate(rows.tolist()):
            c = self.make()
            c.reset(float(self.t0[r]), X[k])
            self.copies[r] = c
            self.phase[r] = self.phases.index(c.phase)

    def __call__(self, rows: NDArray, t: float, X: NDArray) -> NDArray:
        U = np.empty((len(rows), self.n_inputs))
        for k, r in enumerate(rows.tolist()):
            c = self.copies[r]
            U[k] = c(t, X[k])
            self.phase[r] = self.phases.index(c.phase)
        return U

    def finished(self, rows: NDArray, t: float, X: NDArray) -> NDArray[np.bool_]:
        return np.array([self.copies[r].finished(t, X[k]) for k, r in enumerate(rows.tolist())], dtype=bool)

    def phase_reason(self, row: int) -> str:
        return self.copies[row].phase_reason


class _FactoryGuard(BatchGuard):
    """A guard given only as a factory (no specification): one scalar guard per trajectory."""

    vectorised = False

    def __init__(self, size: int, make: Any) -> None:
        super().__init__(size)
        self.make = make
        self.copies: dict[int, Any] = {}
        self.description = make().description

    def _ctx(self, tau: float, x: NDArray, u: NDArray) -> Any:
        from dmdl.automaton.guards import GuardContext

        return GuardContext(float(tau), x, u)

    def reset(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> None:
        for k, r in enumerate(rows.tolist()):
            g = self.copies[r] = self.make()
            g.reset(self._ctx(tau[k], X[k], U[k]))

    def value(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> NDArray:
        return np.array([self.copies[r].value(self._ctx(tau[k], X[k], U[k])) for k, r in enumerate(rows.tolist())])

    def fires(self, rows: NDArray, tau: NDArray, X: NDArray, U: NDArray) -> NDArray[np.bool_]:
        return np.array([self.copies[r].fires(self._ctx(tau[k], X[k], U[k])) for k, r in enumerate(rows.tolist())],
                        dtype=bool)


@dataclass
class _AtomRuntime:
    """One atom of the string for every trajectory: its controller copies and guards."""

    plan: AtomPlan
    controller: BatchController
    until: BatchGuard | None
    invariant: BatchGuard | None
    multi_phase: bool
    fallback: str = ""

    def mode(self, phase: int) -> str:
        return f"{self.plan.name}.{self.controller.phases[phase]}" if self.multi_phase else self.plan.name


@dataclass
class BatchResult:
    """The outcome of every trajectory of a batch.

    ``status[i]``, ``fault[i]``, ``transitions[i]``, ``atoms[i]``, ``cut[i]`` are those of
    trajectory ``i`` as :class:`~dmdl.automaton.executor.RunResult` has them; ``final_state``
    is ``(N, n)``; ``fallbacks`` maps an atom to why it ran per trajectory (its controller or
    a guard has no batch form); ``integrator`` is "native" or "numpy".
    """

    plan: Plan
    status: list[str]
    fault: list[dict[str, Any] | None]
    transitions: list[list[dict[str, Any]]]
    atoms: list[list[dict[str, Any]]]
    cut: list[dict[str, Any] | None]
    final_state: NDArray
    duration_s: NDArray
    samples: NDArray
    max_abs_u: NDArray
    fallbacks: dict[str, str] = field(default_factory=dict)
    integrator: str = ""

    def __len__(self) -> int:
        return len(self.status)


class _RowFault(Exception):
    """A fault of one trajectory (the batch twin of the executor's internal fault)."""

    def __init__(self, kind: str, message: str, **info: Any) -> None:
        super().__init__(message)
        self.kind, self.message, self.info = kind, message, info


class BatchExecutor:
    """Run ``plan`` for ``N`` trajectories on the simulated plant.

    Parameters
    ----------
    plan : the checked plan (its controllers are designed on the script's plant)
    x0 : ``(N, n)`` start states (default: the plan's start for every trajectory)
    constants : ``(N, p)`` each trajectory's plant constants (``plant.constants()`` order) when
        the simulated plants differ from the plan's (``--param``); None: the plan's plant
    actuator_u_max : the bound the plant's actuator clips to (``--u-max``: tighter than the
        script's, to which every command is saturated first); default the script's
    sensor : measurement noise and resolution
    noise_rngs : one numpy Generator per trajectory for the sensor noise (needed when
        ``sensor.noise > 0``)
    delay : samples of input delay (the plant gets the input commanded ``delay`` samples before)
    until : stop every trajectory at this run time (as ``dmdl run --until``)
    native : as :func:`~dmdl.plants.batch.batch_integrator`
    """

    def __init__(self, plan: Plan, N: int, *, x0: NDArray | None = None, constants: NDArray | None = None,
                 actuator_u_max: Any = None, sensor: Sensor | None = None, noise_rngs: list[Any] | None = None,
                 delay: int = 0, until: float | None = None, native: bool | None = None,
                 max_jumps_per_instant: int = 16, max_jumps_per_second: float = 100.0,
                 max_transitions: int = 20_000, divergence: float = 1e6) -> None:
        self.plan, self.N = plan, int(N)
        plant = self.plant = plan.plant
        self.n, self.m = plant.n_states, plant.n_inputs
        self.x0 = np.tile(plan.x0, (N, 1)) if x0 is None else np.array(x0, dtype=float).reshape(N, self.n)
        self.sensor = sensor or Sensor()
        if self.sensor.noise > 0 and (noise_rngs is None or len(noise_rngs) != N):
            raise ValueError("sensor noise needs one generator per trajectory")
        self.noise_rngs = noise_rngs
        if not (isinstance(delay, int) and delay >= 0):
            raise ValueError(f"delay: expected a whole number of samples >= 0, got {delay!r}")
        self.delay = delay
        self.until = until
        self.max_jumps_per_instant = max_jumps_per_instant
        self.max_jumps_per_second = max_jumps_per_second
        self.max_transitions = max(2, int(max_transitions))
        bound = plan.u_max if actuator_u_max is None else np.minimum(
            plan.u_max, np.broadcast_to(np.asarray(actuator_u_max, float), plan.u_max.shape))
        self.integrator = batch_integrator(plant, constants, native=native, u_max=bound, divergence=divergence)
        self.divergence = divergence
        self._angles = plant.angle_mask

    # -- per-trajectory events -----------------------------------------------------------------

    def _record(self, i: int, kind: str, message: str, t: float, x: NDArray, guard: str | None,
                **extra: Any) -> None:
        a = self.atom[i]
        rt = self.rt[a] if a >= 0 else None
        self.fault[i] = {
            "kind": kind, "message": message, "t": round(float(t), 9),
            "mode": rt.mode(int(self.seen_phase[i])) if rt else None,
            "atom": rt.plan.name if rt else None, "guard": guard,
            "state": {n: (float(v) if math.isfinite(v) else None) for n, v in zip(self.plant.state_names, x)},
            **extra,
        }
        self.status[i] = "faulted"
        if rt is not None:
            self._close_atom(i, t, "fault")
        self._finish(i, t)

    def _fault(self, i: int, exc: _RowFault, t: float, x: NDArray) -> None:
        info = exc.info
        extra = {k: v for k, v in info.items() if k not in ("state", "guard", "mode")}
        self._record(i, exc.kind, exc.message, t, np.asarray(info.get("state", x), dtype=float), info.get("guard"),
                     **extra)

    def _finish(self, i: int, t: float) -> None:
        if self.alive[i]:
            self._n_alive -= 1
        self.alive[i] = False
        self.t_end[i] = t

    def _close_atom(self, i: int, t: float, why: str) -> None:
        recs = self.atom_records[i]
        if recs and recs[-1]["end_s"] is None:
            recs[-1]["end_s"] = round(t, 9)
            recs[-1]["ended_by"] = why

    def _jump(self, i: int, t: float, src: str, dst: str, guard: str, x: NDArray) -> None:
        self.j[i] += 1
        rec: dict[str, Any] = {"t": round(t, 9), "j": int(self.j[i]), "from": src, "to": dst, "guard": guard}
        trs = self.transitions[i]
        if len(trs) >= self.max_transitions:
            del trs[self.max_transitions // 2]
        trs.append(rec)
        times = self.jump_times[i]
        times.append(t)
        while times and times[0] < t - 1.0:
            times.popleft()
        if len(times) > self.max_jumps_per_second:
            raise _RowFault("chattering", f"more than {self.max_jumps_per_second:g} transitions within 1 s "
                            f"(last: {src} -> {dst} on '{guard}')", guard=guard, mode=src, state=x)

    def _never_caught(self, i: int, x: NDArray, when: str) -> _RowFault:
        rt = self.rt[self.atom[i]]
        inv = rt.invariant
        assert inv is not None
        return _RowFault("never-caught", never_caught_message(rt.plan, inv.description, when), guard=inv.description,
                         state=x, dwell_s=rt.plan.catch_dwell)

    def _check_caught(self, i: int, x: NDArray, why: str) -> None:
        rt = self.rt[self.atom[i]]
        if rt.plan.kind == "hold" and rt.invariant is not None and not self.inv_entered[i]:
            raise self._never_caught(i, x, f"before it ended ({why})")

    def _never_ended(self, i: int, x: NDArray, lim: float) -> _RowFault:
        rt = self.rt[self.atom[i]]
        a = rt.plan
        message, guard = never_ended_message(a, rt.until.description if rt.until is not None else None, lim)
        return _RowFault("never-ended", message, guard=guard, state=x, limit_s=lim, limit_reason=a.limit_reason)

    # -- atoms ---------------------------------------------------------------------------------

    def _runtime(self, index: int) -> _AtomRuntime:
        a = self.plan.atoms[index]
        template = a.make_controller()
        ctrl = template.batch(self.N)
        why = ""
        if ctrl is None:
            ctrl = _PerTrajectory(a.make_controller, template, self.N)
            why = f"controller {a.controller_name or type(template).__name__} has no batch form"

        def guard(spec: Any, make: Any) -> BatchGuard | None:
            if spec is not None:
                return lower_batch(spec, a.plant or self.plant, self.N)
            return None if make is None else _FactoryGuard(self.N, make)

        until, inv = guard(a.until, a.make_until), guard(a.invariant, a.make_invariant)
        slow = [g.description for g in (until, inv) if g is not None and not g.vectorised]
        if slow:
            why = "; ".join(filter(None, [why, "guard " + ", ".join(slow) + " is evaluated per trajectory"]))
        return _AtomRuntime(a, ctrl, until, inv, len(ctrl.phases) > 1, why)

    def _begin(self, index: int, rows: NDArray, t: float) -> None:
        """Start atom ``index`` for ``rows`` at ``t`` (Executor._begin)."""
        if index not in self.rt:
            self.rt[index] = self._runtime(index)
        rt = self.rt[index]
        X, U = self.X[rows], self.U[rows]
        self.atom[rows] = index
        self.t_start[rows] = t
        rt.controller.reset(rows, t, X)
        tau = np.zeros(len(rows))
        if rt.until is not None:
            rt.until.reset(rows, tau, X, U)
        if rt.invariant is not None:
            rt.invariant.reset(rows, tau, X, U)
            with np.errstate(invalid="ignore"):
                self.inv_entered[rows] = rt.invariant.value(rows, tau, X, U) >= 0
            self._guard_errors(rt.invariant, t)
        else:
            self.inv_entered[rows] = False
        self.seen_phase[rows] = rt.controller.phase[rows]
        start = round(t, 9)
        for r in rows.tolist():
            self.atom_records[r].append({"name": rt.plan.name, "start_s": start, "end_s": None, "ended_by": None})

    def _guard_errors(self, g: BatchGuard, t: float) -> None:
        for r, msg in list(g.errors.items()):
            g.errors.pop(r)
            if self.alive[r]:
                rt = self.rt[self.atom[r]]
                self._record(r, "trigger", f"a trigger of atom '{rt.plan.name}' cannot be evaluated at "
                             f"t = {t:.4f} s: {msg}", t, self.X[r], None)

    def _groups(self, rows: NDArray) -> list[tuple[int, NDArray]]:
        atoms = _at(self.atom, rows)
        if atoms.size and (atoms == atoms[0]).all():
            return [(int(atoms[0]), rows)]
        return [(int(a), rows[atoms == a]) for a in np.unique(atoms)]

    # -- the run -------------------------------------------------------------------------------

    def run(self) -> BatchResult:
        """Run every trajectory to its end."""
        N, plan = self.N, self.plan
        self.alive = np.ones(N, bool)
        self._n_alive = N
        self._all = np.arange(N)
        self.status: list[str] = ["completed"] * N
        self.fault: list[dict[str, Any] | None] = [None] * N
        self.cut: list[dict[str, Any] | None] = [None] * N
        self.transitions: list[list[dict[str, Any]]] = [[] for _ in range(N)]
        self.atom_records: list[list[dict[str, Any]]] = [[] for _ in range(N)]
        self.jump_times: list[deque[float]] = [deque() for _ in range(N)]
        self.j = np.zeros(N, dtype=np.int64)
        self.samples = np.zeros(N, dtype=np.int64)
        self.max_abs_u = np.zeros(N)
        self.t_end = np.zeros(N)
        self.atom = np.full(N, -1, dtype=np.int64)
        self.t_start = np.zeros(N)
        self.inv_entered = np.zeros(N, bool)
        self.seen_phase = np.zeros(N, dtype=np.int64)
        self.rt: dict[int, _AtomRuntime] = {}
        self._pending_jump: dict[int, tuple[str, str]] = {}
        self.integrator.start(N)
        self._noise_buf = np.zeros((N, 0, self.n))
        self._noise_at = 0
        self._fifo: deque[NDArray] = deque(np.zeros((N, self.m)) for _ in range(self.delay))
        # the plant starts at x0; the first sample is its measurement
        self.t = 0.0
        self.x_true = self.x0.copy()
        self.X = self._measure(self.x_true)
        self.U = np.zeros((N, self.m))
        if plan.atoms:
            self._begin(0, np.arange(N), 0.0)
        while self.alive.any():
            self._sample()
        return BatchResult(plan, self.status, self.fault, self.transitions, self.atom_records, self.cut,
                           self.X.copy(), self.t_end.copy(), self.samples.copy(), self.max_abs_u.copy(),
                           {rt.plan.name: rt.fallback for rt in self.rt.values() if rt.fallback},
                           self.integrator.kind)

    def _measure(self, X: NDArray) -> NDArray:
        s = self.sensor
        Y = X.copy()
        if s.noise > 0:
            assert self.noise_rngs is not None
            if self._noise_at >= self._noise_buf.shape[1]:
                # each trajectory's own stream, in the order a single run draws it
                self._noise_buf = np.stack([g.standard_normal((_NOISE_BLOCK, self.n)) for g in self.noise_rngs])
                self._noise_at = 0
            Y = Y + s.noise * self._noise_buf[:, self._noise_at, :]
            self._noise_at += 1
        return s.quantize(Y, self._angles)

    def _rows(self) -> NDArray:
        if self._n_alive == self.N:
            return self._all
        return np.flatnonzero(self.alive)

    def _sample(self) -> None:
        t = self.t
        rows = self._rows()
        # 1. invariant: a finite state, and each hold in (or on its way into) its region
        X = self.X
        if not np.isfinite(_at(X, rows)).all():
            bad = ~np.all(np.isfinite(X[rows]), axis=1)
            for r in rows[bad].tolist():
                self._record(r, "non-finite", "the state is not finite", t, X[r], None)
            rows = self._rows()
        for a, g in self._groups(rows):
            rt = self.rt[a]
            inv = rt.invariant
            if inv is None:
                continue
            tau = t - _at(self.t_start, g)
            inside = inv.value(g, tau, _at(X, g), _at(self.U, g)) >= 0  # (NaN compares False, no warning)
            self._guard_errors(inv, t)
            before = self.inv_entered[g]
            self.inv_entered[g] = before | inside
            left = ~inside & before & (rt.plan.on_exit == "fault")
            late = ~inside & ~before & (tau >= rt.plan.catch_dwell - 1e-9)
            for k in np.flatnonzero(left | late).tolist():
                r = int(g[k])
                if not self.alive[r]:
                    continue
                if left[k]:
                    exc = _RowFault("left-region", f"left {inv.description} during hold '{rt.plan.name}'",
                                    guard=inv.description, state=X[r])
                else:
                    exc = self._never_caught(r, X[r], f"within {rt.plan.catch_dwell:g} s")
                self._fault(r, exc, t, X[r])
        rows = self._rows()
        if rows.size == 0:
            return
        # 1. the run's own end, then --until
        plan = self.plan
        if plan.duration is not None and t >= plan.duration - 1e-9:
            self._stop_all(rows, t, f"run for {plan.duration:g} s", True)
            return
        if self.until is not None and t >= self.until - 1e-9:
            self._stop_all(rows, t, f"--until {self.until:g} s", False)
            return
        # 2. transitions
        self._transitions(rows, t)
        rows = self._rows()
        if rows.size == 0:
            return
        # 3. input
        U_all = np.zeros((self.N, self.m))
        for a, g in self._groups(rows):
            rt = self.rt[a]
            u = rt.controller(g, t, _at(X, g))
            ph = _at(rt.controller.phase, g)
            moved = np.flatnonzero(ph != _at(self.seen_phase, g))
            for k in moved.tolist():
                r = int(g[k])
                src = rt.mode(int(self.seen_phase[r]))
                self.seen_phase[r] = ph[k]
                try:
                    self._jump(r, t, src, rt.mode(int(ph[k])),
                               rt.controller.phase_reason(r) or f"phase {rt.controller.phases[ph[k]]}", X[r])
                except _RowFault as exc:
                    self._fault(r, exc, t, X[r])
            finite = np.all(np.isfinite(u), axis=1)
            for k in np.flatnonzero(~finite).tolist():
                r = int(g[k])
                if self.alive[r]:
                    self._fault(r, _RowFault("non-finite-input", f"controller of '{rt.plan.name}' returned "
                                             f"{u[k].tolist()}", state=X[r]), t, X[r])
            U_all[g] = u
        rows = self._rows()
        if rows.size == 0:
            return
        U = np.clip(_at(U_all, rows), -plan.u_max, plan.u_max)
        self.U[rows] = U
        self.max_abs_u[rows] = np.maximum(_at(self.max_abs_u, rows), np.max(np.abs(U), axis=1))
        # 4. publish
        self.samples[rows] += 1
        # 5. advance: the plant gets the input sent `delay` samples before
        if self.delay:
            full = self.U.copy()
            self._fifo.append(full)
            applied = self._fifo.popleft()[rows]
        else:
            applied = U
        t1 = t + plan.dt
        Xn, status = self.integrator.sample(t, t1, _at(self.x_true, rows), applied, rows)
        for k in np.flatnonzero(status).tolist():
            r = int(rows[k])
            self._record(r, "plant", self._plant_message(int(status[k]), r, t, t1, applied[k]), t, X[r], None)
        ok = status == 0
        if rows.size == self.N and ok.all():
            self.x_true = Xn  # every row moved on: no scatter (Xn is a fresh array)
        else:
            self.x_true[rows[ok]] = Xn[ok]
        self.t = t1
        Xm = self._measure(self.x_true)
        if rows.size == self.N and ok.all():
            self.X = Xm
        else:
            alive = self.alive
            self.X[alive] = Xm[alive]

    def _plant_message(self, status: int, r: int, t0: float, t1: float, u: NDArray) -> str:
        """A single run's text for the plant fault of row ``r`` (:func:`dmdl.plants.sim.sample_fault`;
        a too-stiff message names the script's plant, not a ``--param`` draw of it)."""
        assert self.integrator.fault_t is not None
        return str(sample_fault(status, plant=self.plant, x=self.x_true[r], u=np.asarray(u, dtype=float),
                                t0=t0, t1=t1, dt=self.plan.dt, fault_t=float(self.integrator.fault_t[r]),
                                divergence=self.divergence, max_steps=self.integrator.max_steps))

    def _end_reasons(self, a: int, g: NDArray, t: float) -> tuple[NDArray, NDArray, dict[int, tuple[str, bool]]]:
        """Which rows of group ``g`` (atom ``a``) end at this sample, a code per row (0 runs on,
        1 ``until``, 2 duration, 3 the controller's natural end) and each code's text and
        whether it is the duration (Executor._end_reason, in its order)."""
        rt = self.rt[a]
        p = rt.plan
        X, U = _at(self.X, g), _at(self.U, g)
        tau = t - _at(self.t_start, g)
        k = len(g)
        fired = np.zeros(k, bool)
        code = np.zeros(k, dtype=np.int64)
        if rt.until is not None:
            f = rt.until.fires(g, tau, X, U)  # first: it updates its memory at every sample
            fired |= f
            code[f] = 1
        if p.duration is not None:
            d = ~fired & (tau >= p.duration - 1e-9)
            fired |= d
            code[d] = 2
        rest = np.flatnonzero(~fired)
        if rest.size and (rt.controller.duration is not None or isinstance(rt.controller, _PerTrajectory)):
            nat = rt.controller.finished(g[rest], t, X[rest])
            fired[rest[nat]] = True
            code[rest[nat]] = 3
        texts = {1: (f"until {rt.until.description}" if rt.until else "", False),
                 2: (f"after {p.duration:g} s" if p.duration is not None else "", True),
                 3: (f"{p.controller_name or p.kind} complete", False)}
        return fired, code, texts

    def _transitions(self, rows: NDArray, t: float) -> None:
        plan = self.plan
        jumps_here = np.zeros(self.N, dtype=np.int64)
        pending = rows
        while pending.size:
            moved: dict[int, list[int]] = {}
            for a, g in self._groups(pending):
                rt = self.rt[a]
                fired, code, texts = self._end_reasons(a, g, t)
                if rt.until is not None:
                    self._guard_errors(rt.until, t)
                for k in np.flatnonzero(fired).tolist():
                    r = int(g[k])
                    if not self.alive[r]:
                        continue
                    text, by_duration = texts[int(code[k])]
                    x = self.X[r]
                    try:
                        if by_duration:
                            self._check_caught(r, x, text)
                        src = rt.mode(int(self.seen_phase[r]))
                        nxt = a + 1
                        if nxt >= len(plan.atoms):
                            self._close_atom(r, t, text)
                            if plan.duration is None:
                                self._jump(r, t, src, "end", text, x)
                                self._finish(r, t)
                                continue
                            raise _RowFault("no-atom", f"atom '{rt.plan.name}' ended at t = {t:.3f} s, before the "
                                            f"run's {plan.duration:g} s, and no atom follows", state=x)
                        self._close_atom(r, t, text)
                        moved.setdefault(nxt, []).append(r)
                        self._pending_jump[r] = (src, text)
                    except _RowFault as exc:
                        self._fault(r, exc, t, x)
            started = []
            for nxt, rs in moved.items():
                arr = np.array(rs, dtype=np.int64)
                self._begin(nxt, arr, t)
                rt = self.rt[nxt]
                for r in rs:
                    if not self.alive[r]:
                        continue
                    src, text = self._pending_jump.pop(r)
                    try:
                        self._jump(r, t, src, rt.mode(int(self.seen_phase[r])), text, self.X[r])
                        jumps_here[r] += 1
                        if jumps_here[r] > self.max_jumps_per_instant:
                            raise _RowFault("zeno", f"{jumps_here[r]} transitions at t = {t:.4f} s without time "
                                            f"passing (last guard '{text}')", guard=text, state=self.X[r])
                        started.append(r)
                    except _RowFault as exc:
                        self._fault(r, exc, t, self.X[r])
            pending = np.array(sorted(started), dtype=np.int64)
        rows = self._rows()
        for a, g in self._groups(rows):
            lim = self.rt[a].plan.limit
            if lim is None:
                continue
            over = np.flatnonzero(t - self.t_start[g] >= lim - 1e-9)
            for k in over.tolist():
                r = int(g[k])
                self._fault(r, self._never_ended(r, self.X[r], lim), t, self.X[r])

    def _stop_all(self, rows: NDArray, t: float, by: str, by_run: bool) -> None:
        """A limit of the run at this sample for every row (Executor._stop)."""
        plan = self.plan
        last_index = len(plan.atoms) - 1
        for a, g in self._groups(rows):
            rt = self.rt[a]
            p = rt.plan
            last = a == last_index
            endless = p.duration is None and p.make_until is None and rt.controller.duration is None
            if last and endless and (by_run or plan.duration is None):
                for r in g.tolist():
                    try:
                        self._check_caught(r, self.X[r], by)
                        self._close_atom(r, t, by)
                        self._finish(r, t)
                    except _RowFault as exc:
                        self._fault(r, exc, t, self.X[r])
                continue
            if last:
                fired, code, texts = self._end_reasons(a, g, t)
                if rt.until is not None:
                    self._guard_errors(rt.until, t)
            else:
                fired, code, texts = np.zeros(len(g), bool), np.zeros(len(g), dtype=np.int64), {}
            for k, r in enumerate(g.tolist()):
                if not self.alive[r]:
                    continue
                try:
                    if fired[k]:
                        text, by_duration = texts[int(code[k])]
                        if by_duration:
                            self._check_caught(r, self.X[r], text)
                        self._close_atom(r, t, text)
                    else:
                        self.cut[r] = {"atom": p.name, "mode": rt.mode(int(self.seen_phase[r])), "t": round(t, 9),
                                       "by": by, "atom_elapsed_s": round(t - float(self.t_start[r]), 9),
                                       "not_run": [q.name for q in plan.atoms[a + 1:]]}
                        self.status[r] = "cut"
                        self._close_atom(r, t, by)
                    self._finish(r, t)
                except _RowFault as exc:
                    self._fault(r, exc, t, self.X[r])
