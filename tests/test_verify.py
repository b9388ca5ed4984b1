"""``dmdl verify`` and ``dmdl sweep`` (issue 12, items 2-6), through the real CLI.

The batch engine's agreement with single runs is tests/test_batch.py; here: the verdict's
numbers against independent references, its schema, that it does not depend on how the samples
are split (workers, chunks, a dask cluster of two workers), Ctrl-C, the sweep, the pictures, and
every bad input of item 6.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
from conftest import ROOT, SCRIPTS, dmdl

SWINGUP = str(SCRIPTS / "swingup.chor")
FLAGS = ["--perturb", "theta2=60deg", "--perturb", "theta2_dot=2", "--param", "m2l2=20%", "--noise", "0.003"]


def verify(*args: str, timeout: float = 600) -> dict:
    proc = dmdl("verify", *args, "--json", timeout=timeout)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_the_verdict_has_its_schema_and_its_numbers_add_up():
    v = verify(SWINGUP, "--samples", "60", "--seed", "4", "--workers", "1", *FLAGS)
    for key in ("samples", "successes", "probability", "interval", "confidence", "outcomes", "failures", "seed",
                "wall_s", "trajectories_per_s", "handoff", "perturbations", "partial"):
        assert key in v, key
    assert v["samples"] == 60 and v["seed"] == 4 and v["confidence"] == 0.95 and not v["partial"]
    assert sum(v["outcomes"].values()) == 60
    assert v["outcomes"].get("completed", 0) == v["successes"]
    assert len(v["failures"]) == 60 - v["successes"]
    assert v["probability"] == pytest.approx(v["successes"] / 60)
    for f in v["failures"]:
        assert set(f) == {"sample", "status", "fault", "atom", "t"}
    # the interval is the exact (Clopper-Pearson) one: scipy's binomtest computes it independently
    from scipy.stats import binomtest

    ci = binomtest(v["successes"], 60).proportion_ci(confidence_level=0.95, method="exact")
    assert v["interval"] == pytest.approx([ci.low, ci.high], rel=1e-9, abs=1e-12)
    h = v["handoff"]
    assert h["n"] > 0 and h["p5"] <= h["median"] <= h["p95"]


def test_zero_failures_in_n_bound_the_failure_probability_below_about_3_over_n():
    from dmdl.automaton.ensemble import clopper_pearson

    for n in (30, 300, 3000):
        lo, hi = clopper_pearson(n, n)
        assert hi == 1.0
        # the one-sided 97.5 % bound on failures: 1 - 0.025^(1/n) ~ 3.69/n (docs/verify.md)
        assert 1 - lo == pytest.approx(1 - 0.025 ** (1 / n), rel=1e-9)
        assert 3 / n < 1 - lo < 3.7 / n


def test_the_verdict_does_not_depend_on_workers_or_chunks():
    a = verify(SWINGUP, "--samples", "50", "--seed", "9", "--workers", "1", *FLAGS)
    b = verify(SWINGUP, "--samples", "50", "--seed", "9", "--workers", "2", "--chunk", "7", *FLAGS)
    for key in ("successes", "outcomes", "failures", "interval", "handoff"):
        assert a[key] == b[key], key
    c = verify(SWINGUP, "--samples", "50", "--seed", "10", "--workers", "1", *FLAGS)
    assert [f["sample"] for f in c["failures"]] != [f["sample"] for f in a["failures"]]


def test_the_delay_the_resolver_and_the_bound_are_applied_and_reported():
    v = verify(SWINGUP, "--samples", "20", "--workers", "1", "--perturb", "theta2=5deg", "--delay", "1",
               "--quantize", "12", "--u-max", "18")
    assert v["perturbations"] == {"perturb": {"theta2": pytest.approx(0.0872664626)}, "param": {}, "noise": 0.0,
                                  "delay": 1, "quantize": 12, "u_max": 18.0}
    # the replay of a sample under the same conditions is the batch's (its status and end time)
    d = json.loads(dmdl("run", SWINGUP, "--json", "--sample", "3", "--perturb", "theta2=5deg", "--delay", "1",
                        "--quantize", "12", "--u-max", "18").stdout)
    assert d["max_abs_u"] <= 20.0  # the script's bound: the executor saturates to it
    failed = {f["sample"]: f for f in v["failures"]}
    assert (d["status"] == "completed") == (3 not in failed)
    # each condition is applied, in the batch and in the replay: without it the runs differ
    plain = verify(SWINGUP, "--samples", "20", "--workers", "1", "--perturb", "theta2=5deg")
    assert plain["handoff"] != v["handoff"]

    def replay(*flags: str) -> dict:
        return json.loads(dmdl("run", SWINGUP, "--json", "--sample", "3", "--perturb", "theta2=5deg",
                               *flags).stdout)["final_state"]

    alone = replay()
    for flags in (("--delay", "1"), ("--quantize", "12"), ("--u-max", "18")):
        assert replay(*flags) != alone, flags


def test_a_second_plot_to_the_same_file_replaces_the_first(tmp_path):
    # the basin plot carries dmdl's mark (plot.save_figure), so the next --plot may replace it
    out = tmp_path / "basin.png"
    for _ in range(2):
        proc = dmdl("verify", SWINGUP, "--samples", "8", "--workers", "1", "--perturb", "theta2=5deg",
                    "--plot", str(out))
        assert proc.returncode == 0, proc.stderr
    out.write_bytes(b"not a plot")
    proc = dmdl("verify", SWINGUP, "--samples", "8", "--workers", "1", "--perturb", "theta2=5deg",
                "--plot", str(out))
    assert proc.returncode == 2 and "not a plot dmdl wrote" in proc.stderr


@pytest.mark.parametrize("args, says", [
    (["--perturb", "thta2=5deg"], "did you mean 'theta2'"),
    (["--param", "m2l=5%"], "did you mean 'm2l2'"),
    (["--perturb", "theta2=5s"], "theta2 is an angle"),
    (["--perturb", "theta2_dot=5deg"], "theta2_dot is a rate"),
    (["--perturb", "theta2"], "expected NAME=WIDTH"),
    (["--param", "m2l2=5deg"], "expected a width such as 5%"),
    (["--param", "I2=200%"], "the plant is not valid"),
    (["--quantize", "0"], "--quantize"),
    (["--u-max", "-1"], "--u-max"),
])
def test_bad_perturbations_are_usage_errors_before_any_work(args, says):
    proc = dmdl("verify", SWINGUP, "--samples", "10", *args)
    assert proc.returncode == 2, proc.stderr
    assert says in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("n", ["0", "-5"])
def test_no_samples_is_a_usage_error(n):
    proc = dmdl("verify", SWINGUP, "--samples", n)
    assert proc.returncode == 2 and "--samples" in proc.stderr


def test_a_rejected_script_exits_1_with_the_checkers_errors():
    bad = next(p for p in sorted((SCRIPTS / "invalid").glob("*.chor")))
    proc = dmdl("verify", str(bad), "--samples", "5")
    assert proc.returncode == 1
    assert "error[" in proc.stderr and "nothing was run" in proc.stderr


def test_an_unreachable_scheduler_is_an_error_within_seconds():
    t0 = time.monotonic()
    proc = dmdl("verify", SWINGUP, "--samples", "5", "--dask", "tcp://127.0.0.1:9")
    assert proc.returncode == 2
    assert "cannot reach the scheduler" in proc.stderr
    assert time.monotonic() - t0 < 60  # 5 s of connect timeout, plus the check of the script


def test_require_gates_on_the_lower_bound():
    ok = dmdl("verify", SWINGUP, "--samples", "10", "--workers", "1", "--require", "0.5")
    assert ok.returncode == 0, ok.stderr
    low = dmdl("verify", SWINGUP, "--samples", "10", "--workers", "1", "--require", "0.999")
    assert low.returncode == 3 and "below --require" in low.stderr


def test_ctrl_c_returns_the_verdict_so_far_labelled_partial(tmp_path):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "dmdl", "verify", SWINGUP, "--samples", "200000", "--chunk", "200", "--json",
           "--workers", "2", "--perturb", "theta2=5deg"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(15)  # the script is checked and some chunks finish
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    v = json.loads(out)
    assert v["partial"] is True and v["requested"] == 200000
    assert 0 < v["samples"] < 200000 and v["samples"] % 200 == 0  # 15 s: chunks of 200 have finished


def test_a_plot_of_the_basin_is_written(tmp_path):
    out = tmp_path / "basin.png"
    proc = dmdl("verify", SWINGUP, "--samples", "40", "--workers", "1", "--perturb", "theta2=30deg",
                "--perturb", "theta2_dot=1", "--plot", str(out))
    assert proc.returncode == 0, proc.stderr
    assert out.stat().st_size > 10_000 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sweep_gives_a_verdict_per_cell_and_reports_rejected_cells(tmp_path):
    png = tmp_path / "sweep.png"
    proc = dmdl("sweep", SWINGUP, "--grid", "u_max=0.5,20", "--grid", "rate=60", "--samples", "12",
                "--workers", "1", "--perturb", "theta2=5deg", "--json", "--plot", str(png))
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    cells = {c["values"]["u_max"]: c for c in d["cells"]}
    assert set(cells) == {0.5, 20.0}
    assert cells[20.0]["status"] == "verified" and cells[20.0]["verdict"]["samples"] == 12
    # a bound of 0.5 rad/s^2 cannot swing the pendulum up: the checker or the runs say so
    low = cells[0.5]
    assert low["status"] == "rejected" or low["verdict"]["successes"] < 12
    assert png.stat().st_size > 5_000
    text = dmdl("sweep", SWINGUP, "--grid", "m2l2=0.1,0.109", "--samples", "8", "--workers", "1").stdout
    assert "m2l2" in text and "8/8" in text


def test_sweep_rejects_unknown_axes():
    proc = dmdl("sweep", SWINGUP, "--grid", "m2l=1,2", "--samples", "4")
    assert proc.returncode == 2 and "did you mean 'm2l2'" in proc.stderr


@pytest.mark.slow
def test_a_dask_cluster_of_two_workers_gives_the_local_verdict(tmp_path):
    pytest.importorskip("distributed")
    dask = shutil.which("dask", path=os.path.dirname(sys.executable)) or shutil.which("dask")
    if dask is None:
        pytest.skip("the dask command is not installed")
    sched_file = tmp_path / "scheduler.json"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sched_file)], cwd=tmp_path, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        for _ in range(600):
            if sched_file.exists() and sched_file.stat().st_size:
                break
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        for _ in range(2):
            procs.append(subprocess.Popen([dask, "worker", address, "--nthreads", "1", "--nworkers", "1",
                                           "--no-dashboard", "--host", "127.0.0.1"], cwd=tmp_path, env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=120)
        remote = verify(SWINGUP, "--samples", "30", "--seed", "3", "--chunk", "8", "--dask", address, *FLAGS)
        local = verify(SWINGUP, "--samples", "30", "--seed", "3", "--workers", "1", *FLAGS)
        assert remote["engine"] == "dask"
        for key in ("successes", "outcomes", "failures", "interval", "handoff"):
            assert remote[key] == local[key], key
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def test_roa_samples_draw_the_empirical_basin_and_every_certified_start_is_caught(tmp_path):

    from dmdl.automaton.plot import empirical_basin
    from dmdl.automaton.vguards import region_margin
    from dmdl.checker import check_file

    plan = check_file(SWINGUP).plan
    hold = next(a for a in plan.atoms if a.name == "balance")
    starts, ok, held = empirical_basin(plan, hold, 2, 3, (-1.0, 1.0), (-6.0, 6.0), 300, 1)
    inside = region_margin(hold.region)(starts) >= 0
    assert inside.sum() > 20 and (~inside).sum() > 20
    # the certificate (dmdl check) says every start in the region converges: the plant agrees
    assert ok[inside].all()
    assert held == 2 * hold.catch_dwell
    out = tmp_path / "basin.png"
    proc = dmdl("roa", SWINGUP, "balance", "--samples", "200", "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    assert out.stat().st_size > 10_000


def test_an_endless_file_is_read_no_further_than_the_parsers_limit():
    # /dev/zero: read as dmdl check reads it (one byte past 1 MiB), then rejected as too large
    proc = dmdl("verify", "/dev/zero", "--samples", "3", timeout=60)
    assert proc.returncode == 1 and "too-large" in proc.stderr, proc.stderr


def test_the_verdict_keeps_every_samples_outcome_for_the_pictures():
    # the JSON's failures stop at 1000; the basin plot colours every sample from `ran`, in the
    # order of the samples run (a partial verdict's chunks need not be 0..n-1)
    from dmdl.automaton.ensemble import Perturbations, SampleOutcome, fold

    samples = [k for k in range(3000) if k % 7 != 3]  # a gap, as a partial run leaves
    outs = [SampleOutcome(k, "completed" if k % 2 else "faulted", None if k % 2 else "left-region", "hold",
                          1.0, None) for k in reversed(samples)]
    v = fold("s.chor", outs, requested=3000, seed=1, wall_s=1.0, pert=Perturbations(()), partial=True,
             fallbacks={}, integrator="native", workers=1, engine="local")
    assert len(v.failures) == 1000 < v.samples - v.successes
    assert [k for k, _ in v.ran] == samples
    assert all(ok == bool(k % 2) for k, ok in v.ran)
    assert "ran" not in v.to_dict() and json.dumps(v.to_dict())
