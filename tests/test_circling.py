"""Circling orbits (Sections 6.2, 6.3): up-down hold -> transition -> top link circling.

The acceptance scenario: the rotary double pendulum of (3.11), sample-and-hold at 50 Hz (the
double pendulum rig's rate, Section 3.2), input saturated at |u| <= 50 rad/s^2.  That bound: in
the orbit the top link passes the bottom at about 2 sqrt(m3 g l3 / I3) ~ 11 rad/s or more; its
centrifugal pull on the first link, m3 l3 L2 theta3dot^2 ~ 0.07 N m, needs an arm acceleration of
about m3 l3 L2 w^2 / ((m2 l2 + m3 L2) L1) ~ 14 rad/s^2 just to be cancelled, so the single rig's
20 rad/s^2 leaves no margin, while 50 (the rotary_double_pendulum model's default) does.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from dmdl.control.base import LinearFeedback
from dmdl.control.circling import (
    CIRCLING_K,
    CirclingController,
    TransitionController,
    top_link_energy,
)
from dmdl.errors import ParameterError, ShapeError

G, L1, L2, M2L2, M3L3, M3, I2, I3 = 9.81, 0.32, 0.264, -0.0042, 0.0023, 0.0795, 0.0241, 7.5642e-4
J2, C23, GL2 = I2 + M3 * L2**2, M3L3 * L2, M2L2 + M3 * L2
U_MAX, DT = 50.0, 0.02


def f311(x: np.ndarray, u: float) -> np.ndarray:
    """(3.11) with mu2 = mu3 = 0, solved for the accelerations (written here from the thesis)."""
    _, w1, t2, w2, t3, w3 = x
    c, s = np.cos(t2 - t3), np.sin(t2 - t3)
    r2 = (0.5 * J2 * np.sin(2 * t2) + C23 * np.cos(t2) * np.sin(t3)) * w1**2 - C23 * w3**2 * s + GL2 * G * np.sin(t2) - u * GL2 * L1 * np.cos(t2)
    r3 = (0.5 * I3 * np.sin(2 * t3) + C23 * np.sin(t2) * np.cos(t3)) * w1**2 + C23 * w2**2 * s + M3L3 * G * np.sin(t3) - u * M3L3 * L1 * np.cos(t3)
    det = J2 * I3 - (C23 * c) ** 2
    return np.array([w1, u, w2, (I3 * r2 - C23 * c * r3) / det, w3, (-C23 * c * r2 + J2 * r3) / det])


def rk4_hold(x: np.ndarray, u: float, n: int = 8) -> np.ndarray:
    h = DT / n
    for _ in range(n):
        k1 = f311(x, u)
        k2 = f311(x + h / 2 * k1, u)
        k3 = f311(x + h / 2 * k2, u)
        k4 = f311(x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def lin312(th2: float, th3: float) -> tuple[np.ndarray, np.ndarray]:
    c = np.cos(th2 - th3)
    Mm = np.array([[J2, C23 * c], [C23 * c, I3]])
    rows = np.linalg.solve(Mm, np.array([[GL2 * G * np.cos(th2), 0, 0, 0], [0, 0, M3L3 * G * np.cos(th3), 0]]))
    b46 = np.linalg.solve(Mm, np.array([-GL2 * L1 * np.cos(th2), -M3L3 * L1 * np.cos(th3)]))
    A = np.zeros((6, 6))
    A[0, 1] = A[2, 3] = A[4, 5] = 1.0
    A[3, 2:], A[5, 2:] = rows
    return A, np.array([0, 1.0, 0, b46[0], 0, b46[1]])


def k_updown() -> np.ndarray:
    A, b = lin312(0.0, np.pi)
    P = sla.solve_continuous_are(A, b[:, None], np.diag([0.01, 0.02, 1, 0.1, 10, 1]), np.eye(1))
    return (b[None, :] @ P)[0]


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def run(x0, second, T: float, hold_for: float = 1.0):
    hold = LinearFeedback(k_updown(), [0, 0, 0, 0, np.pi, 0], wrap=[1, 0, 1, 0, 1, 0])
    hold.reset(0.0, x0)
    cur, x = hold, np.array(x0, float)
    xs, us, phases = [x], [], []
    for i in range(int(round(T / DT))):
        t = i * DT
        if cur is hold and t >= hold_for - 1e-9:
            cur = second
            cur.reset(t, x)
        u = float(np.clip(cur(t, x)[0], -U_MAX, U_MAX))  # the executor saturates what it sends
        us.append(u)
        phases.append("hold" if cur is hold else cur.phase)
        x = rk4_hold(x, u)
        xs.append(x)
    return np.array(xs), np.array(us), phases


def test_up_down_gain_is_the_printed_one():
    # Section 6.1 item 3 (the hold this manoeuvre starts from); the printed gain, re-derived
    # independently by standard LQR (R = 1) on (3.12)
    assert np.allclose(k_updown(), [-0.1, -0.5582, -81.8311, -34.4866, 6.4736, 1.2933], atol=1e-3)


def test_default_gains_are_the_documented_lqr_design():
    Ar = np.array([[0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, GL2 * G / J2, 0]])
    br = np.array([0, 1, 0, -GL2 * L1 / J2])
    P = sla.solve_continuous_are(Ar, br[:, None], np.diag([1, 1, 100, 1]), np.eye(1))
    assert np.allclose(CIRCLING_K, -(br[None, :] @ P)[0], atol=1e-3)


@pytest.mark.slow
@pytest.mark.parametrize(
    "x0",
    [
        [0.0, 0.0, 0.05, 0.0, np.pi + 0.05, 0.0],
        [0.2, -0.1, -0.03, 0.08, np.pi - 0.08, 0.25],
    ],
)
def test_transition_then_circling_acceptance(x0):
    xs, us, phases = run(x0, TransitionController(), T=25.0)
    assert "circling" in phases, "the top link never reached upright"
    i_sw = phases.index("circling")
    assert phases[i_sw - 1] == "transition"
    # the top link completes >= 5 revolutions after the switch (here: about 30 in 14 s) ...
    revs = abs(xs[-1, 4] - xs[i_sw, 4]) / (2 * np.pi)
    assert revs >= 5.0
    # ... turning one way: theta3dot keeps its sign through the last 5 s of the orbit
    tail = xs[-250:, 5]
    assert np.all(tail > 0) or np.all(tail < 0)
    # while the first vertical link stays within 0.6 rad of upright the whole time
    assert np.abs(wrap(xs[:, 2])).max() < 0.6
    assert np.abs(us).max() <= U_MAX


@pytest.mark.slow
def test_printed_law_without_energy_regulation_circles_but_speeds_up():
    # gamma constant (the printed law): >= 5 turns within 0.6 rad, but no friction means the top
    # link keeps gaining energy; the documented reason for the regulated default.
    x0 = [0.0, 0.0, 0.05, 0.0, np.pi + 0.05, 0.0]
    c = TransitionController(circling=CirclingController(energy_ref=None))
    xs, us, phases = run(x0, c, T=16.0)
    i_sw = phases.index("circling")
    bad = np.nonzero(np.abs(wrap(xs[:, 2])) > 0.6)[0]
    end = bad[0] if bad.size else len(xs) - 1
    assert end > i_sw
    assert abs(xs[end, 4] - xs[i_sw, 4]) / (2 * np.pi) >= 5.0
    e = [top_link_energy(x) for x in xs[i_sw:end]]
    assert np.mean(e[-50:]) > 2 * np.mean(e[:50])


def test_circling_law_formula_and_energy_pump_sign():
    c = CirclingController(k=[1, 2, 3, 4], gamma=-2.0, energy_ref=None, theta1_ref=0.0)
    c.reset(0.0, np.zeros(6))
    x = np.array([0.1, 0.2, 0.03, -0.1, 0.4, -3.0])
    assert c(0.0, x)[0] == pytest.approx(0.1 + 0.4 + 0.09 - 0.4 + (-2.0) * (-1.0) * np.cos(0.4))
    # gamma < 0 pumps: dE3/dt from u alone is -u m3 l3 L1 cos(theta3) theta3dot >= 0
    for th3, w3 in [(0.3, 4.0), (2.5, -6.0), (-1.0, 2.0)]:
        u = -2.0 * np.sign(w3) * np.cos(th3)
        assert -u * M3L3 * L1 * np.cos(th3) * w3 >= 0
    reg = CirclingController(gamma=-10.0, energy_ref=0.05, energy_band=0.02)
    assert reg.effective_gamma(np.array([0, 0, 0, 0, 0, 20.0])) == pytest.approx(10.0)  # above E_ref: brake
    assert reg.effective_gamma(np.array([0, 0, 0, 0, np.pi, 0.0])) == pytest.approx(-10.0)


def test_transition_phase_switch_and_bad_input():
    c = TransitionController()
    c.reset(0.0, [0, 0, 0, 0, np.pi, 0])
    assert c.phase == "transition"
    c(0.02, np.array([0, 0, 0, 0, 0.1, 5.0]))
    assert c.phase == "circling" and "upright" in c.phase_reason
    with pytest.raises(ShapeError):
        CirclingController(k=[1, 2, 3])
    with pytest.raises(ShapeError):
        TransitionController(k=[1, 2, 3, 4])
    with pytest.raises(ParameterError):
        CirclingController(gamma=float("nan"))
    with pytest.raises(ParameterError):
        TransitionController(upright_tol=0.0)
    with pytest.raises(ShapeError):
        CirclingController().reset(0.0, np.zeros(4))


def test_model_in_test_matches_the_package_plant():
    from dmdl.plants import load

    plant = load("rotary_double_pendulum")
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.uniform(-3, 3, 6)
        u = float(rng.uniform(-5, 5))
        assert np.allclose(plant.f(x, u), f311(x, u), rtol=1e-9, atol=1e-9)
