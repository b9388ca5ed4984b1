"""LQR (python-control's convention) and the thesis's Riccati equation (4.5).

Reference values: the closed-loop poles of (3.22) (thesis Section 3.4) and the Chapter 6 gains
(Section 6.1, standard LQR with R = 1 on (3.12)), re-derived independently, and Example (4.30),
whose Riccati residual is checked here by hand with integer arithmetic.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from dmdl.control.lqr import controllable, lqr, stabilizable, thesis_gain, thesis_riccati
from dmdl.errors import ControlDesignError, DmdlError, ParameterError, ShapeError

# (4.2) / (3.21): the normalised cart pendulum linearised upright
A42 = np.array([[0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]], dtype=float)
B42 = np.array([0, 1, 0, 1], dtype=float)
# (3.22): the printed K
K322 = np.array([[10, -1, 0, 0], [-1, 10, 0, -12], [0, 0, 20, 5], [0, -12, 5, 17]], dtype=float)
# Example (4.30)
A430 = np.array([[1, 2], [0, -1]], dtype=float)
B430 = np.array([2, 1], dtype=float)
K430 = np.array([[2, -1], [-1, 3]], dtype=float)
Q430 = np.array([[14, 2], [2, 12]], dtype=float)


def ricc_residual(A, b, K, Q):
    """The left side of (4.5), written out."""
    return A.T @ K + K @ A - 2 * K @ np.outer(b, b) @ K + Q


def sorted_eigs(M):
    e = np.linalg.eigvals(M)
    return e[np.lexsort((e.imag, e.real))]


# --- (3.22) -------------------------------------------------------------------------------


def test_eig_322_with_printed_K():
    # (3.22), re-derived: eig(A - bb'K) = {-0.1226 +/- 0.7449i, -1, -1.7549}; printed values are rounded
    # to four decimals, so 1e-3.
    want = np.array([-1.7549, -1.0, -0.1226 - 0.7449j, -0.1226 + 0.7449j])
    got = sorted_eigs(A42 - np.outer(B42, thesis_gain(B42, K322)))
    assert np.allclose(got, want, atol=1e-3)


def test_printed_K_322_does_not_solve_4_5_for_a_positive_Q():
    # A finding: the Q that (4.5) would need for the printed K is indefinite, so (3.22)'s K is a
    # stabilising gain but not Ricc(A, b, Q) for any Q > 0 (and not a Lyapunov matrix).
    Q = -(A42.T @ K322 + K322 @ A42 - 2 * K322 @ np.outer(B42, B42) @ K322)
    assert np.linalg.eigvalsh(Q)[0] < -10.0


# --- Example (4.30) -----------------------------------------------------------------------


def test_example_430_K_solves_4_5():
    # Integers throughout: the residual is exactly zero.
    assert np.array_equal(ricc_residual(A430, B430, K430, Q430), np.zeros((2, 2)))
    assert np.allclose(thesis_riccati(A430, B430, Q430), K430, atol=1e-9, rtol=0)


def test_thesis_riccati_is_the_standard_ARE_with_R_half_and_half_the_LQR_gain():
    # (4.5) = standard ARE with R = 1/2, so S = K; LQR's gain is R^-1 b'S = 2 b'K, while the
    # thesis's law (4.4) uses b'K.  Checked on (4.30) against the printed K, and on (4.2).
    K_lqr, S, E = lqr(A430, B430, Q430, 0.5)
    assert np.allclose(S, K430, atol=1e-9)
    assert np.allclose(K_lqr, 2 * B430 @ K430, atol=1e-9)
    assert np.allclose(thesis_gain(B430, K430), [3.0, 1.0])  # b'K by hand
    assert np.allclose(sorted_eigs(A430 - np.outer(B430, K_lqr[0])), np.sort_complex(E), atol=1e-9)
    Q = np.diag([1.0, 2.0, 3.0, 4.0])
    K = thesis_riccati(A42, B42, Q)
    assert np.max(np.abs(ricc_residual(A42, B42, K, Q))) < 1e-9
    K_lqr, S, _ = lqr(A42, B42, Q, 0.5)
    assert np.allclose(S, K, atol=1e-9)
    assert np.allclose(K_lqr[0], 2 * thesis_gain(B42, K), atol=1e-9)


def test_thesis_law_satisfies_the_lyapunov_identity_4_20():
    # (A - bb'K)'K + K(A - bb'K) = A'K + KA - 2Kbb'K = -Q: the thesis's half gain stabilises.
    rng = np.random.default_rng(3)
    for _ in range(5):
        M = rng.normal(size=(4, 4))
        Q = M @ M.T + 0.1 * np.eye(4)
        K = thesis_riccati(A42, B42, Q)
        Acl = A42 - np.outer(B42, thesis_gain(B42, K))
        assert np.allclose(Acl.T @ K + K @ Acl, -Q, atol=1e-8)
        assert np.max(np.linalg.eigvals(Acl).real) < 0
        assert np.linalg.eigvalsh(K)[0] > 0


# --- Chapter 6: gains from (3.12)-(3.14) with the printed parameters of Section 3.3 ------

P33 = dict(g=9.81, L1=0.32, L2=0.264, m2l2=-0.0042, m3l3=0.0023, m3=0.0795, I2=0.0241, I3=7.5642e-4)


def linearisation_314(theta2, theta3, p=P33):
    """A, b of (3.14) at (theta2*, theta3*), mu2 = mu3 = 0, written from the printed formulas."""
    g, L1, L2, m2l2, m3l3, m3, I2, I3 = (p[k] for k in ("g", "L1", "L2", "m2l2", "m3l3", "m3", "I2", "I3"))
    cc = np.cos(theta2 - theta3)
    M = np.array([[I2 + m3 * L2**2, m3l3 * L2 * cc], [m3l3 * L2 * cc, I3]])
    rhs = np.array([[(m2l2 * g + m3 * g * L2) * np.cos(theta2), 0, 0, 0], [0, 0, m3l3 * g * np.cos(theta3), 0]])
    a = np.linalg.solve(M, rhs)
    b46 = np.linalg.solve(M, [-(m2l2 + m3 * L2) * L1 * np.cos(theta2), -m3l3 * L1 * np.cos(theta3)])
    A = np.zeros((6, 6))
    A[0, 1] = A[2, 3] = A[4, 5] = 1.0
    A[3, 2:] = a[0]
    A[5, 2:] = a[1]
    b = np.array([0.0, 1.0, 0.0, b46[0], 0.0, b46[1]])
    return A, b


K_DD = [10, 12.7907, 16.1927, 1.3920, 50.6430, 4.5563]
K_UD = [-0.1, -0.5582, -81.8311, -34.4866, 6.4736, 1.2933]
K_DU = [-0.1, -0.5082, 10.5262, 1.3055, -77.6966, -14.0438]


def test_chapter6_down_down_gain():
    # Printed to four decimals: half a unit of the last digit.  The printed sign is the sign of
    # k in u = -k x (python-control's convention): no flip.
    A, b = linearisation_314(np.pi, np.pi)
    K, _, E = lqr(A, b, 100 * np.eye(6), 1.0)
    assert K.shape == (1, 6)
    assert np.allclose(K[0], K_DD, atol=5e-5, rtol=0)
    assert np.max(E.real) < 0


def test_chapter6_up_down_and_down_up_gains():
    # Section 6.1, re-derived from (3.12): up-down reproduces to the printed digits, down-up within 0.7 % (1 % here).
    A, b = linearisation_314(0.0, np.pi)
    K, _, _ = lqr(A, b, np.diag([0.01, 0.02, 1, 0.1, 10, 1]), 1.0)
    assert np.allclose(K[0], K_UD, atol=5e-5, rtol=0)
    A, b = linearisation_314(np.pi, 0.0)
    K, _, _ = lqr(A, b, np.diag([0.01, 0.02, 1, 0.1, 10, 0.1]), 1.0)
    assert np.allclose(K[0], K_DU, rtol=1e-2, atol=0)


@pytest.mark.skipif(
    importlib.util.find_spec("dmdl.plants.rotary_double") is None, reason="rotary_double model not written yet"
)
def test_chapter6_gain_from_the_plant_model():
    from dmdl.plants import load

    plant = load("rotary_double_pendulum")
    x_dd = np.array([0.0, 0.0, np.pi, 0.0, np.pi, 0.0])
    A, B = plant.linearize(x_dd, 0.0)
    A_ref, b_ref = linearisation_314(np.pi, np.pi)
    assert np.allclose(A, A_ref, atol=1e-6)
    assert np.allclose(B[:, 0], b_ref, atol=1e-6)
    K, _, _ = lqr(A, B, 100 * np.eye(6), 1.0)
    assert np.allclose(K[0], K_DD, atol=5e-5, rtol=0)


# --- pair tests and bad input --------------------------------------------------------------


def test_controllable_and_stabilizable():
    assert controllable(A42, B42) and stabilizable(A42, B42)
    assert controllable(A430, B430)
    # an uncontrollable unstable mode at 0.5
    assert not controllable(np.diag([0.5, -1.0]), [0, 1]) and not stabilizable(np.diag([0.5, -1.0]), [0, 1])
    # an uncontrollable but stable mode
    assert not controllable(np.diag([-0.5, 1.0]), [0, 1]) and stabilizable(np.diag([-0.5, 1.0]), [0, 1])
    # a double integrator driven only through position is not controllable (Jordan block)
    assert not controllable([[0, 1], [0, 0]], [1, 0])
    assert controllable([[0, 1], [0, 0]], [0, 1])


def test_not_stabilisable_names_the_mode():
    with pytest.raises(ControlDesignError, match=r"not stabilisable: mode at 0.5 is uncontrollable"):
        lqr(np.diag([0.5, -1.0]), [0, 1], np.eye(2), 1.0)
    with pytest.raises(ControlDesignError, match="not stabilisable"):
        thesis_riccati(np.diag([0.5, -1.0]), [0, 1], np.eye(2))


def test_unweighted_mode_on_the_axis_is_refused():
    # theta1 of (4.2) is a double zero: without weight on it there is no stabilising solution
    with pytest.raises(ControlDesignError, match="not detectable: mode at 0"):
        lqr(A42, B42, np.diag([0.0, 1.0, 1.0, 1.0]), 1.0)


def test_semidefinite_solution_refused_by_thesis_riccati_only():
    # A stable A with Q = 0: S = 0 is the stabilising solution (fine for lqr), but (4.5) needs K > 0.
    A = -np.eye(2)
    K, S, _ = lqr(A, [1, 1], np.zeros((2, 2)), 1.0)
    assert np.allclose(S, 0) and np.allclose(K, 0)
    with pytest.raises(ControlDesignError, match="not positive definite"):
        thesis_riccati(A, [1, 1], np.zeros((2, 2)))


@pytest.mark.parametrize(
    "args, error, message",
    [
        ((np.eye(3)[:2], [1, 1], np.eye(2), 1.0), ShapeError, r"A: expected a square matrix"),
        ((A430, [1, 1, 1], np.eye(2), 1.0), ShapeError, r"B: expected shape \(2,\) or \(2, m\)"),
        ((A430, B430, np.eye(3), 1.0), ShapeError, r"Q: expected .* shape \(2, 2\), got shape \(3, 3\)"),
        ((A430, B430, np.eye(2), np.eye(2)), ShapeError, r"R: expected .* \(1, 1\), got shape \(2, 2\)"),
        ((A430, B430, [[1, 1], [0, 1]], 1.0), ParameterError, r"Q: expected a symmetric matrix"),
        ((A430, B430, -np.eye(2), 1.0), ParameterError, r"Q: expected a positive semidefinite"),
        ((A430, B430, np.eye(2), 0.0), ParameterError, r"R: expected a positive definite"),
        ((A430, B430, np.eye(2), -1.0), ParameterError, r"R: expected a positive definite"),
        ((A430, [np.nan, 1], np.eye(2), 1.0), ParameterError, r"B: expected finite entries"),
        ((A430, "ab", np.eye(2), 1.0), ShapeError, r"B: expected a real array"),
    ],
)
def test_bad_input(args, error, message):
    with pytest.raises(error, match=message) as info:
        lqr(*args)
    assert isinstance(info.value, DmdlError) and isinstance(info.value, ValueError)


def test_thesis_gain_shapes():
    assert thesis_gain(B430, K430).shape == (2,)
    B2 = np.stack([B430, [0.0, 1.0]], axis=1)
    assert np.allclose(thesis_gain(B2, K430), B2.T @ K430)
    with pytest.raises(ShapeError, match=r"b: expected shape \(2,\) or \(2, m\)"):
        thesis_gain([1, 2, 3], K430)
