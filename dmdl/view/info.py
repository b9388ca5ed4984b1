"""What the page is told about the run before its first frame: plant, drawing, graph, bounds."""

from __future__ import annotations

__all__ = ["run_info", "FAMILIES"]

import math
from typing import Any

from dmdl.automaton.plan import Plan

#: how the page draws a plant, by the plant's name; any other plant is drawn as bars
FAMILIES = {
    "rotary_pendulum": "rotary",
    "rotary_double_pendulum": "rotary2",
    "cart_pendulum": "cart",
    "cart_double_pendulum": "cart2",
    "pendulum": "pendulum",
    "torus": "torus",
}


def _finite(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def run_info(plan: Plan, *, script: str, kind: str = "run", max_modes: int = 200) -> dict[str, Any]:
    """The page's description of ``plan``: the plant (names, angles, parameters, the family it
    is drawn as), the rate and the input bound, the run's duration, and the mode graph of
    :func:`dmdl.automaton.graph.build_graph` (its first ``max_modes`` modes).  ``kind`` is
    "run" or "repl" (the REPL's graph grows as fragments arrive: the page adds the modes it
    sees)."""
    from dmdl.automaton.graph import build_graph

    plant = plan.plant
    try:
        g = build_graph(plan, max_uses=max_modes)
        graph = {"modes": [{"name": m.name, "atom": m.atom, "kind": m.kind, "controller": m.controller}
                           for m in g.modes[:max_modes]],
                 "edges": [{"src": e.src, "dst": e.dst, "guard": e.guard} for e in g.edges
                           if e.src != "start"][: 4 * max_modes]}
    except Exception:  # noqa: BLE001 - a graph the page cannot have is no reason not to run
        graph = {"modes": [], "edges": []}
    if kind == "repl":
        # the session's string grows as fragments come, and never ends by itself: no end node,
        # no total time
        graph["edges"] = [e for e in graph["edges"] if e["dst"] != "end"]
    params = {k: f for k, v in dict(getattr(plant, "params", {}) or {}).items() if (f := _finite(v)) is not None}
    duration = None if kind == "repl" else plan.duration if plan.duration is not None else plan.nominal_duration()
    return {
        "kind": kind,
        "script": script,
        "plant": plant.name,
        "family": FAMILIES.get(plant.name, "bars"),
        "state_names": list(plant.state_names),
        "input_names": list(plant.input_names),
        "angles": list(getattr(plant, "angles", ()) or ()),
        "params": params,
        "rate_hz": float(plan.rate_hz),
        "u_max": [float(v) for v in plan.u_max.tolist()],
        "duration_s": _finite(duration),
        "graph": graph,
    }
