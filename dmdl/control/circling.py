"""Circling orbits of the rotary double pendulum (Sections 6.2 and 6.3).

State ``x = (theta1, theta1dot, theta2, theta2dot, theta3, theta3dot)`` of (3.11): the arm, the
first vertical link (0 = up) and the second, top link (0 = up, pi = down).  In the orbit the top
link circles while the arm and the first link oscillate about up (Fig. 6.5).

* :class:`CirclingController`, the law of Section 6.2::

      u = k1 x1 + k2 x2 + k3 x3 + k4 x4 + gamma sign(x6) cos(x5)

  negative feedback on the arm and the first link, and a term that is positive feedback for
  the top link: with the model's sign (``m3 l3 L1 > 0``) the top link's energy
  ``E3 = (1/2) I3 theta3dot^2 + m3 g l3 cos theta3`` changes by
  ``dE3/dt = -u m3 l3 L1 cos(theta3) theta3dot + (coupling)``, so ``gamma < 0`` pumps
  ``-gamma m3 l3 L1 |theta3dot| cos^2(theta3) >= 0`` at every angle.

* :class:`TransitionController`, the law of Section 6.3, started from the up-down hold::

      u = k1 x1 + k2 x2 + k3 x3 + k4 x4 - k5 x5 - k6 x6,   x5 = theta3 - pi (from down)

  with ``k6 < 0``: anti-damping of the hanging link, whose oscillation then grows; once the top
  link reaches upright the controller switches (phase ``"circling"``) to the circling law.

The thesis prints no numbers for either law; the defaults below were designed here and are
documented where they are set.  One departure is needed for a *sustained* orbit: without
friction (``mu3 = 0``) the printed law gains energy on every turn, partly from ``gamma`` and
partly from the first link's loop (its ``theta2dot`` gain reacts to the top link's centrifugal
pull ``m3 l3 L2 theta3dot^2 sin(theta2 - theta3)`` in phase with ``cos(theta3) theta3dot``), so
the top link speeds up until the first link falls (after some 50 turns with the defaults).  The
default therefore scales ``gamma`` by ``sat((E_ref - E3) / E_band)``: the same law while
``E3 < E_ref - E_band``, braking above ``E_ref``.  ``energy_ref=None`` gives the printed law.
"""

from __future__ import annotations

__all__ = [
    "CirclingController",
    "TransitionController",
    "DOUBLE_PENDULUM",
    "CIRCLING_K",
    "CIRCLING_GAMMA",
    "TRANSITION_K56",
    "top_link_energy",
    "CIRCLING",
]

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.control.base import Controller
from dmdl.control.library import ControllerSpec, Design, DesignRequest, ParamSpec, at_point, plants_named
from dmdl.errors import ParameterError, ShapeError

FloatArray = NDArray[np.float64]

#: Parameters of Section 3.3 that the laws use (the top link's energy).
DOUBLE_PENDULUM: Mapping[str, float] = {"g": 9.81, "m3l3": 0.0023, "I3": 7.5642e-4}

#: ``(k1, k2, k3, k4)`` of the circling and transition laws (sign of the printed ``u = k x``).
#: The thesis prints none.  Designed here: LQR with R = 1, Q = diag(1, 1, 100, 1) on the arm and
#: first link alone, the top link's mass lumped at the first link's tip
#: (``theta2ddot = ((m2 l2 + m3 L2) g sin theta2 - u (m2 l2 + m3 L2) L1 cos theta2) / (I2 + m3 L2^2)``,
#: linearised at up): the top link is not to be held, so it is left out of the design.  Closed-loop
#: poles of that model: -2.40 +/- 0.39i, -0.84 +/- 0.49i.
CIRCLING_K: tuple[float, float, float, float] = (1.0, 2.5921, 118.3186, 50.0262)

#: ``gamma`` of the circling law (energy pump on the top link; negative with this model's signs).
CIRCLING_GAMMA: float = -15.0

#: ``(k5, k6)`` of the transition law: ``-k6 x6 = +0.5 theta3dot`` is anti-damping of the hanging
#: top link (linearised at up-down its mode moves to +0.43 +/- 5.9i; every other pole stays left).
TRANSITION_K56: tuple[float, float] = (0.0, -0.5)

_DEFAULT_E_REF = 0.05  # J: about 2.2 m3 g l3, top-link speed about 8.2 rad/s passing upright
_DEFAULT_E_BAND = 0.02  # J


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)


def top_link_energy(x: ArrayLike, params: Mapping[str, float] = DOUBLE_PENDULUM) -> float:
    """``E3 = (1/2) I3 theta3dot^2 + m3 l3 g cos(theta3)``: the top link's energy, its joint held still.

    ``E3 = m3 l3 g`` upright at rest, ``-m3 l3 g`` hanging at rest; the top link goes over the top
    when ``E3 > m3 l3 g`` (up to the coupling with the moving joint).
    """
    xa = np.asarray(x, dtype=float)
    if xa.shape != (6,):
        raise ShapeError(f"top_link_energy: expected a state of shape (6,), got {xa.shape}")
    return float(0.5 * params["I3"] * xa[5] ** 2 + params["m3l3"] * params["g"] * np.cos(xa[4]))


def _check_gains(k: ArrayLike, size: int, name: str) -> FloatArray:
    try:
        ka = np.asarray(k, dtype=float).ravel()
    except (TypeError, ValueError):
        raise ParameterError(f"{name}: expected {size} real gains, got {k!r}") from None
    if ka.shape != (size,):
        raise ShapeError(f"{name}: expected {size} gains, got {ka.size}")
    if not np.all(np.isfinite(ka)):
        raise ParameterError(f"{name}: expected finite gains, got {ka.tolist()}")
    return ka


def _check_params(params: Mapping[str, float] | None) -> dict[str, float]:
    merged = dict(DOUBLE_PENDULUM)
    if params is not None:
        for key in DOUBLE_PENDULUM:
            if key in params:
                merged[key] = float(params[key])
    for key, v in merged.items():
        if not np.isfinite(v) or v <= 0:
            raise ParameterError(f"parameter {key}: expected a finite value > 0, got {v}")
    return merged


class CirclingController(Controller):
    """The circling law of Section 6.2, ``u = k1 x1 + k2 x2 + k3 x3 + k4 x4 + gamma sign(x6) cos(x5)``.

    Parameters
    ----------
    k : the four gains on ``(theta1 - theta1_ref, theta1dot, theta2, theta2dot)`` (printed sign:
        ``u = + k x``); default :data:`CIRCLING_K`
    gamma : the top link's pump (default :data:`CIRCLING_GAMMA`)
    energy_ref, energy_band : energy regulation of ``gamma`` (see the module notes);
        ``energy_ref=None`` is the printed law with constant ``gamma``
    theta1_ref : the arm angle held (default 0, the arm angle of the up-down hold it follows);
        ``None`` holds the angle at which the mode starts (in simulation that made the manoeuvre
        less robust: 3 of 6 perturbed starts lost the first link, against 0 of 6 with 0)
    params : ``g``, ``m3l3``, ``I3`` for the top link's energy (default Section 3.3), e.g.
        ``plant.params`` of the rotary double pendulum

    ``x2, x4`` are ``theta2`` wrapped to ``[-pi, pi)`` and its rate; ``x5 = theta3`` (0 = up),
    ``x6 = theta3dot``.
    """

    phases = ("circling",)

    def __init__(
        self,
        k: ArrayLike = CIRCLING_K,
        gamma: float = CIRCLING_GAMMA,
        *,
        energy_ref: float | None = _DEFAULT_E_REF,
        energy_band: float = _DEFAULT_E_BAND,
        theta1_ref: float | None = 0.0,
        params: Mapping[str, float] | None = None,
    ) -> None:
        super().__init__(1)
        self.k = _check_gains(k, 4, "circling gains k1..k4")
        self.gamma = float(gamma)
        if not np.isfinite(self.gamma):
            raise ParameterError(f"gamma: expected a finite number, got {gamma}")
        if energy_ref is not None and not np.isfinite(float(energy_ref)):
            raise ParameterError(f"energy_ref: expected a finite energy or None, got {energy_ref}")
        self.energy_ref = None if energy_ref is None else float(energy_ref)
        if not (np.isfinite(energy_band) and energy_band > 0):
            raise ParameterError(f"energy_band: expected a value > 0, got {energy_band}")
        self.energy_band = float(energy_band)
        self.theta1_ref_fixed = None if theta1_ref is None else float(theta1_ref)
        self.theta1_ref = 0.0 if theta1_ref is None else float(theta1_ref)
        self.params = _check_params(params)

    def _reset(self, x: NDArray) -> None:
        if x.shape != (6,):
            raise ShapeError(f"circling: expected the double pendulum's state of shape (6,), got {x.shape}")
        self.theta1_ref = float(x[0]) if self.theta1_ref_fixed is None else self.theta1_ref_fixed

    def effective_gamma(self, x: NDArray) -> float:
        """``gamma``, scaled by ``sat((E_ref - E3)/E_band)`` when energy regulation is on."""
        if self.energy_ref is None:
            return self.gamma
        e = top_link_energy(x, self.params)
        return self.gamma * float(np.clip((self.energy_ref - e) / self.energy_band, -1.0, 1.0))

    def _u(self, t: float, x: NDArray) -> NDArray:
        z = np.array([_wrap(x[0] - self.theta1_ref), x[1], _wrap(x[2]), x[3]])
        return np.array([float(self.k @ z) + self.effective_gamma(x) * float(np.sign(x[5])) * float(np.cos(x[4]))])


class TransitionController(Controller):
    """From the up-down hold into the circling orbit (Section 6.3).

    Phase ``"transition"``: ``u = k1 x1 + k2 x2 + k3 x3 + k4 x4 - k5 x5 - k6 x6`` with
    ``x5 = theta3 - pi`` wrapped (deviation from down); once the top link is within
    ``upright_tol`` of upright the phase becomes ``"circling"`` and ``circling`` takes over
    (the thesis: "once the second vertical link reaches its upright position, we switch").

    Parameters
    ----------
    k : six gains; default ``CIRCLING_K + TRANSITION_K56``
    circling : the law to switch to (default :class:`CirclingController` with the same
        ``k1..k4`` and arm reference)
    upright_tol : radians, the guard ``|wrap(theta3)| <= upright_tol``
    min_rate : rad/s, and ``|theta3dot| >= min_rate`` (departure: the thesis says only "upright").
        A top link that creeps to upright with no speed left stalls there and turns back; the
        circling law's ``sign(x6)`` then flips with ``cos(x5) ~ 1``, a jump of ``2 |gamma|`` in
        the arm's acceleration that threw the first link over in simulation.  Such a pass is
        ignored and the transition keeps pumping until the link goes over with speed.
    theta1_ref : the arm angle held; ``None`` holds the angle at which the mode starts
    """

    phases = ("transition", "circling")

    def __init__(
        self,
        k: ArrayLike | None = None,
        circling: CirclingController | None = None,
        *,
        upright_tol: float = 0.3,
        min_rate: float = 2.0,
        theta1_ref: float | None = 0.0,
    ) -> None:
        super().__init__(1)
        if not (np.isfinite(min_rate) and min_rate >= 0):
            raise ParameterError(f"min_rate: expected a rate >= 0, got {min_rate}")
        self.min_rate = float(min_rate)
        self.k = _check_gains(CIRCLING_K + TRANSITION_K56 if k is None else k, 6, "transition gains k1..k6")
        if not (np.isfinite(upright_tol) and 0 < upright_tol < np.pi):
            raise ParameterError(f"upright_tol: expected 0 < tol < pi, got {upright_tol}")
        self.upright_tol = float(upright_tol)
        self.circling = CirclingController(self.k[:4], theta1_ref=theta1_ref) if circling is None else circling
        if not isinstance(self.circling, CirclingController):
            raise ParameterError(f"circling: expected a CirclingController, got {type(circling).__name__}")
        self.theta1_ref_fixed = None if theta1_ref is None else float(theta1_ref)
        self.theta1_ref = 0.0 if theta1_ref is None else float(theta1_ref)

    def _reset(self, x: NDArray) -> None:
        if x.shape != (6,):
            raise ShapeError(f"transition: expected the double pendulum's state of shape (6,), got {x.shape}")
        self.theta1_ref = float(x[0]) if self.theta1_ref_fixed is None else self.theta1_ref_fixed

    def upright(self, x: ArrayLike) -> bool:
        """The guard of Section 6.3: the top link is (within ``upright_tol``) upright."""
        xa = np.asarray(x, dtype=float)
        return abs(_wrap(float(xa[4]))) <= self.upright_tol and abs(float(xa[5])) >= self.min_rate

    def _u(self, t: float, x: NDArray) -> NDArray:
        if self.phase == "transition" and self.upright(x):
            self.phase = "circling"
            self.phase_reason = (
                f"top link upright (|theta3| <= {self.upright_tol:g} rad, |theta3dot| >= {self.min_rate:g} rad/s)"
            )
            self.circling.reset(self._t0 + t, x)
            # the orbit keeps the arm reference of the whole manoeuvre, not the switch point
            self.circling.theta1_ref = self.theta1_ref if self.circling.theta1_ref_fixed is None else self.circling.theta1_ref
        if self.phase == "circling":
            return self.circling(self._t0 + t, x)
        z = np.array([_wrap(x[0] - self.theta1_ref), x[1], _wrap(x[2]), x[3], _wrap(x[4] - np.pi), x[5]])
        k = self.k
        return np.array([float(k[:4] @ z[:4]) - k[4] * z[4] - k[5] * z[5]])


# -- the controller circling of a script (declared for dmdl.control.library) --------------------


def _circling_kwargs(req: DesignRequest) -> dict[str, Any]:
    kw: dict[str, Any] = {}
    orbit = req.params.get("orbit")
    # the orbit's declaration carries the parameters that define it: merge them first
    if orbit is not None:
        for a in getattr(orbit.controller, "kwargs", ()):
            from dmdl.parser.expr import evaluate

            v = evaluate(a.value).data
            kw[a.name.id] = v
    for key in ("gamma", "k", "energy_ref", "energy_band"):
        if req.params.get(key) is not None:
            kw[key] = req.params[key]
    return kw


def _build_circling(req: DesignRequest) -> Design:
    # the laws are written on the model of Section 3.3 (its parameters, its six states): the
    # declaration serves plant rotary_double_pendulum only (plants_named below)
    kw = _circling_kwargs(req)
    params = dict(req.plant.params)
    circ_kw: dict[str, Any] = {k: (np.asarray(v, float) if k == "k" else float(v)) for k, v in kw.items()
                               if k in ("gamma", "k", "energy_ref", "energy_band")}
    if "k" in circ_kw:
        circ_kw["k"] = np.asarray(circ_kw["k"], float)[:4]

    def circling() -> CirclingController:
        return CirclingController(params=params, **circ_kw)

    circling()
    if req.kind == "circle":
        return Design(make=circling, info=kw)
    k6 = req.params.get("k6")
    tol = float(req.params.get("upright_tol") or 0.3)

    def transition() -> TransitionController:
        return TransitionController(None if k6 is None else np.asarray(k6, float), circling(), upright_tol=tol)

    transition()
    return Design(make=transition, info=kw)


def _circling_serves(req: DesignRequest) -> str | None:
    """The transition of Section 6.3 starts from the up-down hold and ends on a circling orbit."""
    if req.kind == "move":
        if not at_point(req.plant, req.source, "up_down"):
            return ("as a move it is the transition of Section 6.3, which starts from up_down (first link "
                    "up, top link hanging): its move must begin at up_down")
        if req.params.get("orbit") is None:
            return "as a move it ends on a circling orbit: its target must be an `orbit ... = circling(...)`"
    return None


CIRCLING = ControllerSpec(
    "circling", frozenset({"circle", "move"}),
    {"gamma": ParamSpec("number", None, "the top link's pump gamma (Section 6.2)"),
     "k": ParamSpec("vector", None, "gains k1..k4 of the circling law"),
     "k6": ParamSpec("vector", None, "transition gains k1..k6 (Section 6.3)"),
     "energy_ref": ParamSpec("number", None, "top-link energy the orbit is regulated to (J)"),
     "energy_band": ParamSpec("number", None, "energy band of the regulation (J)"),
     "upright_tol": ParamSpec("angle", None, "transition: switch to circling within this of upright")},
    _build_circling, "circling orbit of the top link (Section 6.2); as a move, the transition of Section 6.3",
    plants=plants_named("rotary_double_pendulum"),
    moves="circle an orbit `circling(...) around up_down`; move up_down -> that orbit", serves=_circling_serves)
