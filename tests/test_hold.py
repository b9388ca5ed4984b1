"""The hold's per-sample arithmetic (dmdl/control/hold.py, base.py, roa.py, certify.py).

At every control sample a hold evaluates its law ``u = u_eq - k (x - x*) + v`` and its region's
guard; both are scalar Python on small states.  These check that path against the plain formulas:
the wrapped state error, the law, and the guard's margin against the documented ``margin()``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dmdl.control.base import wrap_pi, wrapped_error
from dmdl.control.certify import certified_region
from dmdl.control.hold import HoldController
from dmdl.control.lqr import lqr
from dmdl.control.roa import region_of_attraction
from dmdl.plants import load


def test_wrapped_error_wraps_only_the_angles():
    x = np.array([3 * math.pi + 0.1, 7.0, -math.pi, -5 * math.pi - 0.2])
    d = wrapped_error(x, np.zeros(4), (0, 2, 3))
    np.testing.assert_allclose(d, [-math.pi + 0.1, 7.0, -math.pi, math.pi - 0.2], atol=1e-12)


def test_wrap_edges_match_python_modulo():
    # exactly +-pi, multiples of 2 pi and -0.0 go where Python's % puts them
    for e in (math.pi, -math.pi, 2 * math.pi, -2 * math.pi, -0.0, 0.0, 1e-300, 101 * math.pi):
        assert wrapped_error(np.array([e]), np.zeros(1), (0,))[0] == (e + math.pi) % (2 * math.pi) - math.pi


def test_the_batch_wrap_has_the_bits_of_python_modulo():
    # wrap_pi (the batch laws and region guards) against Python's own % on floats, the single
    # run's wrap: random angles over many turns, tiny ones, and each branch's edges and their
    # neighbours, non-finite and huge values included
    rng = np.random.default_rng(5)
    pi, tau = math.pi, 2 * math.pi
    edges = np.array([0.0, -0.0, pi, -pi, tau, -tau, 3 * pi, -3 * pi, tau - pi, -tau - pi, 2 * tau - pi,
                      3 * tau - pi, math.nan, math.inf, -math.inf, 1e300, -1e300, 5e-324, -5e-324])
    v = np.concatenate([rng.uniform(-40.0, 40.0, 20_000), rng.normal(0.0, 1e-3, 2_000), edges,
                        np.nextafter(edges, math.inf), np.nextafter(edges, -math.inf)])
    with np.errstate(invalid="ignore"):
        got = wrap_pi(v)
    want = np.array([(e + pi) % tau - pi if math.isfinite(e) else math.nan for e in v.tolist()])
    fin = np.isfinite(want)
    assert np.array_equal(np.isnan(got), ~fin)  # NaN where % gives NaN (its sign bit may differ)
    assert got[fin].tobytes() == want[fin].tobytes()
    assert np.all(np.abs(got[fin]) <= pi)  # [-pi, pi), or pi itself where w + 2 pi rounds up to 2 pi


def _hold(plant_name: str, point: str):
    plant = load(plant_name)
    A, B = plant.linearize(point)
    K, S, _ = lqr(A, B, np.eye(plant.n_states), np.eye(1))
    region = region_of_attraction(A, B, S, plant.u_max, center=plant.equilibrium(point), angles=plant.angle_mask)
    return plant, region, K


@pytest.mark.parametrize("plant_name, point", [("cart_pendulum", "up"), ("rotary_pendulum", "up"),
                                               ("rotary_double_pendulum", "up_down")])
def test_the_law_and_the_guard_are_the_formulas(plant_name, point):
    plant, region, K = _hold(plant_name, point)
    x_star = plant.equilibrium(point)
    rng = np.random.default_rng(7)
    xs = x_star + rng.normal(0.0, 0.5, (200, plant.n_states)) * 4
    ctrl = HoldController(K, x_star, angles=plant.angle_mask, region=None)  # v = 0
    ctrl.reset(0.0, xs[0])
    # from reset on, the error is the plain difference from the point's copy on the entry turn
    center = x_star.copy()
    for i in np.flatnonzero(plant.angle_mask):
        center[i] += 2 * math.pi * round((xs[0][i] - x_star[i]) / (2 * math.pi))
    for x in xs:
        assert float(ctrl(0.0, x)[0]) == pytest.approx(float(-K[0] @ (x - center)), rel=1e-12, abs=1e-12)
    # the guard's hot path is the documented normalised margin
    np.testing.assert_allclose([region.guard_margin(x) for x in xs], region.margin(xs, normalized=True),
                               rtol=1e-9, atol=1e-9)
    cert = certified_region(plant, region, K, x_star, np.zeros(1), 60.0)
    if not cert.empty:
        np.testing.assert_allclose([cert.guard_margin(x) for x in xs], cert.margin(xs, normalized=True),
                                   rtol=1e-9, atol=1e-9)
