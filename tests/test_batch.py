"""The batch engine agrees with single runs (issue 12, item 1).

On 300 random samples of every script in scripts/ (each sample with its own perturbed start and,
by script, perturbed parameters, sensor noise, 12-bit resolvers and a sample of input delay), the
batch engine gives, trajectory by trajectory, what `dmdl run --sample K` gives: the same status
and fault kind, the same transitions (from, to, guard) at the same samples, and final states
within 1e-6.  The reference is the single-run path itself (Executor on SimBackend, as
cli/run.py builds it), not a copy of the batch code.

Why 1e-6 and not bit for bit: a batch evaluates the control laws as numpy array expressions
(a matrix product in place of the single run's dot product), so inputs differ in the last bits;
the closed loops are stable where they run, so that difference stays near rounding (the largest
seen is printed on failure).
"""

from __future__ import annotations

import copy
import json
import multiprocessing as mp
import os
from collections import Counter
from typing import Any

import numpy as np
import pytest
from conftest import SCRIPTS, dmdl

from dmdl.automaton.batch import BatchExecutor, Sensor
from dmdl.automaton.ensemble import Perturbations, parse_param, parse_perturb, sample_setup, sample_setups
from dmdl.automaton.executor import Executor
from dmdl.checker import check_file
from dmdl.plants.batch import row_constants
from dmdl.plants.sim import SimBackend

N = 300
SEED = 12
ALL = sorted(p.name for p in SCRIPTS.glob("*.chor"))


def conditions(name: str, plan: Any) -> Perturbations:
    """Perturbations that give each script a mix of outcomes: every coordinate of the start,
    plus, by plant, a parameter, sensor noise, resolvers and input delay.

    The widths keep the loops out of chaos: a double pendulum that flails for seconds before a
    fault amplifies a difference of one rounding error by e^(5 s / 0.1 s), and no two
    evaluations of the same law (a matrix product in numpy, a dot product in the single run)
    can then agree to 1e-6; a hold that catches, or a fault found before the flailing, can.
    """
    plant = plan.plant
    double = plant.n_states == 6
    starts = []
    for s in plant.state_names:
        w = ("0.01" if double else "0.3") if s.endswith("_dot") else ("0.005" if double else "0.12")
        starts.append(parse_perturb(f"{s}={w}", plant))
    params = tuple(parse_param(f"{p}=5%", plant) for p in list(plant.params)[:1] if plant.params[p] != 0)
    # 12-bit resolvers on the rig's script only: a quantizer turns a difference of one rounding
    # error into one of a whole step whenever a reading lands on a step's edge, and a hold that
    # rests on an edge (the double pendulums at rest, noise-free) does that often
    rig = name == "rig_swingup.chor"
    return Perturbations(tuple(starts), params, noise=0.002 if name[0] in "cdst" else 0.0,
                         delay=1 if rig else 0, quantize=12 if rig else None)


def single(args: tuple[str, int]) -> dict[str, Any]:
    """Sample k of a script as `dmdl run --sample k` runs it (cli/run.py, cli/verify.py)."""
    name, k = args
    plan, pert = _setup(name)
    x0, plant, noise = sample_setup(plan, pert, SEED, k)
    p = copy.copy(plan)
    p.x0, p.atoms = x0, list(plan.atoms)
    backend = SimBackend(plant, plan.rate_hz, u_max=plan.u_max, noise=pert.noise, seed=noise,
                         quantize_bits=pert.quantize, delay_samples=pert.delay)
    r = Executor(p, backend).run()
    return {"status": r.status, "fault": (r.fault or {}).get("kind"), "state": list(r.final_state.values()),
            "transitions": [(d["t"], d["from"], d["to"], d["guard"]) for d in r.transitions]}


_CACHE: dict[str, Any] = {}


def _setup(name: str) -> tuple[Any, Perturbations]:
    if name not in _CACHE:
        plan0 = check_file(SCRIPTS / name).plan
        pert = conditions(name, plan0)
        plan = check_file(SCRIPTS / name, delay_samples=pert.delay).plan
        _CACHE[name] = (plan, pert)
    return _CACHE[name]


def batch(name: str) -> Any:
    plan, pert = _setup(name)
    setups = sample_setups(plan, pert, SEED, range(N))  # a chunk's seeding, as dmdl verify's
    return BatchExecutor(plan, N, x0=np.array([s[0] for s in setups]),
                         constants=row_constants([s[1] for s in setups]) if pert.params else None,
                         sensor=Sensor(pert.noise, pert.quantize),
                         noise_rngs=[s[2] for s in setups] if pert.noise else None, delay=pert.delay).run()


SEEN: Counter[str] = Counter()


@pytest.mark.slow
@pytest.mark.parametrize("name", ALL)
def test_batch_agrees_with_single_runs(name):
    _setup(name)  # checked here, so that the forked workers inherit the plan
    B = batch(name)
    ctx = mp.get_context("fork")
    with ctx.Pool(min(2, os.cpu_count() or 1)) as pool:
        ref = pool.map(single, [(name, k) for k in range(N)], chunksize=10)
    worst, bad = 0.0, []
    for k, r in enumerate(ref):
        got = {"status": B.status[k], "fault": (B.fault[k] or {}).get("kind"),
               "transitions": [(d["t"], d["from"], d["to"], d["guard"]) for d in B.transitions[k]]}
        err = float(np.max(np.abs(np.array(r["state"]) - B.final_state[k])))
        worst = max(worst, err)
        if (got["status"], got["fault"], got["transitions"]) != (r["status"], r["fault"], r["transitions"]) \
                or not err <= 1e-6:
            bad.append((k, r["status"], got["status"], r["fault"], got["fault"], err))
        SEEN[r["status"] + "/" + str(r["fault"])] += 1
    assert not bad, f"{len(bad)} of {N} samples differ (sample, single, batch, faults, |dx|): {bad[:5]}"
    assert worst <= 1e-6


def test_the_agreement_covers_faults_and_successes():
    # the samples above are chosen to fail as well as succeed (run after them: same module)
    if not SEEN:
        pytest.skip("the agreement tests did not run")
    assert any(k.startswith("completed") for k in SEEN)
    assert sum(v for k, v in SEEN.items() if k.startswith("faulted")) >= 50, SEEN


def test_a_controller_without_a_batch_form_runs_per_trajectory_visibly():
    plan = check_file(SCRIPTS / "circling.chor").plan
    res = BatchExecutor(plan, 3).run()
    ref = Executor(copy.copy(plan), SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max)).run()
    assert res.status == [ref.status] * 3
    assert "lift" in res.fallbacks and "no batch form" in res.fallbacks["lift"]
    assert "evaluated per trajectory" in res.fallbacks["lift"]  # its comparison guard


def test_verify_failures_replay_with_dmdl_run_sample(tmp_path):
    flags = ["--perturb", "theta2=60deg", "--perturb", "theta2_dot=2", "--param", "m2l2=20%", "--noise", "0.003",
             "--quantize", "10", "--seed", "5"]
    proc = dmdl("verify", str(SCRIPTS / "swingup.chor"), "--samples", "40", "--json", "--workers", "1", *flags)
    assert proc.returncode == 0, proc.stderr
    v = json.loads(proc.stdout)
    assert v["samples"] == 40 and 0 < v["successes"] < 40, v["outcomes"]
    fail = v["failures"][0]
    ok = next(k for k in range(40) if k not in {f["sample"] for f in v["failures"]})
    for k, want in ((fail["sample"], fail["status"]), (ok, "completed")):
        r = dmdl("run", str(SCRIPTS / "swingup.chor"), "--json", "--sample", str(k), *flags)
        d = json.loads(r.stdout)
        assert d["status"] == want, (k, d["status"], d["fault"])
        if want != "completed":
            assert (d["fault"] or {}).get("kind") == fail["fault"]
            assert d["duration_s"] == pytest.approx(fail["t"], abs=1e-9)


def test_a_batch_hold_starts_as_the_scalar_law_chooses():
    # _BatchHold._reset chooses v, the point's copy on the entry state's turn and "caught" for
    # the copies that start inside the certified region as array expressions; the scalar law
    # (HoldController._reset) is the reference, copy by copy, inside and outside the region and
    # on other turns of the angle
    from dmdl.control.certify import CertifiedRegion

    plan = check_file(SCRIPTS / "swingup.chor").plan
    a = next(a for a in plan.atoms if a.kind == "hold" and isinstance(a.make_controller().region, CertifiedRegion))
    law = a.make_controller()
    r = law.region
    rng = np.random.default_rng(3)
    c = np.asarray(r.center, dtype=float)
    X = c + rng.normal(scale=0.02, size=(40, c.size))
    X[10:20] = c + rng.normal(scale=2.0, size=(10, c.size))  # outside: the linear region's law
    for i in law._angle_index:
        X[20:30, i] += 2 * np.pi * rng.integers(-3, 4, size=10)  # other turns of the angle
    ctrl = law.batch(len(X))
    assert ctrl is not None
    ctrl.reset(np.arange(len(X)), 0.0, X)
    caught = 0
    for k, x in enumerate(X):
        law.reset(0.0, x)
        caught += law._caught
        assert ctrl.caught[k] == law._caught, k
        np.testing.assert_allclose(ctrl.bias[k], law._bias, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(ctrl.center[k], law._center)
    assert 0 < caught < len(X)  # both paths ran


@pytest.mark.parametrize("name", ["swingup.chor", "double_uu.chor", "cart_swingup.chor"])
def test_a_batch_region_guard_is_the_scalar_guard_margin(name):
    # region_margin's array form of guard_margin (the hot guard of every hold in a batch), for a
    # certified region and its linear region L, against the scalar guard row by row: equal to
    # rounding (the row sums are the same additions; the scalar's dot products may order theirs
    # otherwise), on states near the point, far from it and on other turns of the angles
    from dmdl.automaton.vguards import region_margin
    from dmdl.control.certify import CertifiedRegion

    plan = check_file(SCRIPTS / name).plan
    rng = np.random.default_rng(5)
    tried = 0
    for a in plan.atoms:
        region = a.make_controller().region if a.kind == "hold" else None
        if not isinstance(region, CertifiedRegion) or region.empty:
            continue
        for reg in (region, region.linear):
            c = np.asarray(reg.center, dtype=float)
            X = c + rng.normal(size=(600, c.size)) * rng.choice([1e-3, 0.1, 3.0], size=(600, 1))
            X[::7, np.flatnonzero(reg.angles)] += 2 * np.pi * rng.integers(-2, 3, size=(len(X[::7]), 1))
            want = np.array([reg.guard_margin(np.ascontiguousarray(x)) for x in X])
            got = region_margin(reg)(X)
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * max(1.0, float(np.max(np.abs(want)))))
            assert (want >= 0).any() and (want < 0).any()  # inside and outside both tested
            tried += 1
    assert tried >= 2


@pytest.mark.parametrize("status", ["diverged", "too-stiff"])
def test_a_plant_fault_in_a_batch_says_what_the_single_run_says(status):
    # the batch engine's plant-fault records use the single run's text (sim.sample_fault)
    plan = check_file(SCRIPTS / "swingup.chor").plan
    x0 = np.array([plan.x0, plan.x0])
    kw: dict[str, Any] = {"divergence": 3.0} if status == "diverged" else {}
    batch = BatchExecutor(plan, 2, x0=x0, **kw)
    if status == "too-stiff":
        batch.integrator.max_steps = batch.integrator._c.max_steps = 0  # every sample over budget
    res = batch.run()
    backend = SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max)
    if status == "diverged":
        backend.divergence = 3.0
    else:
        backend.integrator.max_steps = 0  # type: ignore[union-attr]
    ref = Executor(copy.copy(plan), backend).run()
    assert ref.fault is not None and ref.fault["kind"] == "plant"
    for f in res.fault:
        assert f is not None and f["kind"] == "plant"
        assert f["message"] == ref.fault["message"], (f["message"], ref.fault["message"])


@pytest.mark.parametrize("seed", [0, 1, 9, 2**32 + 5, 2**70 + 3, 2**128 + 7])
def test_a_chunks_seeding_is_numpys_seed_sequence(seed, monkeypatch):
    # sample_setups seeds a chunk's draw streams at once (ensemble._pcg64_states restates
    # numpy's SeedSequence and PCG64 seeding on arrays): every sample's generator must be
    # Generator(PCG64(SeedSequence(seed, spawn_key=(k, 0)))), state and draws, on the arrays'
    # path (a chunk) and on numpy's (a few samples, or samples from 2**32 on)
    from dmdl.automaton import ensemble

    calls = []
    states = ensemble._pcg64_states
    monkeypatch.setattr(ensemble, "_pcg64_states", lambda *a: calls.append(len(a[1])) or states(*a))
    chunk = [*range(ensemble._FEW + 10), 2**31, 2**32 - 1]
    for ks, arrays in ((chunk, True), ([2**32, 2**40 + 1, *range(80)], False), ([0, 7, 2**31], False)):
        calls.clear()
        for k, g in zip(ks, ensemble._draw_streams(seed, ks)):
            ref = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(k, 0))))
            assert g.bit_generator.state == ref.bit_generator.state, k
            assert g.uniform(-0.1, 0.1, 3).tobytes() == ref.uniform(-0.1, 0.1, 3).tobytes()
        assert calls == ([len(ks)] if arrays else [])
    plan, pert = _setup("swingup.chor")
    for k, (x0, _, noise) in zip(chunk, sample_setups(plan, pert, seed, chunk)):
        ref = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(k, 0))))
        want = np.array(plan.x0, dtype=float)
        for _, i, w in pert.starts:
            want[i] += ref.uniform(-w, w)
        assert x0.tobytes() == want.tobytes()
        assert x0.tobytes() == sample_setup(plan, pert, seed, k)[0].tobytes()  # one alone: numpy's path
