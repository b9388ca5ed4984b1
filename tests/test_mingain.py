"""Minimal-gain design (Section 5.4, Thm 5.4.1, Example 5.4.2)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.optimize import minimize

from dmdl.control.mingain import factor_polynomial, min_gain, min_gain_result, shift_matrix
from dmdl.errors import ControlDesignError, ParameterError, ShapeError

# Example 5.4.2, as printed (rounded)
A542 = np.zeros((6, 6))
A542[0, 1] = A542[2, 3] = A542[4, 5] = 1.0
A542[3, 2], A542[3, 4], A542[5, 2], A542[5, 4] = 59.0, -221.1, -247.2, 181.3
B542 = np.array([0, 1, 0, 1.8, 0, -3.1])
SIGMA = -0.93


@pytest.fixture(scope="module")
def res542():
    return min_gain_result(A542, B542, SIGMA)


def test_example_542_min_gain_is_sigma_stable_and_about_100(res542):
    r = res542
    assert r.converged
    poles = np.linalg.eigvals(A542 - np.outer(B542, r.k))
    assert poles.real.max() <= SIGMA + 1e-6
    assert r.norm <= 101.0  # thesis: 100 (a misprint in Example 5.4.2: the printed digits of k* are not sigma-stable)
    assert r.norm == pytest.approx(np.linalg.norm(r.k))
    assert np.array_equal(min_gain(A542, B542, SIGMA), r.k)
    # the printed k* as printed: its slowest pole is near -0.25, not -0.93 (see docs/control.md,
    # "Minimal-gain design (Section 5.4)")
    k_printed = np.array([-0.0009, -0.0042, 82.1, -2.6, -56.9, -4.5])
    assert np.linalg.eigvals(A542 - np.outer(B542, k_printed)).real.max() > -0.5


def test_example_542_much_smaller_than_lqr(res542):
    # standard LQR, R = 1, with the printed Q: ||k|| = 285.5, rate -0.907 (re-derived; printed 287.3, -0.93)
    Q = np.diag([20, 10, 400, 20, 1000, 40.0])
    P = sla.solve_continuous_are(A542, B542[:, None], Q, np.eye(1))
    k_lqr = (B542[None, :] @ P)[0]
    assert np.linalg.norm(k_lqr) == pytest.approx(285.5, abs=0.1)
    assert np.linalg.eigvals(A542 - np.outer(B542, k_lqr)).real.max() == pytest.approx(-0.907, abs=1e-3)
    assert res542.norm < 0.36 * np.linalg.norm(k_lqr)


def _ackermann(A, b, coeffs_desc):
    """k = e_n' C^-1 phi(A) for the desired characteristic polynomial (independent of T, Sigma)."""
    n = A.shape[0]
    C = np.column_stack([np.linalg.matrix_power(A, i) @ b for i in range(n)])
    phi = sum(c * np.linalg.matrix_power(A, n - i) for i, c in enumerate(coeffs_desc))
    return np.linalg.solve(C.T, np.eye(n)[:, -1]) @ phi


def test_example_542_no_smaller_gain_found_by_an_independent_search(res542):
    # Parameterise the closed-loop poles directly: three pairs sigma - a_i^2 +/- i w_i (complex
    # pairs) or sigma - a^2, sigma - c^2 (real pairs); k by Ackermann's formula; Nelder-Mead then
    # BFGS from many starts.  No start may beat the returned norm by 1 %.
    rng = np.random.default_rng(1)

    def poles_of(z):
        out = []
        for i in range(3):
            a, w = z[2 * i], z[2 * i + 1]
            if w >= 0:
                out += [SIGMA - a * a + 1j * w, SIGMA - a * a - 1j * w]
            else:  # negative w codes a real pair
                out += [SIGMA - a * a, SIGMA - a * a - w * w]
        return np.array(out)

    def cost(z):
        coeffs = np.real(np.poly(poles_of(z)))
        return float(np.linalg.norm(_ackermann(A542, B542, coeffs)))

    best = np.inf
    for _ in range(12):
        z0 = rng.normal(size=6) * np.array([1.0, 8.0] * 3)
        sol = minimize(cost, z0, method="Nelder-Mead", options={"maxiter": 1500, "xatol": 1e-6, "fatol": 1e-6})
        sol = minimize(cost, sol.x, method="BFGS")
        best = min(best, sol.fun)
    assert best >= 0.99 * res542.norm
    # and the search does reach the same neighbourhood (it is a fair competitor)
    assert best <= 1.05 * res542.norm


def test_two_state_case_by_hand():
    # A = [[0, 1], [1, -10]], b = (0, 1), sigma = -1.  The closed loop is s^2 + c1 s + c0 with
    # c = a + k, a = (-1, 10).  Shifted by sigma: p0 = c0 - c1 + 1, p1 = c1 - 2, both >= 0 (the
    # closure of the stable set is exactly that for n = 2).  Projecting a onto the half-plane
    # c0 - c1 >= -1 gives c = (4, 5): k = (5, -5), poles {-1, -4}, ||k|| = 5 sqrt 2.
    r = min_gain_result([[0, 1], [1, -10]], [0, 1], -1.0, margin=0.0)
    assert r.k == pytest.approx([5.0, -5.0], abs=1e-6)
    assert np.sort(r.poles.real) == pytest.approx([-4.0, -1.0], abs=1e-6)
    # the same in rotated coordinates (orthogonal change of basis keeps ||k||)
    th = 0.7
    Qm = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    A = Qm @ np.array([[0, 1], [1, -10.0]]) @ Qm.T
    r2 = min_gain_result(A, Qm @ np.array([0, 1.0]), -1.0, margin=0.0)
    assert r2.norm == pytest.approx(5 * np.sqrt(2), rel=1e-6)
    # the double integrator: the minimum puts both poles at sigma, k = (sigma^2, -2 sigma)
    r3 = min_gain_result([[0, 1], [0, 0]], [0, 1], -2.0, margin=0.0)
    assert r3.k == pytest.approx([4.0, 4.0], abs=1e-6)


def test_already_stable_gives_zero_gain():
    r = min_gain_result([[-3.0, 1.0], [0.0, -2.0]], [0, 1], -1.0)
    assert np.all(r.k == 0) and r.norm == 0.0


def test_factor_polynomial_and_shift_matrix():
    # (5.41): the expansion equals the product of the factors; (5.45): the Jacobian equals
    # central differences
    q = np.array([0.5, 1.5, 2.0, 3.0, 4.0, 0.25])
    p, J = factor_polynomial(q, 6)
    roots = np.concatenate([np.roots([1, q[i], q[3 + i]]) for i in range(3)])
    assert p == pytest.approx(np.real(np.poly(roots))[::-1][:6])
    h = 1e-6
    Jn = np.column_stack([(factor_polynomial(q + h * e, 6)[0] - factor_polynomial(q - h * e, 6)[0]) / (2 * h) for e in np.eye(6)])
    assert np.allclose(J, Jn, atol=1e-6)
    # Sigma of (5.34): c Sigma re-expands about s + sigma
    c = np.array([2.0, -1.0, 3.0])  # s^3 + 3 s^2 - s + 2
    S = shift_matrix(-0.5, 3)
    p_sigma = np.array([(-0.5) ** 3, 3 * (-0.5) ** 2, 3 * (-0.5)])
    shifted = p_sigma + c @ S
    s = 0.37
    assert (s**3 + shifted @ s ** np.arange(3)) == pytest.approx((s - 0.5) ** 3 + c @ (s - 0.5) ** np.arange(3))


def test_bad_input():
    with pytest.raises(ParameterError, match="sigma < 0"):
        min_gain(A542, B542, 0.5)
    with pytest.raises(ShapeError):
        min_gain(A542, B542[:5], SIGMA)
    with pytest.raises(ShapeError):
        min_gain(A542[:5], B542, SIGMA)
    with pytest.raises(ControlDesignError, match="controllable"):
        min_gain([[1.0, 0.0], [0.0, 2.0]], [1.0, 0.0], -1.0)
    with pytest.raises(ParameterError):
        min_gain(A542 * np.nan, B542, SIGMA)
