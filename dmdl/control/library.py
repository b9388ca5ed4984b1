"""The controllers a script can name, with their parameters, and how each is designed.

``atom balance = hold up with lqr(Q = diag(1, 1, 100, 1), R = 1)`` names the controller
``lqr`` with two parameters.  This registry says which atom kinds each controller serves,
which parameters it takes (with their dimension and default), and how it is designed on the
plant model at the atom's points: the checker validates a script against it (unknown
controllers and parameters with did-you-mean, dimensions, shapes) and the executor gets
ready-made controller factories from it.
"""

from __future__ import annotations

__all__ = ["ParamSpec", "ControllerSpec", "DesignRequest", "Design", "CONTROLLERS", "design", "spec"]

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmdl.control.base import Controller
from dmdl.control.hold import HoldController
from dmdl.control.lqr import lqr, thesis_gain, thesis_riccati
from dmdl.control.roa import Region, region_of_attraction
from dmdl.errors import ControlDesignError, ParameterError, UnknownNameError, plural
from dmdl.plants.base import Plant


@dataclass(frozen=True)
class ParamSpec:
    """A controller parameter: ``kind`` is number, int, time, frequency, angle, vector, matrix."""

    kind: str
    default: Any = None
    doc: str = ""
    required: bool = False


@dataclass
class DesignRequest:
    """What a design gets: the plant, the atom kind, its points, the bound, the rate, parameters."""

    plant: Plant
    kind: str
    source: NDArray
    target: NDArray
    u_max: NDArray
    rate_hz: float
    params: dict[str, Any]
    turns: int = 0
    u_eq: NDArray | None = None


@dataclass
class Design:
    """A designed controller: a factory of fresh instances, and for holds the region ``L``."""

    make: Callable[[], Controller]
    region: Region | None = None
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    kinds: frozenset[str]
    params: dict[str, ParamSpec]
    build: Callable[[DesignRequest], Design]
    doc: str


def _Q(req: DesignRequest) -> NDArray:
    n = req.plant.n_states
    Q = req.params.get("Q")
    Q = np.eye(n) if Q is None else np.asarray(Q, dtype=float)
    if Q.shape != (n, n):
        raise ParameterError(f"Q: expected a {n} x {n} matrix for {req.plant.name}, got shape {Q.shape}")
    return Q


def _R(req: DesignRequest) -> NDArray:
    m = req.plant.n_inputs
    R = req.params.get("R")
    R = np.eye(m) if R is None else np.asarray(R, dtype=float)
    if R.ndim == 0:
        R = R * np.eye(m)
    if R.shape != (m, m):
        raise ParameterError(f"R: expected a number or a {m} x {m} matrix, got shape {R.shape}")
    return R


def _linearization(req: DesignRequest) -> tuple[NDArray, NDArray, NDArray]:
    u_eq = np.zeros(req.plant.n_inputs) if req.u_eq is None else req.u_eq
    A, B = req.plant.linearize(req.target, u_eq)
    return A, B, u_eq


def _hold_design(req: DesignRequest, k: NDArray, lyap: NDArray | None, *, thesis: bool = False,
                 A: NDArray | None = None, B: NDArray | None = None) -> Design:
    plant = req.plant
    if A is None or B is None:
        A, B, _ = _linearization(req)
    u_eq = np.zeros(plant.n_inputs) if req.u_eq is None else req.u_eq
    region = None
    if lyap is not None:
        region = region_of_attraction(
            A, B, lyap, req.u_max, center=req.target, angles=plant.angle_mask, u_eq=u_eq,
            gain=None if thesis else k,
        )
    poles = np.linalg.eigvals(A - B @ k)
    point = req.target.copy()
    angles = plant.angle_mask
    return Design(
        make=lambda: HoldController(k, point, u_eq=u_eq, angles=angles, region=region),
        region=region,
        info={"gain": k, "poles": poles, "A": A, "B": B},
    )


def _lyapunov_for(A: NDArray, B: NDArray, k: NDArray) -> NDArray:
    """A Lyapunov matrix of ``A - Bk``: ``(A - Bk)'P + P(A - Bk) = -I``."""
    from scipy.linalg import solve_continuous_lyapunov

    Acl = A - B @ k
    if np.max(np.linalg.eigvals(Acl).real) >= 0:
        raise ControlDesignError(f"the gain does not stabilise the point: closed-loop poles {np.linalg.eigvals(Acl)}")
    P = solve_continuous_lyapunov(Acl.T, -np.eye(A.shape[0]))
    return 0.5 * (P + P.T)


def _build_lqr(req: DesignRequest) -> Design:
    A, B, _ = _linearization(req)
    k, S, _E = lqr(A, B, _Q(req), _R(req))
    return _hold_design(req, k, S, A=A, B=B)


def _build_thesis(req: DesignRequest) -> Design:
    A, B, _ = _linearization(req)
    K = thesis_riccati(A, B, _Q(req))
    k = np.atleast_2d(thesis_gain(B, K))
    return _hold_design(req, k, K, thesis=True, A=A, B=B)


def _given_gain(req: DesignRequest, k: Any) -> NDArray:
    n, m = req.plant.n_states, req.plant.n_inputs
    k = np.atleast_2d(np.asarray(k, dtype=float))
    if k.shape != (m, n):
        raise ParameterError(f"k: expected {m} x {n} gains (one per state), got shape {k.shape}")
    # the scripts write the thesis's sign convention of Chapter 6, u = -k x (see docs/control.md)
    return k


def _build_fla(req: DesignRequest) -> Design:
    from dmdl.control.fla import fla_weighted

    A, B, _ = _linearization(req)
    n = req.plant.n_states
    W = req.params.get("W")
    if W is None:
        eps = float(req.params.get("eps", 1e-3))
        W = np.diag([eps, eps] + [1.0] * (n - 2))
    W = np.asarray(W, dtype=float)
    A_star = fla_weighted(A, B[:, 0], W)
    k = req.params.get("k")
    if k is None:
        k, _S, _E = lqr(A_star, B, _Q(req), _R(req))
    else:
        k = _given_gain(req, k)
    k = np.atleast_2d(k)
    # The approximation designs the gain; the model's own linearisation decides whether the
    # hold holds.  Re-derived from the printed A*, b and k of thesis Section 5.5 (eq. 5.47):
    # the printed up-up k is stable on A* but not on A (3.14); see docs/control.md,
    # "Feedback linear approximation (Section 5.3)".
    if np.max(np.linalg.eigvals(A - B @ k).real) >= 0:
        worst = max(np.linalg.eigvals(A - B @ k), key=lambda z: z.real)
        raise ControlDesignError(
            f"the gain designed on the feedback linear approximation A* does not stabilise the model's "
            f"linearisation at the point (a closed-loop pole at {worst.real:.3g}{worst.imag:+.3g}j); "
            "try eps = 1 (the unweighted projection of Cor. 5.3.1) or other weights")
    design = _hold_design(req, k, _lyapunov_for(A, B, k), A=A, B=B)
    design.info["A_star"] = A_star
    return design


def _build_min_gain(req: DesignRequest) -> Design:
    from dmdl.control.mingain import min_gain

    A, B, _ = _linearization(req)
    sigma = float(req.params["sigma"])
    if not sigma < 0:
        raise ParameterError(f"sigma: expected a decay rate < 0, got {sigma:g}")
    k = np.atleast_2d(min_gain(A, B[:, 0], sigma))
    return _hold_design(req, k, _lyapunov_for(A, B, k), A=A, B=B)


def _build_affine(req: DesignRequest) -> Design:
    """MDL's affine atom ``v = u + K (y - d)`` with ``y = x`` (Section 2.1)."""
    from dmdl.control.base import LinearFeedback

    n, m = req.plant.n_states, req.plant.n_inputs
    u = np.asarray(req.params.get("u", np.zeros(m)), dtype=float).reshape(-1)
    if u.size == 1 and m > 1:
        u = np.full(m, float(u[0]))
    if u.shape != (m,):
        raise ParameterError(f"u: expected {plural(m, 'input value')}, got {u.size}")
    K = req.params.get("K")
    K = np.zeros((m, n)) if K is None else np.atleast_2d(np.asarray(K, dtype=float))
    if K.shape != (m, n):
        raise ParameterError(f"K: expected an {m} x {n} matrix, got shape {K.shape}")
    d = req.params.get("d")
    d = np.zeros(n) if d is None else np.asarray(d, dtype=float).reshape(-1)
    if d.shape != (n,):
        raise ParameterError(f"d: expected {n} values, got {d.size}")
    # LinearFeedback computes u0 - K'(x - x0); MDL's sign is + K (y - d)
    return Design(make=lambda: LinearFeedback(-K, d, u, wrap=None), info={"u": u, "K": K, "d": d})


CONTROLLERS: dict[str, ControllerSpec] = {}


def register(spec_: ControllerSpec) -> ControllerSpec:
    CONTROLLERS[spec_.name] = spec_
    return spec_


register(ControllerSpec(
    "lqr", frozenset({"hold"}),
    {"Q": ParamSpec("matrix", None, "state weight (default identity)"),
     "R": ParamSpec("matrix", None, "input weight (default 1)")},
    _build_lqr, "standard LQR on the linearisation at the point, u = -K dx, K = R^-1 B'S (Chapter 6)"))
register(ControllerSpec(
    "thesis_riccati", frozenset({"hold"}),
    {"Q": ParamSpec("matrix", None, "state weight (default identity)")},
    _build_thesis, "the thesis's Riccati (4.5), u = -b'K dx (4.4); region L of Thm 4.1.2"))
register(ControllerSpec(
    "fla", frozenset({"hold"}),
    {"k": ParamSpec("vector", None, "gain of u = -k dx on the approximation (default: LQR on A*)"),
     "W": ParamSpec("matrix", None, "weight of (5.47) (default diag(eps, eps, 1, ...))"),
     "eps": ParamSpec("number", 1e-3, "the weight of theta1, theta1_dot in W (1: unweighted, Cor. 5.3.1)"),
     "Q": ParamSpec("matrix", None, "LQR state weight when k is not given"),
     "R": ParamSpec("matrix", None, "LQR input weight when k is not given")},
    _build_fla, "feedback linear approximation A* = (I - bb'W/(b'Wb)) A (5.47), then linear feedback"))
register(ControllerSpec(
    "min_gain", frozenset({"hold"}),
    {"sigma": ParamSpec("number", None, "required decay: every pole at or left of sigma (< 0)", required=True)},
    _build_min_gain, "the sigma-exponentially stabilising gain of least norm (Thm 5.4.1)"))
register(ControllerSpec(
    "affine", frozenset({"affine", "hold"}),
    {"u": ParamSpec("vector", None, "open-loop input"),
     "K": ParamSpec("matrix", None, "feedback gain on y - d"),
     "d": ParamSpec("vector", None, "reference output")},
    _build_affine, "MDL's affine atom v = u + K (y - d), y = x (Section 2.1)"))


def spec(name: str) -> ControllerSpec:
    """The registered controller ``name``, with a did-you-mean error."""
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise UnknownNameError("controller", name, CONTROLLERS) from None


def design(name: str, req: DesignRequest) -> Design:
    """Design controller ``name`` for ``req``; errors are :class:`~dmdl.errors.DmdlError`."""
    s = spec(name)
    if req.kind not in s.kinds:
        raise ParameterError(f"controller {name} serves {', '.join(sorted(s.kinds))} atoms, not {req.kind}")
    for pname, p in s.params.items():
        if p.required and req.params.get(pname) is None:
            raise ParameterError(f"controller {name} needs the parameter {pname} ({p.doc})")
    params = {k: v for k, v in req.params.items()}
    for pname, p in s.params.items():
        params.setdefault(pname, p.default)
    req.params = params
    try:
        return s.build(req)
    except (np.linalg.LinAlgError, ValueError) as exc:
        if isinstance(exc, (ParameterError, ControlDesignError, UnknownNameError)):
            raise
        raise ControlDesignError(f"{name}: design failed: {exc}") from None


# -- moves, turns and orbits (Sections 2.3, 4.2, 6.2-6.3) ----------------------------------


def _scalar_bound(req: DesignRequest) -> float:
    if req.plant.n_inputs != 1:
        raise ParameterError(f"{req.plant.name} has {req.plant.n_inputs} inputs; this controller drives one")
    return float(req.u_max[0])


def _build_swingup(req: DesignRequest) -> Design:
    from dmdl.control.swingup import SwingUpPulse

    u_max = _scalar_bound(req)
    h, delta = float(req.params["h"]), float(req.params["delta"])
    height = u_max if req.params.get("u") is None else min(float(req.params["u"]), u_max)
    SwingUpPulse(req.plant, height, h, delta)  # validate now: errors belong to the check
    return Design(make=lambda: SwingUpPulse(req.plant, height, h, delta), info={"h": h, "delta": delta})


def _build_energy(req: DesignRequest) -> Design:
    from dmdl.control.swingup import EnergyControl

    u_max = _scalar_bound(req)
    k, delta = float(req.params["k"]), float(req.params["delta"])
    EnergyControl(req.plant, k, u_max, delta=delta)
    return Design(make=lambda: EnergyControl(req.plant, k, u_max, delta=delta), info={"k": k})


def _pendulum_only(req: DesignRequest, what: str) -> None:
    if req.plant.name != "pendulum":
        raise ParameterError(f"{what} pulse trains turn the damped pendulum (2.5), not {req.plant.name}")


def _train_peak(train: Controller, u_max: float, what: str) -> None:
    t = np.linspace(0.0, train.duration or 0.0, 4001)
    peak = float(np.max(np.abs(train.u_of_t(t))))  # type: ignore[attr-defined]
    if peak > u_max * (1 + 1e-9):
        raise ParameterError(f"the {what} train peaks at |u| = {peak:.4g}, above the bound {u_max:g}: "
                             "it would be saturated and would not turn the pendulum exactly")


def _build_dumbbell(req: DesignRequest) -> Design:
    from dmdl.control.pulses import DumbbellTrain

    _pendulum_only(req, "dumbbell")
    kw = {k: float(v) for k, v in req.params.items() if v is not None and k in ("alpha3", "beta2", "eps")}
    w = float(req.params["w"])
    n = req.turns or 1
    _train_peak(DumbbellTrain(w, n, **kw), _scalar_bound(req), "dumbbell")
    return Design(make=lambda: DumbbellTrain(w, n, **kw), info={"w": w, "n": n})


def _build_bean(req: DesignRequest) -> Design:
    from dmdl.control.pulses import BeanTrain

    _pendulum_only(req, "bean")
    kw = {k: float(v) for k, v in req.params.items() if v is not None and k in ("alpha3", "beta", "eps")}
    w1, w2 = float(req.params["w1"]), float(req.params["w2"])
    n = req.turns or 1
    _train_peak(BeanTrain(w1, w2, n, **kw), _scalar_bound(req), "bean")
    return Design(make=lambda: BeanTrain(w1, w2, n, **kw), info={"w1": w1, "w2": w2, "n": n})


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
    from dmdl.control.circling import CirclingController, TransitionController

    if req.plant.name != "rotary_double_pendulum":
        raise ParameterError(f"the circling law (Section 6.2) is for rotary_double_pendulum, not {req.plant.name}")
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


register(ControllerSpec(
    "swingup", frozenset({"move"}),
    {"h": ParamSpec("time", 0.1, "pulse half-width (Lemma 4.2.1)"),
     "delta": ParamSpec("number", 0.02, "energy band 1 - delta <= E <= 1 + delta (Thm 4.2.1)"),
     "u": ParamSpec("number", None, "pulse height (default: the input bound)")},
    _build_swingup, "bounded pulse swing-up: pump at bottom passes, coast, brake (Lemma 4.2.1, Thm 4.2.1)"))
register(ControllerSpec(
    "energy", frozenset({"move"}),
    {"k": ParamSpec("number", 10.0, "energy gain"),
     "delta": ParamSpec("number", 0.02, "coast when |E - 1| < delta")},
    _build_energy, "Astrom-Furuta energy control u = sat(k (E - 1) theta2dot cos theta2)"))
register(ControllerSpec(
    "dumbbell", frozenset({"turn"}),
    {"w": ParamSpec("number", 20.0, "pulse frequency w (Thm 2.3.1: large)"),
     "alpha3": ParamSpec("number", None, "rest scale alpha3 (small)"),
     "beta2": ParamSpec("number", None, "final rest slope beta2"),
     "eps": ParamSpec("number", None, "strip width eps of Def. 2.3.1")},
    _build_dumbbell, "dumbbell pulse train of Def. 2.3.1 with the parameters of Thm 2.3.1"))
register(ControllerSpec(
    "bean", frozenset({"turn"}),
    {"w1": ParamSpec("number", 10.0, "slow arc frequency w1"),
     "w2": ParamSpec("number", 100.0, "fast arc frequency w2 >> w1"),
     "alpha3": ParamSpec("number", None, "rest scale alpha3"),
     "beta": ParamSpec("number", None, "rest slope beta"),
     "eps": ParamSpec("number", None, "strip width eps")},
    _build_bean, "bean pulse train of Def. 2.3.2 (Thm 2.3.2)"))
register(ControllerSpec(
    "circling", frozenset({"circle", "move"}),
    {"gamma": ParamSpec("number", None, "the top link's pump gamma (Section 6.2)"),
     "k": ParamSpec("vector", None, "gains k1..k4 of the circling law"),
     "k6": ParamSpec("vector", None, "transition gains k1..k6 (Section 6.3)"),
     "energy_ref": ParamSpec("number", None, "top-link energy the orbit is regulated to (J)"),
     "energy_band": ParamSpec("number", None, "energy band of the regulation (J)"),
     "upright_tol": ParamSpec("angle", None, "transition: switch to circling within this of upright")},
    _build_circling, "circling orbit of the top link (Section 6.2); as a move, the transition of Section 6.3"))
