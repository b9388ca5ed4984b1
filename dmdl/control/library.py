"""The controllers a script can name, with their parameters, and how each is designed.

``atom balance = hold up with lqr(Q = diag(1, 1, 100, 1), R = 1)`` names the controller
``lqr`` with two parameters.  This registry says which atom kinds each controller serves,
which parameters it takes (with their dimension and default), and how it is designed on the
plant model at the atom's points: the checker validates a script against it (unknown
controllers and parameters with did-you-mean, dimensions, shapes) and the executor gets
ready-made controller factories from it.
"""

from __future__ import annotations

__all__ = ["ParamSpec", "ControllerSpec", "DesignRequest", "Design", "CONTROLLERS", "design", "spec", "serving"]

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmdl.control.base import Controller
from dmdl.control.hold import HoldController
from dmdl.control.lqr import lqr, thesis_gain, thesis_riccati
from dmdl.control.certify import CertifiedRegion, certified_region
from dmdl.control.roa import Region, region_of_attraction
from dmdl.control.sampled import MAX_RATE_HZ, SIGMA_MIN, dlqr, min_rate, sampled_loop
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
    #: samples between computing a command and the plant receiving it (a rig's link latency)
    delay_samples: int = 0


@dataclass
class Design:
    """A designed controller: a factory of fresh instances, and for holds the region ``L``."""

    make: Callable[[], Controller]
    region: Region | CertifiedRegion | None = None
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ControllerSpec:
    """A controller a script can name.

    ``plants`` are the plants it serves (None: every plant); ``moves`` says in words which
    moves it makes (for `dmdl controllers` and hints); ``serves(req)`` decides for one atom:
    None when the controller can make it, else the reason it cannot (checked before the design,
    so that a swing-up asked to go from up to down is refused rather than run forever).
    """

    name: str
    kinds: frozenset[str]
    params: dict[str, ParamSpec]
    build: Callable[[DesignRequest], Design]
    doc: str
    plants: frozenset[str] | None = None
    moves: str = ""
    serves: Callable[[DesignRequest], str | None] | None = None

    def refuses(self, req: DesignRequest) -> str | None:
        """Why this controller cannot serve ``req`` (its plant, kind or points), or None."""
        if req.kind not in self.kinds:
            return f"{self.name} serves {', '.join(sorted(self.kinds))} atoms, not {req.kind} atoms"
        if self.plants is not None and req.plant.name not in self.plants:
            return f"{self.name} is for {_names(self.plants)}, not {req.plant.name}"
        if self.serves is not None:
            return self.serves(req)
        return None


def _Q(req: DesignRequest) -> NDArray:
    n = req.plant.n_states
    Q = req.params.get("Q")
    Q = np.eye(n) if Q is None else np.asarray(Q, dtype=float)
    if Q.shape != (n, n):
        raise ParameterError(f"Q: expected a {n} x {n} matrix for {req.plant.name}, got shape {Q.shape}",
                             code="wrong-shape", param="Q")
    return Q


def _R(req: DesignRequest) -> NDArray:
    m = req.plant.n_inputs
    R = req.params.get("R")
    R = np.eye(m) if R is None else np.asarray(R, dtype=float)
    if R.ndim == 0:
        R = R * np.eye(m)
    if R.shape != (m, m):
        raise ParameterError(f"R: expected a number or a {m} x {m} matrix, got shape {R.shape}",
                             code="wrong-shape", param="R")
    return R


def _linearization(req: DesignRequest) -> tuple[NDArray, NDArray, NDArray]:
    u_eq = np.zeros(req.plant.n_inputs) if req.u_eq is None else req.u_eq
    A, B = req.plant.linearize(req.target, u_eq)
    return A, B, u_eq


def _verify_sampled(req: DesignRequest, A: NDArray, B: NDArray, k: NDArray, sampled_design: bool) -> dict[str, Any]:
    """The hold's law as the executor runs it, at ``req.rate_hz`` with ``req.delay_samples``
    (:mod:`dmdl.control.sampled`); a :class:`ControlDesignError` ``unstable-sampled`` if it fails."""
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


def _hold_design(req: DesignRequest, k: NDArray, lyap: NDArray | None, *, thesis: bool = False,
                 A: NDArray | None = None, B: NDArray | None = None, sampled_design: bool = False) -> Design:
    """The hold ``u = u_eq - k (x - x*) + v`` with its region ``L`` (Thm 4.1.2), once its law is
    verified on the sampled loop the executor runs (every hold goes through here)."""
    plant = req.plant
    if A is None or B is None:
        A, B, _ = _linearization(req)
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


def _lyapunov_for(A: NDArray, B: NDArray, k: NDArray) -> NDArray:
    """A Lyapunov matrix of ``A - Bk``: ``(A - Bk)'P + P(A - Bk) = -I``."""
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


def _build_lqr(req: DesignRequest) -> Design:
    A, B, _ = _linearization(req)
    k, S, _E = lqr(A, B, _Q(req), _R(req))
    return _hold_design(req, k, S, A=A, B=B)


def _build_dlqr(req: DesignRequest) -> Design:
    # The discrete LQR of the zero-order-hold model at the script's rate (dmdl.control.sampled).
    # With a delay the optimal law would also feed back the command in flight, which the hold's
    # law u = u_eq - k dx + v cannot; the delay-free gain is used and _hold_design checks it on
    # the delayed loop.
    A, B, _ = _linearization(req)
    k = dlqr(A, B, _Q(req), _R(req), 1.0 / float(req.rate_hz)).k
    poles = np.linalg.eigvals(A - B @ k)
    if np.max(poles.real) >= 0:
        # the region L below is the continuous one, from a Lyapunov matrix of A - Bk
        worst = max(poles, key=lambda z: z.real)
        raise ControlDesignError(
            f"the discrete LQR gain at {float(req.rate_hz):g} Hz stabilises the sampled loop but not the "
            f"continuous one (a pole at {worst.real:.4g}{worst.imag:+.4g}j), so the region of attraction "
            "cannot be computed: raise the rate", code="not-stabilising")
    return _hold_design(req, k, _lyapunov_for(A, B, k), A=A, B=B, sampled_design=True)


def _build_thesis(req: DesignRequest) -> Design:
    A, B, _ = _linearization(req)
    K = thesis_riccati(A, B, _Q(req))
    k = np.atleast_2d(thesis_gain(B, K))
    return _hold_design(req, k, K, thesis=True, A=A, B=B)


def _given_gain(req: DesignRequest, k: Any) -> NDArray:
    n, m = req.plant.n_states, req.plant.n_inputs
    k = np.atleast_2d(np.asarray(k, dtype=float))
    if k.shape != (m, n):
        raise ParameterError(f"k: expected {m} x {n} gains (one per state), got shape {k.shape}",
                             code="wrong-shape", param="k")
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
            "try eps = 1 (the unweighted projection of Cor. 5.3.1) or other weights", code="not-stabilising")
    design = _hold_design(req, k, _lyapunov_for(A, B, k), A=A, B=B)
    design.info["A_star"] = A_star
    return design


def _build_min_gain(req: DesignRequest) -> Design:
    from dmdl.control.mingain import min_gain

    A, B, _ = _linearization(req)
    sigma = float(req.params["sigma"])
    if not sigma < 0:
        raise ParameterError(f"sigma: expected a decay rate < 0, got {sigma:g}", param="sigma")
    k = np.atleast_2d(min_gain(A, B[:, 0], sigma))
    return _hold_design(req, k, _lyapunov_for(A, B, k), A=A, B=B)


def _build_affine(req: DesignRequest) -> Design:
    """MDL's affine atom ``v = u + K (y - d)`` with ``y = x`` (Section 2.1).

    As an atom (kind ``affine``) it is the open law, context-free.  As a hold it is the hold law
    ``u_eq - k (x - x*)`` with ``k = -K``, ``d`` defaulting to the held point and ``u`` to its
    feed-forward: it must keep the point (:func:`_affine_hold`)."""
    from dmdl.control.base import LinearFeedback

    n, m = req.plant.n_states, req.plant.n_inputs
    hold = req.kind == "hold"
    u_arg, d_arg = req.params.get("u"), req.params.get("d")
    # the output map y = h(x) of Section 2.1: a selection of states (default: all of them);
    # K and d are then of the output's size p, and the law is u + K (C x - d), C = I[y]
    y = req.params.get("y")
    idx = list(range(n)) if y is None else [int(i) for i in y]
    p = len(idx)
    C = np.eye(n)[idx]
    u_default = (np.zeros(m) if req.u_eq is None else np.asarray(req.u_eq, dtype=float)) if hold else np.zeros(m)
    u = (u_default if u_arg is None else np.asarray(u_arg, dtype=float)).reshape(-1)
    if u.size == 1 and m > 1:
        u = np.full(m, float(u[0]))
    if u.shape != (m,):
        raise ParameterError(f"u: expected {plural(m, 'input value')}, got {u.size}", code="wrong-shape", param="u")
    K = req.params.get("K")
    K = np.zeros((m, p)) if K is None else np.atleast_2d(np.asarray(K, dtype=float))
    if K.shape != (m, p):
        raise ParameterError(f"K: expected an {m} x {p} matrix (inputs x outputs), got shape {K.shape}",
                             code="wrong-shape", param="K")
    d_default = C @ np.asarray(req.target, dtype=float) if hold else np.zeros(p)
    d_out = (d_default if d_arg is None else np.asarray(d_arg, dtype=float)).reshape(-1)
    if d_out.shape != (p,):
        raise ParameterError(f"d: expected {p} values (one per output), got {d_out.size}", code="wrong-shape",
                             param="d")
    # in state coordinates: K C, and a reference state equal to d on the outputs (and, for a
    # hold, to the point elsewhere, where K C has no weight)
    K = K @ C
    d = np.asarray(req.target, dtype=float).copy() if hold else np.zeros(n)
    d[idx] = d_out
    if hold:
        return _affine_hold(req, u, K, d, "u" if u_arg is not None or d_arg is None else "d")
    # LinearFeedback computes u0 - K'(x - x0); MDL's sign is + K (y - d)
    return Design(make=lambda: LinearFeedback(-K, d, u, wrap=None), info={"u": u, "K": K, "d": d})


def _affine_hold(req: DesignRequest, u: NDArray, K: NDArray, d: NDArray, culprit: str) -> Design:
    """``hold POINT with affine(u, K, d)``: the law ``u + K (x - d)`` as a hold of ``x*``.

    At ``x*`` it must give the point's feed-forward ``u_eq`` (else ``x*`` is no equilibrium of
    the closed loop, and the hold would drift to another point); then it is the hold law
    ``u_eq - k (x - x*)`` with ``k = -K``, which must make ``A + B K`` Hurwitz, run sampled
    (:func:`_hold_design`), and gets the region ``L`` of Thm 4.1.2 from a Lyapunov matrix of
    ``A + B K``, like every hold.
    """
    plant = req.plant
    A, B, u_eq = _linearization(req)
    u_eq = np.asarray(u_eq, dtype=float).reshape(-1)
    at_point = u + K @ plant.difference(req.target, d)
    scale = max(1.0, float(np.max(np.abs(u_eq))), float(np.max(np.abs(u))))
    if float(np.max(np.abs(at_point - u_eq))) > 1e-9 * scale:
        fmt = "/".join(f"{v:.6g}" for v in at_point)
        need = "/".join(f"{v:.6g}" for v in u_eq)
        raise ParameterError(
            f"{culprit}: the law u + K (x - d) gives u = {fmt} at the held point, but the point stays put only "
            f"under its feed-forward u = {need}: it is not an equilibrium of the closed loop (leave u and d "
            "out to hold the point)", code="bad-parameter", param=culprit)
    k = -K
    poles = np.linalg.eigvals(A - B @ k)
    if np.max(poles.real) >= 0:
        worst = max(poles, key=lambda z: z.real)
        open_loop = "the open-loop point (K = 0)" if not np.any(K) else "the closed loop A + B K"
        raise ControlDesignError(
            f"affine does not stabilise the held point: {open_loop} has a pole at "
            f"{worst.real:.4g}{worst.imag:+.4g}j on the linearisation; give a gain K that makes A + B K "
            "stable, or use lqr", code="not-stabilising")
    design = _hold_design(req, k, _lyapunov_for(A, B, k), A=A, B=B)
    design.info.update({"u": u, "K": K, "d": d})
    return design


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
    "dlqr", frozenset({"hold"}),
    {"Q": ParamSpec("matrix", None, "state weight (default identity)"),
     "R": ParamSpec("matrix", None, "input weight (default 1)")},
    _build_dlqr, "discrete-time LQR on the zero-order-hold model at the script's rate, u_k = -K dx_k "
    "(the sampled loop the executor runs)",
    moves="holds any stationary point whose sampled linearisation it stabilises"))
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
    {"u": ParamSpec("vector", None, "open-loop input (as a hold: the point's feed-forward)"),
     "K": ParamSpec("matrix", None, "feedback gain on y - d (as a hold: A + B K must be stable)"),
     "d": ParamSpec("vector", None, "reference output (as a hold: the point)"),
     "y": ParamSpec("names", None, "output map y = (coord, ...): the states K and d act on (default: all)")},
    _build_affine, "MDL's affine atom v = u + K (y - d), y = x (Section 2.1); as a hold, u + K (x - x*)"))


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
        raise ParameterError(
            f"{what} pulse trains serve the damped pendulum (2.5), xddot + c xdot + sin x = u (`plant pendulum`), "
            f"not {req.plant.name}", code="wrong-plant")


def _train_peak(train: Controller, u_max: float, what: str, param: str, largest: Callable[[float], float]) -> None:
    """Refuse a train whose pulses exceed the bound; ``largest(peak)`` is the greatest value of the
    frequency ``param`` (which scales the pulses) whose train fits, for the hint."""
    t = np.linspace(0.0, train.duration or 0.0, 4001)
    peak = float(np.max(np.abs(train.u_of_t(t))))  # type: ignore[attr-defined]
    if peak > u_max * (1 + 1e-9):
        top = largest(peak)
        hint = f"; {param} <= {top:.4g} keeps its pulses within the bound" if np.isfinite(top) and top > 0 else ""
        raise ParameterError(f"the {what} train peaks at |u| = {peak:.4g}, above the bound {u_max:g}: "
                             f"it would be saturated and would not turn the pendulum exactly{hint}",
                             code="bound-exceeded", param=param)


def _train_fits(make: Callable[[], Any], req: DesignRequest) -> dict[str, Any]:
    """The design-time check of a turn: the train, run on the model from the atom's point as the
    executor runs it (:func:`~dmdl.control.pulses.check_turn`), makes its whole turns to rest."""
    from dmdl.control.pulses import check_turn

    r = check_turn(make(), req.plant, req.target, req.rate_hz, _scalar_bound(req),
                   delay_samples=req.delay_samples)
    return {"x_end": r.x_end, "t_end": r.t_end, "t_settle": r.t_settle}


def _build_dumbbell(req: DesignRequest) -> Design:
    from dmdl.control.pulses import DumbbellTrain

    _pendulum_only(req, "dumbbell")
    kw = {k: float(v) for k, v in req.params.items() if v is not None and k in ("alpha3", "beta2", "eps")}
    kw["damping"] = float(req.plant.params["damping"])
    w = float(req.params["w"])
    n = req.turns or 1

    def make() -> DumbbellTrain:
        return DumbbellTrain(w, n, **kw)

    # the pulses scale with w (alpha1 = w v0 / 2 pi, alpha2 = w v_brake / 2 pi)
    _train_peak(make(), _scalar_bound(req), "dumbbell", "w", lambda peak: w * _scalar_bound(req) / peak)
    fit = _train_fits(make, req)
    return Design(make=make, info={"w": w, "n": n, **fit})


def _build_bean(req: DesignRequest) -> Design:
    from dmdl.control.pulses import BeanTrain

    _pendulum_only(req, "bean")
    kw = {k: float(v) for k, v in req.params.items() if v is not None and k in ("alpha3", "beta", "eps")}
    kw["damping"] = float(req.plant.params["damping"])
    w1, w2 = float(req.params["w1"]), float(req.params["w2"])
    n = req.turns or 1

    def make() -> BeanTrain:
        return BeanTrain(w1, w2, n, **kw)

    def largest_w1(peak: float) -> float:
        # the arcs scale with 1 / (1/w1 + 1/w2) (a net impulse v0 over pi (1/w1 + 1/w2))
        inv = peak * (1.0 / w1 + 1.0 / w2) / _scalar_bound(req) - 1.0 / w2
        return 1.0 / inv if inv > 0 else float("nan")

    _train_peak(make(), _scalar_bound(req), "bean", "w1", largest_w1)
    fit = _train_fits(make, req)
    return Design(make=make, info={"w1": w1, "w2": w2, "n": n, **fit})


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
     "delta": ParamSpec("number", 0.02, "coast when abs(E - 1) < delta")},
    _build_energy, "Astrom-Furuta energy control u = sat(k (E - 1) theta2dot cos theta2)"))
register(ControllerSpec(
    "dumbbell", frozenset({"turn"}),
    {"w": ParamSpec("number", 20.0, "pulse frequency w (Thm 2.3.1: large); the pulses peak at w v0 / pi, "
                    "v0 = 2 pi c (2 pi at damping 1): lower w to fit the bound"),
     "alpha3": ParamSpec("number", None, "rest scale alpha3 (small)"),
     "beta2": ParamSpec("number", None, "final rest slope beta2: the final rest lasts alpha3 / beta2 "
                        "(default 12.5 / sigma(c) s, 25 s at damping 1)"),
     "eps": ParamSpec("number", None, "strip width eps of Def. 2.3.1")},
    _build_dumbbell, "dumbbell pulse train of Def. 2.3.1 with the parameters of Thm 2.3.1, redone for the "
    "plant's damping c >= 0.05; checked by simulation from the atom's point"))
register(ControllerSpec(
    "bean", frozenset({"turn"}),
    {"w1": ParamSpec("number", 10.0, "slow arc frequency w1; lower it to fit the bound"),
     "w2": ParamSpec("number", 100.0, "fast arc frequency w2 >> w1"),
     "alpha3": ParamSpec("number", None, "rest scale alpha3"),
     "beta": ParamSpec("number", None, "rest slope beta: the rest lasts 2 alpha3 / beta "
                       "(default 12.5 / sigma(c) s, 25 s at damping 1)"),
     "eps": ParamSpec("number", None, "strip width eps")},
    _build_bean, "bean pulse train of Def. 2.3.2 (Thm 2.3.2), net impulse v0 of the damping c >= 0.05; "
    "checked by simulation from the atom's point"))
register(ControllerSpec(
    "circling", frozenset({"circle", "move"}),
    {"gamma": ParamSpec("number", None, "the top link's pump gamma (Section 6.2)"),
     "k": ParamSpec("vector", None, "gains k1..k4 of the circling law"),
     "k6": ParamSpec("vector", None, "transition gains k1..k6 (Section 6.3)"),
     "energy_ref": ParamSpec("number", None, "top-link energy the orbit is regulated to (J)"),
     "energy_band": ParamSpec("number", None, "energy band of the regulation (J)"),
     "upright_tol": ParamSpec("angle", None, "transition: switch to circling within this of upright")},
    _build_circling, "circling orbit of the top link (Section 6.2); as a move, the transition of Section 6.3"))


# -- what each controller serves: plants and moves (checked before any design) -------------


def _names(plants: frozenset[str]) -> str:
    return " and ".join(f"plant {p}" for p in sorted(plants))


def _at(req: DesignRequest, x: NDArray, name: str) -> bool:
    """Whether state ``x`` is the plant's equilibrium ``name`` (angles wrapped, 1e-6)."""
    eq = req.plant.equilibria.get(name)
    return eq is not None and bool(np.max(np.abs(req.plant.difference(x, eq))) <= 1e-6)


def _pumps_up(req: DesignRequest) -> str | None:
    """The swing-up laws pump the link's energy (4.35) from below to E = 1, the upright at
    rest: a move must start below the upright and end at it."""
    if req.kind != "move":
        return None
    from dmdl.control.swingup import link_energy

    energy = link_energy(req.plant)
    e_src, e_tgt = float(energy(req.source)), float(energy(req.target))
    if not abs(e_tgt - 1.0) <= 1e-6 or not _at(req, req.target, "up"):
        return (f"it pumps the link up to the upright (energy E = 1): its move must end at up, "
                f"not at a point of energy E = {e_tgt:.3g}")
    if not e_src < 1.0 - 1e-6:
        return "it pumps energy into a link below the upright: its move cannot start at the upright"
    return None


def _circling_serves(req: DesignRequest) -> str | None:
    """The transition of Section 6.3 starts from the up-down hold and ends on a circling orbit."""
    if req.kind == "move":
        if not _at(req, req.source, "up_down"):
            return ("as a move it is the transition of Section 6.3, which starts from up_down (first link "
                    "up, top link hanging): its move must begin at up_down")
        if req.params.get("orbit") is None:
            return "as a move it ends on a circling orbit: its target must be an `orbit ... = circling(...)`"
    return None


_SERVES: dict[str, tuple[frozenset[str] | None, str, Callable[[DesignRequest], str | None] | None]] = {
    "lqr": (None, "holds any stationary point whose linearisation it stabilises", None),
    "thesis_riccati": (None, "holds any stationary point whose linearisation it stabilises", None),
    "fla": (None, "holds a point of a plant with two or more states (the approximation of Section 5.3)", None),
    "min_gain": (None, "holds any stationary point whose linearisation it stabilises", None),
    "affine": (None, "any affine law; as a hold, the points its gain stabilises", None),
    "swingup": (frozenset({"rotary_pendulum", "cart_pendulum"}),
                "move from a point below the upright (down) to up", _pumps_up),
    "energy": (frozenset({"rotary_pendulum", "cart_pendulum"}),
               "move from a point below the upright (down) to up", _pumps_up),
    "dumbbell": (frozenset({"pendulum"}), "turn n times at a stable equilibrium (down) and come to rest", None),
    "bean": (frozenset({"pendulum"}), "turn n times at a stable equilibrium (down) and come to rest", None),
    "circling": (frozenset({"rotary_double_pendulum"}),
                 "circle an orbit `circling(...) around up_down`; move up_down -> that orbit", _circling_serves),
}


def _attach_serves() -> None:
    from dataclasses import replace

    for name, (plants, moves, check) in _SERVES.items():
        if name in CONTROLLERS:
            CONTROLLERS[name] = replace(CONTROLLERS[name], plants=plants, moves=moves, serves=check)


_attach_serves()


def serving(req: DesignRequest) -> list[str]:
    """The controllers that can serve ``req`` (for hints that never send a user in a circle)."""
    return [c.name for c in CONTROLLERS.values() if c.refuses(req) is None]
