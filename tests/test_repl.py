"""The live REPL, ``dmdl repl`` (issue 6): a session at a terminal (pexpect on a pty), the same
session piped with ``--json``, the prompt's responsiveness at 200 Hz, the same session on the
emulated rig, and the session's rules in process (completion from where the plant is, the
fragment's own time limit, declarations, a fault that leaves the plant safe).

What the plant must do comes from the thesis's swing-up (Section 4.2, Fig. 4.5): ``pump`` moves
the rotary pendulum from down to up and ends in the region of attraction of ``balance``
(Thm 4.1.2), which then holds up.  What the checker must say comes from the checker itself,
called here independently of the REPL (the REPL must show the checker's own message).
"""

from __future__ import annotations

import gc
import io
import json
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, SCRIPTS

pexpect = pytest.importorskip("pexpect")

SCRIPT = SCRIPTS / "swingup.chor"
WHERE = re.compile(r"(running|holding|safe) [^\r\n]*\(t = ([0-9.]+) s[^\r\n]*\r?\n")
HOLDING_UP = re.compile(r"holding balance at up \(t = ([0-9.]+) s")


def env_for(tmp_path: Path) -> dict[str, str]:
    return dict(os.environ, XDG_DATA_HOME=str(tmp_path / "data"), TERM="dumb", PYTHONUNBUFFERED="1")


def spawn(tmp_path: Path, *args: str):
    child = pexpect.spawn(sys.executable, ["-m", "dmdl", "repl", *args], cwd=str(ROOT), env=env_for(tmp_path),
                          encoding="utf-8", timeout=30, dimensions=(50, 250))
    child.delaybeforesend = None
    child.logfile_read = io.StringIO()  # the whole transcript, for the assertions and failures
    child.expect_exact("dmdl> ")
    return child


def ask_where(child) -> tuple[str, float]:
    child.sendline(":where")
    child.expect(WHERE)
    answer, t = child.after, float(child.match.group(2))
    child.expect_exact("dmdl> ")
    return answer, t


def checker_message(fragment: str, at: str) -> str:
    """The first line of what the checker itself says about ``fragment`` at point ``at``."""
    from dmdl.checker import check_fragment

    result, _ = check_fragment(SCRIPT.read_text(), fragment, at=at, filename=str(SCRIPT))
    assert not result.ok
    return result.render().splitlines()[0]


def drive_swingup_session(child, *, poll_s: float = 30.0) -> str:
    """The acceptance session: where, a rejected balance, pump + balance, poll, quit."""
    answer, _ = ask_where(child)
    assert "at down" in answer, answer  # the start point of scripts/swingup.chor (theta2 = pi - 0.05)
    child.sendline("balance")
    child.expect(r"rejected: ([^\r\n]*)\r?\n")
    assert child.match.group(1).strip() == checker_message("balance", "down")
    assert "start-mismatch" in child.match.group(1) and "begins at up" in child.match.group(1)
    child.expect_exact("dmdl> ")
    t0 = time.monotonic()
    child.sendline("pump, balance")
    child.expect(r"(queued|running) pump, balance \(down -> up\)")
    child.expect_exact("dmdl> ")
    back = time.monotonic() - t0
    # the prompt is back while the plant runs: the swing-up takes seconds (Fig. 4.5), not this
    answer, _ = ask_where(child)
    assert answer.startswith("running"), answer
    assert back < 5.0, f"the prompt came back after {back:.1f} s"
    deadline = time.monotonic() + poll_s
    while time.monotonic() < deadline:
        answer, _ = ask_where(child)
        if HOLDING_UP.search(answer):
            break
        time.sleep(1.0)
    else:
        raise AssertionError(f"not holding up after {poll_s:g} s; last :where: {answer}")
    child.sendline(":quit")
    child.expect(pexpect.EOF, timeout=30)
    transcript = child.logfile_read.getvalue()
    child.close()
    assert child.exitstatus == 0, transcript
    return transcript


# -- at a terminal -----------------------------------------------------------------------------


def test_terminal_session_on_the_simulated_plant(tmp_path):
    child = spawn(tmp_path, str(SCRIPT))
    transcript = drive_swingup_session(child)
    assert "safe stop: u = 0 on the simulated plant" in transcript
    # the swing-up's own transitions were printed while the prompt waited
    assert "pump.coast -> balance [until in roa(balance)]" in transcript or "-> balance [until in roa(balance)]" in transcript
    history = tmp_path / "data" / "dmdl" / "repl_history"
    assert history.exists() and "pump, balance" in history.read_text()


def test_ctrl_c_stops_a_running_fragment_safely_and_ctrl_d_quits(tmp_path):
    child = spawn(tmp_path, str(SCRIPT))
    child.sendline("pump, balance")
    child.expect_exact("dmdl> ")
    child.sendcontrol("c")
    child.expect(r"interrupted: safe stop: \w+ stopped, the plant is in its safe behaviour \(u = 0\)")
    child.expect_exact("dmdl> ")
    answer, _ = ask_where(child)
    assert answer.startswith("safe (u = 0)"), answer
    time.sleep(0.5)  # a ^D typed ahead, before the prompt reads keys, is the tty's own EOF
    child.sendcontrol("d")
    child.expect(pexpect.EOF, timeout=30)
    child.close()
    assert child.exitstatus == 0 and "safe stop" in child.logfile_read.getvalue()


# -- without a terminal ------------------------------------------------------------------------


def test_piped_session_prints_one_json_object_per_line(tmp_path):
    lines = [":where", "balance", "", "# the swing-up, then the catch", "pump, balance", ":where", ":atoms"]
    inp = tmp_path / "session.txt"
    inp.write_text("\n".join(lines) + "\n")
    with open(inp) as f:
        proc = subprocess.run([sys.executable, "-m", "dmdl", "repl", str(SCRIPT), "--json"], stdin=f,
                              capture_output=True, text=True, timeout=90, cwd=ROOT, env=env_for(tmp_path))
    assert proc.returncode == 0, proc.stderr
    out = [json.loads(s) for s in proc.stdout.splitlines()]
    assert len(out) == len(lines)
    for obj, line in zip(out, lines):
        assert set(obj) == {"input", "ok", "where", "message"}
        assert obj["input"] == line
    by = {o["input"]: o for o in out}
    assert by["balance"]["ok"] is False and by["balance"]["where"] == "down"
    assert checker_message("balance", "down") in by["balance"]["message"]
    # an empty line says nothing of its own; only the plant's events while it ran, if any (the
    # script's hold settles 2 s in, which a slow machine can reach by this line)
    assert by[""]["ok"] is True
    assert all(e.lstrip().startswith("t =") for e in by[""]["message"].splitlines()), by[""]["message"]
    assert by["pump, balance"]["ok"] is True
    # the fragment ran to its end before the next line was read: the catch is in its message
    assert "-> balance [until in roa(balance)]" in by["pump, balance"]["message"]
    last_where = [o for o in out if o["input"] == ":where"][-1]
    assert last_where["where"] == "up" and last_where["message"].startswith("holding balance at up")
    # from up only balance can start (the script's atoms: settle at down, pump down -> up)
    assert "balance" in by[":atoms"]["message"] and "pump" not in by[":atoms"]["message"]
    assert "safe stop" in proc.stderr  # the end of the input quits with a safe stop


def test_no_script_says_what_to_do():
    proc = subprocess.run([sys.executable, "-m", "dmdl", "repl"], capture_output=True, text=True, timeout=60,
                          cwd=ROOT, stdin=subprocess.DEVNULL)
    assert proc.returncode == 2
    assert "dmdl repl scripts/swingup.chor" in proc.stderr


# -- responsiveness at 200 Hz ------------------------------------------------------------------


def test_prompt_answers_while_the_plant_runs_at_200_hz(tmp_path):
    text = SCRIPT.read_text()
    text, n = re.subn(r"rate\s+60\s*Hz", "rate 200 Hz", text)
    assert n == 1
    script = tmp_path / "swingup_200hz.chor"
    script.write_text(text)
    child = spawn(tmp_path, str(script))
    child.sendline("pump, balance")
    child.expect_exact("dmdl> ")
    times, stamps = [], []
    for _ in range(20):
        w0 = time.monotonic()
        _, t = ask_where(child)
        times.append(time.monotonic() - w0)
        stamps.append((w0, t))
        time.sleep(0.1)
    child.sendline(":quit")
    child.expect(pexpect.EOF, timeout=30)
    child.close()
    assert child.exitstatus == 0
    # generous: the machine is shared (bench/bench_repl.py measures the real figures)
    assert statistics.median(times) < 1.0
    # the plant runs in real time while the prompt waits: plant time ~ wall time
    (wa, ta), (wb, tb) = stamps[0], stamps[-1]
    assert 0.5 < (tb - ta) / (wb - wa) < 1.5


# -- on the emulated rig -----------------------------------------------------------------------


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs a POSIX pseudo-terminal")
def test_terminal_session_on_the_rig_emulator(tmp_path):
    from dmdl.io.emulator import RigEmulator

    # The emulator runs on a thread of this (large) test process: a garbage collection of the
    # whole suite's objects could stall it past the host's 3-period watchdog (50 ms), which is
    # a test artefact, not the REPL's behaviour.  Keep the collector out of the session.
    gc.collect()
    gc.freeze()
    gc.disable()
    emu = RigEmulator("rotary_pendulum", rate_hz=60).start()  # the script's 60 Hz
    try:
        child = spawn(tmp_path, str(SCRIPT), "--device", emu.path)
        transcript = drive_swingup_session(child)
        assert "safe stop: DISARM sent to the rig (acknowledged)" in transcript
        assert emu.wait_for_event("DISARM received", timeout=5.0)
        arms = [t for t, e in emu.events if e == "ARM received"]
        disarms = [t for t, e in emu.events if e == "DISARM received"]
        assert arms and disarms and disarms[-1] > arms[-1]  # the session ended disarmed
        assert not emu.armed
        assert emu.commands_received > 60 * 5  # it drove the rig for the swing-up's seconds
    finally:
        emu.stop()
        gc.enable()
        gc.unfreeze()


# -- the session's rules, in process -----------------------------------------------------------


@pytest.fixture
def session():
    from dmdl.repl.session import open_session

    s = open_session(SCRIPT, realtime=False)
    s.start()
    yield s
    s.close()


def test_completion_offers_only_what_can_start_here(session):
    from dmdl.repl.app import ReplCompleter

    assert session.wait_settled(timeout=30)  # settle for 2 s, then it keeps holding down
    assert session.where().point == "down"
    c = ReplCompleter(session)
    names = lambda text: {w for w, _ in c.words(text)}  # noqa: E731
    assert names("") == {"settle", "pump"}  # the atoms whose source is down
    assert names("p") == {"pump"}
    assert names("pump, ") == {"balance"}  # after pump the plant is at up
    assert names("pump, balance, ") == {"balance"}
    assert names(":w") == {":where"}
    assert {"down", "up"} <= names("atom wait = hold ")


def test_declarations_and_the_fragments_own_time_limit(session):
    assert session.wait_settled(timeout=30)
    r = session.submit("atom rest = hold down with lqr() for 1 s")
    assert r.ok and r.declared == ("rest",), r.message
    assert "rest" in {e.name for e in session.atoms_here()}
    r = session.submit("rest for 0.5 s")  # the fragment's limit ends rest before its own 1 s
    assert r.ok, r.message
    assert session.wait_settled(timeout=30)
    began = [e for e in session.events if e.message.endswith("-> rest [next fragment]")]
    assert began, [e.message for e in session.events]
    t_start = began[-1].t
    w = session.where()
    assert w.status == "holding" and w.atom == "rest"
    cut = [e for e in session.events if "run for 0.5 s" in e.message]
    assert cut and cut[0].message.startswith("rest -> rest (holding)")
    assert cut[0].t == pytest.approx(t_start + 0.5, abs=2.5 / session.plan.rate_hz)
    bad = session.submit("atom oops = hold nowhere with lqr()")
    assert not bad.ok and "unknown-point" in bad.message and "oops" not in session.atoms


def test_a_fault_leaves_the_plant_safe_and_the_session_goes_on(session):
    from dmdl.repl.shell import Shell

    r = session.submit("pump, balance")
    assert r.ok, r.message
    assert session.wait_settled(timeout=60)
    assert session.where().status == "holding" and session.where().point == "up"
    session.perturb(np.array([0.0, 0.0, 0.0, 40.0]))  # a kick far beyond balance's region
    deadline = time.monotonic() + 10
    while session.where().status != "safe" and time.monotonic() < deadline:
        time.sleep(0.01)
    assert session.where().status == "safe"
    assert session.faults and session.faults[0]["kind"] == "left-region"
    assert any(e.kind == "safe" for e in session.events)
    reply = Shell(session).handle(":where")
    assert reply.ok and reply.message.startswith("safe (u = 0)")


def test_offset_reaches_the_rig_backend_and_needs_a_device(tmp_path):
    from dmdl.io.emulator import RigEmulator
    from dmdl.repl.session import open_session

    emu = RigEmulator("rotary_pendulum", rate_hz=60).start()
    try:
        session = open_session(SCRIPTS / "swingup.chor", device=emu.path, offsets=["theta2=2deg"])
        try:
            assert session.backend.offsets.tolist() == pytest.approx([np.radians(2.0)])
        finally:
            session.backend.stop()
    finally:
        emu.stop()
    p = subprocess.run([sys.executable, "-m", "dmdl", "repl", str(SCRIPTS / "swingup.chor"), "--offset", "theta2=0.1"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert p.returncode == 2 and "it needs --device" in p.stderr, p.stderr


def test_a_json_lines_log_of_the_repl_starts_with_its_run_record(tmp_path):
    log = tmp_path / "session.jsonl"
    inp = tmp_path / "session.txt"
    inp.write_text(f":log {log}\npump, balance\n:log off\n")
    with open(inp) as f:
        proc = subprocess.run([sys.executable, "-m", "dmdl", "repl", str(SCRIPT), "--json"], stdin=f,
                              capture_output=True, text=True, timeout=90, cwd=ROOT, env=env_for(tmp_path))
    assert proc.returncode == 0, proc.stderr
    first = json.loads(log.read_text().splitlines()[0])
    assert first["type"] == "run" and first["plant"] == "rotary_pendulum"
    assert first["script"] == str(SCRIPT.resolve()) and first["backend"] == "simulated"
    from dmdl.io.logread import read_log

    assert read_log(log).meta["plant"] == "rotary_pendulum"
