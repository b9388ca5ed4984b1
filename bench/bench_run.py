"""Benchmark: dmdl's executor against a naive per-sample ``solve_ivp`` loop (issue 4).

Both run the same plan (model, controllers, guards, sampling) through the same executor; only
the integration between samples differs: dmdl's integrator (DOP853 carried across samples,
dense output kept for guard location; compiled, :class:`NativeIntegrator`, when the C
extension is built) against ``scipy.integrate.solve_ivp`` called afresh for every sample
interval, as a user would write it.  The tolerances are set so that the two agree on the final
state to 1e-6 (checked and printed), measured side by side in one run, median of ``--repeat``
runs.  A third column runs dmdl with its pure-Python integrator (what an install without a C
compiler gets), to show what the compiled core buys.  Issue 4's target: at least 500x real
time, and faster than the naive loop.

    python bench/bench_run.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from dmdl.automaton.executor import Executor
from dmdl.checker import check_file, check_source
from dmdl.control.base import kernels
from dmdl.plants.sim import SimBackend

ROOT = Path(__file__).resolve().parents[1]

DOUBLE_60S = """
plant rotary_double_pendulum
  input |u| <= 50 rad/s^2
  rate 50 Hz
  start at {theta2: 0.05, theta3: pi - 0.05}
atom hold_ud = hold up_down with lqr(Q = diag(0.01, 0.02, 1, 0.1, 10, 1), R = 1)
run hold_ud for 60 s
"""


class NaiveBackend(SimBackend):
    """``solve_ivp`` from scratch on every sample interval."""

    def __init__(self, *a, method: str = "DOP853", rtol: float = 1e-11, atol: float = 1e-13, **kw):
        super().__init__(*a, **kw)
        self.method, self.n_rtol, self.n_atol = method, rtol, atol
        self.can_locate = False  # no dense output kept: guards are evaluated at samples only

    def step(self, u):
        u = np.clip(np.asarray(u, dtype=float).reshape(self.plant.n_inputs), -self.u_max, self.u_max)
        f = self.plant.f
        sol = solve_ivp(lambda t, y: f(y, u), (self.t, self.t + self.dt), self.x, method=self.method,
                        rtol=self.n_rtol, atol=self.n_atol)
        self.t, self.x = self.t + self.dt, sol.y[:, -1]
        return self.t, self.x.copy()


def run_once(plan, backend):
    plan.x0 = plan.x0.copy()
    ex = Executor(plan, backend)
    t0 = time.perf_counter()
    res = ex.run()
    return time.perf_counter() - t0, res


def bench(name, make_plan, repeat):
    ours, pure, naive = [], [], []
    kind = "?"
    for _ in range(repeat):
        plan = make_plan()
        backend = SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max)
        kind = backend.integrator_kind
        t_ours, r_ours = run_once(plan, backend)
        plan = make_plan()
        t_pure, r_pure = run_once(plan, SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max, native=False))
        plan = make_plan()
        t_naive, r_naive = run_once(plan, NaiveBackend(plan.plant, plan.rate_hz, u_max=plan.u_max, native=False))
        ours.append(t_ours)
        pure.append(t_pure)
        naive.append(t_naive)
    xs = np.array(list(r_ours.final_state.values()))
    xp = np.array(list(r_pure.final_state.values()))
    xn = np.array(list(r_naive.final_state.values()))
    diff = float(max(np.max(np.abs(xs - xn)), np.max(np.abs(xp - xn))))
    sim_t = r_ours.duration_s
    mo, mp, mn = statistics.median(ours), statistics.median(pure), statistics.median(naive)
    print(f"{name:<28} {sim_t:5.1f} s  dmdl[{kind}] {mo * 1e3:7.1f} ms ({sim_t / mo:6.0f}x real time)  "
          f"dmdl[python] {mp * 1e3:6.0f} ms ({sim_t / mp:4.0f}x)  naive {mn * 1e3:6.0f} ms ({sim_t / mn:4.1f}x)  "
          f"naive/dmdl {mn / mo:5.1f}x  max |dx_final| {diff:.1e}  [{r_ours.status}/{r_pure.status}/{r_naive.status}]")
    return diff, sim_t / mo, mn / mo


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    print(f"median of {args.repeat} runs each, side by side; python {sys.version.split()[0]}")
    print(f"compiled hold kernels: {'yes' if kernels is not None else 'no'}")
    d1, rt1, r1 = bench("swingup.chor (rotary, 60 Hz)", lambda: check_file(ROOT / "scripts" / "swingup.chor").plan,
                        args.repeat)
    d2, rt2, r2 = bench("double pendulum hold, 60 s", lambda: check_source(DOUBLE_60S, "double60.chor").plan,
                        args.repeat)
    ok = d1 < 1e-6 and d2 < 1e-6
    print("final states agree within 1e-6" if ok else "WARNING: final states differ by more than 1e-6")
    target = min(rt1, rt2) >= 500 and min(r1, r2) > 1
    print(f"target (>= 500x real time, faster than naive): {'met' if target else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
