"""The hold: stabilise a stationary point under bounded input (Section 4.1, Chapter 6).

A hold is the affine law ``u = u_eq - k (x - x*) + v`` (4.7) around the point ``x*``.  When its
mode starts, the constant ``v`` is chosen as the one whose ellipsoid ``E(K, v)`` of the region
of attraction is deepest at the entry state (:meth:`Region.best_v`), so the law drives the state
to the stationary point ``x_v`` of Thm 4.1.1 without saturating (Thm 4.1.2).  For a
hyper-cylinder region (rank ``A = n - 1``, e.g. the arm angle of the pendulums) this means the
arm comes to rest where the swing-up left it rather than being pulled back to 0, as the thesis
intends ("content ... as long as it drives the system to any stationary point").

Angles are compared modulo 2 pi once, when the mode starts: the point's angle coordinates are
moved to the turn nearest the entry state, and from then on the error is the plain difference
from that copy of the point.  Wrapping at every sample would make the law jump by ``k_i 2 pi``
whenever an error passed +-pi, which on a rig sent the arm, whose rest position is free, on to
the next turn and the next, until it left the board's range.

Every hold controller a script names (``lqr``, ``dlqr``, ``thesis_riccati``, ``fla``,
``min_gain``, ``affine`` as a hold, and a package's own) is designed through
:func:`hold_design`: its gain checked on the sampled loop, its region ``L`` and the certified
region inside it, and a factory of :class:`HoldController`.
"""

from __future__ import annotations

__all__ = ["HoldController", "hold_design", "lyapunov_for"]

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.control.base import BatchController, Controller, wrapped_error
from dmdl.control.certify import CertifiedRegion
from dmdl.control.library import Design, DesignRequest
from dmdl.errors import ControlDesignError, plural

if TYPE_CHECKING:
    from dmdl.control.roa import Region


#: how far outside the certified set (normalised margin) a hold's entry state still counts as
#: caught: rounding, on a boundary a located guard lands on exactly
_CATCH_SLACK = 1e-9


class HoldController(Controller):
    """``u = u_eq - k (x - x*) + v``, ``x*`` on the entry state's turn; ``v`` picked at reset from ``region``.

    Parameters
    ----------
    k : (m, n) gain of ``u = -k dx``
    point : (n,) the held point ``x*`` in plant coordinates
    u_eq : (m,) the feed-forward input that makes ``x*`` stationary (0 at an equilibrium)
    angles : (n,) mask of the coordinates compared modulo 2 pi
    region : the region of attraction (a :class:`~dmdl.control.roa.Region`, or the certified
        :class:`~dmdl.control.certify.CertifiedRegion` inside it), or None for ``v = 0``
    """

    def __init__(self, k: ArrayLike, point: ArrayLike, *, u_eq: ArrayLike | float = 0.0,
                 angles: ArrayLike | None = None, region: Region | CertifiedRegion | None = None) -> None:
        k = np.atleast_2d(np.asarray(k, dtype=float))
        super().__init__(k.shape[0])
        self.k = k
        self.point = np.asarray(point, dtype=float)
        self.u_eq = np.broadcast_to(np.asarray(u_eq, dtype=float), (k.shape[0],)).copy()
        self.angles = np.zeros(self.point.shape, bool) if angles is None else np.asarray(angles, bool)
        self._angle_index = tuple(int(i) for i in np.flatnonzero(self.angles))
        self.region = region
        self.v = np.zeros(k.shape[0])
        self._bias = self.u_eq + self.v
        self._center: NDArray | None = None  # the point on the entry state's turn (set at reset)
        self._caught = True  # in the certified region when the law was chosen (see _reset)

    def _dx(self, x: NDArray) -> NDArray:
        return wrapped_error(x, self.point, self._angle_index)

    def _reset(self, x: NDArray) -> None:
        # caught: the state is in the certified region, where the law chosen now is the one the
        # certificate covers (an ellipsoid around the rest point picked here is invariant)
        r = self.region
        # (judged by guard_margin, the function of the `in roa` guard, with a slack of 1e-9 of
        # the set's radius: a guard located in continuous time starts the hold on the boundary
        # itself, where the sign of the margin is rounding; the certificate's strict decrease on
        # the boundary covers that far by continuity)
        self._caught = not isinstance(r, CertifiedRegion) or r.empty or \
            r.guard_margin(np.ascontiguousarray(x, dtype=float)) >= -_CATCH_SLACK
        self._choose_v(x)
        self._bias = self.u_eq + self.v  # the law's constant part, fixed for the mode
        # the point's copy on the entry state's turn; no wrapping until the next reset
        center = self.point.copy()
        xs = np.asarray(x, dtype=float)
        for i in self._angle_index:
            if np.isfinite(xs[i]):
                center[i] += 2.0 * np.pi * np.round((xs[i] - self.point[i]) / (2.0 * np.pi))
        self._center = center

    def _choose_v(self, x: NDArray) -> None:
        self.v = np.zeros(self.n_inputs)
        r = self.region
        if isinstance(r, CertifiedRegion):
            if not r.empty and self._caught:
                # the certified law (dmdl.control.certify): v = 0 around the point, or the rest
                # point along Ker A that the quotient certificate covers
                if self.n_inputs == 1:
                    self.v[0] = float(r.best_v(x))
                return
            r = r.linear  # outside the certified set: the linear region's choice, as before
        if r is None or self.n_inputs != 1 or not bool(r.contains(x)):
            return
        st = r.stationary
        if st is not None and st.kind == "line":
            # every x_v on Ker A is an equilibrium (u_v = 0): rest wherever the entry state leads
            self.v[0] = float(r.best_v(x))
        elif r.guard_margin(np.array(x, dtype=float)) >= 0 and self._in_origin_ellipsoid(x):
            # inside E(K, 0): the plain law reaches the point itself, with no standing input
            pass
        else:
            # elsewhere in L the affine law of Thm 4.1.2 keeps the input unsaturated, at the
            # price of the standing input u_v at x_v
            self.v[0] = float(r.best_v(x))

    def _in_origin_ellipsoid(self, x: NDArray) -> bool:
        r = self.region
        assert r is not None  # called by _choose_v, with a region
        if isinstance(r, CertifiedRegion):
            r = r.linear
        dx = self._dx(np.array(x, dtype=float))
        return float(dx @ r.K @ dx) <= float(r.alpha0)

    def __call__(self, t: float, x: ArrayLike) -> NDArray[np.float64]:
        if not self._caught:
            # entered outside the certified region (on the linear region's law): at the first
            # sample inside it, start again there, so that from then on the certified law runs
            xs = np.asarray(x, dtype=float)
            r = self.region
            assert isinstance(r, CertifiedRegion)
            if r.guard_margin(np.ascontiguousarray(xs)) >= 0.0:
                self._reset(xs)
        return super().__call__(t, x)

    def _u(self, t: float, x: NDArray) -> NDArray:
        center = self._center
        dx = self._dx(x) if center is None else x - center  # before any reset: wrapped
        return self._bias - self.k.dot(dx)

    def batch(self, size: int) -> BatchController | None:
        return _BatchHold(self, size) if type(self) is HoldController else None


class _BatchHold(BatchController):
    """:class:`HoldController` on a batch.

    What is chosen when a copy starts (``v``, the point's copy on the entry state's turn,
    whether it was caught) is chosen by the scalar law itself, one copy at a time: starts are
    rare events.  The per-sample law ``u = bias - k (x - center)`` and the look for entry into
    the certified region of a copy not yet caught are one array expression.
    """

    def __init__(self, law: HoldController, size: int) -> None:
        super().__init__(size, law.n_inputs)
        from dmdl.automaton.vguards import region_margin

        self.law = law
        self.kT = law.k.T.copy()
        self.bias = np.zeros((size, law.n_inputs))
        self.center = np.zeros((size, law.point.size))
        self.caught = np.ones(size, bool)
        r = law.region
        self._margin = region_margin(r) if isinstance(r, CertifiedRegion) else None

    def _reset(self, rows: NDArray, X: NDArray) -> None:
        law = self.law
        r0 = law.region
        if self._margin is not None and isinstance(r0, CertifiedRegion) and not r0.empty and law.n_inputs == 1:
            # the scalar law's choice (HoldController._reset) as array expressions for the copies
            # that start caught, the common case: v = best_v(x) and the point's copy on x's turn
            X = np.asarray(X, dtype=float)
            with np.errstate(invalid="ignore"):
                caught = self._margin(X) >= -_CATCH_SLACK
            idx = np.flatnonzero(caught)
            if idx.size:
                Xc = X[idx]
                v = np.asarray(r0.best_v(Xc), dtype=float).reshape(-1)
                center = np.broadcast_to(law.point, Xc.shape).copy()
                for i in law._angle_index:
                    d = np.round((Xc[:, i] - law.point[i]) / (2.0 * np.pi))
                    center[:, i] += np.where(np.isfinite(Xc[:, i]), 2.0 * np.pi * d, 0.0)
                rc = rows[idx]
                self.bias[rc] = law.u_eq + v[:, None]
                self.center[rc] = center
                self.caught[rc] = True
            rest = np.flatnonzero(~caught)
            rows, X = rows[rest], X[rest]
        for k, r in enumerate(rows.tolist()):
            law._reset(np.array(X[k], dtype=float))
            assert law._center is not None
            self.bias[r], self.center[r], self.caught[r] = law._bias, law._center, law._caught

    def __call__(self, rows: NDArray, t: float, X: NDArray) -> NDArray:
        if self._margin is not None:
            waiting = ~self.caught[rows]
            if waiting.any():
                sub = np.flatnonzero(waiting)
                entered = sub[self._margin(X[sub]) >= 0.0]
                if entered.size:  # the first sample inside: start again there (as __call__)
                    self._reset(rows[entered], X[entered])
        full = len(rows) == self.size  # every copy (rows are sorted and distinct): no gathering
        bias, center = (self.bias, self.center) if full else (self.bias[rows], self.center[rows])
        return bias - (X - center) @ self.kT


# -- the design of a hold (every hold controller goes through hold_design) ----------------------


def lyapunov_for(A: NDArray, B: NDArray, k: NDArray) -> NDArray:
    """A Lyapunov matrix of ``A - Bk``: ``(A - Bk)'P + P(A - Bk) = -I``, for the region ``L`` of
    Thm 4.1.2 of a gain that is not a Riccati design; a :class:`~dmdl.errors.ControlDesignError`
    ``not-stabilising`` when ``A - Bk`` is not Hurwitz."""
    from scipy.linalg import solve_continuous_lyapunov

    Acl = A - B @ k
    poles = np.linalg.eigvals(Acl)
    if np.max(poles.real) >= 0:
        worst = max(poles, key=lambda z: z.real)
        raise ControlDesignError(
            f"the gain does not stabilise the point: the linearisation's closed loop has a pole at "
            f"{worst.real:.4g}{worst.imag:+.4g}j", code="not-stabilising")
    P = solve_continuous_lyapunov(Acl.T, -np.eye(A.shape[0]))
    return 0.5 * (P + P.T)


def _verify_sampled(req: DesignRequest, A: NDArray, B: NDArray, k: NDArray, sampled_design: bool) -> dict[str, Any]:
    """The hold's law as the executor runs it, at ``req.rate_hz`` with ``req.delay_samples``
    (:mod:`dmdl.control.sampled`); a :class:`ControlDesignError` ``unstable-sampled`` if it fails."""
    from dmdl.control.sampled import MAX_RATE_HZ, SIGMA_MIN, min_rate, sampled_loop

    rate, delay = float(req.rate_hz), int(req.delay_samples)
    loop = sampled_loop(A, B, k, 1.0 / rate, delay)
    info = {"rho": loop.rho, "rate_hz": rate, "delay": delay}
    if loop.passes:
        return info
    late = f" with the command applied {plural(delay, 'sample')} late" if delay else ""
    fix = min_rate(A, B, k, delay, lo=rate) if rate < MAX_RATE_HZ else None
    hints = [f"it works from {fix:g} Hz" if fix is not None else
             f"no rate up to {MAX_RATE_HZ:g} Hz makes it work (the continuous design decays too slowly)"]
    if not sampled_design:
        hints.append("or design the hold for the sampled loop with dlqr(Q = ..., R = ...)")
    raise ControlDesignError(
        f"the law run sample-and-hold at {rate:g} Hz{late} diverges from the point: the sampled loop's "
        f"spectral radius is {loop.rho:.4g} (at most {loop.rho_max:.6g} passes, a decay of {SIGMA_MIN:g}/s); "
        + ", ".join(hints), code="unstable-sampled")


def hold_design(req: DesignRequest, k: NDArray, lyap: NDArray | None, *, thesis: bool = False,
                A: NDArray | None = None, B: NDArray | None = None, sampled_design: bool = False) -> Design:
    """The hold ``u = u_eq - k (x - x*) + v`` of ``req.target`` with its region, once its law is
    verified on the sampled loop the executor runs.

    Every hold controller ends here, built-in or not.  The law is checked at the script's rate
    and delay (``unstable-sampled``, docs/control.md "Sampled holds"); ``lyap`` is the matrix
    ``K`` of the region ``L = union of E(K, v)`` (Thm 4.1.2), the Riccati solution or
    :func:`lyapunov_for` of the gain (None: no region), and ``thesis`` says that ``k = b'K`` is
    the thesis's gain (4.4) of that ``K``, so that ``alpha_v`` is (4.27); the region guards and
    invariants use is the one certified on the nonlinear, saturated, sampled loop inside ``L``
    (:func:`~dmdl.control.certify.certified_region`), with ``L`` kept in ``info["region_linear"]``.

    Parameters
    ----------
    req : the design request (plant, target, bound, rate, delay, feed-forward)
    k : (m, n) gain of ``u = -k dx``
    lyap : (n, n) the region's ``K``, or None
    A, B : the linearisation at the target, when the caller already has it
    sampled_design : the gain was designed for the sampled loop (``dlqr``): the hint then does
        not suggest ``dlqr``
    """
    from dmdl.control.certify import certified_region
    from dmdl.control.roa import region_of_attraction

    plant = req.plant
    if A is None or B is None:
        A, B, _ = req.linearization()
    sampled = _verify_sampled(req, A, B, k, sampled_design)
    u_eq = np.zeros(plant.n_inputs) if req.u_eq is None else req.u_eq
    linear: Region | None = None
    if lyap is not None:
        linear = region_of_attraction(
            A, B, lyap, req.u_max, center=req.target, angles=plant.angle_mask, u_eq=u_eq,
            gain=None if thesis else k,
        )
    region: Region | CertifiedRegion | None = linear
    if linear is not None and not linear.empty:
        # the region guards and invariants use: certified on the nonlinear, saturated, sampled
        # loop (dmdl/control/certify.py); L of Thm 4.1.2 stays in info["region_linear"]
        region = certified_region(plant, linear, k, req.target, u_eq, req.rate_hz)
    poles = np.linalg.eigvals(A - B @ k)
    point = req.target.copy()
    angles = plant.angle_mask
    return Design(
        make=lambda: HoldController(k, point, u_eq=u_eq, angles=angles, region=region),
        region=region,
        info={"gain": k, "poles": poles, "A": A, "B": B, "sampled": sampled, "region_linear": linear},
    )
