"""Identification of the rotary pendulum's link from a free swing (``dmdl identify``).

With the arm still (``theta1dot = 0``, ``u = 0``) the corrected (3.16) of
:class:`~dmdl.plants.rotary.RotaryPendulum`, with the viscous joint friction ``mu2 theta2dot``
of (3.11) added, is the damped pendulum

    theta2ddot = w0^2 sin theta2 - c theta2dot,   w0^2 = m2l2 g / I2,   c = mu2 / I2,

or, with ``phi = theta2 - pi`` the link's angle from hanging,

    phiddot = -w0^2 sin phi - c phidot.

A free swing shows ``w0`` and ``c`` and nothing else: ``m2l2`` and ``I2`` enter only through
their ratio.  The thesis identifies its rigs this way (Section 3.3: "we measure the torque and the
natural frequency.  Then we can compute the moment of inertia by I = m l g / (2 pi f)^2"), so the
fitted plant keeps ``m2l2`` (the static moment, measured by weighing or from the script) and
``L1`` and sets ``I2 = m2l2 g / w0^2``.

The fit (:func:`fit_free_swing`) is nonlinear least squares of the model's own free swing
against the logged angle: a 0.5 rad swing is not small (its period is 1.6 % longer than
``2 pi / w0``), so a linear model would bias ``w0``.  Its parameters are ``w0``, ``c``, the
initial angle and rate, and an offset of the angle sensor (the hanging link reads ``pi + d``: a
calibration error as in the levelling of Section 3.2, Table 3.1).  The simulated swing and its
sensitivities to the parameters (the variational equations, so the Jacobian is exact rather than
a finite difference) are integrated by scipy's DOP853 at the logged times.  The starting point
is the linear estimate (:func:`linear_estimate`): the period from the crossings of the centre,
corrected for the amplitude by the pendulum's exact period ``4 K(sin^2(A/2)) / w0``, and the
damping from the logarithmic decrement of the turning points.

Uncertainty: the covariance ``s^2 (J^T J)^-1`` at the optimum, with ``s^2`` the residual variance
(``RSS / (n - 5)``), 1 sigma.  It assumes that the angle errors are independent, of one variance
and zero mean: white sensor noise (``dmdl run --noise``), and an encoder's or ADC's quantisation
while the link moves across many counts between samples (an error uniform within one count,
``q / sqrt(12)``, nearly independent from sample to sample).  Errors that are correlated in time
(unmodelled Coulomb friction, a trembling arm, a log whose times are late by varying amounts)
make it too small; the lag-1 autocorrelation of the residuals, reported with the fit, shows
them.  Only the angle is fitted: a rig's logged rate is the host's estimate from the angle
(:mod:`dmdl.io.velocity`), filtered and late, not a measurement.
"""

from __future__ import annotations

__all__ = [
    "IdentifyError",
    "FreeSwing",
    "LinearEstimate",
    "SwingFit",
    "free_swing",
    "linear_estimate",
    "simulate_swing",
    "fit_free_swing",
    "format_uncertain",
    "significant_decimals",
    "U_TOL",
    "ARM_TOL",
    "MIN_PERIODS",
    "MIN_SAMPLES",
]

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.errors import DmdlError

FloatArray = NDArray[np.float64]

U_TOL = 1e-3
"""Largest ``|u|`` (rad/s^2) of a free swing: the commanded arm acceleration must be zero.  Its
effect on the link, ``b |u|``, is then below 1e-4 of gravity's at a 0.5 rad swing on the thesis's
rig (``b = 1.41``, ``w0^2 sin 0.5 = 14.6``)."""

ARM_TOL = 0.02
"""Largest movement of the arm (rad, about 1 degree) during a free swing, beyond what the sensor's
noise explains: the arm's 0.5 s means may spread this much."""

MIN_PERIODS = 3.0
"""Fewest periods of swing that are fitted (10 or more are recommended: the uncertainty of
``w0`` falls as the 3/2 power of the number of periods)."""

MIN_SAMPLES = 20
"""Fewest samples that are fitted (at least 4 per period are needed besides)."""

_RTOL, _ATOL = 1e-10, 1e-12  # the simulated swing: far below any sensor's resolution


class IdentifyError(DmdlError, ValueError):
    """The log is not a free swing of the link that can be fitted; the message says why."""

    default_code = "not-a-free-swing"


@dataclass(frozen=True)
class FreeSwing:
    """The part of a log that is a free swing, ready to fit.

    Attributes
    ----------
    t : (n,) seconds from ``t0``.
    phi : (n,) the link's angle from hanging, ``theta2 - pi`` unwrapped (the sensor's reading:
        an offset of the sensor is fitted).
    t0 : the log's time of the first sample used (the release, or the log's first sample).
    skipped_before, skipped_after : samples of the log left out before the release (the link
        lifted and held by hand) and after the swing (the link caught, or decayed into noise).
    arm_motion : the spread of the arm's 0.5 s means over the swing, rad.
    """

    t: FloatArray
    phi: FloatArray
    t0: float
    skipped_before: int
    skipped_after: int
    arm_motion: float


@dataclass(frozen=True)
class LinearEstimate:
    """The linear estimate of a swing (the fit's start): see :func:`linear_estimate`."""

    w0: float
    c: float
    centre: float
    amplitude: float
    period: float
    periods: float
    crossings: FloatArray
    phi0: float
    v0: float


@dataclass(frozen=True)
class SwingFit:
    """The fitted free swing.

    ``w0`` (rad/s) and ``c`` (1/s) with their 1-sigma uncertainties; ``phi0``, ``v0`` the
    initial angle (from the sensor's zero, rad) and rate (rad/s) at ``t0`` of the swing;
    ``offset`` the sensor's reading of the hanging link minus pi (rad); ``cov`` the covariance
    of ``(w0, c, phi0, v0, offset)``; ``rms`` the residual's root mean square (rad); ``rho1`` its
    lag-1 autocorrelation; ``n`` the samples fitted; ``periods`` the swing's length in periods;
    ``amplitude`` the largest angle from hanging (rad); ``start`` the linear estimate.
    """

    w0: float
    w0_sigma: float
    c: float
    c_sigma: float
    phi0: float
    v0: float
    offset: float
    offset_sigma: float
    cov: FloatArray
    rms: float
    rho1: float
    n: int
    periods: float
    amplitude: float
    duration: float
    start: LinearEstimate
    swing: FreeSwing

    @property
    def f0_hz(self) -> float:
        """The natural frequency in Hz, ``w0 / 2 pi``."""
        return self.w0 / (2.0 * math.pi)

    @property
    def zeta(self) -> float:
        """The damping ratio ``c / (2 w0)``."""
        return self.c / (2.0 * self.w0)

    @property
    def zeta_sigma(self) -> float:
        """1 sigma of :attr:`zeta` (first order, with the covariance of ``w0`` and ``c``)."""
        g = np.array([-self.c / (2.0 * self.w0 ** 2), 1.0 / (2.0 * self.w0)])
        return float(math.sqrt(max(0.0, float(g @ self.cov[:2, :2] @ g))))

    def inertia(self, m2l2: float, g: float = 9.81) -> tuple[float, float]:
        """``I2 = m2l2 g / w0^2`` and its 1 sigma (``m2l2`` and ``g`` taken as exact), kg m^2."""
        i2 = m2l2 * g / self.w0 ** 2
        return i2, 2.0 * i2 * self.w0_sigma / self.w0

    def mu2(self, m2l2: float, g: float = 9.81) -> tuple[float, float]:
        """The joint friction ``mu2 = c I2`` of (3.11) and its 1 sigma, N m s."""
        i2, _ = self.inertia(m2l2, g)
        # mu2 = c m2l2 g / w0^2: first order in (w0, c)
        grad = np.array([-2.0 * self.c * i2 / self.w0, i2])
        return self.c * i2, float(math.sqrt(max(0.0, float(grad @ self.cov[:2, :2] @ grad))))


# -- the part of a log that is a free swing ------------------------------------------------------


def _block_means(t: FloatArray, y: FloatArray, width: float) -> FloatArray:
    """Means of ``y`` over consecutive time blocks ``width`` long, each at least half as full as
    the fullest (a last block of one sample would be as noisy as a sample)."""
    edges = np.arange(t[0], t[-1] + width, width)
    idx = np.searchsorted(t, edges)
    counts = np.diff(idx)
    full = 0.5 * float(np.max(counts)) if counts.size else 0.0
    out = [float(np.mean(y[a:b])) for a, b in zip(idx[:-1], idx[1:]) if b > a and b - a >= full]
    return np.asarray(out if out else [float(np.mean(y))])


def _noise_sigma(y: FloatArray) -> float:
    """The white-noise level of a sampled signal, from its second differences (which remove a
    smooth motion): a robust (median) estimate, ``std(d2) = sigma sqrt(6)``."""
    if y.size < 5:
        return 0.0
    d2 = np.diff(y, 2)
    mad = float(np.median(np.abs(d2 - np.median(d2))))
    return 1.4826 * mad / math.sqrt(6.0)


def _crossings(t: FloatArray, y: FloatArray, hysteresis: float) -> FloatArray:
    """Times at which ``y`` changes sign (linearly interpolated), ignoring excursions smaller than
    ``hysteresis`` (noise around zero)."""
    times: list[float] = []
    side = 0
    last = -1  # the last sample strictly on the current side
    for k in range(y.size):
        v = y[k]
        if side == 0:
            if abs(v) > hysteresis:
                side, last = (1 if v > 0 else -1), k
            continue
        if side * v > 0:
            last = k
        elif side * v < -hysteresis:
            # the crossing lies between the last sample on the old side and the next one
            i = last
            j = i + 1
            y0, y1 = y[i], y[j]
            frac = y0 / (y0 - y1) if y0 != y1 else 0.5
            times.append(float(t[i] + frac * (t[j] - t[i])))
            side, last = -side, k
    return np.asarray(times)


def _time_average(t: FloatArray, y: FloatArray, t0: float, t1: float) -> float:
    """The time average of ``y`` over the samples in ``[t0, t1]`` (trapezoids; numpy 1.26 has no
    ``np.trapezoid``)."""
    a, b = np.searchsorted(t, [t0, t1])
    ys, ts = y[a:b], t[a:b]
    if ys.size < 3:
        return float(np.median(y))
    return float(np.sum(0.5 * (ys[1:] + ys[:-1]) * np.diff(ts)) / (ts[-1] - ts[0]))


def _regular_run(cross: FloatArray) -> tuple[int, int, float]:
    """The longest run ``cross[first..last]`` of crossings whose intervals are within 40 % of
    half a period (returned): a free swing's are (its period changes with the
    amplitude by a few per cent); a hand's lift, hold or catch, or a swing decayed into noise,
    are not."""
    d = np.diff(cross)
    # half a period from whole periods: with the centre off, the half periods alternate long and
    # short, and their pairs do not
    half = float(np.median(d[:-1] + d[1:])) / 2.0 if d.size >= 2 else float(d[0])
    ok = (d > 0.6 * half) & (d < 1.4 * half)
    best, best_len, i = (0, 0), -1, 0
    while i < ok.size:
        if ok[i]:
            j = i
            while j + 1 < ok.size and ok[j + 1]:
                j += 1
            if j - i > best_len:
                best, best_len = (i, j + 1), j - i
            i = j + 1
        else:
            i += 1
    first, last = best
    if best_len < 0:
        return 0, 0, half
    run = d[first:last]
    return first, last, float(np.median(run[:-1] + run[1:])) / 2.0 if run.size >= 2 else float(run[0])


def free_swing(t: ArrayLike, theta2: ArrayLike, *, theta1: ArrayLike | None = None,
               u: ArrayLike | None = None) -> FreeSwing:
    """The free swing in a logged ``theta2(t)`` (with the arm's ``theta1`` and the input ``u``
    checked to be still), or :class:`IdentifyError` saying why the log is not one.

    Rejected: too few samples or times that do not increase; an input that is not zero
    (``|u| > U_TOL``: the arm was driven); an arm that moved (its 0.5 s means spread by more than
    ``ARM_TOL`` plus what its sensor noise explains); a link that went over the top (more than pi
    from hanging); a link that barely moves; fewer than :data:`MIN_PERIODS` periods.  The swing
    is the longest run of crossings of the centre half a period apart: a link lifted and held by
    hand before its release is left out (the swing starts about a quarter period, the release's
    fall to the centre, before the run's first crossing), and so is a catch after its last.
    """
    ta = np.asarray(t, dtype=float).ravel()
    th = np.asarray(theta2, dtype=float).ravel()
    if ta.shape != th.shape:
        raise IdentifyError(f"expected t and theta2 of one length, got {ta.size} and {th.size}")
    if ta.size < MIN_SAMPLES:
        raise IdentifyError(f"too few samples for a fit: {ta.size} (at least {MIN_SAMPLES}; "
                            "record 10 or more periods of the swing)")
    if not (np.all(np.isfinite(ta)) and np.all(np.isfinite(th))):
        bad = int(np.flatnonzero(~(np.isfinite(ta) & np.isfinite(th)))[0])
        raise IdentifyError(f"sample {bad + 1} (t = {ta[bad]:g} s) has no finite time or theta2: "
                            "a free swing needs the link's angle at every sample")
    if np.any(np.diff(ta) <= 0):
        k = int(np.flatnonzero(np.diff(ta) <= 0)[0]) + 1
        raise IdentifyError(f"the times do not increase at sample {k + 1} (t = {ta[k]:g} s after {ta[k - 1]:g} s)")
    if u is not None:
        ua = np.abs(np.asarray(u, dtype=float).reshape(ta.size, -1)).max(axis=1)
        if not np.all(ua <= U_TOL):
            k = int(np.flatnonzero(~(ua <= U_TOL))[0])
            raise IdentifyError(
                f"the arm was driven: |u| = {ua[k]:.3g} rad/s^2 at t = {ta[k]:.3f} s (a free swing needs "
                f"u = 0 throughout, |u| <= {U_TOL:g}; record it with scripts/identify.chor)")
    # the link from hanging, unwrapped, in the turn where the log starts
    phi = np.unwrap(th) - math.pi
    phi -= 2.0 * math.pi * round(float(np.median(phi)) / (2.0 * math.pi))
    top = np.flatnonzero(np.abs(phi) >= math.pi)
    if top.size:
        k = int(top[0])
        raise IdentifyError(
            f"the link went over the top at t = {ta[k]:.3f} s (theta2 = {th[k]:.3f}, {abs(phi[k]):.2f} rad from "
            "hanging): a free swing stays below upright; release it from about 0.5 rad")
    centre = float(np.median(phi))
    noise = _noise_sigma(phi)
    amp = float(np.max(np.abs(phi - centre)))
    if amp < max(0.01, 10.0 * noise):
        raise IdentifyError(
            f"the link barely moves (it stays within {amp:.3g} rad of {centre + math.pi:.3f}, sensor noise "
            f"about {noise:.2g} rad): lift it about 0.5 rad and let it go")
    h = max(3.0 * noise, 0.05 * amp)
    for _ in range(2):  # the median is off the centre when the link was held aside: refine it
        cross = _crossings(ta, phi - centre, h)
        if cross.size < 3:
            raise IdentifyError(f"too few periods: the link crosses its centre {cross.size} times "
                                f"(a fit needs at least {MIN_PERIODS:g} periods; record 10 or more)")
        first, last, half = _regular_run(cross)
        if last - first >= 2:
            centre = _time_average(ta, phi, float(cross[first]), float(cross[last]))
    dt = float(np.median(np.diff(ta)))
    # The swing is the longest run of crossings half a period apart.  Before it the link may have
    # been lifted and held by hand: from its release it falls to the centre in a quarter period
    # (a little more with damping), so the swing starts 5 % and one sample short of a quarter
    # period before the run's first crossing (a log that starts at the release loses at most its
    # first sample); after the run's last crossing it ends as late, or where the log ends.
    start_time = float(cross[first]) - 0.95 * half / 2.0 - dt
    k0 = int(np.searchsorted(ta, start_time)) if start_time > ta[0] else 0
    end_time = float(cross[last]) + 0.95 * half / 2.0 + dt
    k1 = int(np.searchsorted(ta, end_time, side="right")) if ta[-1] - cross[last] > 1.05 * half else ta.size
    ts, ps = ta[k0:k1], phi[k0:k1]
    arm_motion = 0.0
    if theta1 is not None:
        a = np.asarray(theta1, dtype=float).ravel()[k0:k1]
        if a.shape != ts.shape or not np.all(np.isfinite(a)):
            raise IdentifyError("the arm's angle theta1 is missing at some samples")
        width = 0.5
        means = _block_means(ts, a, width)
        per_block = max(1.0, width / float(np.median(np.diff(ts))))
        arm_motion = float(np.ptp(means))
        allowed = ARM_TOL + 8.0 * _noise_sigma(a) / math.sqrt(per_block)
        if arm_motion > allowed:
            k = int(np.argmax(np.abs(a - a[0])))
            raise IdentifyError(
                f"the arm moved: theta1 went from {a[0]:.4f} to {a[k]:.4f} rad (at t = {ts[k]:.3f} s; its "
                f"0.5 s means spread {arm_motion:.3g} rad, more than {allowed:.3g}): hold the arm still, u = 0")
    duration = float(ts[-1] - ts[0])
    periods = duration / (2.0 * half)
    if periods < MIN_PERIODS:
        raise IdentifyError(f"too few periods: {periods:.1f} of the swing after its release (at least "
                            f"{MIN_PERIODS:g}; record 10 or more)")
    if ts.size < MIN_SAMPLES or 2.0 * half / float(np.median(np.diff(ts))) < 4.0:
        raise IdentifyError(f"too few samples per period ({2 * half / float(np.median(np.diff(ts))):.1f}): "
                            "sample at least 4 times a period (the rig's rate)")
    return FreeSwing(t=ts - ts[0], phi=ps.copy(), t0=float(ts[0]), skipped_before=k0, skipped_after=ta.size - k1,
                     arm_motion=arm_motion)


# -- the linear estimate ---------------------------------------------------------------------------


def _period_factor(amplitude: float) -> float:
    """The exact pendulum's period over the small-swing one, ``(2/pi) K(sin^2(A/2))``."""
    from scipy.special import ellipk

    return float(2.0 / math.pi * ellipk(math.sin(amplitude / 2.0) ** 2))


def linear_estimate(swing: FreeSwing) -> LinearEstimate:
    """The start of the fit: centre, period, amplitude and damping of the swing, by linear means.

    The centre is refined to the mean over the whole half-periods; the period ``T`` is the
    least-squares slope of the crossing times against their count (times two); the damping is
    the logarithmic decrement, ``c = -2 d(ln A)/dt`` over the turning points' amplitudes ``A``
    (exact for a linear oscillator); ``w0`` follows from the damped frequency corrected for the
    amplitude: ``w0^2 = (2 pi F(A) / T)^2 + c^2 / 4``, ``F`` the exact pendulum's period factor.
    """
    t, phi = swing.t, swing.phi
    centre = float(np.median(phi))
    noise = _noise_sigma(phi)
    cross = np.zeros(0)
    for _ in range(2):
        amp0 = float(np.max(np.abs(phi - centre)))
        cross = _crossings(t, phi - centre, max(3.0 * noise, 0.05 * amp0))
        if cross.size >= 3:
            centre = _time_average(t, phi, float(cross[0]), float(cross[-1]))
    if cross.size < 3:
        raise IdentifyError(f"too few periods: the link crosses its centre {cross.size} times")
    k = np.arange(cross.size, dtype=float)
    half = float(np.polyfit(k, cross, 1)[0])
    period = 2.0 * half
    # turning points: the largest |phi - centre| between consecutive crossings
    edges = np.concatenate([[t[0]], cross, [t[-1]]])
    idx = np.searchsorted(t, edges)
    ta_, amps = [], []
    for i0, i1 in zip(idx[:-1], idx[1:]):
        if i1 - i0 >= 3:
            seg = np.abs(phi[i0:i1] - centre)
            m = int(np.argmax(seg))
            if 0 < m < seg.size - 1 or i0 == 0:  # a real turning point (or the release)
                ta_.append(float(t[i0 + m]))
                amps.append(float(seg[m]))
    amps_a, tt = np.asarray(amps), np.asarray(ta_)
    c = 0.0
    if amps_a.size >= 3 and np.all(amps_a > 0):
        c = float(-2.0 * np.polyfit(tt, np.log(amps_a), 1)[0])
    amplitude = float(np.exp(np.mean(np.log(amps_a)))) if amps_a.size else float(np.max(np.abs(phi - centre)))
    wd = 2.0 * math.pi * _period_factor(min(amplitude, 3.0)) / period
    w0 = math.sqrt(wd * wd + c * c / 4.0)
    # the initial rate: the slope of a quadratic through the first tenth of a period
    m = int(np.searchsorted(t, 0.1 * period)) + 1
    m = min(max(m, 3), t.size)
    deg = 2 if m >= 4 else 1
    coef = np.polyfit(t[:m], phi[:m] - centre, deg)
    v0 = float(np.polyval(np.polyder(coef), 0.0))
    phi0 = float(np.polyval(coef, 0.0))
    return LinearEstimate(w0=w0, c=c, centre=centre, amplitude=amplitude, period=period,
                          periods=float(t[-1] - t[0]) / period, crossings=cross, phi0=phi0, v0=v0)


# -- the nonlinear fit -------------------------------------------------------------------------------


def _rhs(_t: float, y: FloatArray, w0: float, c: float) -> FloatArray:
    """The swing ``phiddot = -w0^2 sin phi - c phidot`` and its sensitivities ``S = dy/dp`` to
    ``p = (w0, c, phi0, v0)``: ``S' = A S + df/dp``."""
    phi, v = y[0], y[1]
    s, co = math.sin(phi), math.cos(phi)
    S = y[2:].reshape(2, 4)
    dS = np.empty((2, 4))
    dS[0] = S[1]
    dS[1] = -w0 * w0 * co * S[0] - c * S[1]
    dS[1, 0] -= 2.0 * w0 * s
    dS[1, 1] -= v
    out = np.empty(10)
    out[0] = v
    out[1] = -w0 * w0 * s - c * v
    out[2:] = dS.ravel()
    return out


def simulate_swing(t: ArrayLike, w0: float, c: float, phi0: float, v0: float, *,
                   sensitivities: bool = False) -> FloatArray | tuple[FloatArray, FloatArray]:
    """The model's free swing ``phi(t)`` from ``(phi0, v0)`` at ``t[0]`` (DOP853,
    ``rtol = 1e-10``), and with ``sensitivities`` its derivatives ``(n, 4)`` with respect to
    ``(w0, c, phi0, v0)``."""
    from scipy.integrate import solve_ivp

    ta = np.asarray(t, dtype=float)
    y0 = np.zeros(10)
    y0[0], y0[1] = phi0, v0
    y0[2 + 2], y0[2 + 4 + 3] = 1.0, 1.0  # dphi/dphi0 = 1, dv/dv0 = 1 at the start
    if ta.size == 1:
        Y = y0[:, None]
    else:
        sol = solve_ivp(_rhs, (float(ta[0]), float(ta[-1])), y0, method="DOP853", t_eval=ta,
                        args=(w0, c), rtol=_RTOL, atol=_ATOL)
        if not sol.success or sol.y.shape[1] != ta.size:
            raise IdentifyError(f"the model's swing could not be integrated (w0 = {w0:g}, c = {c:g}): {sol.message}")
        Y = sol.y
    if sensitivities:
        return Y[0].copy(), Y[2:6].T.copy()
    return Y[0].copy()


def fit_free_swing(swing: FreeSwing) -> SwingFit:
    """Fit ``(w0, c, phi0, v0, offset)`` to the swing by nonlinear least squares (module
    docstring), from :func:`linear_estimate`; :class:`IdentifyError` if it does not converge."""
    from scipy.optimize import least_squares

    start = linear_estimate(swing)
    t, phi = swing.t, swing.phi
    cache: dict[bytes, tuple[FloatArray, FloatArray]] = {}

    def model(p: FloatArray) -> tuple[FloatArray, FloatArray]:
        key = p.tobytes()
        if key not in cache:
            cache.clear()
            y, S = simulate_swing(t, p[0], p[1], p[2], p[3], sensitivities=True)  # type: ignore[misc]
            J = np.empty((t.size, 5))
            J[:, :4] = S
            J[:, 4] = 1.0
            cache[key] = (y + p[4] - phi, J)
        return cache[key]

    p0 = np.array([start.w0, start.c, start.phi0, start.v0, start.centre])
    lower = np.array([1e-6, -np.inf, -math.pi, -np.inf, -math.pi])
    upper = np.array([np.inf, np.inf, math.pi, np.inf, math.pi])
    p0 = np.clip(p0, lower + 1e-9, upper - 1e-9)
    try:
        res = least_squares(lambda p: model(p)[0], p0, jac=lambda p: model(p)[1], bounds=(lower, upper),
                            method="trf", x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
    except IdentifyError:
        raise
    except (ValueError, FloatingPointError) as exc:
        raise IdentifyError(f"the fit failed: {exc}") from None
    if res.status <= 0:
        raise IdentifyError(f"the fit did not converge ({res.message}); is the log a free swing?")
    p = res.x
    r, J = model(p)
    n = t.size
    dof = max(1, n - p.size)
    s2 = float(r @ r) / dof
    # (J^T J)^-1 through the SVD: the offset and the initial state are well separated from
    # (w0, c) on a swing of several periods, but a near-singular J must not blow up silently
    _, sv, vt = np.linalg.svd(J, full_matrices=False)
    if sv[-1] <= sv[0] * 1e-12:
        raise IdentifyError("the swing does not determine the parameters (a singular fit): record a longer swing")
    cov = (vt.T / sv ** 2) @ vt * s2
    rms = math.sqrt(float(r @ r) / n)
    rc = r - r.mean()
    denom = float(rc @ rc)
    rho1 = float(rc[:-1] @ rc[1:]) / denom if denom > 0 else 0.0
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    half_period = math.pi * _period_factor(min(start.amplitude, 3.0)) / float(p[0])
    return SwingFit(
        w0=float(p[0]), w0_sigma=float(sig[0]), c=float(p[1]), c_sigma=float(sig[1]),
        phi0=float(p[2]), v0=float(p[3]), offset=float(p[4]), offset_sigma=float(sig[4]),
        cov=cov, rms=rms, rho1=rho1, n=n, periods=float(t[-1] - t[0]) / (2.0 * half_period),
        amplitude=float(np.max(np.abs(phi - p[4]))), duration=float(t[-1] - t[0]), start=start, swing=swing,
    )


# -- printing a value with its uncertainty --------------------------------------------------------------


def significant_decimals(value: float, sigma: float, *, max_significant: int = 6) -> int:
    """The decimals that show ``value`` to the second significant digit of its uncertainty
    ``sigma``, but with at most ``max_significant`` significant digits (a simulated log's
    uncertainty, 1e-9, justifies more than any rig; the catalogue's parameters have at most 4)."""
    cap = max_significant - 1 - (math.floor(math.log10(abs(value))) if value != 0 and math.isfinite(value) else 0)
    if sigma > 0 and math.isfinite(sigma):
        dec = 1 - math.floor(math.log10(sigma))
        return max(0, min(dec, cap))
    return max(0, cap)


def format_uncertain(value: float, sigma: float, *, max_significant: int = 6) -> str:
    """``"0.035012 +/- 0.000011"``: the value and its 1 sigma, to the uncertainty's second
    significant digit (:func:`significant_decimals`); below 1e-6, ``"5.52731 +/- 3.2e-10"``."""
    dec = significant_decimals(value, sigma, max_significant=max_significant)
    if sigma > 0 and (dec > 8 or round(sigma, dec) == 0):
        # a tiny uncertainty (a simulated log): no rows of zeros; the value's digits to the
        # uncertainty's second, at most max_significant
        lead = math.floor(math.log10(abs(value))) if value != 0 and math.isfinite(value) else 0
        digits = min(max(lead - math.floor(math.log10(sigma)) + 2, 1), max_significant)
        return f"{value:.{digits}g} +/- {sigma:.2g}"
    return f"{value:.{dec}f} +/- {sigma:.{dec}f}" if sigma > 0 else f"{value:.{dec}f}"
