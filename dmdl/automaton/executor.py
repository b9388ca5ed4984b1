"""Run a :class:`~dmdl.automaton.plan.Plan` as a hybrid automaton on a plant backend.

The control law is sampled and held at the plan's rate, as on the rig.  At each sample
(:meth:`Executor.sample`) the executor, in this order:

1. **invariant**: checks the state is finite and the running hold's invariant (leaving its
   region of attraction is a fault unless the script says otherwise), and the run's own end;
2. **transitions**: evaluates the ending conditions of the running atom (duration, ``until``
   guard, a train's natural end) and takes every transition that fires, hybrid time ``(t, j)``
   counting the jumps;
3. **input**: asks the controller for ``u`` and saturates it (a rig gets its COMMAND now);
4. **publish**: logs the row and tells the observer;
5. **advance**: steps the backend to the next sample.

The backend is used through its declared interface only (:class:`~dmdl.automaton.backend.Backend`):
its :class:`~dmdl.automaton.backend.Capabilities`, read once, say whether a guard can be
located between samples, whether the input is sent before the row is logged, and whether the
backend keeps its own clock.  In simulation a guard that fires at a sample is also located in
continuous time on the integrator's dense output (reported as ``t_located``); the next mode
starts at the sample, as on hardware, or at the located time with ``continuous=True``.

The REPL's live mode (``live=True``) drives the same executor through a public API:
:attr:`Executor.active` (the running atom, read-only), :attr:`Executor.queued`,
:meth:`Executor.append`, :meth:`Executor.halt`, :meth:`Executor.make_safe`,
:meth:`Executor.resync`, :meth:`Executor.attach_log`.

Zeno behaviour and chattering end the run with a fault naming the guard, the mode and the
state: more than ``max_jumps_per_instant`` transitions at one sample, or more than
``max_jumps_per_second`` in any second.  Normal endings are a :class:`RunResult` with a status.

The status tells the truth about the string (not in the REPL's live mode, where the string
grows as it runs):

- ``completed``: the string finished.  Its last atom ended by its own condition (duration,
  ``until``, a train's natural end), or it has no end of its own (a final hold or circle with
  no duration and no ``until``) and the run's ``for`` ended it, a hold with its state caught;
- ``cut``: a limit (``--until T``, or the run's ``for T``) stopped the string before its last
  atom, or an atom before its own end.  ``RunResult.cut`` names the atom, the time and the limit;
- ``faulted``: among the faults, ``never-caught`` (a hold whose state has not entered its region
  within ``AtomPlan.catch_dwell`` seconds, or by the time the hold ended by its duration or the
  run's ``for``) and ``never-ended`` (an atom still running at its ``AtomPlan.limit``);
- ``aborted``: Ctrl-C or SIGTERM.

Memory is bounded on a run of any length: of the transitions, the first and the latest
``max_transitions / 2`` are kept (``transitions_dropped`` counts the others).
"""

from __future__ import annotations

__all__ = ["RunResult", "Executor", "run_plan", "Observer", "ActiveAtom", "never_caught_message", "never_ended_message"]

import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from dmdl.automaton.guards import brentq

from dmdl.automaton.backend import Backend
from dmdl.automaton.guards import Guard, GuardContext, GuardError
from dmdl.automaton.plan import AtomPlan, Plan
from dmdl.errors import DmdlError, PlantFault
from dmdl.io.log import RunLog


@dataclass
class RunResult:
    """How a run ended: ``status`` is "completed", "cut", "faulted" or "aborted" (see the module
    docstring).  ``cut`` is ``{"atom", "mode", "t", "by", "atom_elapsed_s", "not_run"}`` for a cut
    run, else None."""

    status: str
    plant: str
    duration_s: float
    atoms: list[dict[str, Any]]
    transitions: list[dict[str, Any]]
    final_state: dict[str, float]
    max_abs_u: float
    u_max: float | list[float]
    fault: dict[str, Any] | None = None
    samples: int = 0
    link: dict[str, Any] | None = None
    cut: dict[str, Any] | None = None
    transitions_dropped: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "completed"

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "status": self.status,
            "plant": self.plant,
            "duration_s": round(self.duration_s, 9),
            "atoms": self.atoms,
            "transitions": self.transitions,
            "final_state": self.final_state,
            "max_abs_u": self.max_abs_u,
            "u_max": self.u_max,
            "fault": self.fault,
            "cut": self.cut,
            "samples": self.samples,
        }
        if self.transitions_dropped:
            d["transitions_dropped"] = self.transitions_dropped
        if self.link is not None:
            d["link"] = self.link
        d.update(self.extra)
        return d


class Observer:
    """Receives the run as it goes (the live display); every method is optional."""

    def on_sample(self, t: float, j: int, mode: str, atom: str, x: NDArray, u: NDArray) -> None: ...

    def on_transition(self, record: dict[str, Any]) -> None: ...


def never_caught_message(a: AtomPlan, region: str, when: str) -> str:
    """The message of a ``never-caught`` fault of hold ``a`` whose region is ``region``."""
    return f"hold '{a.name}' never entered {region} {when}: its controller never caught the state"


def never_ended_message(a: AtomPlan, until: str | None, lim: float) -> tuple[str, str | None]:
    """The message of a ``never-ended`` fault of atom ``a`` (its ``until`` guard's description,
    None without one) past its limit ``lim``, and the guard the fault names."""
    why = f" ({a.limit_reason})" if a.limit_reason else ""
    if until is not None:
        guard: str | None = f"until {until}"
        what = f"its guard '{guard}' never fired"
    else:
        guard = None
        what = f"its controller ({a.controller_name or a.kind}) never finished"
    return f"{a.kind} '{a.name}' did not end within its limit of {lim:g} s{why}: {what}", guard


class _Fault(Exception):
    def __init__(self, kind: str, message: str, **info: Any):
        super().__init__(message)
        self.kind, self.message, self.info = kind, message, info


@dataclass
class _Active:
    index: int
    plan: AtomPlan
    controller: Any
    until: Guard | None
    invariant: Guard | None
    t_start: float
    phase: str
    inv_entered: bool = False
    idle: bool = False  # live mode: the string's last hold, kept running between fragments

    @property
    def mode(self) -> str:
        if len(self.controller.phases) > 1:
            return f"{self.plan.name}.{self.phase}"
        return self.plan.name


@dataclass(frozen=True)
class ActiveAtom:
    """The running atom as the live REPL sees it (:attr:`Executor.active`): a read-only copy.

    ``index`` is its place in the executor's string, ``mode`` the automaton's mode
    (``pump.coast`` for a phase), ``t_start`` when it began (run time), ``idle`` whether it is
    the string's last hold kept running between fragments, and ``plan`` its :class:`AtomPlan`.
    """

    index: int
    mode: str
    t_start: float
    idle: bool
    plan: AtomPlan

    @property
    def name(self) -> str:
        return self.plan.name


class Executor:
    """Drives a plan on a backend; see the module docstring for the order of events.

    The backend is used only through :class:`~dmdl.automaton.backend.Backend`; its
    :class:`~dmdl.automaton.backend.Capabilities` are read once, here (``capabilities``).
    ``t``, ``x``, ``u`` (the sample being processed: run time, measured state, input), ``j``
    and ``samples`` are for reading; the live API (module docstring) changes the run.
    """

    def __init__(
        self,
        plan: Plan,
        backend: Backend,
        *,
        log: RunLog | None = None,
        observer: Observer | None = None,
        until: float | None = None,
        continuous: bool = False,
        realtime: bool = False,
        max_jumps_per_instant: int = 16,
        max_jumps_per_second: float = 100.0,
        max_transitions: int = 20_000,
        live: bool = False,
    ) -> None:
        self.plan = plan
        self.backend = backend
        self.capabilities = caps = backend.capabilities
        self.plant = plan.plant
        self.log = log
        self.observer = observer or Observer()
        self.until = until
        self.can_locate = caps.can_locate
        self.continuous = continuous and caps.can_locate
        # pace by the wall clock: asked for, and the backend does not keep its own clock
        self.realtime = realtime and not caps.realtime
        self.max_jumps_per_instant = max_jumps_per_instant
        self.max_jumps_per_second = max_jumps_per_second
        self.transitions: list[dict[str, Any]] = []
        self.max_transitions = max(2, int(max_transitions))
        self.transitions_dropped = 0
        self.cut: dict[str, Any] | None = None
        self.atom_records: list[dict[str, Any]] = []
        self.j = 0
        self._jump_times: deque[float] = deque()
        self.max_abs_u = 0.0
        self.samples = 0
        self._t0 = 0.0
        self.live = live  # the REPL: the run does not end with the string (see sample())
        self.t, self.x = 0.0, plan.x0.copy()
        self.u = np.zeros(self.plant.n_inputs)
        self._act: _Active | None = None
        self.t_prev: float | None = None
        # interrupt(): the sample being processed (steps 1 to 4) is finished before it acts
        self._in_sample = False
        self._interrupt_pending = False
        self._stopping = False

    # -- helpers ---------------------------------------------------------------------------

    def _ctx(self, act: _Active, t: float, x: NDArray, u: NDArray) -> GuardContext:
        return GuardContext(t - act.t_start, x, u)

    def _begin(self, index: int, t: float, x: NDArray, u: NDArray) -> _Active:
        a = self.plan.atoms[index]
        ctrl = a.make_controller()
        ctrl.reset(t, x)
        act = _Active(index, a, ctrl, a.make_until() if a.make_until else None,
                      a.make_invariant() if a.make_invariant else None, t, ctrl.phase)
        ctx = self._ctx(act, t, x, u)
        if act.until is not None:
            act.until.reset(ctx)
        if act.invariant is not None:
            act.invariant.reset(ctx)
            act.inv_entered = act.invariant.value(ctx) >= 0
        self.atom_records.append({"name": a.name, "start_s": round(t, 9), "end_s": None, "ended_by": None})
        return act

    def _jump(self, t: float, src: str, dst: str, guard: str, x: NDArray, t_located: float | None = None) -> None:
        self.j += 1
        rec: dict[str, Any] = {"t": round(t, 9), "j": self.j, "from": src, "to": dst, "guard": guard}
        if t_located is not None:
            rec["t_located"] = round(t_located, 9)
        if len(self.transitions) >= self.max_transitions:
            # bounded memory: keep the first half as it was, and the latest ones after it
            del self.transitions[self.max_transitions // 2]
            self.transitions_dropped += 1
        self.transitions.append(rec)
        if self.log is not None:
            self.log.transition(rec)
        self.observer.on_transition(rec)
        # chattering: too many jumps within the last second
        self._jump_times.append(t)
        while self._jump_times and self._jump_times[0] < t - 1.0:
            self._jump_times.popleft()
        if len(self._jump_times) > self.max_jumps_per_second:
            raise _Fault("chattering", f"more than {self.max_jumps_per_second:g} transitions within 1 s "
                         f"(last: {src} -> {dst} on '{guard}')", guard=guard, mode=src, state=x)

    def _locate(self, guard: Guard, act: _Active, t0: float, t1: float, u: NDArray) -> float | None:
        """The time in (t0, t1] at which ``guard``'s value reaches 0, on the dense output."""
        if not (self.can_locate and guard.locatable):
            return None
        try:
            dense = self.backend.dense()
            off = self._t0  # backend clock minus run clock

            def g(t: float) -> float:
                return guard.value(GuardContext(t - act.t_start, dense(t + off), u))

            g0, g1 = g(t0), g(t1)
            if not (g0 < 0.0 <= g1):
                return None
            return float(brentq(g, t0, t1, xtol=1e-12))
        except (ValueError, ArithmeticError):
            return None

    def _end_reason(self, act: _Active, t: float, ctx: GuardContext) -> tuple[str, Guard | None, bool] | None:
        """Why the atom ends at this sample: the text, the guard that fired, and whether it is
        the atom's duration; None while it runs on."""
        a = act.plan
        x = ctx.x
        # the until guard updates its memory at every sample, so evaluate it first
        if act.until is not None and act.until.fires(ctx):
            return f"until {act.until.description}", act.until, False
        if a.duration is not None and t - act.t_start >= a.duration - 1e-9:
            return f"after {a.duration:g} s", None, True
        if act.controller.finished(t, x):
            return f"{a.controller_name or a.kind} complete", None, False
        return None

    def _never_caught(self, act: _Active, x: NDArray, when: str) -> _Fault:
        inv = act.invariant
        assert inv is not None
        return _Fault("never-caught", never_caught_message(act.plan, inv.description, when), guard=inv.description,
                      mode=act.mode, state=x, dwell_s=act.plan.catch_dwell)

    def _check_caught(self, act: _Active, x: NDArray, why: str) -> None:
        """A hold ending by its duration or the run's ``for`` must have caught its state."""
        if act.plan.kind == "hold" and act.invariant is not None and not act.inv_entered and not self.live:
            raise self._never_caught(act, x, f"before it ended ({why})")

    def _stop(self, t: float, x: NDArray, ctx: GuardContext | None, by: str, by_run: bool) -> None:
        """A limit of the run (``by``) is reached at this sample: the string has finished (the
        run completes) or not (it is cut, recorded in ``self.cut``); a final hold that never
        caught its state is a fault."""
        act = self._act
        if act is None or ctx is None:
            return  # a string with no atoms: nothing to cut
        a = act.plan
        last = act.index == len(self.plan.atoms) - 1
        endless = a.duration is None and a.make_until is None and act.controller.duration is None
        if last and endless and (by_run or self.plan.duration is None):
            # the final atom (a hold, a circle) has no end of its own: the run's end is its end
            self._check_caught(act, x, by)
            self._close_atom(t, by)
            return
        own = self._end_reason(act, t, ctx) if last else None
        if own is not None:  # the last atom ends by its own condition at this very sample
            why, _guard, by_duration = own
            if by_duration:
                self._check_caught(act, x, why)
            self._close_atom(t, why)
            return
        self.cut = {"atom": act.plan.name, "mode": act.mode, "t": round(t, 9), "by": by,
                    "atom_elapsed_s": round(t - act.t_start, 9),
                    "not_run": [p.name for p in self.plan.atoms[act.index + 1:]]}
        self._close_atom(t, by)

    # -- the live API (the REPL) -----------------------------------------------------------

    @property
    def active(self) -> ActiveAtom | None:
        """The running atom (a read-only copy), or None in the safe behaviour."""
        a = self._act
        if a is None:
            return None
        return ActiveAtom(a.index, a.mode, a.t_start, a.idle, a.plan)

    @property
    def queued(self) -> tuple[AtomPlan, ...]:
        """The atoms queued after the running one (none when it is the idle hold or safe)."""
        a = self._act
        if a is None or a.idle:
            return ()
        return tuple(self.plan.atoms[a.index + 1:])

    def attach_log(self, log: RunLog | None) -> RunLog | None:
        """Log every sample from the next one to ``log`` (None: stop logging); returns the log
        it replaces, which the caller closes."""
        old, self.log = self.log, log
        return old

    def open_ended(self) -> bool:
        """True when the running atom is the string's last and a hold with no duration or guard:
        it would hold forever, so in live mode it counts as the idle hold."""
        a = self._act
        if a is None or a.idle:
            return False
        p = a.plan
        return (p.kind == "hold" and p.duration is None and p.make_until is None
                and a.index == len(self.plan.atoms) - 1)

    def append(self, atoms: list[AtomPlan]) -> int:
        """Extend the string while it runs (the live REPL); the next sample may start them.
        Returns the index in the string of the first atom appended.

        An idle hold, an open-ended last hold or the safe state hands over at once; from the
        safe state the backend first leaves its safe stop (a rig re-arms, and its first armed
        sample is the state the atoms start from).
        """
        act = self._act
        if act is not None and self.live and self.open_ended():
            act.idle = True
        if act is None:
            measured = self.backend.resume()
            if measured is not None:
                self.resync(*measured)
        first = len(self.plan.atoms)
        self.plan.atoms.extend(atoms)
        if act is None or act.idle:
            src = act.mode if act is not None else "safe"
            if act is not None:
                self._close_atom(self.t, "next fragment")
            self._act = self._begin(first, self.t, self.x, self.u)
            self._jump(self.t, src, self._act.mode, "next fragment", self.x)
        return first

    def halt(self, why: str, *, keep_hold: bool = True) -> list[str]:
        """End the running atom now and drop the atoms queued after it (the live REPL's Ctrl-C,
        or a fragment's time limit).  A hold keeps holding (idle) when ``keep_hold``; anything
        else hands the plant to its safe behaviour (:meth:`make_safe`).  Returns the dropped names.
        """
        act = self._act
        if act is None:
            return []
        dropped = [a.name for a in self.plan.atoms[act.index + 1:]]
        del self.plan.atoms[act.index + 1:]
        if keep_hold and act.plan.kind == "hold":
            if not act.idle:
                self._close_atom(self.t, why)
                act.idle = True
                self._jump(self.t, act.mode, f"{act.plan.name} (holding)", why, self.x)
        else:
            self.make_safe(why)
        return dropped

    def make_safe(self, why: str) -> None:
        """No atom and nothing queued: u = 0 from the next sample, and ``backend.safe_stop()``
        (DISARM on a rig)."""
        act = self._act
        if act is not None:
            del self.plan.atoms[act.index + 1:]
            self._close_atom(self.t, why)
            self._act = None
            try:
                self._jump(self.t, act.mode + (" (holding)" if act.idle else ""), "safe", why, self.x)
            except _Fault:
                pass  # a chattering count must not keep the plant from being made safe
        self.backend.safe_stop()

    def resync(self, t_dev: float, x: NDArray) -> None:
        """Take a new measurement from outside the loop (a rig re-armed after a safe stop, a
        simulated plant kicked): ``t_dev`` on the backend's clock, ``x`` the state."""
        self.t, self.x = float(t_dev) - self._t0, np.asarray(x, dtype=float)

    # -- the run ---------------------------------------------------------------------------

    def start(self) -> None:
        """Take the first sample and begin the first atom (if the string has one)."""
        plan = self.plan
        self.u = np.zeros(self.plant.n_inputs)
        self.t, self.x = 0.0, plan.x0.copy()
        self.t_prev = None
        self._act = None
        self._wall0 = time.monotonic()
        # per-run constants of the sample loop (looked up once, not at every sample)
        self._split = self.capabilities.split_step
        self._zero_u = np.zeros(self.plant.n_inputs)
        self._zero_u.setflags(write=False)
        self._u_lim = float(plan.u_max[0]) if plan.u_max.size == 1 else None
        t_dev, x = self.backend.start(plan.x0.copy())
        # a rig's clock starts wherever the board's does: run time counts from its first sample
        self._t0 = float(t_dev)
        self.t, self.x = 0.0, np.asarray(x, dtype=float)
        if plan.atoms:
            self._act = self._begin(0, self.t, self.x, self.u)

    def sample(self) -> bool:
        """Process the sample at ``(t, x)`` and step the backend; False when the run has ended.

        The five steps of the module docstring: :meth:`_check_invariant` (and the run's own
        end), :meth:`_transitions`, :meth:`_input`, :meth:`_publish`, :meth:`_advance`.

        Raises the executor's internal fault (caught by :meth:`run`), ``PlantFault`` from the
        backend, or ``KeyboardInterrupt``.
        """
        t, x, act = self.t, self.x, self._act
        self._in_sample = True
        try:
            ctx = self._check_invariant(act, t, x)
            if not self.live and self._run_ends(t, x, ctx):
                return False
            moved = self._transitions(act, t, x, ctx)
            if moved is None:
                return False
            act, t, x = moved
            u, mode, atom = self._input(act, t, x)
            if self._split:
                self.backend.send_command(u)  # a rig gets its COMMAND before anything else
            self._publish(t, mode, atom, u, x)
        finally:
            self._in_sample = False
        if self._interrupt_pending:
            # asked during this sample: it is answered and logged, and the run stops here
            self._interrupt_pending = False
            raise KeyboardInterrupt
        self._advance(t, u)
        return True

    def interrupt(self) -> None:
        """Stop the run as Ctrl-C does (a signal handler's call, in the thread that runs it).

        While the executor waits for the plant (the next sample, or the wall clock) this raises
        ``KeyboardInterrupt`` at once.  During a sample's own work (steps 1 to 4) it waits for
        that sample to be finished: a COMMAND sent to a rig always has its row in the log, and the
        run's last row is where it stopped.  A second call before then raises at once.  While
        :meth:`run` stops the plant and closes the log it does nothing (the run is stopping).
        """
        if self._stopping:
            return
        if self._in_sample and not self._interrupt_pending:
            self._interrupt_pending = True
            return
        self._interrupt_pending = False
        raise KeyboardInterrupt

    def _check_invariant(self, act: _Active | None, t: float, x: NDArray) -> GuardContext | None:
        """Step 1: the state is finite and the running hold stays in (or gets into) its region.
        Returns the running atom's guard context (None in the safe behaviour)."""
        if not all(map(math.isfinite, x.tolist())):
            raise _Fault("non-finite", "the state is not finite", mode=act.mode if act else None, state=x)
        if act is None:
            return None
        # the idle hold of live mode is watched too: leaving its region is still a fault
        ctx = GuardContext(t - act.t_start, x, self.u)
        if act.invariant is not None:
            inside = act.invariant.value(ctx) >= 0
            if inside:
                act.inv_entered = True
            elif act.inv_entered and act.plan.on_exit == "fault":
                raise _Fault("left-region", f"left {act.invariant.description} "
                             f"{'while holding' if act.idle else 'during hold'} '{act.plan.name}'"
                             + (" between fragments" if act.idle else ""),
                             guard=act.invariant.description, mode=act.mode, state=x)
            elif (not act.inv_entered and not self.live
                  and t - act.t_start >= act.plan.catch_dwell - 1e-9):
                raise self._never_caught(act, x, f"within {act.plan.catch_dwell:g} s")
        return ctx

    def _run_ends(self, t: float, x: NDArray, ctx: GuardContext | None) -> bool:
        """Step 1, the run's limits (not in live mode): True when the run's ``for`` or
        ``--until`` is reached at this sample (the run completes or is cut)."""
        plan = self.plan
        # the run's own end first: `--until` at or past it does not cut the run
        if plan.duration is not None and t >= plan.duration - 1e-9:
            self._stop(t, x, ctx, f"run for {plan.duration:g} s", True)
            return True
        if self.until is not None and t >= self.until - 1e-9:
            self._stop(t, x, ctx, f"--until {self.until:g} s", False)
            return True
        return False

    def _transitions(self, act: _Active | None, t: float, x: NDArray,
                     ctx: GuardContext | None) -> tuple[_Active | None, float, NDArray] | None:
        """Step 2: every transition that fires at this sample (bounded: Zeno is a fault).

        Returns the atom that runs on and the sample's time and state (a located time with
        ``continuous``), or None when the string has ended the run.
        """
        plan, u, t0 = self.plan, self.u, self._t0
        jumps_here = 0
        # (ctx is set whenever act is)
        while act is not None and not act.idle and ctx is not None and (reason := self._end_reason(act, t, ctx)) is not None:
            why, guard, by_duration = reason
            if by_duration:
                self._check_caught(act, x, why)
            t_loc = None
            if guard is not None and self.t_prev is not None and jumps_here == 0:
                t_loc = self._locate(guard, act, self.t_prev, t, u)
            if t_loc is not None and self.continuous and t_loc < t - 1e-12:
                t = t_loc
                x = self.backend.dense()(t + t0)
                self.backend.rewind(t + t0, x)
                self.t, self.x = t, x
            src = act.mode
            nxt = act.index + 1
            if nxt >= len(plan.atoms):
                if self.live:
                    # the string is exhausted: a hold keeps holding; anything else hands the
                    # plant to its safe behaviour (u = 0 in simulation, DISARM on a rig)
                    self._close_atom(t, why)
                    if act.plan.kind == "hold":
                        act.idle = True
                        self._jump(t, src, f"{act.plan.name} (holding)", why, x, t_loc)
                    else:
                        self._jump(t, src, "safe", why, x, t_loc)
                        act = self._act = None
                        self.backend.safe_stop()
                    break
                self._close_atom(t, why)
                if plan.duration is None:
                    self._jump(t, src, "end", why, x, t_loc)
                    return None
                raise _Fault("no-atom", f"atom '{act.plan.name}' ended at t = {t:.3f} s, before the "
                             f"run's {plan.duration:g} s, and no atom follows", mode=src, state=x)
            self._close_atom(t, why)
            act = self._act = self._begin(nxt, t, x, u)
            ctx = GuardContext(t - act.t_start, x, u)
            self._jump(t, src, act.mode, why, x, t_loc)
            jumps_here += 1
            if jumps_here > self.max_jumps_per_instant:
                raise _Fault("zeno", f"{jumps_here} transitions at t = {t:.4f} s without time passing "
                             f"(last guard '{why}')", guard=why, mode=act.mode, state=x)
        if act is not None and not act.idle and not self.live:
            lim = act.plan.limit
            if lim is not None and t - act.t_start >= lim - 1e-9:
                raise self._never_ended(act, x, lim)
        return act, t, x

    def _input(self, act: _Active | None, t: float, x: NDArray) -> tuple[NDArray, str, str]:
        """Step 3: the controller's ``u``, saturated to the plan's bound (0 in the safe
        behaviour), a phase change of the controller as a transition; ``(u, mode, atom)``."""
        if act is None:
            u = self._zero_u
            mode = atom = "safe"
        else:
            u_raw = act.controller(t, x)
            if act.controller.phase != act.phase and not act.idle:
                src = act.mode
                act.phase = act.controller.phase
                self._jump(t, src, act.mode, act.controller.phase_reason or f"phase {act.phase}", x)
            raw = u_raw.tolist()
            if not all(map(math.isfinite, raw)):
                raise _Fault("non-finite-input", f"controller of '{act.plan.name}' returned {raw}",
                             mode=act.mode, state=x)
            lim = self._u_lim
            if lim is not None:
                # one input: saturate as a float (np.clip costs more than the law itself)
                v = raw[0]
                u = np.array((lim if v > lim else -lim if v < -lim else v,))
            else:
                u = np.clip(u_raw, -self.plan.u_max, self.plan.u_max)
            mode, atom = act.mode, act.plan.name
        self.u = u
        au = max(map(abs, u.tolist()))
        if au > self.max_abs_u:
            self.max_abs_u = au
        return u, mode, atom

    def _publish(self, t: float, mode: str, atom: str, u: NDArray, x: NDArray) -> None:
        """Step 4: the log's row and the observer's sample."""
        if self.log is not None:
            self.log.row(t, self.j, mode, atom, u, x)
        self.samples += 1
        self.observer.on_sample(t, self.j, mode, atom, x, u)

    def _advance(self, t: float, u: NDArray) -> None:
        """Step 5: the backend to the next sample (paced by the wall clock with ``realtime``);
        its time and state become the next sample's."""
        if self.realtime:
            lag = (self._wall0 + t + self.plan.dt) - time.monotonic()
            if lag > 0:
                time.sleep(lag)
        self.t_prev = t
        if self._split:
            t_dev, x = self.backend.await_sample()
        else:
            t_dev, x = self.backend.step(u)
        self.t, self.x = float(t_dev) - self._t0, np.asarray(x, dtype=float)

    def _never_ended(self, act: _Active, x: NDArray, lim: float) -> _Fault:
        a = act.plan
        message, guard = never_ended_message(a, act.until.description if act.until is not None else None, lim)
        return _Fault("never-ended", message, guard=guard, mode=act.mode, state=x, limit_s=lim,
                      limit_reason=a.limit_reason)

    def run(self) -> RunResult:
        """Run the string to its end; the backend is stopped safely whatever happens."""
        status, fault = "completed", None
        self.t, self.x, self._act = 0.0, self.plan.x0.copy(), None
        try:
            self.start()
            while self.sample():
                pass
            if self.cut is not None:
                status = "cut"
        except BaseException as exc:  # noqa: BLE001 - classified below, re-raised if unknown
            status, fault = self.classify(exc)
        finally:
            self._stopping = True  # interrupt() does nothing now: the safe stop and the log finish
            try:
                self.backend.stop()
                if self.log is not None:
                    self.log.close()
            finally:
                self._stopping = False
                self._interrupt_pending = False
        return self.result(status, fault)

    def classify(self, exc: BaseException) -> tuple[str, dict[str, Any] | None]:
        """The status and fault record for an exception that ended the run (others re-raise)."""
        t, x, act = self.t, self.x, self._act
        if isinstance(exc, _Fault):
            extra = {k: v for k, v in exc.info.items() if k not in ("state", "guard", "mode")}
            fault = self._fault_record(exc.kind, exc.message, t, act, exc.info.get("state", x), exc.info.get("guard"),
                                       **extra)
        elif isinstance(exc, GuardError):
            where = f"a trigger of atom '{act.plan.name}'" if act is not None else "a trigger"
            fault = self._fault_record("trigger", f"{where} cannot be evaluated at t = {t:.4f} s: {exc}",
                                       t, act, x, None)
        elif isinstance(exc, PlantFault):
            fault = self._fault_record("plant", str(exc), t, act, x, None)
        elif isinstance(exc, KeyboardInterrupt):
            if act is not None:
                self._close_atom(t, "interrupted")
            return "aborted", None
        elif isinstance(exc, DmdlError):
            fault = self._fault_record("error", str(exc), t, act, x, None)
        else:
            raise exc
        if act is not None:
            self._close_atom(t, "fault")
        return "faulted", fault

    def result(self, status: str, fault: dict[str, Any] | None) -> RunResult:
        plan, plant = self.plan, self.plant
        return RunResult(
            status=status,
            plant=plant.name,
            duration_s=float(self.t),
            atoms=self.atom_records,
            transitions=self.transitions,
            final_state={n: float(v) for n, v in zip(plant.state_names, self.x)},
            max_abs_u=self.max_abs_u,
            u_max=float(plan.u_max[0]) if plan.u_max.size == 1 else plan.u_max.tolist(),
            fault=fault,
            samples=self.samples,
            cut=self.cut if status == "cut" else None,
            transitions_dropped=self.transitions_dropped,
            link=self.backend.link_stats(),
        )

    def _close_atom(self, t: float, why: str) -> None:
        if self.atom_records and self.atom_records[-1]["end_s"] is None:
            self.atom_records[-1]["end_s"] = round(t, 9)
            self.atom_records[-1]["ended_by"] = why

    def _fault_record(self, kind: str, message: str, t: float, act: _Active | None, x: Any,
                      guard: str | None, **extra: Any) -> dict[str, Any]:
        """The summary's ``fault``; ``extra`` adds what a kind knows (``limit_s``, ``dwell_s``)."""
        x = np.asarray(x, dtype=float)
        return {
            "kind": kind,
            "message": message,
            "t": round(float(t), 9),
            "mode": act.mode if act else None,
            "atom": act.plan.name if act else None,
            "guard": guard,
            "state": {n: (float(v) if math.isfinite(v) else None) for n, v in zip(self.plant.state_names, x)},
            **extra,
        }


def run_plan(plan: Plan, backend: Backend | None = None, **kwargs: Any) -> RunResult:
    """Run ``plan`` on ``backend`` (default: the simulated plant at the plan's rate)."""
    if backend is None:
        from dmdl.plants.sim import SimBackend

        backend = SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max)
    return Executor(plan, backend, **kwargs).run()
