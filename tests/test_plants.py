"""Tests of the plant catalogue, every model, and ``dmdl plants``.

Reference values come from the thesis (equation numbers below), from values re-derived
independently from its printed parameters where the printed numbers are misprints (listed in
docs/plants.md, "Departures from the printed thesis"), or from an independent computation
written here: numpy's own linear solves of the printed
linearisations (3.12)-(3.14), (5.3), (5.8), and Euler-Lagrange residuals of the printed
Lagrangians, differentiated numerically.  Nothing is copied from the models' own output.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy import signal

from dmdl.errors import ParameterError, ShapeError, UnknownNameError
from dmdl.plants import Plant, load, model_class, names

NAMES = names()
PARAM_CASES = [(n, k) for n in NAMES for k in model_class(n).defaults]


def _random_points(plant, rng, count):
    """States with angles anywhere on the circle, rates and positions moderate, u inside the bound."""
    x = rng.uniform(-1.5, 1.5, size=(count, plant.n_states))
    x[:, plant.angle_mask] = rng.uniform(-np.pi, np.pi, size=(count, int(plant.angle_mask.sum())))
    u = rng.uniform(-0.5, 0.5, size=(count, plant.n_inputs)) * np.minimum(plant.u_max, 10.0)
    return x, u


def _central_differences(plant, x, u):
    n, m = plant.n_states, plant.n_inputs
    z = np.concatenate([x, u])
    J = np.zeros((n, n + m))
    for i in range(n + m):
        h = 1e-6 * max(1.0, abs(z[i]))
        zp, zm = z.copy(), z.copy()
        zp[i] += h
        zm[i] -= h
        J[:, i] = (plant.f(zp[:n], zp[n:]) - plant.f(zm[:n], zm[n:])) / (2.0 * h)
    return J[:, :n], J[:, n:]


# -- the checked API, for every plant -----------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_single_and_batch_agree(name):
    plant = load(name)
    x, u = _random_points(plant, np.random.default_rng(1), 7)
    batch = plant.f(x, u)
    assert batch.shape == x.shape
    for i in range(len(x)):
        np.testing.assert_allclose(plant.f(x[i], u[i]), batch[i], rtol=1e-14, atol=1e-14)
    # one shared input broadcasts over the batch; None means zero input
    np.testing.assert_allclose(plant.f(x, u[0]), [plant.f(xi, u[0]) for xi in x], rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(plant.f(x[0]), plant.f(x[0], np.zeros(plant.n_inputs)), rtol=0, atol=0)


@pytest.mark.parametrize("name", NAMES)
def test_wrong_shapes_raise_shape_error(name):
    plant = load(name)
    n, m = plant.n_states, plant.n_inputs
    bad_states = [np.zeros(n + 1), np.zeros((3, n + 1)), np.zeros((2, 2, n)), np.float64(0.0)]
    for x in bad_states:
        with pytest.raises(ShapeError, match="expected x of shape"):
            plant.f(x)
    with pytest.raises(ShapeError, match="expected u of shape"):
        plant.f(np.zeros(n), np.zeros(m + 1))
    with pytest.raises(ShapeError):
        plant.f(np.zeros((4, n)), np.zeros((5, m)))  # batch sizes differ
    with pytest.raises(ShapeError):
        plant.f(np.zeros(n), np.zeros((1, m)))  # a batch of inputs for one state
    with pytest.raises(ShapeError):
        plant.linearize(np.zeros((2, n)))  # linearisation is at one point
    with pytest.raises(ValueError):  # ShapeError is a ValueError for callers who catch that
        plant.f(np.zeros(n + 1))


@pytest.mark.parametrize("name", NAMES)
def test_unknown_parameter_lists_valid_ones(name):
    cls = model_class(name)
    with pytest.raises(UnknownNameError) as info:
        load(name, not_a_parameter=1.0)
    assert info.value.valid == sorted(cls.defaults)
    for key in cls.defaults:
        assert key in str(info.value)


def test_unknown_plant_and_near_misses():
    with pytest.raises(UnknownNameError) as info:
        load("nope")
    for n in NAMES:
        assert n in str(info.value)
    with pytest.raises(UnknownNameError, match="did you mean 'rotary_double_pendulum'"):
        load("rotary_double_pendlum")
    with pytest.raises(UnknownNameError, match="did you mean 'L1'"):
        load("rotary_pendulum", L11=0.5)
    with pytest.raises(UnknownNameError, match="did you mean 'up_up'"):
        load("rotary_double_pendulum").equilibrium("up-up")
    with pytest.raises(UnknownNameError, match="did you mean 'theta2_dot'"):
        load("cart_double_pendulum").state_index("theta2dot")


@pytest.mark.parametrize(("name", "key"), PARAM_CASES)
def test_non_finite_parameter_raises(name, key):
    for bad in (math.nan, math.inf):
        with pytest.raises(ParameterError, match=key):
            load(name, **{key: bad})
    with pytest.raises(ParameterError, match="real number"):
        load(name, **{key: "heavy"})
    if key in model_class(name).positive:
        with pytest.raises(ParameterError, match="> 0"):
            load(name, **{key: 0.0})


@pytest.mark.parametrize("name", NAMES)
def test_bad_bounds_raise(name):
    plant = load(name)
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ParameterError, match="bounds > 0"):
            load(name, u_max=bad)
    with pytest.raises(ShapeError, match="one bound per input"):
        load(name, u_max=[1.0] * (plant.n_inputs + 1))
    assert np.all(load(name, u_max=3.0).u_max == 3.0)


@pytest.mark.parametrize("name", NAMES)
def test_named_equilibria_are_stationary(name):
    plant = load(name)
    assert plant.equilibria, "every plant names at least one equilibrium"
    for eq, x in plant.equilibria.items():
        # sin(pi) = 1.2e-16, times coefficients of order 100 at most
        np.testing.assert_allclose(plant.f(x), 0.0, atol=1e-13, err_msg=eq)
        r, u = plant.stationary_residual(x)
        assert r < 1e-13 and np.all(np.abs(u) < 1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_linearize_matches_central_differences(name):
    plant = load(name)
    x, u = _random_points(plant, np.random.default_rng(7), 5)
    for xi, ui in zip(x, u):
        A, B = plant.linearize(xi, ui)
        Afd, Bfd = _central_differences(plant, xi, ui)
        # FD error: h^2 |f'''| + eps |f| / h, about 1e-9 here; rtol 1e-6 as the brief asks
        scale = max(1.0, np.abs(Afd).max(), np.abs(Bfd).max())
        np.testing.assert_allclose(A, Afd, rtol=1e-6, atol=1e-6 * scale)
        np.testing.assert_allclose(B, Bfd, rtol=1e-6, atol=1e-6 * scale)


def test_a_plant_that_writes_its_own_jacobian_is_linearised_by_it():
    """The catalogue's linearisation is the complex step of its one definition (checked against
    central differences above); a plant that is not in that form may give ``_jacobian``, and
    then that is what ``linearize`` returns (and the complex step of its ``_f`` agrees)."""

    class Spring(Plant):
        name = "spring_jac"
        state_names = ("q", "q_dot")
        defaults = {"w": 3.0}

        def _f(self, x, u):
            return np.stack([x[:, 1], -self.params["w"] ** 2 * np.sin(x[:, 0]) + u[:, 0]], axis=1)

        def _jacobian(self, x, u):
            return np.array([[0.0, 1.0], [-9.0 * np.cos(x[0]), 0.0]]), np.array([[0.0], [1.0]])

    p = Spring()
    x, u = np.array([0.4, -0.2]), np.array([0.3])
    A, B = p.linearize(x, u)
    np.testing.assert_array_equal(A, [[0.0, 1.0], [-9.0 * np.cos(0.4), 0.0]])
    Ac, Bc = p._complex_step(x, u)
    np.testing.assert_allclose(A, Ac, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(B, Bc, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_describe_is_plain_json(name):
    plant = load(name)
    d = json.loads(json.dumps(plant.describe()))
    assert d["name"] == name and d["states"] == list(plant.state_names)
    assert set(d["equilibria"]) == set(plant.equilibria)
    assert set(plant.param_doc) <= set(plant.defaults)


# -- reference values: Chapters 2 to 4 ----------------------------------------------------------


def test_damped_pendulum_linearisation_2_5():
    """(2.5) xddot + xdot + sin x = u, measured from the bottom: down is stable, up a saddle."""
    p = load("pendulum")
    A, B = p.linearize("down")
    np.testing.assert_array_equal(A, [[0.0, 1.0], [-1.0, -1.0]])
    np.testing.assert_array_equal(B, [[0.0], [1.0]])
    A, _ = p.linearize("up")
    np.testing.assert_allclose(A, [[0.0, 1.0], [1.0, -1.0]], atol=1e-15)
    assert np.all(np.linalg.eigvals(p.linearize("down")[0]).real < 0)
    assert np.sum(np.linalg.eigvals(A).real > 0) == 1
    np.testing.assert_allclose(load("pendulum", damping=0.5).linearize("down")[0][1, 1], -0.5)


def test_cart_pendulum_linearisation_4_2():
    """(3.21)/(4.2), exactly: A[0,1] = A[2,3] = A[3,2] = 1, b = (0, 1, 0, 1); rank A = n - 1."""
    A, B = load("cart_pendulum").linearize("up")
    expected = np.zeros((4, 4))
    expected[0, 1] = expected[2, 3] = expected[3, 2] = 1.0
    np.testing.assert_array_equal(A, expected)
    np.testing.assert_array_equal(B, [[0.0], [1.0], [0.0], [1.0]])
    assert np.linalg.matrix_rank(A) == 3


def test_rotary_pendulum_reference_values():
    """(3.16) corrected (docs/plants.md, "Departures from the printed thesis"): at the top
    a43 = m2l2 g / I2 = 30.551, b4 = -m2l2 L1 / I2 = -1.4077 with the corrected m2l2 = 0.109; hanging, the link swings at the rig's measured 0.88 Hz (Section 3.1)."""
    p = load("rotary_pendulum")
    A, B = p.linearize("up")
    assert A[3, 2] == pytest.approx(0.109 * 9.81 / 0.035, rel=1e-12)
    assert A[3, 2] == pytest.approx(30.551, abs=5e-4)
    assert B[3, 0] == pytest.approx(-1.4077, abs=5e-5)
    A_down, _ = p.linearize("down")
    f_hz = np.abs(np.linalg.eigvals(A_down).imag).max() / (2.0 * np.pi)
    assert f_hz == pytest.approx(0.88, abs=0.01)


# -- the rotary double pendulum (3.11)-(3.14) ---------------------------------------------------

PRINTED_33 = dict(g=9.81, L1=0.32, L2=0.264, m2l2=-0.0042, m3l3=0.0023, m3=0.0795, I2=0.0241, I3=7.5642e-4)


def _linearisation_3_12(par, th2, th3, mu2=0.0, mu3=0.0, L1=None):
    """(3.12)-(3.14) by numpy's solve, in the thesis's own M^-1 form."""
    g, L2, m3 = par["g"], par["L2"], par["m3"]
    L1 = par["L1"] if L1 is None else L1
    k2 = par["m2l2"] + m3 * L2
    m12 = par["m3l3"] * L2 * np.cos(th2 - th3)
    M = np.array([[par["I2"] + m3 * L2**2, m12], [m12, par["I3"]]])
    rows = np.linalg.solve(M, [[k2 * g * np.cos(th2), -mu2, 0.0, 0.0], [0.0, 0.0, par["m3l3"] * g * np.cos(th3), -mu3]])
    b46 = np.linalg.solve(M, [-k2 * L1 * np.cos(th2), -par["m3l3"] * L1 * np.cos(th3)])
    A = np.zeros((6, 6))
    A[0, 1] = A[2, 3] = A[4, 5] = 1.0
    A[3, 2:] = rows[0]
    A[5, 2:] = rows[1]
    return A, np.array([[0.0], [1.0], [0.0], [b46[0]], [0.0], [b46[1]]])


ANGLES = {"down_down": (np.pi, np.pi), "down_up": (np.pi, 0.0), "up_down": (0.0, np.pi), "up_up": (0.0, 0.0)}


@pytest.mark.parametrize("eq", list(ANGLES))
def test_rotary_double_matches_3_12_at_each_equilibrium(eq):
    p = load("rotary_double_pendulum", mu2=0.01, mu3=0.002)
    np.testing.assert_allclose(p.equilibrium(eq)[[2, 4]], ANGLES[eq])
    A, B = p.linearize(eq)
    A_ref, B_ref = _linearisation_3_12(PRINTED_33, *ANGLES[eq], mu2=0.01, mu3=0.002)
    np.testing.assert_allclose(A, A_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(B, B_ref, rtol=1e-12, atol=1e-14)


def test_rotary_double_up_up_reference_values():
    """Computed up-up entries (the printed (3.14) numbers are misprints; docs/plants.md,
    "Departures from the printed thesis"), rel 1e-3."""
    A, B = load("rotary_double_pendulum").linearize("up_up")
    got = [A[3, 2], A[3, 4], A[5, 2], A[5, 4], B[3, 0], B[5, 0]]
    np.testing.assert_allclose(got, [5.649, -0.621, -4.535, 30.33, -0.1640, -0.8414], rtol=1e-3)
    printed = [5.6453, -0.6328, -4.5720, 30.6070, -0.1635, -0.8493]
    assert np.max(np.abs(np.array(got) / printed - 1.0)) > 5e-3  # we do not reproduce the misprint
    assert np.all(A[[3, 3, 5, 5], [1, 3, 1, 5]] == 0.0)  # mu2 = mu3 = 0: no rate terms


def test_rotary_double_transfer_function_section_3_3():
    """Section 3.3: p(s) = s^2 (s^4 - 35.9765 s^2 + 168.5048) = s^2 (s^2 - 5.536)(s^2 - 30.44);
    numerators -0.164 s^2 + 5.4966 (theta2) and -0.8414 s^2 + 5.4966 (theta3), as printed."""
    A, B = load("rotary_double_pendulum").linearize("up_up")
    C = np.zeros((3, 6))
    C[0, 0] = C[1, 2] = C[2, 4] = 1.0
    num, den = signal.ss2tf(A, B, C, np.zeros((3, 1)))
    np.testing.assert_allclose(den, [1, 0, -35.9765, 0, 168.5048, 0, 0], rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(np.sort(np.roots([1, -35.9765, 168.5048])), [5.536, 30.44], rtol=2e-4)
    np.testing.assert_allclose(num[0], [0, 0, 1, 0, -35.9765, 0, 168.5048], rtol=1e-5, atol=1e-9)  # 1/s^2
    np.testing.assert_allclose(num[1], [0, 0, -0.164, 0, 5.4966, 0, 0], rtol=1e-4, atol=1e-9)
    np.testing.assert_allclose(num[2], [0, 0, -0.8414, 0, 5.4966, 0, 0], rtol=1e-4, atol=1e-9)


def _tf_5_9(par, L1):
    """(5.9) from (5.8) by Cramer's rule (worked out by hand; printed q2 agrees, the others are
    misprinted, see docs/plants.md): returns q4, q2, q0, p22, p20, p32, p30."""
    g, L2, m3, m3l3, I2, I3 = par["g"], par["L2"], par["m3"], par["m3l3"], par["I2"], par["I3"]
    k2, J2, c = par["m2l2"] + m3 * L2, I2 + m3 * L2**2, m3l3 * L2
    q4 = J2 * I3 - c**2
    q2 = -(J2 * m3l3 + k2 * I3) * g  # as printed
    q0 = k2 * m3l3 * g**2
    p22 = -L1 * (k2 * I3 - m3l3 * c)
    p20 = L1 * k2 * m3l3 * g
    p32 = -L1 * m3l3 * (I2 - par["m2l2"] * L2)
    p30 = L1 * k2 * m3l3 * g
    return q4, q2, q0, p22, p20, p32, p30


@pytest.mark.parametrize(("name", "L1"), [("rotary_double_pendulum", 0.32), ("cart_double_pendulum", 1.0)])
def test_double_pendulum_transfer_function_5_9(name, L1):
    plant = load(name)
    A, B = plant.linearize("up_up")
    C = np.zeros((3, 6))
    C[0, 0] = C[1, 2] = C[2, 4] = 1.0
    num, den = signal.ss2tf(A, B, C, np.zeros((3, 1)))
    q4, q2, q0, p22, p20, p32, p30 = _tf_5_9(PRINTED_33, L1)
    np.testing.assert_allclose(den, np.array([q4, 0, q2, 0, q0, 0, 0]) / q4, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(num[1], np.array([0, 0, p22, 0, p20, 0, 0]) / q4, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(num[2], np.array([0, 0, p32, 0, p30, 0, 0]) / q4, rtol=1e-9, atol=1e-9)
    # and (5.8) evaluated directly: G(s) = (F s^2 + V)^-1 b against C (sI - A)^-1 B
    F, V, b = _second_order_5_8(PRINTED_33, L1)
    for s in (0.7 + 1.0j, 2.0j, 3.1):
        G_ref = np.linalg.solve(F * s**2 + V, b)
        G = C @ np.linalg.solve(s * np.eye(6) - A, B)[:, 0]
        np.testing.assert_allclose(G, G_ref, rtol=1e-10)


def _second_order_5_8(par, L1):
    g, L2, m3, m3l3 = par["g"], par["L2"], par["m3"], par["m3l3"]
    k2 = par["m2l2"] + m3 * L2
    F = np.array([[1.0, 0, 0], [0, par["I2"] + m3 * L2**2, m3l3 * L2], [0, m3l3 * L2, par["I3"]]])
    V = np.diag([0.0, -k2 * g, -m3l3 * g])
    b = np.array([1.0, -k2 * L1, -m3l3 * L1])
    return F, V, b


@pytest.mark.parametrize("eq", list(ANGLES))
def test_cart_double_is_rotary_with_L1_theta1(eq):
    """Section 5.2: the cart's linearisation is the rotary one with theta1 replaced by L1 theta1,
    i.e. x_cart = T x_rot, u_cart = L1 u_rot with T = diag(L1, L1, 1, 1, 1, 1)."""
    L1 = 0.32
    A_r, B_r = load("rotary_double_pendulum", L1=L1).linearize(eq)
    A_c, B_c = load("cart_double_pendulum").linearize(eq)
    T = np.diag([L1, L1, 1, 1, 1, 1])
    np.testing.assert_allclose(A_c, T @ A_r @ np.linalg.inv(T), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(B_c, T @ B_r / L1, rtol=1e-12, atol=1e-14)


def test_double_pendulum_parameter_checks():
    with pytest.raises(ParameterError, match="friction >= 0"):
        load("rotary_double_pendulum", mu2=-0.1)
    # (m3l3 L2)^2 > (I2 + m3 L2^2) I3: no physical body has this mass matrix
    with pytest.raises(ParameterError, match="positive definite"):
        load("rotary_double_pendulum", m3l3=0.02)
    with pytest.raises(ParameterError, match="positive definite"):
        load("cart_double_pendulum", m3l3=0.02)


# -- the nonlinear models against their Lagrangians ---------------------------------------------


def _euler_lagrange_residual(lagrangian, q, qd, qdd, i):
    """d/dt dL/dqd_i - dL/dq_i along (q, qd, qdd): first derivatives by complex step, the
    time derivative by central differences of those (error about 1e-10)."""
    hc, h = 1e-30, 1e-6
    e = np.eye(len(q))

    def p(qq, vv):
        return np.imag(lagrangian(qq, vv + 1j * hc * e[i])) / hc

    dpdt = 0.0
    for j in range(len(q)):
        dpdt += (p(q, qd + h * e[j]) - p(q, qd - h * e[j])) / (2 * h) * qdd[j]
        dpdt += (p(q + h * e[j], qd) - p(q - h * e[j], qd)) / (2 * h) * qd[j]
    return dpdt - np.imag(lagrangian(q + 1j * hc * e[i], qd)) / hc


def _lagrangian_3_1(par):
    """(3.1) L = K - U with K2 (3.4), K3 (3.5) and U (3.6); I1 and m2 alone do not enter the
    equations of theta2, theta3 and are left out."""
    g, L1, L2, m3, m2l2, m3l3, I2, I3 = (par[k] for k in ("g", "L1", "L2", "m3", "m2l2", "m3l3", "I2", "I3"))

    def lag(q, w):
        _, t2, t3 = q
        w1, w2, w3 = w
        K2 = 0.5 * I2 * (w2**2 + w1**2 * np.sin(t2) ** 2) + m2l2 * w2 * L1 * w1 * np.cos(t2)
        K3 = (
            0.5
            * m3
            * ((L1 * w1 + L2 * w2 * np.cos(t2)) ** 2 + (L2 * w2 * np.sin(t2)) ** 2 + (L2 * w1 * np.sin(t2)) ** 2)
            + 0.5 * I3 * (w3**2 + w1**2 * np.sin(t3) ** 2)
            + m3l3 * (L2 * w2 * w3 * np.cos(t2 - t3) + L2 * w1**2 * np.sin(t2) * np.sin(t3) + L1 * w1 * w3 * np.cos(t3))
        )
        U = m2l2 * g * np.cos(t2) + m3 * g * L2 * np.cos(t2) + m3l3 * g * np.cos(t3)
        return K2 + K3 - U

    return lag


def _lagrangian_ball_beam(par):
    """The kinetic and potential energies printed above (5.2), q = (x1, x3, x5)."""
    g, m3, l3, I3, m5, r5, I5 = (par[k] for k in ("g", "m3", "l3", "I3", "m5", "r5", "I5"))

    def lag(q, w):
        _, x3, x5 = q
        w1, w3, w5 = w
        K = (
            0.5 * m5 * ((w5 + w1 * np.cos(x3)) ** 2 + (x5 * w3 - w1 * np.sin(x3)) ** 2)
            + 0.5 * I5 * (w5 / r5 - w3) ** 2
            + 0.5 * m3 * w1**2
            + 0.5 * I3 * w3**2
            - m3 * l3 * w1 * w3 * np.cos(x3)
        )
        return K - (m5 * g * x5 * np.sin(x3) + m3 * g * l3 * np.cos(x3))

    return lag


def _lagrangian_cart_double(par):
    """A double pendulum on a cart (Fig. 5.2), derived here: link 2's centre of mass at
    (x + l2 sin t2, l2 cos t2), link 3's joint at (x + L2 sin t2, L2 cos t2), its centre of mass
    l3 further along t3; I2, I3 about the joints.  The thesis prints only the result (5.6)."""
    g, L2, m3, m2l2, m3l3, I2, I3 = (par[k] for k in ("g", "L2", "m3", "m2l2", "m3l3", "I2", "I3"))

    def lag(q, w):
        _, t2, t3 = q
        w1, w2, w3 = w
        K2 = 0.5 * I2 * w2**2 + m2l2 * w1 * w2 * np.cos(t2)
        vjx, vjy = w1 + L2 * np.cos(t2) * w2, -L2 * np.sin(t2) * w2
        K3 = (
            0.5 * m3 * (vjx**2 + vjy**2)
            + m3l3 * w3 * (vjx * np.cos(t3) - vjy * np.sin(t3))
            + 0.5 * I3 * w3**2
        )
        U = (m2l2 + m3 * L2) * g * np.cos(t2) + m3l3 * g * np.cos(t3)
        return K2 + K3 - U

    return lag


@pytest.mark.parametrize(
    ("name", "make_lagrangian"),
    [
        ("rotary_double_pendulum", _lagrangian_3_1),
        ("ball_beam_cart", _lagrangian_ball_beam),
        ("cart_double_pendulum", _lagrangian_cart_double),
    ],
)
def test_model_satisfies_euler_lagrange(name, make_lagrangian):
    """(3.7) with F2 = F3 = 0 and the first coordinate's acceleration prescribed (= u): the
    accelerations the model returns make the two unactuated Euler-Lagrange equations vanish.
    For the ball and beam this is what fixes b2 = m5 x5 sin x3 (printed m3; m3 != m5 here)."""
    plant = load(name)
    lag = make_lagrangian(dict(plant.params))
    x, u = _random_points(plant, np.random.default_rng(3), 6)
    for xi, ui in zip(x, u):
        xd = plant.f(xi, ui)
        q, qd, qdd = xi[0::2], xi[1::2], xd[1::2]
        for i in (1, 2):
            # each equation's terms are of order I * qdd ~ 1e-3..1e-1; residual is FD noise
            assert abs(_euler_lagrange_residual(lag, q, qd, qdd, i)) < 1e-8


# -- the ball, beam and cart (5.2)-(5.5) --------------------------------------------------------


def _second_order_5_3(par):
    g, m3, l3, I3, m5, r5, I5 = (par[k] for k in ("g", "m3", "l3", "I3", "m5", "r5", "I5"))
    F = np.array([[1.0, 0, 0], [0, I5 + I3, -I5 / r5], [0, -I5 / r5, m5 + I5 / r5**2]])
    V = np.array([[0.0, 0, 0], [0, -m3 * l3 * g, m5 * g], [0, m5 * g, 0]])
    b = np.array([1.0, m3 * l3, -m5])
    return F, V, b


def test_ball_beam_cart_linearisation_5_3():
    """(5.3) F xddot + V x = u b at the level beam: A = [[0, I], [-F^-1 V, 0]], B = (0, F^-1 b),
    with the states interleaved (x1, x1dot, x3, x3dot, x5, x5dot)."""
    plant = load("ball_beam_cart")
    F, V, b = _second_order_5_3(plant.params)
    acc = -np.linalg.solve(F, V)
    A_ref = np.zeros((6, 6))
    A_ref[[0, 2, 4], [1, 3, 5]] = 1.0
    A_ref[1::2, 0::2] = acc
    B_ref = np.zeros((6, 1))
    B_ref[1::2, 0] = np.linalg.solve(F, b)
    A, B = plant.linearize("level")
    np.testing.assert_allclose(A, A_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(B, B_ref, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("overrides", [{}, {"m5": 0.3, "r5": 0.05, "I5": 3e-4, "l3": -0.01}])
def test_ball_beam_cart_transfer_function_5_5(overrides):
    """(5.5), every coefficient multiplied by r5^2.  As printed: p22, q4, q2.  Corrected (derived
    from (5.4) by Cramer's rule; the printed ones fail a units check): p20 = +m5^2 r5^2 g,
    p32 = -m5 r5^2 (I3 + I5) + m3 l3 I5 r5, p30 = 0, q0 = -m5^2 r5^2 g^2."""
    plant = load("ball_beam_cart", **overrides)
    g, m3, l3, I3, m5, r5, I5 = (plant.params[k] for k in ("g", "m3", "l3", "I3", "m5", "r5", "I5"))
    p22 = -m5 * r5 * I5 + m3 * l3 * (m5 * r5**2 + I5)
    p20 = m5**2 * r5**2 * g
    p32 = -m5 * r5**2 * (I3 + I5) + m3 * l3 * I5 * r5
    p30 = 0.0
    q4 = m5 * r5**2 * (I3 + I5) + I3 * I5
    q2 = 2 * m5 * r5 * I5 * g - m3 * l3 * g * (m5 * r5**2 + I5)
    q0 = -(m5**2) * r5**2 * g**2
    A, B = plant.linearize("level")
    C = np.zeros((3, 6))
    C[0, 0] = C[1, 2] = C[2, 4] = 1.0
    num, den = signal.ss2tf(A, B, C, np.zeros((3, 1)))
    scale = np.abs(den).max()
    np.testing.assert_allclose(den, np.array([q4, 0, q2, 0, q0, 0, 0]) / q4, rtol=1e-9, atol=1e-11 * scale)
    np.testing.assert_allclose(num[0], np.array([0, 0, q4, 0, q2, 0, q0]) / q4, rtol=1e-9, atol=1e-11 * scale)
    np.testing.assert_allclose(num[1], np.array([0, 0, p22, 0, p20, 0, 0]) / q4, rtol=1e-9, atol=1e-11 * scale)
    np.testing.assert_allclose(num[2], np.array([0, 0, p32, 0, p30, 0, 0]) / q4, rtol=1e-9, atol=1e-11 * scale)
    F, V, b = _second_order_5_3(plant.params)
    for s in (0.7 + 1.0j, 2.0j, 3.1):
        G = C @ np.linalg.solve(s * np.eye(6) - A, B)[:, 0]
        np.testing.assert_allclose(G, np.linalg.solve(F * s**2 + V, b), rtol=1e-10, atol=1e-14)


# -- dmdl plants ---------------------------------------------------------------------------------


def _dmdl(*args):
    return subprocess.run(
        [sys.executable, "-m", "dmdl", "plants", *args], capture_output=True, text=True, timeout=60
    )


def test_cli_catalogue():
    res = _dmdl()
    assert res.returncode == 0, res.stderr
    for n in NAMES:
        assert n in res.stdout
    assert "\x1b[" not in res.stdout  # not a terminal: no colour codes
    for source in ("(2.5)", "(3.11)", "(5.2)", "(5.6)"):
        assert source in res.stdout


def test_cli_one_plant():
    res = _dmdl("rotary_pendulum")
    assert res.returncode == 0, res.stderr
    out = res.stdout
    assert "\x1b[" not in out
    for text in ("rotary_pendulum", "m2l2", "0.109", "up", "down", "30.55", "-1.408", "departures", "0.0109"):
        assert text in out, text


def test_cli_unknown_name():
    res = _dmdl("nope")
    assert res.returncode == 2
    assert "unknown plant 'nope'" in res.stderr and "rotary_pendulum" in res.stderr
    assert res.stdout == ""
    res = _dmdl("rotary_pendulm")
    assert res.returncode == 2
    assert "did you mean 'rotary_pendulum'" in res.stderr


def test_cli_json():
    res = _dmdl("--json")
    assert res.returncode == 0, res.stderr
    assert [p["name"] for p in json.loads(res.stdout)] == NAMES
    res = _dmdl("cart_pendulum", "--json")
    rec = json.loads(res.stdout)
    A = np.array(rec["linearizations"]["up"]["A"])
    assert A[0, 1] == A[2, 3] == A[3, 2] == 1.0 and np.count_nonzero(A) == 3
    assert rec["linearizations"]["up"]["B"] == [[0.0], [1.0], [0.0], [1.0]]
    eig = sorted(e[0] for e in rec["linearizations"]["up"]["eigenvalues"])
    np.testing.assert_allclose(eig, [-1.0, 0.0, 0.0, 1.0], atol=1e-12)


def test_cli_help_and_in_process(capsys):
    from dmdl.cli import main

    with pytest.raises(SystemExit) as info:
        main(["plants", "--help"])
    assert info.value.code == 0
    assert "equilibri" in capsys.readouterr().out
    assert main(["plants", "ball_beam_cart"]) == 0
    out = capsys.readouterr().out
    assert "level" in out and "flipped" in out and "m5 x5 sin x3" in out


def test_box_least_squares_is_exact_against_scipy():
    # stationary_residual's exact face enumeration against scipy's lsq_linear (an independent
    # solver): never worse than it beyond rounding, always inside the box
    from scipy.optimize import lsq_linear

    from dmdl.plants.base import _box_least_squares

    rng = np.random.default_rng(11)
    for _ in range(500):
        m, n = int(rng.integers(1, 4)), int(rng.integers(1, 7))
        B = rng.normal(size=(n, m))
        if rng.random() < 0.2:
            B[:, 0] = 0.0  # an input that does not act: a rank-deficient free face
        r, bound = 3.0 * rng.normal(size=n), rng.uniform(0.1, 2.0, size=m)
        u = _box_least_squares(B, r, bound)
        ref = lsq_linear(B, r, bounds=(-bound, bound), tol=1e-14).x
        assert np.all(np.abs(u) <= bound * (1 + 1e-12))
        assert np.linalg.norm(B @ u - r) <= np.linalg.norm(B @ ref - r) + 1e-12
