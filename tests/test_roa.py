"""Stationary sets and bounded-input regions of attraction (Section 4.1).

Expected values come from Thm 4.1.1 / Lemma 4.1.1 / Thm 4.1.2 worked by hand on Example (4.30)
and (4.2), from brute-force maximisation with scipy, and from simulating the linear systems
with scipy's solve_ivp.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp
from scipy.optimize import minimize_scalar

from dmdl.control.lqr import lqr, thesis_gain, thesis_riccati
from dmdl.control.roa import region_of_attraction, stationary_set
from dmdl.errors import ControlDesignError, ParameterError, ShapeError

A42 = np.array([[0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]], dtype=float)
B42 = np.array([0, 1, 0, 1], dtype=float)
K322 = np.array([[10, -1, 0, 0], [-1, 10, 0, -12], [0, 0, 20, 5], [0, -12, 5, 17]], dtype=float)
A430 = np.array([[1, 2], [0, -1]], dtype=float)
B430 = np.array([2, 1], dtype=float)
K430 = np.array([[2, -1], [-1, 3]], dtype=float)


def random_spd(rng, n):
    M = rng.normal(size=(n, n))
    return M @ M.T + 0.1 * np.eye(n)


def sample_in_L(rng, region, count, v_range=None, shrink=0.999):
    """Points built inside E(K, v) for random v in V, independently of Region's own test."""
    st = region.stationary
    lo, hi = v_range if v_range is not None else st.V
    C = np.linalg.cholesky(region.K)  # K = C C'
    n = region.K.shape[0]
    vs, xs = [], []
    for _ in range(count):
        v = rng.uniform(lo, hi)
        alpha = region.alpha(v)
        d = rng.normal(size=n)
        d /= np.linalg.norm(d)
        r = shrink * rng.uniform() ** (1.0 / n)
        dx = np.linalg.solve(C.T, d) * np.sqrt(alpha) * r  # dx'K dx = alpha r^2
        vs.append(v)
        xs.append(st.point(v) + dx)
    return np.array(vs), np.array(xs)


def simulate(A, b, k, v, x0, u_max=1.0, T=40.0):
    """The saturated affine law u = sat(-k x + v) on the linear system, by scipy.

    ``v`` of shape (N,) and ``x0`` of shape (N, n) simulate N initial states in one call.
    """
    v = np.asarray(v, dtype=float)
    x0 = np.asarray(x0, dtype=float)
    shape = x0.shape

    def rhs(t, y):
        X = y.reshape(shape)
        u = np.clip(-(X @ k) + v, -u_max, u_max)
        return (X @ A.T + u[..., None] * b).ravel()

    return solve_ivp(rhs, (0.0, T), x0.ravel(), rtol=1e-9, atol=1e-12).y[:, -1].reshape(shape)


def brute_margin(region, x):
    """max over v of sqrt(alpha_v) - ||x - x_v||_K by scipy's bounded scalar minimiser."""
    st = region.stationary

    def neg(v):
        z = x - st.point(v)
        return -(np.sqrt(region.alpha(v)) - np.sqrt(z @ region.K @ z))

    res = minimize_scalar(neg, bounds=st.V, method="bounded", options={"xatol": 1e-12})
    return -res.fun


# --- Thm 4.1.1 on Example (4.30), by hand ---------------------------------------------------


def test_stationary_set_430_by_hand():
    # A - bb'K = [[-5, 0], [-3, -2]] (b'K = (3, 1)); its inverse is (1/10)[[-2, 0], [3, -5]],
    # so w = -(A - bb'K)^-1 b = (0.4, -0.1) and c = b'K(A - bb'K)^-1 b + 1 = -(3, 1).(0.4, -0.1) + 1
    # = -0.1 = det A / det(A - bb'K) = -1/10.  Hence V = [-10, 10] and X joins (-4, 1) to (4, -1).
    st = stationary_set(A430, B430, K430)
    assert st.kind == "segment"
    assert np.allclose(st.w, [0.4, -0.1], atol=1e-12)
    assert st.c == pytest.approx(-0.1, abs=1e-12)
    assert st.V == pytest.approx((-10.0, 10.0), abs=1e-10)
    assert np.allclose(st.point(10.0), [4.0, -1.0])
    assert st.u_v(5.0) == pytest.approx(-0.5)
    assert np.allclose(st.point([1.0, -2.0]), [[0.4, -0.1], [-0.8, 0.2]])
    # a stationary point really is one: A x_v + b u_v = 0
    assert np.allclose(A430 @ st.point(7.0) + B430 * st.u_v(7.0), 0, atol=1e-12)
    assert stationary_set(A430, B430, K430, u_max=2.0).V == pytest.approx((-20.0, 20.0))


def test_alpha_430_by_hand():
    # (4.27): b'Kb = (3, 1).(2, 1) = 7, alpha_v = (1 - 0.1 |v|)^2 / 7
    region = region_of_attraction(A430, B430, K430, 1.0)
    assert region.kind == "segment"
    assert region.alpha(0.0) == pytest.approx(1 / 7, abs=1e-12)
    assert region.alpha(5.0) == pytest.approx(0.25 / 7, abs=1e-12)
    assert np.allclose(region.alpha([-10.0, 10.0, 12.0]), 0.0)


# --- Lemma 4.1.1 and Remark 4.1.2 on (4.2) --------------------------------------------------


def test_lemma_411_on_42_for_random_Q():
    rng = np.random.default_rng(11)
    kerA = scipy.linalg.null_space(A42)[:, 0]
    for _ in range(6):
        Q = random_spd(rng, 4)
        K = thesis_riccati(A42, B42, Q)
        Acl = A42 - np.outer(B42, B42 @ K)
        assert B42 @ K @ np.linalg.solve(Acl, B42) == pytest.approx(-1.0, abs=1e-9)
        st = stationary_set(A42, B42, K)
        assert st.kind == "line" and st.v_max == np.inf
        assert abs(st.w @ kerA) / np.linalg.norm(st.w) == pytest.approx(1.0, abs=1e-9)
        region = region_of_attraction(A42, B42, K, 1.0)
        assert region.kind == "line"
        # Remark 4.1.2: u_v = 0 and alpha_v = 1/(b'Kb) for every v
        assert np.allclose(region.alpha([-50.0, 0.0, 3.0, 1e4]), 1.0 / (B42 @ K @ B42), rtol=1e-12)


def test_lemma_411_converse_on_full_rank():
    # rank A = n (Example 4.30): c != 0 for any Q > 0
    rng = np.random.default_rng(5)
    for _ in range(4):
        K = thesis_riccati(A430, B430, random_spd(rng, 2))
        st = stationary_set(A430, B430, K)
        assert st.kind == "segment"
        Acl = A430 - np.outer(B430, B430 @ K)
        assert st.c == pytest.approx(np.linalg.det(A430) / np.linalg.det(Acl), rel=1e-9)


def test_cylinder_margin_is_the_closed_form_minimum():
    # On a line the margin is sqrt(alpha) - min_t ||x - w t||_K; compare with scipy's minimiser.
    K = thesis_riccati(A42, B42, np.diag([1.0, 2.0, 3.0, 4.0]))
    region = region_of_attraction(A42, B42, K, 1.0)
    w, r = region.stationary.w, np.sqrt(region.alpha0)
    rng = np.random.default_rng(2)
    X = rng.normal(size=(20, 4)) * 0.5 + np.array([3.0, 0, 0, 0])
    for x in X:
        best = minimize_scalar(lambda t: (x - w * t) @ K @ (x - w * t)).fun
        assert region.margin(x) == pytest.approx(r - np.sqrt(best), abs=1e-9)


# --- the margin on a segment ------------------------------------------------------------------


def test_segment_margin_matches_brute_force():
    region = region_of_attraction(A430, B430, K430, 1.0)
    rng = np.random.default_rng(7)
    X = rng.uniform(-5, 5, size=(40, 2)) * [1.0, 0.4]
    got = region.margin(X)
    want = np.array([brute_margin(region, x) for x in X])
    assert np.allclose(got, want, atol=1e-8)
    assert np.any(got > 0) and np.any(got < 0)
    assert np.array_equal(region.contains(X), got >= 0)
    # one state at a time gives the same numbers (vectorisation)
    assert np.allclose([region.margin(x) for x in X[:5]], got[:5], atol=1e-12)
    assert isinstance(region.contains(X[0]), bool)


def test_margin_is_one_lipschitz_in_the_K_norm():
    # max over v of (sqrt(alpha_v) - ||x - x_v||_K) is 1-Lipschitz in ||.||_K: continuity.
    region = region_of_attraction(A430, B430, K430, 1.0)
    rng = np.random.default_rng(8)
    X = rng.uniform(-4, 4, size=(300, 2))
    Y = X + rng.normal(size=(300, 2)) * 0.05
    d = np.sqrt(np.einsum("ij,jk,ik->i", X - Y, K430, X - Y))
    assert np.all(np.abs(region.margin(X) - region.margin(Y)) <= d + 1e-9)


def test_margin_at_a_tip_and_at_the_centre():
    region = region_of_attraction(A430, B430, K430, 1.0)
    assert region.margin([0.0, 0.0]) == pytest.approx(np.sqrt(1 / 7), abs=1e-9)
    assert region.margin([0.0, 0.0], normalized=True) == pytest.approx(1.0, abs=1e-9)
    # the tip x_10 = (4, -1) is the end of X, where alpha = 0: on the boundary
    assert region.margin([4.0, -1.0]) == pytest.approx(0.0, abs=1e-7)
    assert not region.contains([4.3, -1.0])


# --- Thm 4.1.2 against simulation -------------------------------------------------------------


def test_membership_430_against_simulation():
    # Every point built in L converges under u = sat(-b'K x + v) to x_v (Thm 4.1.2), and also
    # with v = best_v(x) chosen by the region.  Observed, not a theorem: for (4.30) the naive
    # Fig. 4.3 law sat(-b'K x) (v = 0) also reaches the stationary set (the origin) from all of them.
    region = region_of_attraction(A430, B430, K430, 1.0)
    k = thesis_gain(B430, K430)
    rng = np.random.default_rng(430)
    vs, X = sample_in_L(rng, region, 200)
    assert np.all(region.contains(X)) and np.all(region.margin(X) >= 0)
    assert np.allclose(simulate(A430, B430, k, vs, X), region.stationary.point(vs), atol=1e-6)
    vb = region.best_v(X)
    assert np.allclose(simulate(A430, B430, k, vb, X), region.stationary.point(vb), atol=1e-6)
    assert np.max(np.linalg.norm(simulate(A430, B430, k, np.zeros(len(X)), X), axis=1)) < 1e-6


def test_points_outside_430_that_cannot_converge():
    # The unstable mode of (4.30): z = x1 + x2 (left eigenvector (1, 1), eigenvalue 1) obeys
    # zdot = z + 3u, so from |z| > 3 no |u| <= 1 brings it back.  Such points must be outside L,
    # and the saturated law must indeed fail from them.
    region = region_of_attraction(A430, B430, K430, 1.0)
    k = thesis_gain(B430, K430)
    rng = np.random.default_rng(9)
    X = []
    for _ in range(20):
        z = rng.choice([-1, 1]) * rng.uniform(3.1, 6.0)
        x1 = rng.uniform(-3, 3)
        X.append([x1, z - x1])
    X = np.array(X)
    assert np.all(region.margin(X) < 0) and not np.any(region.contains(X))
    xf = simulate(A430, B430, k, np.zeros(len(X)), X, T=10.0)
    assert np.all(np.abs(xf.sum(axis=1)) > 100.0)
    xf = simulate(A430, B430, k, region.best_v(X), X, T=10.0)
    assert np.all(np.abs(xf.sum(axis=1)) > 100.0)


def test_membership_42_against_simulation():
    # On the cylinder (4.2) the affine law with v = best_v converges to x_v in Ker A.
    K = thesis_riccati(A42, B42, np.eye(4))
    region = region_of_attraction(A42, B42, K, 1.0)
    k = thesis_gain(B42, K)
    rng = np.random.default_rng(42)
    vs, X = sample_in_L(rng, region, 80, v_range=(-4.0, 4.0))
    assert np.all(region.contains(X))
    xf = simulate(A42, B42, k, vs, X, T=60.0)
    assert np.allclose(xf, region.stationary.point(vs), atol=1e-6)
    xf = simulate(A42, B42, k, region.best_v(X), X, T=60.0)
    assert np.allclose(xf[:, 1:], 0.0, atol=1e-6)  # at rest in Ker A = span(e1)


def test_naive_law_is_not_the_theorem_law_on_the_cylinder():
    # x_v = w v with theta1 = 4 is a stationary point of (4.7) (inside L), but there the naive
    # sat(-b'K x) saturates at once and the upright link falls: L is L for the affine law only.
    K = thesis_riccati(A42, B42, np.eye(4))
    region = region_of_attraction(A42, B42, K, 1.0)
    st = region.stationary
    x0 = st.point(4.0 / st.w[0])
    assert region.contains(x0) and x0[0] == pytest.approx(4.0)
    k = thesis_gain(B42, K)
    assert np.allclose(simulate(A42, B42, k, region.best_v(x0), x0, T=20.0), x0, atol=1e-9)
    assert abs(simulate(A42, B42, k, 0.0, x0, T=20.0)[2]) > 10.0


def test_lqr_gain_with_S_as_lyapunov_matrix():
    # gain=k: alpha_v = (1 - |u_v|)^2 / (k S^-1 k'); simulate u = sat(-k x + v).
    Q = np.eye(2)
    Kl, S, _ = lqr(A430, B430, Q, 1.0)
    region = region_of_attraction(A430, B430, S, 1.0, gain=Kl)
    k = Kl[0]
    assert region.alpha(0.0) == pytest.approx(1.0 / (k @ np.linalg.solve(S, k)), rel=1e-12)
    rng = np.random.default_rng(1)
    vs, X = sample_in_L(rng, region, 25)
    assert np.allclose(simulate(A430, B430, k, vs, X), region.stationary.point(vs), atol=1e-6)


def test_explicit_thesis_gain_reduces_to_the_thesis_alpha():
    # k = b'K: k K^-1 k' = b'Kb, the same region as the default.
    base = region_of_attraction(A430, B430, K430, 1.0)
    same = region_of_attraction(A430, B430, K430, 1.0, gain=thesis_gain(B430, K430))
    X = np.random.default_rng(0).uniform(-4, 4, size=(50, 2))
    assert np.allclose(base.margin(X), same.margin(X), atol=1e-12)


def test_multi_input_ellipsoid():
    # B = I: alpha = min_i u_i^2 / (k_i S^-1 k_i'); the boundary point along each direction.
    B = np.eye(2)
    Kl, S, _ = lqr(A430, B, np.eye(2), np.eye(2))
    u_max = np.array([1.0, 0.5])
    region = region_of_attraction(A430, B, S, u_max, gain=Kl)
    assert region.kind == "point" and region.stationary is None
    Sinv = np.linalg.inv(S)
    alpha = min(u_max[i] ** 2 / (Kl[i] @ Sinv @ Kl[i]) for i in range(2))
    assert region.alpha0 == pytest.approx(alpha, rel=1e-12)
    for d in ([1.0, 0.0], [0.3, -1.0]):
        d = np.array(d) / np.sqrt(np.array(d) @ S @ np.array(d))
        assert region.margin(d * np.sqrt(alpha)) == pytest.approx(0.0, abs=1e-12)
        x0 = 0.99 * d * np.sqrt(alpha)
        assert region.contains(x0) and not region.contains(1.01 * d * np.sqrt(alpha))
        rhs = lambda t, x: A430 @ x + B @ np.clip(-Kl @ x, -u_max, u_max)  # noqa: E731
        assert np.linalg.norm(solve_ivp(rhs, (0, 40), x0, rtol=1e-9, atol=1e-12).y[:, -1]) < 1e-6


# --- plant coordinates: centre, angles, feed-forward, limits ---------------------------------


def test_angle_wrapping_and_centre():
    K = thesis_riccati(A42, B42, np.eye(4))
    center = np.array([0.0, 0.0, np.pi, 0.0])
    region = region_of_attraction(A42, B42, K, 1.0, center=center, angles=np.array([True, False, True, False]))
    plain = region_of_attraction(A42, B42, K, 1.0)
    rng = np.random.default_rng(4)
    dX = rng.normal(size=(30, 4)) * 0.3
    X = center + dX
    m = region.margin(X)
    assert np.allclose(m, plain.margin(dX), atol=1e-12)
    for i in (0, 2):
        shift = np.zeros(4)
        shift[i] = 2 * np.pi
        assert np.allclose(region.margin(X + shift), m, atol=1e-9)
        assert np.allclose(region.margin(X - 3 * shift), m, atol=1e-9)
    # a velocity is not an angle: 2 pi on it changes everything
    assert region.margin(center + [0, 2 * np.pi, 0, 0]) < 0
    # on a segment too (Example 4.30 with x1 declared an angle)
    seg = region_of_attraction(A430, B430, K430, 1.0, angles=np.array([True, False]))
    Y = rng.uniform(-2, 2, size=(30, 2))
    assert np.allclose(seg.margin(Y + [2 * np.pi, 0]), seg.margin(Y), atol=1e-9)


def test_feed_forward_uses_part_of_the_bound():
    X = np.random.default_rng(6).uniform(-3, 3, size=(40, 2))
    with_ff = region_of_attraction(A430, B430, K430, 1.0, u_eq=-0.4)
    smaller = region_of_attraction(A430, B430, K430, 0.6)
    assert np.allclose(with_ff.margin(X), smaller.margin(X), atol=1e-9)
    assert with_ff.stationary.V == pytest.approx((-6.0, 6.0))
    empty = region_of_attraction(A430, B430, K430, 1.0, u_eq=1.0)
    assert empty.empty and not empty.contains([0.0, 0.0])
    assert not np.any(empty.contains(X)) and np.all(empty.margin(X) < 0)
    assert "empty" in empty.describe()


def test_limit_bounds_the_region():
    K = thesis_riccati(A42, B42, np.eye(4))
    region = region_of_attraction(A42, B42, K, 1.0, limit=[1.0, np.inf, np.inf, np.inf])
    st = region.stationary
    inside = st.point(0.5 / st.w[0])  # theta1 = 0.5, at rest
    outside = st.point(1.5 / st.w[0])  # theta1 = 1.5: in L, but beyond the trusted box
    assert region.contains(inside) and not region.contains(outside)
    assert region.margin(outside) < 0 <= region.margin(inside)
    assert "limited" in region.describe()


def test_describe_names_the_shape():
    assert "union of ellipsoids" in region_of_attraction(A430, B430, K430, 1.0).describe()
    K = thesis_riccati(A42, B42, np.eye(4))
    assert "hyper-cylinder along Ker A" in region_of_attraction(A42, B42, K, 1.0).describe()


# --- refusals ----------------------------------------------------------------------------------


def test_printed_K_322_is_refused_as_a_lyapunov_matrix():
    # The Q that (4.5) needs for the printed K is indefinite (see test_lqr), so the ellipsoids of
    # Thm 4.1.2 are not invariant for it: refused, not silently used.
    with pytest.raises(ControlDesignError, match="not a Lyapunov matrix"):
        region_of_attraction(A42, B42, K322, 1.0)


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(u_max=0.0), ParameterError, r"u_max: expected bounds > 0"),
        (dict(u_max=np.nan), ParameterError, r"u_max: expected finite"),
        (dict(K=-K430), ParameterError, r"K: expected a positive definite"),
        (dict(K=np.eye(3)), ShapeError, r"K: expected a square matrix of shape \(2, 2\)"),
        (dict(b=[1, 2, 3]), ShapeError, r"B: expected shape \(2,\)"),
        (dict(gain=[1.0, 2.0, 3.0]), ShapeError, r"gain: expected shape \(2,\)"),
        (dict(gain=[0.0, 0.0]), ControlDesignError, r"not Hurwitz"),
        (dict(center=[0.0]), ShapeError, r"center: expected shape \(2,\)"),
        (dict(angles=[1, 0]), ShapeError, r"angles: expected a boolean mask"),
        (dict(limit=[1.0, 0.0]), ParameterError, r"limit: expected bounds > 0"),
        (dict(limit=[1.0, np.nan]), ParameterError, r"limit: expected bounds > 0"),
        (dict(u_eq=[0.1, 0.2]), ShapeError, r"u_eq: expected a number or shape \(1,\)"),
    ],
)
def test_bad_region_input(kwargs, error, message):
    args = dict(A=A430, b=B430, K=K430, u_max=1.0)
    args.update(kwargs)
    A, b, K, u_max = args.pop("A"), args.pop("b"), args.pop("K"), args.pop("u_max")
    with pytest.raises(error, match=message):
        region_of_attraction(A, b, K, u_max, **args)


def test_bad_state_and_stationary_input():
    region = region_of_attraction(A430, B430, K430, 1.0)
    with pytest.raises(ShapeError, match=r"expected x of shape \(2,\) or \(N, 2\), got \(3,\)"):
        region.margin([1.0, 2.0, 3.0])
    with pytest.raises(ShapeError, match=r"got \(2, 3\)"):
        region.contains(np.zeros((2, 3)))
    with pytest.raises(ShapeError, match="single input"):
        stationary_set(A430, np.eye(2), K430)
    with pytest.raises(ParameterError, match="u_max: expected one finite bound > 0"):
        stationary_set(A430, B430, K430, u_max=-1.0)


@pytest.mark.skipif(
    importlib.util.find_spec("dmdl.plants.rotary_double") is None, reason="rotary_double model not written yet"
)
def test_rotary_double_down_down_region_is_a_cylinder_along_theta1():
    # (3.14) has rank A = n - 1 with Ker A = span(e1) (theta1 is free): Lemma 4.1.1 makes L a
    # cylinder along theta1 for the Chapter 6 LQR gain too (c = det A / det(A - bk) = 0).
    from dmdl.plants import load

    plant = load("rotary_double_pendulum")
    x = plant.equilibrium("down_down")
    A, B = plant.linearize(x, 0.0)
    K, S, _ = lqr(A, B, 100 * np.eye(6), 1.0)
    region = region_of_attraction(A, B, S, 1.0, gain=K, center=x, angles=plant.angle_mask)
    assert region.kind == "line"
    assert abs(region.stationary.w[0]) / np.linalg.norm(region.stationary.w) == pytest.approx(1.0, abs=1e-9)
    # a turn of theta1 away, at rest: still in L, with the same margin as the equilibrium itself
    assert region.margin(x + [2.5, 0, 0, 0, 0, 0]) == pytest.approx(region.margin(x), abs=1e-9)
