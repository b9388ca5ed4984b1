"""A certified nonlinear region of attraction for a hold (Section 4.1, Section 4.2).

The region ``L`` of Thm 4.1.2 (:mod:`dmdl.control.roa`) is proved for the *linear* model with a
continuous-time law; the thesis assumes "that the linearized model is adequate on ``L``"
(Section 4.2).  The executor, however, applies the hold's law ``u = u_eq - k dx`` (4.7) sampled
and held (zero-order hold) at the script's rate, saturated to ``|u| <= u_max``, on the nonlinear
plant.  On a large ``L`` the linear model is not adequate: the rotary double pendulum's ``L`` at
``up_down`` admits states from which the next sample already leaves ``L``.

:func:`certified_region` returns the part of ``L`` where the executor's law is known to work:
the largest sublevel set ``{V <= c}`` of ``V(dx) = dx'P dx``, ``P`` the discrete Lyapunov matrix
of the sampled linear loop ``Phi = Ad - Bd k``, that

(a) lies inside ``L`` (analytically, through ``E(K, 0) ⊂ L``), and
(b) on which ``V`` strictly decreases along the nonlinear, saturated, sampled one-step map
    ``F`` (one sample of ``1/rate`` seconds with ``u = clip(u_eq - k dx)`` held), checked on
    independent random samples and cross-checked by simulating the executor's own path.

Then ``{V <= c}`` is invariant under the sampled loop and ``V`` decreases along every
trajectory in it: a state inside stays inside (so the hold's invariant never fires) and
converges to the point.  For a hyper-cylinder region (``rank A = n - 1``, Remark 4.1.2) the
certificate is taken in the quotient by ``Ker A``: the set is
``{min_s V(dx - w s) <= c}``, ``w`` spanning ``Ker A``, and the hold rests at ``x* + w s*``
with ``s*`` the minimiser, which is the law of Thm 4.1.1 with ``v = s*`` (``u_v = 0`` there).
"""

from __future__ import annotations

__all__ = ["CERTIFY_VERSION", "TINY_LEVEL", "CertifiedRegion", "cache_directory", "certified_region",
           "clear_memory_cache"]

import hashlib
import json
import math
import os
import time
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.control.base import wrapped_error
from dmdl.control.roa import Region, StationarySet
from dmdl.errors import ControlDesignError, ShapeError
from dmdl.plants.base import Plant

FloatArray = NDArray[np.float64]

#: bump whenever the certified result for the same inputs may change: it is part of the cache key
CERTIFY_VERSION = 2
#: relative level ``V(dx) < TINY_LEVEL * c`` below which the sampled test is not applied.  There
#: the one-step decrease ``V - V(F) ~ |dx|^2`` is of the order of the rounding of ``V`` itself
#: (``1e-16 c``), and it is covered by the linear proof: ``V(Phi dx) - V(dx) = -|dx|^2`` with a
#: nonlinear remainder ``O(|dx|^3)`` (Lyapunov's indirect method).  In ``n`` dimensions only a
#: fraction ``TINY_LEVEL^(n/2)`` of the uniform samples falls there, i.e. none in practice.
TINY_LEVEL = 1e-9
#: the largest RK4 difference, step against half the step, relative to the set's radius
_RK4_REL_TOL = 1e-7
#: substeps of RK4 are chosen so that h |lambda|_max <= this before the half-step check
_RK4_H_LAMBDA = 0.1
_MAX_SUBSTEPS = 512
#: the set a violation leaves certified: this fraction of the lowest violating level
_SHRINK = 0.9
_MAX_ROUNDS = 40
#: samples (interior and boundary each) of a screening round, before the full certification
_SCREEN = 2000
#: how far the cross-check's simulation runs, in samples, and what it requires at the end
_CROSS_MIN_S, _CROSS_MAX_S = 1.0, 8.0
_CROSS_END = 0.5
#: the shift invariance along Ker A must hold to this relative accuracy to use the quotient
_SHIFT_TOL = 1e-9
#: the half-width of the set in an angle coordinate stays below pi by this factor (see _level_bounds)
_ANGLE_FRACTION = 0.999


# ---------------------------------------------------------------------------------------------
# The certified set


class CertifiedRegion:
    """The certified part ``{V <= c}`` of a hold's region ``L`` (Thm 4.1.2), usable where ``L`` is.

    Not built directly: see :func:`certified_region`.  Offers what :class:`~dmdl.control.roa.Region`
    offers to guards, plots and the hold (:meth:`contains`, :meth:`margin`, :meth:`guard_margin`,
    :meth:`best_v`, :meth:`describe`, and the data attributes, taken from ``L``).

    Attributes
    ----------
    linear : Region
        The region ``L`` of the linearisation (Thm 4.1.2) the set lies in.
    P : (n, n) array
        The discrete Lyapunov matrix of ``Phi = Ad - Bd k``: ``Phi'P Phi - P = -Q``.
    M : (n, n) array
        The membership form: ``P`` itself, or for the quotient by ``Ker A`` its restriction
        ``Pq'P Pq`` with ``Pq = I - w (Pw)'/(w'Pw)`` (``dx'M dx = min_s V(dx - w s)``).
    c : float
        The certified level (0 for an empty region).
    quotient : bool
        True when the certificate is taken modulo ``Ker A = span(w)`` (a hyper-cylinder).
    n_samples : int
        ``N``: the uniform interior samples (and as many boundary samples) the decrease was
        checked on, for the final level.
    violations : int
        Violations among them: 0 (a violation lowers the level until there are none).
    confidence_bound : float
        ``3/N``: with zero violations among ``N`` independent uniform points, the fraction of the
        set where ``V`` fails to decrease is below ``3/N`` with 95 % confidence (the rule of three:
        ``(1 - p)^N <= 0.05`` iff ``p <= -ln(0.05)/N ~ 3/N``).
    certificate : dict
        What was certified, plain data for JSON (samples, level, bounds, cross-check, RK4 check).
    empty, kind, stationary, center, angles, u_max, u_eq, u_eff, K, alpha0, gain, limit, n
        As in ``L``.

    The margin
    ----------
    ``margin(x) = sqrt(c) - sqrt(dx'M dx)`` with ``dx`` the deviation from ``center`` (angles
    wrapped): >= 0 exactly on the set, continuous, in the units of the ``P``-norm;
    ``normalized=True`` divides by ``sqrt(c)``, so that it is 1 at the centre.
    """

    def __init__(self, *, linear: Region, P: FloatArray, M: FloatArray, c: float, quotient: bool,
                 n_samples: int, certificate: dict[str, Any]) -> None:
        self.linear = linear
        self.P = P
        self.M = M
        self.c = float(c)
        self.quotient = quotient
        self.n_samples = int(n_samples)
        self.violations = 0
        self.confidence_bound = 3.0 / self.n_samples if self.n_samples > 0 else 1.0
        self.certificate = certificate
        # the data of L, under the names the rest of dmdl reads
        self.kind: str = linear.kind
        self.stationary: StationarySet | None = linear.stationary
        self.center: FloatArray = linear.center
        self.angles: NDArray[np.bool_] = linear.angles
        self.u_max: FloatArray = linear.u_max
        self.u_eq: FloatArray = linear.u_eq
        self.u_eff: FloatArray = linear.u_eff
        self.K: FloatArray = linear.K
        self.alpha0: float = linear.alpha0
        self.gain: FloatArray = linear.gain
        self.limit: FloatArray | None = linear.limit
        self.n: int = linear.n
        self.empty = bool(linear.empty or not self.c > 0.0)
        self._r0 = math.sqrt(self.c) if not self.empty else 1.0
        self._w = linear.stationary.w if (quotient and linear.stationary is not None) else None
        self._Pw = None if self._w is None else P @ self._w
        self._wPw = 1.0 if self._w is None else float(self._w @ P @ self._w)
        self._fast = (np.ascontiguousarray(M), self._r0, tuple(int(i) for i in np.flatnonzero(self.angles)),
                      np.ascontiguousarray(self.center, dtype=float))

    # -- membership -----------------------------------------------------------------------

    def _batch(self, x: ArrayLike) -> tuple[FloatArray, bool]:
        return self.linear._batch(x)  # the same states, the same shape rules

    def deviation(self, x: ArrayLike) -> FloatArray:
        """``x - center`` with the angle coordinates wrapped to ``[-pi, pi)``; shape as ``x``."""
        return cast(FloatArray, self.linear.deviation(x))

    def level(self, x: ArrayLike) -> FloatArray | float:
        """``dx'M dx``: ``V(dx)``, or ``min_s V(dx - w s)`` in the quotient; shape ``(N,)`` or a float."""
        X, single = self._batch(x)
        dx = self.deviation(X)
        q = np.maximum(np.einsum("ij,jk,ik->i", dx, self.M, dx), 0.0)
        return float(q[0]) if single else q

    def margin(self, x: ArrayLike, *, normalized: bool = False) -> FloatArray | float:
        """``sqrt(c) - sqrt(dx'M dx)``: >= 0 exactly on the set, continuous (see the class doc).

        For an empty region ``-(1 + ||dx||_M)``: negative everywhere, without a unit.
        """
        X, single = self._batch(x)
        q = np.sqrt(np.asarray(self.level(X), dtype=float))
        m = -(1.0 + q) if self.empty else (self._r0 - q)
        if normalized and not self.empty:
            m = m / self._r0
        return float(m[0]) if single else m

    def guard_margin(self, x: NDArray) -> float:
        """:meth:`margin` with ``normalized=True`` at one state, unchecked: the guard's hot path."""
        M, r0, ang, c0 = self._fast
        if self.empty:
            return float(self.margin(x, normalized=True))
        dx = wrapped_error(np.asarray(x, dtype=float), c0, ang)
        return (r0 - math.sqrt(max(float(M.dot(dx).dot(dx)), 0.0))) / r0

    def contains(self, x: ArrayLike) -> bool | NDArray[np.bool_]:
        """True where ``x`` lies in the certified set, i.e. where :meth:`margin` is ``>= 0``."""
        m = self.margin(x)
        if isinstance(m, float):
            return bool(m >= 0.0)
        return m >= 0.0

    def best_v(self, x: ArrayLike) -> FloatArray | float:
        """The law's constant ``v`` the certificate covers at ``x``.

        0 for a point or segment region (``v = 0``: the set is a sublevel set of ``V`` around the
        point).  In the quotient by ``Ker A`` the ``s*`` minimising ``V(dx - w s)``,
        ``s* = w'P dx / w'P w``: the law ``u = u_eq - k dx + s*`` is ``u_eq - k (dx - w s*)``
        (``k w = 1`` on a line, Lemma 4.1.1), the certified law around the rest point ``x* + w s*``.
        """
        X, single = self._batch(x)
        if self._Pw is None or self.empty:
            v = np.zeros(X.shape[0])
        else:
            v = (self.deviation(X) @ self._Pw) / self._wPw
        return float(v[0]) if single else v

    def alpha(self, v: ArrayLike) -> FloatArray | float:
        """``alpha_v`` of ``L`` (4.27)."""
        return self.linear.alpha(v)

    # -- reporting ------------------------------------------------------------------------

    def describe(self) -> str:
        """One paragraph for logs and listings: the certified set, then ``L``."""
        cert = self.certificate
        if self.empty:
            why = cert.get("reason", "no level could be certified")
            return f"empty certified region ({why}); inside {self.linear.describe()}"
        what = "min_s V(dx - w s)" if self.quotient else "V(dx)"
        return (
            f"certified region {what} = dx'P dx <= {self.c:.4g} around {_fmt(self.center)} "
            f"(nonlinear plant, input sampled at {cert.get('rate_hz', float('nan')):g} Hz and saturated; "
            f"V decreases on {self.n_samples} uniform + {self.n_samples} boundary samples, 0 violations: "
            f"violating fraction < {self.confidence_bound:.2g} at 95 %; "
            f"{cert.get('cross_check', 0)} simulated starts converged); inside {self.linear.describe()}"
        )

    def __repr__(self) -> str:
        return f"CertifiedRegion({self.describe()})"


def _fmt(a: ArrayLike) -> str:
    return "(" + ", ".join(f"{float(t) + 0.0:.4g}" for t in np.ravel(a)) + ")"


# ---------------------------------------------------------------------------------------------
# The pieces of the certificate


def _zoh(A: FloatArray, B: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """``Ad = e^{A dt}``, ``Bd = int_0^dt e^{A s} ds B``: the exponential of the block matrix."""
    n, m = B.shape
    blk = np.zeros((n + m, n + m))
    blk[:n, :n], blk[:n, n:] = A, B
    import scipy.linalg  # here, not at the top: dmdl's start-up does without scipy

    E = scipy.linalg.expm(blk * dt)
    return E[:n, :n], E[:n, n:]


def _rk4(plant: Plant, X: FloatArray, U: FloatArray, dt: float, substeps: int) -> FloatArray:
    """One sample of ``xdot = f(x, u)`` with ``u`` held, fixed-step RK4, batched over the rows."""
    h = dt / substeps
    f = plant.f
    for _ in range(substeps):
        k1 = f(X, U)
        k2 = f(X + (0.5 * h) * k1, U)
        k3 = f(X + (0.5 * h) * k2, U)
        k4 = f(X + h * k3, U)
        X = X + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return X


def _quad(E: FloatArray, M: FloatArray) -> FloatArray:
    return cast(FloatArray, np.einsum("ij,jk,ik->i", E, M, E))


def _shift_invariant(plant: Plant, point: FloatArray, w: FloatArray, scale: FloatArray,
                     rng: np.random.Generator) -> bool:
    """``f(x + s w, u) == f(x, u)`` on random states, shifts and inputs (a cyclic coordinate)."""
    N = 64
    X = point + rng.uniform(-1.0, 1.0, size=(N, point.size)) * scale
    U = rng.uniform(-1.0, 1.0, size=(N, plant.n_inputs)) * plant.u_max
    f0 = plant.f(X, U)
    ref = 1.0 + float(np.max(np.abs(f0)))
    for s in (1e-3, 0.7, -2.5, 40.0):
        step = s / max(float(np.max(np.abs(w))), 1e-300)
        if float(np.max(np.abs(plant.f(X + step * w, U) - f0))) > _SHIFT_TOL * ref:
            return False
    return True


def _complement(w: FloatArray) -> FloatArray:
    """An orthonormal basis ``Z`` (n, n-1) of the complement of ``w``."""
    import scipy.linalg

    return cast(FloatArray, scipy.linalg.null_space(w[None, :]))


def _level_bounds(linear: Region, M: FloatArray, w: FloatArray | None) -> dict[str, float]:
    """The largest ``c`` with ``{dx'M dx <= c}`` inside ``L``, the limit box and ``|dx_angle| < pi``.

    Inside ``L`` (Thm 4.1.2) through ``E(K, 0) ⊂ L``: ``{dx'M dx <= c} ⊂ {dx'K dx <= alpha_0}`` iff
    ``c <= alpha_0 / lambda_max(M^-1/2 K M^-1/2)``; in the quotient both forms are restricted to
    the complement ``Z`` of ``w`` and ``K`` is replaced by the hyper-cylinder's form
    ``Pk'K Pk``, ``Pk = I - w (Kw)'/(w'Kw)`` (as in ``Region.guard_margin``), which makes the
    bound exact for ``L`` itself.  The half-width of the set along coordinate ``i`` is
    ``sqrt(c S_ii)``, ``S = Z (Z'MZ)^-1 Z'`` (``M^-1`` without the quotient); keeping it below pi
    on the angles means a trajectory inside never reaches a wrap, so the wrapped deviation the
    guard sees is the continuous one the certificate is about.
    """
    n = linear.n
    K = linear.K
    if w is not None:
        Kw = K @ w
        Pk = np.eye(n) - np.outer(w, Kw) / float(w @ Kw)
        Kc = Pk.T @ K @ Pk
        Z = _complement(w)
        Mz, Kz = Z.T @ M @ Z, Z.T @ Kc @ Z
        S = Z @ np.linalg.solve(Mz, Z.T)
        free = np.abs(w) > 1e-9 * float(np.max(np.abs(w)))  # unbounded along Ker A
    else:
        Mz, Kz = M, K
        S = np.linalg.inv(M)
        free = np.zeros(n, dtype=bool)
    import scipy.linalg

    lam = float(scipy.linalg.eigh(0.5 * (Kz + Kz.T), 0.5 * (Mz + Mz.T), eigvals_only=True)[-1])
    out = {"inside_L": linear.alpha0 / lam}
    diag = np.maximum(np.diag(S), 1e-300)
    ang = linear.angles & ~free
    if np.any(ang):
        out["angles"] = float(np.min((_ANGLE_FRACTION * math.pi) ** 2 / diag[ang]))
    if linear.limit is not None:
        lim = linear.limit.copy()
        lim[free] = np.inf
        if np.any(np.isfinite(lim)):
            out["limit"] = float(np.min(lim[np.isfinite(lim)] ** 2 / diag[np.isfinite(lim)]))
    return out


def _sample(rng: np.random.Generator, R: FloatArray, c: float, N: int, *, boundary: bool) -> FloatArray:
    """``N`` points uniform in (or on the boundary of) ``{e'Pe <= c}``; ``R = chol(P)^-T``."""
    n = R.shape[0]
    z = rng.normal(size=(N, n))
    z /= np.linalg.norm(z, axis=1)[:, None]
    if not boundary:
        z *= rng.uniform(size=(N, 1)) ** (1.0 / n)
    return cast(FloatArray, math.sqrt(c) * (z @ R.T))


class _OneStep:
    """The nonlinear, saturated, sampled one-step map ``e -> F(e)`` around the point."""

    def __init__(self, plant: Plant, point: FloatArray, k: FloatArray, u_eq: FloatArray, u_max: FloatArray,
                 dt: float, substeps: int) -> None:
        self.plant, self.point, self.k, self.u_eq, self.u_max = plant, point, k, u_eq, u_max
        self.dt, self.substeps = dt, substeps

    def __call__(self, E: FloatArray, substeps: int | None = None) -> FloatArray:
        U = np.clip(self.u_eq - E @ self.k.T, -self.u_max, self.u_max)
        with np.errstate(all="ignore"):
            return _rk4(self.plant, self.point + E, U, self.dt, substeps or self.substeps) - self.point


def _decrease(step: _OneStep, P: FloatArray, E: FloatArray, c: float) -> tuple[NDArray[np.bool_], float]:
    """Where ``V`` fails to decrease strictly over one sample, and the largest RK4 difference.

    The decrease is judged on the half step's result, with the difference between the step and
    the half step (for RK4 about 15 times the half step's own error) added to ``V(F)`` as its
    error bound: a point passes only if ``V(F) + |V(F_h) - V(F_h/2)| < V(e)``.
    """
    coarse = step(E)
    fine = step(E, 2 * step.substeps)
    V0 = _quad(E, P)
    V1 = _quad(fine, P)
    err = np.abs(_quad(coarse, P) - V1)
    with np.errstate(invalid="ignore"):
        bad = ~(V1 + err < V0)  # a NaN (a blown-up step) is a violation
    bad &= V0 >= TINY_LEVEL * c
    diff = np.max(np.abs(coarse - fine), axis=1)
    return bad, float(np.nanmax(np.where(np.isfinite(diff), diff, np.inf))) if diff.size else 0.0


def _cross_check(plant: Plant, region: CertifiedRegion, k: FloatArray, point: FloatArray, u_eq: FloatArray,
                 rate_hz: float, starts: FloatArray, steps: int) -> list[int]:
    """Simulate the executor's path (SimBackend, HoldController) from ``starts``; the failures.

    A start fails when the plant faults, the state leaves the set, ``V`` of the deviation from
    the rest point does not decrease at a sample (above the tiny level), or at the end it is not
    below ``_CROSS_END c``.
    """
    from dmdl.control.hold import HoldController
    from dmdl.errors import PlantFault
    from dmdl.plants.sim import SimBackend

    P, c = region.P, region.c
    failed: list[int] = []
    backend = SimBackend(plant, rate_hz, u_max=region.u_max)
    ctrl = HoldController(k, point, u_eq=u_eq, angles=region.angles, region=region)
    for idx, x0 in enumerate(starts):
        t, x = backend.start(x0)
        ctrl.reset(t, x)
        rest = point + (region._w * float(ctrl.v[0]) if region._w is not None else 0.0)
        center = ctrl._center if ctrl._center is not None else point
        rest = rest + (center - point)  # the rest point on the entry state's turn
        e = x - rest
        V = float(e @ P @ e)
        ok = True
        try:
            for _ in range(steps):
                t, x = backend.step(ctrl(t, x))
                e = x - rest
                V1 = float(e @ P @ e)
                if not (V1 < V or V < TINY_LEVEL * c) or region.guard_margin(x) < 0.0:
                    ok = False
                    break
                V = V1
        except PlantFault:
            ok = False
        if not ok or not V <= _CROSS_END * c:
            failed.append(idx)
    return failed


# ---------------------------------------------------------------------------------------------
# The cache


_memory: dict[str, CertifiedRegion] = {}


def clear_memory_cache() -> None:
    """Forget the certified regions of this process (the disk cache is kept)."""
    _memory.clear()


def cache_directory() -> str | None:
    """The private directory of the disk cache, ``$XDG_CACHE_HOME/dmdl`` (``~/.cache/dmdl``), or None.

    Created mode 0700; None (no disk cache) with ``DMDL_NO_CACHE=1``, where there are no user
    ids, for a relative ``XDG_CACHE_HOME``, or unless it and its parent are real directories
    (not symlinks) owned by this user and writable by no one else (the checks of the parser's
    cache, :func:`dmdl.parser.loader.parser_cache_file`).
    """
    from dmdl.parser.loader import private_cache_directory

    if os.environ.get("DMDL_NO_CACHE", "0").strip() not in ("", "0"):
        return None
    return private_cache_directory()


def _cache_key(plant: Plant, linear: Region, k: FloatArray, point: FloatArray, u_eq: FloatArray,
               rate_hz: float, n_samples: int, seed: int, Q: FloatArray | None) -> str:
    data = {
        "version": CERTIFY_VERSION, "plant": plant.name or type(plant).__name__, "class": type(plant).__qualname__,
        "params": {str(a): float(b) for a, b in sorted(plant.params.items())},
        "point": point.tolist(), "k": k.tolist(), "u_eq": u_eq.tolist(), "u_max": linear.u_max.tolist(),
        "rate_hz": float(rate_hz), "n_samples": int(n_samples), "seed": int(seed),
        "K": linear.K.tolist(), "alpha0": float(linear.alpha0), "kind": linear.kind,
        "angles": linear.angles.tolist(), "center": linear.center.tolist(),
        "limit": None if linear.limit is None else linear.limit.tolist(),
        "w": None if linear.stationary is None else linear.stationary.w.tolist(),
        "Q": None if Q is None else Q.tolist(),
    }
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def _load(folder: str, key: str, n: int) -> dict[str, Any] | None:
    """The stored result for ``key``, or None if absent, unsafe or corrupt (then it is recomputed)."""
    from dmdl.cache import read_private_json

    data = read_private_json(os.path.join(folder, f"certify-{key[:40]}.json"))
    try:
        if not isinstance(data, dict) or data.get("key") != key or data.get("version") != CERTIFY_VERSION:
            return None
        P, M = np.array(data["P"], dtype=float), np.array(data["M"], dtype=float)
        c = float(data["c"])
        if P.shape != (n, n) or M.shape != (n, n) or not (np.all(np.isfinite(P)) and np.all(np.isfinite(M))):
            return None
        if not (math.isfinite(c) and c >= 0.0) or not isinstance(data["certificate"], dict):
            return None
        data["P"], data["M"], data["c"] = P, M, c
        data["quotient"] = bool(data["quotient"])
        return data
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _store(folder: str, key: str, region: CertifiedRegion) -> None:
    """Keep the region (written atomically and privately by :func:`dmdl.cache._write_private`;
    failures are ignored: it is then certified again)."""
    from dmdl.cache import _write_private

    path = os.path.join(folder, f"certify-{key[:40]}.json")
    data = {"version": CERTIFY_VERSION, "key": key, "P": region.P.tolist(), "M": region.M.tolist(),
            "c": region.c, "quotient": region.quotient, "n_samples": region.n_samples,
            "certificate": region.certificate}
    _write_private(path, data, ".certify-")


# ---------------------------------------------------------------------------------------------
# The certification


def _as_gain(k: ArrayLike, n: int, m: int) -> FloatArray:
    g = np.atleast_2d(np.asarray(k, dtype=float))
    if g.shape != (m, n):
        raise ShapeError(f"k: expected shape ({m}, {n}) for u = -k dx, got {g.shape}")
    return g


def certified_region(
    plant: Plant,
    linear: Region,
    k: ArrayLike,
    point: ArrayLike,
    u_eq: ArrayLike | float,
    rate_hz: float,
    *,
    n_samples: int = 10_000,
    seed: int = 0,
    cache: bool = True,
    Q: ArrayLike | None = None,
    cross_check: int = 100,
) -> CertifiedRegion:
    """The certified nonlinear region of attraction of a hold inside its ``L`` (Thm 4.1.2).

    ``V(dx) = dx'P dx`` with ``P`` solving ``Phi'P Phi - P = -Q`` (default ``Q = I``) for the
    zero-order-hold sampled linear loop ``Phi = Ad - Bd k`` at ``rate_hz``.  The result is the
    largest level ``c`` found such that

    (a) ``{V <= c} ⊂ L``: analytically, through ``E(K, 0) ⊂ L`` (Section 4.1), plus the limit
        box of ``L`` and a half-width below pi in the angles (:func:`_level_bounds`);
    (b) ``V(F(dx)) < V(dx)`` for the nonlinear, saturated, sampled one-step map ``F`` (one
        sample, ``u = clip(u_eq - k dx, -u_max, u_max)`` held) on ``N = n_samples`` independent
        points uniform in ``{V <= c}`` and ``N`` on its boundary ``{V = c}``.  Zero violations
        among ``N`` uniform points bound the violating fraction of the set below ``3/N`` at
        95 % confidence (the rule of three).  Points with ``V < TINY_LEVEL c`` are left to the
        linear proof (see :data:`TINY_LEVEL`).  A violation at level ``V_bad`` lowers ``c`` to
        ``0.9`` times the lowest such level, and the test is repeated on fresh samples.
    (c) a cross-check: from ``cross_check`` boundary points the executor's path
        (:class:`~dmdl.plants.sim.SimBackend` with its error-controlled integrator and a
        :class:`~dmdl.control.hold.HoldController` at the point) must converge with ``V``
        decreasing at every sample and the state never leaving the set; a failure lowers ``c``
        by the same factor and repeats (b) and (c).

    ``F`` is integrated with fixed-step RK4, batched over the samples through ``plant.f``, with
    substeps such that ``h |lambda|_max <= 0.1`` for the linearisation, doubled until the result
    differs from the half step's by less than ``1e-7`` of the set's radius; the half step's
    difference is added to ``V(F)`` as its error (:func:`_decrease`).  It is reported as
    ``certificate["rk4_max_difference"]``.

    For a hyper-cylinder ``L`` (``kind == "line"``, rank ``A = n - 1``, Remark 4.1.2) the plant is
    invariant under shifts along ``Ker A = span(w)`` (checked numerically; otherwise the full
    ``V`` is used) and the certified set is ``{min_s V(dx - w s) <= c}``: the hold then rests at
    ``x* + w s*``, which its law reaches as it reaches ``x*`` from ``dx - w s*``.

    Parameters
    ----------
    plant : the plant, whose ``f`` accepts batches
    linear : the hold's region ``L`` (:func:`~dmdl.control.roa.region_of_attraction`)
    k : (m, n) or (n,) the hold's gain, ``u = u_eq - k dx``
    point : (n,) the held point ``x*``
    u_eq : the feed-forward input at the point
    rate_hz : the executor's sample rate
    n_samples : ``N``
    seed : seeds the samples (a different seed gives independent samples)
    cache : keep the result in memory and in the private disk cache (:func:`cache_directory`)
    Q : the weight of the discrete Lyapunov equation (default the identity)
    cross_check : how many boundary starts to simulate (0: none)

    Raises
    ------
    ControlDesignError
        ``code="unstable-sampled"`` when the sampled linear loop is not stable (spectral radius
        of ``Phi`` >= 1): the rate is too low for the gain, and no level can be certified.
    """
    n, m = plant.n_states, plant.n_inputs
    K_gain = _as_gain(k, n, m)
    x_star = np.asarray(point, dtype=float).reshape(n)
    ueq = np.broadcast_to(np.asarray(u_eq, dtype=float), (m,)).copy()
    rate = float(rate_hz)
    if not (math.isfinite(rate) and rate > 0.0):
        raise ShapeError(f"rate_hz: expected a rate > 0, got {rate_hz!r}")
    if int(n_samples) < 1:
        raise ShapeError(f"n_samples: expected at least 1, got {n_samples!r}")
    Qm = None if Q is None else np.asarray(Q, dtype=float)
    if Qm is not None and Qm.shape != (n, n):
        raise ShapeError(f"Q: expected shape ({n}, {n}), got {Qm.shape}")
    key = _cache_key(plant, linear, K_gain, x_star, ueq, rate, int(n_samples), int(seed), Qm)
    folder = cache_directory() if cache else None
    if cache:
        hit = _memory.get(key)
        if hit is not None:
            if hit.linear is linear:
                return hit
            # the same design rebuilt (the key holds all of L's data): the same set around this L
            return CertifiedRegion(linear=linear, P=hit.P, M=hit.M, c=hit.c, quotient=hit.quotient,
                                   n_samples=hit.n_samples, certificate=hit.certificate)
        if folder is not None:
            stored = _load(folder, key, n)
            if stored is not None:
                region = CertifiedRegion(linear=linear, P=stored["P"], M=stored["M"], c=stored["c"],
                                         quotient=stored["quotient"], n_samples=int(n_samples),
                                         certificate=stored["certificate"])
                _memory[key] = region
                return region
    region = _certify(plant, linear, K_gain, x_star, ueq, rate, int(n_samples), int(seed), Qm, int(cross_check))
    if cache:
        _memory[key] = region
        if folder is not None:
            _store(folder, key, region)
    return region


def _certify(plant: Plant, linear: Region, k: FloatArray, point: FloatArray, u_eq: FloatArray, rate: float,
             N: int, seed: int, Q: FloatArray | None, cross: int) -> CertifiedRegion:
    t_start = time.perf_counter()
    n = plant.n_states
    dt = 1.0 / rate
    A, B = plant.linearize(point, u_eq)
    Ad, Bd = _zoh(A, B, dt)
    Phi = Ad - Bd @ k
    rho = float(np.max(np.abs(np.linalg.eigvals(Phi))))
    if not rho < 1.0:
        raise ControlDesignError(
            f"the hold's loop sampled at {rate:g} Hz is not stable: the spectral radius of Ad - Bd k is "
            f"{rho:.6g} >= 1 (raise the rate or lower the gain)", code="unstable-sampled")
    # V: the region's own K (the LQR S, or the Lyapunov matrix L is built on) when it also
    # decreases along the sampled linear loop, Phi'K Phi < K: then the largest level inside L is
    # all of E(K, 0), and the set is as round as L's ellipsoids; else the discrete Lyapunov
    # matrix of Phi'P Phi - P = -Q, whose sets can be thin when P is ill-conditioned
    Kl = 0.5 * (linear.K + linear.K.T)
    drop = Phi.T @ Kl @ Phi - Kl
    if Q is None and float(np.max(np.linalg.eigvalsh(0.5 * (drop + drop.T)))) < 0.0:
        P, lyap_from = Kl.copy(), "K"
    else:
        import scipy.linalg

        P = scipy.linalg.solve_discrete_lyapunov(Phi.T, np.eye(n) if Q is None else Q)
        P, lyap_from = 0.5 * (P + P.T), ("identity" if Q is None else Q.tolist())
    certificate: dict[str, Any] = {"rate_hz": rate, "n_samples": N, "seed": seed,
                                   "spectral_radius": rho, "lyapunov_Q": lyap_from}

    def empty(reason: str) -> CertifiedRegion:
        certificate["reason"] = reason
        return CertifiedRegion(linear=linear, P=P, M=P, c=0.0, quotient=False, n_samples=N, certificate=certificate)

    if linear.empty:
        return empty("the region L is empty")
    rng = np.random.default_rng(seed)
    w: FloatArray | None = None
    if linear.kind == "line" and linear.stationary is not None:
        w0 = linear.stationary.w
        scale = np.sqrt(linear.alpha0 * np.maximum(np.diag(np.linalg.inv(linear.K)), 0.0))
        scale = np.minimum(np.where(linear.angles, math.pi, scale), 10.0)
        if _shift_invariant(plant, point, w0, scale, rng):
            w = w0
    certificate["quotient"] = w is not None
    if w is not None:
        Pw = P @ w
        Pq = np.eye(n) - np.outer(w, Pw) / float(w @ Pw)
        M = Pq.T @ P @ Pq
        M = 0.5 * (M + M.T)
    else:
        M = P
    bounds = _level_bounds(linear, M, w)
    certificate["level_bounds"] = bounds
    c = min(bounds.values())
    if not (math.isfinite(c) and c > 0.0):
        return empty("no sublevel set fits inside L")
    # RK4 substeps: resolve the fastest linear mode, then check against the half step
    lam = float(np.max(np.abs(np.concatenate([np.linalg.eigvals(A), np.linalg.eigvals(A - B @ k)]))))
    substeps = max(2, math.ceil(dt * lam / _RK4_H_LAMBDA))
    step = _OneStep(plant, point, k, u_eq, linear.u_max, dt, substeps)
    R = np.linalg.inv(np.linalg.cholesky(P)).T  # e = sqrt(c) R z: e'Pe = c |z|^2
    rounds = 0
    max_diff = 0.0
    cross_failed = 0
    screened = False
    while True:
        rounds += 1
        if rounds > _MAX_ROUNDS or not c > 0.0:
            return empty(f"no level certified in {_MAX_ROUNDS} rounds")
        # while levels are being lowered a smaller screen finds the violations; the level is
        # only certified by a full set of N + N fresh samples
        size = N if screened else min(N, _SCREEN)
        E = np.vstack([_sample(rng, R, c, size, boundary=False), _sample(rng, R, c, size, boundary=True)])
        bad, diff = _decrease(step, P, E, c)
        radius = math.sqrt(c / float(np.min(np.linalg.eigvalsh(P))))  # the largest |e| in the set
        while diff > _RK4_REL_TOL * radius and step.substeps < _MAX_SUBSTEPS:
            step.substeps *= 2
            bad, diff = _decrease(step, P, E, c)
        if np.any(bad):
            c = _SHRINK * float(np.min(_quad(E[bad], P)))
            screened = False
            continue
        if not screened and size < N:
            screened = True
            continue
        screened = False
        max_diff = diff
        region = CertifiedRegion(linear=linear, P=P, M=M, c=c, quotient=w is not None, n_samples=N,
                                 certificate=certificate)
        if cross > 0:
            steps = _cross_steps(Phi, P, rate)
            starts = point + _sample(rng, R, c, cross, boundary=True)
            if w is not None:
                # anywhere along Ker A: the quotient's claim
                starts = starts + np.outer(rng.uniform(-3.0, 3.0, size=cross), w)
            failed = _cross_check(plant, region, k, point, u_eq, rate, starts, steps)
            if failed:
                cross_failed += len(failed)
                c *= _SHRINK
                continue
            certificate["cross_check_steps"] = steps
        break
    certificate.update({
        "level": c, "samples_interior": N, "samples_boundary": N, "violations": 0,
        "confidence_bound": 3.0 / N, "confidence": 0.95, "tiny_level": TINY_LEVEL * c,
        "rounds": rounds, "cross_check": cross, "cross_check_failures_before": cross_failed,
        "rk4_substeps": step.substeps, "rk4_max_difference": max_diff,
        "rk4_relative_difference": max_diff / math.sqrt(c / float(np.min(np.linalg.eigvalsh(P)))),
        "seconds": time.perf_counter() - t_start,
    })
    return region


def _cross_steps(Phi: FloatArray, P: FloatArray, rate: float) -> int:
    """Samples over which the linear loop brings every start of the set to ``V <= 0.3 c``,
    clipped to 1..8 s: long enough for the cross-check's end test (``V <= 0.5 c``)."""
    lo, hi = int(_CROSS_MIN_S * rate), int(_CROSS_MAX_S * rate)
    import scipy.linalg

    Pk = np.linalg.matrix_power(Phi, lo)
    steps = lo
    while steps < hi:
        worst = float(scipy.linalg.eigh(Pk.T @ P @ Pk, P, eigvals_only=True)[-1])
        if worst <= 0.3:
            break
        Pk = Phi @ Pk
        steps += 1
    return steps
