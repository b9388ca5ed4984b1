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
"""

from __future__ import annotations

__all__ = ["HoldController"]

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.control import base
from dmdl.control.base import Controller, wrapped_error
from dmdl.control.certify import CertifiedRegion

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
        self._bias0 = float(self._bias[0])
        self._center: NDArray | None = None  # the point on the entry state's turn (set at reset)
        self._caught = True  # in the certified region when the law was chosen (see _reset)
        # one input and the compiled kernel: the law is one call (see __call__)
        self._fast = None
        if base.kernels is not None and k.shape[0] == 1:
            self._fast = (np.ascontiguousarray(self.point), self.angles.astype(np.uint8),
                          np.ascontiguousarray(k[0]))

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
        self._bias0 = float(self._bias[0])
        # the point's copy on the entry state's turn; no wrapping until the next reset
        center = self.point.copy()
        xs = np.asarray(x, dtype=float)
        for i in self._angle_index:
            if np.isfinite(xs[i]):
                center[i] += 2.0 * np.pi * np.round((xs[i] - self.point[i]) / (2.0 * np.pi))
        self._center = center
        if self._fast is not None:
            self._fast = (np.ascontiguousarray(center), np.zeros(center.shape, np.uint8), self._fast[2])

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
        fast = self._fast
        if fast is not None and type(x) is np.ndarray and x.dtype == np.float64 and x.flags.c_contiguous:
            # the executor's hot path: one compiled call, the law does not depend on t
            return np.array((base.kernels.affine(x, fast[0], fast[1], fast[2], self._bias0),))
        return super().__call__(t, x)

    def _u(self, t: float, x: NDArray) -> NDArray:
        center = self._center
        dx = self._dx(x) if center is None else x - center  # before any reset: wrapped
        return self._bias - self.k.dot(dx)
