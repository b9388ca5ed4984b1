"""Feedback linear approximation (Section 5.3).

For a control-affine system ``xdot = f(x) + u g(x)`` with ``f(0) = 0`` (5.10) the thesis looks
for a linear pair ``(A, b)`` and a feedback ``alpha(x)`` such that, after the preliminary
feedback ``u = -alpha(x) + v``, the closed loop ``xdot = f - alpha g + v g`` is as close as
possible to ``xdot = A x + v b`` on a whole domain ``D`` rather than only at the origin:

* ``A`` and ``alpha`` minimise ``eta_1 = int_D ||f - alpha g - A x||^2`` (5.14), the
  ``D_f``-optimal pair of Thm 5.3.1, (5.19)/(5.20), found by the alternating iteration (5.26)
  (Thm 5.3.4: it converges, and ``eta_1`` decreases monotonically);
* ``b`` minimises ``eta_2 = int_D ||g - b||^2`` (5.15): the mean of ``g`` (Thm 5.3.2, (5.21)).

Integrals over ``D`` are replaced by (weighted) sums over sample points ``X`` of ``D``: every
formula of the section is a ratio in which ``Vol(D)`` cancels, so equal-weight samples (Monte
Carlo or a quasi-random design) give a consistent quadrature.

When the domain shrinks to the origin the iteration stops after two steps at
``A* = B A``, ``B = I - b b'/(b'b)`` (Cor. 5.3.1); with the weighted norm
``||x||_W^2 = x'W x`` of Section 5.5, ``B = I - b b'W/(b'W b)`` (Cor. 5.5.1, (5.47)), which is
:func:`fla_weighted`.
"""

from __future__ import annotations

__all__ = [
    "FLAResult",
    "fla",
    "fla_plant",
    "fla_weighted",
    "double_pendulum_weight",
    "FLAFeedback",
    "FLA",
]

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.control.base import Controller
from dmdl.control.library import ControllerSpec, Design, DesignRequest, ParamSpec
from dmdl.errors import ControlDesignError, ParameterError, ShapeError
from dmdl.plants.base import Plant

FloatArray = NDArray[np.float64]
VectorField = Callable[[FloatArray], ArrayLike]


# -- input checking --------------------------------------------------------------------------


def _as_matrix(a: ArrayLike, name: str, shape: tuple[int, int] | None = None) -> FloatArray:
    try:
        m = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"{name}: expected a real matrix, got {a!r}") from None
    if m.ndim != 2 or (shape is not None and m.shape != shape):
        want = f"{shape}" if shape is not None else "(n, n)"
        raise ShapeError(f"{name}: expected shape {want}, got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ParameterError(f"{name}: expected finite entries, got NaN or inf")
    return m


def _as_vector(a: ArrayLike, name: str, n: int) -> FloatArray:
    try:
        v = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"{name}: expected a real vector, got {a!r}") from None
    if v.shape == (n, 1) or v.shape == (1, n):
        v = v.reshape(n)
    if v.shape != (n,):
        raise ShapeError(f"{name}: expected shape ({n},), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ParameterError(f"{name}: expected finite entries, got NaN or inf")
    return v


def _as_weight(W: ArrayLike | None, n: int) -> FloatArray:
    """The weight of the norm ``||x||_W`` as an (n, n) symmetric positive semi-definite matrix."""
    if W is None:
        return np.eye(n)
    w = np.asarray(W, dtype=float)
    if w.ndim == 1:
        if w.shape != (n,):
            raise ShapeError(f"weight W: expected a diagonal of length {n} or an ({n}, {n}) matrix, got {w.shape}")
        w = np.diag(w)
    w = _as_matrix(w, "weight W", (n, n))
    if not np.allclose(w, w.T, atol=1e-12 * max(1.0, float(np.abs(w).max()))):
        raise ParameterError("weight W: expected a symmetric matrix")
    if np.linalg.eigvalsh(0.5 * (w + w.T)).min() < -1e-12 * max(1.0, float(np.abs(w).max())):
        raise ParameterError("weight W: expected a positive semi-definite matrix")
    return 0.5 * (w + w.T)


def double_pendulum_weight(eps: float = 0.0) -> FloatArray:
    """``W = diag(eps, eps, 1, 1, 1, 1)`` of Section 5.5.

    The thesis weights the vertical links ``(theta2, theta3)`` above the arm ``theta1`` and takes
    the limit ``eps -> 0`` (the printed ``A*`` is that limit); ``eps = 0`` gives the limit itself,
    since only ``b'W b > 0`` is needed in (5.47), and for the rotary double pendulum
    ``b'W b = b4^2 + b6^2 > 0``.
    """
    eps = float(eps)
    if not np.isfinite(eps) or eps < 0:
        raise ParameterError(f"eps: expected a finite value >= 0, got {eps}")
    return np.diag([eps, eps, 1.0, 1.0, 1.0, 1.0])


# -- the small-domain closed form (Cor. 5.3.1 / 5.5.1) ----------------------------------------


def fla_weighted(A: ArrayLike, b: ArrayLike, W: ArrayLike | None = None) -> FloatArray:
    """``A* = (I - b b'W / (b'W b)) A``: the feedback linear approximation as ``rho(D) -> 0``.

    Cor. 5.3.1 (``W = I``) and Cor. 5.5.1, (5.47).  ``B = I - b b'W/(b'Wb)`` is the
    ``W``-orthogonal projection along ``b``: the preliminary feedback ``alpha`` removes from the
    drift its component along the input direction, which is as much of ``A`` as feedback can
    cancel.

    Parameters
    ----------
    A : (n, n) the standard linearisation ``df/dx(0)``
    b : (n,) the input vector ``g(0)``
    W : (n, n) or (n,) positive semi-definite weight (default ``I``); see
        :func:`double_pendulum_weight` for the thesis's choice.
    """
    A = _as_matrix(A, "A")
    n = A.shape[0]
    if A.shape != (n, n):
        raise ShapeError(f"A: expected a square matrix, got {A.shape}")
    b = _as_vector(b, "b", n)
    Wm = _as_weight(W, n)
    bWb = float(b @ Wm @ b)
    if not bWb > 1e-300:
        raise ControlDesignError(f"fla_weighted: expected b'W b > 0 (the weighted norm must see b), got {bWb}")
    B = np.eye(n) - np.outer(b, b @ Wm) / bWb
    return B @ A


# -- the sampled-domain problem (Thms 5.3.1-5.3.4) --------------------------------------------


@dataclass(frozen=True)
class FLAResult:
    """The feedback linear approximation ``(alpha*, A*, b*)`` of ``xdot = f + u g`` on ``D``.

    Attributes
    ----------
    A_star : (n, n) the ``D_f``-optimal ``A*`` (5.20)
    b_star : (n,) the ``D_g``-optimal ``b*`` (5.21), the mean of ``g`` over ``D``
    A_linear : (n, n) ``A`` of (5.16), the best linear fit of ``f`` alone (the iteration's start)
    W : (n, n) the weight of the norm
    residuals : ``eta_1(alpha_k, A_k) / Vol(D)`` for ``k = 0, 1, ...`` (non-increasing, Thm 5.3.4)
    eta2 : ``eta_2(b*) / Vol(D)`` (5.15)
    iterations : steps of (5.26) taken
    converged : the step in ``A`` fell below ``tol`` (relative)
    center : the point of the original coordinates that ``x = 0`` stands for
    """

    A_star: FloatArray
    b_star: FloatArray
    A_linear: FloatArray
    W: FloatArray
    residuals: tuple[float, ...]
    eta2: float
    iterations: int
    converged: bool
    center: FloatArray
    _f: VectorField = field(repr=False)
    _g: VectorField = field(repr=False)

    def alpha_star(self, x: ArrayLike) -> FloatArray | float:
        """``alpha*(x) = <f(x) - A* x, g(x)>_W / <g(x), g(x)>_W`` (5.19), at ``x`` of shape (n,) or (N, n).

        ``x`` is in the coordinates of the problem (deviation from :attr:`center`).
        """
        X, single = _batch(x, self.A_star.shape[0], "alpha_star: x")
        F, G = _eval(self._f, X, "f"), _eval(self._g, X, "g")
        a = _alpha(F - X @ self.A_star.T, G, self.W)
        return float(a[0]) if single else a

    def alpha(self, x: ArrayLike) -> FloatArray | float:
        """``alpha(x) = <f(x), g(x)>_W / <g(x), g(x)>_W`` (5.18): the feedback without ``A``."""
        X, single = _batch(x, self.A_star.shape[0], "alpha: x")
        a = _alpha(_eval(self._f, X, "f"), _eval(self._g, X, "g"), self.W)
        return float(a[0]) if single else a


def _batch(x: ArrayLike, n: int, name: str) -> tuple[FloatArray, bool]:
    try:
        X = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise ShapeError(f"{name}: expected a numeric array, got {x!r}") from None
    if X.shape == (n,):
        return X[None, :], True
    if X.ndim == 2 and X.shape[1] == n:
        return X, False
    raise ShapeError(f"{name}: expected shape ({n},) or (N, {n}), got {X.shape}")


def _eval(fun: VectorField, X: FloatArray, name: str) -> FloatArray:
    out = np.asarray(fun(X), dtype=float)
    if out.shape != X.shape:
        raise ShapeError(f"{name}(X): expected values of shape {X.shape} for points of shape {X.shape}, got {out.shape}")
    if not np.all(np.isfinite(out)):
        raise ParameterError(f"{name}(X): expected finite values on the domain, got NaN or inf")
    return out


def _alpha(F: FloatArray, G: FloatArray, W: FloatArray) -> FloatArray:
    """Pointwise ``<F, G>_W / <G, G>_W``: the projection coefficient of (5.18)/(5.19)."""
    GW = G @ W
    return np.einsum("ij,ij->i", F, GW) / np.einsum("ij,ij->i", G, GW)


def fla(
    f: VectorField,
    g: VectorField,
    X: ArrayLike,
    *,
    W: ArrayLike | None = None,
    weights: ArrayLike | None = None,
    iterations: int = 2000,
    tol: float = 1e-10,
) -> FLAResult:
    """Feedback linear approximation of ``xdot = f(x) + u g(x)`` on the domain sampled by ``X``.

    Implements (5.16) ``A = (int f x')(int x x')^-1``, (5.18) ``alpha = <f, g>/<g, g>``, the
    iteration (5.26)::

        A_0 = A,  alpha_0 = alpha,
        A_k = A_0 - (int alpha_{k-1} g x') (int x x')^-1,
        alpha_k = alpha_0 - <A_k x, g> / <g, g>,

    which converges to the ``D_f``-optimal pair (5.19)/(5.20) (Thm 5.3.4), and (5.21)
    ``b* = Vol(D)^-1 int g``.  Each step is an exact minimisation of ``eta_1`` over one block of
    unknowns, so the recorded residuals never increase.

    Parameters
    ----------
    f, g : callables mapping points of shape (N, n) to vectors of shape (N, n); ``f(0) = 0``
    X : (N, n) sample points of ``D`` (coordinates in which the equilibrium is the origin)
    W : optional weight of the norm (Section 5.5); ``alpha`` then uses ``<., .>_W``.  ``A``'s
        update is unchanged: for any invertible ``W`` the normal equations of ``A`` do not depend
        on ``W``, and the thesis's singular ``W`` (``eps -> 0``) is their limit.
    weights : optional (N,) positive quadrature weights (default equal: a sample mean)
    iterations, tol : at most ``iterations`` steps of (5.26); stop when
        ``||A_k - A_{k-1}||_F <= tol * max(1, ||A_k||_F)`` or when ``eta_1`` decreases by less
        than ``tol * eta_1``.
    """
    try:
        Xa = np.asarray(X, dtype=float)
    except (TypeError, ValueError):
        raise ShapeError(f"fla: expected sample points X as an (N, n) array, got {X!r}") from None
    if Xa.ndim != 2 or Xa.shape[0] < 1:
        raise ShapeError(f"fla: expected sample points X of shape (N, n), got {Xa.shape}")
    N, n = Xa.shape
    if not np.all(np.isfinite(Xa)):
        raise ParameterError("fla: expected finite sample points, got NaN or inf")
    if N < n:
        raise ControlDesignError(f"fla: expected at least n = {n} sample points to fit an (n, n) matrix, got {N}")
    if weights is None:
        w = np.full(N, 1.0 / N)
    else:
        w = _as_vector(weights, "weights", N)
        if np.any(w <= 0):
            raise ParameterError("fla: expected quadrature weights > 0")
        w = w / w.sum()
    if int(iterations) < 1:
        raise ParameterError(f"fla: expected iterations >= 1, got {iterations}")
    if not (np.isfinite(tol) and tol > 0):
        raise ParameterError(f"fla: expected tol > 0, got {tol}")
    Wm = _as_weight(W, n)

    F, G = _eval(f, Xa, "f"), _eval(g, Xa, "g")
    gg = np.einsum("ij,ij->i", G, G @ Wm)
    if np.any(gg <= 1e-300):
        bad = int(np.argmin(gg))
        raise ControlDesignError(
            f"fla: Assumption 5.3.1 fails: expected ||g(x)|| > 0 (in the W-norm) on D, got 0 at X[{bad}] = {Xa[bad].tolist()}"
        )

    S = (Xa * w[:, None]).T @ Xa  # int x x'  (5.17): positive definite when D has volume
    if np.linalg.cond(S) > 1e12:
        raise ControlDesignError("fla: the samples do not span R^n (int x x' is singular); sample a domain with volume")
    Sinv = np.linalg.inv(S)
    XS = Xa @ Sinv  # rows x_i' S^-1, so that int h x' S^-1 = (h * w)' XS

    def eta1(alpha: FloatArray, A: FloatArray) -> float:
        E = F - alpha[:, None] * G - Xa @ A.T
        return float(np.sum(w * np.einsum("ij,ij->i", E, E @ Wm)))

    A0 = (F * w[:, None]).T @ XS  # (5.16)
    alpha0 = _alpha(F, G, Wm)  # (5.18)
    A_k, alpha_k = A0, alpha0
    residuals = [eta1(alpha0, A0)]
    converged = False
    k = 0
    for k in range(1, int(iterations) + 1):
        A_next = A0 - ((alpha_k * w)[:, None] * G).T @ XS  # (5.26), first line
        alpha_k = alpha0 - np.einsum("ij,ij->i", Xa @ A_next.T, G @ Wm) / gg  # (5.26), second line
        step = float(np.linalg.norm(A_next - A_k))
        A_k = A_next
        residuals.append(eta1(alpha_k, A_k))
        # Two tests.  The step in A; and the decrease of eta_1, because near the origin
        # A = b c' and alpha = -c'x are almost the same correction (Remark 5.3.1: the pair is
        # not unique when the phi_ij are dependent), so A_k may creep along that direction
        # for thousands of steps while the fit f - alpha g no longer improves.
        if step <= tol * max(1.0, float(np.linalg.norm(A_k))) or (
            residuals[-2] - residuals[-1] <= tol * max(residuals[-1], 1e-300)
        ):
            converged = True
            break

    b_star = w @ G  # (5.21)
    D = G - b_star
    eta2 = float(np.sum(w * np.einsum("ij,ij->i", D, D)))
    return FLAResult(
        A_star=A_k,
        b_star=b_star,
        A_linear=A0,
        W=Wm,
        residuals=tuple(residuals),
        eta2=eta2,
        iterations=k,
        converged=converged,
        center=np.zeros(n),
        _f=f,
        _g=g,
    )


def fla_plant(
    plant: Plant,
    center: ArrayLike | str,
    radius: float | ArrayLike | None = None,
    *,
    samples: ArrayLike | None = None,
    n_samples: int = 4096,
    seed: int = 0,
    W: ArrayLike | None = None,
    iterations: int = 2000,
    tol: float = 1e-10,
) -> FLAResult:
    """:func:`fla` for a single-input plant around one of its equilibria.

    ``f(x) = plant.f(center + x, 0)`` and ``g(x) = plant.f(center + x, 1) - plant.f(center + x, 0)``
    (the models are control affine), in coordinates ``x`` relative to ``center`` (a state or
    the name of an equilibrium).  The domain is either given by ``samples`` (N, n) in those
    coordinates, or is the box ``|x_i| <= radius_i`` sampled by ``n_samples`` scrambled Sobol
    points (deterministic for a given ``seed``).
    """
    if not isinstance(plant, Plant):
        raise ParameterError(f"fla_plant: expected a Plant, got {type(plant).__name__}")
    if plant.n_inputs != 1:
        raise ShapeError(f"fla_plant: expected a single-input plant (5.10), got {plant.n_inputs} inputs")
    n = plant.n_states
    c = plant.equilibrium(center) if isinstance(center, str) else _as_vector(center, "center", n)
    r0 = float(np.linalg.norm(plant.f(c, 0.0)))
    if r0 > 1e-8:
        raise ControlDesignError(f"fla_plant: expected an equilibrium with u = 0 as center (f(center, 0) = 0), got ||f|| = {r0:.3g}")
    if (radius is None) == (samples is None):
        raise ParameterError("fla_plant: expected exactly one of radius (a box around center) or samples")
    if samples is not None:
        X = np.asarray(samples, dtype=float)
        if X.ndim != 2 or X.shape[1] != n:
            raise ShapeError(f"fla_plant: expected samples of shape (N, {n}), got {X.shape}")
    else:
        r = np.asarray(radius, dtype=float)
        r = np.full(n, float(r)) if r.ndim == 0 else _as_vector(r, "radius", n)
        if not np.all(np.isfinite(r)) or np.any(r <= 0):
            raise ParameterError(f"fla_plant: expected radii > 0, got {r.tolist()}")
        if int(n_samples) < n + 1:
            raise ParameterError(f"fla_plant: expected n_samples > {n}, got {n_samples}")
        from scipy.stats import qmc

        m = int(np.ceil(np.log2(int(n_samples))))
        U = qmc.Sobol(d=n, scramble=True, seed=seed).random_base2(m)[: int(n_samples)]
        X = (2.0 * U - 1.0) * r

    def f(z: FloatArray) -> FloatArray:
        return plant.f(c + z, np.zeros((z.shape[0], 1)))

    def g(z: FloatArray) -> FloatArray:
        return plant.f(c + z, np.ones((z.shape[0], 1))) - plant.f(c + z, np.zeros((z.shape[0], 1)))

    res = fla(f, g, X, W=W, iterations=iterations, tol=tol)
    return FLAResult(**{**res.__dict__, "center": c.copy()})


# -- the resulting controller -----------------------------------------------------------------


class FLAFeedback(Controller):
    """``u = -alpha*(x - x0) - k (x - x0)``: the preliminary feedback of (5.14) plus a linear gain.

    ``alpha*`` turns the plant into approximately ``zdot = A* z + v b*`` around ``x0`` and
    ``v = -k z`` stabilises that pair (Section 5.5: the up-up hold, ``k`` from Chapter 6).
    ``alpha`` is any callable on deviations (N, n) -> (N,), usually ``FLAResult.alpha_star``;
    angle deviations listed in ``wrap`` are wrapped to ``[-pi, pi)``.
    """

    phases = ("hold",)

    def __init__(
        self,
        k: ArrayLike,
        x0: ArrayLike,
        alpha: Callable[[FloatArray], ArrayLike],
        wrap: ArrayLike | None = None,
    ) -> None:
        super().__init__(1)
        x0 = np.asarray(x0, dtype=float).ravel()
        self.x0 = x0
        self.k = _as_vector(k, "k", x0.size)
        self.alpha = alpha
        self.wrap = np.zeros(x0.size, bool) if wrap is None else np.asarray(wrap, bool)
        if self.wrap.shape != (x0.size,):
            raise ShapeError(f"wrap: expected a mask of shape ({x0.size},), got {self.wrap.shape}")

    def _u(self, t: float, x: NDArray) -> NDArray:
        z = x - self.x0
        z[self.wrap] = (z[self.wrap] + np.pi) % (2.0 * np.pi) - np.pi
        a = float(np.asarray(self.alpha(z[None, :]), dtype=float).ravel()[0])
        return np.array([-a - float(self.k @ z)])


# -- the controller fla of a script (declared for dmdl.control.library) --------------------------


def _given_gain(req: DesignRequest, k: ArrayLike) -> FloatArray:
    n, m = req.plant.n_states, req.plant.n_inputs
    gain = np.atleast_2d(np.asarray(k, dtype=float))
    if gain.shape != (m, n):
        raise ParameterError(f"k: expected {m} x {n} gains (one per state), got shape {gain.shape}",
                             code="wrong-shape", param="k")
    # the scripts write the thesis's sign convention of Chapter 6, u = -k x (see docs/control.md)
    return gain


def _build_fla(req: DesignRequest) -> Design:
    from dmdl.control.hold import hold_design, lyapunov_for
    from dmdl.control.lqr import input_weight, lqr, state_weight

    A, B, _ = req.linearization()
    n = req.plant.n_states
    W = req.params.get("W")
    if W is None:
        eps = float(req.params.get("eps", 1e-3))
        W = np.diag([eps, eps] + [1.0] * (n - 2))
    W = np.asarray(W, dtype=float)
    A_star = fla_weighted(A, B[:, 0], W)
    k = req.params.get("k")
    if k is None:
        k, _S, _E = lqr(A_star, B, state_weight(req), input_weight(req))
    else:
        k = _given_gain(req, k)
    k = np.atleast_2d(k)
    # The approximation designs the gain; the model's own linearisation decides whether the
    # hold holds.  Re-derived from the printed A*, b and k of thesis Section 5.5 (eq. 5.47):
    # the printed up-up k is stable on A* but not on A (3.14); see docs/control.md,
    # "Feedback linear approximation (Section 5.3)".
    if np.max(np.linalg.eigvals(A - B @ k).real) >= 0:
        worst = max(np.linalg.eigvals(A - B @ k), key=lambda z: z.real)
        raise ControlDesignError(
            f"the gain designed on the feedback linear approximation A* does not stabilise the model's "
            f"linearisation at the point (a closed-loop pole at {worst.real:.3g}{worst.imag:+.3g}j); "
            "try eps = 1 (the unweighted projection of Cor. 5.3.1) or other weights", code="not-stabilising")
    design = hold_design(req, k, lyapunov_for(A, B, k), A=A, B=B)
    design.info["A_star"] = A_star
    return design


FLA = ControllerSpec(
    "fla", frozenset({"hold"}),
    {"k": ParamSpec("vector", None, "gain of u = -k dx on the approximation (default: LQR on A*)"),
     "W": ParamSpec("matrix", None, "weight of (5.47) (default diag(eps, eps, 1, ...))"),
     "eps": ParamSpec("number", 1e-3, "the weight of theta1, theta1_dot in W (1: unweighted, Cor. 5.3.1)"),
     "Q": ParamSpec("matrix", None, "LQR state weight when k is not given"),
     "R": ParamSpec("matrix", None, "LQR input weight when k is not given")},
    _build_fla, "feedback linear approximation A* = (I - bb'W/(b'Wb)) A (5.47), then linear feedback",
    moves="holds a point of a plant with two or more states (the approximation of Section 5.3)")
