"""The executor's public live API, and the REPL driving the executor and the backend through it
only (issue 11, item 5): the running atom as a read-only copy, the queue, appending from the safe
behaviour (the backend resumes: a rig re-arms), a log attached and detached, a new measurement
from outside the loop; the REPL's sources write none of the executor's state.
"""

from __future__ import annotations

import dataclasses
import re
import time

import numpy as np
import pytest

from conftest import ROOT, SCRIPTS
from dmdl.automaton.executor import ActiveAtom, Executor
from dmdl.checker import check_file
from dmdl.io.log import open_log
from dmdl.plants.sim import SimBackend


@pytest.fixture
def live():
    """rig_swingup.chor's atoms on the simulated plant, live, started in ``settle``."""
    r = check_file(SCRIPTS / "rig_swingup.chor")
    assert r.ok and r.plan is not None
    plan = r.plan
    atoms = list(plan.atoms)
    plan.atoms = atoms[:1]  # settle, as the REPL starts it; pump and balance come later
    sim = SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max)
    ex = Executor(plan, sim, live=True)
    ex.start()
    yield ex, sim, atoms
    sim.stop()


def test_the_running_atom_is_a_read_only_copy(live):
    ex, _, atoms = live
    a = ex.active
    assert isinstance(a, ActiveAtom) and a.name == "settle" and a.index == 0 and a.mode == "settle"
    assert a.plan is atoms[0] and a.t_start == 0.0 and not a.idle
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.idle = True  # type: ignore[misc]
    assert ex.queued == ()
    for _ in range(int(2.5 * 60)):  # settle's 2 s: then it keeps holding (idle), live
        assert ex.sample()
    assert ex.active is not None and ex.active.idle and ex.active.name == "settle"
    assert ex.transitions[-1]["to"] == "settle (holding)"


def test_append_returns_where_the_atoms_start_and_queues_them(live):
    ex, _, atoms = live
    first = ex.append(atoms[1:])  # pump, balance after the running settle
    assert first == 1
    assert [a.name for a in ex.queued] == ["pump", "balance"]
    for _ in range(int(12 * 60)):
        ex.sample()
    assert ex.active is not None and ex.active.name == "balance" and ex.queued == ()


def test_from_the_safe_behaviour_append_resumes_the_backend(live):
    ex, sim, atoms = live
    ex.make_safe(":stop")
    assert ex.active is None and sim.safe_stopped
    for _ in range(5):
        ex.sample()
        assert not ex.u.any()  # u = 0: the executor's and the backend's safe behaviour
    assert ex.append(atoms[:1]) == 1  # settle again, from where the plant is
    assert not sim.safe_stopped and ex.active is not None and ex.active.index == 1
    assert ex.transitions[-1]["from"] == "safe" and ex.transitions[-1]["guard"] == "next fragment"


def test_a_log_is_attached_and_detached_between_samples(live, tmp_path):
    ex, sim, _ = live
    log = open_log(tmp_path / "live.csv", list(sim.plant.state_names), list(sim.plant.input_names))
    assert ex.attach_log(log) is None
    for _ in range(10):
        ex.sample()
    assert ex.attach_log(None) is log
    ex.sample()
    log.close()
    assert log.rows == 10


def test_resync_takes_a_measurement_from_outside_the_loop(live):
    ex, sim, _ = live
    ex.sample()
    t, x = sim.perturb(np.array([0.0, 0.0, 0.0, 0.5]))
    ex.resync(t, x)
    assert ex.t == pytest.approx(1 / 60) and ex.x[3] == pytest.approx(0.5)
    ex.sample()
    assert ex.samples == 2


def test_the_repl_writes_none_of_the_executors_state():
    for path in sorted((ROOT / "dmdl" / "repl").glob("*.py")):
        src = path.read_text()
        assert not re.search(r"\bex\.[A-Za-z_]\w*(\.\w+)*\s*=(?!=)", src), path  # ex.x = ..., ex.log = ...
        assert ".act." not in src and ".act " not in src and "ex._" not in src, path
        assert "getattr(self.backend" not in src and "hasattr(" not in src, path


def test_a_live_session_on_the_in_process_emulator_rearms_through_the_executor():
    from dmdl.repl.session import open_session

    session = open_session(SCRIPTS / "rig_swingup.chor", device="emu://rotary_pendulum?rate=60")
    rig = session.backend
    try:
        w = session.start()
        assert session.is_rig and session.safe_kind == "DISARM" and not session.realtime  # the board's clock
        assert w.atom == "settle"
        assert session.wait_settled(timeout=15)
        assert session.where().status == "holding"
        assert "safe stop" in session.stop()
        assert session.where().status == "safe" and rig.safe_stopped and not rig.running
        r = session.submit("settle")  # from the safe behaviour at down: the rig re-arms
        assert r.ok, r.message
        assert rig.running and not rig.safe_stopped
        assert session.where().atom == "settle"
        assert "link" in session.state()
    finally:
        msg = session.close()
    assert msg.startswith("safe stop: DISARM sent to the rig (acknowledged)")
    assert not session.faults


def test_a_live_session_kicks_the_simulated_plant_and_logs(tmp_path):
    from dmdl.repl.session import open_session

    session = open_session(SCRIPTS / "swingup.chor", realtime=False)
    session.start()
    try:
        assert session.wait_settled(timeout=30)
        assert session.log_to(tmp_path / "s.csv").startswith("logging every sample")
        session.perturb(np.array([0.0, 0.0, 0.0, 40.0]))  # far out of the hold's region
        deadline = time.monotonic() + 10
        while session.where().status != "safe" and time.monotonic() < deadline:
            time.sleep(0.01)
        assert session.faults and session.faults[0]["kind"] == "left-region"
        assert session.log_to(None).startswith("logging stopped")
    finally:
        session.close()
    assert (tmp_path / "s.csv").read_text().startswith("t,j,mode,atom,")
