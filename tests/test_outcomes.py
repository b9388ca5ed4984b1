"""How a run ends, told truthfully: ``completed`` only when the string finished, ``cut`` when a
limit stopped it first, ``never-caught`` and ``never-ended`` faults, and memory bounded on a run
of any length.  End to end through the real ``dmdl run`` where the checker lets a script through;
where it does not (a start outside the first hold's region, an atom limit the checker does not
set yet), the plan from :func:`dmdl.checker.check_source` is changed and run in-process."""

from __future__ import annotations

import ast
import json
import math
import re

import numpy as np
import pytest

from conftest import ROOT, SCRIPTS, dmdl, read_csv

from dmdl.automaton.executor import Executor, run_plan
from dmdl.automaton.history import History
from dmdl.automaton.plan import DEFAULT_ATOM_LIMIT_S, DEFAULT_CATCH_DWELL_S, AtomPlan
from dmdl.checker import check_source
from dmdl.cli import EXIT_CUT, EXIT_FAULT, EXIT_OK
from dmdl.plants.sim import SimBackend

STATUSES = {"completed", "cut", "faulted", "aborted"}


def run_script(tmp_path, text: str, *extra: str, name: str = "s.chor"):
    f = tmp_path / name
    f.write_text(text)
    log = tmp_path / (f.stem + ".csv")
    proc = dmdl("run", str(f), "--json", "--log", str(log), *extra)
    assert proc.stdout.strip(), proc.stderr
    return json.loads(proc.stdout), read_csv(log), proc


def swingup(**subs: str) -> str:
    text = (SCRIPTS / "swingup.chor").read_text()
    for old, new in subs.items():
        assert old in text, old
        text = text.replace(old, new)
    return text


def plan_of(text: str):
    res = check_source(text)
    assert res.ok and res.plan is not None, res.render()
    return res.plan


# -- 1. cut ------------------------------------------------------------------------------------


def test_until_in_the_middle_of_the_string_is_cut_with_exit_4(tmp_path):
    log = tmp_path / "torus.csv"
    p = dmdl("run", str(SCRIPTS / "torus.chor"), "--until", "3", "--json", "--log", str(log))
    assert p.returncode == EXIT_CUT == 4, p.stderr
    s = json.loads(p.stdout)
    assert s["status"] == "cut" and s["fault"] is None
    # torus.chor: east 1 s, north 1 s, diag 2 s, ...: at t = 3 diag has run 1 s of its 2
    assert s["cut"] == {"atom": "diag", "mode": "diag", "t": 3.0, "by": "--until 3 s",
                        "atom_elapsed_s": 1.0, "not_run": ["east", "north", "east", "north", "home"]}
    assert s["atoms"][-1] == {"name": "diag", "start_s": 2.0, "end_s": 3.0, "ended_by": "--until 3 s"}
    assert len(read_csv(log)) == 300
    text = dmdl("run", str(SCRIPTS / "torus.chor"), "--until", "3")
    assert text.returncode == 4 and text.stdout.count("cut: ") == 1
    assert "CUT by --until 3 s at t = 3.000 s in atom diag" in text.stdout


def test_until_before_the_run_for_cuts_the_final_hold(tmp_path):
    s, _, p = run_script(tmp_path, (SCRIPTS / "swingup.chor").read_text(), "--until", "10")
    assert p.returncode == 4, p.stderr
    assert s["status"] == "cut" and s["cut"]["atom"] == "balance" and s["cut"]["not_run"] == []
    assert s["cut"]["by"] == "--until 10 s" and s["cut"]["t"] == pytest.approx(10.0)


def test_run_for_shorter_than_its_string_is_cut():
    # the checker refuses such a run line (its nominal simulation is cut); the executor still
    # tells the truth when the plan gets one
    plan = plan_of((SCRIPTS / "turns.chor").read_text())
    plan.duration = 5.0
    res = run_plan(plan)
    # rest 1 s, then spin's three pulse pairs (far longer than 4 s): the turn is stopped mid-train
    assert res.status == "cut" and res.fault is None and res.cut is not None
    assert res.cut["atom"] == "spin" and res.cut["by"] == "run for 5 s" and res.cut["not_run"] == ["settle"]
    assert res.cut["t"] == pytest.approx(5.0) and res.to_dict()["cut"] == res.cut


def test_run_for_ends_the_final_open_hold_completed(tmp_path):
    s, rows, p = run_script(tmp_path, (SCRIPTS / "swingup.chor").read_text())
    assert p.returncode == EXIT_OK, p.stderr
    assert s["status"] == "completed" and s["cut"] is None and s["fault"] is None
    assert s["atoms"][-1]["name"] == "balance" and s["atoms"][-1]["ended_by"] == "run for 20 s"
    # an --until at or past the run's own end does not cut it
    late, _, p2 = run_script(tmp_path, (SCRIPTS / "swingup.chor").read_text(), "--until", "25")
    assert p2.returncode == 0 and late["status"] == "completed" and late["duration_s"] == pytest.approx(20.0)
    assert late["atoms"][-1]["ended_by"] == "run for 20 s"


def test_a_string_that_ends_on_its_own_is_completed(tmp_path):
    # turns.chor has no `for`: its last hold ends after its 3 s
    s, _, p = run_script(tmp_path, (SCRIPTS / "turns.chor").read_text())
    assert p.returncode == 0 and s["status"] == "completed" and s["cut"] is None
    assert s["atoms"][-1]["ended_by"] == "after 3 s" and s["transitions"][-1]["to"] == "end"


def test_last_atom_ending_by_its_duration_at_the_run_for_is_completed(tmp_path):
    # settle lasts 2 s and the run 2 s: both ends fall on one sample; the atom's own end counts
    text = swingup(**{"run settle, pump, balance for 20 s": "run settle for 2 s"})
    s, _, p = run_script(tmp_path, text)
    assert p.returncode == 0, p.stderr
    assert s["status"] == "completed" and s["atoms"][-1]["ended_by"] == "after 2 s"


# -- 2. never caught ---------------------------------------------------------------------------


def run_cli_moved(monkeypatch, capsys, tmp_path, text: str, theta2: float, *extra: str):
    """The real ``dmdl run`` in-process on ``text``, its start moved to ``theta2`` after the check
    (the checker refuses a start outside the first hold's region, and a script whose nominal
    simulation faults, so this is the executor's safety net under the checker's rules)."""
    import dmdl.checker
    from dmdl.cli import main

    real = dmdl.checker.check_file

    def moved(path, **kw):
        res = real(path, **kw)
        res.plan.x0 = res.plan.x0.copy()
        res.plan.x0[2] = theta2
        return res

    monkeypatch.setattr(dmdl.checker, "check_file", moved)
    f = tmp_path / "moved.chor"
    f.write_text(text)
    log = tmp_path / "moved.csv"
    code = main(["run", str(f), "--json", "--log", str(log), *extra])
    out = capsys.readouterr().out
    return code, json.loads(out), read_csv(log)


NEVER_CAUGHT = """plant rotary_pendulum
  input |u| <= 0.5
  rate 60 Hz
  start at up
point up = {theta2: 0}
atom balance = hold up with lqr()
run balance for 10 s
"""


def test_a_hold_that_never_catches_its_state_is_a_fault_with_exit_3(monkeypatch, capsys, tmp_path):
    # 0.03 rad from up with |u| <= 0.5: the link falls and spins; before, this run `completed`
    code, s, rows = run_cli_moved(monkeypatch, capsys, tmp_path, NEVER_CAUGHT, 0.03)
    assert code == EXIT_FAULT == 3
    f = s["fault"]
    assert s["status"] == "faulted" and f["kind"] == "never-caught" and f["atom"] == "balance"
    assert f["dwell_s"] == DEFAULT_CATCH_DWELL_S == 5.0 and f["t"] == pytest.approx(DEFAULT_CATCH_DWELL_S)
    assert "never entered the certified region of attraction of balance within 5 s" in f["message"]
    assert f["guard"] == "the certified region of attraction of balance"
    assert abs(s["final_state"]["theta2"]) > 0.3  # fallen: nowhere near up
    # the log is complete up to the fault: one row per period, the last one just before it
    t = np.array([float(r["t"]) for r in rows])
    assert t[0] == 0.0 and np.allclose(np.diff(t), 1 / 60, atol=1e-5)
    assert t[-1] == pytest.approx(f["t"] - 1 / 60, abs=1e-6)


def test_a_start_the_bounded_input_cannot_catch_is_never_caught():
    # the same in-process; and with a dwell longer than the run
    plan = plan_of(NEVER_CAUGHT)
    plan.x0 = plan.x0.copy()
    plan.x0[2] = 0.03
    res = run_plan(plan)
    assert res.status == "faulted" and res.fault is not None
    assert res.fault["kind"] == "never-caught" and res.fault["t"] == pytest.approx(DEFAULT_CATCH_DWELL_S)
    assert abs(res.final_state["theta2"]) > 0.3  # fallen: nowhere near up
    # a dwell longer than the run: the run's `for` ends the hold, never caught: a fault still
    plan.atoms[0].catch_dwell = 100.0
    late = run_plan(plan)
    assert late.status == "faulted" and late.fault["kind"] == "never-caught"
    assert late.fault["t"] == pytest.approx(10.0) and "before it ended (run for 10 s)" in late.fault["message"]


def test_a_hold_caught_at_the_start_completes_and_live_mode_is_unchanged():
    plan = plan_of(NEVER_CAUGHT)
    assert run_plan(plan).status == "completed"
    # the REPL's live mode: no catch dwell (nor atom limit); the string runs as before
    plan.x0 = plan.x0.copy()
    plan.x0[2] = 0.03
    ex = Executor(plan, SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max), live=True)
    ex.start()
    for _ in range(int(8 * plan.rate_hz)):
        assert ex.sample()
    ex.backend.stop()


# -- 3. atom limits ----------------------------------------------------------------------------


def test_a_move_past_its_limit_faults_never_ended_naming_the_atom_and_guard():
    plan = plan_of((SCRIPTS / "swingup.chor").read_text())
    pump = plan.atoms[1]
    assert pump.name == "pump" and pump.kind == "move"
    # the checker sets the limit (e.g. from the nominal swing-up time); the test sets a small one
    pump.limit, pump.limit_reason = 0.5, "a test's limit of 0.5 s"
    res = run_plan(plan)
    f = res.fault
    assert res.status == "faulted" and f is not None and f["kind"] == "never-ended"
    assert f["atom"] == "pump" and f["guard"] == "until in roa(balance)"
    assert f["t"] == pytest.approx(2.5, abs=1e-9)  # settle's 2 s, then the limit
    assert f["limit_s"] == 0.5 and f["limit_reason"] == "a test's limit of 0.5 s"
    assert "move 'pump' did not end within its limit of 0.5 s (a test's limit of 0.5 s)" in f["message"]
    assert "its guard 'until in roa(balance)' never fired" in f["message"]
    # a limit the guard beats is no fault
    pump.limit = DEFAULT_ATOM_LIMIT_S
    assert run_plan(plan).status == "completed"


def test_atom_plan_fields_for_the_checker():
    names = set(AtomPlan.__dataclass_fields__)
    assert {"limit", "limit_reason", "catch_dwell"} <= names
    assert DEFAULT_ATOM_LIMIT_S == 120.0 and DEFAULT_CATCH_DWELL_S == 5.0


# -- 4. the no-atom safety net -----------------------------------------------------------------


def test_a_string_shorter_than_its_run_for_still_faults_no_atom():
    plan = plan_of("plant pendulum\natom rest = hold down with lqr() for 1 s\nrun rest\n")
    plan.duration = 3.0  # what the checker refuses at check time
    res = run_plan(plan)
    assert res.status == "faulted" and res.fault["kind"] == "no-atom" and res.fault["t"] == pytest.approx(1.0)


# -- 5. the documented schema ------------------------------------------------------------------


def _executor_fault_kinds() -> set[str]:
    tree = ast.parse((ROOT / "dmdl" / "automaton" / "executor.py").read_text())
    kinds = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            fn = node.func
            name = fn.id if isinstance(fn, ast.Name) else fn.attr if isinstance(fn, ast.Attribute) else ""
            if name in ("_Fault", "_fault_record") and isinstance(node.args[0].value, str):
                kinds.add(node.args[0].value)
    return kinds


def _doc_table_keys(header: str) -> set[str]:
    """The backticked first cells of the table in docs/safety.md whose header starts ``header``."""
    lines = (ROOT / "docs" / "safety.md").read_text().splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith(header))
    keys = set()
    for line in lines[i + 2:]:
        if not line.startswith("|"):
            break
        m = re.match(r"\|\s*`([^`]+)`", line)
        if m:
            keys.add(m.group(1))
    return keys


def test_every_fault_kind_and_status_is_documented():
    kinds = _executor_fault_kinds()
    assert {"left-region", "never-caught", "never-ended", "no-atom", "zeno", "plant"} <= kinds
    documented = _doc_table_keys("| `fault.kind` |")
    assert kinds <= documented, f"fault kinds missing from docs/safety.md: {sorted(kinds - documented)}"
    assert documented <= kinds, f"documented kinds the executor never produces: {sorted(documented - kinds)}"
    # the backends raise PlantFault, which the executor reports as kind "plant"
    for src in ("dmdl/plants/sim.py", "dmdl/io/rig.py"):
        assert "PlantFault(" in (ROOT / src).read_text()
    assert _doc_table_keys("| `status` |") == STATUSES
    # every status has its exit code, in the CLI and in its help
    run_src = (ROOT / "dmdl" / "cli" / "run.py").read_text()
    for status in STATUSES:
        assert f'"{status}": EXIT_' in run_src
    help_text = dmdl("run", "--help").stdout
    assert "3 faulted" in help_text and "4 cut" in help_text
    assert "4 run cut short" in dmdl("--help").stdout
    assert "4 run cut short" in (ROOT / "README.md").read_text()


# -- 6. bounded memory -------------------------------------------------------------------------


def test_history_over_a_million_samples_stays_under_its_bound():
    h = History(max_samples=10_000)
    x, u = np.zeros(4), np.zeros(1)
    peak = 0
    for i in range(1_000_000):
        h.on_sample(i / 60, 0, "hold" if i < 500_000 else "move", "a", x, u)
        if i % 997 == 0:
            peak = max(peak, len(h.t))
    peak = max(peak, len(h.t))
    assert peak <= 10_000 and h.stride >= 128  # 1e6 / 1e4 halved down: an even grid
    t, xs, us = h.arrays()
    assert len(t) <= 10_001 and xs.shape == (len(t), 4)
    assert t[0] == 0.0 and t[-1] == pytest.approx(999_999 / 60)  # the first and the latest sample
    assert 500_000 / 60 in set(t.tolist())  # the first sample of the second mode


def test_history_stays_bounded_when_modes_change_every_few_samples():
    # the first sample of each mode is kept while those fit: 1e6 samples with a new mode every 3
    h = History(max_samples=2_000)
    x, u = np.zeros(2), np.zeros(1)
    for i in range(1_000_000):
        h.on_sample(i * 0.01, 0, "ab"[(i // 3) % 2], "a", x, u)
        assert len(h.t) <= 2_000 if i % 4999 == 0 else True
    assert len(h.t) <= 2_000 and h.arrays()[0][-1] == pytest.approx(9999.99)


def test_the_executor_keeps_the_first_and_latest_transitions():
    plan = plan_of((SCRIPTS / "torus.chor").read_text())
    ex = Executor(plan, SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max), max_transitions=4)
    res = ex.run()
    d = res.to_dict()
    assert res.status == "completed" and len(res.transitions) == 4
    assert d["transitions_dropped"] == res.transitions[-1]["j"] - 4 > 0
    assert [r["j"] for r in res.transitions][:2] == [1, 2]
    assert res.transitions[-1]["to"] == "end"
    assert "transitions_dropped" not in run_plan(plan_of((SCRIPTS / "torus.chor").read_text())).to_dict()


def test_every_status_maps_to_its_exit_code():
    from dmdl.cli import EXIT_INTERRUPTED

    assert (EXIT_OK, EXIT_FAULT, EXIT_CUT, EXIT_INTERRUPTED) == (0, 3, 4, 130)
    assert math.isfinite(DEFAULT_ATOM_LIMIT_S)


# -- 7. Ctrl-C at a sample's boundary -----------------------------------------------------------


def _interrupted_run(tmp_path, where: str, at: int = 10, twice: bool = False):
    """swingup.chor on the simulated plant with Executor.interrupt() (what dmdl run's SIGINT and
    SIGTERM handler calls) called at sample ``at``: during the sample's own work, before its row
    is written (from the controller's step 3), or while the executor waits for the plant (from
    the backend's step), or while the run stops (from the backend's stop)."""
    from dmdl.io.log import open_log

    plan = plan_of((SCRIPTS / "swingup.chor").read_text())
    seen = {"inputs": 0, "steps": 0}

    class Ex(Executor):
        def _input(self, act, t, x):
            seen["inputs"] += 1
            if where == "sample" and seen["inputs"] == at:
                self.interrupt()
                if twice:
                    self.interrupt()
            return super()._input(act, t, x)

    class Sim(SimBackend):
        def step(self, u):
            seen["steps"] += 1
            if where == "wait" and seen["steps"] == at:
                ex.interrupt()
            return super().step(u)

        def stop(self):
            if where == "stop":
                ex.interrupt()  # the safe stop is not cut short
            super().stop()

    log_path = tmp_path / "run.csv"
    log = open_log(log_path, list(plan.plant.state_names), list(plan.plant.input_names))
    ex = Ex(plan, Sim(plan.plant, plan.rate_hz, u_max=plan.u_max), log=log, until=3.0)
    return ex.run(), read_csv(log_path), plan.dt


def test_an_interrupt_during_a_sample_stops_after_it_is_answered_and_logged(tmp_path):
    res, rows, dt = _interrupted_run(tmp_path, "sample", at=10)
    assert res.status == "aborted" and res.atoms[-1]["ended_by"] == "interrupted"
    # asked before the 10th sample's row: that sample was finished (its row is the last), and
    # no further sample was taken
    assert res.samples == len(rows) == 10
    assert float(rows[-1]["t"]) == pytest.approx(res.duration_s, abs=1e-6)
    assert res.duration_s == pytest.approx(9 * dt, abs=1e-9)


def test_an_interrupt_while_waiting_for_the_plant_stops_at_once(tmp_path):
    res, rows, dt = _interrupted_run(tmp_path, "wait", at=10)
    assert res.status == "aborted"
    # raised in the wait after the 10th sample: its row is the last, the next never came
    assert res.samples == len(rows) == 10
    assert float(rows[-1]["t"]) == pytest.approx(res.duration_s, abs=1e-6)


def test_a_second_interrupt_during_a_sample_stops_at_once(tmp_path):
    # the escape from a sample that never finishes: the second call raises where it is, in
    # step 3 of the 10th sample, which therefore has no row
    res, rows, dt = _interrupted_run(tmp_path, "sample", at=10, twice=True)
    assert res.status == "aborted" and res.samples == len(rows) == 9


def test_an_interrupt_while_the_run_stops_is_ignored(tmp_path):
    res, rows, dt = _interrupted_run(tmp_path, "stop")
    assert res.status == "cut" and len(rows) == res.samples > 0  # --until 3 s, then the safe stop
