"""Benchmark: dmdl's run loop against what a user writes with scipy (issues 4 and 11).

The baseline is the loop a user writes: the model's equations in plain math (``math.sin``...,
not dmdl's checked ``plant.f``) and ``scipy.integrate.solve_ivp(method="DOP853")`` called
afresh for every sample interval, at dmdl's own tolerances (rtol 1e-9, atol 1e-11), the input
held over the interval with the same gain and the same saturation.

- double pendulum hold, 60 s: the loop is the user's, ``u = clip(law(t, x), -u_max, u_max)``
  held over each sample interval, the law being dmdl's designed hold (its gain, and the rest
  point it picks again when the state first enters its certified region, which a bare
  ``-k x`` would not do: the results would differ by the rest point, not by the integration);
- swingup.chor: settle, pump (pulse pairs) and the hand-off to the balance hold are dmdl's
  executor and controllers, which a user would not write again; the plant's integration
  between samples is the user's (guards then act at the samples, as dmdl's do: dmdl locates
  the crossing in continuous time for the record, and starts the next mode at the sample).

Columns, in-process (median of ``--repeat`` runs, side by side): dmdl with its compiled
integrator (DOP853 carried across samples, dense output kept for locating guards), dmdl with
its pure-Python integrator (what an install without a C compiler gets), the user's loop; then
the user/dmdl ratio.  Whole process: the wall time of ``dmdl run SCRIPT --json`` (start-up,
check, run) beside that of a process doing the user's loop (start-up, dmdl's check for the
law, the user's run: ``python bench/bench_run.py --user-run NAME``), each the median of
``--repeat`` processes: what a user waits for either way.

The results are checked equal: every transition (same modes, same sample) and the final
states within the integrators' error budget.  Each integration keeps its local error per step
under ``atol + rtol |x|``; these smooth loops take about one step per sample interval at 50-60
Hz, so two correct integrations of the same loop part by about ``2 (atol + rtol max|x|)`` per
sample; the loops are stable, so these do not grow and at most add up over the ``N`` samples:
the budget is ``2 N (atol + rtol max|x|)``, ``max|x|`` over the run (printed with each result:
about 2.5e-5 for both).  The swing-up's open-loop pulses could amplify a difference, but only
over a few seconds, and the transitions must also fall on the same samples.  The differences
measured are near 1e-13, far inside the budget, while a wrong term of a model moves the final
state by far more than it.  The two dmdl integrators are the same method and must agree far
closer; they are held to the same budget.
Issue 4's target: at least 500x real time, and faster than the user's loop.

    python bench/bench_run.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from dmdl.automaton.executor import Executor
from dmdl.checker import check_file, check_source
from dmdl.plants.sim import SimBackend

ROOT = Path(__file__).resolve().parents[1]
# dmdl's tolerances, which the user's solve_ivp is given too
RTOL = inspect.signature(SimBackend.__init__).parameters["rtol"].default
ATOL = inspect.signature(SimBackend.__init__).parameters["atol"].default

DOUBLE_60S = """
plant rotary_double_pendulum
  input |u| <= 50 rad/s^2
  rate 50 Hz
  start at {theta2: 0.05, theta3: pi - 0.05}
atom hold_ud = hold up_down with lqr(Q = diag(0.01, 0.02, 1, 0.1, 10, 1), R = 1)
run hold_ud for 60 s
"""


#: What a user writes: the models in plain math, one solve_ivp per sample.  Executed here for
#: the in-process figures and written into the user's scripts for the whole-process ones.
USER_CODE = """
import math

import numpy as np
from scipy.integrate import solve_ivp


def rotary_rhs(t, x, u, g, L1, m2l2, I2):
    # (3.16), corrected: theta1'' = u, I2 theta2'' = I2 sin cos theta1'^2 + m2l2 g sin - u m2l2 L1 cos
    th1d, th2, th2d = x[1], x[2], x[3]
    s, c = math.sin(th2), math.cos(th2)
    return [th1d, u, th2d, s * c * th1d * th1d + m2l2 * g / I2 * s - u * m2l2 * L1 / I2 * c]


def double_rhs(t, x, u, g, L1, L2, m2l2, m3l3, m3, I2, I3, mu2, mu3):
    # (3.11): theta1'' = u; M(theta) [theta2'', theta3''] = r, solved by Cramer's rule
    w1, q2, w2, q3, w3 = x[1], x[2], x[3], x[4], x[5]
    J2, c, k2, k3 = I2 + m3 * L2 * L2, m3l3 * L2, m2l2 + m3 * L2, m3l3
    s2, c2, s3, c3 = math.sin(q2), math.cos(q2), math.sin(q3), math.cos(q3)
    sd, cd = math.sin(q2 - q3), math.cos(q2 - q3)
    r2 = -mu2 * w2 + (J2 * s2 * c2 + c * c2 * s3) * w1 * w1 - c * w3 * w3 * sd + k2 * g * s2 - u * k2 * L1 * c2
    r3 = -mu3 * w3 + (I3 * s3 * c3 + c * s2 * c3) * w1 * w1 + c * w2 * w2 * sd + k3 * g * s3 - u * k3 * L1 * c3
    m12 = c * cd
    det = J2 * I3 - m12 * m12
    return [w1, u, w2, (I3 * r2 - m12 * r3) / det, w3, (J2 * r3 - m12 * r2) / det]


RHS = {"rotary_pendulum": rotary_rhs, "rotary_double_pendulum": double_rhs}


def advance(rhs, params, t, x, u, dt, rtol, atol):
    # one sample interval, u held: solve_ivp from scratch
    sol = solve_ivp(rhs, (t, t + dt), x, method="DOP853", rtol=rtol, atol=atol, args=(u, *params))
    return sol.y[:, -1]


def hold_loop(plant, params, x0, law, u_max, rate_hz, seconds, rtol, atol):
    # the hold: u = law(t, x) saturated, sampled and held at rate_hz, for seconds
    rhs, dt = RHS[plant], 1.0 / rate_hz
    x = np.array(x0, dtype=float)
    for i in range(round(seconds * rate_hz)):
        u = min(max(float(law(i * dt, x)[0]), -u_max), u_max)
        x = advance(rhs, params, i * dt, x, u, dt, rtol, atol)
    return x
"""

USER = dict[str, Any]()
exec(compile(USER_CODE, "<user code>", "exec"), USER)


def user_params(plant) -> tuple[float, ...]:
    """The plant's parameters in the order of the user's right-hand side."""
    names = list(inspect.signature(USER["RHS"][plant.name]).parameters)[3:]
    return tuple(float(plant.params[n]) for n in names)


class UserBackend(SimBackend):
    """The plant integrated as a user would, one ``solve_ivp`` per sample interval, under dmdl's
    executor; no dense output kept, so guards act at the samples."""

    def __init__(self, *a, **kw):
        super().__init__(*a, native=False, **kw)
        self.can_locate = False
        self._rhs, self._params = USER["RHS"][self.plant.name], user_params(self.plant)

    def step(self, u):
        u = float(np.clip(np.asarray(u, dtype=float).reshape(1), -self.u_max, self.u_max)[0])
        self.x = USER["advance"](self._rhs, self._params, self.t, self.x, u, self.dt, RTOL, ATOL)
        self.t = self.t + self.dt
        return self.t, self.x.copy()


def hold_args(plan) -> dict[str, Any]:
    """The user's hold loop's arguments: dmdl's designed law for the plan's one hold."""
    (atom,) = plan.atoms
    law = atom.make_controller()
    law.reset(0.0, plan.x0)
    assert plan.duration is not None and plan.plant.n_inputs == 1
    return {"plant": plan.plant.name, "params": user_params(plan.plant), "x0": plan.x0.tolist(), "law": law,
            "u_max": float(plan.u_max[0]), "rate_hz": float(plan.rate_hz), "seconds": float(plan.duration),
            "rtol": RTOL, "atol": ATOL}


def run_once(plan, backend, observer=None):
    plan.x0 = plan.x0.copy()
    ex = Executor(plan, backend, **({"observer": observer} if observer is not None else {}))
    t0 = time.perf_counter()
    res = ex.run()
    return time.perf_counter() - t0, res


class _Extent:
    """The largest |x| of a run (for the error budget)."""

    def __init__(self):
        self.max_abs = 0.0

    def on_sample(self, t, j, mode, atom, x, u):
        self.max_abs = max(self.max_abs, float(np.max(np.abs(x))))

    def on_transition(self, record):
        pass


def _jumps(res, rate_hz):
    return [(t["from"], t["to"], round(t["t"] * rate_hz)) for t in res.transitions]


def user_run(kind: str, make_plan):
    """The user's loop once: (final state, transitions or None)."""
    plan = make_plan()
    if kind == "hold":
        return np.asarray(USER["hold_loop"](**hold_args(plan))), None
    _, res = run_once(plan, UserBackend(plan.plant, plan.rate_hz, u_max=plan.u_max))
    return np.array(list(res.final_state.values())), _jumps(res, plan.rate_hz)


def bench(name, make_plan, kind, repeat):
    ours, pure, user = [], [], []
    res_kind = "?"
    for _ in range(repeat):
        plan = make_plan()
        backend = SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max)
        res_kind = backend.integrator_kind
        t_ours, r_ours = run_once(plan, backend)
        plan = make_plan()
        t_pure, r_pure = run_once(plan, SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max, native=False))
        t0 = time.perf_counter()
        x_user, jumps_user = user_run(kind, make_plan)
        user.append(time.perf_counter() - t0)
        ours.append(t_ours)
        pure.append(t_pure)
    plan = make_plan()
    extent = _Extent()
    run_once(plan, SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max), extent)
    budget = 2 * r_ours.samples * (ATOL + RTOL * extent.max_abs)
    xs = np.array(list(r_ours.final_state.values()))
    xp = np.array(list(r_pure.final_state.values()))
    d_pure, d_user = float(np.max(np.abs(xs - xp))), float(np.max(np.abs(xs - x_user)))
    rate = plan.rate_hz
    same = _jumps(r_ours, rate) == _jumps(r_pure, rate) and (jumps_user is None or jumps_user == _jumps(r_ours, rate))
    ok = same and r_ours.status == r_pure.status == "completed" and max(d_pure, d_user) <= budget
    sim_t = r_ours.duration_s
    mo, mp, mu = statistics.median(ours), statistics.median(pure), statistics.median(user)
    print(f"{name:<30} {sim_t:5.1f} s  dmdl[{res_kind}] {mo * 1e3:7.1f} ms ({sim_t / mo:6.0f}x real time)  "
          f"dmdl[python] {mp * 1e3:6.0f} ms ({sim_t / mp:4.0f}x)  user {mu * 1e3:6.0f} ms ({sim_t / mu:4.0f}x)  "
          f"user/dmdl {mu / mo:5.1f}x")
    print(f"{'':<30} max |dx_final| dmdl[python] {d_pure:.1e}, user {d_user:.1e}; budget {budget:.1e}; "
          f"transitions {'the same' if same else 'DIFFER'} ({len(r_ours.transitions)})  "
          f"{'ok' if ok else 'NOT EQUAL'}")
    return ok, sim_t / mo, mu / mo, budget


def _wall(cmd, repeat, env):
    """Median wall time of ``cmd`` over ``repeat`` processes, and its last stdout."""
    times, out = [], ""
    for _ in range(repeat):
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
        times.append(time.perf_counter() - t0)
        if proc.returncode not in (0,):
            raise SystemExit(f"{' '.join(map(str, cmd))} failed ({proc.returncode}): {proc.stderr[-2000:]}")
        out = proc.stdout
    return statistics.median(times), out


def whole_process(name, script, user_cmd, budget, repeat, env):
    """``dmdl run SCRIPT --json`` against the user's script, as processes."""
    t_dmdl, out = _wall([sys.executable, "-m", "dmdl", "run", str(script), "--json"], repeat, env)
    t_user, out_user = _wall(user_cmd, repeat, env)
    x_dmdl = np.array(list(json.loads(out)["final_state"].values()))
    x_user = np.array(json.loads(out_user))
    diff = float(np.max(np.abs(x_dmdl - x_user)))
    ok = diff <= budget
    print(f"{name:<30} dmdl run --json {t_dmdl:6.3f} s   user script {t_user:6.3f} s   "
          f"user/dmdl {t_user / t_dmdl:5.2f}x   max |dx_final| {diff:.1e} {'ok' if ok else 'NOT EQUAL'}")
    return ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--user-run", choices=["swingup", "hold"], help=argparse.SUPPRESS)  # the user's loop alone
    args = ap.parse_args(argv)
    swingup = lambda: check_file(ROOT / "scripts" / "swingup.chor").plan  # noqa: E731
    double = lambda: check_source(DOUBLE_60S, "double60.chor").plan  # noqa: E731
    if args.user_run:
        x, _ = user_run("executor", swingup) if args.user_run == "swingup" else user_run("hold", double)
        print(json.dumps(x.tolist()))
        return 0
    print(f"median of {args.repeat} runs each, side by side; python {sys.version.split()[0]}; "
          f"solve_ivp DOP853 at rtol {RTOL:g}, atol {ATOL:g} (dmdl's)")
    print("\nin-process (the run alone: the check and the design are done before the timing)")
    ok1, rt1, r1, b1 = bench("swingup.chor (rotary, 60 Hz)", swingup, "executor", args.repeat)
    ok2, rt2, r2, b2 = bench("double pendulum hold, 60 s", double, "hold", args.repeat)
    print("\nwhole process (start-up, check and run, as processes)")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}  # bytecode cached, as installed
    with tempfile.TemporaryDirectory(prefix="dmdl-bench-run-") as tmp:
        chor = Path(tmp) / "double60.chor"
        chor.write_text(DOUBLE_60S)
        me = [sys.executable, str(Path(__file__).resolve()), "--user-run"]
        for cmd in ([sys.executable, "-m", "dmdl", "run", str(chor), "--json"], me + ["hold"]):
            _wall(cmd, 1, env)  # caches filled (the private cache, the bytecode) before the timing
        ok3 = whole_process("swingup.chor (rotary, 60 Hz)", ROOT / "scripts" / "swingup.chor", me + ["swingup"], b1,
                            args.repeat, env)
        ok4 = whole_process("double pendulum hold, 60 s", chor, me + ["hold"], b2, args.repeat, env)
    ok = ok1 and ok2 and ok3 and ok4
    print("\nresults agree within the error budget" if ok else "\nWARNING: results differ beyond the error budget")
    target = min(rt1, rt2) >= 500 and min(r1, r2) > 1
    print(f"target (>= 500x real time, faster than the user's loop): {'met' if target else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
