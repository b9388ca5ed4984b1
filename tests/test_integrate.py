"""The sample-and-hold integrator and the simulated backend, against exact solutions and scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from dmdl.errors import PlantFault
from dmdl.plants import load
from dmdl.plants.integrate import MAX_STEPS_PER_SAMPLE, NativeIntegrator, SampleIntegrator, StepBudgetExceeded
from dmdl.plants.sim import SimBackend


def test_double_integrator_is_exact_under_held_input():
    # theta'' = u held: theta(t) = theta0 + v0 t + u t^2 / 2, exactly (a polynomial of degree 2)
    p = load("double_integrator")
    si = SampleIntegrator(p.rhs())
    x = np.array([0.3, -0.2])
    t = 0.0
    for u in [1.0, -0.5, 0.25, 0.0, 0.7]:
        x = si.advance(t, x, t + 0.1, np.array([u]))
        t += 0.1
    # by hand: piecewise quadratic
    th, v = 0.3, -0.2
    for u in [1.0, -0.5, 0.25, 0.0, 0.7]:
        th, v = th + v * 0.1 + u * 0.005, v + u * 0.1
    assert x == pytest.approx([th, v], abs=1e-13)


def test_damped_pendulum_matches_a_tight_reference():
    p = load("pendulum")
    si = SampleIntegrator(p.rhs(), rtol=1e-10, atol=1e-12)
    x0 = np.array([2.5, 0.0])
    x = x0.copy()
    for k in range(200):  # 200 samples at 50 Hz, u = 0.3 held
        x = si.advance(k / 50, x, (k + 1) / 50, np.array([0.3]))
    ref = solve_ivp(lambda t, y: p.f(y, 0.3), (0, 4), x0, method="DOP853", rtol=1e-13, atol=1e-14)
    assert x == pytest.approx(ref.y[:, -1], abs=1e-8)


def test_dense_output_is_accurate_inside_the_interval():
    p = load("pendulum")
    si = SampleIntegrator(p.rhs(), rtol=1e-10, atol=1e-12)
    x0 = np.array([1.0, 0.5])
    si.advance(0.0, x0, 0.2, np.array([0.0]), keep=True)
    dense = si.dense(np.array([0.0]))
    ref = solve_ivp(lambda t, y: p.f(y, 0.0), (0, 0.2), x0, method="DOP853", rtol=1e-13, atol=1e-14,
                    dense_output=True)
    for t in np.linspace(0.0, 0.2, 11):
        assert dense(t) == pytest.approx(ref.sol(t), abs=1e-8)


def test_simulated_backend_saturates_and_faults_on_divergence():
    p = load("double_integrator", u_max=2.0)
    sim = SimBackend(p, 10.0)
    sim.start(np.zeros(2))
    _, x = sim.step(np.array([100.0]))  # held at the bound 2, for 0.1 s
    assert x == pytest.approx([0.01, 0.2], abs=1e-12)
    blow = SimBackend(load("double_integrator", u_max=1e9), 1.0, divergence=1e3)
    blow.start(np.zeros(2))
    with pytest.raises(PlantFault, match="diverged"):
        blow.step(np.array([1e8]))


def test_measurement_noise_is_seeded():
    p = load("pendulum")
    a = SimBackend(p, 50, noise=0.1, seed=4)
    b = SimBackend(p, 50, noise=0.1, seed=4)
    xa = [a.start(np.zeros(2))[1]] + [a.step(np.zeros(1))[1] for _ in range(5)]
    xb = [b.start(np.zeros(2))[1]] + [b.step(np.zeros(1))[1] for _ in range(5)]
    assert np.array_equal(np.array(xa), np.array(xb))
    assert not np.allclose(xa[1], a.x)  # the measurement differs from the true state


def test_step_count_is_about_one_per_sample_at_control_rates():
    # the point of carrying the step size across samples (see the module docstring)
    p = load("rotary_pendulum")
    si = SampleIntegrator(p.rhs())
    x = np.array([0.0, 0.0, math.pi - 0.3, 0.0])
    for k in range(120):
        x = si.advance(k / 60, x, (k + 1) / 60, np.zeros(1))
    assert si.n_evals <= 120 * 13 * 1.5


# -- a stiff plant faults instead of stalling the run ---------------------------------------


def _integrators(p, **kw):
    out = [SampleIntegrator(p.rhs(), **kw)]
    native = NativeIntegrator.for_plant(p, **kw)
    if native is not None:  # the compiled core, where it is built
        out.append(native)
    return out


@pytest.mark.parametrize("kind", [0, 1])
def test_a_stiff_plant_exceeds_the_step_budget(kind):
    # xddot = -1e9 xdot - sin x: an explicit step must stay below ~3e-9 s, so one 5 ms sample
    # needs over a million steps; the budget stops it after max_steps attempts
    p = load("pendulum", damping=1e9)
    integs = _integrators(p, max_steps=200)
    if kind >= len(integs):
        pytest.skip("the compiled core is not built")
    integ = integs[kind]
    with pytest.raises(StepBudgetExceeded, match="more than 200 steps in one sample interval") as e:
        integ.advance(0.0, np.array([0.5, 0.0]), 0.005, np.zeros(1))
    assert e.value.max_steps == 200 and 0.0 <= e.value.t < 0.005
    assert isinstance(e.value, PlantFault)
    # the same plant at a mild damping takes a handful of steps under the same budget
    for mild in _integrators(load("pendulum", damping=0.3), max_steps=200):
        mild.advance(0.0, np.array([0.5, 0.0]), 0.005, np.zeros(1))


def test_the_default_budget_is_far_above_what_the_catalogue_needs():
    # scripts/*.chor take 1 to 5 steps per sample (measured); the budget is 1000 times more
    assert MAX_STEPS_PER_SAMPLE >= 1000 * 5
    with pytest.raises(ValueError, match="max_steps"):
        SampleIntegrator(load("pendulum").rhs(), max_steps=0)


@pytest.mark.parametrize("native", [True, False])
def test_the_backend_names_the_stiffness_when_the_budget_runs_out(native):
    p = load("pendulum", damping=1e9)
    try:
        sim = SimBackend(p, 200, native=native, max_steps=300)
    except ValueError:
        pytest.skip("the compiled core is not built")
    sim.start(np.array([0.5, 0.0]))
    with pytest.raises(PlantFault, match=r"pendulum\(damping = 1e\+09\) is too stiff to simulate") as e:
        sim.step(np.zeros(1))
    msg = str(e.value)
    assert "more than 300 integration steps" in msg and "|lambda| = 1e+09 1/s" in msg and "5 ms" in msg
    assert sim.t == 0.0 and sim.x.tolist() == [0.5, 0.0]  # a fault leaves the plant where it was


def test_the_checked_in_dop853_tableau_is_scipys_bit_for_bit():
    # dmdl.plants._dop853 is a copy (so that integrating imports no scipy): it must stay exact
    from scipy.integrate import DOP853

    from dmdl.plants import _dop853 as table

    ns = DOP853.n_stages
    assert table.N_STAGES == ns and table.ERROR_ESTIMATOR_ORDER == DOP853.error_estimator_order
    for mine, theirs in [(table.A, DOP853.A[:ns, :ns]), (table.B, DOP853.B), (table.C, DOP853.C[:ns]),
                         (table.E3, DOP853.E3), (table.E5, DOP853.E5), (table.D, DOP853.D),
                         (table.A_EXTRA, DOP853.A_EXTRA), (table.C_EXTRA, DOP853.C_EXTRA)]:
        assert mine.dtype == theirs.dtype and mine.shape == theirs.shape
        assert mine.tobytes() == np.ascontiguousarray(theirs).tobytes()
