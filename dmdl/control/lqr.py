"""LQR in python-control's convention, and the thesis's own Riccati equation (4.5).

Two conventions live here and must never be confused:

* :func:`lqr` is the standard one (python-control, Chapter 6 of the thesis): the stabilising
  solution ``S`` of ``A'S + SA - S B R^-1 B' S + Q = 0`` and the optimal law ``u = -K x`` with
  ``K = R^-1 B' S``.  Chapter 6's gains (``R = 1``) come from this.
* :func:`thesis_riccati` is Section 4.1's ``Ricc(A, b, Q)`` (4.5):
  ``A'K + KA - 2 K b b' K + Q = 0`` with the law ``u = -b'K x`` (4.4).  Equation (4.5) is the
  standard ARE with ``R = 1/2``, so its ``K`` equals :func:`lqr`'s ``S`` for ``R = 1/2``; but the
  thesis's gain :func:`thesis_gain` ``b'K`` is *half* of that LQR gain ``R^-1 b'S = 2 b'K``.  It
  stabilises because ``(A - bb'K)'K + K(A - bb'K) = -Q`` (the Lyapunov identity (4.20)), with a
  gain margin of one half relative to the LQR optimum.

Pairs are checked with the Popov-Belevitch-Hautus (PBH) test: the mode ``lambda`` of ``A`` is
uncontrollable when ``[A - lambda I, B]`` loses rank.
"""

from __future__ import annotations

__all__ = ["lqr", "thesis_riccati", "thesis_gain", "controllable", "stabilizable", "state_weight", "input_weight",
           "LQR", "THESIS_RICCATI"]

from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.control.library import ControllerSpec, Design, DesignRequest, ParamSpec
from dmdl.errors import ControlDesignError, ParameterError, ShapeError

FloatArray = NDArray[np.float64]
#: eigenvalues as numpy returns them: float64 when all are real, else complex128
EigArray = NDArray[np.inexact[Any]]

#: relative tolerance of the PBH rank tests and of the symmetry / definiteness checks
DEFAULT_TOL = 1e-8


# ---------------------------------------------------------------------------------------------
# checking and reshaping


def _numeric(name: str, value: ArrayLike) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ShapeError(f"{name}: expected a real array, got {value!r}") from None
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name}: expected finite entries, got {arr.tolist()}")
    return arr


def _square(name: str, value: ArrayLike, n: int | None = None) -> FloatArray:
    M = _numeric(name, value)
    if M.ndim != 2 or M.shape[0] != M.shape[1] or (n is not None and M.shape[0] != n):
        want = f"({n}, {n})" if n is not None else "(n, n)"
        raise ShapeError(f"{name}: expected a square matrix of shape {want}, got shape {M.shape}")
    return M


def _pair(A: ArrayLike, B: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """``A`` as ``(n, n)`` and ``B`` as ``(n, m)`` (a 1-D ``b`` becomes one column)."""
    A = _square("A", A)
    n = A.shape[0]
    if n == 0:
        raise ShapeError("A: expected at least one state, got shape (0, 0)")
    B = _numeric("B", B)
    if B.ndim == 1:
        B = B.reshape(-1, 1)
    if B.ndim != 2 or B.shape[0] != n or B.shape[1] == 0:
        raise ShapeError(f"B: expected shape ({n},) or ({n}, m) to match A, got shape {B.shape}")
    return A, B


def _symmetric(name: str, M: FloatArray, tol: float) -> FloatArray:
    scale = max(1.0, float(np.max(np.abs(M))))
    asym = float(np.max(np.abs(M - M.T)))
    if asym > tol * scale:
        raise ParameterError(
            f"{name}: expected a symmetric matrix, got one with |{name} - {name}'| = {asym:.3g}", param=name
        )
    return 0.5 * (M + M.T)


def _weights(Q: ArrayLike, R: ArrayLike, n: int, m: int, tol: float) -> tuple[FloatArray, FloatArray]:
    """The LQR weights checked: ``Q`` (n x n) symmetric ``>= 0``, ``R`` (a number or m x m)
    symmetric ``> 0``."""
    Q_ = _weight("Q", _square("Q", Q, n), tol, strict=False)
    R_ = _numeric("R", R)
    if R_.ndim == 0:
        R_ = R_ * np.eye(m)
    return Q_, _weight("R", _square("R", R_, m), tol, strict=True)


def _weight(name: str, M: FloatArray, tol: float, *, strict: bool) -> FloatArray:
    """Symmetrise ``M`` and check ``M >= 0`` (or ``M > 0`` when ``strict``)."""
    M = _symmetric(name, M, tol)
    lam = np.linalg.eigvalsh(M)
    scale = max(1.0, float(np.max(np.abs(lam))))
    if strict and lam[0] <= tol * scale:
        raise ParameterError(
            f"{name}: expected a positive definite matrix, got smallest eigenvalue {lam[0]:.6g}", param=name
        )
    if not strict and lam[0] < -tol * scale:
        raise ParameterError(
            f"{name}: expected a positive semidefinite matrix, got smallest eigenvalue {lam[0]:.6g}", param=name
        )
    return M


def _fmt(lam: complex) -> str:
    lam = complex(lam)
    if abs(lam.imag) <= 1e-12 * max(1.0, abs(lam)):
        return f"{lam.real:.6g}"
    return f"{lam.real:.6g}{lam.imag:+.6g}j"


def _pbh_defects(A: FloatArray, C: FloatArray, tol: float, *, columns: bool, which: str) -> list[complex]:
    """The eigenvalues of ``A`` where ``[A - lam I, C]`` (columns) or ``[A - lam I; C]`` (rows)
    loses rank, among those selected by ``which`` ("all", "unstable": Re >= 0, "axis": Re = 0).

    The rank test is relative: smallest singular value <= ``tol * max(1, ||[A, C]||)``.  An
    eigenvalue computed with a small error still shows the defect, because the smallest
    singular value of ``[A - lam I, C]`` grows only as fast as that error.
    """
    n = A.shape[0]
    lams = np.linalg.eigvals(A)
    stacked = np.hstack([A, C]) if columns else np.vstack([A, C])
    scale = max(1.0, float(np.linalg.norm(stacked, 2)))
    found: list[complex] = []
    for lam in lams:
        mag = max(1.0, abs(lam))
        if which == "unstable" and lam.real < -tol * mag:
            continue
        if which == "axis" and abs(lam.real) > tol * mag:
            continue
        shifted = A - lam * np.eye(n)
        M = np.hstack([shifted, C]) if columns else np.vstack([shifted, C])
        smin = np.linalg.svd(M, compute_uv=False)[-1]
        if smin <= tol * scale:
            # one report per conjugate pair / repeated eigenvalue
            if not any(abs(lam - f) <= 1e-6 * mag or abs(lam - np.conj(f)) <= 1e-6 * mag for f in found):
                found.append(complex(lam))
    return found


# ---------------------------------------------------------------------------------------------
# pair tests


def controllable(A: ArrayLike, B: ArrayLike, *, tol: float = DEFAULT_TOL) -> bool:
    """True when ``(A, B)`` is controllable: ``rank [A - lam I, B] = n`` at every eigenvalue (PBH)."""
    A, B = _pair(A, B)
    return not _pbh_defects(A, B, tol, columns=True, which="all")


def stabilizable(A: ArrayLike, B: ArrayLike, *, tol: float = DEFAULT_TOL) -> bool:
    """True when every mode of ``A`` with ``Re lam >= 0`` is controllable through ``B`` (PBH)."""
    A, B = _pair(A, B)
    return not _pbh_defects(A, B, tol, columns=True, which="unstable")


def _check_design(A: FloatArray, B: FloatArray, Q: FloatArray, tol: float) -> None:
    bad = _pbh_defects(A, B, tol, columns=True, which="unstable")
    if bad:
        modes = ", ".join(_fmt(lam) for lam in bad)
        noun = "mode at" if len(bad) == 1 else "modes at"
        verb = "is" if len(bad) == 1 else "are"
        raise ControlDesignError(f"(A, B) is not stabilisable: {noun} {modes} {verb} uncontrollable",
                                 code="not-stabilisable")
    # A stabilising ARE solution exists iff, besides stabilisability, no mode on the imaginary
    # axis is unobservable through Q.  (An unobservable mode with Re > 0 is harmless: the
    # stabilising solution then mirrors it.)  Q v = 0 iff Q^(1/2) v = 0 for Q >= 0.
    blind = _pbh_defects(A, Q, tol, columns=False, which="axis")
    if blind:
        modes = ", ".join(_fmt(lam) for lam in blind)
        raise ControlDesignError(
            f"(A, Q) is not detectable: mode at {modes} (on the imaginary axis) is not weighted by Q, "
            "so no stabilising Riccati solution exists; add weight on that mode",
            code="not-stabilisable", param="Q",
        )


def _solve_are(A: FloatArray, B: FloatArray, Q: FloatArray, R: FloatArray) -> FloatArray:
    from dmdl.parser.loader import cached_arrays

    def solve() -> tuple[FloatArray]:
        import scipy.linalg  # only when not cached: dmdl's start-up does without scipy

        return (scipy.linalg.solve_continuous_are(A, B, Q, R),)

    try:
        (S,) = cached_arrays("care", solve, A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ControlDesignError(f"the Riccati equation could not be solved: {exc}") from None
    return 0.5 * (S + S.T)


# ---------------------------------------------------------------------------------------------
# designs


def lqr(
    A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike | float, *, tol: float = DEFAULT_TOL
) -> tuple[FloatArray, FloatArray, EigArray]:
    """Standard LQR, python-control's convention: ``u = -K x``.

    Solves ``A'S + SA - S B R^-1 B'S + Q = 0`` for the stabilising ``S`` and returns
    ``K = R^-1 B'S``.  This is the convention of Chapter 6 (``R = 1``), *not* the thesis's
    (4.4)-(4.5); for that see :func:`thesis_riccati`.

    Parameters
    ----------
    A : (n, n) array
    B : (n,) or (n, m) array
    Q : (n, n) symmetric array, ``Q >= 0``
    R : scalar or (m, m) symmetric array, ``R > 0``

    Returns
    -------
    K : (m, n) array, the gain of ``u = -K x``
    S : (n, n) array, the stabilising Riccati solution
    E : (n,) complex array, the closed-loop eigenvalues ``eig(A - B K)``

    Raises
    ------
    ShapeError
        Shapes that do not fit together.
    ParameterError
        Non-finite entries, ``Q`` not symmetric ``>= 0``, ``R`` not symmetric ``> 0``.
    ControlDesignError
        ``(A, B)`` not stabilisable, or a mode on the imaginary axis not weighted by ``Q``.
    """
    A, B = _pair(A, B)
    n, m = B.shape
    Q, R_arr = _weights(Q, R, n, m, tol)
    _check_design(A, B, Q, tol)
    S = _solve_are(A, B, Q, R_arr)
    K = cast(FloatArray, np.linalg.solve(R_arr, B.T @ S))  # float64 in, float64 out
    E = np.linalg.eigvals(A - B @ K)
    if np.max(E.real) >= 0.0:  # pragma: no cover - guarded by the checks above
        raise ControlDesignError(f"the Riccati solution does not stabilise: closed-loop poles {E}")
    return K, S, E


def thesis_riccati(A: ArrayLike, b: ArrayLike, Q: ArrayLike, *, tol: float = DEFAULT_TOL) -> FloatArray:
    """The thesis's ``Ricc(A, b, Q)``: the symmetric ``K > 0`` with ``A'K + KA - 2 K b b'K + Q = 0`` (4.5).

    The law that goes with it is ``u = -b'K x`` (4.4), gain :func:`thesis_gain` ``b'K``.  Equation
    (4.5) is the standard ARE with ``R = 1/2`` (so ``K`` is :func:`lqr`'s ``S`` for ``R = 1/2``),
    but the thesis's gain ``b'K`` is half of the LQR gain ``R^-1 b'K = 2 b'K``.  It still
    stabilises: ``(A - bb'K)'K + K(A - bb'K) = -Q`` (4.20).  A multi-column ``B`` is accepted
    (``A'K + KA - 2 K B B'K + Q = 0``, law ``u = -B'K x``).

    Parameters
    ----------
    A : (n, n) array
    b : (n,) or (n, m) array
    Q : (n, n) symmetric array, ``Q >= 0`` (the thesis takes ``Q > 0``)

    Returns
    -------
    K : (n, n) symmetric positive definite array

    Raises
    ------
    ControlDesignError
        ``(A, b)`` not stabilisable, no stabilising solution, or a solution that is only
        semidefinite (a singular ``Q`` that leaves a stable mode unweighted).
    """
    A, B = _pair(A, b)
    n, m = B.shape
    Q = _weight("Q", _square("Q", Q, n), tol, strict=False)
    _check_design(A, B, Q, tol)
    K = _solve_are(A, B, Q, 0.5 * np.eye(m))
    lam = np.linalg.eigvalsh(K)
    if lam[0] <= tol * max(1.0, lam[-1]):
        raise ControlDesignError(
            f"the solution of (4.5) is not positive definite (smallest eigenvalue {lam[0]:.3g}); "
            "the thesis needs K > 0: weight every mode in Q"
        )
    return K


def thesis_gain(b: ArrayLike, K: ArrayLike) -> FloatArray:
    """The thesis's gain ``b'K`` of the law ``u = -b'K x`` (4.4) -- not the LQR gain ``2 b'K``.

    Returns shape ``(n,)`` for a 1-D ``b`` and ``(m, n)`` for an ``(n, m)`` ``B``.
    """
    b_arr = _numeric("b", b)
    K = _square("K", K)
    n = K.shape[0]
    if b_arr.ndim == 1 and b_arr.shape == (n,):
        return b_arr @ K
    if b_arr.ndim == 2 and b_arr.shape[0] == n:
        return b_arr.T @ K
    raise ShapeError(f"b: expected shape ({n},) or ({n}, m) to match K, got shape {b_arr.shape}")


# ---------------------------------------------------------------------------------------------
# the controllers lqr and thesis_riccati of a script (declared for dmdl.control.library)


def state_weight(req: DesignRequest) -> FloatArray:
    """The request's ``Q`` (default: the identity), checked ``n x n``."""
    n = req.plant.n_states
    Q = req.params.get("Q")
    Q = np.eye(n) if Q is None else np.asarray(Q, dtype=float)
    if Q.shape != (n, n):
        raise ParameterError(f"Q: expected a {n} x {n} matrix for {req.plant.name}, got shape {Q.shape}",
                             code="wrong-shape", param="Q")
    return cast(FloatArray, Q)


def input_weight(req: DesignRequest) -> FloatArray:
    """The request's ``R`` (default: the identity; a number is that times the identity), ``m x m``."""
    m = req.plant.n_inputs
    R = req.params.get("R")
    R = np.eye(m) if R is None else np.asarray(R, dtype=float)
    if R.ndim == 0:
        R = R * np.eye(m)
    if R.shape != (m, m):
        raise ParameterError(f"R: expected a number or a {m} x {m} matrix, got shape {R.shape}",
                             code="wrong-shape", param="R")
    return cast(FloatArray, R)


def _build_lqr(req: DesignRequest) -> Design:
    from dmdl.control.hold import hold_design

    A, B, _ = req.linearization()
    k, S, _E = lqr(A, B, state_weight(req), input_weight(req))
    return hold_design(req, k, S, A=A, B=B)


def _build_thesis(req: DesignRequest) -> Design:
    from dmdl.control.hold import hold_design

    A, B, _ = req.linearization()
    K = thesis_riccati(A, B, state_weight(req))
    k = np.atleast_2d(thesis_gain(B, K))
    return hold_design(req, k, K, thesis=True, A=A, B=B)


_HOLDS_ANY = "holds any stationary point whose linearisation it stabilises"

LQR = ControllerSpec(
    "lqr", frozenset({"hold"}),
    {"Q": ParamSpec("matrix", None, "state weight (default identity)"),
     "R": ParamSpec("matrix", None, "input weight (default 1)")},
    _build_lqr, "standard LQR on the linearisation at the point, u = -K dx, K = R^-1 B'S (Chapter 6)",
    moves=_HOLDS_ANY)

THESIS_RICCATI = ControllerSpec(
    "thesis_riccati", frozenset({"hold"}),
    {"Q": ParamSpec("matrix", None, "state weight (default identity)")},
    _build_thesis, "the thesis's Riccati (4.5), u = -b'K dx (4.4); region L of Thm 4.1.2",
    moves=_HOLDS_ANY)
