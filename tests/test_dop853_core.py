"""The integrator core (dmdl/plants/dop853.c) on its own: plain C, built and run without Python.

``dop853.c`` and ``dop853.h`` (with ``dmdl_math.h``, the catalogue's sine, which the driver's
pendulum calls) are copied alone into a temporary directory and compiled with the
system's C compiler (``$CC``, else ``cc``) together with the driver ``tests/c/dop853_driver.c``
into an executable: no Python header is on the include path and no libpython on the link line,
so the build succeeding is the proof that the core uses no Python API.  The driver's results are
then checked against independent references:

- the harmonic oscillator against its exact solution, at the error its tolerances allow;
- a damped, driven pendulum (through ``dop853_sample``: input saturation included) against
  scipy's own ``solve_ivp(method="DOP853")`` at far tighter tolerances;
- the failure paths: an allocator that refuses (``DOP853_ENOMEM``, nothing written, nothing
  leaked) and the stop callback (``DOP853_INTERRUPTED`` on the poll it asks for).

The CPython binding (``_native.c``) turns the callback into ``PyErr_CheckSignals``; the last test
checks that an exception a signal handler raises mid-integration reaches the caller.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

ROOT = Path(__file__).resolve().parents[1]
CORE = ROOT / "dmdl" / "plants"
DRIVER = ROOT / "tests" / "c" / "dop853_driver.c"

# the status codes of dop853.h (also the STATUS_* of dmdl.plants._native for the faults)
OK, NONFINITE_ERROR, STEP_TOO_SMALL, NONFINITE_STATE, DIVERGED, STEP_BUDGET = range(6)
ENOMEM, INTERRUPTED, EINVAL = -1, -2, -3


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CC") or "cc")


@pytest.fixture(scope="module")
def driver(tmp_path_factory) -> Path:
    cc = _compiler()
    if cc is None:
        pytest.skip("no C compiler (cc, or $CC) found")
    where = tmp_path_factory.mktemp("dop853")
    for name in ("dop853.c", "dop853.h", "dmdl_math.h"):
        shutil.copy(CORE / name, where / name)
    exe = where / "dop853_driver"
    # no inherited include paths: only the copied core and the C library's own headers
    env = {k: v for k, v in os.environ.items() if k not in ("CPATH", "C_INCLUDE_PATH", "CPLUS_INCLUDE_PATH")}
    build = subprocess.run(
        [cc, "-std=c99", "-O2", "-ffp-contract=off", "-Wall", "-Wextra", "-I", str(where), str(DRIVER),
         str(where / "dop853.c"), "-lm", "-o", str(exe)],
        check=False, capture_output=True, text=True, timeout=120, env=env, cwd=where)
    assert build.returncode == 0, build.stdout + build.stderr
    return exe


def run(driver: Path, *args: object) -> list[list[str]]:
    proc = subprocess.run([str(driver), *map(str, args)], check=False, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return [line.split() for line in proc.stdout.splitlines()]


def states(lines: list[list[str]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The "state t x0 x1 steps evals" lines: times, states, accepted steps per interval."""
    rows = [r[1:] for r in lines if r[0] == "state"]
    t = np.array([float(r[0]) for r in rows])
    x = np.array([[float(v) for v in r[1:3]] for r in rows])
    steps = np.array([int(r[3]) for r in rows])
    return t, x, steps


def status(lines: list[list[str]]) -> int:
    (row,) = [r for r in lines if r[0] == "status"]
    return int(row[1])


def test_the_core_has_no_python_in_it():
    # the build above is the real proof (no Python header found, no libpython linked); this names
    # the reason when it would not be
    for name in ("dop853.c", "dop853.h"):
        text = (CORE / name).read_text()
        assert "Python.h" not in text and "PyErr_" not in text and "PyMem_" not in text, name


@pytest.mark.parametrize("rtol, atol", [(1e-6, 1e-8), (1e-9, 1e-11), (1e-12, 1e-14)])
def test_harmonic_oscillator_matches_the_exact_solution(driver, rtol, atol):
    # x'' = -x from (1, 0): x = cos t, x' = -sin t.  The flow is a rotation (an isometry), so a
    # local error is carried along unamplified and the global error is at most their sum.  The
    # error control keeps each accepted step's error estimate below atol + rtol |x_i| in RMS
    # over the 2 components, so at most sqrt(2) (atol + rtol) in the 2-norm (|x_i| <= 1 here);
    # the estimate (of the embedded lower-order solution) overestimates DOP853's 8th-order error.
    # 2 s intervals: long enough that the tolerances, not the step cap (4x the interval), set
    # the steps (measured: the error is 2 to 5 % of the budget at each tolerance)
    lines = run(driver, "oscillator", rtol, atol, 1.0, 20.0, 10)
    assert status(lines) == OK
    t, x, steps = states(lines)
    assert len(t) == 11 and t[-1] == 20.0
    exact = np.column_stack([np.cos(t), -np.sin(t)])
    budget = np.cumsum(steps) * math.sqrt(2) * (atol + rtol)
    err = np.linalg.norm(x - exact, axis=1)
    assert np.all(err <= budget + 4 * np.finfo(float).eps), (err / np.maximum(budget, 1e-300)).max()
    assert np.all(steps[1:] >= 1)  # every interval took (and kept) at least one step


def test_oscillator_step_counts_grow_with_the_tolerance(driver):
    # DOP853 is 8th order: each factor 1e3 in rtol costs about 1e3^(1/8) = 2.4x the steps
    counts = [states(run(driver, "oscillator", rtol, rtol * 1e-2, 1.0, 20.0, 4))[2].sum()
              for rtol in (1e-5, 1e-8, 1e-11)]
    assert counts[0] < counts[1] < counts[2], counts


def _pendulum_reference(t: np.ndarray, damping: float, u: float) -> np.ndarray:
    sol = solve_ivp(lambda _t, y: [y[1], -damping * y[1] - math.sin(y[0]) + u], (0.0, t[-1]), [1.0, 0.0],
                    method="DOP853", rtol=1e-13, atol=1e-15, t_eval=t)
    assert sol.success, sol.message
    return sol.y.T


@pytest.mark.parametrize("rtol, atol", [(1e-6, 1e-8), (1e-9, 1e-11)])
def test_pendulum_samples_match_scipys_dop853(driver, rtol, atol):
    damping, u, u_max = 0.5, 2.0, 0.5
    lines = run(driver, "pendulum", rtol, atol, damping, u, u_max, 8.0, 8)
    assert status(lines) == OK
    t, x, steps = states(lines)
    assert len(t) == 9
    # dop853_sample saturates the held input as numpy.clip does
    held = float(np.clip(u, -u_max, u_max))
    (u_last,) = [float(r[1]) for r in lines if r[0] == "u_last"]
    assert u_last == held
    ref = _pendulum_reference(t, damping, held)
    # the damped pendulum settles on its stable equilibrium (sin x = u): errors are damped, not
    # amplified, and at most add up; each accepted step contributes at most sqrt(2) (atol + rtol
    # max |x_i|) (see the oscillator), and the reference, 1e4 times tighter and taking a few times
    # as many steps, adds its own < 1e-3 of that.  (Measured: the error is < 1 % of the budget.)
    x_scale = float(np.abs(x).max())
    budget = np.cumsum(steps) * math.sqrt(2) * (atol + rtol * x_scale) * (1 + 1e-2)
    err = np.linalg.norm(x - ref, axis=1)
    assert np.all(err <= budget + 1e-14), (err / np.maximum(budget, 1e-300)).max()


def test_the_binding_returns_the_cores_bits(driver):
    # _native.Integrator.sample is dop853_sample behind a binding: on the catalogue's damped
    # pendulum (whose generated C is the driver's pendulum, operation for operation) the two
    # give the same bits, both being IEEE-754 arithmetic as written (-ffp-contract=off)
    native = pytest.importorskip("dmdl.plants._native", reason="the C extension is not built")
    damping, u, u_max, rtol, atol = 0.5, 2.0, 0.5, 1e-9, 1e-11
    t, x, _steps = states(run(driver, "pendulum", rtol, atol, damping, u, u_max, 8.0, 60))
    model = native.MODELS["dmdl.plants.pendulum:DampedPendulum"][0]
    integ = native.Integrator(model, (damping,), 2, 1, rtol, atol, u_max=(u_max,))
    y = np.array([1.0, 0.0])
    out = np.empty(2)
    for j in range(1, len(t)):
        assert integ.sample(8.0 * (j - 1) / 60, 8.0 * j / 60, y, np.array([u]), out) == OK
        y = out.copy()
        assert y.tobytes() == x[j].tobytes(), (j, y, x[j])


def test_a_refusing_allocator_gives_enomem_and_leaks_nothing(driver):
    r = {row[0]: row[1:] for row in run(driver, "enomem")}
    # no workspace: init fails and holds nothing; freeing it is harmless
    assert int(r["init_refused"][0]) == ENOMEM and int(r["init_refused"][1]) == 0
    assert int(r["init_refused_freed"][0]) == 0
    # the workspace but no room to keep steps: advance(keep) and sample fail, their output untouched
    assert r["init_one"] == [str(OK), "1"]
    assert int(r["advance_keep"][0]) == ENOMEM and r["advance_keep"][1:] == ["-7", "-7", "0"]
    assert int(r["sample"][0]) == ENOMEM and r["sample"][1:] == ["-7", "-7"]
    # without keep no allocation is needed, and the same integrator still works
    assert r["advance_nokeep"] == [str(OK), "1"]
    assert int(r["freed"][0]) == 0  # everything allocated was freed, freeing twice included
    # a huge request the allocator refuses: one request, nothing held
    assert r["huge"] == [str(ENOMEM), "1", "0"]
    # an invalid problem (0 states) is refused before any allocation
    assert r["einval"] == [str(EINVAL), "1"]


def test_the_stop_callback_interrupts_on_the_poll_it_asks_for(driver):
    lines = run(driver, "interrupt")
    (defaults,) = [r for r in lines if r[0] == "defaults"]
    every, stages = int(defaults[1]), int(defaults[2])
    rows = {int(r[1]): r[2:] for r in lines if r[0] == "interrupt"}
    # h = 0 by hand: every attempt is an accepted step of 0 that never grows.  Each attempt costs
    # `stages` evaluations, plus one at the start of the interval.
    st, polls, evals = int(rows[3][0]), int(rows[3][1]), int(rows[3][2])
    assert st == INTERRUPTED and polls == 3
    assert evals == 1 + stages * 3 * every
    assert rows[3][3:] == ["-7", "-7"]  # nothing written
    # a callback that never stops: the step budget (20000 attempts) ends it, polled 20000 // every times
    st, polls, evals = int(rows[0][0]), int(rows[0][1]), int(rows[0][2])
    assert st == STEP_BUDGET and polls == 20000 // every
    assert evals == 1 + stages * (20000 + 1)
    (no_cb,) = [r for r in lines if r[0] == "no_callback"]
    assert int(no_cb[1]) == STEP_BUDGET


@pytest.mark.skipif(not hasattr(signal, "setitimer"), reason="needs signal.setitimer")
def test_the_binding_raises_what_a_signal_handler_raises_mid_integration():
    # the binding's stop callback is PyErr_CheckSignals: a handler's exception (KeyboardInterrupt
    # for Ctrl-C) aborts the C loop and reaches the caller.  With h = 0 the loop would spin through
    # its budget of 10^9 attempts (minutes); the timer fires every 10 ms of wall time until then.
    native = pytest.importorskip("dmdl.plants._native", reason="the C extension is not built")

    class Stopped(Exception):
        pass

    def handler(_signum, _frame):
        raise Stopped

    model = native.MODELS["dmdl.plants.pendulum:DampedPendulum"][0]
    integ = native.Integrator(model, (0.1,), 2, 1, max_steps=10**9)
    integ.h = 0.0
    out = np.full(2, -7.0)
    previous = signal.signal(signal.SIGALRM, handler)
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.01, 0.01)
        with pytest.raises(Stopped):
            integ.advance(0.0, 1.0, np.array([1.0, 0.0]), np.zeros(1), out, False)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0, 0.0)
        signal.signal(signal.SIGALRM, previous)
    assert out.tolist() == [-7.0, -7.0]
    # the integrator is still usable afterwards
    integ.h = None
    assert integ.advance(0.0, 1.0, np.array([1.0, 0.0]), np.zeros(1), out, False) == OK
    assert np.isfinite(out).all()

