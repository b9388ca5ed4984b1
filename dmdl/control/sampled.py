"""Holds as the executor runs them: sampled and held (zero-order hold), possibly a sample late.

Every hold of :mod:`dmdl.control.library` is designed in continuous time (Section 4.1's
Riccati law (4.4)-(4.5), Chapter 6's LQR), but the executor evaluates the law once per sample of
the script's ``rate`` and holds the input until the next sample, as the rigs do (the 60 Hz camera
of Section 3.1, the 50 Hz radio link of Section 3.2, whose "roughly 10 ms" latency Chapter 6
names among the difficulties).  A gain that stabilises ``A - B k`` can destabilise the sampled
loop: the rotary pendulum's balance LQR of ``scripts/swingup.chor`` does at 5 Hz.  This module
decides the sampled loop exactly, on the linearisation at the held point.

The sampled model
-----------------
Over one sample ``dt`` with the input held at ``u_k``, ``dx/dt = A x + B u`` gives exactly
(:func:`zoh`) ::

    x_{k+1} = Ad x_k + Bd u_k,   Ad = e^{A dt},   Bd = int_0^dt e^{A s} ds B.

The executor's law ``u_k = u_eq - k (x_k - x*) + v`` closes it to ``Phi = Ad - Bd k``.  With a
delay of ``d`` samples (the command computed at sample ``k`` reaches the plant at ``k + d``), the
state is augmented with the ``d`` commands in flight, ``z_k = [x_k; u_{k-d}; ...; u_{k-1}]``; for
``d = 1``, ``Phi = [[Ad, Bd], [-k, 0]]`` (:func:`sampled_loop`).

The margin
----------
The loop *passes* when its spectral radius ``rho`` satisfies ``rho <= rho_max(dt) =
exp(-SIGMA_MIN dt)``: the sampled loop must decay at least like ``e^{-SIGMA_MIN t}`` in continuous
time, ``SIGMA_MIN = 0.01 /s``.  That is a 100 s time constant, longer than any run of a hold in
the scripts: a loop slower than that does not hold anything within a run.  It is not a
performance requirement: the down-up hold of ``scripts/double_du.chor`` weights the arm by 0.01
and its slowest continuous pole is -0.0495 /s, which the margin must (and does, by a factor of
five) accept.  The margin is stated as an equivalent continuous decay rather than as a fixed ``rho <= 1 - eps``
because a fixed ``eps`` means a different decay at each rate: ``1 - 1e-3`` asks for 0.06 /s at
60 Hz but 1 /s at 1 kHz, which the scripts' own balance LQR (slowest pole -0.81 /s) fails, so a
faster rate would be refused where a slower one passes.  Stated as a decay, the margin is
the same at every rate, the verdict tends to the continuous one (``rho^(1/dt) -> e^{max Re eig(A
- Bk)}`` as ``dt -> 0``) and it is far above the rounding of the eigenvalues (about 1e-13 on
``rho``, i.e. 1e-9 /s at 10 kHz).  A continuous design slower than ``SIGMA_MIN`` passes at no rate.

Only the linearisation is decided here: the region of attraction ``L`` is still the continuous
one of Thm 4.1.2, which sampling shrinks by an amount this module does not bound.
"""

from __future__ import annotations

__all__ = [
    "SIGMA_MIN",
    "MAX_RATE_HZ",
    "SampledLoop",
    "DiscreteLQR",
    "rho_max",
    "zoh",
    "sampled_loop",
    "dlqr",
    "min_rate",
    "DLQR",
]

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.control.library import ControllerSpec, Design, DesignRequest, ParamSpec
from dmdl.control.lqr import (
    DEFAULT_TOL,
    _check_design,
    _numeric,
    _pair,
    _weights,
    input_weight,
    state_weight,
)
from dmdl.errors import ControlDesignError, ParameterError, ShapeError

FloatArray = NDArray[np.float64]

#: the least decay rate (1/s) the sampled loop must keep, as an equivalent continuous rate
SIGMA_MIN = 0.01
#: the highest rate :func:`min_rate` tries (Hz); the rigs' motor loops run at 8.3 kHz (Section 3.1)
MAX_RATE_HZ = 10_000.0


def rho_max(dt: float) -> float:
    """The largest spectral radius a loop sampled every ``dt`` seconds may have: ``exp(-SIGMA_MIN dt)``."""
    return math.exp(-SIGMA_MIN * dt)


def _dt(dt: float) -> float:
    try:
        v = float(dt)
    except (TypeError, ValueError):
        raise ParameterError(f"dt: expected a sample period > 0 in seconds, got {dt!r}", param="dt") from None
    if not (math.isfinite(v) and v > 0):
        raise ParameterError(f"dt: expected a finite sample period > 0 in seconds, got {v}", param="dt")
    return v


def _delay(delay: int) -> int:
    if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or delay < 0:
        raise ParameterError(f"delay: expected a whole number of samples >= 0, got {delay!r}", param="delay")
    return int(delay)


def _gain(k: ArrayLike, n: int, m: int) -> FloatArray:
    K = np.atleast_2d(_numeric("k", k))
    if K.shape != (m, n):
        raise ShapeError(f"k: expected a gain of shape ({m}, {n}) for u = -k x, got shape {K.shape}",
                         param="k")
    return K


def zoh(A: ArrayLike, B: ArrayLike, dt: float) -> tuple[FloatArray, FloatArray]:
    """The exact zero-order-hold discretisation of ``dx/dt = A x + B u`` over ``dt``.

    ``Ad = e^{A dt}`` and ``Bd = int_0^dt e^{A s} ds B`` are read off one matrix exponential,
    ``expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]`` (Van Loan's block method), which needs no
    inverse of ``A`` (singular for the free arm of the rotary pendulums).

    Parameters
    ----------
    A : (n, n) array
    B : (n,) or (n, m) array
    dt : float, the sample period in seconds, > 0

    Returns
    -------
    Ad : (n, n) array
    Bd : (n, m) array
    """
    A_, B_ = _pair(A, B)
    h = _dt(dt)
    n, m = B_.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A_
    M[:n, n:] = B_
    from dmdl.parser.loader import cached_arrays

    def expm() -> tuple[FloatArray]:
        import scipy.linalg  # only when not cached: dmdl's start-up does without scipy

        return (scipy.linalg.expm(M * h),)

    (E,) = cached_arrays("expm", expm, M, h)
    return np.ascontiguousarray(E[:n, :n]), np.ascontiguousarray(E[:n, n:])


@dataclass(frozen=True)
class SampledLoop:
    """The closed loop of ``u_k = -k x_{k-delay}`` on the zero-order-hold model.

    Attributes
    ----------
    Phi : (n + m delay, n + m delay) array, the closed-loop matrix on ``[x_k; u_{k-d}; ...; u_{k-1}]``
    rho : float, its spectral radius
    rho_max : float, the margin :func:`rho_max` at this period
    dt : float, the sample period (s)
    delay : int, the samples between computing a command and applying it
    """

    Phi: FloatArray
    rho: float
    rho_max: float
    dt: float
    delay: int

    @property
    def passes(self) -> bool:
        """True when ``rho <= rho_max``: the loop decays at least like ``e^{-SIGMA_MIN t}``."""
        return self.rho <= self.rho_max

    @property
    def decay(self) -> float:
        """The equivalent continuous decay rate ``ln(rho) / dt`` (1/s; < 0 when stable)."""
        return math.log(self.rho) / self.dt if self.rho > 0 else -math.inf

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.dt


def _loop_matrix(Ad: FloatArray, Bd: FloatArray, k: FloatArray, delay: int) -> FloatArray:
    n, m = Bd.shape
    if delay == 0:
        return Ad - Bd @ k
    N = n + m * delay
    Phi = np.zeros((N, N))
    Phi[:n, :n] = Ad
    Phi[:n, n:n + m] = Bd  # the oldest command in flight, u_{k-d}, acts now
    for i in range(delay - 1):  # the buffer shifts by one sample
        Phi[n + i * m:n + (i + 1) * m, n + (i + 1) * m:n + (i + 2) * m] = np.eye(m)
    Phi[N - m:, :n] = -k  # the command computed now, u_k = -k x_k, joins the buffer
    return Phi


def sampled_loop(A: ArrayLike, B: ArrayLike, k: ArrayLike, dt: float, delay: int = 0) -> SampledLoop:
    """The sampled closed loop of the law ``u = -k x`` run every ``dt`` under zero-order hold.

    Parameters
    ----------
    A, B : (n, n) and (n,) or (n, m) arrays, the linearisation at the held point
    k : (m, n) or (n,) array, the gain of ``u = -k (x - x*)``
    dt : float, the sample period (s)
    delay : int, samples between computing a command and applying it (0: the executor's
        simulation; 1: a rig whose link delivers the command a sample late)

    Returns
    -------
    SampledLoop
        ``Phi = Ad - Bd k`` without delay; for ``delay = 1``, ``Phi = [[Ad, Bd], [-k, 0]]`` on
        ``[x_k; u_{k-1}]``; its spectral radius and whether it passes the margin.
    """
    A_, B_ = _pair(A, B)
    h, d = _dt(dt), _delay(delay)
    K = _gain(k, A_.shape[0], B_.shape[1])
    Ad, Bd = zoh(A_, B_, h)
    Phi = _loop_matrix(Ad, Bd, K, d)
    if not np.all(np.isfinite(Phi)):
        raise ControlDesignError(f"the sampled loop at {1 / h:g} Hz is not finite (a gain of {np.max(np.abs(K)):.3g})",
                                 code="design-failed")
    rho = float(np.max(np.abs(np.linalg.eigvals(Phi))))
    return SampledLoop(Phi, rho, rho_max(h), h, d)


@dataclass(frozen=True)
class DiscreteLQR:
    """A discrete-time LQR design on the zero-order-hold model (:func:`dlqr`).

    Attributes
    ----------
    k : (m, n) array, the gain on the state of ``u_k = -k x_k - k_prev [u_{k-d}; ...; u_{k-1}]``
    k_prev : (m, m delay) array, the gain on the commands in flight (shape ``(m, 0)`` without delay)
    S : the stabilising solution of the discrete Riccati equation (on the augmented state with delay)
    E : the closed-loop eigenvalues of the augmented sampled loop (all inside the unit circle)
    """

    k: FloatArray
    k_prev: FloatArray
    S: FloatArray
    E: NDArray[np.complex128]


def dlqr(A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike | float, dt: float,
         delay: int = 0, *, tol: float = DEFAULT_TOL) -> DiscreteLQR:
    """Discrete-time LQR on the zero-order-hold model: the optimal law of the sampled loop.

    Minimises ``sum_k (x_k'Q x_k + u_k'R u_k) dt`` over ``x_{k+1} = Ad x_k + Bd u_k``
    (:func:`zoh`), through the discrete Riccati equation (``scipy.linalg.solve_discrete_are``).
    The weights are those of :func:`~dmdl.control.lqr.lqr` (Chapter 6) sampled at the
    instants: the factor ``dt`` makes ``S`` tend to the continuous Riccati solution, and the gain
    to the continuous LQR gain, as ``dt -> 0`` (it does not change the gain).

    With ``delay = d`` the model is the augmented one of :func:`sampled_loop`, its state weight
    ``Q`` padded with zeros on the commands in flight; the optimal law then also feeds back those
    commands (``k_prev``).  The executor's hold law ``u_k = u_eq - k (x_k - x*) + v`` has no
    term in past inputs, so :mod:`dmdl.control.library`'s ``dlqr`` hold uses the delay-free gain
    ``k`` and verifies it on the delayed loop instead.

    Parameters
    ----------
    A, B : (n, n) and (n,) or (n, m) arrays, the continuous linearisation
    Q : (n, n) symmetric array, ``Q >= 0``
    R : scalar or (m, m) symmetric array, ``R > 0``
    dt : float, the sample period (s)
    delay : int, samples between computing and applying a command

    Returns
    -------
    DiscreteLQR

    Raises
    ------
    ShapeError, ParameterError
        As :func:`~dmdl.control.lqr.lqr`.
    ControlDesignError
        ``(A, B)`` not stabilisable (code ``not-stabilisable``), or no stabilising solution.
    """
    A_, B_ = _pair(A, B)
    h, d = _dt(dt), _delay(delay)
    n, m = B_.shape
    Q_, R_ = _weights(Q, R, n, m, tol)
    # a stabilising continuous pair samples to a stabilising discrete one (away from the
    # pathological periods 2 pi j / |Im lam|, which the final pole check catches)
    _check_design(A_, B_, Q_, tol)
    Ad, Bd = zoh(A_, B_, h)
    N = n + m * d
    Phi0 = _loop_matrix(Ad, Bd, np.zeros((m, n)), d)  # the open loop on the augmented state
    G = np.zeros((N, m))
    if d == 0:
        G[:, :] = Bd
    else:
        G[N - m:, :] = np.eye(m)  # u_k enters the buffer
    Qa = np.zeros((N, N))
    Qa[:n, :n] = Q_
    import scipy.linalg

    try:
        S = scipy.linalg.solve_discrete_are(Phi0, G, Qa * h, R_ * h)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ControlDesignError(f"the discrete Riccati equation at {1 / h:g} Hz could not be solved: {exc}",
                                 code="design-failed") from None
    S = 0.5 * (S + S.T)
    Kfull = np.linalg.solve(R_ * h + G.T @ S @ G, G.T @ S @ Phi0)
    E = np.linalg.eigvals(Phi0 - G @ Kfull).astype(np.complex128)
    if np.max(np.abs(E)) >= 1.0:
        raise ControlDesignError(
            f"the discrete Riccati solution at {1 / h:g} Hz does not stabilise the sampled loop "
            f"(spectral radius {np.max(np.abs(E)):.6g}); the sampling period may hit a resonance "
            "of the plant: try another rate", code="not-stabilisable")
    return DiscreteLQR(np.ascontiguousarray(Kfull[:, :n]), np.ascontiguousarray(Kfull[:, n:]), S, E)


def min_rate(A: ArrayLike, B: ArrayLike, k: ArrayLike, delay: int = 0, *, lo: float = 1.0,
             hi: float = MAX_RATE_HZ, rtol: float = 1e-3) -> float | None:
    """The least rate (Hz) in ``[lo, hi]`` at which the sampled loop of ``u = -k x`` passes.

    Bisection on the logarithm of the rate, down to a relative width ``rtol``, of the bracket
    ``[lo, hi]`` where ``lo`` fails and ``hi`` passes.  Sampled stability is not monotone in
    the rate in general (a period near ``2 pi / omega`` of a lightly damped mode can lose
    stabilisability), so the answer is a rate where a fail turns to a pass, not necessarily the
    least; it is always one at which the loop was seen to pass.  For the error hint of a hold.

    Returns
    -------
    float or None
        ``lo`` if it passes already; None when even ``hi`` fails.
    """
    lo_, hi_ = float(lo), float(hi)
    if not (math.isfinite(lo_) and lo_ > 0 and hi_ >= lo_):
        raise ParameterError(f"lo, hi: expected 0 < lo <= hi, got lo = {lo_}, hi = {hi_}", param="lo")

    def ok(rate: float) -> bool:
        return sampled_loop(A, B, k, 1.0 / rate, delay).passes

    if ok(lo_):
        return lo_
    if not ok(hi_):
        return None
    while hi_ / lo_ > 1.0 + rtol:
        mid = math.sqrt(lo_ * hi_)
        if ok(mid):
            hi_ = mid
        else:
            lo_ = mid
    # a round figure for the message when it still passes (3 significant digits, rounded up)
    digits = 10.0 ** (math.floor(math.log10(hi_)) - 2)
    nice = math.ceil(hi_ / digits) * digits
    return nice if nice <= float(hi) and ok(nice) else hi_


# -- the controller dlqr of a script (declared for dmdl.control.library) -------------------------


def _build_dlqr(req: DesignRequest) -> Design:
    # The discrete LQR of the zero-order-hold model at the script's rate.  With a delay the
    # optimal law would also feed back the command in flight, which the hold's law
    # u = u_eq - k dx + v cannot; the delay-free gain is used and hold_design checks it on the
    # delayed loop.
    from dmdl.control.hold import hold_design, lyapunov_for

    A, B, _ = req.linearization()
    k = dlqr(A, B, state_weight(req), input_weight(req), 1.0 / float(req.rate_hz)).k
    poles = np.linalg.eigvals(A - B @ k)
    if np.max(poles.real) >= 0:
        # the region L below is the continuous one, from a Lyapunov matrix of A - Bk
        worst = max(poles, key=lambda z: z.real)
        raise ControlDesignError(
            f"the discrete LQR gain at {float(req.rate_hz):g} Hz stabilises the sampled loop but not the "
            f"continuous one (a pole at {worst.real:.4g}{worst.imag:+.4g}j), so the region of attraction "
            "cannot be computed: raise the rate", code="not-stabilising")
    return hold_design(req, k, lyapunov_for(A, B, k), A=A, B=B, sampled_design=True)


DLQR = ControllerSpec(
    "dlqr", frozenset({"hold"}),
    {"Q": ParamSpec("matrix", None, "state weight (default identity)"),
     "R": ParamSpec("matrix", None, "input weight (default 1)")},
    _build_dlqr, "discrete-time LQR on the zero-order-hold model at the script's rate, u_k = -K dx_k "
    "(the sampled loop the executor runs)",
    moves="holds any stationary point whose sampled linearisation it stabilises")
