"""Bounded-input stationary sets and regions of attraction: the "lemon" of Section 4.1.

For ``xdot = A x + b u`` with ``|u| <= u_max`` and the affine law ``u = -k x + v`` (4.7) (the
thesis's ``k = b'K``, ``K`` from (4.5)), each constant ``v`` gives the stationary point
``x_v = w v``, ``w = -(A - bk)^-1 b`` (4.9), held by the input ``u_v = c v`` with
``c = 1 - k w`` (4.10).  Theorem 4.1.1: the admissible ``v`` form ``V = (u_max/|c|) [-1, 1]``,
or all of R when ``c = 0``; Lemma 4.1.1: ``c = 0`` iff ``rank A = n - 1`` (then ``X = Ker A``,
Cor. 4.1.1).  A one-line reason, valid for *any* stabilising ``k``: by the matrix determinant
lemma ``det A = det(A - bk) (1 + k (A - bk)^-1 b)``, i.e. ``c = det A / det(A - bk)``.

Theorem 4.1.2: the region of attraction contains ``L = union over v in V of E(K, v)``,
``E(K, v) = {(x - x_v)'K(x - x_v) <= alpha_v}``.  :class:`Region` decides membership in ``L``
and gives a signed, continuous margin usable as a guard (the thesis's guard is ``x in dL``,
Section 4.2).

The theorem is about the *linear* model: "we assume that the linearized model is adequate on
``L``" (Section 4.2).  Nothing here checks that; ``limit=`` bounds ``L`` to a box of deviations
where the caller trusts the linearisation.
"""

from __future__ import annotations

__all__ = ["StationarySet", "Region", "stationary_set", "region_of_attraction"]

import math
from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.control.base import wrapped_error
from dmdl.control.lqr import DEFAULT_TOL, _numeric, _pair, _square, _symmetric
from dmdl.errors import ControlDesignError, ParameterError, ShapeError

FloatArray = NDArray[np.float64]

#: grid points of the coarse search over v before the golden-section refinement
_GRID = 65
#: golden-section steps: the bracket shrinks by 0.618**60 ~ 3e-13 of two grid cells
_GOLDEN_STEPS = 60
_INV_PHI = (math.sqrt(5.0) - 1.0) / 2.0


# ---------------------------------------------------------------------------------------------
# Theorem 4.1.1: the stationary set


@dataclass(frozen=True)
class StationarySet:
    """The stationary set ``X = w V`` under ``u = -k x + v``, ``|u| <= u_max`` (Thm 4.1.1).

    Attributes
    ----------
    w : (n,) array
        The direction ``-(A - bk)^-1 b`` of (4.9): ``x_v = w v``.
    c : float
        ``u_v / v = 1 - k w``; for the thesis's gain ``k = b'K`` this is
        ``b'K(A - bb'K)^-1 b + 1`` of (4.10)-(4.11).  Zero iff ``rank A = n - 1`` (Lemma 4.1.1).
    u_max : float
        The input bound the set is computed for.
    kind : str
        ``"segment"`` (``V = (u_max/|c|) [-1, 1]``, rank ``A = n``) or ``"line"`` (``V = R``,
        ``X = Ker A``, Cor. 4.1.1).
    gain : (n,) array
        The feedback gain ``k`` (``b'K`` for the thesis's law (4.4)).
    """

    w: FloatArray
    c: float
    u_max: float
    kind: str
    gain: FloatArray

    @property
    def v_max(self) -> float:
        """The half-width of ``V``: ``u_max / |c|``, or ``inf`` on a line."""
        if self.kind == "line":
            return math.inf
        return self.u_max / abs(self.c)

    @property
    def V(self) -> tuple[float, float]:
        """The interval of admissible open-loop terms ``v`` (4.11)."""
        return (-self.v_max, self.v_max)

    def point(self, v: ArrayLike) -> FloatArray:
        """The stationary point ``x_v = -(A - bk)^-1 b v`` (4.9); shape ``v.shape + (n,)``."""
        va = _numeric("v", v)
        return va[..., None] * self.w

    def u_v(self, v: ArrayLike) -> FloatArray | float:
        """The input that holds ``x_v``: ``u_v = c v`` (4.10); exactly 0 on a line (Remark 4.1.2)."""
        va = _numeric("v", v)
        out = np.zeros_like(va) if self.kind == "line" else self.c * va
        return float(out) if out.ndim == 0 else out


def _stationary(A: FloatArray, b: FloatArray, k: FloatArray, u_bound: float, tol: float) -> StationarySet:
    """Thm 4.1.1 for a checked single-input ``(A, b)`` and a stabilising gain ``k`` (n,)."""
    Acl = A - np.outer(b, k)
    try:
        w = cast(FloatArray, -np.linalg.solve(Acl, b))  # float64 in, float64 out
    except np.linalg.LinAlgError:
        raise ControlDesignError("A - b k is singular: the gain does not stabilise (A, b)") from None
    kw = float(k @ w)
    c = 1.0 - kw
    # c is a difference of O(1) numbers; Lemma 4.1.1 makes it exactly 0 when rank A = n - 1.
    kind = "line" if abs(c) <= tol * max(1.0, abs(kw)) else "segment"
    return StationarySet(w=w, c=c, u_max=float(u_bound), kind=kind, gain=k.copy())


def _hurwitz(Acl: FloatArray, what: str) -> None:
    eig = np.linalg.eigvals(Acl)
    worst = eig[np.argmax(eig.real)]
    if worst.real >= 0.0:
        raise ControlDesignError(
            f"{what} is not Hurwitz (eigenvalue {complex(worst):.6g}): the law does not stabilise the "
            "linear model, so it has no region of attraction"
        )


def _single_input(A: ArrayLike, b: ArrayLike) -> tuple[FloatArray, FloatArray]:
    A, B = _pair(A, b)
    if B.shape[1] != 1:
        raise ShapeError(
            f"b: Thm 4.1.1 is for a single input; expected shape ({A.shape[0]},), got {B.shape} "
            f"({B.shape[1]} inputs)"
        )
    return A, B[:, 0]


def _gain(k: ArrayLike | None, B: FloatArray, K: FloatArray) -> FloatArray:
    """The gain as ``(m, n)``; the thesis's ``B'K`` (4.4) when ``k`` is None."""
    n, m = B.shape
    if k is None:
        return B.T @ K
    g = _numeric("gain", k)
    if g.ndim == 1 and m == 1 and g.shape == (n,):
        return g.reshape(1, n)
    if g.shape != (m, n):
        raise ShapeError(f"gain: expected shape {(n,) if m == 1 else (m, n)} for u = -k x, got {g.shape}")
    return g


def _pos_def(name: str, K: FloatArray, tol: float) -> FloatArray:
    K = _symmetric(name, K, tol)
    lam = np.linalg.eigvalsh(K)
    if lam[0] <= tol * max(1.0, abs(lam[-1])):
        raise ParameterError(
            f"{name}: expected a positive definite matrix, got smallest eigenvalue {lam[0]:.6g}"
        )
    return K


def stationary_set(
    A: ArrayLike,
    b: ArrayLike,
    K: ArrayLike,
    u_max: float = 1.0,
    *,
    gain: ArrayLike | None = None,
    tol: float = DEFAULT_TOL,
) -> StationarySet:
    """The stationary points under ``u = -b'K x + v``, ``|u| <= u_max`` (Thm 4.1.1, Lemma 4.1.1).

    ``X = -(A - bb'K)^-1 b V`` (4.12)-(4.13) with ``V = (u_max/|c|) [-1, 1]``,
    ``c = b'K(A - bb'K)^-1 b + 1``; when ``c = 0`` (relative tolerance ``tol``), which happens iff
    ``rank A = n - 1`` (Lemma 4.1.1), ``V = R`` and ``X = Ker A`` (Cor. 4.1.1).  The thesis writes
    the bound 1; ``u_max`` generalises it.

    Parameters
    ----------
    A, b : (n, n) and (n,) arrays, the linear model (4.3)
    K : (n, n) array, the thesis's ``Ricc(A, b, Q)`` solution (:func:`~dmdl.control.lqr.thesis_riccati`)
    u_max : float > 0
    gain : (n,) array, optional
        Another stabilising gain ``k`` of ``u = -k x + v`` (e.g. an LQR gain); then ``w = -(A - bk)^-1 b``,
        ``c = 1 - k w`` and ``K`` is not used.  Default: the thesis's ``b'K``.
    """
    A, b1 = _single_input(A, b)
    n = A.shape[0]
    K = _square("K", K, n)
    u = _numeric("u_max", u_max)
    if u.ndim != 0 or not u > 0:
        raise ParameterError(f"u_max: expected one finite bound > 0, got {u.tolist()}")
    k = _gain(gain, b1.reshape(n, 1), K)[0]
    _hurwitz(A - np.outer(b1, k), "A - b k")
    return _stationary(A, b1, k, float(u), tol)


# ---------------------------------------------------------------------------------------------
# Theorem 4.1.2: the region of attraction


def _fmt(a: ArrayLike) -> str:
    """A short tuple of numbers for messages (``-0`` shown as ``0``)."""
    return "(" + ", ".join(f"{float(t) + 0.0:.4g}" for t in np.ravel(a)) + ")"


def _direction(w: FloatArray) -> FloatArray:
    """``w`` scaled to unit length with its largest entry positive, for display."""
    d = w / np.linalg.norm(w)
    d = d * np.sign(d[np.argmax(np.abs(d))])
    d[np.abs(d) < 1e-12] = 0.0
    return d


class Region:
    """The set ``L`` of Thm 4.1.2, in plant coordinates, with a signed margin for guards.

    Not built directly: see :func:`region_of_attraction`.

    Attributes
    ----------
    kind : str
        ``"segment"`` (rank ``A = n``: a lemon of ellipsoids shrinking to the ends of ``X``),
        ``"line"`` (rank ``A = n - 1``: a hyper-cylinder along ``Ker A``, Remark 4.1.2) or
        ``"point"`` (several inputs: only ``E(K, 0)``).
    empty : bool
        True when the feed-forward ``u_eq`` uses the whole bound (``u_max - |u_eq| <= 0``), or
        what it leaves is so small that ``alpha_0`` underflows to 0; then
        :meth:`contains` is False everywhere and :meth:`margin` is negative everywhere.
    stationary : StationarySet or None
        The stationary set (single input, non-empty region).
    K, gain, center, angles, u_max, u_eq, u_eff, limit
        The data the region was built from; ``u_eff = u_max - |u_eq|`` is the bound left to the
        feedback.

    The margin
    ----------
    ``margin(x) = max over v in V of [sqrt(alpha_v) - ||dx - x_v||_K]`` with ``||z||_K = sqrt(z'Kz)``
    and ``dx`` the (wrapped) deviation from ``center``.  It is >= 0 exactly on ``L``, continuous,
    and measured in the units of ``||.||_K``; ``normalized=True`` divides by ``sqrt(alpha_0)``,
    the largest radius, so that the margin is 1 at the centre and dimensionless.  On a segment
    the maximand is concave in ``v`` (a tent minus a norm of an affine function), so a grid
    followed by golden-section search finds the maximum; on a line the closed form
    ``t* = w'K dx / w'K w`` is used.  With ``limit``, the margin is the smaller of that and
    ``min_i sqrt(K_ii) (limit_i - |dx_i|)`` (the box's margin in the same ``K``-norm units).
    """

    def __init__(
        self,
        *,
        K: FloatArray,
        gain: FloatArray,
        center: FloatArray,
        angles: NDArray[np.bool_],
        u_max: FloatArray,
        u_eq: FloatArray,
        limit: FloatArray | None,
        stationary: StationarySet | None,
        kind: str,
    ) -> None:
        self.K = K
        self.gain = gain
        self.center = center
        self.angles = angles
        self.u_max = u_max
        self.u_eq = u_eq
        self.u_eff = u_max - np.abs(u_eq)
        self.limit = limit
        self.stationary = stationary
        self.kind = kind
        self.empty = bool(np.any(self.u_eff <= 0.0))
        self.n = K.shape[0]
        # k_i K^-1 k_i': the largest |k_i dx|^2 per unit of dx'K dx (the Lagrange solution (4.25))
        self._kkk = np.einsum("ij,ij->i", gain, np.linalg.solve(K, gain.T).T)
        if self.empty:
            self.alpha0 = 0.0
        else:
            self.alpha0 = float(np.min(self.u_eff**2 / self._kkk))
            if not (self.alpha0 > 0.0 and math.isfinite(self.alpha0) and math.sqrt(self.alpha0) > 0.0):
                # a bound so small that u_eff^2 underflows (4.9e-324): no state fits inside
                self.empty, self.alpha0 = True, 0.0
        self._box_scale = np.sqrt(np.diag(K))

    # -- the ellipsoids -------------------------------------------------------------------

    def alpha(self, v: ArrayLike) -> FloatArray | float:
        """``alpha_v = (u_eff - |u_v|)^2 / (k K^-1 k')`` (4.27), reported as 0 outside ``V``.

        With the thesis's ``k = b'K`` the denominator is ``b'K K^-1 K b = b'Kb``, i.e. (4.27).
        """
        va = _numeric("v", v)
        if self.empty:
            out = np.zeros_like(va)
        elif self.stationary is None:  # several inputs: only v = 0
            out = np.where(va == 0.0, self.alpha0, 0.0)
        else:
            slack = np.maximum(self.u_eff[0] - np.abs(self.stationary.u_v(va)), 0.0)
            out = slack**2 / self._kkk[0]
        return float(out) if np.ndim(out) == 0 else out

    # -- membership -----------------------------------------------------------------------

    def _batch(self, x: ArrayLike) -> tuple[FloatArray, bool]:
        try:
            X = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            raise ShapeError(f"expected a numeric state, got {x!r}") from None
        if X.shape == (self.n,):
            return X.reshape(1, self.n), True
        if X.ndim == 2 and X.shape[1] == self.n:
            return X, False
        raise ShapeError(f"expected x of shape ({self.n},) or (N, {self.n}), got {X.shape}")

    def deviation(self, x: ArrayLike) -> FloatArray:
        """``x - center`` with the angle coordinates wrapped to ``[-pi, pi)``; shape as ``x``."""
        X, single = self._batch(x)
        dx = X - self.center
        dx[:, self.angles] = (dx[:, self.angles] + np.pi) % (2.0 * np.pi) - np.pi
        return dx[0] if single else dx

    def _knorm(self, z: FloatArray) -> FloatArray:
        return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", z, self.K, z), 0.0))

    def _segment_argmax(self, dx: FloatArray) -> FloatArray:
        """argmax over ``v`` in ``V`` of ``sqrt(alpha_v) - ||dx - w v||_K``, vectorised over the batch."""
        st = self.stationary
        assert st is not None
        w, vmax = st.w, st.v_max
        s = 1.0 / math.sqrt(self._kkk[0])
        ueff, ac = self.u_eff[0], abs(st.c)
        Kw = self.K @ w
        a = np.einsum("ij,jk,ik->i", dx, self.K, dx)[:, None]
        beta = (dx @ Kw)[:, None]
        gamma = float(w @ Kw)

        def f(v: FloatArray) -> FloatArray:
            # ||dx - w v||_K^2 expanded, so that a whole (N, G) grid costs one broadcast
            q = np.maximum(a - 2.0 * v * beta + v * v * gamma, 0.0)
            return (ueff - ac * np.abs(v)) * s - np.sqrt(q)

        grid = np.linspace(-vmax, vmax, _GRID)[None, :]
        i = np.argmax(f(grid), axis=1)
        lo = grid[0, np.maximum(i - 1, 0)][:, None]
        hi = grid[0, np.minimum(i + 1, _GRID - 1)][:, None]
        # golden section on [lo, hi]: the maximand is concave, so the bracket keeps the maximum
        x1 = hi - _INV_PHI * (hi - lo)
        x2 = lo + _INV_PHI * (hi - lo)
        f1, f2 = f(x1), f(x2)
        for _ in range(_GOLDEN_STEPS):
            # left: the maximum is in [lo, x2], x1 becomes the new x2; else in [x1, hi]
            left = f1 >= f2
            hi = np.where(left, x2, hi)
            lo = np.where(left, lo, x1)
            nx1 = np.where(left, hi - _INV_PHI * (hi - lo), x2)
            nx2 = np.where(left, x1, lo + _INV_PHI * (hi - lo))
            fn = f(np.where(left, nx1, nx2))
            f1, f2 = np.where(left, fn, f2), np.where(left, f1, fn)
            x1, x2 = nx1, nx2
        return (0.5 * (lo + hi))[:, 0]

    def _best_v(self, dx: FloatArray) -> FloatArray:
        if self.stationary is None or self.empty:
            return np.zeros(dx.shape[0])
        st = self.stationary
        if st.kind == "line":
            Kw = self.K @ st.w
            return (dx @ Kw) / float(st.w @ Kw)
        return self._segment_argmax(dx)

    def best_v(self, x: ArrayLike) -> FloatArray | float:
        """The ``v`` whose ellipsoid ``E(K, v)`` is deepest at ``x`` (the maximiser in :meth:`margin`).

        The affine law ``u = u_eq - k dx + v`` (4.7) with this ``v`` drives ``x`` to ``x_v`` when
        ``x`` is in ``L``.  0 for several inputs.
        """
        X, single = self._batch(x)
        v = self._best_v(self.deviation(X))
        return float(v[0]) if single else v

    def margin(self, x: ArrayLike, *, normalized: bool = False) -> FloatArray | float:
        """Signed distance-like margin: ``>= 0`` on ``L``, ``< 0`` outside, continuous (see class doc).

        For an empty region it is ``-(1 + ||dx||_K)``: negative everywhere, without a unit.
        """
        X, single = self._batch(x)
        dx = self.deviation(X)
        if self.empty:
            m = -(1.0 + self._knorm(dx))
        else:
            if self.stationary is None:
                xv = np.zeros_like(dx)
                radius = np.full(dx.shape[0], math.sqrt(self.alpha0))
            else:
                v = self._best_v(dx)
                xv = self.stationary.point(v)
                radius = np.sqrt(np.asarray(self.alpha(v), dtype=float))
            m = radius - self._knorm(dx - xv)
            if self.limit is not None:
                box = np.min(self._box_scale * (self.limit - np.abs(dx)), axis=1)
                m = np.minimum(m, box)
            if normalized:
                m = m / math.sqrt(self.alpha0)
        return float(m[0]) if single else m

    def guard_margin(self, x: NDArray) -> float:
        """:meth:`margin` with ``normalized=True`` at one state, without the checks: a guard's hot path.

        The executor evaluates a hold's region at every control sample; for the hyper-cylinder
        and single-ellipsoid cases this is the closed form on preallocated data, several times
        faster than the batched path; a segment falls back to :meth:`margin`.
        """
        if self.empty:
            return float(self.margin(x, normalized=True))
        if self.stationary is not None and self.stationary.kind != "line":
            return self._segment_guard_margin(x)
        fast = self.__dict__.get("_fast")
        if fast is None:
            if self.stationary is not None:
                w = self.stationary.w
                Kw = self.K @ w
                P = np.eye(self.n) - np.outer(w, Kw) / float(w @ Kw)  # removes the Ker A coordinate
                M = P.T @ self.K @ P
            else:
                M = self.K
            fast = (np.ascontiguousarray(M), math.sqrt(self.alpha0),
                    tuple(int(i) for i in np.flatnonzero(self.angles)), self.center.copy())
            self._fast = fast
        M, r0, ang, c = fast
        dx = wrapped_error(x, c, ang)
        m = r0 - math.sqrt(max(float(M.dot(dx).dot(dx)), 0.0))
        if self.limit is not None:
            m = min(m, float(np.min(self._box_scale * (self.limit - np.abs(dx)))))
        return m / r0

    def _segment_guard_margin(self, x: NDArray) -> float:
        """The segment's margin in closed form at one state.

        The maximand ``f(v) = s (u_eff - |c v|) - sqrt(q(v))`` with ``q(v) = ||dx - w v||_K^2``
        is concave, so its maximum is at the kink ``v = 0``, an end of ``V``, or a root of
        ``f'(v) = 0``; squaring ``gamma v - beta = -/+ s|c| sqrt(q)`` gives one quadratic for both
        half-lines.  Agrees with :meth:`margin` (which searches) to rounding.
        """
        st = self.stationary
        assert st is not None
        fast = self.__dict__.get("_fast_seg")
        if fast is None:
            Kw = self.K @ st.w
            fast = (Kw, float(st.w @ Kw), 1.0 / math.sqrt(self._kkk[0]), float(self.u_eff[0]), abs(st.c),
                    st.v_max, tuple(int(i) for i in np.flatnonzero(self.angles)), self.center.copy(),
                    math.sqrt(self.alpha0))
            self._fast_seg = fast
        Kw, gamma, s, ueff, ac, vmax, ang, c0, r0 = fast
        dx = wrapped_error(x, c0, ang)
        a = float(self.K.dot(dx).dot(dx))
        beta = float(dx.dot(Kw))

        def f(v: float) -> float:
            return s * (ueff - ac * abs(v)) - math.sqrt(max(a - 2.0 * beta * v + gamma * v * v, 0.0))

        S = (s * ac) ** 2
        cands = [0.0, vmax, -vmax]
        qa, qb, qc = (gamma - S) * gamma, -2.0 * beta * (gamma - S), beta * beta - S * a
        if abs(qa) > 1e-300:
            disc = qb * qb - 4.0 * qa * qc
            if disc >= 0.0:
                r = math.sqrt(disc)
                cands += [(-qb + r) / (2.0 * qa), (-qb - r) / (2.0 * qa)]
        elif abs(qb) > 1e-300:
            cands.append(-qc / qb)
        m = max(f(v) for v in cands if -vmax <= v <= vmax)
        if self.limit is not None:
            m = min(m, float(np.min(self._box_scale * (self.limit - np.abs(dx)))))
        return m / r0

    def contains(self, x: ArrayLike) -> bool | NDArray[np.bool_]:
        """True where ``x`` lies in ``L`` (Thm 4.1.2), i.e. where :meth:`margin` is ``>= 0``."""
        m = self.margin(x)  # negative everywhere for an empty region
        if isinstance(m, float):
            return bool(m >= 0.0)
        return m >= 0.0

    # -- reporting ------------------------------------------------------------------------

    def describe(self) -> str:
        """One paragraph for logs and ``dmdl`` listings."""
        bound = f"|u| <= {_fmt(self.u_max)}"
        if np.any(self.u_eq != 0.0):
            bound += f" with feed-forward u_eq = {_fmt(self.u_eq)} (u_eff = {_fmt(self.u_eff)})"
        if self.empty:
            why = "the feed-forward uses the whole bound" if np.any(self.u_eff <= 0.0) else "the bound underflows"
            return f"empty region of attraction: {why} ({bound})"
        if self.kind == "point":
            text = f"ellipsoid E(K, 0) around {_fmt(self.center)}: dx'K dx <= {self.alpha0:.4g} ({bound})"
        elif self.kind == "line":
            assert self.stationary is not None
            text = (
                f"hyper-cylinder along Ker A = span{_fmt(_direction(self.stationary.w))} "
                f"around {_fmt(self.center)}, "
                f"K-radius {math.sqrt(self.alpha0):.4g} (Remark 4.1.2; {bound})"
            )
        else:
            assert self.stationary is not None
            text = (
                f"union of ellipsoids E(K, v) along X = {_fmt(self.stationary.w)} v, |v| <= "
                f"{self.stationary.v_max:.4g}, around {_fmt(self.center)}; alpha_0 = {self.alpha0:.4g}, "
                f"c = {self.stationary.c:.4g} (Thm 4.1.2; {bound})"
            )
        if np.any(self.angles):
            text += f"; angles wrapped at {np.flatnonzero(self.angles).tolist()}"
        if self.limit is not None:
            text += f"; limited to |dx| <= {_fmt(self.limit)}"
        return text

    def __repr__(self) -> str:
        return f"Region({self.describe()})"


def region_of_attraction(
    A: ArrayLike,
    b: ArrayLike,
    K: ArrayLike,
    u_max: ArrayLike | float,
    *,
    center: ArrayLike | None = None,
    angles: ArrayLike | None = None,
    u_eq: ArrayLike | float = 0.0,
    gain: ArrayLike | None = None,
    limit: ArrayLike | float | None = None,
    tol: float = DEFAULT_TOL,
) -> Region:
    """The region of attraction ``L`` under bounded input (Thm 4.1.2).

    ``L = union over v in V of E(K, v)``, ``E(K, v) = {(x - x_v)'K(x - x_v) <= alpha_v}``,
    ``x_v`` and ``V`` as in :func:`stationary_set`.

    *Thesis law* (``gain=None``): ``K`` solves (4.5) and ``u = -b'K x + v`` (4.7); then
    ``alpha_v = (b'Kb)^-1 (u_eff - |u_v|)^2`` (4.27), where the thesis writes 1 for ``u_eff``.

    *Any stabilising gain* (``gain=k``, e.g. standard LQR ``u = -k x``): ``K`` is then any
    Lyapunov matrix of ``A - bk`` (e.g. the ``S`` of :func:`~dmdl.control.lqr.lqr`) and
    ``alpha_v = (u_eff - |u_v|)^2 / (k K^-1 k')``.  The proof of Thm 4.1.2 carries over word for
    word: ``V(dx) = dx'K dx`` decreases along ``A - bk``, and the largest ``|k dx|`` on
    ``{dx'K dx <= alpha}`` is ``sqrt(alpha k K^-1 k')`` (the Lagrange solution (4.24)-(4.25) with
    ``c = k'``), so the input stays unsaturated on ``E(K, v)`` iff
    ``alpha k K^-1 k' <= (u_eff - |u_v|)^2``.  With ``k = b'K``, ``k K^-1 k' = b'K K^-1 K b = b'Kb``
    and this is the thesis's ``alpha_v``.

    *Several inputs* (``B`` of shape ``(n, m)``, ``m > 1``): only the ellipsoid at the centre
    (``v = 0``) is used, ``alpha = min_i (u_eff_i)^2 / (k_i K^-1 k_i')``; ``kind`` is ``"point"``.

    Parameters
    ----------
    A, b : (n, n) and (n,) or (n, m) arrays
        The linearisation at the equilibrium, in deviation coordinates.
    K : (n, n) symmetric positive definite array
        The thesis's Riccati solution, or with ``gain`` a Lyapunov matrix of ``A - bk``:
        ``(A - bk)'K + K(A - bk) <= 0`` is checked.
    u_max : float or (m,) array, > 0
        The input bound.
    center : (n,) array, optional
        The equilibrium in plant coordinates; states are measured as ``x - center``.
    angles : (n,) bool array, optional
        Coordinates whose deviation is wrapped to ``[-pi, pi)`` before the test.
    u_eq : float or (m,) array
        The feed-forward input at the equilibrium; the feedback keeps ``u_eff = u_max - |u_eq|``
        (conservative: the bound is made symmetric).  If ``u_eff <= 0`` the region is
        :attr:`Region.empty` (no error: a plan may ask and then report it).
    gain : (n,) or (m, n) array, optional
        The gain ``k`` of ``u = -k x``; default the thesis's ``B'K`` (4.4).
    limit : float or (n,) array, optional
        Per-coordinate bound on ``|dx_i|`` (``inf`` for none) where the linearisation is trusted;
        ``L`` is intersected with that box.  The thesis assumes the linear model on all of ``L``.
    tol : float
        Relative tolerance for ``c = 0`` (line vs segment) and the symmetry/Lyapunov checks.

    Raises
    ------
    ShapeError, ParameterError
        Bad shapes, non-finite values, ``u_max <= 0``, ``K`` not symmetric positive definite,
        ``limit <= 0``.
    ControlDesignError
        ``A - bk`` not Hurwitz, or ``K`` not a Lyapunov matrix of it (then the ellipsoids are not
        invariant and Thm 4.1.2 does not apply).
    """
    A, B = _pair(A, b)
    n, m = B.shape
    K = _pos_def("K", _square("K", K, n), tol)
    k = _gain(gain, B, K)

    def per_input(name: str, value: ArrayLike | float) -> FloatArray:
        arr = _numeric(name, value)
        if arr.ndim == 0:
            arr = np.full(m, float(arr))
        if arr.shape != (m,):
            raise ShapeError(f"{name}: expected a number or shape ({m},), got {arr.shape}")
        return arr

    umax = per_input("u_max", u_max)
    if np.any(umax <= 0.0):
        raise ParameterError(f"u_max: expected bounds > 0, got {umax.tolist()}")
    ueq = per_input("u_eq", u_eq)

    c0 = np.zeros(n) if center is None else _numeric("center", center)
    if c0.shape != (n,):
        raise ShapeError(f"center: expected shape ({n},), got {c0.shape}")
    if angles is None:
        mask = np.zeros(n, dtype=bool)
    else:
        mask = np.asarray(angles)
        if mask.shape != (n,) or mask.dtype != bool:
            raise ShapeError(f"angles: expected a boolean mask of shape ({n},), got {mask.dtype} {mask.shape}")
    lim: FloatArray | None = None
    if limit is not None:
        try:
            lim = np.asarray(limit, dtype=float)
        except (TypeError, ValueError):
            raise ShapeError(f"limit: expected numbers, got {limit!r}") from None
        if lim.ndim == 0:
            lim = np.full(n, float(lim))
        if lim.shape != (n,):
            raise ShapeError(f"limit: expected a number or shape ({n},), got {lim.shape}")
        if np.any(np.isnan(lim)) or np.any(lim <= 0.0):
            raise ParameterError(f"limit: expected bounds > 0 (inf for none), got {lim.tolist()}")

    Acl = A - B @ k
    _hurwitz(Acl, "A - B k")
    lyap = Acl.T @ K + K @ Acl
    worst = float(np.linalg.eigvalsh(0.5 * (lyap + lyap.T))[-1])
    if worst > tol * max(1.0, float(np.max(np.abs(lyap)))):
        what = "the thesis's law u = -b'K x" if gain is None else "u = -k x"
        raise ControlDesignError(
            f"K is not a Lyapunov matrix for {what}: (A - bk)'K + K(A - bk) has eigenvalue {worst:.4g} > 0, "
            "so the ellipsoids of Thm 4.1.2 are not invariant (for the thesis's law K must solve (4.5) "
            "with Q >= 0)"
        )

    stationary: StationarySet | None = None
    if m == 1:
        st = _stationary(A, B[:, 0], k[0], max(float(umax[0] - abs(ueq[0])), 0.0), tol)
        kind = st.kind
        if umax[0] - abs(ueq[0]) > 0.0:
            stationary = st
    else:
        kind = "point"
    return Region(
        K=K, gain=k, center=c0, angles=mask, u_max=umax, u_eq=ueq, limit=lim, stationary=stationary, kind=kind
    )
