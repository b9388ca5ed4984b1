"""Pulse atoms on the damped pendulum (Section 2.3): Thm 2.3.1, Thm 2.3.2, Lemma 2.3.1 iii.

Expected values come from the thesis (the turn by 2 pi, the parameters of Thm 2.3.1, the
period of Lemma 2.3.1 i) and from independent simulation of (2.5) with scipy.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from dmdl.control.pulses import BeanTrain, DumbbellTrain, pulse_count, winding_count
from dmdl.errors import ParameterError, ShapeError
from dmdl.plants import load



def rhs(u):
    # (2.5) written out here, independently of the plant model: xddot + xdot + sin x = u.
    return lambda t, y: [y[1], -y[1] - math.sin(y[0]) + u(t)]


def run_exact(train, pulse_width):
    """Integrate (2.5) under the exact continuous u(t), segment by segment (udot may jump at
    the segment edges); max_step is 1/40 of the pulse width inside pulses."""
    x, t0 = np.zeros(2), 0.0
    for t1 in train.breakpoints():
        if t1 <= t0:
            continue
        in_pulse = (t1 - t0) <= 1.01 * pulse_width
        sol = solve_ivp(
            rhs(train.u_of_t), (t0, t1), x, method="DOP853", rtol=1e-10, atol=1e-12,
            max_step=pulse_width / 40 if in_pulse else np.inf,
        )
        x, t0 = sol.y[:, -1], t1
    return x


def run_held(train, rate):
    """Sample-and-hold at ``rate``: the controller is called once per sample and its value held;
    runs of equal held values (the rests) are integrated as one piece."""
    train.reset(0.0, np.zeros(2))
    n = int(round(train.duration * rate))
    tk = np.arange(n + 1) / rate
    uk = np.array([train(t, np.array([99.0, 99.0]))[0] for t in tk[:-1]])  # x is ignored
    x, i = np.zeros(2), 0
    while i < n:
        j = i + 1
        while j < n and uk[j] == uk[i]:
            j += 1
        sol = solve_ivp(lambda t, y, v=uk[i]: [y[1], -y[1] - math.sin(y[0]) + v], (tk[i], tk[j]), x,
                        method="DOP853", rtol=1e-10, atol=1e-12)
        x, i = sol.y[:, -1], j
    return x


T2_REST = math.log(4.0) + 2.0 * math.pi / (3.0 * math.sqrt(3.0))


def test_dumbbell_parameters_of_theorem_2_3_1():
    w = 20.0
    tr = DumbbellTrain(omega=w, alpha3=0.05, beta2=0.002)
    assert tr.alpha1 == pytest.approx(w)
    assert tr.alpha2 == pytest.approx(w / 4 * math.exp(-math.pi / (3 * math.sqrt(3))))
    assert tr.beta1 == pytest.approx(0.05 / T2_REST)
    assert tr.t2 == pytest.approx(2 * math.pi / w + T2_REST)
    # Lemma 2.3.1 i: T_d = 4 pi / w + alpha3/beta1 + alpha3/beta2
    assert tr.period == pytest.approx(4 * math.pi / w + 0.05 / tr.beta1 + 0.05 / 0.002)
    assert DumbbellTrain(omega=w, n=-3).duration == pytest.approx(3 * DumbbellTrain(omega=w).period)
    # The pulses: alpha1 (1 - cos w t) at t = pi/w is 2 alpha1; the negative pulse's bottom -2 alpha2.
    assert tr.u_of_t(math.pi / w) == pytest.approx(2 * w)
    assert tr.u_of_t(tr.t2 + math.pi / w) == pytest.approx(-2 * tr.alpha2)
    assert tr.u_of_t(tr.t1 + 1.0) == 0.0 and tr.u_of_t(-1.0) == 0.0 and tr.u_of_t(tr.duration + 1) == 0.0
    # Lemma 2.3.1 ii: the integrals of the pulses are 2 pi alpha_k / w.
    t = np.linspace(0, tr.t1, 20001)
    assert np.trapezoid(tr.u_of_t(t), t) == pytest.approx(2 * math.pi * tr.alpha1 / w, rel=1e-8)
    t = np.linspace(tr.t2, tr.t3, 20001)
    assert np.trapezoid(tr.u_of_t(t), t) == pytest.approx(-2 * math.pi * tr.alpha2 / w, rel=1e-8)


@pytest.mark.parametrize("w", [10.0, 20.0, 50.0])
def test_dumbbell_turns_pendulum_by_2pi(w):
    # Thm 2.3.1: from rest at 0 to rest at 2 pi (re-derived independently from Thm 2.3.1: < 1e-4 rad).
    x = run_exact(DumbbellTrain(omega=w), 2 * math.pi / w)
    assert abs(x[0] - 2 * math.pi) < 1e-4
    assert abs(x[1]) < 1e-4


def test_dumbbell_sampled_at_1khz():
    x = run_held(DumbbellTrain(omega=20.0), 1000.0)
    assert abs(x[0] - 2 * math.pi) < 0.01
    assert abs(x[1]) < 0.01


@pytest.mark.parametrize("n", [3, -2])
def test_dumbbell_n_turns(n):
    x = run_exact(DumbbellTrain(omega=20.0, n=n), 2 * math.pi / 20.0)
    assert abs(x[0] - 2 * math.pi * n) < 1e-3


def test_dumbbell_with_eps_strips_still_turns():
    # eps > 0: the rests drift by alpha3 eps (Def. 2.3.1); Thm 2.3.1 holds up to O(eps).
    tr = DumbbellTrain(omega=20.0, eps=0.1, alpha3=0.1)
    assert tr.u_of_t(tr.t2) == pytest.approx(-0.1 * 0.1)  # end of the thin strip
    x = run_exact(tr, 2 * math.pi / 20.0)
    assert abs(x[0] - 2 * math.pi) < 1e-3


@pytest.mark.parametrize("w1,w2", [(10.0, 100.0), (20.0, 400.0)])
def test_bean_turns_pendulum_by_2pi(w1, w2):
    tr = BeanTrain(omega1=w1, omega2=w2)
    # The analogue of Thm 2.3.1: net impulse 2 pi over the three arcs (Lemma 2.3.2 ii).
    t = np.linspace(0, tr.s3, 400001)
    assert np.trapezoid(tr.u_of_t(t), t) == pytest.approx(2 * math.pi, rel=1e-6)
    assert tr.u_of_t(tr.s1) == pytest.approx(2 * tr.alpha1)  # top of the slow arc
    assert tr.u_of_t(tr.s2) == pytest.approx(-2 * tr.alpha2)  # bottom of the fast arc
    x = run_exact(tr, math.pi / w1)
    assert abs(x[0] - 2 * math.pi) < 1e-3
    assert abs(x[1]) < 1e-3


def test_bean_n_turns_and_sampled():
    x = run_exact(BeanTrain(omega1=10.0, omega2=100.0, n=-2), math.pi / 10.0)
    assert abs(x[0] + 4 * math.pi) < 1e-3
    x = run_held(BeanTrain(omega1=10.0, omega2=100.0), 1000.0)
    assert abs(x[0] - 2 * math.pi) < 0.01


def test_winding_count_counts_pulses():
    # Lemma 2.3.1 iii: the (u, udot) flow is clockwise, so each pair winds -1 about the origin.
    for n in (3, -2):
        tr = DumbbellTrain(omega=20.0, n=n)
        t = np.linspace(0, tr.duration, 100001)
        exact = winding_count(t, tr.u_of_t(t), tr.u_of_t(t, 1), tr.u_of_t(t, 2))
        assert exact == pytest.approx(-abs(n), abs=1e-3)
        assert winding_count(t, tr.u_of_t(t)) == pytest.approx(-abs(n), abs=0.01)  # finite differences
        pos, neg = pulse_count(t, tr.u_of_t(t), level=0.5 * tr.alpha2)
        assert (pos, neg) == (abs(n), abs(n))
    # Lemma 2.3.2 iii: a bean winds once about (alpha1, 0).
    tr = BeanTrain(n=2)
    t = np.linspace(0, tr.duration, 200001)
    assert winding_count(t, tr.u_of_t(t), tr.u_of_t(t, 1), centre=tr.alpha1) == pytest.approx(-2, abs=1e-3)
    assert winding_count(t, tr.u_of_t(t), centre=tr.alpha1) == pytest.approx(-2, abs=0.05)
    # A circle not around the centre winds 0; sin about the origin winds -1 per period.
    t = np.linspace(0, 3, 30001)
    assert winding_count(t, 5 + np.sin(2 * math.pi * t)) == pytest.approx(0, abs=1e-9)
    assert winding_count(t, np.sin(2 * math.pi * t)) == pytest.approx(-3, abs=1e-6)


def test_controller_interface_ignores_state():
    tr = DumbbellTrain(omega=20.0)
    tr.reset(10.0, np.zeros(2))
    assert tr(10.0 + math.pi / 20, np.array([1.0, 2.0]))[0] == pytest.approx(40.0)
    assert not tr.finished(10.0 + tr.period - 0.1, np.zeros(2))
    assert tr.finished(10.0 + tr.period, np.zeros(2))


def test_analog_counter_advances_one_per_pulse():
    # Section 2.1: xdot = -sin(2 pi x) + u counts pulses; a pulse of height 1.2 (1 - cos 2 pi t)
    # over 1 s pushes x past the next half-integer, and u = 0 settles it at the next integer.
    counter = load("counter")
    x = np.zeros(1)
    for k in range(1, 4):
        sol = solve_ivp(lambda t, y: counter.f(y, 1.2 * (1 - math.cos(2 * math.pi * t))), (0, 1), x, rtol=1e-10, atol=1e-12)
        sol = solve_ivp(lambda t, y: counter.f(y, 0.0), (0, 5), sol.y[:, -1], rtol=1e-10, atol=1e-12)
        x = sol.y[:, -1]
        assert x[0] == pytest.approx(k, abs=1e-4)


def test_bad_parameters():
    with pytest.raises(ParameterError, match="omega"):
        DumbbellTrain(omega=0.0)
    with pytest.raises(ParameterError, match="nonzero integer"):
        DumbbellTrain(n=0)
    with pytest.raises(ParameterError, match="nonzero integer"):
        DumbbellTrain(n=1.5)  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="eps"):
        DumbbellTrain(eps=-0.1)
    with pytest.raises(ParameterError, match="omega2 > omega1"):
        BeanTrain(omega1=10.0, omega2=5.0)
    with pytest.raises(ParameterError):
        DumbbellTrain(alpha3=float("nan"))
    with pytest.raises(ShapeError, match="same shape"):
        winding_count(np.linspace(0, 1, 10), np.zeros(9))
    with pytest.raises(ParameterError, match="increasing"):
        winding_count(np.zeros(5), np.zeros(5))
