"""Benchmark: memory of a long run with the plot's History attached, against what a user would
otherwise write (every sample appended to Python lists, or to a numpy array that grows).

The run is a hold of the damped pendulum at down, ``run rest for T s``, started exactly at rest
(cheap: one integration step a sample).  Each variant runs in a fresh process, so that its
``ru_maxrss`` is its own:

- ``none``: the executor with no observer (the floor: the interpreter, numpy, the plan);
- ``history``: dmdl's :class:`~dmdl.automaton.history.History`, what ``dmdl run --plot`` attaches;
- ``lists``: ``t``, ``x.copy()``, ``u.copy()``, mode and atom appended to lists at every sample;
- ``numpy``: one float64 row ``(t, x, u)`` a sample in an array whose capacity doubles;
- ``history+log``: History and a CSV log capped at ``--log-limit`` (1 MiB here): the log file
  stays under its limit however long the run.

Each variant is run plain, for the wall time and ``ru_maxrss``; History and the two baselines
run again under tracemalloc for the peak of Python allocations.  The table gives both and the
baselines' ratios to History.  At the default 10 Hz, 10^4 s and 10^5 s are 10^5 and 10^6
samples (a few minutes in all); ``--rate 60`` runs the full 6 x 10^6 samples of 10^5 s at
60 Hz (about six times longer, and the ``lists`` baseline then needs about 2 GB).

    python bench/bench_long_run.py [--horizons 1e4,1e5] [--rate 10] [--variants ...]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

SCRIPT = """plant pendulum
  input |u| <= 2
  rate {rate:g} Hz
  start at down
point down = {{x: 0}}
atom rest = hold down with lqr()
run rest for {T:g} s
"""

VARIANTS = ("none", "history", "lists", "numpy", "history+log")
TRACED = ("history", "lists", "numpy")
LOG_LIMIT = 1 << 20


class Lists:
    """What a user writes first: append everything."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.x: list[Any] = []
        self.u: list[Any] = []
        self.mode: list[str] = []
        self.atom: list[str] = []

    def on_sample(self, t, j, mode, atom, x, u) -> None:
        self.t.append(t)
        self.x.append(x.copy())
        self.u.append(u.copy())
        self.mode.append(mode)
        self.atom.append(atom)

    def on_transition(self, record) -> None:
        pass

    def kept(self) -> int:
        return len(self.t)


class Growing:
    """The careful baseline: a float64 row a sample in an array of doubling capacity."""

    def __init__(self) -> None:
        self.buf = np.empty((0, 0))
        self.n = 0

    def on_sample(self, t, j, mode, atom, x, u) -> None:
        if self.n >= len(self.buf):
            new = np.empty((max(1024, 2 * len(self.buf)), 1 + x.size + u.size))
            if self.n:
                new[:self.n] = self.buf[:self.n]
            self.buf = new
        row = self.buf[self.n]
        row[0] = t
        row[1:1 + x.size] = x
        row[1 + x.size:] = u
        self.n += 1

    def on_transition(self, record) -> None:
        pass

    def kept(self) -> int:
        return self.n


def worker(variant: str, horizon: float, rate: float, trace: bool) -> dict[str, Any]:
    from dmdl.automaton.executor import Executor, Observer
    from dmdl.automaton.history import History
    from dmdl.checker import check_source
    from dmdl.io.log import RunLog
    from dmdl.plants.sim import SimBackend

    # checked as a 10 s run, then given the horizon: the checker simulates a script's nominal run,
    # which would double the cost of every worker without changing the plan but for its length
    res = check_source(SCRIPT.format(rate=rate, T=10))
    assert res.ok and res.plan is not None, res.render()
    plan = res.plan
    plan.duration = horizon
    backend = SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max)
    obs: Any = {"none": Observer, "history": History, "history+log": History, "lists": Lists,
                "numpy": Growing}[variant]()
    log = None
    tmp = None
    if variant == "history+log":
        tmp = tempfile.TemporaryDirectory()
        log = RunLog(Path(tmp.name) / "run.csv", list(plan.plant.state_names), list(plan.plant.input_names),
                     max_bytes=LOG_LIMIT)
    if trace:
        tracemalloc.start()
    t0 = time.perf_counter()
    result = Executor(plan, backend, observer=obs, log=log).run()
    wall = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] if trace else None
    if trace:
        tracemalloc.stop()
    kept = obs.kept() if callable(getattr(obs, "kept", None)) else getattr(obs, "kept", None)
    out: dict[str, Any] = {
        "variant": variant, "horizon_s": horizon, "rate_hz": rate, "status": result.status,
        "samples": result.samples, "wall_s": wall, "traced_peak": peak, "kept": kept,
        "maxrss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,  # Linux: KiB
    }
    if log is not None and tmp is not None:
        path = Path(tmp.name) / "run.csv"
        out["log_bytes"] = path.stat().st_size
        out["log_truncated_at"] = log.truncated_at
        tmp.cleanup()
    return out


def spawn(variant: str, horizon: float, rate: float, trace: bool) -> dict[str, Any]:
    proc = subprocess.run([sys.executable, __file__, "--worker", variant, str(horizon), str(rate), str(int(trace))],
                          capture_output=True, text=True, env={**os.environ})
    if proc.returncode != 0:
        raise SystemExit(f"worker {variant} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def mib(v: float | None) -> str:
    return "-" if v is None else f"{v / 2**20:8.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--horizons", default="1e4,1e5", help="run lengths in seconds, comma separated")
    ap.add_argument("--rate", type=float, default=10.0, help="sample rate in Hz (default 10)")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--worker", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        v, h, r, tr = args.worker
        print(json.dumps(worker(v, float(h), float(r), tr == "1")))
        return
    horizons = [float(h) for h in args.horizons.split(",")]
    variants = args.variants.split(",")
    print(f"pendulum hold at down, {args.rate:g} Hz; History(max_samples=200000); log limit {LOG_LIMIT:,} B")
    print(f"{'T (s)':>8} {'samples':>9} {'variant':<12} {'wall s':>7} {'us/smp':>7} {'maxrss MiB':>10} "
          f"{'traced MiB':>10} {'kept':>9}  notes")
    for h in horizons:
        rows = {}
        for v in variants:
            plain = spawn(v, h, args.rate, False)
            if v in TRACED:  # tracemalloc slows a run 2-3x: only where the comparison needs it
                plain["traced_peak"] = spawn(v, h, args.rate, True)["traced_peak"]
            rows[v] = plain
            note = ""
            if "log_bytes" in plain:
                cut = plain["log_truncated_at"]
                note = f"log {plain['log_bytes']:,} B <= {LOG_LIMIT:,}, " + (
                    f"logging stopped at t = {cut:.1f} s" if cut is not None else "under its limit")
                assert plain["log_bytes"] <= LOG_LIMIT
            print(f"{h:8.0f} {plain['samples']:9d} {v:<12} {plain['wall_s']:7.2f} "
                  f"{plain['wall_s'] / plain['samples'] * 1e6:7.1f} {mib(plain['maxrss']):>10} "
                  f"{mib(plain['traced_peak']):>10} {plain['kept'] if plain['kept'] is not None else '-':>9}  {note}",
                  flush=True)
        if "history" in rows:
            base = rows["history"]
            floor = rows.get("none")
            for v in ("lists", "numpy"):
                if v in rows:
                    r = rows[v]
                    rss = ""
                    if floor is not None:
                        over = lambda row: max(row["maxrss"] - floor["maxrss"], 1)  # noqa: E731
                        rss = f", maxrss above the no-observer floor {over(r) / over(base):.1f}x"
                    print(f"{'':8} {v} / history at {h:g} s: traced peak "
                          f"{r['traced_peak'] / base['traced_peak']:.1f}x{rss}, wall {r['wall_s'] / base['wall_s']:.2f}x")
    print("History's memory is flat in the run's length (bounded by count: max_samples); the baselines grow with it.")


if __name__ == "__main__":
    main()
