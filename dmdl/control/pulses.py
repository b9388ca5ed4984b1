"""Pulse atoms on the damped pendulum (Section 2.3): dumbbell and bean pulse trains.

The plant is (2.5), ``xddot + xdot + sin x = u`` (plant ``pendulum``), with ``x = 0`` hanging.
A pulse train is an open-loop input ``u(t)`` that turns the pendulum by ``2 pi`` per period,
from rest at ``2 k pi`` to rest at ``2 (k + 1) pi`` (Thm 2.3.1, Thm 2.3.2).  The trains here are
the limits ``eps -> 0`` that Lemmas 2.3.1 and 2.3.2 describe ("u approaches one period of
positive pulse ...") with the ``eps``-strips of Definitions 2.3.1 and 2.3.2 kept as an option:

* **dumbbell** (Def. 2.3.1): ``alpha1 (1 - cos w t)`` over ``2 pi / w``; a rest of
  ``alpha3 / beta1`` (the thin strip below the u-axis, where ``u`` drifts from 0 to
  ``-alpha3 eps`` at slope ``-beta1 eps``); ``-alpha3 eps + alpha2 (cos w t - 1)`` over
  ``2 pi / w``; a rest of ``alpha3 / beta2`` (the thick strip above, back to 0 at slope
  ``beta2 eps``).  Period ``T_d = 4 pi / w + alpha3 / beta1 + alpha3 / beta2`` (Lemma 2.3.1 i).
* **bean** (Def. 2.3.2): a slow rising arc ``alpha1 (1 - cos w1 t)`` over ``pi / w1`` (0 to
  ``2 alpha1``), a fast falling arc at ``w2`` about ``alpha1 - alpha2 - alpha3 eps`` over
  ``pi / w2`` (down to ``-2 alpha2 - 2 alpha3 eps``), a slow rising arc about
  ``-(alpha2 + 2 alpha3 eps)`` over ``pi / w1`` (up to ``-2 alpha3 eps``), and a rest of
  ``2 alpha3 / beta`` (the strip ``udot = beta eps`` back to 0).

The pulses are counted by the winding of ``(u, udot)`` (Lemma 2.3.1 iii, 2.3.2 iii), see
:func:`winding_count`.

Where the printed text is read, not copied:

* Def. 2.3.1 i and ii write the negative pulse's circle as ``(u - alpha2 - alpha3 eps)^2``; the
  region ``d_2`` (``u <= -alpha3 eps``) and the second-order condition iii
  (``uddot + w^2 u + (alpha2 + alpha3 eps) w^2``) put its centre at ``-(alpha2 + alpha3 eps)``,
  as used here.
* Lemma 2.3.2 i gives the bean's minimal period as ``3 pi / w1 + pi / w2 + alpha3 / beta``; the
  arcs of Def. 2.3.2 as read here (two slow half circles, one fast one, a strip of depth
  ``2 alpha3 eps`` crossed at ``beta eps``) give ``2 pi / w1 + pi / w2 + 2 alpha3 / beta``,
  which is what :attr:`BeanTrain.period` is.  The impulses of Lemma 2.3.2 ii agree with this
  reading.
* Thm 2.3.1/2.3.2 state ``x(t1)`` as ``(1 / 2 pi)`` times the winding integral; the integral is
  ``-2 pi`` per pair (clockwise flow), so ``x(t1) = -integral``, i.e. ``2 pi`` times the count.
"""

from __future__ import annotations

__all__ = ["DumbbellTrain", "BeanTrain", "winding_count", "pulse_count", "DUMBBELL_T2_REST"]

import math
import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.control.base import Controller
from dmdl.errors import ParameterError, ShapeError
from dmdl.errors import positive as _positive

FloatArray = NDArray[np.float64]

#: ``ln 4 + 2 pi / (3 sqrt 3)``: the coast from the kick to ``x = 2 pi`` in the proof of Thm 2.3.1
DUMBBELL_T2_REST: float = math.log(4.0) + 2.0 * math.pi / (3.0 * math.sqrt(3.0))

# The final rest (alpha3 / beta2) when beta2 is not given: the linearisation of (2.5) at 2 pi
# decays like exp(-t/2), so 25 s brings an O(1) residual below 1e-5 rad (Thm 2.3.1: "select a
# small enough beta2 so that x will rest at the new equilibrium").
_DEFAULT_SETTLE = 25.0



def _nonneg(name: str, value: object) -> float:
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ParameterError(f"{name}: expected a real number >= 0, got {value!r}") from None
    if not math.isfinite(v) or v < 0:
        raise ParameterError(f"{name}: expected a finite number >= 0, got {v}")
    return v


def _turns(n: object) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) == 0:
        raise ParameterError(f"n: expected a nonzero integer number of turns, got {n!r}")
    return int(n)


class _PulseTrain(Controller):
    """Common machinery: ``|n|`` periods of one pulse, signs flipped for ``n < 0``.

    A subclass sets ``self.period`` and ``self._edges`` (segment boundaries within one period)
    and implements ``_one(tau, k)``: the ``k``-th derivative of one period's ``u`` at the phase
    ``tau`` in ``[0, period)``, vectorised.
    """

    period: float
    _edges: tuple[float, ...]

    def __init__(self, n: int) -> None:
        super().__init__(1)
        self.n = _turns(n)
        self._sign = 1.0 if self.n > 0 else -1.0

    @property
    def duration(self) -> float:  # type: ignore[override]
        """``|n|`` periods: the train's natural length (Lemma 2.3.1 i / 2.3.2 i)."""
        return abs(self.n) * self.period

    def u_of_t(self, t: ArrayLike, derivative: int = 0) -> FloatArray | float:
        """The train (or its first or second time derivative) at times ``t`` since its start.

        Vectorised; zero before 0 and after :attr:`duration`.
        """
        if derivative not in (0, 1, 2):
            raise ParameterError(f"derivative: expected 0, 1 or 2, got {derivative!r}")
        ta = np.asarray(t, dtype=float)
        if not np.all(np.isfinite(ta)):
            raise ParameterError("u_of_t: expected finite times")
        flat = np.atleast_1d(ta).ravel()
        out = np.zeros_like(flat)
        inside = (flat >= 0.0) & (flat < self.duration)
        tau = np.mod(flat[inside], self.period)
        out[inside] = self._sign * self._one(tau, derivative)
        out = out.reshape(ta.shape)
        return float(out) if ta.ndim == 0 else out

    def breakpoints(self) -> FloatArray:
        """The times (from the start) where the train changes segment: integrate piecewise
        between them, since ``udot`` may jump there."""
        per = [k * self.period + e for k in range(abs(self.n)) for e in self._edges]
        return np.unique(np.array(per + [self.duration]))

    def _u(self, t: float, x: NDArray) -> NDArray:
        # Open loop: the state is ignored (the atom is a class of inputs, Def. 2.3.1).
        return np.array([self.u_of_t(t)])

    def _one(self, tau: FloatArray, k: int) -> FloatArray:  # pragma: no cover - abstract
        raise NotImplementedError


def _cos_arc(tau: FloatArray, centre: float, amp: float, w: float, k: int) -> FloatArray:
    """``d^k/dt^k [centre + amp cos(w tau)]``."""
    if k == 0:
        return centre + amp * np.cos(w * tau)
    if k == 1:
        return -amp * w * np.sin(w * tau)
    return -amp * w * w * np.cos(w * tau)


def _ramp(tau: FloatArray, start: float, slope: float, k: int) -> FloatArray:
    if k == 0:
        return start + slope * tau
    if k == 1:
        return np.full_like(tau, slope)
    return np.zeros_like(tau)


class DumbbellTrain(_PulseTrain):
    """The dumbbell pulse train of Def. 2.3.1 with the parameters of Thm 2.3.1.

    ``alpha1 = w``, ``alpha2 = (w / 4) exp(-pi / (3 sqrt 3))``,
    ``beta1 = alpha3 / (ln 4 + 2 pi / (3 sqrt 3))``: the positive pulse sets ``xdot = 2 pi``
    (so that ``x + xdot = 2 pi`` under (2.7)), the pendulum coasts for ``ln 4 + 2 pi/(3 sqrt 3)``
    to ``x = 2 pi``, where the negative pulse, starting at
    ``t2 = 2 pi / w + ln 4 + 2 pi / (3 sqrt 3)``, takes out the remaining
    ``(pi / 2) exp(-pi / (3 sqrt 3))``; the final rest ``alpha3 / beta2`` lets the damping settle
    the pendulum at ``2 pi``.  ``n`` pairs turn it by ``2 pi n``; ``n < 0`` flips every sign.

    Parameters
    ----------
    omega : float
        Pulse frequency ``w`` (large): each pulse lasts ``2 pi / w``.
    n : int
        Turns (pulse pairs), nonzero.
    alpha3 : float
        Depth of the strips: ``u`` drifts to ``-alpha3 eps`` between the pulses (with ``eps > 0``).
    beta2 : float, optional
        Slope factor of the final strip; the final rest lasts ``alpha3 / beta2``.  Defaults to
        ``alpha3 / 25`` (a 25 s rest, long enough for an error below 1e-4 rad).
    eps : float
        Width of the pulse space (Def. 2.3.1); 0 gives the limit train of Lemma 2.3.1
        (``u = 0`` in the rests).
    alpha1, alpha2, beta1 : float, optional
        Override Thm 2.3.1's choices.
    """

    def __init__(
        self,
        omega: float = 20.0,
        n: int = 1,
        alpha3: float = 0.01,
        beta2: float | None = None,
        eps: float = 0.0,
        alpha1: float | None = None,
        alpha2: float | None = None,
        beta1: float | None = None,
    ) -> None:
        super().__init__(n)
        self.omega = _positive("omega", omega)
        self.alpha3 = _positive("alpha3", alpha3)
        self.eps = _nonneg("eps", eps)
        w = self.omega
        self.alpha1 = w if alpha1 is None else _positive("alpha1", alpha1)
        self.alpha2 = (w / 4.0) * math.exp(-math.pi / (3.0 * math.sqrt(3.0))) if alpha2 is None else _positive("alpha2", alpha2)
        self.beta1 = self.alpha3 / DUMBBELL_T2_REST if beta1 is None else _positive("beta1", beta1)
        self.beta2 = self.alpha3 / _DEFAULT_SETTLE if beta2 is None else _positive("beta2", beta2)
        tp = 2.0 * math.pi / w
        self.t1 = tp  #: end of the positive pulse
        self.t2 = tp + self.alpha3 / self.beta1  #: start of the negative pulse (Thm 2.3.1)
        self.t3 = self.t2 + tp  #: end of the negative pulse
        self.period = self.t3 + self.alpha3 / self.beta2  # Lemma 2.3.1 i
        self._edges = (0.0, self.t1, self.t2, self.t3)

    def _one(self, tau: FloatArray, k: int) -> FloatArray:
        w, a1, a2, e = self.omega, self.alpha1, self.alpha2, self.eps
        low = -self.alpha3 * e  # the level of the strips' far ends
        out = np.empty_like(tau)
        s0 = tau < self.t1
        s1 = (tau >= self.t1) & (tau < self.t2)
        s2 = (tau >= self.t2) & (tau < self.t3)
        s3 = tau >= self.t3
        out[s0] = _cos_arc(tau[s0], a1, -a1, w, k)  # alpha1 (1 - cos w t)
        out[s1] = _ramp(tau[s1] - self.t1, 0.0, -self.beta1 * e, k)
        out[s2] = _cos_arc(tau[s2] - self.t2, low - a2, a2, w, k)  # low + alpha2 (cos w t - 1)
        out[s3] = _ramp(tau[s3] - self.t3, low, self.beta2 * e, k)
        return out


class BeanTrain(_PulseTrain):
    """The bean pulse train of Def. 2.3.2 (three arcs, ``w2 >> w1``), for Thm 2.3.2.

    The three arcs carry the impulses ``pi alpha1 / w1``, ``(alpha1 - alpha2) pi / w2`` and
    ``-pi alpha2 / w1`` (Lemma 2.3.2 ii), all within ``2 pi / w1 + pi / w2``.  The analogue of
    Thm 2.3.1's choice, used when ``alpha1`` is not given: the net impulse is the ``2 pi`` that
    makes ``x + xdot = 2 pi`` under (2.7),
    ``pi (alpha1 - alpha2) (1 / w1 + 1 / w2) = 2 pi``, with the negative arc in the dumbbell's
    proportion ``alpha2 / alpha1 = exp(-pi / (3 sqrt 3)) / 4`` unless ``alpha2`` is given.  The
    pendulum then coasts to ``2 pi`` and the rest ``2 alpha3 / beta`` lets the damping settle it.

    Parameters
    ----------
    omega1, omega2 : float
        The slow and the fast arc frequencies, ``omega2 > omega1``.
    n : int
        Turns (beans), nonzero; ``n < 0`` flips every sign.
    alpha3 : float
        Depth of the strip (``-2 alpha3 eps`` at its start).
    beta : float, optional
        Slope factor of the strip: the rest lasts ``2 alpha3 / beta``; defaults to 25 s.
    eps : float
        Width of the pulse space; 0 gives the limit train.
    alpha1, alpha2 : float, optional
        The arcs' radii; see above for the defaults.
    """

    def __init__(
        self,
        omega1: float = 10.0,
        omega2: float = 100.0,
        n: int = 1,
        alpha3: float = 0.01,
        beta: float | None = None,
        eps: float = 0.0,
        alpha1: float | None = None,
        alpha2: float | None = None,
    ) -> None:
        super().__init__(n)
        self.omega1 = _positive("omega1", omega1)
        self.omega2 = _positive("omega2", omega2)
        if self.omega2 <= self.omega1:
            raise ParameterError(f"bean train: expected omega2 > omega1 (w2 >> w1), got {self.omega2} <= {self.omega1}")
        self.alpha3 = _positive("alpha3", alpha3)
        self.eps = _nonneg("eps", eps)
        w1, w2 = self.omega1, self.omega2
        ratio = math.exp(-math.pi / (3.0 * math.sqrt(3.0))) / 4.0
        net = 2.0 / (1.0 / w1 + 1.0 / w2)  # alpha1 - alpha2 for a net impulse of 2 pi
        if alpha1 is None:
            self.alpha2 = net * ratio / (1.0 - ratio) if alpha2 is None else _positive("alpha2", alpha2)
            self.alpha1 = net + self.alpha2
        else:
            self.alpha1 = _positive("alpha1", alpha1)
            self.alpha2 = self.alpha1 * ratio if alpha2 is None else _positive("alpha2", alpha2)
        self.beta = 2.0 * self.alpha3 / _DEFAULT_SETTLE if beta is None else _positive("beta", beta)
        self.s1 = math.pi / w1  #: end of the slow rising arc
        self.s2 = self.s1 + math.pi / w2  #: end of the fast falling arc
        self.s3 = self.s2 + math.pi / w1  #: end of the negative arc
        self.period = self.s3 + 2.0 * self.alpha3 / self.beta
        self._edges = (0.0, self.s1, self.s2, self.s3)

    def _one(self, tau: FloatArray, k: int) -> FloatArray:
        w1, w2, a1, a2, a3e = self.omega1, self.omega2, self.alpha1, self.alpha2, self.alpha3 * self.eps
        out = np.empty_like(tau)
        r0 = tau < self.s1
        r1 = (tau >= self.s1) & (tau < self.s2)
        r2 = (tau >= self.s2) & (tau < self.s3)
        r3 = tau >= self.s3
        out[r0] = _cos_arc(tau[r0], a1, -a1, w1, k)
        out[r1] = _cos_arc(tau[r1] - self.s1, a1 - a2 - a3e, a1 + a2 + a3e, w2, k)
        out[r2] = _cos_arc(tau[r2] - self.s2, -(a2 + 2.0 * a3e), -a2, w1, k)
        out[r3] = _ramp(tau[r3] - self.s3, -2.0 * a3e, self.beta * self.eps, k)
        return out


def _derivatives(t: FloatArray, u: FloatArray, udot: ArrayLike | None, uddot: ArrayLike | None):
    ud = np.gradient(u, t) if udot is None else np.asarray(udot, dtype=float)
    udd = np.gradient(ud, t) if uddot is None else np.asarray(uddot, dtype=float)
    if ud.shape != u.shape or udd.shape != u.shape:
        raise ShapeError(f"winding_count: expected udot and uddot of shape {u.shape}, got {ud.shape} and {udd.shape}")
    return ud, udd


def winding_count(
    t: ArrayLike,
    u: ArrayLike,
    udot: ArrayLike | None = None,
    uddot: ArrayLike | None = None,
    centre: float = 0.0,
) -> float:
    """The pulse-count winding integral of Lemma 2.3.1 iii (and 2.3.2 iii with ``centre = alpha1``).

    ``(1 / 2 pi) integral (uddot (u - c) - udot^2) / ((u - c)^2 + udot^2) dt``, the winding of
    ``(u - c, udot)`` about the origin.  Every input moves clockwise in the ``(u, udot)`` plane
    (``u`` grows where ``udot > 0``), so the integral is **negative**: ``-1`` per dumbbell pair
    (each pulse's circle passes through the origin and subtends ``-pi``) and ``-1`` per bean
    about ``(alpha1, 0)``, whichever the direction of the turn.  The number of pulses of
    Lemma 2.3.1 iii is its magnitude; the direction of the turn is the sign of the first pulse.

    ``udot`` is taken by finite differences (``numpy.gradient``) when not given.  The integrand
    is ``d/dt arg(u - c + i udot)``, so ``uddot`` is not needed: the integral is computed as the
    sum of the angles turned between samples (exact when each step turns by less than pi);
    ``uddot``, if given, is only checked for shape.  Samples where ``(u - c, udot)`` vanishes
    (the rests of the limit train) are skipped: the angle is continuous across them (the arcs
    leave and enter the origin along the ``udot`` axis).
    """
    ta = np.asarray(t, dtype=float)
    ua = np.asarray(u, dtype=float)
    if ta.ndim != 1 or ua.shape != ta.shape or ta.size < 3:
        raise ShapeError(f"winding_count: expected t and u of the same shape (N,), N >= 3, got {ta.shape} and {ua.shape}")
    if not (np.all(np.isfinite(ta)) and np.all(np.isfinite(ua))) or np.any(np.diff(ta) <= 0):
        raise ParameterError("winding_count: expected finite samples at increasing times")
    ud, _ = _derivatives(ta, ua, udot, uddot if uddot is not None else np.zeros_like(ua))
    v = ua - float(centre)
    # The integrand is d/dt arg(v + i udot).  Integrating it by quadrature is stiff where udot
    # dwarfs v (the bean's fast arc); summing the angle turned between successive samples is
    # the same integral, exact whenever a sample step turns by less than pi.
    mag = np.hypot(v, ud)
    keep = mag > 1e-12 * max(float(np.max(mag)), 1e-300)
    z = (v[keep] + 1j * ud[keep]) / mag[keep]
    if z.size < 2:
        return 0.0
    return float(np.sum(np.angle(z[1:] / z[:-1])) / (2.0 * math.pi))


def pulse_count(t: ArrayLike, u: ArrayLike, level: float | None = None) -> tuple[int, int]:
    """The numbers of positive and of negative pulses in a sampled input.

    A pulse is an excursion of ``u`` above ``+level`` (positive) or below ``-level`` (negative),
    delimited by returns to ``|u| < level / 2`` (hysteresis, so ripple does not count twice).
    ``level`` defaults to a quarter of ``max |u|``; give it explicitly when the negative pulses
    are smaller than that (the dumbbell's are ``alpha2 / alpha1 = 0.14`` of the positive ones).
    This is the counting that Lemma 2.3.1 ii expresses as integrals of ``u d_k(u, udot)``.
    """
    ta = np.asarray(t, dtype=float)
    ua = np.asarray(u, dtype=float)
    if ua.ndim != 1 or ta.shape != ua.shape:
        raise ShapeError(f"pulse_count: expected t and u of the same shape (N,), got {ta.shape} and {ua.shape}")
    if not np.all(np.isfinite(ua)):
        raise ParameterError("pulse_count: expected finite samples")
    peak = float(np.max(np.abs(ua))) if ua.size else 0.0
    lev = 0.25 * peak if level is None else _positive("level", level)
    if lev <= 0:
        return 0, 0
    pos = neg = 0
    state = 0  # +1 inside a positive pulse, -1 inside a negative one
    for v in ua:
        if state == 0:
            if v > lev:
                state, pos = 1, pos + 1
            elif v < -lev:
                state, neg = -1, neg + 1
        elif abs(v) < 0.5 * lev:
            state = 0
    return pos, neg

