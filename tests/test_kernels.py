"""The compiled per-sample kernels of the hold (dmdl/control/_kernels.c) against the numpy code.

The kernels are an optimisation only: every result must equal the reference path (the one
used when the package is built without a C compiler, or with ``DMDL_NATIVE=0``) to rounding.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dmdl.control import base
from dmdl.control.base import wrapped_error
from dmdl.control.hold import HoldController
from dmdl.control.lqr import lqr
from dmdl.control.roa import region_of_attraction
from dmdl.plants import load

kernels = pytest.importorskip("dmdl.control._kernels")


def _reference_quad(x, c, mask, M):
    d = wrapped_error(x, c, tuple(np.flatnonzero(mask)))
    return float(d @ M @ d)


def test_wrapped_error_wraps_only_the_angles():
    x = np.array([3 * math.pi + 0.1, 7.0, -math.pi, -5 * math.pi - 0.2])
    d = wrapped_error(x, np.zeros(4), (0, 2, 3))
    np.testing.assert_allclose(d, [-math.pi + 0.1, 7.0, -math.pi, math.pi - 0.2], atol=1e-12)


@pytest.mark.parametrize("n", [1, 2, 4, 6])
def test_quad_and_affine_equal_the_numpy_path(n):
    rng = np.random.default_rng(n)
    for _ in range(300):
        x = rng.normal(0.0, 20.0, n)
        c = rng.normal(0.0, 3.0, n)
        mask = (rng.random(n) < 0.5).astype(np.uint8)
        A = rng.normal(size=(n, n))
        M = A @ A.T
        k = rng.normal(size=n)
        q = kernels.quad(x, c, mask, M)
        ref = _reference_quad(x, c, mask, M)
        assert abs(q - ref) <= 1e-12 * max(1.0, abs(ref))
        d = wrapped_error(x, c, tuple(np.flatnonzero(mask)))
        a = kernels.affine(x, c, mask, k, 0.25)
        assert abs(a - (0.25 - float(k @ d))) <= 1e-12 * max(1.0, float(np.abs(k) @ np.abs(d)))


def test_wrap_edges_match_python_modulo():
    # exactly +-pi, multiples of 2 pi and -0.0 go where Python's % puts them
    edges = np.array([math.pi, -math.pi, 2 * math.pi, -2 * math.pi, -0.0, 0.0, 1e-300, 101 * math.pi])
    for e in edges:
        x, c, mask, M = np.array([e]), np.zeros(1), np.ones(1, np.uint8), np.eye(1)
        d = (e + math.pi) % (2 * math.pi) - math.pi
        assert kernels.quad(x, c, mask, M) == d * d
        assert kernels.affine(x, c, mask, np.ones(1), 0.0) == -d


def test_bad_shapes_raise_clear_errors():
    x = np.zeros(3)
    with pytest.raises(ValueError, match="one entry per state"):
        kernels.quad(x, np.zeros(2), np.zeros(3, np.uint8), np.eye(3))
    with pytest.raises(ValueError, match="n x n"):
        kernels.quad(x, np.zeros(3), np.zeros(3, np.uint8), np.eye(2))
    with pytest.raises(ValueError, match="one entry per state"):
        kernels.affine(x, np.zeros(3), np.zeros(3, np.uint8), np.zeros(2), 0.0)
    with pytest.raises(TypeError):
        kernels.quad(x, np.zeros(3), np.zeros(3, np.uint8))
    with pytest.raises(TypeError):
        kernels.quad(np.zeros(3, np.int32), np.zeros(3), np.zeros(3, np.uint8), np.eye(3))


def _hold(plant_name: str, point: str):
    plant = load(plant_name)
    A, B = plant.linearize(point)
    K, S, _ = lqr(A, B, np.eye(plant.n_states), np.eye(1))
    region = region_of_attraction(A, B, S, plant.u_max, center=plant.equilibrium(point),
                                  angles=plant.angle_mask)
    return plant, region, K


@pytest.mark.parametrize("plant_name, point", [("cart_pendulum", "up"), ("rotary_pendulum", "up"),
                                               ("rotary_double_pendulum", "up_down")])
def test_hold_and_region_fast_paths_equal_the_reference(plant_name, point, monkeypatch):
    plant, region, K = _hold(plant_name, point)
    rng = np.random.default_rng(7)
    xs = plant.equilibrium(point) + rng.normal(0.0, 0.5, (200, plant.n_states)) * 4
    fast_ctrl = HoldController(K, plant.equilibrium(point), angles=plant.angle_mask, region=region)
    fast_ctrl.reset(0.0, xs[0])
    fast = [(float(fast_ctrl(0.0, x)[0]), region.guard_margin(x)) for x in xs]
    monkeypatch.setattr(base, "kernels", None)
    region.__dict__.pop("_fast", None)
    slow_ctrl = HoldController(K, plant.equilibrium(point), angles=plant.angle_mask, region=region)
    slow_ctrl.reset(0.0, xs[0])
    assert slow_ctrl._fast is None
    slow = [(float(slow_ctrl(0.0, x)[0]), region.guard_margin(x)) for x in xs]
    np.testing.assert_allclose(np.array(fast), np.array(slow), rtol=1e-12, atol=1e-12)
    # and the margin is the documented one: normalised margin() at the same states
    np.testing.assert_allclose([m for _, m in fast], region.margin(xs, normalized=True), rtol=1e-9, atol=1e-9)
