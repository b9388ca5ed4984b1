"""Feedback linear approximation (Section 5.3, Example 5.5.1, Section 5.5)."""

from __future__ import annotations

import numpy as np
import pytest

from dmdl.control.fla import FLAFeedback, double_pendulum_weight, fla, fla_plant, fla_weighted
from dmdl.errors import ControlDesignError, ParameterError, ShapeError

# -- Section 3.3 parameters and the standard linearisation (3.12)-(3.14), built here ----------------
G, L1, L2, M2L2, M3L3, M3, I2, I3 = 9.81, 0.32, 0.264, -0.0042, 0.0023, 0.0795, 0.0241, 7.5642e-4


def linearisation_314(th2: float, th3: float) -> tuple[np.ndarray, np.ndarray]:
    """(3.14): A, b of (3.12) at the equilibrium (theta2*, theta3*), mu2 = mu3 = 0."""
    c = np.cos(th2 - th3)
    Mm = np.array([[I2 + M3 * L2**2, M3L3 * L2 * c], [M3L3 * L2 * c, I3]])
    rows = np.linalg.solve(Mm, np.array([[(M2L2 + M3 * L2) * G * np.cos(th2), 0, 0, 0], [0, 0, M3L3 * G * np.cos(th3), 0]]))
    b46 = np.linalg.solve(Mm, np.array([-(M2L2 + M3 * L2) * L1 * np.cos(th2), -M3L3 * L1 * np.cos(th3)]))
    A = np.zeros((6, 6))
    A[0, 1] = A[2, 3] = A[4, 5] = 1.0
    A[3, 2:] = rows[0]
    A[5, 2:] = rows[1]
    return A, np.array([0.0, 1.0, 0.0, b46[0], 0.0, b46[1]])


# Section 5.5, as printed
A_STAR_PRINTED = np.array(
    [
        [0, 1, 0, 0, 0, 0],
        [0, 0, -3.9315, 0, 34.5878, 0],
        [0, 0, 0, 1, 0, 0],
        [0, 0, 6.2939, 0, -6.2939, 0],
        [0, 0, 0, 0, 0, 1],
        [0, 0, -1.2269, 0, 1.2269, 0],
    ]
)
B_PRINTED = np.array([0, 1, 0, -0.1635, 0, -0.8493])
K_UPUP = np.array([0.7, 2.18, 200, 79.2, -126, -27.4])
EIG_PRINTED = np.array([-3.4682 + 0.5019j, -3.4682 - 0.5019j, -2.2113, -1.3882 + 2.3793j, -1.3882 - 2.3793j, -0.5776])
# (3.14) up-up as printed (a45, a63, a65, b4, b6 are misprints against the printed parameters;
# see docs/plants.md, "Departures from the printed thesis")
A_UPUP_PRINTED = np.array(
    [
        [0, 1, 0, 0, 0, 0],
        [0, 0, 0, 0, 0, 0],
        [0, 0, 0, 1, 0, 0],
        [0, 0, 5.6453, 0, -0.6328, 0],
        [0, 0, 0, 0, 0, 1],
        [0, 0, -4.5720, 0, 30.6070, 0],
    ]
)


def _match(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance between two multisets of eigenvalues (greedy pairing)."""
    left = list(b)
    worst = 0.0
    for z in a:
        j = int(np.argmin([abs(z - w) for w in left]))
        worst = max(worst, abs(z - left.pop(j)))
    return worst


def test_up_up_printed_gain_gives_printed_poles_with_u_minus_kx():
    # Section 5.5, re-derived independently: eig(A* - b k) is the printed set: the convention is u = -k x.
    poles = np.linalg.eigvals(A_STAR_PRINTED - np.outer(B_PRINTED, K_UPUP))
    assert _match(poles, EIG_PRINTED) < 1e-3
    # with u = +k x the same numbers are unstable: the sign is not a matter of taste
    assert np.linalg.eigvals(A_STAR_PRINTED + np.outer(B_PRINTED, K_UPUP)).real.max() > 1.0


def test_up_up_standard_linearisation_is_unstable_under_the_same_gain():
    A, b = linearisation_314(0.0, 0.0)
    # (3.14) at up-up from the printed parameters (the computed values, not the printed misprints)
    assert A[3, 2] == pytest.approx(5.649, abs=1e-3) and A[5, 4] == pytest.approx(30.33, abs=1e-2)
    assert b[3] == pytest.approx(-0.1640, abs=1e-4) and b[5] == pytest.approx(-0.8414, abs=1e-4)
    poles = np.linalg.eigvals(A - np.outer(b, K_UPUP))
    unstable = poles[poles.real > 0]
    assert unstable.size == 2
    assert np.allclose(np.sort(unstable.imag), [-4.0, 4.0], atol=0.1)
    assert np.allclose(unstable.real, 0.47, atol=0.05)


def test_fla_weighted_reproduces_printed_A_star():
    # (5.47) with W = diag(eps, eps, 1, 1, 1, 1), eps -> 0, on the (3.14) pair computed from the
    # printed parameters: equal to the printed A* to its 4 printed decimals.
    A, b = linearisation_314(0.0, 0.0)
    A_star = fla_weighted(A, b, double_pendulum_weight(0.0))
    assert np.abs(A_star - A_STAR_PRINTED).max() < 1e-4
    # small eps converges to the limit like O(eps)
    for eps in (1e-3, 1e-5):
        assert np.abs(fla_weighted(A, b, double_pendulum_weight(eps)) - A_star).max() < 50 * eps
    # with the misprinted (3.14) pair the rows differ in the second decimal (the misprints): the printed
    # A* was computed from the correct model, not from the printed A
    A_mis = fla_weighted(A_UPUP_PRINTED, B_PRINTED, double_pendulum_weight(0.0))
    assert 0.01 < np.abs(A_mis - A_STAR_PRINTED).max() < 0.05


def test_fla_weighted_is_a_projection_along_b():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(4, 4))
    b = rng.normal(size=4)
    W = np.diag([0.5, 1.0, 2.0, 3.0])
    A_star = fla_weighted(A, b, W)
    # b'W A* = 0: nothing of A* is left along b in the W-inner product
    assert np.allclose(b @ W @ A_star, 0.0, atol=1e-12)
    # A - A* is rank one, of the form b c'
    D = A - A_star
    assert np.linalg.matrix_rank(D, tol=1e-10) == 1
    assert np.allclose(np.cross(D[:3, 0], b[:3]), 0.0, atol=1e-10)


def test_fla_weighted_bad_input():
    A, b = linearisation_314(0.0, 0.0)
    with pytest.raises(ShapeError, match=r"expected shape \(6,\)"):
        fla_weighted(A, b[:5])
    with pytest.raises(ShapeError):
        fla_weighted(A, b, np.eye(5))
    with pytest.raises(ControlDesignError, match="b'W b > 0"):
        fla_weighted(A, b, np.diag([1.0, 0, 1, 0, 1, 0]))  # W blind to b
    with pytest.raises(ParameterError):
        fla_weighted(A * np.nan, b)
    with pytest.raises(ParameterError):
        double_pendulum_weight(-1.0)


# -- Example 5.5.1 -------------------------------------------------------------------------------


def f551(X):
    return np.stack([np.sin(X[:, 1]), -np.sin(X[:, 0])], axis=1)


def g551(X):
    return np.stack([np.cos(X[:, 0]), np.cos(X[:, 1])], axis=1)


A551 = 0.5 * np.array([[1.0, 1.0], [-1.0, -1.0]])


def alpha551(X):
    x1, x2 = X[:, 0], X[:, 1]
    return -(np.sin(x1 - x2) + 0.5 * (x1 + x2) * (np.cos(x1) - np.cos(x2))) / (np.cos(x1) ** 2 + np.cos(x2) ** 2)


def _box(r: float, N: int = 40) -> np.ndarray:
    # a midpoint grid of the square |x_i| <= r: a symmetric quadrature of the integrals
    t = (np.arange(N) + 0.5) / N * 2 * r - r
    return np.array([[a, c] for a in t for c in t])


def test_example_551_closed_forms_as_domain_shrinks():
    # Cor. 5.3.1: as rho(D) -> 0 the iteration (5.26) reaches A* = B A in two steps; the closed
    # forms of Example 5.5.1 are that limit.
    errs_A, errs_b, errs_alpha = [], [], []
    for r in (0.4, 0.2, 0.1):
        X = _box(r)
        res = fla(f551, g551, X, iterations=2)
        errs_A.append(np.abs(res.A_star - A551).max())
        errs_b.append(np.abs(res.b_star - 1.0).max())
        errs_alpha.append(np.abs(res.alpha_star(X) - alpha551(X)).max() / r)
    # each tends to the closed form, quadratically in the radius (the first neglected Taylor
    # terms are cubic in f and quadratic in g)
    for e in (errs_A, errs_b, errs_alpha):
        assert e[0] > e[1] > e[2]
        assert e[1] / e[2] > 3.0  # halving r divides the error by about 4
    assert errs_A[-1] < 5e-3 and errs_b[-1] < 5e-3
    # b* is the mean of g: for the box, mean(cos x) = sin(r)/r (midpoint rule, error O(h^2))
    assert fla(f551, g551, _box(0.4), iterations=2).b_star == pytest.approx(np.full(2, np.sin(0.4) / 0.4), abs=1e-4)


def test_example_551_full_iteration_fits_at_least_as_well_as_the_closed_form():
    # Run to convergence, (alpha*, A*) is the D_f optimum: its eta_1 is no larger than that of
    # the closed-form pair of Example 5.5.1 evaluated on the same samples.
    X = _box(0.2, 24)
    res = fla(f551, g551, X, iterations=5000)
    E = f551(X) - alpha551(X)[:, None] * g551(X) - X @ A551.T
    eta_closed = float(np.mean(np.sum(E**2, axis=1)))
    assert res.residuals[-1] <= eta_closed * (1 + 1e-9)
    assert res.residuals[2] <= eta_closed * 1.01  # two steps already get within 1 %


def test_iteration_526_converges_to_the_least_squares_optimum_monotonically():
    # A wide domain, where the iteration needs many steps.  The independent optimum: for fixed A
    # the best alpha is the projection onto g, so eta_1 = sum ||P_perp(x) (f - A x)||^2 with
    # P_perp = I - g g'/(g'g): a linear least-squares problem in vec(A), solved with lstsq here.
    X = _box(1.0, 30)
    res = fla(f551, g551, X, iterations=5000, tol=1e-13)
    r = np.array(res.residuals)
    assert np.all(np.diff(r) <= 1e-15)  # Thm 5.3.4: monotone
    F, Gm = f551(X), g551(X)
    rows, rhs = [], []
    for x, fx, gx in zip(X, F, Gm):
        P = np.eye(2) - np.outer(gx, gx) / (gx @ gx)
        rows.append(np.kron(P, x[None, :]))  # P (A x) with A row-major: P @ (I kron x') vec(A)
        rhs.append(P @ fx)
    vecA, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    eta_opt = np.sum((np.vstack(rows) @ vecA - np.concatenate(rhs)) ** 2) / len(X)
    assert res.residuals[-1] == pytest.approx(eta_opt, rel=1e-6)
    # the minimiser itself is unique only up to the span of the phi_ij (Remark 5.3.1); the fitted
    # vector field f - alpha* g is unique
    X2 = X[::7]
    fitted = f551(X2) - res.alpha_star(X2)[:, None] * g551(X2)
    A_opt = vecA.reshape(2, 2)
    alpha_opt = np.einsum("ij,ij->i", f551(X2) - X2 @ A_opt.T, g551(X2)) / np.einsum("ij,ij->i", g551(X2), g551(X2))
    assert np.allclose(fitted, f551(X2) - alpha_opt[:, None] * g551(X2), atol=1e-5)


def test_fla_on_rotary_double_pendulum_small_domain_tends_to_BA():
    # Cor. 5.3.1 / 5.5.1: on a small domain around up-up the sampled A* tends to B A of (5.47).
    from dmdl.plants import load

    plant = load("rotary_double_pendulum")
    A, B = plant.linearize("up-up" if "up-up" in plant.equilibria else _upup_name(plant))
    b = B[:, 0]
    W = double_pendulum_weight(0.0)
    target = fla_weighted(A, b, W)
    name = "up-up" if "up-up" in plant.equilibria else _upup_name(plant)
    errs = []
    for r in (0.02, 0.01):
        res = fla_plant(plant, name, r, n_samples=2048, W=W)
        errs.append(np.abs(res.A_star - target).max())
        assert np.allclose(res.b_star, b, atol=5 * r**2)
    assert errs[1] < errs[0] and errs[1] < 5e-3
    # the result is close to the printed A* of Section 5.5
    assert np.abs(res.A_star - A_STAR_PRINTED).max() < 5e-3


def _upup_name(plant) -> str:
    for k, v in plant.equilibria.items():
        if abs(np.cos(v[2]) - 1) < 1e-9 and abs(np.cos(v[4]) - 1) < 1e-9:
            return k
    raise AssertionError(f"no up-up equilibrium among {list(plant.equilibria)}")


def test_fla_bad_input():
    X = _box(0.2, 5)
    with pytest.raises(ShapeError):
        fla(f551, g551, X[:, 0])
    with pytest.raises(ControlDesignError, match="Assumption 5.3.1"):
        fla(f551, lambda Z: np.zeros_like(Z), X)
    with pytest.raises(ControlDesignError, match="span"):
        fla(f551, g551, np.column_stack([X[:, 0], X[:, 0]]))
    with pytest.raises(ShapeError, match="expected values of shape"):
        fla(f551, lambda Z: np.ones((len(Z), 3)), X)
    with pytest.raises(ParameterError):
        fla(f551, g551, X, tol=0.0)


def test_fla_feedback_applies_minus_alpha_minus_kx():
    res = fla(f551, g551, _box(0.2))
    k = np.array([1.0, 2.0])
    c = FLAFeedback(k, [0.0, 0.0], res.alpha_star)
    c.reset(0.0, [0.1, -0.05])
    x = np.array([0.1, -0.05])
    assert c(0.0, x)[0] == pytest.approx(-res.alpha_star(x) - k @ x)
