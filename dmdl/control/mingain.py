"""Minimal-gain design (Section 5.4): the smallest ``||k||`` that makes ``A - b k`` sigma-stable.

Definition 5.4.1: for a controllable single-input pair ``(A, b)`` and a rate ``sigma < 0``, find
``k`` of least Euclidean norm such that every eigenvalue of ``A - b k`` has real part
``<= sigma`` (the closed loop ``u = -k x`` decays like ``exp(sigma t)``).  Low gains keep the
rig's 6-8 Hz structural modes quiet and the motor out of saturation (the "high gain dilemma").

The construction of the thesis:

1. companion form ``x = T xbar`` with ``T^-1 = [q; qA; ...; qA^(n-1)]``, ``q`` the last row of
   the inverse controllability matrix (5.29); then ``kbar = k T`` adds to the coefficients
   ``a`` of ``det(sI - A)`` (5.31);
2. the shift ``s -> s + sigma``: ``p = p_sigma + (a + k T) Sigma`` (5.33), (5.34), so that
   ``A - bk`` is sigma-stable iff ``p`` is the coefficient vector of a stable polynomial;
3. Thm 5.4.1: ``k* = [(p* - p_sigma) Sigma^-1 - a] T^-1`` (5.37) with ``p*`` minimising that
   norm over the closure of the stable set (5.38);
4. Lemma 5.4.1: stable monic polynomials are exactly products of factors ``s^2 + q_i s + r_i``
   (and ``s + c`` when ``n`` is odd) with ``q_i, r_i > 0``; the closure is ``q, r >= 0``.  So the
   search runs over the orthant ``q in R+^n`` by projected gradient, (5.42)-(5.45).

The problem is not convex (Remark 5.4.1): several starts are run and the best kept.  Every start
is iterated until the first-order (KKT) conditions of the orthant-constrained problem hold,
not merely until some stable gain is found.
"""

from __future__ import annotations

__all__ = ["MinGainResult", "min_gain", "min_gain_result", "factor_polynomial", "shift_matrix", "MIN_GAIN"]

from dataclasses import dataclass
from math import comb
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.control.library import ControllerSpec, Design, DesignRequest, ParamSpec
from dmdl.errors import ControlDesignError, ParameterError, ShapeError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class MinGainResult:
    """The minimal-gain design of Thm 5.4.1.

    Attributes
    ----------
    k : (n,) the gain, for ``u = -k x`` (closed loop ``A - b k``)
    norm : ``||k||_2``
    poles : eigenvalues of ``A - b k``
    sigma : the requested rate; ``max(poles.real) <= sigma`` up to rounding
    q : the factor parameters of the shifted closed-loop polynomial (layout of (5.40):
        ``(q_1..q_m, r_1..r_m[, c])``), all ``>= 0``
    p : ``(p_0, ..., p_{n-1})`` of the shifted polynomial ``f(s + sigma)`` (5.32)
    iterations : projected-gradient steps of the best start
    converged : the best start met the KKT test (projected gradient below tolerance)
    kkt : the final projected-gradient norm, relative to ``max(1, ||k||^2)``
    start_norms : ``||k||`` reached from every start (local minima, Remark 5.4.1)
    """

    k: FloatArray
    norm: float
    poles: NDArray[np.inexact[Any]]  # float64 when all are real (as numpy returns them), else complex128
    sigma: float
    q: FloatArray
    p: FloatArray
    iterations: int
    converged: bool
    kkt: float
    start_norms: tuple[float, ...]


# -- the pieces of (5.33), (5.34), (5.41), (5.45) ---------------------------------------------


def shift_matrix(sigma: float, n: int) -> FloatArray:
    """``Sigma`` of (5.34): ``Sigma[j, i] = C(j, i) sigma^(j - i)`` for ``i <= j`` (lower triangular).

    Row ``j`` holds the coefficients of ``(s + sigma)^j``, so ``c Sigma`` re-expands the
    polynomial with coefficients ``c`` (ascending) about ``s + sigma``.
    """
    S = np.zeros((n, n))
    for j in range(n):
        for i in range(j + 1):
            S[j, i] = comb(j, i) * sigma ** (j - i)
    return S


def factor_polynomial(q: ArrayLike, n: int) -> tuple[FloatArray, FloatArray]:
    """``p(q)`` and its Jacobian ``dp/dq`` for the factor parameterisation of Lemma 5.4.1.

    ``q = (q_1..q_m, r_1..r_m)`` for ``n = 2m`` and ``(q_1..q_m, r_1..r_m, c)`` for ``n = 2m + 1``;
    the polynomial is ``prod (s^2 + q_i s + r_i) [* (s + c)] = s^n + p_{n-1} s^(n-1) + ... + p_0``.
    Returns ``p`` (ascending, the monic term dropped) and ``J[j, i] = dp_j / dq_i`` (the
    transpose of the thesis's (5.45), which lists ``d p / d q_i`` by rows).
    """
    q = np.asarray(q, dtype=float)
    m = n // 2
    if q.shape != (n,):
        raise ShapeError(f"factor parameters: expected shape ({n},), got {q.shape}")
    # factors as descending coefficient arrays (numpy.polymul order)
    factors = [np.array([1.0, q[i], q[m + i]]) for i in range(m)]
    if n % 2:
        factors.append(np.array([1.0, q[2 * m]]))

    def prod(fs: list[FloatArray]) -> FloatArray:
        out = np.array([1.0])
        for fa in fs:
            out = np.polymul(out, fa)
        return out

    full = prod(factors)
    p = full[::-1][:n]
    J = np.zeros((n, n))
    for idx in range(len(factors)):
        rest = prod(factors[:idx] + factors[idx + 1 :])[::-1]  # ascending, degree n - deg(factor)
        if idx < m:
            J[1 : 1 + rest.size, idx] = rest[: n - 1]  # d/dq_i: s * rest
            J[: rest.size, m + idx] = rest  # d/dr_i: rest
        else:
            J[: rest.size, 2 * m] = rest  # d/dc: rest
    return p, J


def _check_pair(A: ArrayLike, b: ArrayLike) -> tuple[FloatArray, FloatArray]:
    try:
        Am = np.asarray(A, dtype=float)
        bv = np.asarray(b, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError("min_gain: expected real arrays A (n, n) and b (n,)") from None
    if Am.ndim != 2 or Am.shape[0] != Am.shape[1] or Am.shape[0] < 1:
        raise ShapeError(f"min_gain: expected a square A, got shape {Am.shape}")
    n = Am.shape[0]
    if bv.shape in ((n, 1), (1, n)):
        bv = bv.reshape(n)
    if bv.shape != (n,):
        raise ShapeError(f"min_gain: expected b of shape ({n},) for A of shape {Am.shape}, got {bv.shape}")
    if not (np.all(np.isfinite(Am)) and np.all(np.isfinite(bv))):
        raise ParameterError("min_gain: expected finite A and b, got NaN or inf")
    return Am, bv


def _affine_map(A: FloatArray, b: FloatArray, sigma: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``k(p) = p M + k0`` with ``M = Sigma^-1 T^-1``, ``k0 = -(p_sigma Sigma^-1 + a) T^-1`` (5.37)/(5.39)."""
    n = A.shape[0]
    C = np.empty((n, n))
    col = b.copy()
    for i in range(n):
        C[:, i] = col
        col = A @ col
    # scale-free controllability test: the columns A^i b differ by orders of magnitude
    Cn = C / np.linalg.norm(C, axis=0, keepdims=True).clip(min=1e-300)
    sv = np.linalg.svd(Cn, compute_uv=False)
    if sv[-1] <= 1e-10 * sv[0]:
        raise ControlDesignError(
            "min_gain: expected a controllable pair (A, b) (Definition 5.4.1); "
            f"the controllability matrix has rank < {n} (singular values down to {sv[-1]:.2e})"
        )
    qrow = np.linalg.solve(C.T, np.eye(n)[:, -1])  # last row of C^-1: qrow' C = e_n'
    Tinv = np.empty((n, n))
    r = qrow
    for i in range(n):
        Tinv[i] = r
        r = r @ A
    a = cast(FloatArray, np.poly(A)[::-1][:n])  # det(sI - A) = s^n + a_{n-1} s^(n-1) + ... + a_0
    S = shift_matrix(sigma, n)
    Sinv = np.linalg.inv(S)
    p_sigma = np.array([comb(n, i) * sigma ** (n - i) for i in range(n)])
    M = Sinv @ Tinv
    k0 = -(p_sigma @ Sinv + a) @ Tinv
    return M, k0, a


# -- the search (5.42)-(5.45) ------------------------------------------------------------------


def _projected_gradient(
    q: FloatArray, M: FloatArray, k0: FloatArray, n: int, max_iter: int, gtol: float
) -> tuple[FloatArray, int, bool, float]:
    """Projected gradient on ``g(q) = ||p(q) M + k0||^2`` over ``q >= 0``.

    The step of (5.42) is chosen by a Barzilai-Borwein guess followed by an Armijo backtracking
    along the projection arc ``max(0, q - h grad)``: the thesis's "line search"; the projection
    is its rule of moving on the boundary hyper-surface of ``R+^n`` when the direction points out.
    """

    def value_grad(qv: FloatArray) -> tuple[float, FloatArray]:
        p, J = factor_polynomial(qv, n)
        k = p @ M + k0
        return float(k @ k), 2.0 * (k @ M.T) @ J  # (5.43)

    g, grad = value_grad(q)
    h = 1.0 / max(1.0, float(np.linalg.norm(grad)))
    kkt = np.inf
    for it in range(1, max_iter + 1):
        kkt = float(np.linalg.norm(q - np.maximum(q - grad, 0.0))) / max(1.0, g)
        if kkt <= gtol:
            return q, it - 1, True, kkt
        while True:
            q_new = np.maximum(q - h * grad, 0.0)
            d = q_new - q
            g_new, grad_new = value_grad(q_new)
            if g_new <= g + 1e-4 * float(grad @ d) or float(np.linalg.norm(d)) <= 1e-15 * (1.0 + float(np.linalg.norm(q))):
                break
            h *= 0.5
        s, y = q_new - q, grad_new - grad
        sy = float(s @ y)
        h = float(s @ s) / sy if sy > 0 else 10.0 * h  # Barzilai-Borwein step for the next guess
        h = min(max(h, 1e-20), 1e20)
        if float(np.linalg.norm(s)) == 0.0:
            break
        q, g, grad = q_new, g_new, grad_new
    kkt = float(np.linalg.norm(q - np.maximum(q - grad, 0.0))) / max(1.0, g)
    return q, max_iter, kkt <= gtol, kkt


def min_gain_result(
    A: ArrayLike,
    b: ArrayLike,
    sigma: float,
    *,
    starts: int = 8,
    seed: int = 0,
    max_iter: int = 20000,
    gtol: float = 1e-9,
    margin: float = 2e-3,
) -> MinGainResult:
    """The sigma-exponentially stabilising gain of least norm (Thm 5.4.1), with diagnostics.

    Parameters
    ----------
    A : (n, n), b : (n,)
        A controllable single-input pair (5.28); the closed loop is ``A - b k`` (``u = -k x``).
    sigma : float
        The required rate, ``< 0`` (Remark 5.4.1(2)): every pole ends with real part ``<= sigma``.
    starts : int
        Number of starts of the projected gradient: ``q = 0`` (all poles at ``sigma``, the
        ``k^0`` of the proof of Thm 5.4.1) and ``starts - 1`` random points of the orthant.
    seed : int
        Seed of the random starts (the result is deterministic for a given seed).
    max_iter, gtol : iteration cap per start and KKT tolerance (projected-gradient norm
        relative to ``max(1, ||k||^2)``).
    margin : float
        The search runs at ``sigma (1 + margin)``.  The minimiser typically sits on the boundary
        with an ``m``-fold pole exactly at the design rate (Example 5.4.2: ``m = 4``); the
        eigenvalues of a floating-point ``A - bk`` then scatter by about ``eps^(1/m)`` around it
        (5e-4 in the example), so without this small margin the computed poles would land just
        right of ``sigma``.  The cost in ``||k||`` is of order ``margin`` (0.003 % in the example).
    """
    Am, bv = _check_pair(A, b)
    n = Am.shape[0]
    try:
        sigma = float(sigma)
    except (TypeError, ValueError):
        raise ParameterError(f"min_gain: expected a real sigma < 0, got {sigma!r}") from None
    if not np.isfinite(sigma) or sigma >= 0:
        raise ParameterError(f"min_gain: expected a finite sigma < 0 (Remark 5.4.1), got {sigma}")
    if int(starts) < 1:
        raise ParameterError(f"min_gain: expected starts >= 1, got {starts}")
    if not (np.isfinite(margin) and 0.0 <= margin < 1.0):
        raise ParameterError(f"min_gain: expected 0 <= margin < 1, got {margin}")
    target = sigma * (1.0 + float(margin))

    open_poles = np.linalg.eigvals(Am)
    M, k0, _ = _affine_map(Am, bv, target)
    if float(open_poles.real.max()) <= sigma:
        # Thm 5.4.1: k* = 0 when A is sigma-exponentially stable by itself
        zero = np.zeros(n)
        return MinGainResult(zero, 0.0, open_poles, sigma, np.full(n, np.nan), np.full(n, np.nan), 0, True, 0.0, (0.0,))

    rng = np.random.default_rng(seed)
    scale = max(1.0, float(np.abs(open_poles).max()), abs(sigma))
    m = n // 2
    init = [np.zeros(n)]
    for _ in range(int(starts) - 1):
        q0 = np.empty(n)
        q0[:m] = rng.uniform(0.0, 2.0 * scale, m)  # damping terms ~ 2 zeta w
        q0[m : 2 * m] = rng.uniform(0.0, 1.0, m) * scale**2  # r_i ~ w^2
        if n % 2:
            q0[2 * m] = rng.uniform(0.0, scale)
        init.append(q0)

    best: tuple[float, FloatArray, int, bool, float] | None = None
    norms = []
    for q0 in init:
        q, it, ok, kkt = _projected_gradient(q0, M, k0, n, int(max_iter), float(gtol))
        p, _ = factor_polynomial(q, n)
        k = p @ M + k0
        nk = float(np.linalg.norm(k))
        norms.append(nk)
        if best is None or nk < best[0] - 1e-12 * max(1.0, nk) or (abs(nk - best[0]) <= 1e-12 * max(1.0, nk) and ok and not best[3]):
            best = (nk, q, it, ok, kkt)
    assert best is not None
    nk, q, it, ok, kkt = best
    p, _ = factor_polynomial(q, n)
    k = p @ M + k0
    poles = np.linalg.eigvals(Am - np.outer(bv, k))
    return MinGainResult(k, nk, poles, sigma, q, p, it, ok, kkt, tuple(norms))


def min_gain(A: ArrayLike, b: ArrayLike, sigma: float, *, starts: int = 8, seed: int = 0, **kw: float) -> FloatArray:
    """The minimal-gain ``k`` (Thm 5.4.1) as an array: ``u = -k x``, poles of ``A - bk`` at or left of ``sigma``.

    See :func:`min_gain_result` for the parameters and the diagnostics.
    """
    return min_gain_result(A, b, sigma, starts=starts, seed=seed, **kw).k  # type: ignore[arg-type]


# -- the controller min_gain of a script (declared for dmdl.control.library) ---------------------


def _build_min_gain(req: DesignRequest) -> Design:
    from dmdl.control.hold import hold_design, lyapunov_for

    A, B, _ = req.linearization()
    sigma = float(req.params["sigma"])
    if not sigma < 0:
        raise ParameterError(f"sigma: expected a decay rate < 0, got {sigma:g}", param="sigma")
    k = np.atleast_2d(min_gain(A, B[:, 0], sigma))
    return hold_design(req, k, lyapunov_for(A, B, k), A=A, B=B)


MIN_GAIN = ControllerSpec(
    "min_gain", frozenset({"hold"}),
    {"sigma": ParamSpec("number", None, "required decay: every pole at or left of sigma (< 0)", required=True)},
    _build_min_gain, "the sigma-exponentially stabilising gain of least norm (Thm 5.4.1)",
    moves="holds any stationary point whose linearisation it stabilises")
