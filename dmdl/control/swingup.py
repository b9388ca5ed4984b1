"""Swing-up of the single pendulum (Section 4.2): the pulse sequence of Thm 4.2.1 and energy control.

Both laws act on the energy of the vertical link,

    E = (1/2) theta2dot^2 + cos theta2                                   (4.35), corrected

(the printed (4.35) drops the square, a misprint in the printed thesis; see docs/control.md,
"Swing-up (Section 4.2)"), which is 1 upright at rest and -1
hanging at rest, and is conserved under ``u = 0`` once ``theta1dot = 0``.

* Cart pendulum (3.19)/(4.33), already normalised: ``dE/dt = u theta2dot cos theta2`` (4.36).
* Rotary pendulum (3.16), corrected: time is normalised by the link's natural frequency
  ``w0 = sqrt(m2l2 g / I2)``, so ``E = (1/2) (theta2dot / w0)^2 + cos theta2`` is again 1 at the
  top and -1 at the bottom, and ``dE/dt = -(b / w0^2) u theta2dot cos theta2
  + (theta2dot / w0^2) (1/2) sin(2 theta2) theta1dot^2`` with ``b = m2l2 L1 / I2``: the input
  couples with ``-cos theta2``, the opposite sign to the cart's.

Nothing here depends on a plant's name: the link is asked of the plant,
:meth:`~dmdl.plants.base.Plant.vertical_link` (the indices of its angle and rate, ``w0^2``, the
names of its upright and hanging equilibria; None for a plant without one), so the laws serve any
plant that has one.  The sign of the coupling is read off the linearisation at the bottom,
``b4 = B[rate]`` at ``down`` (cart: ``cos(pi) = -1``; rotary: ``-b cos(pi) = +b``), so that
``dE/dt = -sign(b4_down) |.| u theta2dot cos theta2`` for both.
"""

from __future__ import annotations

__all__ = ["link_energy", "vertical_link", "SwingUpPulse", "EnergyControl", "VERTICAL_LINK", "SWINGUP", "ENERGY"]

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.control.base import BatchController, Controller
from dmdl.control.library import ControllerSpec, Design, DesignRequest, ParamSpec, PlantRule, at_point
from dmdl.errors import ParameterError, ShapeError
from dmdl.errors import positive as _positive
from dmdl.plants.base import Plant, VerticalLink, wrap_angle


def _link_problem(plant: Plant) -> str | None:
    """Why ``plant`` has no vertical link the swing-up can drive, in words, or None."""
    link = plant.vertical_link()
    n = plant.n_states
    if link is None:
        try:
            default = type(plant)()
        except Exception:  # noqa: BLE001 - a model that cannot be built without arguments
            default = None
        if default is not None and default.vertical_link() is not None:
            changed = [f"{k} = {v:g}" for k, v in plant.params.items() if default.params.get(k) != v]
            return (f"{plant.name} with {', '.join(changed) or 'these parameters'} has no vertical link that "
                    "hangs down (its Plant.vertical_link() is None)")
        return f"{plant.name} has no single vertical link (its Plant.vertical_link() is None)"
    if not isinstance(link, VerticalLink) or not (0 <= link.angle < n and 0 <= link.rate < n) \
            or link.angle == link.rate or plant.n_inputs != 1:
        return (f"{plant.name}.vertical_link() gives {link!r}: expected a VerticalLink whose angle and rate are two "
                f"of its {n} states, on a plant with one input")
    if not (math.isfinite(float(link.w0sq)) and link.w0sq > 0):
        return f"the vertical link of {plant.name} has w0^2 = {link.w0sq:g}: expected w0^2 > 0 (a link that hangs down)"
    for name in (link.up, link.down):
        if name not in plant.equilibria:
            return f"the vertical link of {plant.name} names the equilibrium {name!r}, which the plant does not have"
    return None


def vertical_link(plant: object) -> VerticalLink:
    """The plant's single vertical link (:meth:`~dmdl.plants.base.Plant.vertical_link`), checked.

    It is what the swing-up laws and the link energy (4.35) act on: the indices of the link's
    angle (0 upright, pi hanging) and rate, ``w0^2`` (the time normalisation), and the names of
    the upright and hanging equilibria.

    Raises
    ------
    ParameterError
        ``wrong-plant`` for a plant without such a link (``vertical_link()`` is None, or its link
        is malformed); a plain ``bad-parameter`` for an object that is not a plant.
    """
    if not isinstance(plant, Plant):
        raise ParameterError(f"swing-up: expected a Plant (dmdl.plants.load(...)), got {type(plant).__name__}")
    problem = _link_problem(plant)
    if problem is not None:
        raise ParameterError(f"swing-up (4.35) drives a single vertical link: {problem}", code="wrong-plant")
    link = plant.vertical_link()
    assert link is not None  # _link_problem said so
    return link


#: the plants the swing-up laws serve: those with a single vertical link (asked of the plant)
VERTICAL_LINK = PlantRule(
    "plants with a single vertical link (`Plant.vertical_link()`)",
    lambda plant: _link_problem(plant) is None,
    reason=lambda controller, plant: f"{controller} swings up a single vertical link (4.35): {_link_problem(plant)}",
)


def link_energy(plant: Plant) -> Callable[[ArrayLike], NDArray[np.float64] | float]:
    """The normalised energy ``E(x)`` of the plant's vertical link, (4.35) with its square restored.

    ``E = (1/2) (rate / w0)^2 + cos(angle)`` for the link of :func:`vertical_link` (time scaled
    by ``w0``): ``w0 = 1`` for ``cart_pendulum`` (3.19), already normalised, and
    ``w0^2 = m2l2 g / I2`` for ``rotary_pendulum`` (3.16), so that ``E = 1`` upright at rest and
    ``E = -1`` hanging at rest for both.

    Returns
    -------
    energy : callable
        ``energy(x)`` for ``x`` of shape ``(n,)`` (returns a float) or ``(N, n)`` (returns ``(N,)``).

    Raises
    ------
    ParameterError
        ``wrong-plant`` for a plant without a single vertical link (``Plant.vertical_link()`` is
        None: the damped pendulum, the double pendulums, a rotary pendulum whose parameters give
        ``m2l2 g / I2 <= 0``).
    """
    link = vertical_link(plant)
    inv_w0sq = 1.0 / float(link.w0sq)
    n, ia, ir = plant.n_states, link.angle, link.rate

    def energy(x: ArrayLike) -> NDArray[np.float64] | float:
        xa = np.asarray(x, dtype=float)
        if xa.shape == (n,):
            # one state (the controller's hot path): scalar math, no array temporaries
            w = float(xa[ir])
            return 0.5 * inv_w0sq * w * w + math.cos(float(xa[ia]))
        if xa.shape[-1:] != (n,) or xa.ndim not in (1, 2):
            raise ShapeError(f"link energy of {plant.name}: expected x of shape ({n},) or (N, {n}), got {xa.shape}")
        e = 0.5 * inv_w0sq * xa[..., ir] ** 2 + np.cos(xa[..., ia])
        return float(e) if xa.ndim == 1 else e

    energy.__doc__ = f"Normalised link energy (4.35) of {plant.name}: 1 up at rest, -1 down at rest."
    return energy


def _coupling_sign(plant: Plant, link: VerticalLink) -> float:
    """``sign(b4)`` at the bottom, ``b4 = B[rate]`` at the link's hanging equilibrium: -1 for the
    cart (``cos pi``), +1 for the rotary (``-b cos pi``)."""
    _, B = plant.linearize(link.down)
    b4 = float(B[link.rate, 0])
    if b4 == 0.0:
        raise ParameterError(
            f"swing-up of {plant.name}: the input does not reach the vertical link at the bottom (b4 = 0)"
        )
    return math.copysign(1.0, b4)


def _check_delta(delta: object) -> float:
    d = _positive("delta", delta)
    if d >= 1.0:
        raise ParameterError(f"delta: expected 0 < delta < 1 (the band 1 - delta <= E <= 1 + delta), got {d}")
    return d


def _check_state(name: str, x: NDArray, n: int) -> NDArray:
    if x.shape != (n,):
        raise ShapeError(f"{name}: expected x of shape ({n},), got {x.shape}")
    if not all(map(math.isfinite, x.tolist())):
        raise ParameterError(f"{name}: expected a finite state, got {x.tolist()}")
    return x


class SwingUpPulse(Controller):
    """The bounded pulse swing-up of Lemma 4.2.1 and Thm 4.2.1, sampled.

    At each pass of the link through the bottom (``theta2`` crossing ``pi``) with velocity ``d``,
    the law applies ``u = s u_max`` for ``h`` and then ``-s u_max`` for the same time, with
    ``s = sign(d) sign(b4_down)`` (the first half accelerates the link along its motion): for the
    cart (``b4_down = cos pi = -1``) and ``d > 0`` this is the ``-1`` then ``+1`` of Lemma 4.2.1;
    the rotary pendulum, which couples with ``-cos theta2`` (``b4_down = +b``), gets the opposite
    signs.  Each pair adds ``h^3 d (d^2 + 1) + O(h^4)`` to ``E`` in normalised
    units (Lemma 4.2.1) and returns ``theta1dot`` to where it was.

    Phases (Thm 4.2.1):

    * ``pump`` while ``E < 1 - delta`` (Case 1); from rest exactly at the bottom no crossing
      occurs, so a pair is applied at once (the kick of Remark 4.2.1, gain ``h^4 / 2``);
    * ``coast`` (``u = 0``) while ``1 - delta <= E <= 1 + delta``: energy is conserved and the
      link flows to the top, where the stabilising mode takes over (its guard is the executor's);
    * ``brake`` while ``E > 1 + delta`` (Case 2): the flipped pair at bottom passes removes energy.

    Sampling: the executor calls the law once per control sample.  A pulse half lasts from the
    sample that starts it to the first sample at least ``h`` later, and the second half lasts
    exactly as long as the first did (timed on the samples), so that ``theta1dot`` returns to
    its value before the pair even when ``h`` is a few sample periods.  A pair in progress always
    completes, whatever the energy does meanwhile.

    Half-width: far from the band every pair has the half-width ``h``; near it, the half-width
    is the one whose Lemma 4.2.1 prediction ``kappa h^3 d (d^2 + 1)`` (normalised units, pulse
    height ``kappa = |b4_down| u_max / w0^2``) lands ``E`` at 1, rounded to the nearest whole
    sample (at least one).  This is Thm 4.2.1's "by reducing h"; without it a pair of the full
    ``h`` jumps over a narrow band and the sequence alternates between pump and brake.

    Departures from the printed thesis (see ``departures``): Case 2 brakes at bottom passes only,
    and the half-width shrinks as above.

    Parameters
    ----------
    plant : Plant
        A plant with a single vertical link (:func:`vertical_link`): ``cart_pendulum``,
        ``rotary_pendulum``.
    u_max : float, optional
        Pulse height; defaults to the plant's bound.
    h : float
        Pulse half-width in seconds of plant time (normalised time for the cart).
    delta : float
        Half-width of the target energy band around ``E = 1``, ``0 < delta < 1``.
    """

    phases = ("pump", "coast", "brake")
    departures: tuple[str, ...] = (
        "Case 2 brakes at bottom passes only: at a top pass the pair's gain is h^3 d (d^2 - 1) + O(h^4) "
        "(derived like Lemma 4.2.1), whose sign changes at d = 1, so 'the same flipped control' at the "
        "top would add energy for slow passes",
        "near the band the half-width is chosen from Lemma 4.2.1's prediction to land E at 1, and a "
        "pair that still jumps over the whole band halves the cap h from then on ('by reducing h', "
        "Thm 4.2.1), so the sequence cannot alternate between pump and brake forever",
    )

    def __init__(self, plant: Plant, u_max: float | None = None, h: float = 0.1, delta: float = 0.02) -> None:
        super().__init__(1)
        self.link = vertical_link(plant)
        self.plant = plant
        self._n, self._angle, self._rate = plant.n_states, self.link.angle, self.link.rate
        self.u_max = _positive("u_max", plant.u_max[0] if u_max is None else u_max)
        self.h = _positive("h", h)
        self.delta = _check_delta(delta)
        self.energy = link_energy(plant)
        self._sigma = _coupling_sign(plant, self.link)
        self._w0 = math.sqrt(self.link.w0sq)
        _, B = plant.linearize(self.link.down)
        # The pulse height in normalised units: theta2'' = sin theta2 - kappa s (time w0 t).
        self._kappa = abs(float(B[self._rate, 0])) * self.u_max / self._w0**2
        self._clear()

    # -- state ---------------------------------------------------------------------------

    def _clear(self) -> None:
        self._h_eff = self.h
        self._prev_phi: float | None = None  # wrapped theta2 - pi at the previous sample
        self._pulse_sign = 0.0  # sign of the first half of the pair in progress, 0 if none
        self._width = self.h  # half-width of the pair in progress
        self._t_prev: float | None = None
        self._dt = 0.0  # the last sample period seen (0 until two samples have come)
        self._t_start = 0.0
        self._t_switch: float | None = None
        self._e_before = 0.0
        self.pulses = 0  #: pairs applied since reset (for logs and tests)

    def _reset(self, x: NDArray) -> None:
        self._clear()
        _check_state("SwingUpPulse", x, self._n)
        self._update_phase(float(self.energy(x)))

    # -- law -----------------------------------------------------------------------------

    def _band_phase(self, e: float) -> tuple[str, str]:
        lo, hi = 1.0 - self.delta, 1.0 + self.delta
        if e < lo:
            return "pump", f"E = {e:.3f} < 1 - delta = {lo:.3f}"
        if e > hi:
            return "brake", f"E = {e:.3f} > 1 + delta = {hi:.3f}"
        return "coast", f"E = {e:.3f} in [1 - delta, 1 + delta] = [{lo:.3f}, {hi:.3f}]"

    def _update_phase(self, e: float) -> None:
        phase, reason = self._band_phase(e)
        if phase != self.phase or not self.phase_reason:
            self.phase, self.phase_reason = phase, reason

    def _pulse_value(self, t: float) -> float | None:
        """The input of the pair in progress at time ``t``, or None once it has ended."""
        tol = 1e-9 * max(1.0, abs(t))
        if self._t_switch is None:
            # The first half ends on the sample nearest to its width (at least one sample): rounding
            # up instead would make short pairs up to (1 + 1/2)^3 times too strong.
            if t <= self._t_start or t - self._t_start < self._width - 0.5 * self._dt - tol:
                return self._pulse_sign * self.u_max
            self._t_switch = t  # the first half ends on this sample; the second lasts as long
        if t - self._t_switch < (self._t_switch - self._t_start) - tol:
            return -self._pulse_sign * self.u_max
        return None

    def _half_width(self, e: float, d: float) -> float:
        """The half-width for a pair at a bottom pass with velocity ``d`` and energy ``e``.

        Lemma 4.2.1 in normalised units (time ``w0 t``, velocity ``d / w0``, height ``kappa``):
        a pair changes the energy by ``kappa h^3 d (d^2 + 1) + O(h^4)``.  The half-width is the
        one whose predicted change takes ``E`` to the centre of the band, capped at the current
        ``h``: far from the band this is ``h`` itself, near it the last pairs shrink (Thm 4.2.1:
        "by reducing h") so that they land in the band rather than jump over it.
        """
        dn = abs(d) / self._w0
        rate = self._kappa * dn * (dn * dn + 1.0)
        if rate <= 0.0:
            return self._h_eff
        return min(self._h_eff, (abs(1.0 - e) / rate) ** (1.0 / 3.0) / self._w0)

    def _start_pulse(self, t: float, sign: float, e: float, width: float | None = None) -> float:
        self._pulse_sign = sign
        self._width = self._h_eff if width is None else width
        self._t_start = t
        self._t_switch = None
        self._e_before = e
        self.pulses += 1
        return sign * self.u_max

    def _end_pulse(self, e: float) -> None:
        lo, hi = 1.0 - self.delta, 1.0 + self.delta
        if (self._e_before < lo and e > hi) or (self._e_before > hi and e < lo):
            self._h_eff *= 0.5
        self._pulse_sign = 0.0

    def _u(self, t: float, x: NDArray) -> NDArray:
        _check_state("SwingUpPulse", x, self._n)
        if self._t_prev is not None and t > self._t_prev:
            self._dt = t - self._t_prev  # the sample period, as the executor runs it
        self._t_prev = t
        below = float(x[self._angle]) - math.pi
        phi = (below + math.pi) % (2.0 * math.pi) - math.pi  # 0 at the bottom: wrap_angle, as a float
        prev, self._prev_phi = self._prev_phi, phi
        if self._pulse_sign:
            u = self._pulse_value(t)
            if u is not None:
                return np.array([u])
            e = float(self.energy(x))
            self._end_pulse(e)
        else:
            e = float(self.energy(x))
        self._update_phase(e)
        if self.phase == "coast":
            return np.zeros(1)
        d = float(x[self._rate])
        # A bottom pass: phi changes sign between samples without going round the top.
        crossed = prev is not None and (prev * phi < 0.0 or (phi == 0.0 and prev != 0.0)) and abs(phi - prev) < np.pi
        # Lemma 4.2.1: the first half accelerates the link along its motion (pump) or against it (brake).
        along = self._sigma * (1.0 if d >= 0.0 else -1.0)
        if crossed:
            sign = along if self.phase == "pump" else -along
            return np.array([self._start_pulse(t, sign, e, self._half_width(e, d))])
        if self.phase == "pump" and e + 1.0 <= 1e-12:
            # At rest at the bottom nothing crosses: kick (Remark 4.2.1, either sign gains h^4/2).
            return np.array([self._start_pulse(t, along, e)])
        return np.zeros(1)


    def batch(self, size: int) -> BatchController | None:
        return _BatchSwingUp(self, size) if type(self) is SwingUpPulse else None


class _BatchSwingUp(BatchController):
    """:class:`SwingUpPulse` on a batch: the same memory, one array per field, and the same
    law, each branch of :meth:`SwingUpPulse._u` a mask (the comments name the scalar lines)."""

    phases = SwingUpPulse.phases

    def __init__(self, law: SwingUpPulse, size: int) -> None:
        super().__init__(size, 1)
        self.law = law
        self.u_max, self.h, self.delta = law.u_max, law.h, law.delta
        self._angle, self._rate = law._angle, law._rate
        self._sigma, self._w0, self._kappa = law._sigma, law._w0, law._kappa
        self._inv_w0sq = 1.0 / float(law.link.w0sq)
        z = np.zeros(size)
        self.h_eff, self.prev_phi, self.pulse_sign = z + law.h, z + np.nan, z.copy()
        self.width, self.t_prev, self.dt = z + law.h, z + np.nan, z.copy()
        self.t_start, self.t_switch, self.e_before = z.copy(), z + np.nan, z.copy()
        self.energy = z.copy()  # the E of each copy's last phase decision, for its reason

    def _e(self, X: NDArray) -> NDArray:
        w = X[:, self._rate]
        return 0.5 * self._inv_w0sq * w * w + np.cos(X[:, self._angle])

    def _band(self, e: NDArray) -> NDArray:
        lo, hi = 1.0 - self.delta, 1.0 + self.delta
        return np.where(e < lo, 0, np.where(e > hi, 2, 1))

    def phase_reason(self, row: int) -> str:
        return self.law._band_phase(float(self.energy[row]))[1]

    def _reset(self, rows: NDArray, X: NDArray) -> None:
        h = self.h
        self.h_eff[rows], self.prev_phi[rows], self.pulse_sign[rows] = h, np.nan, 0.0
        self.width[rows], self.t_prev[rows], self.dt[rows] = h, np.nan, 0.0
        self.t_start[rows], self.t_switch[rows], self.e_before[rows] = 0.0, np.nan, 0.0
        e = self._e(X)
        self.phase[rows], self.energy[rows] = self._band(e), e

    def __call__(self, rows: NDArray, t_abs: float, X: NDArray) -> NDArray:
        t = t_abs - self.t0[rows]
        u = np.zeros(len(rows))
        # the sample period, as the executor runs it
        tp = self.t_prev[rows]
        dt = self.dt[rows]
        with np.errstate(invalid="ignore"):
            newer = ~np.isnan(tp) & (t > tp)
        dt = np.where(newer, t - tp, dt)
        self.dt[rows], self.t_prev[rows] = dt, t
        below = X[:, self._angle] - math.pi
        phi = (below + math.pi) % (2.0 * math.pi) - math.pi
        prev = self.prev_phi[rows]
        self.prev_phi[rows] = phi
        e = self._e(X)
        sign = self.pulse_sign[rows]
        in_pulse = sign != 0
        done = np.zeros(len(rows), bool)  # rows whose input is decided
        if in_pulse.any():
            # _pulse_value: the pair in progress
            ts, tsw, wd = self.t_start[rows], self.t_switch[rows], self.width[rows]
            tol = 1e-9 * np.maximum(1.0, np.abs(t))
            first = in_pulse & np.isnan(tsw)
            with np.errstate(invalid="ignore"):
                still_first = first & ((t <= ts) | (t - ts < wd - 0.5 * dt - tol))
            u = np.where(still_first, sign * self.u_max, u)
            done |= still_first
            switching = first & ~still_first
            tsw = np.where(switching, t, tsw)
            self.t_switch[rows] = tsw
            with np.errstate(invalid="ignore"):
                second = in_pulse & ~done & (t - tsw < (tsw - ts) - tol)
            u = np.where(second, -sign * self.u_max, u)
            done |= second
            ended = in_pulse & ~done
            if ended.any():  # _end_pulse
                lo, hi = 1.0 - self.delta, 1.0 + self.delta
                eb = self.e_before[rows]
                jumped = ended & (((eb < lo) & (e > hi)) | ((eb > hi) & (e < lo)))
                self.h_eff[rows] = np.where(jumped, self.h_eff[rows] * 0.5, self.h_eff[rows])
                sign = np.where(ended, 0.0, sign)
                self.pulse_sign[rows] = sign
        free = ~done
        # _update_phase (a row whose pair goes on keeps its phase: the scalar law returns first)
        band = self._band(e)
        ph = self.phase[rows]
        changed = free & (band != ph)
        if changed.any():
            ph = np.where(changed, band, ph)
            self.phase[rows] = ph
            self.energy[rows[changed]] = e[changed]
        active = free & (ph != 1)  # coast: u = 0
        if active.any():
            d = X[:, self._rate]
            with np.errstate(invalid="ignore"):
                crossed = (~np.isnan(prev) & ((prev * phi < 0.0) | ((phi == 0.0) & (prev != 0.0)))
                           & (np.abs(phi - prev) < np.pi))
            along = self._sigma * np.where(d >= 0.0, 1.0, -1.0)
            start = active & crossed
            kick = active & ~crossed & (ph == 0) & (e + 1.0 <= 1e-12)
            if start.any() or kick.any():
                pump = ph == 0
                sgn = np.where(start, np.where(pump, along, -along), along)
                # _half_width for a pass, the current h for a kick
                dn = np.abs(d) / self._w0
                rate = self._kappa * dn * (dn * dn + 1.0)
                he = self.h_eff[rows]
                with np.errstate(divide="ignore", invalid="ignore"):
                    shrunk = np.minimum(he, (np.abs(1.0 - e) / rate) ** (1.0 / 3.0) / self._w0)
                width = np.where(start & (rate > 0.0), shrunk, he)
                go = start | kick
                idx = rows[go]
                self.pulse_sign[idx] = sgn[go]
                self.width[idx] = width[go]
                self.t_start[idx] = t[go]
                self.t_switch[idx] = np.nan
                self.e_before[idx] = e[go]
                u = np.where(go, sgn * self.u_max, u)
        return u[:, None]


class EnergyControl(Controller):
    """Astrom-Furuta energy control ``u = sat(k s (E - E0) theta2dot cos theta2)`` (Section 4.2).

    With the coupling of (4.36), ``dE/dt = c u theta2dot cos theta2`` where ``c = 1`` for the cart
    and ``c = -b / w0^2 < 0`` for the rotary pendulum (plant time; ``theta1dot = 0``), the sign
    ``s = -sign(c) = sign(b4_down)`` (-1 for the cart, +1 for the rotary) gives
    ``dE/dt = -k |c| (E - E0) (theta2dot cos theta2)^2 <= 0`` times ``(E - E0)``: the energy error
    never grows while unsaturated, and saturation keeps the sign.  ``E`` is the normalised link
    energy of :func:`link_energy`; ``theta2dot`` is in plant units.

    Phases: ``pump`` while ``|E - E0| >= delta``, ``coast`` (``u = 0``) once ``|E - E0| < delta``.
    Hanging exactly at rest is an equilibrium of the law (``theta2dot = 0``), so there a single
    pulse pair of half-width ``kick`` is applied first, as the pulse law does (Remark 4.2.1).

    Unlike the pulse pairs, the law leaves ``theta1dot != 0``: the arm drifts while coasting
    and, on the rotary model, its ``theta1dot^2`` term keeps moving ``E``.  The optional ``arm``
    term (a departure, off by default) subtracts ``k_theta1 theta1 + k_theta1dot theta1dot``
    while pumping, which brings the arm nearly to rest by the time the coast starts; with it the
    coast reaches the catch region of an LQR at the top (see tests/test_swingup.py).

    Parameters
    ----------
    plant : Plant
        A plant with a single vertical link (:func:`vertical_link`): ``cart_pendulum``,
        ``rotary_pendulum``.
    k : float
        Gain (> 0); large values make the law bang-bang, the fastest pumping under the bound.
    u_max : float, optional
        Saturation; defaults to the plant's bound.
    E0 : float
        Target energy; 1 is the upright position.
    delta : float
        Coast once ``|E - E0| < delta``.
    kick : float
        Half-width (s) of the pulse pair that starts the motion from rest at the bottom.
    arm : (float, float)
        ``(k_theta1, k_theta1dot) >= 0``, the weak arm term used while pumping; ``(0, 0)`` is the
        plain Astrom-Furuta law.  It acts on the first two states, the base of (3.16)/(3.19)
        (the arm's angle and rate, the cart's position and speed), so it needs a plant whose
        vertical link is not among them.
    """

    phases = ("pump", "coast")
    departures: tuple[str, ...] = (
        "optional arm term -k_theta1 theta1 - k_theta1dot theta1dot added while pumping (off by default)",
        "from rest exactly at the bottom a kick pair of half-width `kick` starts the motion",
    )

    def __init__(
        self,
        plant: Plant,
        k: float = 10.0,
        u_max: float | None = None,
        E0: float = 1.0,
        delta: float = 0.02,
        kick: float = 0.05,
        arm: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        super().__init__(1)
        self.link = vertical_link(plant)
        self.plant = plant
        self._n, self._angle, self._rate = plant.n_states, self.link.angle, self.link.rate
        self.k = _positive("k", k)
        self.u_max = _positive("u_max", plant.u_max[0] if u_max is None else u_max)
        try:
            self.E0 = float(E0)
        except (TypeError, ValueError):
            raise ParameterError(f"E0: expected a real number, got {E0!r}") from None
        if not math.isfinite(self.E0) or self.E0 < -1.0:
            raise ParameterError(f"E0: expected a finite energy >= -1 (the bottom), got {self.E0}")
        self.delta = _positive("delta", delta)
        self.kick = _positive("kick", kick)
        try:
            kp, kd = (float(a) for a in arm)
        except (TypeError, ValueError):
            raise ParameterError(f"arm: expected two gains (k_theta1, k_theta1dot), got {arm!r}") from None
        if not (math.isfinite(kp) and math.isfinite(kd)) or kp < 0 or kd < 0:
            raise ParameterError(f"arm: expected finite gains >= 0, got {(kp, kd)}")
        if (kp or kd) and {0, 1} & {self._angle, self._rate}:
            raise ParameterError(f"arm: the arm term acts on the states 0 and 1, which are the vertical link of "
                                 f"{plant.name}: leave it at (0, 0)")
        self.arm = (kp, kd)
        self.energy = link_energy(plant)
        self._sigma = _coupling_sign(plant, self.link)
        self._kick_start: float | None = None
        self._kick_switch: float | None = None

    def _reset(self, x: NDArray) -> None:
        _check_state("EnergyControl", x, self._n)
        self._kick_start = self._kick_switch = None
        self._update_phase(float(self.energy(x)))

    def _update_phase(self, e: float) -> None:
        if abs(e - self.E0) < self.delta:
            phase, reason = "coast", f"|E - E0| = {abs(e - self.E0):.3f} < delta = {self.delta:.3f}"
        else:
            phase, reason = "pump", f"|E - E0| = {abs(e - self.E0):.3f} >= delta = {self.delta:.3f}"
        if phase != self.phase or not self.phase_reason:
            self.phase, self.phase_reason = phase, reason

    def _kick_value(self, t: float) -> float | None:
        assert self._kick_start is not None
        tol = 1e-9 * max(1.0, abs(t))
        if self._kick_switch is None:
            if t - self._kick_start < self.kick - tol:
                return self.u_max
            self._kick_switch = t
        if t - self._kick_switch < (self._kick_switch - self._kick_start) - tol:
            return -self.u_max
        return None

    def _u(self, t: float, x: NDArray) -> NDArray:
        _check_state("EnergyControl", x, self._n)
        if self._kick_start is not None:
            u = self._kick_value(t)
            if u is not None:
                return np.array([u])
        e = float(self.energy(x))
        self._update_phase(e)
        if self.phase == "coast":
            return np.zeros(1)
        if self._kick_start is None and e + 1.0 <= 1e-12:
            self._kick_start, self._kick_switch = t, None
            return np.array([self.u_max])
        v = self._sigma * self.k * (e - self.E0) * x[self._rate] * math.cos(x[self._angle])
        # The arm term (a departure, off by default): keeps theta1 from drifting while pumping.
        v -= self.arm[0] * float(wrap_angle(x[0])) + self.arm[1] * x[1]
        return np.array([min(self.u_max, max(-self.u_max, v))])


# -- the controllers swingup and energy of a script (declared for dmdl.control.library) ---------


def _pumps_up(req: DesignRequest) -> str | None:
    """The swing-up laws pump the link's energy (4.35) from below to E = 1, the upright at
    rest: a move must start below the upright and end at it (the link's ``up``)."""
    if req.kind != "move":
        return None
    link = vertical_link(req.plant)
    energy = link_energy(req.plant)
    e_src, e_tgt = float(energy(req.source)), float(energy(req.target))
    if not abs(e_tgt - 1.0) <= 1e-6 or not at_point(req.plant, req.target, link.up):
        return (f"it pumps the link up to the upright (energy E = 1): its move must end at {link.up}, "
                f"not at a point of energy E = {e_tgt:.3g}")
    if not e_src < 1.0 - 1e-6:
        return "it pumps energy into a link below the upright: its move cannot start at the upright"
    return None


def _build_swingup(req: DesignRequest) -> Design:
    u_max = req.scalar_bound()
    h, delta = float(req.params["h"]), float(req.params["delta"])
    height = u_max if req.params.get("u") is None else min(float(req.params["u"]), u_max)
    SwingUpPulse(req.plant, height, h, delta)  # validate now: errors belong to the check
    return Design(make=lambda: SwingUpPulse(req.plant, height, h, delta), info={"h": h, "delta": delta})


def _build_energy(req: DesignRequest) -> Design:
    u_max = req.scalar_bound()
    k, delta = float(req.params["k"]), float(req.params["delta"])
    EnergyControl(req.plant, k, u_max, delta=delta)
    return Design(make=lambda: EnergyControl(req.plant, k, u_max, delta=delta), info={"k": k})


_PUMP_MOVES = "move from a point below the upright (down) to up"

SWINGUP = ControllerSpec(
    "swingup", frozenset({"move"}),
    {"h": ParamSpec("time", 0.1, "pulse half-width (Lemma 4.2.1)"),
     "delta": ParamSpec("number", 0.02, "energy band 1 - delta <= E <= 1 + delta (Thm 4.2.1)"),
     "u": ParamSpec("number", None, "pulse height (default: the input bound)")},
    _build_swingup, "bounded pulse swing-up: pump at bottom passes, coast, brake (Lemma 4.2.1, Thm 4.2.1)",
    plants=VERTICAL_LINK, moves=_PUMP_MOVES, serves=_pumps_up)

ENERGY = ControllerSpec(
    "energy", frozenset({"move"}),
    {"k": ParamSpec("number", 10.0, "energy gain"),
     "delta": ParamSpec("number", 0.02, "coast when abs(E - 1) < delta")},
    _build_energy, "Astrom-Furuta energy control u = sat(k (E - 1) theta2dot cos theta2)",
    plants=VERTICAL_LINK, moves=_PUMP_MOVES, serves=_pumps_up)
