"""Pulse trains at any damping c (Thm 2.3.1 redone for ``xddot + c xdot + sin x = u``) and the
design-time check that refuses a turn its train cannot make (dmdl.control.pulses.check_turn).

The plant is integrated here independently of dmdl's model (scipy, the exact continuous input,
segment by segment); the trains must end at rest at ``2 pi n``.  Tolerance 1e-3 rad and rad/s:
the default final rest ``12.5 / sigma(c)`` damps an O(1) residual by exp(-12.5) ~ 4e-6, so a
train that brought the link into the right well ends far inside it; 1e-3 leaves room for the
integration and is still a thousand times smaller than the well (pi).
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from dmdl.control.library import DesignRequest, design
from dmdl.control.pulses import (
    DUMBBELL_T2_REST, MIN_DAMPING, BeanTrain, DumbbellTrain, check_turn, kick_design, settle_time,
)
from dmdl.errors import ControlDesignError, ParameterError
from dmdl.plants import load

DAMPINGS = [0.2, 0.3, 0.5, 1.0, 2.0, 5.0]
TURNS = [1, 2, -1]


def run_exact(train, c, width):
    """(2.5) with damping c under the exact u(t), from rest at 0; max_step width/40 in pulses."""
    x, t0 = np.zeros(2), 0.0
    for t1 in train.breakpoints():
        if t1 <= t0:
            continue
        sol = solve_ivp(lambda t, y: [y[1], -c * y[1] - math.sin(y[0]) + train.u_of_t(t)], (t0, t1), x,
                        method="DOP853", rtol=1e-10, atol=1e-12,
                        max_step=width / 40 if (t1 - t0) <= 1.01 * width else np.inf)
        x, t0 = sol.y[:, -1], t1
    return x


def test_kick_design_is_theorem_2_3_1_at_c_1():
    k = kick_design(1.0)
    assert k.thesis
    assert k.v0 == pytest.approx(2 * math.pi, rel=1e-12)
    assert k.coast == pytest.approx(DUMBBELL_T2_REST, rel=1e-12)
    assert k.v_brake == pytest.approx(math.pi / 2 * math.exp(-math.pi / (3 * math.sqrt(3))), rel=1e-12)
    assert settle_time(1.0) == pytest.approx(25.0)


def test_kick_window_is_the_basin_of_2pi():
    # The window (v_lo, v_hi): kicks just inside it coast to 2 pi; just outside, to 0 or 4 pi.
    for c in (0.2, 1.0, 2.0):
        lo, hi = kick_design(c).window
        for v0, want in ((lo * 0.99, 0.0), (lo * 1.01, 2 * math.pi), (hi * 0.99, 2 * math.pi), (hi * 1.01, 4 * math.pi)):
            sol = solve_ivp(lambda t, y: [y[1], -c * y[1] - math.sin(y[0])], (0, 60 / c), [0.0, v0],
                            rtol=1e-10, atol=1e-12)
            assert sol.y[0, -1] == pytest.approx(want, abs=0.05), (c, v0)
        assert lo < kick_design(c).v0 < hi


@pytest.mark.parametrize("c", DAMPINGS)
@pytest.mark.parametrize("n", TURNS)
def test_dumbbell_turns_n_times_at_any_damping(c, n):
    w = 20.0
    x = run_exact(DumbbellTrain(omega=w, n=n, damping=c), c, 2 * math.pi / w)
    assert abs(x[0] - 2 * math.pi * n) < 1e-3 and abs(x[1]) < 1e-3, (c, n, x)


@pytest.mark.parametrize("c", DAMPINGS)
@pytest.mark.parametrize("n", TURNS)
def test_bean_turns_n_times_at_any_damping(c, n):
    x = run_exact(BeanTrain(omega1=10.0, omega2=100.0, n=n, damping=c), c, math.pi / 10.0)
    assert abs(x[0] - 2 * math.pi * n) < 1e-3 and abs(x[1]) < 1e-3, (c, n, x)


def test_the_c_1_train_turns_a_light_damping_twice():
    # the bug: Thm 2.3.1's c = 1 heights at c = 0.3 kick too hard; the c = 0.3 train does not
    x = run_exact(DumbbellTrain(omega=20.0, beta2=0.002), 0.3, 2 * math.pi / 20)
    assert round((x[0] - 0.0) / (2 * math.pi)) != 1
    # with a 5 s final rest (sigma = 0.15: exp(-0.75)) the link is still swinging, but in the
    # well of 2 pi (measured 0.13 rad): the design check lets it settle there by itself
    x = run_exact(DumbbellTrain(omega=20.0, beta2=0.002, damping=0.3), 0.3, 2 * math.pi / 20)
    assert abs(x[0] - 2 * math.pi) < 0.5
    d = design("dumbbell", request(c=0.3, w=20.0, beta2=0.002))
    assert 0 < d.info["t_settle"] <= settle_time(0.3)


@pytest.mark.parametrize("c", [0.0, -1.0, 0.01, float("nan")])
def test_too_little_damping_is_refused(c):
    with pytest.raises(ParameterError, match="damping") as e:
        DumbbellTrain(damping=c)
    assert e.value.param == "damping" and e.value.code == "bad-parameter"
    with pytest.raises(ParameterError, match="damping"):
        BeanTrain(damping=c)
    assert MIN_DAMPING == 0.05


def request(c=1.0, target=(0.0, 0.0), u_max=100.0, rate=200.0, turns=1, name="pendulum", **params):
    plant = load(name, damping=c) if name == "pendulum" else load(name)
    return DesignRequest(plant=plant, kind="turn", source=np.array(target), target=np.array(target),
                         u_max=np.array([u_max]), rate_hz=rate, params=params, turns=turns)


def test_turn_at_up_is_refused():
    for ctrl in ("dumbbell", "bean"):
        with pytest.raises(ControlDesignError, match="cannot turn") as e:
            design(ctrl, request(target=(math.pi, 0.0)))
        assert e.value.code == "cannot-turn"
        assert "stable equilibrium" in str(e.value) and "x = 3.142" in str(e.value)


@pytest.mark.parametrize("c", [0.3, 1.0, 2.0])
def test_design_checks_the_turn_and_is_cheap(c):
    for ctrl, params in (("dumbbell", {"w": 20.0, "beta2": 0.002}), ("bean", {"w1": 10.0, "w2": 100.0, "beta": 0.002})):
        design(ctrl, request(c=c, turns=3, **params))  # warm
        t0 = time.perf_counter()
        d = design(ctrl, request(c=c, turns=3, **params))
        elapsed = time.perf_counter() - t0
        x_end = d.info["x_end"]
        assert abs(x_end[0] - 6 * math.pi) < 0.05 or d.info["t_settle"] > 0
        assert elapsed < 0.1, elapsed  # measured: 2-10 ms


def test_sampled_check_matches_the_executor_backend():
    # check_turn runs dmdl's own SimBackend sample-and-hold: at 200 Hz, c = 1, a 25 s rest
    tr = DumbbellTrain(omega=20.0, n=2)
    r = check_turn(tr, load("pendulum"), [0.0, 0.0], 200.0, 100.0)
    assert abs(r.x_end[0] - 4 * math.pi) < 1e-3 and abs(r.x_end[1]) < 1e-3 and r.t_settle == 0.0


def test_short_rest_settles_by_itself():
    # a final rest of 0.5 s leaves the link still swinging in the well of 2 pi: the check lets it
    # coast (u = 0 cannot leave the well) and reports how long it took to come to rest
    tr = DumbbellTrain(omega=20.0, beta2=0.02)
    r = check_turn(tr, load("pendulum"), [0.0, 0.0], 200.0, 100.0)
    assert r.t_settle <= settle_time(1.0)


def test_wrong_plant_and_bound_errors_carry_codes():
    with pytest.raises(ParameterError, match="plant pendulum") as e:
        design("dumbbell", DesignRequest(plant=load("counter"), kind="turn", source=np.zeros(1), target=np.zeros(1),
                                         u_max=np.array([100.0]), rate_hz=200.0, params={"w": 20.0}, turns=1))
    assert e.value.code == "wrong-plant"
    with pytest.raises(ParameterError, match=r"w <= 0\.5") as e:
        design("dumbbell", request(u_max=1.0, w=20.0))
    assert e.value.code == "bound-exceeded" and e.value.param == "w"
    # the largest w is the one that fits: the dumbbell's peak is w v0 / pi
    design("dumbbell", request(u_max=40.0, w=20.0))
    with pytest.raises(ParameterError, match="w1 <= ") as e:
        design("bean", request(u_max=10.0, w1=10.0, w2=100.0))
    assert e.value.param == "w1"
    top = float(str(e.value).split("w1 <= ")[1].split()[0])
    with pytest.raises(ParameterError):
        BeanTrain(top * 1.02, 100.0) and _fits(BeanTrain(top * 1.02, 100.0), 10.0)
    assert _fits(BeanTrain(top * 0.999, 100.0), 10.0)


def _fits(train, u_max):
    t = np.linspace(0, train.duration, 4001)
    if np.max(np.abs(train.u_of_t(t))) > u_max:
        raise ParameterError("over")
    return True
