"""The batch engine of `dmdl verify` against a loop of single runs, side by side, on the same samples.

What a user would otherwise write is a loop of single runs: one `Executor` on one `SimBackend`
per perturbed start, exactly what `dmdl run --sample K` does (the compiled integrator, the same
controllers, the same checks).  Both run the same samples here; the loop runs a subset (it is
slow) and its time per trajectory is compared with the batch's.  The ratios printed: per
trajectory of wall time (the batch on every core, as `dmdl verify` runs by default, against the
loop on one; the loop runs half before the batch and half after), per core (the verification's
CPU time per trajectory against the loop's), and per core again with one chunk (`run_chunk`, a
worker's whole job) and a slice of the loop interleaved in rounds in this process, the figure
least moved by this machine's drifting speed; and the agreement of the samples both ran.

Cases (issue 12's targets on a 2-core machine): 10^5 ten-second trajectories of the rotary
balance hold at 60 Hz (start within +-3 deg of upright), and 10^4 of scripts/swingup.chor
(start within +-5 deg of hanging).

    python bench/bench_batch.py                      # both cases, full size
    python bench/bench_batch.py --scale 0.1          # a tenth of the samples
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402 (after the BLAS thread count)


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dmdl.automaton.ensemble import (  # noqa: E402
    ChunkJob, Perturbations, parse_perturb, remember_plan, run_chunk, sample_setup, verify)
from dmdl.automaton.executor import Executor  # noqa: E402
from dmdl.checker import check_bytes  # noqa: E402
from dmdl.plants.sim import SimBackend  # noqa: E402

HOLD = """\
plant rotary_pendulum
  input |u| <= 20 rad/s^2
  rate 60 Hz
  start at {theta2: 0.02}

point up = {theta2: 0}

atom balance = hold up with lqr(Q = diag(1, 1, 100, 10), R = 1) for 10 s

run balance
"""


def case(name: str, source: str, width: str, n: int, loop_n: int, workers: int) -> None:
    res = check_bytes(source, name)
    assert res.ok and res.plan is not None, res.render()
    plan = res.plan
    remember_plan(source, name, 0, plan)
    pert = Perturbations((parse_perturb(width, plan.plant),))
    statuses: list[str] = []

    def single_runs(ks: range, record: bool = True) -> float:
        # the loop: single runs of samples ks, in this process
        t1 = time.perf_counter()
        for k in ks:
            x0, plant, _ = sample_setup(plan, pert, 1, k)
            p = copy.copy(plan)
            p.x0, p.atoms = x0, list(plan.atoms)
            r = Executor(p, SimBackend(plant, plan.rate_hz, u_max=plan.u_max)).run()
            if record:
                statuses.append(r.status)
        return time.perf_counter() - t1

    # half the loop before the batch and half after: this machine's speed drifts within seconds,
    # and the ratio should not depend on which of the two ran in a faster moment
    half = loop_n // 2
    loop = single_runs(range(half))
    before = os.times()
    t0 = time.perf_counter()
    v = verify(source, name, pert, n, seed=1, workers=workers)
    wall = time.perf_counter() - t0
    # the batch's CPU time: its workers' (children, counted once they are joined) and this process's
    after = os.times()
    cpu = sum(getattr(after, f) - getattr(before, f) for f in ("user", "system", "children_user", "children_system"))
    loop += single_runs(range(half, loop_n))
    failed = {f["sample"] for f in v.failures}
    agree = sum((s == "completed") == (k not in failed) for k, s in enumerate(statuses))
    per_loop = loop / loop_n
    per_batch = wall / n
    print(f"{name}: {n} trajectories, {workers} workers ({v.integrator} integrator)")
    print(f"  batch  {wall:8.2f} s wall  {n / wall:9.0f} trajectories/s   cpu {cpu:7.2f} s ({cpu / n * 1e3:.3f} ms each)")
    print(f"  loop   {loop:8.2f} s for {loop_n}  {loop_n / loop:9.0f} trajectories/s   ({per_loop * 1e3:.3f} ms each)")
    print(f"  ratio per trajectory (wall, batch on {workers} cores vs loop on 1): {per_loop / per_batch:6.1f}x")
    print(f"  ratio per core (cpu per trajectory, the whole verification):     {per_loop / (cpu / n):6.1f}x")
    chunk_t, loop_t, rounds = interleaved(source, name, plan, pert, min(n, 4000), loop_n, single_runs)
    print(f"  ratio per core, in this process, {len(rounds)} rounds of one chunk (run_chunk, as a worker runs it) "
          f"and {loop_n // len(rounds)} single runs interleaved: {loop_t / chunk_t:6.1f}x "
          f"(rounds {min(rounds):.1f}x to {max(rounds):.1f}x)")
    print(f"  verdict {v.successes}/{v.samples}; statuses of the {loop_n} looped samples agree: {agree}/{loop_n}")
    m = min(n, 2000)
    # interleaved, the best of three of each: this machine's speed drifts within seconds
    runs = [(integration_share(plan, pert, m), integration_share(plan, pert, m, lanes=False)) for _ in range(3)]
    share, per_traj, evals = min((r[0] for r in runs), key=lambda r: r[1])
    per_row = min(r[1][1] for r in runs)
    print(f"  one chunk of {m} in this process (best of 3): the integration (the compiled core: the single run's own "
          f"arithmetic, {evals:.2f} evaluations of the vector field per sample) is {share:.0%} of it, "
          f"{per_traj * 1e3:.3f} ms per trajectory ({per_row * 1e3:.3f} ms row by row, "
          f"{per_row / per_traj:.2f}x); while the batch integrates as a single run does, "
          f"its per-core ratio cannot exceed {per_loop / per_traj:.0f}x")


def interleaved(source: str, name: str, plan: Any, pert: Perturbations, m: int, loop_n: int,
                single_runs: Any, count: int = 4) -> tuple[float, float, list[float]]:
    """CPU time per trajectory of a chunk of ``m`` samples (:func:`run_chunk`, a worker's whole
    job: seeding, the batch, the outcomes) and of a single run, measured in ``count`` rounds of
    one chunk then ``loop_n / count`` single runs, so that a drift of this machine's speed
    weighs on both alike; and each round's ratio."""
    chunk_t = loop_t = 0.0
    rounds = []
    per = max(1, loop_n // count)
    for r in range(count):
        job = ChunkJob(source, name, pert, 1, r * m, (r + 1) * m, None)
        c = time.process_time()
        run_chunk(job)
        ct = (time.process_time() - c) / m
        c = time.process_time()
        single_runs(range(r * per, (r + 1) * per), record=False)
        lt = (time.process_time() - c) / per
        chunk_t, loop_t = chunk_t + ct, loop_t + lt
        rounds.append(lt / ct)
    return chunk_t / count, loop_t / count, rounds


def integration_share(plan: object, pert: Perturbations, n: int, *,
                      lanes: bool = True) -> tuple[float, float, float]:
    """One chunk of ``n`` samples in this process: the fraction of its CPU time spent in the batch
    integrator, that time per trajectory, and the evaluations of the vector field per trajectory
    and sample (the compiled core counts them).  ``lanes=False``: the core's row loop in place of
    its DOP853_LANES rows at a time (the same bits)."""
    from dmdl.automaton.batch import BatchExecutor, Sensor

    x0 = np.array([sample_setup(plan, pert, 1, k)[0] for k in range(n)])
    ex = BatchExecutor(plan, n, x0=x0, sensor=Sensor(0.0, None))
    integ = ex.integrator
    core = getattr(integ, "_c", None)
    if core is not None:
        core.lanes = int(lanes)
    inner = integ.sample
    spent = [0.0, 0]

    def timed(*args: object) -> object:
        c = time.process_time()
        try:
            return inner(*args)
        finally:
            spent[0] += time.process_time() - c
            spent[1] += len(args[4])  # rows

    integ.sample = timed  # type: ignore[method-assign]
    c0 = time.process_time()
    ex.run()
    total = time.process_time() - c0
    evals = core.n_evals / spent[1] if core is not None and spent[1] else float("nan")
    return spent[0] / total, spent[0] / n, evals


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", type=float, default=1.0, help="fraction of the full sample counts")
    ap.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--loop", type=int, default=400, help="single runs in the loop baseline")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory():
        case("rotary balance hold, 10 s at 60 Hz", HOLD, "theta2=3deg", int(1e5 * a.scale), a.loop, a.workers)
        swing = (ROOT / "scripts" / "swingup.chor").read_text()
        case("scripts/swingup.chor", swing, "theta2=5deg", int(1e4 * a.scale), max(1, a.loop // 4), a.workers)


if __name__ == "__main__":
    main()
