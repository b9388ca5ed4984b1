"""A live session: the plant kept under control while choreography fragments arrive.

:class:`LiveSession` owns the plant backend (the simulation paced by the wall clock at the
script's rate, or a rig), an :class:`~dmdl.automaton.executor.Executor` in live mode, and the
*control thread* that samples it.  The control thread is the only thread that touches the
executor and the backend; every other thread (the prompt) talks to it in two ways:

* **reads** come from a snapshot the control thread publishes after every sample (one tuple,
  replaced whole, so a reader never waits for the loop, and the loop never waits for a reader);
* **changes** (append a checked fragment, stop safely, start or stop a log, copy the history)
  are functions queued to the control thread and run between two samples, with a future for
  the answer.  The loop waits for its next sample time *on that queue*, so a change is served
  at once, not at the next sample.

Checking a fragment (:func:`~dmdl.checker.fragment.check_fragment`: parsing, controller design,
region of attraction) is the slow part and runs on the caller's thread, against the point the plant is
at or will be at when the queued atoms end (the stationary-point rule, thesis Section 2.2);
the control thread appends the fragment only if the plant is still there.

The plant is never left uncontrolled: between fragments the last hold keeps running (the
executor's idle hold), a string that ends without a hold hands the plant to its safe behaviour
(u = 0 in simulation, DISARM on a rig: :meth:`dmdl.io.rig.RigBackend.safe_stop`), and so does a
fault, a ``:stop`` or Ctrl-C.

The session drives the executor through its live API only (:attr:`~dmdl.automaton.executor.Executor.active`,
``queued``, ``append``, ``halt``, ``make_safe``, ``resync``, ``attach_log``) and the backend
through :class:`~dmdl.automaton.backend.Backend` and its capabilities; the backend comes from
:func:`~dmdl.automaton.backend.open_backend`, as for ``dmdl run``.
"""

from __future__ import annotations

__all__ = ["LiveSession", "Where", "SessionEvent", "SessionError", "FragmentResult", "open_session",
           "AtomEntry", "script_index"]

import concurrent.futures as cf
import math
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmdl.automaton.backend import Backend, open_backend
from dmdl.automaton.executor import ActiveAtom, Executor, Observer
from dmdl.automaton.history import History, Tee
from dmdl.automaton.plan import AtomPlan, Plan
from dmdl.checker.fragment import Declarations, check_fragment, is_declaration
from dmdl.errors import DmdlError, PlantFault, plural
from dmdl.io.log import RunLog, open_log
from dmdl.parser import ast
from dmdl.plants.sim import SimBackend

#: a plant at rest within this distance of a point (``|plant.difference(x, p)|``) is at it
#: (the checker's own tolerance for matching a start state to a point)
AT_POINT_TOL = 0.25

#: the control loop re-synchronises with the wall clock when it is this many periods late
#: (a machine that stalled): the simulated plant waits rather than racing to catch up
RESYNC_PERIODS = 10


class SessionError(DmdlError, RuntimeError):
    """A live command that cannot be done now (the plant moved on, the session is closed)."""


@dataclass(frozen=True)
class SessionEvent:
    """Something the plant did on its own: a transition, a fault, a dropped fragment."""

    kind: str  # "transition", "fault", "safe", "holding", "dropped", "lost"
    t: float
    message: str
    record: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Where:
    """Where the plant is, from the control thread's last snapshot.

    ``status`` is "running" (an atom of a fragment runs), "holding" (the last hold keeps
    running between fragments), "safe" (u = 0 / disarmed), "lost" (the plant could not even be
    kept safe: the link is gone) or "closed".  ``point`` is where the next fragment starts:
    the hold's point, the end of the queued atoms, or (safe) the point nearest the state.
    """

    t: float
    status: str
    mode: str
    atom: str | None
    point: str | None
    source: str | None = None
    target: str | None = None
    queued: tuple[str, ...] = ()
    distance: float | None = None
    safe_kind: str = "u = 0"
    detail: str = ""

    @property
    def settled(self) -> bool:
        """Nothing left to run: an idle hold, the safe behaviour, or the end."""
        return self.status in ("holding", "safe", "lost", "closed")

    def describe(self) -> str:
        t = f"t = {self.t:.2f} s"
        if self.status == "running":
            phase = f" ({self.mode})" if self.mode != self.atom else ""
            path = f"{self.source} -> {self.target}" if self.source != self.target else f"at {self.source}"
            then = f", then {', '.join(self.queued)}" if self.queued else ""
            return f"running {self.atom}{phase}: {path}{then}; the next fragment starts at {self.point} ({t})"
        if self.status == "holding":
            off = f", |x - {self.point}| = {self.distance:.3g}" if self.distance is not None else ""
            return f"holding {self.atom} at {self.point} ({t}{off})"
        if self.status == "safe":
            if self.point is None:
                return f"safe ({self.safe_kind}), at no point ({t})"
            return f"safe ({self.safe_kind}) near {self.point}, |x - {self.point}| = {self.distance:.3g} ({t})"
        if self.status == "lost":
            return f"lost: {self.detail} ({t})"
        return f"closed ({t})"

    def to_json(self) -> dict[str, Any]:
        return {"t": round(self.t, 6), "status": self.status, "mode": self.mode, "atom": self.atom,
                "point": self.point, "queued": list(self.queued), "distance": self.distance}


@dataclass(frozen=True)
class FragmentResult:
    """The outcome of :meth:`LiveSession.submit`: ``ok``, a message, the atoms run (if any)."""

    ok: bool
    message: str
    atoms: tuple[str, ...] = ()
    declared: tuple[str, ...] = ()
    start: str | None = None
    end: str | None = None


@dataclass(frozen=True)
class AtomEntry:
    """An atom (or choreography) of the script as the prompt shows it: where it can start."""

    name: str
    kind: str  # hold, move, turn, circle, affine, choreography
    source: str | None  # None: context free (starts anywhere)
    target: str | None
    controller: str = ""

    def describe(self) -> str:
        if self.kind == "hold":
            where = f"at {self.source}"
        elif self.source is None:
            where = "from anywhere"
        else:
            where = f"{self.source} -> {self.target}"
        via = f" with {self.controller}" if self.controller else ""
        return f"{self.name:<14} {self.kind:<12} {where}{via}"


def script_index(script: ast.Script) -> tuple[dict[str, AtomEntry], list[str]]:
    """The atoms and choreographies of a parsed script (with their end points), and its points."""
    out: dict[str, AtomEntry] = {}
    for a in script.atoms:
        if isinstance(a, ast.HoldAtom):
            e = AtomEntry(a.name.id, "hold", a.point.id, a.point.id, a.controller.name.id)
        elif isinstance(a, ast.MoveAtom):
            e = AtomEntry(a.name.id, "move", a.source.id, a.target.id, a.controller.name.id)
        elif isinstance(a, ast.TurnAtom):
            e = AtomEntry(a.name.id, "turn", a.point.id, a.point.id, a.controller.name.id)
        elif isinstance(a, ast.CircleAtom):
            e = AtomEntry(a.name.id, "circle", a.orbit.id, a.orbit.id, a.controller.name.id)
        elif isinstance(a, ast.AffineAtom):
            e = AtomEntry(a.name.id, "affine", None, None, a.call.name.id)
        else:  # pragma: no cover - the parser builds only these
            continue
        out.setdefault(e.name, e)
    choreos = {c.name.id: c for c in script.choreographies}

    def ends(items: tuple[ast.Item, ...], stack: tuple[str, ...]) -> tuple[str | None, str | None] | None:
        first: str | None = None
        last: str | None = None
        for k, it in enumerate(items):
            if isinstance(it, ast.Repeat):
                e = ends(it.items, stack)
            else:
                n = it.name.id
                if n in out:
                    e = (out[n].source, out[n].target)
                elif n in choreos and n not in stack:
                    e = ends(choreos[n].items, stack + (n,))
                else:
                    return None
            if e is None:
                return None
            if k == 0:
                first = e[0]
            last = e[1] if e[1] is not None else last
        return first, last

    for name, c in choreos.items():
        e2 = ends(c.items, (name,))
        if e2 is not None and name not in out:
            out[name] = AtomEntry(name, "choreography", e2[0], e2[1])
    points = [p.name.id for p in script.points] + [o.name.id for o in script.orbits]
    return out, points


class _Events(Observer):
    """The executor's transitions, turned into session events (on the control thread)."""

    def __init__(self, emit: Callable[[SessionEvent], None], safe_kind: str) -> None:
        self.emit = emit
        self.safe_kind = safe_kind

    def on_transition(self, record: dict[str, Any]) -> None:
        src, dst, why, t = record["from"], record["to"], record["guard"], float(record["t"])
        loc = f" (located at {record['t_located']:.4f} s)" if "t_located" in record else ""
        if dst == "safe":
            kind, text = "safe", (f"{src} -> safe [{why}]: the plant is in its safe behaviour ({self.safe_kind})")
        elif dst.endswith("(holding)"):
            kind, text = "holding", f"{src} -> {dst} [{why}]: the hold keeps running until the next fragment"
        else:
            kind, text = "transition", f"{src} -> {dst} [{why}]{loc}"
        self.emit(SessionEvent(kind, t, text, dict(record)))


@dataclass
class _Fragment:
    first: int  # index of its first atom in the executor's string
    last: int
    text: str
    duration: float | None  # ``run ... for T``: the fragment's own total time
    t_start: float | None = None


@dataclass(frozen=True)
class _Snap:
    t: float
    x: NDArray
    u: NDArray
    j: int
    status: str
    mode: str
    atom: str | None
    source: str | None
    target: str | None
    end: str | None  # where the queued atoms end (running) / the hold's point (holding)
    queued: tuple[str, ...]
    samples: int


class LiveSession:
    """The plant under live control; see the module docstring for the threads.

    Parameters
    ----------
    base : the script's declarations (:class:`~dmdl.checker.fragment.Declarations`), or its
        text (parsed as ``filename``); the ``run`` line is dropped.
    plan : the initial plan from the checker: plant, rate, bound, start state and the atoms to
        run first (the initial hold, or none: the plant starts in its safe behaviour).
    backend : a :class:`~dmdl.automaton.backend.Backend` (from
        :func:`~dmdl.automaton.backend.open_backend`: the simulated plant, or a rig opened).
    realtime : pace the simulation by the wall clock (the REPL always does; tests of the
        session itself may run faster than real time).
    on_event : called (on the control thread, keep it quick) for every :class:`SessionEvent`.
    """

    def __init__(self, base: str | Declarations, plan: Plan, backend: Backend, *, filename: str = "<script>",
                 realtime: bool = True, on_event: Callable[[SessionEvent], None] | None = None,
                 initial_note: str = "") -> None:
        #: the script's declarations and those typed since (each fragment is checked against them)
        self.base = Declarations.parse(base, filename) if isinstance(base, str) else base
        self.filename = self.base.filename
        self.plan = plan
        self.plant = plan.plant
        caps = backend.capabilities
        self.is_rig = caps.kind == "rig"
        self.backend = backend
        self.safe_kind = "DISARM" if self.is_rig else "u = 0"
        self.realtime = realtime and not caps.realtime  # a rig is paced by its own clock
        self.initial_note = initial_note
        self.points: dict[str, NDArray] = dict(plan.points)
        self.atoms, self.point_names = script_index(self.base.script)
        self.history = History()
        self.faults: list[dict[str, Any]] = []
        self.events: list[SessionEvent] = []
        self._on_event = on_event
        self._events_lock = threading.Lock()
        self.ex = Executor(plan, backend, observer=Tee(self.history, _Events(self._emit, self.safe_kind)),
                           live=True)
        self._requests: queue.Queue[tuple[Callable[[], Any], cf.Future]] = queue.Queue()
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None
        self._cond = threading.Condition()
        self._fragments: list[_Fragment] = []
        self._lost: str | None = None
        self._closed = False
        self.log: RunLog | None = None
        # timing of the control loop (simulation): how late each sample started
        self.late_samples = 0
        self.max_late_s = 0.0
        self.resyncs = 0
        self._snap: _Snap | None = None

    # -- life cycle ------------------------------------------------------------------------

    def start(self) -> Where:
        """Start the plant (first sample, the initial hold or the safe behaviour) and the loop."""
        self.ex.start()
        if self.ex.active is None:
            # no hold at the start point: the plant starts in its safe behaviour
            self.ex.make_safe("no hold at the start point")
        self._wall0 = time.monotonic()
        self._publish()
        self._thread = threading.Thread(target=self._loop, name="dmdl-control", daemon=True)
        self._thread.start()
        return self.where()

    def close(self) -> str:
        """Safe stop, end the control thread, stop the backend; the closing message."""
        if self._closed:
            return "the session is closed"
        note = ""
        try:
            if self._thread is not None and self._thread.is_alive():
                self._call(lambda: self._make_safe(":quit"), timeout=5.0)
        except (SessionError, cf.TimeoutError, PlantFault):
            note = " (the control thread did not answer)"
        self._halt.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.backend.stop()  # a rig: DISARM (again) and close the port
        if self.log is not None:
            self.log.close()
            self.log = None
        self._closed = True
        self._publish(status="closed")
        if self.is_rig:
            try:
                acked = bool((self.backend.link_stats() or {}).get("disarm_acked"))
            except Exception:  # noqa: BLE001 - statistics of a closed link are not worth a crash
                acked = False
            what = "DISARM sent to the rig" + (" (acknowledged)" if acked else " (no ACK)")
        else:
            what = "u = 0 on the simulated plant"
        return f"safe stop: {what}; session ended{note}"

    # -- reading (any thread, never waits for the loop) ----------------------------------------

    def where(self) -> Where:
        s = self._snap
        assert s is not None, "start() the session first"
        return self._where_of(s)

    def state(self) -> dict[str, Any]:
        s = self._snap
        assert s is not None, "start() the session first"
        d: dict[str, Any] = {
            "t": s.t, "j": s.j, "mode": s.mode, "samples": s.samples,
            "x": {n: float(v) for n, v in zip(self.plant.state_names, s.x)},
            "u": {n: float(v) for n, v in zip(self.plant.input_names, s.u)},
        }
        if self.realtime:
            d["timing"] = {"rate_hz": self.plan.rate_hz, "late_samples": self.late_samples,
                           "max_late_ms": self.max_late_s * 1e3, "resyncs": self.resyncs}
        if self.backend.capabilities.link:
            try:
                d["link"] = self.backend.link_stats()
            except Exception:  # noqa: BLE001 - statistics of a closed link are not worth a crash
                pass
        return d

    def atoms_here(self, point: str | None = None) -> list[AtomEntry]:
        """The atoms and choreographies that can start where the next fragment starts."""
        p = self.where().point if point is None else point
        if p is None:
            return [e for e in self.atoms.values() if e.source is None]
        return [e for e in self.atoms.values() if e.source is None or self._same_point(e.source, p)]

    def drain_events(self) -> list[SessionEvent]:
        with self._events_lock:
            out, self.events = self.events, []
        return out

    def wait_settled(self, timeout: float | None = None) -> bool:
        """Wait until nothing is left to run (an idle hold or the safe behaviour); True if so."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while not self.where().settled:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cond.wait(0.25 if left is None else min(left, 0.25))
        return True

    # -- changes (queued to the control thread) -------------------------------------------------

    def submit(self, text: str) -> FragmentResult:
        """Check a fragment against where the plant is (or will be) and run or declare it.

        ``text`` is the line as typed (its diagnostics cite ``<repl>:1:COL``, columns counted
        in it); the declarations it makes are kept for the next fragments (as ``<repl:N>``)."""
        frag = text.rstrip("\r\n")
        if self._closed:
            raise SessionError("the session is closed")
        if self._lost is not None:
            return FragmentResult(False, f"the plant is lost ({self._lost}); only :quit is left")
        w = self.where()
        at = w.point
        if at is None and not is_declaration(frag):
            return FragmentResult(False, f"the plant is at no stationary point ({w.describe()}); "
                                  "nothing can start from here")
        x = self._snap.x if (w.status != "running" and self._snap is not None) else None
        result, new_base = check_fragment(self.base, frag, at=at, x=x)
        if not result.ok:
            return FragmentResult(False, result.render() or "rejected by the checker", start=at)
        plan = result.plan
        if plan is None or not plan.atoms:  # declarations: remembered for the next fragments
            new = self._declare(new_base)
            shown = "; ".join(" ".join(self.atoms[n].describe().split()) if n in self.atoms else f"{n} (point)"
                              for n in new)
            return FragmentResult(True, f"defined {shown}" if new else "declarations accepted", declared=new)
        self.points.update(plan.points)
        atoms = list(plan.atoms)
        names = tuple(a.name for a in atoms)
        end = atoms[-1].target or at

        def append() -> str:
            return self._append(atoms, at, plan.duration, frag.strip())

        how = self._call(append)
        declared = self._declare(new_base)  # declarations before a run line of the same fragment
        arrow = f"{at} -> {end}" if end != at else f"at {at}"
        tail = "" if atoms[-1].kind == "hold" else f"; it ends without a hold: then safe ({self.safe_kind})"
        pre = f"defined {', '.join(declared)}; " if declared else ""
        return FragmentResult(True, f"{pre}{how} {', '.join(names)} ({arrow}){tail}", names, declared,
                              start=at, end=end)

    def _declare(self, base: Declarations) -> tuple[str, ...]:
        """Take ``base`` (the declarations with a fragment's added); the names it adds."""
        if base is self.base:
            return ()
        self.base = base
        old = set(self.atoms) | set(self.point_names)
        self.atoms, self.point_names = script_index(base.script)
        return tuple(n for n in (*self.atoms, *self.point_names) if n not in old)

    def stop(self, why: str = ":stop") -> str:
        """Safe stop now: the running atom, the queue and the idle hold end (u = 0 / DISARM)."""
        was = self.where()
        self._call(lambda: self._make_safe(why))
        if was.status == "safe":
            return f"already safe ({self.safe_kind})"
        return f"safe stop: {was.atom} stopped, the plant is in its safe behaviour ({self.safe_kind})"

    def interrupt(self) -> str:
        """Ctrl-C: stop a running fragment safely; an idle hold keeps holding."""
        w = self.where()
        if w.status == "running":
            return "interrupted: " + self.stop("interrupted (Ctrl-C)")
        if w.status == "holding":
            return f"(nothing running: {w.atom} keeps holding {w.point}; :stop for a safe stop, Ctrl-D to quit)"
        return f"(nothing running: {w.describe()}; Ctrl-D to quit)"

    def log_to(self, path: str | Path | None, *, force: bool = False) -> str:
        """Log every sample from now to ``path`` (.csv or .jsonl); None stops logging.

        ``force`` lets it replace a file that is not a log dmdl wrote (:mod:`dmdl.io.outputs`)."""
        from dmdl.io.log import run_record

        # a JSON-lines log starts with its run's record, as `dmdl run --log` writes it
        script = self.filename if self.filename and not self.filename.startswith("<") else None
        kind = self.backend.capabilities.kind
        new = None if path is None else open_log(
            path, list(self.plant.state_names), list(self.plant.input_names), force=force,
            run=lambda: run_record(self.plan, script=script, backend=kind))

        def swap() -> RunLog | None:
            self.log = new
            return self.ex.attach_log(new)

        old = self._call(swap)
        if old is not None:
            old.close()
        if new is None:
            return f"logging stopped ({plural(old.rows, 'row')} in {old.path})" if old is not None else "not logging"
        return f"logging every sample to {new.path}"

    def plot(self, path: str | Path, *, force: bool = False) -> Path:
        """Draw the history so far (states, input, modes, phase portrait) to ``path``; returns
        the file written (``path`` checked first, and ``.png`` appended to a name without a
        suffix, as for ``dmdl run --plot``: see :func:`dmdl.automaton.plot.plot_path`)."""
        from dmdl.automaton.plot import plot_path, plot_run

        path = plot_path(path, force=force)

        def copy() -> tuple[History, Plan]:
            h, src = History(), self.history
            src.flush()
            h.t, h.x, h.u, h.mode, h.atom = list(src.t), list(src.x), list(src.u), list(src.mode), list(src.atom)
            h.transitions = list(src.transitions)
            return h, replace(self.ex.plan, atoms=list(self.ex.plan.atoms))

        h, plan = self._call(copy)
        if not h.t:
            raise SessionError("nothing to plot yet: no sample has been taken")
        return plot_run(h, plan, path, force=force)

    def perturb(self, dx: NDArray) -> None:
        """Kick the simulated plant's state by ``dx`` (tests and demonstrations of a fault)."""
        sim = self.backend
        if not isinstance(sim, SimBackend):
            raise SessionError("only a simulated plant can be kicked")

        def kick() -> None:
            self.ex.resync(*sim.perturb(dx))

        self._call(kick)

    # -- the control thread ----------------------------------------------------------------------

    def _call(self, fn: Callable[[], Any], timeout: float = 10.0) -> Any:
        """Run ``fn`` on the control thread between two samples; its result (or exception)."""
        if self._thread is None or not self._thread.is_alive() or threading.current_thread() is self._thread:
            return fn()
        fut: cf.Future = cf.Future()
        self._requests.put((fn, fut))
        return fut.result(timeout)

    def _serve(self) -> None:
        while True:
            try:
                fn, fut = self._requests.get_nowait()
            except queue.Empty:
                return
            self._run_request(fn, fut)

    def _run_request(self, fn: Callable[[], Any], fut: cf.Future) -> None:
        try:
            fut.set_result(fn())
        except BaseException as exc:  # noqa: BLE001 - handed back to the caller's thread
            fut.set_exception(exc)
        self._publish()

    def _loop(self) -> None:
        ex, dt = self.ex, self.plan.dt
        while not self._halt.is_set():
            if self.realtime:
                due = self._wall0 + ex.t
                # wait for the sample time on the request queue: changes are served at once
                while (lag := due - time.monotonic()) > 0:
                    try:
                        fn, fut = self._requests.get(timeout=lag)
                    except queue.Empty:
                        break
                    self._run_request(fn, fut)
                    if self._halt.is_set():
                        return
                late = time.monotonic() - due
                if late > dt:
                    self.late_samples += 1
                self.max_late_s = max(self.max_late_s, late)
                if late > RESYNC_PERIODS * dt:
                    self._wall0 += late  # stalled: the simulated plant waits instead of racing
                    self.resyncs += 1
            self._serve()
            if self._halt.is_set():
                return
            if self._lost is not None:
                try:
                    fn, fut = self._requests.get(timeout=0.1)
                    self._run_request(fn, fut)
                except queue.Empty:
                    pass
                continue
            try:
                self._fragment_deadline()
                ex.sample()
            except BaseException as exc:  # noqa: BLE001 - any fault: make the plant safe, go on
                self._fault(exc)
            self._publish()

    def _append(self, atoms: list[AtomPlan], at: str | None, duration: float | None, text: str) -> str:
        ex = self.ex
        now = self._where_of(self._snapshot())
        if now.point != at:
            raise SessionError(f"the plant moved on while the fragment was checked: the next fragment now "
                               f"starts at {now.point} ({now.describe()}); enter it again")
        how = "queued" if now.status == "running" else "running"
        first = ex.append(atoms)  # from the safe behaviour the backend resumes (a rig re-arms)
        frag = _Fragment(first, first + len(atoms) - 1, text, duration)
        act = ex.active
        if act is not None and act.index == first:
            frag.t_start = ex.t
        self._fragments.append(frag)
        return how

    def _fragment_deadline(self) -> None:
        """``run ... for T`` on a fragment: its time is its own (the executor's is the session's)."""
        ex, act = self.ex, self.ex.active
        if act is None or act.idle:
            self._fragments.clear()
            return
        self._fragments = [f for f in self._fragments if f.last >= act.index]
        for f in self._fragments:
            if f.first <= act.index <= f.last:
                if f.t_start is None:
                    f.t_start = act.t_start
                if f.duration is not None and ex.t >= f.t_start + f.duration - 1e-9:
                    self._cut(f"run for {f.duration:g} s")
                return

    def _cut(self, why: str) -> None:
        """End the running atom now; drop what is queued after it; a hold keeps holding."""
        ex = self.ex
        assert ex.active is not None
        self._fragments.clear()
        dropped = ex.halt(why)
        if dropped:
            self._emit(SessionEvent("dropped", ex.t, f"dropped {', '.join(dropped)}: {why}"))

    def _make_safe(self, why: str) -> None:
        """The plant's safe behaviour now: no atom, nothing queued; u = 0 or DISARM."""
        self._fragments.clear()
        self.ex.make_safe(why)  # the backend's safe_stop (DISARM on a rig)

    def _fault(self, exc: BaseException) -> None:
        ex, act = self.ex, self.ex.active
        t, x = ex.t, ex.x
        try:
            _status, fault = ex.classify(exc)
        except BaseException:  # noqa: BLE001 - not a plant fault: still make the plant safe
            fault = {"kind": "internal", "message": f"{type(exc).__name__}: {exc}", "t": t,
                     "mode": act.mode if act else None, "atom": act.plan.name if act else None}
        assert fault is not None
        fault["state"] = {n: (float(v) if math.isfinite(v) else None) for n, v in zip(self.plant.state_names, x)}
        self.faults.append(fault)
        self._emit(SessionEvent("fault", t, f"FAULT [{fault['kind']}] at t = {t:.3f} s in mode "
                                f"{fault.get('mode') or 'safe'}: {fault['message']}", fault))
        if act is None:
            # a fault with the plant already safe: the backend itself is gone (a lost link)
            self._lost = fault["message"]
            self._emit(SessionEvent("lost", t, f"the plant is lost: {fault['message']}; only :quit is left"))
            return
        self._make_safe(f"fault: {fault['kind']}")

    # -- snapshots ---------------------------------------------------------------------------

    def _snapshot(self, status: str | None = None) -> _Snap:
        ex, act = self.ex, self.ex.active
        queued: tuple[str, ...] = ()
        if status is None:
            status = "lost" if self._lost is not None else ("safe" if act is None else
                                                            ("holding" if self._holding(act) else "running"))
        if act is None:
            mode, atom, src, tgt, end = "safe", None, None, None, None
        else:
            mode, atom, src, tgt = act.mode, act.plan.name, act.plan.source, act.plan.target
            rest = ex.queued
            queued = tuple(a.name for a in rest)
            end = (rest[-1].target if rest else tgt) or None
        return _Snap(float(ex.t), np.array(ex.x, dtype=float), np.array(ex.u, dtype=float), ex.j, status,
                     mode, atom, src or None, tgt or None, end, queued, ex.samples)

    def _holding(self, act: ActiveAtom) -> bool:
        """The plant is held between fragments: the executor's idle hold, or an open-ended hold
        (no duration, no guard) that ends the string and has no fragment time limit."""
        if act.idle:
            return True
        a = act.plan
        if a.kind != "hold" or a.duration is not None or a.make_until is not None:
            return False
        if self.ex.queued:
            return False
        return not any(f.duration is not None and f.first <= act.index <= f.last for f in self._fragments)

    def _publish(self, status: str | None = None) -> None:
        old = self._snap
        self._snap = s = self._snapshot(status)
        if old is None or old.status != s.status or old.atom != s.atom or old.queued != s.queued:
            with self._cond:
                self._cond.notify_all()

    def _where_of(self, s: _Snap) -> Where:
        if s.status == "safe" or (s.status == "lost" and s.end is None):
            near, dist = self._nearest(s.x)
            return Where(s.t, s.status, s.mode, None, near, queued=(), distance=dist, safe_kind=self.safe_kind,
                         detail=self._lost or "")
        dist = None
        if s.status == "holding" and s.end in self.points and np.all(np.isfinite(s.x)):
            dist = float(np.linalg.norm(self.plant.difference(s.x, self.points[s.end])))
        return Where(s.t, s.status, s.mode, s.atom, s.end, s.source, s.target, s.queued, distance=dist,
                     safe_kind=self.safe_kind, detail=self._lost or "")

    def _nearest(self, x: NDArray) -> tuple[str | None, float | None]:
        """The point nearest the state (declared points first: they are the script's names)."""
        if not np.all(np.isfinite(x)):
            return None, None
        best: tuple[str | None, float] = (None, math.inf)
        order = [n for n in self.point_names if n in self.points] + [n for n in self.points if n not in self.point_names]
        for name in order:
            d = float(np.linalg.norm(self.plant.difference(x, self.points[name])))
            if d < best[1] - 1e-12:
                best = (name, d)
        return best[0], (None if best[0] is None else best[1])

    def _same_point(self, a: str, b: str) -> bool:
        if a == b:
            return True
        pa, pb = self.points.get(a), self.points.get(b)
        if pa is None or pb is None:
            return False
        from dmdl.checker.check import STATE_TOL

        return bool(np.max(np.abs(self.plant.difference(pa, pb))) <= STATE_TOL)

    def _emit(self, ev: SessionEvent) -> None:
        with self._events_lock:
            self.events.append(ev)
        if self._on_event is not None:
            try:
                self._on_event(ev)
            except Exception:  # noqa: BLE001 - a broken printer must not stop the plant's control
                pass


# -- building a session from a script --------------------------------------------------------------


def _first_holds(script: ast.Script) -> list[str]:
    """Candidates for the initial hold: the run line's first atom if it is a hold, then the
    script's holds in declaration order."""
    holds = [a.name.id for a in script.atoms if isinstance(a, ast.HoldAtom)]
    first: list[str] = []
    if script.run is not None and script.run.items:
        it = script.run.items[0]
        if isinstance(it, (ast.AtomRef, ast.ChoreoRef)) and it.name.id in holds:
            first.append(it.name.id)
    return first + [h for h in holds if h not in first]


def initial_plan(text: str, filename: str) -> tuple[Plan, str]:
    """The plan a session starts with, and a note saying what runs at the start.

    The plant starts at the script's start point.  The initial hold is the run line's first atom
    if it is a hold at that point, else the first hold declared at that point; it runs as its
    own one-atom fragment (with its own duration, then idle).  With no hold there the plant
    starts in its safe behaviour.

    Raises
    ------
    SessionError
        (with the checker's message) when the script's declarations are invalid or the plant's
        start cannot be placed at a point of the script.
    """
    plan, note, _decls = _initial(text, filename)
    return plan, note


def _initial(text: str, filename: str) -> tuple[Plan, str, Declarations]:
    """:func:`initial_plan`, and the script's declarations (parsed once, for the session)."""
    from dmdl.checker import check_script
    from dmdl.parser import parse
    from dmdl.parser.diagnostics import ScriptErrors

    try:
        script = parse(text, filename)
    except ScriptErrors as exc:
        raise SessionError(exc.render(text)) from None
    decls = Declarations.of_script(script)
    checked = check_script(decls.script)
    if not checked.ok:
        raise SessionError(checked.render())
    for name in _first_holds(script):
        r, _ = check_fragment(decls, name, at=None)
        if r.ok and r.plan is not None:
            return r.plan, f"the plant starts at {r.info.get('start')}, held by {name}", decls
    for a in script.atoms:
        if isinstance(a, ast.HoldAtom):
            continue
        r, _ = check_fragment(decls, a.name.id, at=None)
        if r.ok and r.plan is not None:
            r.plan.atoms = []
            return r.plan, (f"the plant starts at {r.info.get('start')} in its safe behaviour "
                            "(no hold of the script holds that point)"), decls
    raise SessionError(f"{filename}: the REPL cannot place the plant's start at a point where one of the "
                       "script's atoms begins; give the plant `start at POINT` and a hold at that point")


def open_session(path: str | Path, *, device: str | None = None, baud: int = 115200,
                 on_event: Callable[[SessionEvent], None] | None = None, realtime: bool = True,
                 text: str | None = None, offsets: Sequence[str] = ()) -> LiveSession:
    """Read a script, build the backend with :func:`~dmdl.automaton.backend.open_backend`
    (the simulation for ``device=None``, else the rig at that path or URL, opened), and return
    the session (not yet started).  ``offsets``: the rig's calibration, as ``NAME=ANGLE`` texts
    (:func:`dmdl.io.rig.parse_offsets`)."""
    from dmdl.checker import ScriptFileError

    name = str(path)
    if text is None:
        try:
            data = Path(path).read_bytes()
        except IsADirectoryError:
            raise ScriptFileError(f"cannot read {name}: it is a directory") from None
        except OSError as exc:
            raise ScriptFileError(f"cannot read {name}: {exc.strerror or exc}") from None
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            # read but not text: rejected with the parser's one located diagnostic (not-utf8 or
            # binary-file), as `dmdl check` and `dmdl run` reject it (exit 1)
            from dmdl.parser import parse
            from dmdl.parser.diagnostics import ScriptErrors

            try:
                parse(data, name)
            except ScriptErrors as exc:
                raise SessionError(exc.render()) from None
            raise SessionError(f"{name}: the file is not valid UTF-8") from None  # pragma: no cover
    plan, note, decls = _initial(text, name)
    backend = open_backend(device, plan, baud=baud, offsets=offsets)
    return LiveSession(decls, plan, backend, realtime=realtime, on_event=on_event, initial_note=note)
