"""Swing-up (Section 4.2): Lemma 4.2.1, Thm 4.2.1 in closed loop, energy control, and the catch.

Expectations: Lemma 4.2.1's ``h^3 d (d^2 + 1)`` and Remark 4.2.1's ``h^4 / 2``; the energy
band of Thm 4.2.1; the bound ``|u| <= u_max``; the catch region is the unsaturated ellipse
``x'Px <= u_max^2 / (B'PB)`` of an LQR designed here with scipy (Thm 4.1.2 with v = 0).
Simulations are sample-and-hold: the controller is called once per sample, its value held,
and the plant integrated between samples by solve_ivp (rtol 1e-9).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import solve_continuous_are

from dmdl.control.base import Controller
from dmdl.control.swingup import EnergyControl, SwingUpPulse, link_energy
from dmdl.errors import ParameterError, ShapeError
from dmdl.plants import load

CART = load("cart_pendulum")
ROTARY = load("rotary_pendulum")
RATE = 60.0  # samples per unit of plant time (s for the rotary rig; normalised for the cart)


def energy_by_hand(plant, x):
    """(4.35) with its square, normalised by w0^2 = m2l2 g / I2 for the rotary (1 for the cart)."""
    x = np.asarray(x, float)
    w0sq = 1.0 if plant.name == "cart_pendulum" else plant.params["m2l2"] * plant.params["g"] / plant.params["I2"]
    return 0.5 * x[..., 3] ** 2 / w0sq + np.cos(x[..., 2])


def simulate(plant, ctrl, x0, T, rate=RATE, stop=None):
    dt = 1.0 / rate
    x = np.array(x0, float)
    ctrl.reset(0.0, x)
    ts, X, U, phases = [0.0], [x.copy()], [], []
    for k in range(int(round(T * rate))):
        t = k * dt
        u = ctrl(t, x)
        U.append(float(u[0]))
        phases.append(ctrl.phase)
        sol = solve_ivp(lambda s, y: plant.f(y, u), (t, t + dt), x, rtol=1e-9, atol=1e-11)
        x = sol.y[:, -1]
        ts.append(t + dt)
        X.append(x.copy())
        if stop is not None and stop(ctrl, x):
            break
    return np.array(ts), np.array(X), np.array(U), phases


# -- the energy --------------------------------------------------------------------------


def test_link_energy_values():
    for plant in (CART, ROTARY):
        E = link_energy(plant)
        assert E(plant.equilibrium("up")) == pytest.approx(1.0)
        assert E(plant.equilibrium("down")) == pytest.approx(-1.0)
        xs = np.random.default_rng(0).normal(size=(50, 4)) * 3
        np.testing.assert_allclose(E(xs), energy_by_hand(plant, xs), rtol=1e-14)


def test_energy_conserved_when_coasting():
    # u = 0 with theta1dot = 0: (4.34) says E is constant, for the rotary model too.
    for plant in (CART, ROTARY):
        x0 = np.array([0.3, 0.0, 2.0, 1.5])
        sol = solve_ivp(lambda t, y: plant.f(y, 0.0), (0, 3), x0, rtol=1e-11, atol=1e-12)
        E = link_energy(plant)(sol.y.T)
        assert np.ptp(E) < 1e-8


# -- Lemma 4.2.1 ---------------------------------------------------------------------------


def pulse_pair(d, h, first=-1.0):
    """Cart pendulum from (0, 0, -pi, d) under u = first on [0, h), -first on [h, 2h]."""
    y0 = np.array([0.0, 0.0, -math.pi, d])
    s1 = solve_ivp(lambda t, y: CART.f(y, first), (0, h), y0, method="DOP853", rtol=1e-13, atol=1e-15)
    s2 = solve_ivp(lambda t, y: CART.f(y, -first), (h, 2 * h), s1.y[:, -1], method="DOP853", rtol=1e-13, atol=1e-15)
    y = s2.y[:, -1]
    return energy_by_hand(CART, y) - energy_by_hand(CART, y0), y


@pytest.mark.parametrize("d", [0.5, 1.0, 2.0])
def test_lemma_4_2_1_energy_increment(d):
    hs = [0.02, 0.01, 0.005]
    errs = []
    for h in hs:
        dE, y = pulse_pair(d, h)
        ratio = dE / (h**3 * d * (d * d + 1))
        errs.append(abs(ratio - 1.0))
        assert abs(y[1]) < 1e-12  # theta1dot returns to 0
    # dE = h^3 d (d^2 + 1) + O(h^4): the relative error is O(h), halving with h.
    assert errs[-1] < 0.02
    assert errs[1] / errs[0] == pytest.approx(0.5, abs=0.1)
    assert errs[2] / errs[1] == pytest.approx(0.5, abs=0.1)
    # Case 1, d < 0: the mirrored pair gains the same; Case 2: the flipped pair loses it.
    assert pulse_pair(-d, 0.005, first=+1.0)[0] == pytest.approx(pulse_pair(d, 0.005)[0], rel=1e-9)
    assert pulse_pair(d, 0.005, first=+1.0)[0] / (0.005**3 * d * (d * d + 1)) == pytest.approx(-1.0, abs=0.02)


def test_remark_4_2_1_gain_from_rest():
    for h in (0.04, 0.02):
        dE, _ = pulse_pair(0.0, h)
        assert dE == pytest.approx(h**4 / 2, rel=2 * h**2 + 1e-6)


def test_first_pair_signs_follow_the_coupling():
    # Cart at a bottom pass with d > 0: -1 then +1 (Lemma 4.2.1). Rotary: b4 = +b at the bottom,
    # the opposite sign (-cos theta2 coupling), so +u_max then -u_max.
    for plant, first in ((CART, -1.0), (ROTARY, +1.0)):
        umax = float(plant.u_max[0])
        c = SwingUpPulse(plant, h=3 / RATE, delta=0.02)
        _, X, U, _ = simulate(plant, c, [0, 0, math.pi - 0.05, 1.0], 0.3)
        k = int(np.flatnonzero(U)[0])
        assert X[k - 1, 2] < math.pi <= X[k, 2]  # the pair starts on the first sample past the bottom
        assert list(U[k:k + 6]) == [first * umax] * 3 + [-first * umax] * 3
        assert U[k + 6] == 0.0
        assert abs(X[k + 6, 1]) < 1e-12  # theta1dot back to 0 after the pair


# -- Thm 4.2.1 in closed loop, and the catch ---------------------------------------------


def lqr_up(plant, q):
    A, B = plant.linearize("up")
    P = solve_continuous_are(A, B, np.diag(q), np.eye(1))
    K = B.T @ P  # R = 1
    level = float(plant.u_max[0]) ** 2 / float((B.T @ P @ B)[0, 0])  # unsaturated ellipse
    return P, K, level


class SaturatedLQR(Controller):
    def __init__(self, plant, K):
        super().__init__(1)
        self.plant, self.K = plant, K

    def _u(self, t, x):
        e = self.plant.difference(x, self.plant.equilibrium("up"))
        return np.clip(-self.K @ e, -self.plant.u_max, self.plant.u_max)


def swing_and_catch(plant, ctrl, q, T_swing, delta, x0=(0.0, 0.0, math.pi + 0.01, 0.0), conserved=True):
    umax = float(plant.u_max[0])
    P, K, level = lqr_up(plant, q)

    def V(x):
        e = plant.difference(x, plant.equilibrium("up"))
        return float(e @ P @ e)

    def caught(c, x):
        return c.phase == "coast" and abs(plant.wrap(x)[2]) < 0.3 and V(x) <= level

    ts, X, U, phases = simulate(plant, ctrl, x0, T_swing, stop=caught)
    E = link_energy(plant)(X)
    assert np.max(np.abs(U)) <= umax + 1e-12
    assert caught(ctrl, X[-1]), f"not in the catch region after {ts[-1]:.2f}: V = {V(X[-1]):.3f} > {level:.3f}"
    first = phases.index("coast")
    # From the first coast sample on: in the band, u = 0, and E stays put.
    assert all(p == "coast" for p in phases[first:])
    assert np.all(U[first:] == 0.0)
    assert np.all((E[first:] >= 1 - delta - 1e-9) & (E[first:] <= 1 + delta + 1e-9))
    if conserved:  # theta1dot = 0 while coasting (pulse pairs): E is constant by (4.34)
        assert np.ptp(E[first:]) < 1e-6
    # The catch: the saturated LQR holds the pendulum up.
    ts2, X2, U2, _ = simulate(plant, SaturatedLQR(plant, K), X[-1], 10.0)
    after = plant.wrap(X2[ts2 >= 5.0])
    assert np.max(np.abs(after[:, 2])) < 0.05
    assert np.max(np.abs(U2)) <= umax + 1e-12
    return ts[first], ts[-1], X


def test_pulse_swingup_cart():
    c = SwingUpPulse(CART, u_max=1.0, h=0.8, delta=0.02)
    t_coast, t_catch, X = swing_and_catch(CART, c, (0.01, 0.01, 1.0, 0.1), 60.0, 0.02)
    assert c.phase_reason.startswith("E = ")
    assert abs(X[-1, 1]) < 1e-12  # the pairs leave theta1dot at 0 (Lemma 4.2.1)
    assert t_coast < 40.0


def test_pulse_swingup_rotary():
    # The rig: u_max = 20 rad/s^2, 60 Hz camera; the thesis's hand-off came after 3.8 s (Fig. 4.5).
    c = SwingUpPulse(ROTARY, u_max=20.0, h=0.1, delta=0.02)
    t_coast, t_catch, X = swing_and_catch(ROTARY, c, (1.0, 1.0, 10.0, 1.0), 20.0, 0.02)
    assert abs(X[-1, 1]) < 1e-12
    assert t_catch < 12.0


def test_pulse_swingup_from_exact_rest_kicks():
    c = SwingUpPulse(CART, h=0.5, delta=0.05)
    _, X, U, _ = simulate(CART, c, CART.equilibrium("down"), 1.0)
    assert U[0] != 0.0  # no crossing can occur at rest: the Remark 4.2.1 kick
    assert link_energy(CART)(X[-1]) > -1.0 + 0.5**4 / 4


def test_case_2_brakes_excess_energy():
    # E = 1/2 2.5^2 - 1 = 2.125 > 1 + delta: the flipped pairs remove energy until the band.
    c = SwingUpPulse(CART, h=0.5, delta=0.05)
    ts, X, U, phases = simulate(CART, c, [0, 0, math.pi, 2.5], 60.0, stop=lambda c, x: c.phase == "coast")
    E = link_energy(CART)(X)
    assert phases[0] == "brake"
    assert c.phase == "coast"
    assert 0.95 <= E[-1] <= 1.05
    assert np.max(E) <= E[0] + 1e-9  # braking never adds energy
    assert np.max(np.abs(U)) <= 1.0


def test_energy_control_reaches_band_and_coasts():
    for plant, k in ((CART, 2.0), (ROTARY, 5.0)):
        umax = float(plant.u_max[0])
        c = EnergyControl(plant, k=k, delta=0.02)
        ts, X, U, phases = simulate(plant, c, [0, 0, math.pi + 0.01, 0], 15.0)
        E = link_energy(plant)(X)
        assert np.max(np.abs(U)) <= umax + 1e-12
        first = phases.index("coast")
        assert abs(E[first] - 1.0) < 0.02
        assert np.all(U[first:][np.array(phases[first:]) == "coast"] == 0.0)


def test_energy_control_sign_pumps():
    # dE/dt = c u theta2dot cos theta2, c = 1 (cart), c = -b/w0^2 (rotary): the law's u must make
    # it positive below E0.
    for plant in (CART, ROTARY):
        c = EnergyControl(plant, k=1.0)
        x = np.array([0.0, 0.0, math.pi - 0.3, 0.7])
        c.reset(0.0, x)
        u = c(0.0, x)[0]
        Edot = float(np.gradient([link_energy(plant)(x + s * plant.f(x, u)) for s in (-1e-6, 0, 1e-6)], 1e-6)[1])
        assert Edot > 0


@pytest.mark.parametrize("plant,k,arm,q", [(CART, 2.0, (0.2, 1.0), (0.01, 0.01, 1.0, 0.1)), (ROTARY, 5.0, (3.0, 4.0), (1.0, 1.0, 10.0, 1.0))])
def test_energy_control_with_arm_term_is_caught(plant, k, arm, q):
    c = EnergyControl(plant, k=k, delta=0.02, arm=arm)
    # theta1dot is not 0 when the coast starts, so on the rotary model the theta1dot^2 term of
    # (3.16) still moves E a little: only the band is checked.
    swing_and_catch(plant, c, q, 30.0, 0.02, conserved=False)


# -- errors ---------------------------------------------------------------------------------


def test_bad_input():
    # the link is asked of the plant (Plant.vertical_link()): the damped pendulum has none
    with pytest.raises(ParameterError, match="pendulum has no single vertical link") as e:
        link_energy(load("pendulum"))
    assert e.value.code == "wrong-plant"
    with pytest.raises(ParameterError, match="Plant"):
        SwingUpPulse("cart_pendulum")  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="delta"):
        SwingUpPulse(CART, delta=1.5)
    with pytest.raises(ParameterError, match="h"):
        SwingUpPulse(CART, h=0.0)
    with pytest.raises(ParameterError, match="u_max"):
        EnergyControl(CART, u_max=float("nan"))
    with pytest.raises(ParameterError, match="m2l2 = -0.1 has no vertical link that hangs down") as e:
        link_energy(load("rotary_pendulum", m2l2=-0.1))
    assert e.value.code == "wrong-plant"
    c = SwingUpPulse(CART)
    with pytest.raises(ShapeError, match=r"\(4,\)"):
        c.reset(0.0, np.zeros(3))
    c.reset(0.0, np.zeros(4))
    with pytest.raises(ParameterError, match="finite"):
        c(0.0, np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(ShapeError):
        link_energy(CART)(np.zeros((2, 3)))
