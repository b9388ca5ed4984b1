"""The mode graph of a plan: what ``dmdl check --automaton`` prints and ``--dot`` draws.

Each atom use is one mode, or one per phase of its controller (a swing-up move is a pump, a
coast and a brake mode, then the hand-off); edges are the guards between them.
"""

from __future__ import annotations

__all__ = ["Mode", "Edge", "ModeGraph", "build_graph"]

from collections.abc import Callable
from dataclasses import dataclass, field

from dmdl.automaton.guards import Guard, GuardSpec
from dmdl.automaton.plan import Plan
from dmdl.errors import plural


@dataclass
class Mode:
    name: str
    atom: str
    kind: str
    controller: str
    invariant: str | None = None


@dataclass
class Edge:
    src: str
    dst: str
    guard: str


@dataclass
class ModeGraph:
    modes: list[Mode] = field(default_factory=list)
    edges: list[Edge] = field(default_factory=list)

    def to_text(self) -> str:
        lines = [f"{plural(len(self.modes), 'mode')}, {plural(len(self.edges), 'transition')}"]
        for m in self.modes:
            inv = f"   invariant: {m.invariant}" if m.invariant else ""
            lines.append(f"  mode {m.name:<28} {m.kind:<7} {m.controller}{inv}")
        lines.append("transitions:")
        for e in self.edges:
            lines.append(f"  {e.src} -> {e.dst}   [{e.guard}]")
        return "\n".join(lines)

    def to_dot(self, title: str = "dmdl") -> str:
        def q(s: str) -> str:
            # a DOT quoted string: backslashes and quotes escaped, and each line break written as
            # the two characters backslash-n, the escape Graphviz renders as a new (centred) line
            return '"' + s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'

        out = [f"digraph {q(title)} {{", "  rankdir=LR;", '  node [shape=box, style="rounded"];',
               '  start [shape=point]; end [shape=doublecircle, label="end"];']
        for m in self.modes:
            label = f"{m.name}\n{m.kind}: {m.controller}"
            out.append(f"  {q(m.name)} [label={q(label)}];")
        for e in self.edges:
            out.append(f"  {q(e.src)} -> {q(e.dst)} [label={q(e.guard)}];")
        out.append("}")
        return "\n".join(out) + "\n"


def build_graph(plan: Plan, *, max_uses: int = 500) -> ModeGraph:
    """The graph of the first ``max_uses`` atom uses (a long string is cut, and says so)."""
    g = ModeGraph()
    prev_exit: str | None = "start"
    uses = plan.atoms[:max_uses]
    seen: dict[str, int] = {}
    for k, a in enumerate(uses):
        ctrl = a.make_controller()
        seen[a.name] = seen.get(a.name, 0) + 1
        tag = a.name if seen[a.name] == 1 else f"{a.name}#{seen[a.name]}"
        phases = list(ctrl.phases) if len(ctrl.phases) > 1 else [None]
        names = [tag if p is None else f"{tag}.{p}" for p in phases]
        inv = None
        if a.invariant is not None or a.make_invariant is not None:
            inv = _describe(a.invariant, a.make_invariant) + (" (leaving it: fault)" if a.on_exit == "fault" else "")
        for n in names:
            g.modes.append(Mode(n, a.name, a.kind, a.controller_name, inv))
        if prev_exit is not None:
            g.edges.append(Edge(prev_exit, names[0], "start" if prev_exit == "start" else _ends(plan.atoms[k - 1])))
        for p0, p1 in zip(names, names[1:]):
            g.edges.append(Edge(p0, p1, "phase change (controller guard)"))
        # any phase may end the atom: the exit is drawn from each ("a|b" is split below)
        prev_exit = "|".join(names)
    if uses:
        g.edges.append(Edge(prev_exit or "start", "end", _ends(uses[-1]) if plan.duration is None
                            else f"run for {plan.duration:g} s"))
    # expand "a|b" exits into one edge per phase
    edges: list[Edge] = []
    for e in g.edges:
        for s in e.src.split("|"):
            edges.append(Edge(s, e.dst, e.guard))
    g.edges = edges
    if len(plan.atoms) > max_uses:
        g.modes.append(Mode(f"... {plural(len(plan.atoms) - max_uses, 'more atom use')}", "", "", ""))
    return g


def _describe(spec: GuardSpec | None, make: Callable[[], Guard] | None) -> str:
    """A guard's description: its specification's text, or (a plan built by hand with only a
    factory) the description of a guard it makes."""
    if spec is not None:
        return spec.text
    assert make is not None
    return make().description


def _ends(a) -> str:  # type: ignore[no-untyped-def]
    parts = []
    if a.until is not None or a.make_until is not None:
        parts.append(f"until {_describe(a.until, a.make_until)}")
    if a.duration is not None:
        parts.append(f"after {a.duration:g} s")
    if a.kind == "turn":
        parts.append(f"{a.controller_name} train complete")
    return " or ".join(parts) or "end of atom"
