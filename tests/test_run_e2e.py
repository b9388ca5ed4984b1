"""End to end: the real ``dmdl run`` on the scripts of scripts/, checked against what each
choreography must do (issue 4's acceptance), on the simulated plant."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ROOT, SCRIPTS, dmdl, read_csv, run_json


def wrap(a):
    return (np.asarray(a, dtype=float) + np.pi) % (2 * np.pi) - np.pi


def col(rows, name):
    return np.array([float(r[name]) for r in rows])


def check_bound(summary, rows, bound):
    assert summary["u_max"] == bound
    assert summary["max_abs_u"] <= bound + 1e-12
    assert np.max(np.abs(col(rows, "u"))) <= bound + 1e-9


@pytest.mark.parametrize("script,bound", [("swingup.chor", 20.0), ("cart_swingup.chor", 1.0)])
def test_swingup_hands_off_into_the_region_and_balances(tmp_path, script, bound):
    s, rows, proc = run_json(script, tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert s["status"] == "completed" and s["fault"] is None
    # the move ends by entering the hold's region of attraction (Thm 4.1.2's L), as a transition
    hand = [t for t in s["transitions"] if t["to"] == "balance"]
    assert len(hand) == 1 and hand[0]["guard"] == "until in roa(balance)"
    assert hand[0]["from"].startswith("pump.")
    assert "t_located" in hand[0] and hand[0]["t"] - 1 / 50 - 1e-9 <= hand[0]["t_located"] <= hand[0]["t"]
    pump = next(a for a in s["atoms"] if a["name"] == "pump")
    assert pump["ended_by"] == "until in roa(balance)"
    # the hold keeps |theta2| < 0.05 rad (modulo 2 pi: up) over its last 5 s
    t, th2 = col(rows, "t"), col(rows, "theta2")
    last = t >= s["duration_s"] - 5.0
    assert np.all(np.array([r["atom"] for r in rows])[last] == "balance")
    assert np.max(np.abs(wrap(th2[last]))) < 0.05
    check_bound(s, rows, bound)
    # the summary reports the time to hand-off
    plain = dmdl("run", str(SCRIPTS / script))
    assert plain.returncode == 0 and "hand-off pump." in plain.stdout


def test_compiled_and_pure_python_paths_give_the_same_run(tmp_path, monkeypatch):
    # the compiled integrator is an optimisation: DMDL_NATIVE=0 (what an install without a C
    # compiler runs) must give the same automaton run
    try:
        import dmdl.plants._native  # noqa: F401
    except ImportError:
        pytest.skip("the C extension is not built")
    monkeypatch.setenv("DMDL_NATIVE", "1")
    fast, _, p1 = run_json("swingup.chor", tmp_path)
    monkeypatch.setenv("DMDL_NATIVE", "0")
    slow, _, p2 = run_json("swingup.chor", tmp_path)
    assert p1.returncode == p2.returncode == 0, p1.stderr + p2.stderr
    assert (fast["integrator"], slow["integrator"]) == ("native", "python")
    strip = lambda tr: [(r["from"], r["to"], r["guard"], r["t"]) for r in tr]  # noqa: E731
    assert strip(fast["transitions"]) == strip(slow["transitions"])
    for a, b in zip(fast["transitions"], slow["transitions"]):
        assert abs(a.get("t_located", 0.0) - b.get("t_located", 0.0)) < 1e-9
    for name, v in fast["final_state"].items():
        assert abs(v - slow["final_state"][name]) < 1e-6, name


@pytest.mark.parametrize("script", ["turns.chor", "turns_bean.chor"])
def test_three_turns_end_at_rest_six_pi_away(tmp_path, script):
    s, rows, proc = run_json(script, tmp_path)
    assert proc.returncode == 0, proc.stderr
    x0 = float(rows[0]["x"])
    assert abs(s["final_state"]["x"] - (x0 + 6 * math.pi)) < 0.01  # Thm 2.3.1, three periods
    assert abs(s["final_state"]["x_dot"]) < 0.01
    spin = next(a for a in s["atoms"] if a["name"] == "spin")
    assert spin["ended_by"].endswith("complete")
    check_bound(s, rows, 100.0)


@pytest.mark.parametrize("name,point", [("dd", (math.pi, math.pi)), ("du", (math.pi, 0.0)),
                                        ("ud", (0.0, math.pi)), ("uu", (0.0, 0.0))])
def test_double_pendulum_holds_each_equilibrium(tmp_path, name, point):
    s, rows, proc = run_json(f"double_{name}.chor", tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert s["status"] == "completed"
    # the start: 0.05 rad off (up-up: 0.03, since 0.05 is outside its hold's region L)
    assert abs(float(rows[0]["theta2"]) - point[0]) == pytest.approx(0.03 if name == "uu" else 0.05)
    assert abs(wrap(s["final_state"]["theta2"] - point[0])) < 0.02
    assert abs(wrap(s["final_state"]["theta3"] - point[1])) < 0.02
    check_bound(s, rows, 50.0)


def test_circling_orbit_of_the_top_link(tmp_path):
    s, rows, proc = run_json("circling.chor", tmp_path)
    assert proc.returncode == 0, proc.stderr
    atoms = np.array([r["atom"] for r in rows])
    orbit = atoms == "go_round"
    assert orbit.any()
    th3 = np.unwrap(col(rows, "theta3")[orbit])
    assert abs(th3[-1] - th3[0]) / (2 * math.pi) >= 5  # at least 5 revolutions of the top link
    after = np.flatnonzero(atoms != "hold_ud")[0]
    assert np.max(np.abs(wrap(col(rows, "theta2")[after:]))) < 0.6  # first link within 0.6 rad of up
    check_bound(s, rows, 50.0)


def test_torus_string_displacements(tmp_path):
    s, rows, proc = run_json("torus.chor", tmp_path)
    assert proc.returncode == 0, proc.stderr
    t, th1, th2 = col(rows, "t"), col(rows, "theta1"), col(rows, "theta2")
    # l(alpha, beta, T): east (1, 0), north (0, 0.5), diag (1, 1), 2 x (east 0.5 s, north)
    at = lambda when: (np.interp(when, t, th1), np.interp(when, t, th2))  # noqa: E731
    assert at(1.0) == pytest.approx((1.0, 0.0), abs=1e-9)
    assert at(2.0) == pytest.approx((1.0, 0.5), abs=1e-9)
    assert at(4.0) == pytest.approx((2.0, 1.5), abs=1e-9)
    assert at(7.0) == pytest.approx((3.0, 2.5), abs=1e-9)
    # the feedback atom pulls y to d = (3, 2): theta2 decays as exp(-2 t) (saturated at first)
    assert s["final_state"]["theta1"] == pytest.approx(3.0, abs=1e-6)
    assert s["final_state"]["theta2"] == pytest.approx(2.0, abs=1e-3)


def test_mdle_interrupts_end_atoms_early(tmp_path):
    s, rows, proc = run_json("mdle.chor", tmp_path)
    assert proc.returncode == 0, proc.stderr
    ended = {a["name"]: a for a in s["atoms"]}
    # east would run 10 s; theta1 = t reaches 2 at t = 2 (located between samples)
    assert ended["east"]["ended_by"] == "until theta1 >= 2"
    tr = s["transitions"]
    assert tr[0]["t_located"] == pytest.approx(2.0, abs=1e-9)
    # north: theta2 = t - 2 crosses pi/2 upward at t = 2 + pi/2
    assert ended["north"]["ended_by"] == "until theta2 crosses pi/2 upward"
    assert tr[1]["t_located"] == pytest.approx(2 + math.pi / 2, abs=1e-9)
    assert ended["back"]["ended_by"] == "after 1 s"  # its interrupt never fires
    assert ended["both"]["ended_by"].startswith("until theta1 <= 0.5 and")
    # with --continuous the next atom starts at the located time
    c, _, _ = run_json("mdle.chor", tmp_path, "--continuous")
    north = next(a for a in c["atoms"] if a["name"] == "north")
    assert north["end_s"] == pytest.approx(2 + math.pi / 2, abs=1e-6)
    assert c["final_state"]["theta2"] == pytest.approx(math.pi / 2, abs=1e-6)


def test_sigkill_leaves_a_log_with_every_sample_before_the_kill(tmp_path):
    log = tmp_path / "killed.csv"
    proc = subprocess.Popen([sys.executable, "-m", "dmdl", "run", str(SCRIPTS / "swingup.chor"), "--realtime",
                             "--log", str(log)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (not log.exists() or log.stat().st_size < 2000):
            time.sleep(0.05)
        time.sleep(0.5)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    rows = read_csv(log)
    assert len(rows) > 20
    t = col(rows, "t")
    # every sample from 0 up to the kill, none missing: the rate is 60 Hz
    assert t[0] == 0.0
    assert np.allclose(np.diff(t), 1 / 60, atol=1e-5)
    assert rows[0].keys() >= {"t", "j", "mode", "atom", "u", "theta1", "theta1_dot", "theta2", "theta2_dot"}


def test_sigint_aborts_with_130(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "dmdl", "run", str(SCRIPTS / "swingup.chor"), "--realtime",
                             "--json"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    import json

    s = json.loads(out)
    assert s["status"] == "aborted"
    assert s["atoms"][-1]["ended_by"] == "interrupted"


def test_exit_codes_and_usage(tmp_path):
    bad = tmp_path / "bad.chor"
    bad.write_text((SCRIPTS / "swingup.chor").read_text().replace("hold up with", "hold upp with"))
    p = dmdl("run", str(bad))
    assert p.returncode == 1 and "did you mean 'up'" in p.stderr and "nothing was run" in p.stderr
    assert dmdl("run", str(tmp_path / "missing.chor")).returncode == 2
    assert dmdl("run", str(SCRIPTS / "torus.chor"), "--until", "-1").returncode == 2
    p = dmdl("run", str(SCRIPTS / "torus.chor"), "--log", str(tmp_path / "log.txt"))
    assert p.returncode == 2 and ".csv or .jsonl" in p.stderr
    assert "Traceback" not in p.stderr


def test_until_truncates_and_jsonl_log_has_transitions(tmp_path):
    log = tmp_path / "run.jsonl"
    p = dmdl("run", str(SCRIPTS / "torus.chor"), "--until", "3", "--json", "--log", str(log))
    assert p.returncode == 4  # --until stops the string in its third atom: cut, not completed
    import json

    s = json.loads(p.stdout)
    assert s["status"] == "cut" and s["cut"]["atom"] == "diag"
    assert s["duration_s"] == pytest.approx(3.0)
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    samples = [r for r in recs if r["type"] == "sample"]
    trans = [r for r in recs if r["type"] == "transition"]
    assert len(samples) == 300 and [r["to"] for r in trans] == ["north", "diag"]
    assert {"t", "j", "mode", "atom", "u1", "u2", "theta1", "theta2"} <= samples[0].keys()


def test_plot_is_written(tmp_path):
    pytest.importorskip("matplotlib")
    png = tmp_path / "run.png"
    p = dmdl("run", str(SCRIPTS / "swingup.chor"), "--plot", str(png))
    assert p.returncode == 0, p.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


def test_leaving_the_hold_region_is_a_fault_with_exit_3(tmp_path):
    # measurement noise far beyond anything the hold is designed for knocks the measured state
    # out of the balance hold's region L: leaving L is a fault (the script says nothing else)
    text = (SCRIPTS / "swingup.chor").read_text()
    text = text.replace("run settle, pump, balance for 20 s", "run balance for 5 s")
    text = text.replace("start at {theta2: pi - 0.05}          # hanging, a small offset from rest", "start at up")
    f = tmp_path / "fault.chor"
    f.write_text(text)
    log = tmp_path / "fault.csv"
    p = dmdl("run", str(f), "--json", "--log", str(log), "--noise", "0.5", "--seed", "3")
    import json

    s = json.loads(p.stdout)
    assert p.returncode == 3, p.stderr
    assert s["status"] == "faulted" and s["fault"]["kind"] == "left-region"
    assert "region of attraction" in s["fault"]["message"] and s["fault"]["mode"] == "balance"
    assert set(s["fault"]["state"]) == {"theta1", "theta1_dot", "theta2", "theta2_dot"}
    rows = read_csv(log)
    # the log is complete up to the fault: every sample before it, one per period
    t = col(rows, "t")
    assert np.allclose(np.diff(t), 1 / 60, atol=1e-5)
    assert t[-1] == pytest.approx(s["fault"]["t"] - 1 / 60, abs=1e-6)


def test_zeno_string_is_a_fault_not_a_hang(tmp_path):
    f = tmp_path / "zeno.chor"
    f.write_text("""plant torus
  start at origin
atom a = hold origin with lqr() until t >= 0
atom b = hold origin with lqr() until t >= 0
run repeat 50 (a, b)
""")
    # the checker's nominal simulation sees the Zeno string and refuses it before anything moves
    p = dmdl("run", str(f))
    assert p.returncode == 1 and "fails-nominal" in p.stderr and "(zeno)" in p.stderr, p.stderr
    # the executor's own fault, on the plan the checker would otherwise have built
    from dmdl.automaton.executor import run_plan
    from dmdl.checker import check_script
    from dmdl.parser import parse

    r = check_script(parse(f.read_text(), str(f)), simulate=False)
    assert r.ok and r.plan is not None, r.render()
    res = run_plan(r.plan)
    s = res.to_dict()
    assert s["status"] == "faulted" and s["fault"]["kind"] == "zeno"
    assert "without time passing" in s["fault"]["message"] and s["fault"]["guard"] == "until t >= 0"
    assert s["fault"]["mode"] in ("a", "b") and s["duration_s"] == 0.0
