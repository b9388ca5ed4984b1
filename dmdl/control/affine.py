"""MDL's affine atom ``v = u + K (y - d)`` (Section 2.1), as an atom and as a hold.

As an atom (kind ``affine``, context free: any point to any point) it is the open law with
``y = h(x)`` a selection of the states (default: all of them).  As a hold of ``x*`` it is the hold
law ``u_eq - k (x - x*)`` with ``k = -K``: ``d`` defaults to the held point and ``u`` to its
feed-forward; it must keep the point, make ``A + B K`` Hurwitz, pass the sampled check, and it
gets the region ``L`` of Thm 4.1.2 from a Lyapunov matrix of ``A + B K``, like every hold
(docs/control.md, "Sampled holds").
"""

from __future__ import annotations

__all__ = ["AFFINE"]

import numpy as np
from numpy.typing import NDArray

from dmdl.control.library import ControllerSpec, Design, DesignRequest, ParamSpec
from dmdl.errors import ControlDesignError, ParameterError, plural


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
    (:func:`~dmdl.control.hold.hold_design`), and gets the region ``L`` of Thm 4.1.2 from a
    Lyapunov matrix of ``A + B K``, like every hold.
    """
    from dmdl.control.hold import hold_design, lyapunov_for

    plant = req.plant
    A, B, u_eq = req.linearization()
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
    design = hold_design(req, k, lyapunov_for(A, B, k), A=A, B=B)
    design.info.update({"u": u, "K": K, "d": d})
    return design


AFFINE = ControllerSpec(
    "affine", frozenset({"affine", "hold"}),
    {"u": ParamSpec("vector", None, "open-loop input (as a hold: the point's feed-forward)"),
     "K": ParamSpec("matrix", None, "feedback gain on y - d (as a hold: A + B K must be stable)"),
     "d": ParamSpec("vector", None, "reference output (as a hold: the point)"),
     "y": ParamSpec("names", None, "output map y = (coord, ...): the states K and d act on (default: all)")},
    _build_affine, "MDL's affine atom v = u + K (y - d), y = x (Section 2.1); as a hold, u + K (x - x*)",
    moves="any affine law; as a hold, the points its gain stabilises")
