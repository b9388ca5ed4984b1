"""Measure the certified regions of the holds of scripts/*.chor (dmdl.control.certify).

For each hold of each script whose plan checks: the cold time of ``certified_region`` (empty
caches), the warm time (the disk cache), and ``--n`` random states uniform in the certified set
(with a random shift along Ker A for a hyper-cylinder), each simulated in the nominal closed
loop (SimBackend at the script's rate with saturation, HoldController at the point) until
``V < 1e-3 c`` or ``--seconds``; a start converges when it gets there, faults when the plant
faults or the state leaves the set.  Target: >= 99.9 % converge, none fault.

    python bench/certified_regions.py [--n 10000] [--seconds 120] [--workers 2]

Designs that recur in several scripts (the same plant, point, gain and rate) are simulated once.
"""

from __future__ import annotations

import argparse
import glob
import math
import os
import sys
import tempfile
import time
from multiprocessing import get_context
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _holds() -> list[tuple[str, int, str]]:
    from dmdl.checker import check_file

    out = []
    for path in sorted(glob.glob(str(ROOT / "scripts" / "*.chor"))):
        r = check_file(path)
        if r.plan is None:
            print(f"# {Path(path).name}: does not check today ({[d.code for d in r.diagnostics][:2]})", flush=True)
            continue
        for i, a in enumerate(r.plan.atoms):
            if a.region is not None and a.point is not None:
                out.append((path, i, a.name))
    return out


def _design(path: str, i: int):
    from dmdl.checker import check_file
    from dmdl.control import certify

    plan = check_file(path).plan
    atom = plan.atoms[i]
    ctl = atom.make_controller()
    args = (plan.plant, atom.region, ctl.k, atom.point, ctl.u_eq, 1.0 / plan.dt)
    t0 = time.perf_counter()
    cr = certify.certified_region(*args, cache=False)  # cold: computed, no cache read or written
    cold = time.perf_counter() - t0
    certify.certified_region(*args)  # stored on disk (or found there)
    certify.clear_memory_cache()
    t0 = time.perf_counter()
    again = certify.certified_region(*args)
    warm = time.perf_counter() - t0
    assert again.c == cr.c
    return plan, atom, ctl, cr, cold, warm


def _simulate(job: tuple[str, int, int, int, float]) -> tuple[int, int, int]:
    """(converged, faulted, neither) for a chunk of starts."""
    from dmdl.control.hold import HoldController
    from dmdl.errors import PlantFault
    from dmdl.plants.sim import SimBackend

    path, i, count, seed, seconds = job
    plan, atom, ctl, cr, _, _ = _design(path, i)  # warm: from the disk cache
    rng = np.random.default_rng(seed)
    n = cr.n
    C = np.linalg.cholesky(cr.P)
    z = rng.normal(size=(count, n))
    z /= np.linalg.norm(z, axis=1)[:, None]
    z *= rng.uniform(size=(count, 1)) ** (1.0 / n)
    e = math.sqrt(cr.c) * np.linalg.solve(C.T, z.T).T
    if cr.quotient:
        e += np.outer(rng.uniform(-3.0, 3.0, size=count), cr.stationary.w)
    rate = 1.0 / plan.dt
    backend = SimBackend(plan.plant, rate, u_max=plan.u_max)
    hold = HoldController(ctl.k, atom.point, u_eq=ctl.u_eq, angles=cr.angles, region=cr)
    steps = int(seconds * rate)
    target = 1e-3 * cr.c
    conv = fault = 0
    for x0 in atom.point + e:
        t, x = backend.start(x0)
        hold.reset(t, x)
        try:
            for s in range(steps):
                t, x = backend.step(hold(t, x))
                if cr.guard_margin(x) < 0.0:
                    fault += 1
                    break
                if s % 10 == 9 and cr.level(x) < target:
                    conv += 1
                    break
        except PlantFault:
            fault += 1
    return conv, fault, count - conv - fault


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000, help="starts per hold")
    ap.add_argument("--seconds", type=float, default=120.0, help="longest simulated time per start")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="dmdl-bench-cache-")
    os.environ.pop("DMDL_NO_CACHE", None)
    holds = _holds()
    rows = []
    ctx = get_context("fork")
    t_all = time.perf_counter()
    seen: dict[tuple, str] = {}
    with ctx.Pool(args.workers) as pool:
        for path, i, name in holds:
            _, _, _, cr, cold, warm = _design(path, i)
            same = (cr.c, cr.P.tobytes(), cr.center.tobytes(), cr.certificate["rate_hz"])
            if same in seen:
                # the same design in another script (same plant, point, gain, rate): measured once
                print(f"{Path(path).name:18s} {name:8s} same design as {seen[same]}; cold {cold:.3f} s "
                      f"warm {warm * 1e3:.2f} ms", flush=True)
                continue
            seen[same] = f"{Path(path).name}:{name}"
            chunks = max(1, args.workers * 4)
            per = [args.n // chunks + (1 if k < args.n % chunks else 0) for k in range(chunks)]
            jobs = [(path, i, c, 1000 + 17 * k, args.seconds) for k, c in enumerate(per) if c]
            t0 = time.perf_counter()
            res = pool.map(_simulate, jobs)
            conv, fault, other = (sum(r[j] for r in res) for j in range(3))
            rows.append((Path(path).name, name, args.n, 100.0 * conv / args.n, fault, other, cold, warm,
                         time.perf_counter() - t0, cr.c, cr.quotient))
            print(f"{rows[-1][0]:18s} {name:8s} N={args.n} converged {rows[-1][3]:7.3f} % faulted {fault} "
                  f"undecided {other} cold {cold:.3f} s warm {warm * 1e3:.2f} ms (sim {rows[-1][8]:.0f} s)",
                  flush=True)
    print()
    print(f"{'script':18s} {'hold':8s} {'N':>6s} {'conv %':>8s} {'fault':>5s} {'undec':>5s} "
          f"{'cold s':>7s} {'warm ms':>7s} {'c':>9s} quotient")
    for r in rows:
        print(f"{r[0]:18s} {r[1]:8s} {r[2]:6d} {r[3]:8.3f} {r[4]:5d} {r[5]:5d} {r[6]:7.3f} {r[7] * 1e3:7.2f} "
              f"{r[9]:9.4g} {r[10]}")
    print(f"total {time.perf_counter() - t_all:.0f} s")
    ok = all(r[3] >= 99.9 and r[4] == 0 for r in rows)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
