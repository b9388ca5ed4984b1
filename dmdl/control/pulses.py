"""Pulse atoms on the damped pendulum (Section 2.3): dumbbell and bean pulse trains.

The plant is (2.5) with a damping ``c > 0``, ``xddot + c xdot + sin x = u`` (plant ``pendulum``,
parameter ``damping``; the thesis has ``c = 1``), with ``x = 0`` hanging.  A pulse train is an
open-loop input ``u(t)`` that turns the pendulum by ``2 pi`` per period, from rest at ``2 k pi``
to rest at ``2 (k + 1) pi`` (Thm 2.3.1, Thm 2.3.2).  The trains here are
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

**Any damping** (:func:`kick_design`).  The proof of Thm 2.3.1 is written for ``c = 1``; redone
for ``c > 0`` its four steps give:

1. the kick: under (2.7) with damping, ``xddot + c xdot = 0``, ``c x + xdot`` is constant, so
   the coast from ``(0, v0)`` aims at ``(2 pi, 0)`` when ``v0 = 2 pi c``; by (2.8) and
   Lemma 2.3.1 ii the positive pulse gives ``v0 = 2 pi alpha1 / w``: ``alpha1 = c w``;
2. the coast: ``x = 2 pi (1 - exp(-c t))`` reaches ``3 pi / 2`` after ``ln 4 / c`` at the speed
   ``c pi / 2``; there (2.9) becomes ``y'' + c y' + y = 0`` (``y = x - 2 pi``) from
   ``(-pi/2, c pi/2)``, which crosses ``y = 0`` after
   ``tau(c) = arccos(c/2) / sqrt(1 - c^2/4)`` (``1`` at ``c = 2``,
   ``arccosh(c/2) / sqrt(c^2/4 - 1)`` above) at the speed ``(pi / 2) exp(-c tau / 2)``
   (``c^2 + 4 (1 - c^2/4) = 4`` makes the amplitude c-free): ``t2 - t1 = ln 4 / c + tau(c)``;
3. the brake: ``alpha2 = w v2 / (2 pi)`` with ``v2 = (pi / 2) exp(-c tau(c) / 2)``;
4. the final rest: the linearisation at ``2 pi`` decays like ``exp(-sigma t)``,
   ``sigma = c / 2`` (``c <= 2``) or ``c / 2 - sqrt(c^2/4 - 1)``: the default rest is
   ``12.5 / sigma`` (25 s at ``c = 1``).

At ``c = 1`` these are Thm 2.3.1's numbers exactly.  Step 1 neglects gravity, which is only
right when ``v0`` is well above the speed 2 that clears the top: below ``c ~ 0.6``, ``2 pi c``
does not even reach ``x = pi``.  The kicks that turn exactly once form the interval
``(v_lo, v_hi)`` between the stable manifolds of the saddles ``(pi, 0)`` and ``(3 pi, 0)``
(integrated backwards from the saddles on (2.5)); ``v0`` is ``2 pi c`` clipped to the middle
half of that interval, and where it is clipped, ``t2`` and ``v2`` are those of the coast on
(2.5) itself (not (2.7), (2.9)).  Below ``c = `` :data:`MIN_DAMPING` the interval is narrower
than 5 % of ``v0`` and the trains refuse the damping.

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

__all__ = [
    "DumbbellTrain", "BeanTrain", "winding_count", "pulse_count", "DUMBBELL_T2_REST",
    "KickDesign", "kick_design", "settle_time", "TurnCheck", "check_turn", "MIN_DAMPING",
    "END_TOL_X", "END_TOL_V", "DAMPED_PENDULUM", "DUMBBELL", "BEAN",
]

import functools
import math
from dataclasses import dataclass
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.control.base import BatchController, Controller
from dmdl.control.library import ControllerSpec, Design, DesignRequest, ParamSpec, PlantRule
from dmdl.errors import ControlDesignError, ParameterError, ShapeError
from dmdl.errors import positive as _positive

if TYPE_CHECKING:
    from dmdl.plants.base import Plant

FloatArray = NDArray[np.float64]

#: ``ln 4 + 2 pi / (3 sqrt 3)``: the coast from the kick to ``x = 2 pi`` in the proof of Thm 2.3.1
DUMBBELL_T2_REST: float = math.log(4.0) + 2.0 * math.pi / (3.0 * math.sqrt(3.0))

#: below this damping the kicks that turn exactly once span less than 5 % of the kick (see
#: :func:`kick_design`): no train made of (2.8)-sized pulses can be trusted to hit them
MIN_DAMPING: float = 0.05

#: the turn's end is "at rest at the target" within these (rad, rad/s): a tenth of the
#: stable well's width is far inside the region any hold at the point recovers from, and ten
#: times the error that sampling at 100 Hz or faster leaves (measured: below 5e-3)
END_TOL_X: float = 0.05
END_TOL_V: float = 0.05


def _decay_rate(c: float) -> float:
    """The slowest decay rate of ``y'' + c y' + y = 0``, the linearisation of (2.5) at ``2 k pi``."""
    return c / 2.0 if c <= 2.0 else c / 2.0 - math.sqrt(c * c / 4.0 - 1.0)


def settle_time(damping: float) -> float:
    """The default final rest: ``12.5 / sigma(c)`` s, which takes an O(1) residual below 1e-5 rad
    (Thm 2.3.1: "select a small enough beta2 so that x will rest at the new equilibrium");
    25 s at the thesis's ``c = 1``."""
    return 12.5 / _decay_rate(_damping(damping))


def _damping(c: object) -> float:
    try:
        v = float(c)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ParameterError(f"damping: expected a real number > 0, got {c!r}", param="damping") from None
    if not math.isfinite(v) or v <= 0:
        raise ParameterError(
            f"damping: the pulse trains need a damping c > 0 (the rests of Thm 2.3.1 end at an attracting "
            f"equilibrium), got damping = {v:g}", param="damping")
    if v < MIN_DAMPING:
        raise ParameterError(
            f"damping: with damping = {v:g} the kicks that turn the pendulum exactly once span less than 5 % "
            f"of the kick (the window narrows to the speed 2 as c -> 0); the trains need damping >= {MIN_DAMPING:g}",
            param="damping")
    return v


def _coast(c: float, x0: float, v0: float, x1: float, steps: int) -> tuple[float, float]:
    """``(v, t)`` at ``x1`` of the coast of (2.5), ``u = 0``, from ``(x0, v0)`` with ``v > 0``:
    RK4 in ``x`` on ``dv/dx = -c - sin x / v`` and Simpson on ``dt/dx = 1 / v``."""
    h = (x1 - x0) / steps
    x, v, t = x0, v0, 0.0
    sin = math.sin
    for _ in range(steps):
        k1 = -c - sin(x) / v
        vm1 = v + 0.5 * h * k1
        k2 = -c - sin(x + 0.5 * h) / vm1
        vm2 = v + 0.5 * h * k2
        k3 = -c - sin(x + 0.5 * h) / vm2
        k4 = -c - sin(x + h) / (v + h * k3)
        v1 = v + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        t += h / 6.0 * (1.0 / v + 4.0 / vm2 + 1.0 / v1)
        x, v = x + h, v1
    return v, t


@dataclass(frozen=True)
class KickDesign:
    """The coast of one turn at damping ``c`` (:func:`kick_design`).

    ``v0``: the speed the kick gives; ``coast``: the time from the kick's end to ``x = 2 pi``
    (``t2 - t1``); ``v_brake``: the speed there, which the dumbbell's negative pulse takes out;
    ``window``: the kicks ``(v_lo, v_hi)`` that turn exactly once; ``thesis``: True when ``v0`` is
    Thm 2.3.1's ``2 pi c`` and ``coast``, ``v_brake`` its closed forms.
    """

    damping: float
    v0: float
    coast: float
    v_brake: float
    window: tuple[float, float]
    thesis: bool


@functools.lru_cache(maxsize=64)
def kick_design(damping: float = 1.0) -> KickDesign:
    """The kick, the coast and the brake of Thm 2.3.1's proof at damping ``c`` (module docstring).

    ``c = 1`` gives ``v0 = 2 pi``, ``coast = ln 4 + 2 pi / (3 sqrt 3)``,
    ``v_brake = (pi / 2) exp(-pi / (3 sqrt 3))`` (Thm 2.3.1).  About 1 ms (cached).
    """
    c = _damping(damping)
    # the window: backwards along the stable manifolds of the saddles pi and 3 pi, which leave
    # them (backwards) with slope |lambda_s| = (c + sqrt(c^2 + 4)) / 2 of y'' + c y' - y = 0
    lam, d = 0.5 * (c + math.sqrt(c * c + 4.0)), 1e-4
    v_lo, _ = _coast(c, math.pi - d, lam * d, 0.0, 400)
    v_hi, _ = _coast(c, 3.0 * math.pi - d, lam * d, 0.0, 1200)
    quarter = 0.25 * (v_hi - v_lo)
    aim = 2.0 * math.pi * c  # step 1: c x + xdot = const under (2.7)
    if v_lo + quarter <= aim <= v_hi - quarter:
        # steps 2 and 3: (2.7) to 3 pi / 2, then (2.9) with damping c to the crossing of 2 pi
        s = c / 2.0
        if abs(c - 2.0) < 1e-9:
            tau = 1.0
        elif c < 2.0:
            tau = math.acos(s) / math.sqrt(1.0 - s * s)
        else:
            tau = math.acosh(s) / math.sqrt(s * s - 1.0)
        return KickDesign(c, aim, math.log(4.0) / c + tau, 0.5 * math.pi * math.exp(-s * tau), (v_lo, v_hi), True)
    v0 = min(max(aim, v_lo + quarter), v_hi - quarter)
    v2, coast = _coast(c, 0.0, v0, 2.0 * math.pi, 800)
    return KickDesign(c, v0, coast, v2, (v_lo, v_hi), False)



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
    damping: float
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

    def batch(self, size: int) -> BatchController | None:
        # open loop: every copy is the train at its own time since its start
        return _BatchTrain(self, size) if type(self) in (DumbbellTrain, BeanTrain) else None


class _BatchTrain(BatchController):
    """A pulse train on a batch: :meth:`_PulseTrain.u_of_t` at each copy's time in its mode."""

    def __init__(self, law: _PulseTrain, size: int) -> None:
        super().__init__(size, 1)
        self.law = law
        self.duration = law.duration

    def __call__(self, rows: NDArray, t: float, X: NDArray) -> NDArray:
        tau = t - self.t0[rows]
        return np.asarray(self.law.u_of_t(tau), dtype=float).reshape(len(rows), 1)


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
    """The dumbbell pulse train of Def. 2.3.1 with the parameters of Thm 2.3.1, at damping ``c``.

    At the thesis's ``c = 1``: ``alpha1 = w``, ``alpha2 = (w / 4) exp(-pi / (3 sqrt 3))``,
    ``beta1 = alpha3 / (ln 4 + 2 pi / (3 sqrt 3))``: the positive pulse sets ``xdot = 2 pi``
    (so that ``x + xdot = 2 pi`` under (2.7)), the pendulum coasts for ``ln 4 + 2 pi/(3 sqrt 3)``
    to ``x = 2 pi``, where the negative pulse, starting at
    ``t2 = 2 pi / w + ln 4 + 2 pi / (3 sqrt 3)``, takes out the remaining
    ``(pi / 2) exp(-pi / (3 sqrt 3))``; the final rest ``alpha3 / beta2`` lets the damping settle
    the pendulum at ``2 pi``.  At any ``c``: ``alpha1 = w v0 / (2 pi)``,
    ``beta1 = alpha3 / coast``, ``alpha2 = w v_brake / (2 pi)`` with the :class:`KickDesign` of
    :func:`kick_design` (``v0 = 2 pi c``, ``coast = ln 4 / c + tau(c)``,
    ``v_brake = (pi/2) exp(-c tau(c) / 2)`` where Thm 2.3.1's approximations hold).  ``n`` pairs
    turn it by ``2 pi n``; ``n < 0`` flips every sign.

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
        ``alpha3 /`` :func:`settle_time` (25 s at ``c = 1``: an error below 1e-4 rad).
    eps : float
        Width of the pulse space (Def. 2.3.1); 0 gives the limit train of Lemma 2.3.1
        (``u = 0`` in the rests).
    alpha1, alpha2, beta1 : float, optional
        Override the choices above.
    damping : float
        The plant's ``c > 0`` (thesis: 1); below :data:`MIN_DAMPING` a ParameterError.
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
        damping: float = 1.0,
    ) -> None:
        super().__init__(n)
        self.omega = _positive("omega", omega)
        self.alpha3 = _positive("alpha3", alpha3)
        self.eps = _nonneg("eps", eps)
        self.damping = _damping(damping)
        w = self.omega
        kick = self.kick = kick_design(self.damping)
        if self.damping == 1.0 and kick.thesis:
            # Thm 2.3.1's own expressions (the general ones agree with them to rounding)
            a1, a2, coast = w, (w / 4.0) * math.exp(-math.pi / (3.0 * math.sqrt(3.0))), DUMBBELL_T2_REST
        else:
            a1, a2, coast = w * kick.v0 / (2.0 * math.pi), w * kick.v_brake / (2.0 * math.pi), kick.coast
        self.alpha1 = a1 if alpha1 is None else _positive("alpha1", alpha1)
        self.alpha2 = a2 if alpha2 is None else _positive("alpha2", alpha2)
        self.beta1 = self.alpha3 / coast if beta1 is None else _positive("beta1", beta1)
        self.beta2 = self.alpha3 / settle_time(self.damping) if beta2 is None else _positive("beta2", beta2)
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
    """The bean pulse train of Def. 2.3.2 (three arcs, ``w2 >> w1``), for Thm 2.3.2, at damping ``c``.

    The three arcs carry the impulses ``pi alpha1 / w1``, ``(alpha1 - alpha2) pi / w2`` and
    ``-pi alpha2 / w1`` (Lemma 2.3.2 ii), all within ``2 pi / w1 + pi / w2``.  The analogue of
    Thm 2.3.1's choice, used when ``alpha1`` is not given: the net impulse is the kick ``v0`` of
    :func:`kick_design` (``2 pi c``, which makes ``c x + xdot = 2 pi c`` under (2.7); ``2 pi`` at
    ``c = 1``), ``pi (alpha1 - alpha2) (1 / w1 + 1 / w2) = v0``, with the negative arc in the
    dumbbell's proportion ``alpha2 / alpha1 = exp(-pi / (3 sqrt 3)) / 4`` unless ``alpha2`` is
    given.  There is no brake at ``2 pi``: the pendulum coasts into the well of ``2 pi`` and the
    rest ``2 alpha3 / beta`` lets the damping settle it there.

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
    damping : float
        The plant's ``c > 0`` (thesis: 1); below :data:`MIN_DAMPING` a ParameterError.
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
        damping: float = 1.0,
    ) -> None:
        super().__init__(n)
        self.omega1 = _positive("omega1", omega1)
        self.omega2 = _positive("omega2", omega2)
        if self.omega2 <= self.omega1:
            raise ParameterError(f"bean train: expected omega2 > omega1 (w2 >> w1), got {self.omega2} <= {self.omega1}")
        self.alpha3 = _positive("alpha3", alpha3)
        self.eps = _nonneg("eps", eps)
        self.damping = _damping(damping)
        self.kick = kick_design(self.damping)
        w1, w2 = self.omega1, self.omega2
        ratio = math.exp(-math.pi / (3.0 * math.sqrt(3.0))) / 4.0
        net = self.kick.v0 / (math.pi * (1.0 / w1 + 1.0 / w2))  # alpha1 - alpha2 for a net impulse v0
        if alpha1 is None:
            self.alpha2 = net * ratio / (1.0 - ratio) if alpha2 is None else _positive("alpha2", alpha2)
            self.alpha1 = net + self.alpha2
        else:
            self.alpha1 = _positive("alpha1", alpha1)
            self.alpha2 = self.alpha1 * ratio if alpha2 is None else _positive("alpha2", alpha2)
        self.beta = 2.0 * self.alpha3 / settle_time(self.damping) if beta is None else _positive("beta", beta)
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



# -- the design-time check: does the train turn the model, as the executor runs it? ----------


@dataclass(frozen=True)
class TurnCheck:
    """What :func:`check_turn` measured: the state when the train ends (``x_end``, after
    ``t_end`` s) and, when the link was not yet at rest then, the further coast ``t_settle``
    it took under ``u = 0`` to come within the tolerances (0 if it ended at rest)."""

    x_end: tuple[float, float]
    t_end: float
    t_settle: float
    target: float


#: held runs of one input value at least this long are integrated in coarse samples (the
#: model is autonomous and the held value is the same, so this is the executor's run exactly)
_COARSE_RUN = 0.5


def _advance(backends: dict[float, object], plant: Plant, rate_hz: float, u_max: float,
             x: NDArray, u: float, samples: int) -> NDArray:
    """``samples`` samples at ``rate_hz`` holding ``u``; a long run as few coarse samples."""
    from dmdl.plants.sim import SimBackend

    length = samples / rate_hz
    pieces = samples if length < _COARSE_RUN else max(1, math.ceil(length / _COARSE_RUN))
    rate = pieces / length
    b = backends.get(rate)
    if b is None:
        b = backends[rate] = SimBackend(plant, rate, u_max=np.array([u_max]))
    assert isinstance(b, SimBackend)
    b.start(x)
    uu = np.array([u])
    for _ in range(pieces):
        _, x = b.step(uu)
    return np.asarray(x, dtype=float)


def check_turn(train: _PulseTrain, plant: Plant, x0: ArrayLike, rate_hz: float, u_max: float,
               where: str = "", delay_samples: int = 0) -> TurnCheck:
    """Run ``train`` on the nonlinear ``plant`` from ``x0`` as the executor does, or refuse it.

    The executor calls the train once per sample of the script's rate, from ``reset`` until
    :meth:`~dmdl.control.base.Controller.finished`, and holds each value (zero-order hold),
    saturated to ``|u| <= u_max``; here the same samples ``u_of_t(k / rate_hz)`` drive
    :class:`~dmdl.plants.sim.SimBackend`.  The turn is sound when the train ends within
    :data:`END_TOL_X`, :data:`END_TOL_V` of rest at ``x0 + 2 pi n``, or, having ended in the well
    of that point (energy ``xdot^2/2 + 1 - cos(x - x_T)`` below 1, half the saddle's 2, from
    which ``u = 0`` cannot leave it: the energy only falls), it comes within them by coasting
    for at most :func:`settle_time` (``12.5 / sigma(c)``, the default final rest).

    Otherwise a ControlDesignError, code ``cannot-turn``, saying where the train leaves the link.
    ``where`` names ``x0`` in the message (e.g. "up").  About 2 ms per pulse at 200 Hz.
    """
    x0a = np.asarray(x0, dtype=float).reshape(2)
    target = float(x0a[0]) + 2.0 * math.pi * train.n
    rate = float(rate_hz)
    # the samples the executor takes: k / rate for k = 0, 1, ... until finished (t >= duration)
    k_end = max(1, math.ceil((train.duration - 1e-12) * rate - 1e-9))
    uk = np.clip(np.asarray(train.u_of_t(np.arange(k_end) / rate), dtype=float), -u_max, u_max)
    if delay_samples > 0:
        uk = np.concatenate([np.zeros(min(int(delay_samples), k_end)), uk])[:k_end]
    backends: dict[float, object] = {}
    x = x0a.copy()
    i = 0
    while i < k_end:
        j = i + 1
        while j < k_end and uk[j] == uk[i]:
            j += 1
        x = _advance(backends, plant, rate, u_max, x, float(uk[i]), j - i)
        i = j
    x_end = (float(x[0]), float(x[1]))

    def at_rest(s: NDArray) -> bool:
        return abs(s[0] - target) <= END_TOL_X and abs(s[1]) <= END_TOL_V

    def in_well(s: NDArray) -> bool:
        return abs(s[0] - target) < math.pi and 0.5 * s[1] ** 2 + 1.0 - math.cos(s[0] - target) < 1.0

    t_settle = 0.0
    if not at_rest(x) and in_well(x):
        limit, step = settle_time(train.damping), 0.5
        while t_settle < limit and not at_rest(x):
            x = _advance(backends, plant, 1.0 / step, u_max, x, 0.0, 1)
            t_settle += step
    if at_rest(x):
        return TurnCheck(x_end, k_end / rate, t_settle, target)
    name = f"{where} (x = {x0a[0]:.4g} rad)" if where else f"x = {x0a[0]:.4g} rad"
    stable = abs(x0a[1]) < 1e-9 and abs(math.remainder(float(x0a[0]), 2.0 * math.pi)) < 1e-9
    why = ("" if stable else
           "; it assumes the link starts at rest at a stable equilibrium (x = 2 k pi, hanging down), "
           "from which the kick's speed is aimed")
    turns = (x_end[0] - x0a[0]) / (2.0 * math.pi)
    rest, need = train.period - train._edges[-1], settle_time(train.damping)
    if stable and rest < need:
        why += (f"; its rest after each turn ({rest:.3g} s) is shorter than the {need:.3g} s the damping "
                f"{train.damping:g} takes to settle the link (12.5 / sigma): leave beta2 (beta) at its default")
    raise ControlDesignError(
        f"from {name} the train cannot turn{why}: run on the model at {rate:g} Hz, |u| <= {u_max:g}, it ends "
        f"after {k_end / rate:.3g} s leaving the link at x = {x_end[0]:.4g} rad, x_dot = {x_end[1]:.3g} rad/s "
        f"({turns:+.2f} turns), not at rest at x = {target:.4g} rad ({train.n:+d} turns)",
        code="cannot-turn")


# -- the controllers dumbbell and bean of a script (declared for dmdl.control.library) ----------


def _is_damped_pendulum(plant: Plant) -> bool:
    return plant.pendulum_damping() is not None and plant.n_states == 2 and plant.n_inputs == 1


#: the plants the pulse trains serve: the damped pendulum (2.5), asked of the plant
DAMPED_PENDULUM = PlantRule(
    "the damped pendulum (2.5), xddot + c xdot + sin x = u (`Plant.pendulum_damping()`)",
    _is_damped_pendulum,
    reason=lambda controller, plant: (
        f"{controller} pulse trains serve the damped pendulum (2.5), xddot + c xdot + sin x = u (`plant pendulum`), "
        f"not {plant.name}"),
)


def _damping_of(req: DesignRequest) -> float:
    c = req.plant.pendulum_damping()
    if c is None:  # the rule refused it before the design; kept for a direct call of a builder
        raise ParameterError(f"the pulse trains serve the damped pendulum (2.5), xddot + c xdot + sin x = u "
                             f"(`plant pendulum`), not {req.plant.name}", code="wrong-plant")
    return float(c)


def _train_peak(train: _PulseTrain, u_max: float, what: str, param: str,
                largest: Callable[[float], float]) -> None:
    """Refuse a train whose pulses exceed the bound; ``largest(peak)`` is the greatest value of the
    frequency ``param`` (which scales the pulses) whose train fits, for the hint."""
    t = np.linspace(0.0, train.duration or 0.0, 4001)
    peak = float(np.max(np.abs(train.u_of_t(t))))
    if peak > u_max * (1 + 1e-9):
        top = largest(peak)
        hint = f"; {param} <= {top:.4g} keeps its pulses within the bound" if np.isfinite(top) and top > 0 else ""
        raise ParameterError(f"the {what} train peaks at |u| = {peak:.4g}, above the bound {u_max:g}: "
                             f"it would be saturated and would not turn the pendulum exactly{hint}",
                             code="bound-exceeded", param=param)


def _train_fits(make: Callable[[], _PulseTrain], req: DesignRequest) -> dict[str, Any]:
    """The design-time check of a turn: the train, run on the model from the atom's point as the
    executor runs it (:func:`check_turn`), makes its whole turns to rest."""
    r = check_turn(make(), req.plant, req.target, req.rate_hz, req.scalar_bound(),
                   delay_samples=req.delay_samples)
    return {"x_end": r.x_end, "t_end": r.t_end, "t_settle": r.t_settle}


def _build_dumbbell(req: DesignRequest) -> Design:
    kw = {k: float(v) for k, v in req.params.items() if v is not None and k in ("alpha3", "beta2", "eps")}
    kw["damping"] = _damping_of(req)
    w = float(req.params["w"])
    n = req.turns or 1

    def make() -> DumbbellTrain:
        return DumbbellTrain(w, n, **kw)

    # the pulses scale with w (alpha1 = w v0 / 2 pi, alpha2 = w v_brake / 2 pi)
    _train_peak(make(), req.scalar_bound(), "dumbbell", "w", lambda peak: w * req.scalar_bound() / peak)
    fit = _train_fits(make, req)
    return Design(make=make, info={"w": w, "n": n, **fit})


def _build_bean(req: DesignRequest) -> Design:
    kw = {k: float(v) for k, v in req.params.items() if v is not None and k in ("alpha3", "beta", "eps")}
    kw["damping"] = _damping_of(req)
    w1, w2 = float(req.params["w1"]), float(req.params["w2"])
    n = req.turns or 1

    def make() -> BeanTrain:
        return BeanTrain(w1, w2, n, **kw)

    def largest_w1(peak: float) -> float:
        # the arcs scale with 1 / (1/w1 + 1/w2) (a net impulse v0 over pi (1/w1 + 1/w2))
        inv = peak * (1.0 / w1 + 1.0 / w2) / req.scalar_bound() - 1.0 / w2
        return 1.0 / inv if inv > 0 else float("nan")

    _train_peak(make(), req.scalar_bound(), "bean", "w1", largest_w1)
    fit = _train_fits(make, req)
    return Design(make=make, info={"w1": w1, "w2": w2, "n": n, **fit})


_TURN_MOVES = "turn n times at a stable equilibrium (down) and come to rest"

DUMBBELL = ControllerSpec(
    "dumbbell", frozenset({"turn"}),
    {"w": ParamSpec("number", 20.0, "pulse frequency w (Thm 2.3.1: large); the pulses peak at w v0 / pi, "
                    "v0 = 2 pi c (2 pi at damping 1): lower w to fit the bound"),
     "alpha3": ParamSpec("number", None, "rest scale alpha3 (small)"),
     "beta2": ParamSpec("number", None, "final rest slope beta2: the final rest lasts alpha3 / beta2 "
                        "(default 12.5 / sigma(c) s, 25 s at damping 1)"),
     "eps": ParamSpec("number", None, "strip width eps of Def. 2.3.1")},
    _build_dumbbell, "dumbbell pulse train of Def. 2.3.1 with the parameters of Thm 2.3.1, redone for the "
    "plant's damping c >= 0.05; checked by simulation from the atom's point",
    plants=DAMPED_PENDULUM, moves=_TURN_MOVES)

BEAN = ControllerSpec(
    "bean", frozenset({"turn"}),
    {"w1": ParamSpec("number", 10.0, "slow arc frequency w1; lower it to fit the bound"),
     "w2": ParamSpec("number", 100.0, "fast arc frequency w2 >> w1"),
     "alpha3": ParamSpec("number", None, "rest scale alpha3"),
     "beta": ParamSpec("number", None, "rest slope beta: the rest lasts 2 alpha3 / beta "
                       "(default 12.5 / sigma(c) s, 25 s at damping 1)"),
     "eps": ParamSpec("number", None, "strip width eps")},
    _build_bean, "bean pulse train of Def. 2.3.2 (Thm 2.3.2), net impulse v0 of the damping c >= 0.05; "
    "checked by simulation from the atom's point",
    plants=DAMPED_PENDULUM, moves=_TURN_MOVES)
