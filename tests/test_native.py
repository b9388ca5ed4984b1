"""The compiled core (dmdl.plants._native) against the pure-Python integrator and models.

The C vector fields must equal the Python ones; the C integrator and :class:`SampleIntegrator`
must each agree with an independent reference (a tight ``solve_ivp``) at the tolerance their
``rtol``/``atol`` justify, take about as many steps, and fault with the same messages; the
simulated backend picks the compiled path by itself and ``DMDL_NATIVE=0`` turns it off.

Nothing here compares the two integrators to their last digits.  They are not bit-identical,
and cannot be made so on every machine: the error estimate of a DOP853 step cancels to about
1e-10 of its terms, so the order of a sum (the BLAS kernel numpy picks at run time: SkylakeX,
Haswell, ...; against the C loop) moves each chosen step size in its sixth to ninth digit, and
may flip the acceptance of a step whose error ratio is within ~1e-6 of 1.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import solve_continuous_are

from dmdl.errors import PlantFault
from dmdl.plants import load, names
from dmdl.plants.base import Plant
from dmdl.plants.integrate import (
    STATUS_DIVERGED,
    STATUS_ERROR_NOT_FINITE,
    STATUS_OK,
    STATUS_STATE_NOT_FINITE,
    STATUS_STEP_BUDGET,
    STATUS_STEP_UNDERFLOW,
    NativeIntegrator,
    SampleIntegrator,
    native_model,
)
from dmdl.plants.kinematic import DoubleIntegrator
from dmdl.plants.sim import SimBackend
from conftest import ROOT
from trig_reference import SCALAR_MATH_DMDL

_native = pytest.importorskip("dmdl.plants._native", reason="the C extension is not built")

PLANTS = names()


def random_states(plant: Plant, rng: np.random.Generator, count: int) -> np.ndarray:
    """States spread over several turns of every angle, moderate rates and positions."""
    x = rng.normal(0.0, 2.0, (count, plant.n_states))
    x[:, plant.angle_mask] = rng.uniform(-3 * math.pi, 3 * math.pi, (count, int(plant.angle_mask.sum())))
    return x


def c_rhs(plant: Plant, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    spec = native_model(plant)
    out = np.empty(plant.n_states)
    _native.rhs(spec.model_id, spec.params, np.ascontiguousarray(x, dtype=float),
                np.ascontiguousarray(u, dtype=float), out)
    return out


PENDULUM = _native.MODELS["dmdl.plants.pendulum:DampedPendulum"][0]


# -- the tables agree ----------------------------------------------------------------------


def test_model_table_and_status_codes_match_the_extension():
    from dmdl.plants.codegen import model_key

    # one compiled model per definition in the catalogue, ids 0..N-1, with its constants' names
    keys = {model_key(type(load(n))): load(n) for n in PLANTS}
    assert sorted(_native.MODELS) == sorted(keys)
    assert sorted(v[0] for v in _native.MODELS.values()) == list(range(len(keys)))
    for key, (_, n, m, n_params, constants) in _native.MODELS.items():
        p = keys[key]
        assert (n, m, n_params, constants.split()) == (p.n_states, p.n_inputs, len(p.constants()), list(p.constants()))
    assert (STATUS_OK, STATUS_ERROR_NOT_FINITE, STATUS_STEP_UNDERFLOW, STATUS_STATE_NOT_FINITE, STATUS_DIVERGED,
            STATUS_STEP_BUDGET) == (
        _native.STATUS_OK, _native.STATUS_ERROR_NOT_FINITE, _native.STATUS_STEP_UNDERFLOW,
        _native.STATUS_STATE_NOT_FINITE, _native.STATUS_DIVERGED, _native.STATUS_STEP_BUDGET)


@pytest.mark.parametrize("name", PLANTS)
def test_every_catalogue_plant_has_a_native_model_of_its_size(name):
    p = load(name)
    spec = native_model(p)
    assert spec is not None
    (entry,) = [v for v in _native.MODELS.values() if v[0] == spec.model_id]
    assert entry[1:4] == (p.n_states, p.n_inputs, len(spec.params))
    assert spec.params == tuple(p.constants().values()) and spec.origin == "catalogue"
    assert SimBackend(p, 50).integrator_kind == "native"


# -- the vector fields ---------------------------------------------------------------------


@pytest.mark.parametrize("name", PLANTS)
def test_c_vector_field_equals_the_python_one(name):
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    # also away from the defaults, so a parameter read from the wrong slot shows
    plants = [load(name)]
    if load(name).params:
        plants.append(load(name, **{k: v * rng.uniform(0.8, 1.25) for k, v in load(name).params.items()}))
    for p in plants:
        X = random_states(p, rng, 300)
        U = rng.uniform(-2.0, 2.0, (300, p.n_inputs)) * p.u_max
        fast, batched = p.rhs(), p.f(X, U)
        eqs = type(p).equations
        for x, u, fb in zip(X, U, batched):
            c = c_rhs(p, x, u)
            # the C is the scalar path traced operation for operation, built without fused
            # multiply-adds, with dmdl's own sine and cosine (dmdl_math.h): the same bits as the
            # equations evaluated in Python floats with that sine and cosine
            ref = np.array(eqs(x.tolist(), u.tolist(), p._k, SCALAR_MATH_DMDL), dtype=float)
            assert c.tobytes() == ref.tobytes(), (x, u, c, ref)
            # and within rounding of the integrator's Python hot path (_f1, math's sin and cos)
            scale = 1e-13 * (1.0 + np.max(np.abs(fb)))
            np.testing.assert_allclose(c, fast(x, u), rtol=1e-13, atol=scale)
            np.testing.assert_allclose(c, fb, rtol=1e-12, atol=1e-12 * (1.0 + np.max(np.abs(fb))))


def test_two_link_centrifugal_terms_are_the_rotary_models_only():
    rot, cart = load("rotary_double_pendulum"), load("cart_double_pendulum")
    assert native_model(rot).model_id != native_model(cart).model_id  # one definition each
    x = np.array([0.1, 3.0, 0.4, -0.2, 2.5, 0.7])  # theta1_dot = 3: the w1^2 terms matter
    u = np.array([1.5])
    for p in (rot, cart):
        np.testing.assert_allclose(c_rhs(p, x, u), p.f(x, u), rtol=1e-12, atol=1e-12)


def test_rhs_checks_its_arguments():
    out = np.empty(2)
    with pytest.raises(ValueError, match="unknown native model"):
        _native.rhs(99, (), np.zeros(2), np.zeros(1), out)
    with pytest.raises(ValueError, match="takes 1 parameters"):
        _native.rhs(PENDULUM, (), np.zeros(2), np.zeros(1), out)
    with pytest.raises(TypeError, match="float64"):
        _native.rhs(PENDULUM, (1.0,), np.zeros(2, dtype=np.float32), np.zeros(1), out)
    with pytest.raises(TypeError, match="expected 2 float64 values"):
        _native.rhs(PENDULUM, (1.0,), np.zeros(3), np.zeros(1), out)
    with pytest.raises(TypeError, match="writable"):
        _native.rhs(PENDULUM, (1.0,), np.zeros(2), np.zeros(1), bytes(16))
    with pytest.raises(ValueError, match="2 states and 1 inputs"):
        _native.Integrator(PENDULUM, (1.0,), 4, 1)


# -- the integrator ------------------------------------------------------------------------


def lqr_gain(p: Plant, eq: str) -> np.ndarray:
    A, B = p.linearize(eq)
    P = solve_continuous_are(A, B, np.eye(p.n_states), np.eye(p.n_inputs))
    return np.linalg.solve(np.eye(p.n_inputs), B.T @ P)


def input_law(name: str):
    """A closed-loop-ish input for each plant, as ``(x0, rate, law, feedback)``: LQR at an
    unstable equilibrium where one is meaningful, a sinusoid around a stable one otherwise.

    A feedback law is applied to each integrator's own state: fed the same inputs, two
    integrations near an unstable equilibrium would drift apart at its unstable eigenvalue
    (a 1e-17 difference grows like exp(5.5 t) on the rotary pendulum), whatever the integrators.
    """
    p = load(name)
    rng = np.random.default_rng(7)
    if name in ("cart_pendulum", "rotary_pendulum", "rotary_double_pendulum", "cart_double_pendulum"):
        eq = "up" if "double" not in name else "up_up"
        K, xe = lqr_gain(p, eq), p.equilibrium(eq)
        x0 = xe + rng.normal(0.0, 0.02, p.n_states)
        return x0, 60.0, lambda k, x: np.clip(-K @ p.difference(x, xe), -p.u_max, p.u_max), True
    x0 = p.equilibrium(next(iter(p.equilibria))) + rng.normal(0.0, 0.2, p.n_states)
    amp = 0.3 * p.u_max
    return x0, 50.0, lambda k, x: amp * math.sin(0.9 * k / 50.0 + 0.3) * np.ones(p.n_inputs), False


def error_budget(integ, n_steps: int, x_scale: float) -> float:
    """The accumulated error that an integrator's tolerances justify after ``n_steps`` steps.

    The error control holds each accepted step's local error below ``atol + rtol * |x|`` (the
    estimate's own norm; it overestimates DOP853's 8th-order error by orders of magnitude).
    On these runs errors do not grow (contracting closed loops, or a bounded input on a
    plant that is not driven away from its point within the run), so they at most add up.
    Measured on every catalogue plant: 1e-14 against the reference, where this allows ~1e-7.
    """
    return n_steps * (integ.atol + integ.rtol * x_scale)


def reference_advance(p: Plant, t0: float, x: np.ndarray, t1: float, u: np.ndarray) -> np.ndarray:
    """The independent reference: scipy's own DOP853 at tolerances 10^4 tighter than ours."""
    sol = solve_ivp(lambda t, y: p.f(y, u), (t0, t1), x, method="DOP853", rtol=1e-13, atol=1e-15)
    assert sol.success, sol.message
    return sol.y[:, -1]


def steps_close(a: int, b: int) -> bool:
    """Step counts of the two integrators: equal but for steps whose acceptance flipped."""
    return abs(a - b) <= max(2, 0.01 * max(a, b))


@pytest.mark.parametrize("name", PLANTS)
def test_native_and_python_advance_agree_with_a_tight_reference(name):
    p = load(name)
    x0, rate, law, _feedback = input_law(name)
    spec = native_model(p)
    model_id, params = spec.model_id, spec.params
    py = SampleIntegrator(p.rhs())
    na = NativeIntegrator(model_id, params, p.n_states, p.n_inputs)
    assert na.h is None and py.h is None
    # Each integration is closed with its own law (a feedback law on its own state): fed the
    # same inputs, runs near an unstable point drift apart at its unstable eigenvalue.
    xp, xn, xr = x0.copy(), x0.copy(), x0.copy()
    steps_p = steps_n = 0
    for k in range(300):
        t0, t1 = k / rate, (k + 1) / rate
        xr = reference_advance(p, t0, xr, t1, law(k, xr))
        xp = py.advance(t0, xp, t1, law(k, xp), keep=True)
        xn = na.advance(t0, xn, t1, law(k, xn), keep=True)
        steps_p, steps_n = steps_p + len(py.steps), steps_n + len(na.steps)
        scale = 1.0 + float(np.max(np.abs(xr)))
        tol = error_budget(py, max(steps_p, steps_n), scale)
        assert np.max(np.abs(xp - xr)) <= tol, (k, xp, xr)
        assert np.max(np.abs(xn - xr)) <= tol, (k, xn, xr)
        assert np.max(np.abs(xn - xp)) <= 2 * tol
    assert steps_close(steps_n, steps_p), (steps_n, steps_p)
    assert steps_close(na.n_evals // 12, py.n_evals // 12)  # 12 evaluations per step
    assert np.all(np.isfinite(xp)) and np.max(np.abs(xp)) < 1e3


def test_step_size_is_carried_and_settable():
    p = load("rotary_double_pendulum")
    spec = native_model(p)
    model_id, params = spec.model_id, spec.params
    py = SampleIntegrator(p.rhs(), rtol=1e-10, atol=1e-12, max_step=0.004)
    na = NativeIntegrator(model_id, params, 6, 1, rtol=1e-10, atol=1e-12, max_step=0.004)
    x = p.equilibrium("down_down") + 0.3
    xp = py.advance(0.0, x, 0.02, np.array([2.0]), keep=True)
    xn = na.advance(0.0, x, 0.02, np.array([2.0]), keep=True)
    # the step size carried to the next interval: within max_step, and the same up to the
    # ~1e-6 that the cancelling error estimate leaves to the order of its sums
    assert 0 < na.h <= 0.004 and 0 < py.h <= 0.004
    assert na.h == pytest.approx(py.h, rel=1e-4)
    assert len(na.steps) >= 5 and len(py.steps) >= 5  # max_step bounds the steps
    assert steps_close(len(na.steps), len(py.steps))
    # an imposed step size is used as is (no new starting step)
    py.h = na.h = 1e-3
    xr = reference_advance(p, 0.02, reference_advance(p, 0.0, x, 0.02, np.array([2.0])), 0.04, np.array([-1.0]))
    xp = py.advance(0.02, xp, 0.04, np.array([-1.0]))
    xn = na.advance(0.02, xn, 0.04, np.array([-1.0]))
    tol = error_budget(py, 40, 1.0 + np.max(np.abs(xr)))  # 20 steps of <= 1e-3 per interval
    np.testing.assert_allclose(xp, xr, rtol=0, atol=tol)
    np.testing.assert_allclose(xn, xr, rtol=0, atol=tol)
    assert na.h == pytest.approx(py.h, rel=1e-4)
    na.h = None
    assert na.h is None
    assert na.steps == []  # keep=False keeps nothing


def test_an_imposed_step_size_is_the_first_step():
    # the first step of the next interval is the imposed size exactly (not a new starting step);
    # a double integrator with u held is a quadratic in t, which DOP853 integrates exactly
    p = load("double_integrator")
    for integ in (NativeIntegrator.for_plant(p), SampleIntegrator(p.rhs())):
        integ.h = 1e-4
        x = integ.advance(0.0, np.array([0.0, 0.0]), 0.5, np.array([1.0]), keep=True)
        assert x == pytest.approx([0.125, 0.5], abs=1e-14)
        assert integ.steps[0].t == 1e-4 and integ.steps[1].t_old == 1e-4


@pytest.mark.parametrize("native", [True, False])
def test_an_empty_first_interval_learns_no_step_size(native):
    # t1 == t0 first used to set h = 0, and the next interval then never advanced
    p = load("pendulum")
    integ = NativeIntegrator.for_plant(p) if native else SampleIntegrator(p.rhs())
    x = np.array([1.0, 0.0])
    np.testing.assert_array_equal(integ.advance(0.0, x, 0.0, np.zeros(1), keep=True), x)
    assert integ.h is None and integ.steps == []
    x1 = integ.advance(0.0, x, 0.02, np.zeros(1))
    assert integ.h > 0 and not np.array_equal(x1, x)


def test_native_integrator_attributes_mirror_the_python_one():
    p = load("pendulum")
    na = NativeIntegrator.for_plant(p, rtol=1e-8, atol=1e-10, max_step=0.5)
    assert (na.rtol, na.atol, na.max_step) == (1e-8, 1e-10, 0.5)
    na.rtol = 1e-7
    assert na.rtol == 1e-7
    na.n_evals = 0
    na.advance(0.0, np.array([1.0, 0.0]), 0.1, np.zeros(1))
    assert na.n_evals % 12 == 1
    np.testing.assert_array_equal(na.rhs(np.array([1.0, 2.0]), np.array([0.5])), p.f([1.0, 2.0], 0.5))
    # the input array is read, not kept or modified; y0 may be the output's twin
    y = np.array([1.0, 0.0])
    y1 = na.advance(0.1, y, 0.2, np.zeros(1))
    assert y.tolist() == [1.0, 0.0] and y1 is not y


def test_dense_output_from_native_kept_steps_matches_a_tight_reference():
    p = load("pendulum")
    spec = native_model(p)
    model_id, params = spec.model_id, spec.params
    py = SampleIntegrator(p.rhs(), rtol=1e-10, atol=1e-12)
    na = NativeIntegrator(model_id, params, 2, 1, rtol=1e-10, atol=1e-12)
    x0, u = np.array([1.0, 0.5]), np.array([0.3])
    py.advance(0.0, x0, 0.3, u, keep=True)
    na.advance(0.0, x0, 0.3, u, keep=True)
    assert len(na.steps) > 1 and steps_close(len(na.steps), len(py.steps))
    # The kept steps tile the interval.  Their inner boundaries are not compared across the two
    # integrators: the step sizes agree only to ~1e-6 relative (module docstring), which moves a
    # boundary by ~1e-7 s, so the same instant may fall in different steps of the two.
    for integ in (na, py):
        assert integ.steps[0].t_old == 0.0 and integ.steps[-1].t == 0.3
        assert all(a.t == b.t_old for a, b in zip(integ.steps, integ.steps[1:]))
    ref = solve_ivp(lambda t, y: p.f(y, u), (0.0, 0.3), x0, method="DOP853", rtol=1e-13, atol=1e-15,
                    dense_output=True)
    # the 7th-order interpolant's error is of the order of the step's local error (Hairer,
    # Norsett & Wanner II.6); three steps of at most atol + rtol |x| each: 1e-9 allows for both
    tol = error_budget(py, 10, 1.0 + np.max(np.abs(ref.y)))
    dn, dp = na.dense(u), py.dense(u)
    for t in np.linspace(0.0, 0.3, 31):
        np.testing.assert_allclose(dn(t), ref.sol(t), rtol=0, atol=tol)
        np.testing.assert_allclose(dp(t), ref.sol(t), rtol=0, atol=tol)
    for integ in (na, py):
        np.testing.assert_allclose(integ.steps[-1].y, ref.y[:, -1], rtol=0, atol=tol)
    # rebuilt from the C records on first access, then cached until the next call
    assert na.steps is na.steps


# -- the simulated backend -----------------------------------------------------------------


@pytest.mark.parametrize("name", ["rotary_pendulum", "rotary_double_pendulum", "ball_beam_cart", "torus"])
def test_backend_native_and_python_agree_sample_by_sample(name):
    x0, rate, law, feedback = input_law(name)
    p = load(name)
    a = SimBackend(p, rate, native=True)
    b = SimBackend(p, rate, native=False)
    assert (a.integrator_kind, b.integrator_kind) == ("native", "python")
    xa, xb = a.start(x0)[1], b.start(x0)[1]
    xr = x0.copy()
    steps_a = steps_b = 0
    for k in range(300):
        ta, xa = a.step(law(k, xa) if feedback else law(k, xb))
        tb, xb = b.step(law(k, xb))
        ur = np.clip(law(k, xr), -p.u_max, p.u_max)  # the backends saturate; so must the reference
        assert ta == tb and ta == pytest.approx((k + 1) / rate, abs=1e-12)
        xr_prev, xr = xr, reference_advance(p, k / rate, xr, ta, ur)
        steps_a, steps_b = steps_a + len(a.integrator.steps), steps_b + len(b.integrator.steps)
        tol = error_budget(b.integrator, max(steps_a, steps_b), 1.0 + np.max(np.abs(xr)))
        assert np.max(np.abs(xa - xr)) <= tol and np.max(np.abs(xb - xr)) <= tol, (k, xa, xb, xr)
    assert steps_close(steps_a, steps_b)
    # the dense output inside the last interval, against the reference run to that instant
    t = a.t - 0.5 / rate
    x_mid = reference_advance(p, 299 / rate, xr_prev, t, ur)  # same start instant as the run
    for sim in (a, b):
        np.testing.assert_allclose(sim.dense()(t), x_mid, rtol=0, atol=tol)


def test_backend_saturates_like_an_explicitly_clipped_python_run():
    p = load("rotary_pendulum")  # u_max = 20
    sim = SimBackend(p, 60)
    assert sim.integrator_kind == "native"
    x = np.array([0.0, 0.0, math.pi - 0.3, 0.0])
    sim.start(x)
    steps = 0
    for k, u in enumerate([55.0, -80.0, 12.0, 1e6, -20.0, np.inf]):
        _, xs = sim.step(np.array([u]))
        x = reference_advance(p, k / 60, x, (k + 1) / 60, np.array([float(np.clip(u, -20.0, 20.0))]))
        steps += len(sim.integrator.steps)
        # unsaturated, one sample of 55 rad/s^2 instead of 20 moves theta1_dot by 0.58 rad/s
        np.testing.assert_allclose(xs, x, rtol=0, atol=error_budget(sim.integrator, steps, 1 + np.max(np.abs(x))))
        assert sim.integrator.last_u.tolist() == [float(np.clip(u, -20.0, 20.0))]
    # a bound given to the backend, and one reassigned afterwards
    sim = SimBackend(p, 60, u_max=5.0)
    sim.start(np.zeros(4))
    sim.step(np.array([9.0]))
    assert sim.integrator.last_u.tolist() == [5.0]
    sim.u_max = np.array([2.0])
    sim.step(np.array([9.0]))
    assert sim.integrator.last_u.tolist() == [2.0]
    # the torus clips each input to its own bound
    tor = SimBackend(load("torus", u_max=[1.0, 3.0]), 10)
    tor.start(np.zeros(2))
    _, xt = tor.step(np.array([5.0, -5.0]))
    np.testing.assert_allclose(xt, [0.1, -0.3], atol=1e-14)


def test_backend_accepts_inputs_that_are_not_float64_arrays():
    p = load("pendulum")
    x_ref = reference_advance(p, 0.0, np.array([0.2, 0.0]), 0.02, np.array([0.5]))
    for native in (True, False):
        got = []
        for u in (0.5, [0.5], np.array([0.5], dtype=np.float32), np.array([[0.5]]), np.array([1, 0.5])[1:]):
            s = SimBackend(p, 50, native=native)
            s.start(np.array([0.2, 0.0]))
            got.append(s.step(u)[1])
            np.testing.assert_allclose(got[-1], x_ref, rtol=0, atol=error_budget(s.integrator, 10, 1.0))
        # every form is the same input 0.5 (exact in float32 too), so one path gives one result
        assert all(g.tolist() == got[0].tolist() for g in got)
    for native in (True, False):
        s = SimBackend(p, 50, native=native)
        s.start(np.zeros(2))
        with pytest.raises(ValueError):
            s.step(np.zeros(3))


def fault_of(native: bool, setup) -> str:
    sim = setup(native)
    with pytest.raises(PlantFault) as e:
        sim.step(np.zeros(sim.plant.n_inputs))
    return str(e.value)


def _nan_state(native):
    s = SimBackend(load("pendulum"), 50, native=native)
    s.start(np.zeros(2))
    s.step(np.ones(1))
    s.rewind(s.t, np.array([np.nan, 0.0]))
    return s


def _nan_start(native):
    s = SimBackend(load("rotary_pendulum"), 50, native=native)
    s.start(np.array([0.0, np.nan, 0.0, 0.0]))
    return s


def _infinite_state(native):
    # the position is infinite but the rates are not: the step is accepted, the state is not
    s = SimBackend(load("double_integrator"), 50, native=native)
    s.start(np.zeros(2))
    s.step(np.ones(1))
    s.rewind(s.t, np.array([np.inf, 0.0]))
    return s


def _infinite_angle(native):
    # math.sin(inf) raises in the Python model's fast path; both paths must report a fault
    s = SimBackend(load("rotary_pendulum"), 50, native=native)
    s.start(np.zeros(4))
    s.step(np.ones(1))
    s.rewind(s.t, np.array([0.0, 0.0, np.inf, 0.0]))
    return s


def _underflow(native):
    # a tolerance far below rounding: every step is rejected until the step size underflows
    s = SimBackend(load("pendulum"), 50, rtol=0.0, atol=1e-140, native=native)
    s.start(np.array([1.0, 0.0]))
    return s


@pytest.mark.parametrize("setup, message", [
    (_nan_state, r"^integration failed near t = 0\.02 s: the state is not finite$"),
    (_nan_start, r"^integration failed near t = 0 s: the state is not finite$"),
    (_infinite_state, r"^the simulated state is not finite at t = 0\.0400 s$"),
    (_infinite_angle, r"^integration failed near t = 0\.02 s: the state is not finite$"),
    (_underflow, r"^integration step size underflow at t = 0 s \(stiff or divergent state\)$"),
])
def test_each_fault_has_the_python_message(setup, message):
    native, python = fault_of(True, setup), fault_of(False, setup)
    assert native == python
    assert re.match(message, native), native


def test_divergence_faults_with_the_python_message():
    for native in (True, False):
        blow = SimBackend(load("double_integrator", u_max=1e9), 1.0, divergence=1e3, native=native)
        blow.start(np.zeros(2))
        with pytest.raises(PlantFault, match=r"^the simulated state diverged \(\|x\| > 1000\) at t = 1\.0000 s$"):
            blow.step(np.array([1e8]))
        assert blow.t == 0.0 and blow.x.tolist() == [0.0, 0.0]  # a fault leaves the plant where it was
    # a bound reassigned on the backend reaches the compiled check
    sim = SimBackend(load("double_integrator"), 1.0)
    sim.start(np.zeros(2))
    sim.divergence = 0.1
    with pytest.raises(PlantFault, match=r"\|x\| > 0\.1\)"):
        sim.step(np.ones(1))


def test_sample_status_codes_directly():
    p = load("double_integrator", u_max=1e9)
    na = NativeIntegrator.for_plant(p, u_max=p.u_max, divergence=1e3)
    out = np.full(2, -7.0)
    assert na.sample(0.0, 1.0, np.zeros(2), np.array([1e8]), out) == STATUS_DIVERGED
    assert out.tolist() == [-7.0, -7.0]  # written on success only
    assert na.sample(0.0, 1.0, np.zeros(2), np.array([1.0]), out) == STATUS_OK
    assert out.tolist() == pytest.approx([0.5, 1.0], abs=1e-14)
    assert na.sample(1.0, 2.0, np.array([np.inf, 0.0]), np.zeros(1), out) == STATUS_STATE_NOT_FINITE
    assert na.sample(1.0, 2.0, np.array([0.0, np.nan]), np.zeros(1), out) == STATUS_ERROR_NOT_FINITE
    with pytest.raises(ValueError, match="not an integration fault"):
        na.fault(STATUS_DIVERGED)


# -- choosing the integrator ---------------------------------------------------------------


def test_dmdl_native_0_gives_the_python_path(monkeypatch):
    p = load("rotary_pendulum")
    monkeypatch.setenv("DMDL_NATIVE", "0")
    sim = SimBackend(p, 60)
    assert sim.integrator_kind == "python" and isinstance(sim.integrator, SampleIntegrator)
    assert SimBackend(p, 60, native=True).integrator_kind == "native"  # explicit wins
    monkeypatch.setenv("DMDL_NATIVE", "1")
    assert SimBackend(p, 60).integrator_kind == "native"
    monkeypatch.delenv("DMDL_NATIVE")
    assert SimBackend(p, 60).integrator_kind == "native"


def test_a_plant_without_a_c_model_uses_python():
    class Drift(Plant):
        name = "drift"
        state_names = ("x",)

        def _f(self, x, u):
            return u[:, :1] - x

    class Heavier(DoubleIntegrator):  # overrides the dynamics below the class with the C model
        def _f(self, x, u):
            return np.stack([x[:, 1], 2.0 * u[:, 0]], axis=1)

    for plant in (Drift(), Heavier()):
        assert native_model(plant) is None
        sim = SimBackend(plant, 50)
        assert sim.integrator_kind == "python"
        with pytest.raises(ValueError, match="no C model"):
            SimBackend(plant, 50, native=True)
    # a subclass that only changes data keeps its C model
    class Stiffer(DoubleIntegrator):
        default_u_max = (3.0,)

    assert SimBackend(Stiffer(), 50).integrator_kind == "native"


def test_executor_runs_match_between_the_two_paths():
    from dmdl.automaton.executor import Executor
    from dmdl.checker import check_file

    from conftest import SCRIPTS

    results = []
    for native in (True, False):
        plan = check_file(SCRIPTS / "swingup.chor").plan
        backend = SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max, native=native)
        results.append(Executor(plan, backend, continuous=True).run())
    a, b = results
    assert a.status == b.status == "completed"
    assert [(t["from"], t["to"], t["guard"]) for t in a.transitions] == \
           [(t["from"], t["to"], t["guard"]) for t in b.transitions]
    for ta, tb in zip(a.transitions, b.transitions):
        assert ta["t"] == pytest.approx(tb["t"], abs=1e-9)
        assert ta.get("t_located", 0.0) == pytest.approx(tb.get("t_located", 0.0), abs=1e-7)
    assert any("t_located" in t for t in a.transitions)
    for k in a.final_state:
        assert a.final_state[k] == pytest.approx(b.final_state[k], abs=1e-7)


def test_without_the_extension_everything_runs_on_python():
    import subprocess
    import sys

    probe = (
        "import sys; sys.modules['dmdl.plants._native'] = None\n"  # as if it were not built
        "import numpy as np\n"
        "from dmdl.plants import load\n"
        "from dmdl.plants.integrate import native_available\n"
        "from dmdl.plants.sim import SimBackend\n"
        "s = SimBackend(load('rotary_pendulum'), 60)\n"
        "s.start(np.array([0.0, 0.0, 3.0, 0.0])); s.step(np.ones(1))\n"
        "print(native_available(), s.integrator_kind)\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "python"]


@pytest.mark.parametrize("native", [True, False])
def test_a_state_decaying_to_rest_never_makes_the_error_norm_0_over_0(native):
    """A hold at a stable point decays the state towards 0 until every error term of the
    embedded pair is subnormal and ``(e5 + 0.01 e3) n`` underflows to 0: the norm must then
    be 0 (scipy takes the denominator as 1), not 0/0. Before the fix, a pendulum held at down
    from x = 0.1 faulted "error not finite" at t = 446 s on both paths."""
    p = load("pendulum")
    k = np.array([2.0, 1.5])  # u = -k x: a stable hold at down
    s = SimBackend(p, 20.0, native=native)
    _, x = s.start(np.array([0.1, 0.0]))
    for _ in range(20 * 600):  # 600 s of simulated time
        _, x = s.step(np.array([-float(k @ x)]))
    assert np.all(np.isfinite(x)) and np.max(np.abs(x)) < 1e-100


def test_sample_batch_is_sample_row_by_row_with_its_own_step_size_and_constants():
    # the batch engine's call (dmdl verify): each row is its own integrator, the same bits as
    # sample() on a fresh integrator of that row's constants, and the object's own state is kept
    from dmdl.plants.integrate import NativeIntegrator, native_model
    from dmdl.plants.rotary import RotaryPendulum

    rng = np.random.default_rng(3)
    plants = [RotaryPendulum(m2l2=0.109 * f) for f in (0.9, 1.0, 1.1)]
    P = np.array([native_model(p).params for p in plants])
    Y = rng.normal(0, 0.3, (3, 4))
    U = rng.normal(0, 3, (3, 1))
    it = NativeIntegrator.for_plant(plants[1], u_max=[20.0], divergence=1e6)
    h = np.full(3, np.nan)
    for step in range(5):
        out, st, ft = np.empty_like(Y), np.zeros(3, dtype=np.int64), np.zeros(3)
        it._c.sample_batch(step / 60, (step + 1) / 60, Y, U, out, h, st, ft, P)
        assert (st == 0).all() and np.isfinite(h).all()
        Y = out
    # the reference: the same draws, one integrator per row
    rng = np.random.default_rng(3)
    Y0, U0 = rng.normal(0, 0.3, (3, 4)), rng.normal(0, 3, (3, 1))
    for r, p in enumerate(plants):
        one = NativeIntegrator.for_plant(p, u_max=[20.0], divergence=1e6)
        y = Y0[r].copy()
        for step in range(5):
            o = np.empty(4)
            assert one.sample(step / 60, (step + 1) / 60, y, U0[r], o) == 0
            y = o
        assert np.array_equal(y, Y[r])
        assert one.h == h[r]
    assert it.h is None  # the batch left the object's own step size alone
    with pytest.raises(TypeError, match="STATUS"):
        it._c.sample_batch(0.0, 0.1, Y, U, np.empty_like(Y), h, np.zeros(3), np.zeros(3), P)
    with pytest.raises(TypeError, match="PARAMS"):
        it._c.sample_batch(0.0, 0.1, Y, U, np.empty_like(Y), h, np.zeros(3, dtype=np.int64), np.zeros(3), P[:2])


LANE_MODELS = ["pendulum", "torus", "rotary_pendulum", "rotary_double_pendulum", "cart_double_pendulum"]


def lanes_trace(module, name: str, lanes: int) -> tuple:
    """Eight samples of 37 rows of catalogue plant ``name`` through ``module``'s (a build of
    dmdl.plants._native) sample_batch, 8 rows at a time (``lanes=1``) or row by row (0): rows
    that need different step counts, start without a step size, carry their own constants and
    fault (budget, diverged).  Returns every sample's outputs, statuses, fault times and step
    sizes, and the evaluations counted, the last fault time and the last input kept."""
    from dmdl.plants.integrate import native_model

    plant = load(name)
    spec = native_model(plant)
    assert spec is not None
    n, m = plant.n_states, plant.n_inputs
    rng = np.random.default_rng(7)
    N = 37  # four whole blocks of 8 and a part of one
    base = np.array(spec.params, dtype=float)
    P = base * rng.uniform(0.9, 1.1, (N, base.size)) if base.size else None
    Y0 = rng.normal(0, 0.5, (N, n))
    Y0[3] *= 50  # a row that needs many steps
    Y0[11] *= 1e4  # a row beyond the divergence bound
    U0 = rng.normal(0, 5, (N, m))
    it = module.Integrator(spec.model_id, tuple(spec.params), n, m, 1e-9, 1e-11, math.inf, [20.0] * m, 1e3, 40, 0)
    it.lanes = lanes
    h = np.full(N, np.nan)
    h[::4] = 0.005  # some rows carry a step size in
    Y, trace = Y0.copy(), []
    for step in range(8):
        out, st, ft = np.full((N, n), -7.0), np.zeros(N, dtype=np.int64), np.zeros(N)
        it.sample_batch(step / 50, (step + 1) / 50, Y, U0, out, h, st, ft, P if step % 2 else None)
        trace.append((out.copy(), st.copy(), ft.copy(), h.copy()))
        Y = np.where((st == 0)[:, None], out, Y0)
    return trace, it.n_evals, it.fault_t, list(it.last_u)


def assert_same_trace(a: tuple, b: tuple) -> None:
    for sa, sb in zip(a[0], b[0]):
        for x, y in zip(sa, sb):
            assert np.array_equal(x, y, equal_nan=True)
    assert a[1] == b[1] and a[3] == b[3]  # evaluations counted, the last input kept
    assert np.array_equal(a[2], b[2], equal_nan=True)  # the integrator's last fault time


@pytest.mark.parametrize("name", LANE_MODELS)
def test_sample_batch_in_lanes_is_the_row_loop_bit_for_bit(name):
    # sample_batch integrates a catalogue model's rows DOP853_LANES at a time (dop853_sample_rows):
    # the row loop (lanes = 0) is the reference, to the bit
    rows, lanes = lanes_trace(_native, name, 0), lanes_trace(_native, name, 1)
    assert_same_trace(rows, lanes)
    statuses = np.concatenate([t[1] for t in rows[0]])
    assert (statuses == STATUS_OK).any() and (statuses != STATUS_OK).any()  # both kinds of rows ran


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


@pytest.mark.slow
def test_the_bits_do_not_depend_on_the_vector_instructions(tmp_path):
    # The 8-row code is compiled for AVX-512, AVX2 and plain x86-64 and chosen at load time
    # (DOP853_CLONES).  Each variant is built here on its own (-DDOP853_NO_CLONES and one -m
    # flag, setup.py's other flags) and must give the installed module's row-by-row bits.
    import importlib.util
    import platform
    import shutil
    import subprocess
    import sysconfig

    if platform.machine() not in ("x86_64", "AMD64") or shutil.which("gcc") is None:
        pytest.skip("the clones are built for x86-64 with gcc")
    flags = _cpu_flags()
    variants = {"x86-64": []}
    if "avx2" in flags:
        variants["avx2"] = ["-mavx2"]
    if "avx512f" in flags:
        variants["avx512f"] = ["-mavx512f"]
    src = ROOT / "dmdl" / "plants"
    inc = sysconfig.get_paths()["include"]
    suffix = sysconfig.get_config_var("EXT_SUFFIX")
    reference = {name: lanes_trace(_native, name, 0) for name in LANE_MODELS}
    for label, extra in variants.items():
        lib = tmp_path / label / f"_native{suffix}"
        lib.parent.mkdir()
        build = subprocess.run(
            ["gcc", "-O3", "-ffp-contract=off", "-DDOP853_NO_CLONES", *extra, "-shared", "-fPIC", "-I", inc,
             str(src / "_native.c"), str(src / "dop853.c"), "-lm", "-o", str(lib)],
            capture_output=True, text=True, timeout=300)
        assert build.returncode == 0, build.stderr
        spec = importlib.util.spec_from_file_location("dmdl.plants._native", lib)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        for name in LANE_MODELS:
            for lanes in (0, 1):
                assert_same_trace(reference[name], lanes_trace(module, name, lanes))


# -- the region guards' quadratic form ------------------------------------------------------


def _quadratic_reference(x: list[float], c: list[float], M: np.ndarray,
                         angles: tuple[int, ...]) -> tuple[float, list[float]]:
    # Python floats, in index order: the wrap is the single run's ((d + pi) % (2 pi) - pi)
    d = [xi - ci for xi, ci in zip(x, c)]
    for i in angles:
        d[i] = (d[i] + math.pi) % (2 * math.pi) - math.pi
    n = len(d)
    q = 0.0
    for j in range(n):
        p = float(M[j, 0]) * d[0]
        for i in range(1, n):
            p += float(M[j, i]) * d[i]
        q = p * d[0] if j == 0 else q + p * d[j]
    return q, d


@pytest.mark.parametrize("n, angles", [(2, (0,)), (4, (0, 2)), (6, (2, 4)), (7, (0, 6)), (3, ())])
def test_quadratic_is_the_guards_form_in_index_order(n, angles):
    from dmdl.automaton.vguards import _quadratic

    rng = np.random.default_rng(n)
    A = rng.normal(size=(n, n))
    M = A @ A.T
    c = rng.normal(size=n)
    X = rng.normal(0.0, 1.0, (500, n))
    X[:100] *= 40.0  # angles many turns away, outside the wrap's short path
    X[100, :] = c  # dx = 0
    q, dx = np.empty(500), np.empty_like(X)
    _native.quadratic(X, c, M, angles, q, dx)
    for r in range(500):
        qr, dr = _quadratic_reference(X[r].tolist(), c.tolist(), M, angles)
        assert q[r] == qr and dx[r].tolist() == dr, r
    # numpy's form (without the core): the same dx to the bit, q to rounding (BLAS's order)
    qn, dxn = _quadratic(X, c, list(angles), np.ascontiguousarray(M.T))
    assert dx.tobytes() == dxn.tobytes()
    np.testing.assert_allclose(q, qn, rtol=1e-12, atol=1e-12 * np.abs(qn).max())


def test_quadratic_checks_its_arguments():
    M, c, X = np.eye(2), np.zeros(2), np.zeros((3, 2))
    q, dx = np.empty(3), np.empty((3, 2))
    with pytest.raises(TypeError, match="6 arguments"):
        _native.quadratic(X, c, M, (0,), q)
    with pytest.raises(ValueError, match="index 2 is not a coordinate"):
        _native.quadratic(X, c, M, (2,), q, dx)
    with pytest.raises(TypeError, match="M: expected 4 float64 values"):
        _native.quadratic(X, c, np.eye(3), (0,), q, dx)
    with pytest.raises(TypeError, match="dx: expected 6 float64 values"):
        _native.quadratic(X, c, M, (0,), q, np.empty((2, 2)))


def test_the_guards_use_the_core_unless_told_not_to(monkeypatch):
    from dmdl.automaton.vguards import quadratic_form

    M, c = np.diag([1.0, 4.0]), np.zeros(2)
    X = np.array([[1.0, 1.0], [3 * math.pi, 0.5]])
    fast = quadratic_form(M, c, [0])
    monkeypatch.setenv("DMDL_NATIVE", "0")
    slow = quadratic_form(M, c, [0])
    assert fast.__name__ == "compiled" and slow.__name__ == "<lambda>"
    for f in (fast, slow):
        q, dx = f(X)
        assert q.tolist() == [5.0, pytest.approx(math.pi**2 + 1.0, rel=1e-15)]
        assert dx[1, 0] == pytest.approx(-math.pi)
