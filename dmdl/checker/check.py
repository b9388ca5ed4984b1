"""The semantic passes over a parsed script, ending in an executable :class:`Plan`.

In order, each reporting every error it finds (not only the first), located in the source:

1. the plant: catalogue name, parameter overrides, input bounds (> 0, one per input), rate;
2. points and orbits: coordinates by name, values as angles or numbers; **physics**: a point
   must be stationary for some admissible input (``min |f(x, u)|`` over ``|u| <= u_max``), the
   feed-forward it needs is kept for the hold;
3. atoms: points exist, controllers exist and serve the atom's kind, parameters exist and have
   the right dimension and shape; each controller is designed on the model (a hold whose
   linearisation is not stabilisable, or whose bounded-input region of attraction is empty,
   is an error); triggers compile; a move's ending ``in roa(X)`` names a hold at its target;
4. the string: ``run`` and ``choreography`` items are expanded (``repeat``, sub-choreographies,
   per-use durations) and **the stationary-point rule** is enforced: each atom begins at the
   stationary point where the previous one ended (points on angle coordinates compare modulo
   2 pi; turn atoms add to the winding number, which is tracked); a repeat body ends where it
   begins; the first atom starts at the plant's start point.

The rule is what makes DMDL context sensitive (thesis Section 2.2, Def. 2.2.1/2.2.2, Fig. 2.3).
"""

from __future__ import annotations

__all__ = ["CheckResult", "check_source", "check_file", "check_bytes", "check_script",
           "ScriptFileError", "DECLARATION_KEYWORDS"]

import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmdl.automaton import guards as G
from dmdl.automaton.plan import DEFAULT_ATOM_LIMIT_S, AtomPlan, Plan
from dmdl.checker.runtime import CompileError, RuntimeNames, compile_expr
from dmdl.control import library
from dmdl.control.certify import CertifiedRegion
from dmdl.errors import DmdlError, did_you_mean, plural
from dmdl.parser import ast
from dmdl.parser.diagnostics import Diagnostic, ScriptErrors
from dmdl.parser.expr import Value, evaluate
from dmdl.plants import CATALOGUE, PlantEntryPointError, model_class
from dmdl.plants import names as plant_names
from dmdl.plants.base import Plant

DEFAULT_RATE_HZ = 60.0
MAX_USES = 200_000  # expanded string length: a repeat bomb is an error, not a hang
MAX_EXPANDED = 1_000_000  # atom uses expanded in all: the run, and each choreography checked alone
MAX_TURNS = 10_000  # the most turns one turn atom may make (a count of 1e300 is an error)
MAX_REPORTED = 50  # diagnostics rendered or put in --json; the rest are counted
MAX_KEPT = 1_000  # diagnostics a check keeps; past that they are only counted (memory, time)
MAX_DESIGNS = 1_000  # distinct model computations (point stationarity, designs): ~2.5 ms each
#: what numerics raise on a model or weights far out of range (m2l2 = -1e308, Q of 1e308): each
#: becomes a located design error, never a crash
NUMERIC_ERRORS = (np.linalg.LinAlgError, ArithmeticError, ValueError)
#: The one tolerance on points, in the state's own units (rad, rad/s...), angles compared
#: wrapped: two points closer than this (max-norm of the wrapped difference) are the same
#: point, and a point is stationary when it is this close to stationary to first order (its
#: smallest residual |f(x, u)| is at most STATE_TOL * max(1, ||A||), A the Jacobian there).
#: Neither loosens as a coordinate grows: x = 1000000.25 is judged like x = 0.25.
STATE_TOL = 1e-6
STATIONARY_TOL = STATE_TOL  # (the former name)
#: how far a start state may be from the point where a first atom without a region (a move,
#: a turn) begins: not proven, a convention (docs/language.md, "What `dmdl check` guarantees")
START_RADIUS = 0.25
#: hints for the design errors dmdl/control raises, by code
_DESIGN_HINTS = {
    "unstable-sampled": "raise the script's `rate`, or design the hold on the sampled loop with `dlqr(...)`",
    "not-stabilisable": "choose another point or controller: the linearisation cannot be stabilised there",
    "not-stabilising": "the gain does not stabilise the point: change it, or use lqr(...)",
    "wrong-shape": "the parameters of {cname} and their shapes: `dmdl controllers {cname}`",
    "bad-parameter": "the parameters of {cname} and their ranges: `dmdl controllers {cname}`",
    "bound-exceeded": "lower the parameter named, or raise the input bound",
    "cannot-turn": "turn at a stable equilibrium, where the link rests (down): `dmdl controllers {cname}`",
    "wrong-plant": "what each controller serves: `dmdl controllers`",
}


@dataclass
class PointInfo:
    name: str
    state: NDArray
    span: ast.Span
    kind: str = "point"  # point or orbit
    u_eq: NDArray | None = None
    orbit: ast.OrbitDecl | None = None


@dataclass
class AtomInfo:
    decl: ast.Atom
    name: str
    kind: str
    source: str | None  # None: context free (MDL affine atom)
    target: str | None
    turns: int = 0
    design: library.Design | None = None
    duration: float | None = None
    until: G.GuardSpec | None = None
    handles_exit: bool = False
    ok: bool = True


@dataclass
class CheckResult:
    """The outcome of a check: ``ok``, every diagnostic, and when valid the plan to run."""

    ok: bool
    diagnostics: list[Diagnostic]
    source: str
    filename: str
    script: ast.Script | None = None
    plan: Plan | None = None
    atoms: list[dict[str, Any]] = field(default_factory=list)
    plant: Plant | None = None
    info: dict[str, Any] = field(default_factory=dict)
    #: diagnostics found beyond the :data:`MAX_KEPT` kept in ``diagnostics`` (only counted)
    dropped: int = 0

    @property
    def not_shown(self) -> int:
        """How many diagnostics :meth:`render` and :meth:`to_json` leave out (beyond the first
        :data:`MAX_REPORTED`)."""
        return max(len(self.diagnostics) - MAX_REPORTED, 0) + self.dropped

    @property
    def n_errors(self) -> int:
        """Every error found, shown or not."""
        return sum(d.severity == "error" for d in self.diagnostics) + self.dropped

    def render(self) -> str:
        """The first :data:`MAX_REPORTED` diagnostics, then a line counting the rest."""
        out = "\n".join(d.render(self.source) for d in self.diagnostics[:MAX_REPORTED])
        if self.not_shown:
            out += f"\n... and {plural(self.not_shown, 'more diagnostic')} not shown"
        return out

    def to_json(self) -> dict[str, Any]:
        shown = self.diagnostics[:MAX_REPORTED]
        out: dict[str, Any] = {
            "ok": self.ok,
            "errors": [_contract(d) for d in shown if d.severity == "error"],
            "warnings": [_contract(d) for d in shown if d.severity == "warning"],
            "atoms": self.atoms,
        }
        if self.not_shown:
            out["not_shown"] = self.not_shown
        if self.plan is not None:
            out["regions"] = _regions(self.plan)
        return out


def _regions(plan: Plan) -> dict[str, Any]:
    """Each hold's regions for ``--json``: the certified one that guards and invariants use (with
    its certificate), and the linear ``L`` of Thm 4.1.2 (``roa_linear``)."""
    out: dict[str, Any] = {}
    for a in plan.atoms:
        r = a.region
        if a.kind != "hold" or r is None or a.name in out:
            continue
        linear = getattr(r, "linear", None)
        out[a.name] = {
            "roa": r.describe(),
            "roa_linear": (linear or r).describe(),
            "certificate": getattr(r, "certificate", None),
        }
    return out


class _Checker:
    def __init__(self, script: ast.Script):
        self.script = script
        self.diags: list[Diagnostic] = []
        self.plant: Plant | None = None
        self.rate = DEFAULT_RATE_HZ
        self.points: dict[str, PointInfo] = {}
        self.atoms: dict[str, AtomInfo] = {}
        self.choreos: dict[str, ast.ChoreographyDecl] = {}
        self.energy: Callable[[Any], float] | None = None
        self.rejected_points: set[str] = set()  # defined, but invalid (reported once, there)
        self._cycles: set[frozenset[str]] = set()
        # every atom the script defines, valid or not (a use of an invalid one is not "unknown")
        self.script_atom_names: set[str] = {a.name.id for a in script.atoms}
        # where the string being checked starts (set by check_script; None: not known)
        self.start_point: str | None = None
        # samples between measuring and applying a command (the rig's 1; simulation 0)
        self.delay_samples = 0
        self.live = False  # checking a REPL fragment against where the plant is now
        # what the last checked string resolved to: its atom uses and the final winding
        self.resolved: list[dict[str, Any]] = []
        self.final_winding: list[int] | None = None
        self.dropped = 0  # diagnostics past MAX_KEPT: counted, not kept
        self._bridges: dict[tuple[str, str], str | None] = {}
        self._same: dict[tuple[str, str], bool] = {}
        self.expanded = 0  # atom uses appended by every expansion (see MAX_EXPANDED)
        self._overlong: set[str] = set()  # choreographies longer than MAX_USES on their own
        self._computed: set[Any] = set()  # the model computations run (see _budget)
        self._budget_reported = False
        self._residuals: dict[bytes, tuple[float, NDArray]] = {}
        self._designs: dict[Any, library.Design | BaseException] = {}

    # -- reporting -------------------------------------------------------------------------

    def error(self, code: str, message: str, span: ast.Span, hint: str | None = None,
              related: tuple[tuple[ast.Span, str], ...] = ()) -> None:
        if len(self.diags) >= MAX_KEPT:
            self.dropped += 1
            return
        self.diags.append(Diagnostic(code, message, span, hint, related))

    def repeated(self, seen: dict[str, ast.Span], name: str, span: ast.Span, code: str, message: str,
                 first: str = "first defined here") -> bool:
        """True (and reported) when ``name`` was seen before; else remember where it stands."""
        if name in seen:
            self.error(code, message, span, related=((seen[name], first),))
            return True
        seen[name] = span
        return False

    def warn(self, code: str, message: str, span: ast.Span, hint: str | None = None) -> None:
        if len(self.diags) >= MAX_KEPT:
            self.dropped += 1
            return
        self.diags.append(Diagnostic(code, message, span, hint, severity="warning"))

    def _absorb(self, exc: ScriptErrors) -> None:
        room = max(MAX_KEPT - len(self.diags), 0)
        self.diags.extend(exc.diagnostics[:room])
        self.dropped += max(len(exc.diagnostics) - room, 0)

    def value(self, e: ast.Expr) -> Value | None:
        try:
            return evaluate(e)
        except ScriptErrors as exc:
            self._absorb(exc)
            return None

    def convert(self, e: ast.Expr, how: Callable[[Value], Any]) -> Any:
        v = self.value(e)
        if v is None:
            return None
        try:
            return how(v)
        except ScriptErrors as exc:
            self._absorb(exc)
            return None

    # -- 1. the plant ----------------------------------------------------------------------

    def check_plant(self) -> None:
        decl = self.script.plant
        name = decl.name.id
        known = CATALOGUE if name in CATALOGUE else plant_names()  # entry points only when needed
        if name not in known:
            guess = did_you_mean(name, known)
            self.error("unknown-plant", f"unknown plant {name!r}", decl.name.span,
                       f"did you mean {guess!r}?" if guess else f"plants: {', '.join(known)} (see `dmdl plants`)")
            return
        try:
            cls = model_class(name)
        except PlantEntryPointError as exc:
            self.error("bad-plugin", str(exc), decl.name.span, "`dmdl plants` lists the plants that load")
            return
        params: dict[str, float] = {}
        seen: dict[str, ast.Span] = {}
        for kw in decl.params:
            key = kw.name.id
            if self.repeated(seen, key, kw.name.span, "duplicate-parameter", f"parameter {key} given twice",
                             "first given here"):
                continue
            if key not in cls.defaults:
                guess = did_you_mean(key, cls.defaults)
                valid = ", ".join(cls.defaults) or "none"
                self.error("unknown-parameter", f"{name} has no parameter {key!r}", kw.name.span,
                           f"did you mean {guess!r}?" if guess else f"parameters of {name}: {valid}")
                continue
            v = self.convert(kw.value, Value.as_number)
            if v is not None:
                params[key] = v
        bounds = list(cls.default_u_max)
        seen_in: dict[str, ast.Span] = {}
        for ib in decl.inputs:
            iname = ib.input.id
            if iname not in cls.input_names:
                guess = did_you_mean(iname, cls.input_names)
                self.error("unknown-input", f"{name} has no input {iname!r}", ib.input.span,
                           f"did you mean {guess!r}?" if guess else f"inputs of {name}: {', '.join(cls.input_names)}")
                continue
            if self.repeated(seen_in, iname, ib.span, "duplicate-bound", f"input {iname} bounded twice",
                             "first bound here"):
                continue
            v = self.value(ib.bound)
            if v is None:
                continue
            if not v.is_scalar:
                self.error("wrong-shape", f"expected one number for the bound of {iname}, got {v.describe()}", ib.bound.span)
                continue
            want = cls.input_dimension
            dim = (v.dim.time, v.dim.angle)
            if dim != (0, 0) and dim != want:
                # the bound has the dimension of the input: 20 Hz, 20 rad/s or 20 deg is not an
                # acceleration, and 20 deg would silently become 0.349
                self.error("wrong-dimension", f"expected an input bound {_dimension_words(want)}, got "
                           f"{v.describe()}", ib.bound.span, _bound_hint(cls, iname, want))
                continue
            if not (v.data > 0) or not math.isfinite(v.data):
                self.error("bad-bound", f"the input bound must be > 0, got {v.data:g}", ib.bound.span,
                           f"write `|{iname}| <= {abs(v.data) if v.data else 1:g}`")
                continue
            bounds[cls.input_names.index(iname)] = float(v.data)
        if decl.rate is not None:
            r = self.convert(decl.rate, Value.as_frequency)
            if r is not None:
                if r <= 0 or not math.isfinite(r):
                    self.error("bad-rate", f"the control rate must be > 0, got {r:g} Hz", decl.rate.span)
                elif r > 100_000:
                    self.error("bad-rate", f"a control rate of {r:g} Hz is beyond any rig", decl.rate.span,
                               "rigs sample at 50-1000 Hz")
                else:
                    self.rate = r
        try:
            self.plant = cls(u_max=bounds, **params)
        except DmdlError as exc:
            self.error("bad-plant", str(exc), decl.span)
            return
        bad = _model_not_finite(self.plant)
        if bad is not None:
            self.error("bad-plant", f"{name}: the model with these parameters is not finite ({bad})", decl.span,
                       f"are the parameters in range? their defaults: `dmdl plants {name}`")
            self.plant = None
            return
        try:
            from dmdl.control.swingup import link_energy

            self.energy = link_energy(self.plant)  # type: ignore[assignment]
        except (DmdlError, *NUMERIC_ERRORS):
            self.energy = None

    # -- 2. points and orbits ---------------------------------------------------------------

    def state_of(self, node: ast.StateLiteral | ast.Expr) -> NDArray | None:
        plant = self.plant
        assert plant is not None
        if isinstance(node, ast.StateLiteral):
            x = np.zeros(plant.n_states)
            seen: dict[str, ast.Span] = {}
            ok = True
            for c in node.coords:
                n = c.name.id
                if n not in plant.state_names:
                    guess = did_you_mean(n, plant.state_names)
                    self.error("unknown-state", f"{plant.name} has no state {n!r}", c.name.span,
                               f"did you mean {guess!r}?" if guess else f"states: {', '.join(plant.state_names)}")
                    ok = False
                    continue
                if self.repeated(seen, n, c.name.span, "duplicate-coordinate", f"coordinate {n} given twice",
                                 "first given here"):
                    ok = False
                    continue
                v = self.value(c.value)
                if v is None:
                    ok = False
                    continue
                if not v.is_scalar or v.dim.time > 0:
                    hint = "an angle is a plain number, `pi`, or has rad/deg" if n in plant.angles else None
                    if not v.is_scalar:
                        self.error("wrong-shape", f"expected a number for {n}, got {v.describe()}", c.value.span, hint)
                    else:
                        self.error("wrong-dimension", f"expected a value for {n}, got {v.describe()}", c.value.span, hint)
                    ok = False
                    continue
                x[plant.state_index(n)] = float(v.data)
            return x if ok else None
        vec = self.convert(node, lambda v: v.as_vector(plant.n_states))
        return None if vec is None else np.asarray(vec, dtype=float)

    def check_points(self) -> None:
        plant = self.plant
        assert plant is not None
        # the plant's named equilibria are points of every script, unless redeclared
        for name, xe in plant.equilibria.items():
            self.points[name] = PointInfo(name, xe, self.script.plant.name.span, "equilibrium")
        declared: dict[str, ast.Span] = {}
        for p in self.script.points:
            name = p.name.id
            if self.repeated(declared, name, p.name.span, "duplicate-point", f"point {name} is defined twice"):
                continue
            x = self.state_of(p.value)
            if x is None:
                self.rejected_points.add(name)
                continue
            if not self._budget(("point", x.tobytes()), p.name.span):
                self.rejected_points.add(name)
                continue
            try:
                r, u = self._stationary(x)
            except NUMERIC_ERRORS as exc:
                r, u = math.nan, np.zeros(plant.n_inputs)
                why = f" ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else 'no detail'})"
            else:
                why = ""
            if not (math.isfinite(r) and np.all(np.isfinite(u))):
                self.error("not-stationary", f"point {name}: the model cannot be evaluated there{why}: "
                           "its dynamics are not finite", p.value.span,
                           "are the point's coordinates and the plant's parameters in range?")
                self.rejected_points.add(name)
                continue
            if r > self._stationary_tol(x, u):
                near = min(plant.equilibria.items(), key=lambda kv: float(np.linalg.norm(plant.difference(x, kv[1]))),
                           default=None)
                hint = f"the nearest equilibrium of {plant.name} is {near[0]} = {_fmt_state(plant, near[1])}" if near else None
                self.error("not-stationary",
                           f"point {name} is not stationary for any |u| <= {_fmt_bound(plant.u_max)}: "
                           f"the smallest |f(x, u)| is {r:.3g}", p.value.span, hint)
                self.rejected_points.add(name)
                continue
            self.points[name] = PointInfo(name, x, p.name.span, u_eq=u if np.any(np.abs(u) > 1e-12) else None)
        for o in self.script.orbits:
            name = o.name.id
            if self.repeated(declared, name, o.name.span, "duplicate-point", f"{name} is already defined"):
                continue
            around = None
            if o.around is not None:
                if o.around.id not in self.points:
                    self._unknown("point", o.around.id, o.around.span, self.points)
                    continue
                around = self.points[o.around.id].state
            cname = o.controller.name.id
            if cname not in library.CONTROLLERS:
                self._unknown_controller(cname, o.controller.name.span)
                continue
            self.points[name] = PointInfo(name, around if around is not None else np.zeros(plant.n_states),
                                          o.name.span, "orbit", orbit=o)

    def _unknown(self, kind: str, name: str, span: ast.Span, valid: Any, extra: str = "") -> None:
        guess = did_you_mean(name, list(valid))
        names = ", ".join(sorted(valid))
        self.error(f"unknown-{kind}", f"unknown {kind} {name!r}{extra}", span,
                   f"did you mean {guess!r}?" if guess else (f"{kind}s: {names}" if names else f"no {kind}s are defined"))

    # -- 3. atoms --------------------------------------------------------------------------

    def check_atoms(self) -> None:
        declared: dict[str, ast.Span] = {}
        for a in self.script.atoms:
            name = a.name.id
            if self.repeated(declared, name, a.name.span, "duplicate-atom", f"atom {name} is defined twice"):
                continue
            info = self._atom_info(a)
            if info is not None:
                self.atoms[name] = info
        # designs and triggers need every atom's kind known (in roa(X) may name a later atom)
        for info in self.atoms.values():
            self._design(info)
        for info in self.atoms.values():
            self._triggers(info)

    def _point(self, n: ast.Name, *, orbit_ok: bool = False, point_ok: bool = True) -> str | None:
        p = self.points.get(n.id)
        if p is None and n.id in self.rejected_points:
            return None  # already reported where it is defined
        if p is None:
            valid = [k for k, v in self.points.items() if (v.kind == "orbit") == (orbit_ok and not point_ok) or
                     (orbit_ok and point_ok)]
            self._unknown("point" if point_ok else "orbit", n.id, n.span, valid)
            return None
        if p.kind == "orbit" and not orbit_ok:
            self.error("orbit-not-point", f"{n.id} is a periodic orbit, not a point", n.span,
                       "hold a point; to follow an orbit write `circle ORBIT with ...`")
            return None
        if p.kind != "orbit" and not point_ok:
            self.error("point-not-orbit", f"{n.id} is a point, not a periodic orbit", n.span,
                       "declare the orbit with `orbit NAME = circling(...) around POINT`")
            return None
        return n.id

    def _atom_info(self, a: ast.Atom) -> AtomInfo | None:
        if isinstance(a, ast.HoldAtom):
            p = self._point(a.point)
            info = AtomInfo(a, a.name.id, "hold", p, p)
        elif isinstance(a, ast.MoveAtom):
            s = self._point(a.source, orbit_ok=True)
            t = self._point(a.target, orbit_ok=True)
            info = AtomInfo(a, a.name.id, "move", s, t)
            if a.until is None and a.duration is None:
                self.error("move-never-ends", f"move {a.name.id} has no ending guard", a.span,
                           f"end it on a guard: `... until in roa(ATOM)` or `... until near {a.target.id} within 0.1`")
                info.ok = False
        elif isinstance(a, ast.TurnAtom):
            p = self._point(a.point)
            n = self.convert(a.count, lambda v: v.as_integer())
            if n is not None and abs(n) > MAX_TURNS:
                self.error("out-of-range", f"a turn atom turns at most {MAX_TURNS:,} times either way, got "
                           f"{float(n):.3g}", a.count.span, "split the turns with `repeat`")
                n = None
            info = AtomInfo(a, a.name.id, "turn", p, p, turns=n or 0)
            if n is None:
                info.ok = False
            elif n == 0:
                self.error("zero-turns", "a turn atom must turn at least once (or -1 for the other way)", a.count.span)
                info.ok = False
        elif isinstance(a, ast.CircleAtom):
            o = self._point(a.orbit, orbit_ok=True, point_ok=False)
            info = AtomInfo(a, a.name.id, "circle", o, o)
        elif isinstance(a, ast.AffineAtom):
            info = AtomInfo(a, a.name.id, "affine", None, None)
        else:  # pragma: no cover - the parser builds only these
            return None
        if a.duration is not None:
            d = self.convert(a.duration.value, Value.as_time)
            if d is not None and d <= 0:
                self.error("bad-duration", f"a duration must be > 0, got {d:g} s", a.duration.span)
                info.ok = False
            elif d is not None:
                info.duration = d
            else:
                info.ok = False
        if (info.kind in ("hold", "move", "turn", "circle") and info.source is None):
            info.ok = False
        return info

    def _controller_params(self, call: ast.ControllerCall, cspec: library.ControllerSpec) -> dict[str, Any] | None:
        params: dict[str, Any] = {}
        ok = True
        seen: dict[str, ast.Span] = {}
        for kw in call.kwargs:
            key = kw.name.id
            if self.repeated(seen, key, kw.name.span, "duplicate-parameter", f"parameter {key} given twice",
                             "first given here"):
                ok = False
                continue
            ps = cspec.params.get(key)
            if ps is not None and ps.kind == "names":
                # the output map y = (theta1, theta2) of an affine atom: state names, not a value
                idx = self._state_names(kw.value)
                if idx is None:
                    ok = False
                else:
                    params[key] = idx
                continue
            if ps is None:
                guess = did_you_mean(key, cspec.params)
                self.error("unknown-parameter", f"{cspec.name} has no parameter {key!r}", kw.name.span,
                           f"did you mean {guess!r}?" if guess else
                           f"parameters of {cspec.name}: {', '.join(cspec.params) or 'none'}")
                ok = False
                continue
            conv = {
                "number": Value.as_number, "time": Value.as_time, "frequency": Value.as_frequency,
                "angle": Value.as_angle, "int": lambda v: v.as_integer(),
                "vector": lambda v: v.as_vector(), "matrix": lambda v: v.as_matrix(),
            }[ps.kind]
            if ps.kind == "matrix":
                conv = _matrix_or_scalar
            val = self.convert(kw.value, conv)
            if val is None:
                ok = False
                continue
            params[key] = val
        for key, ps in cspec.params.items():
            if ps.required and key not in params:
                self.error("missing-parameter", f"{cspec.name} needs the parameter {key}", call.span,
                           f"{key}: {ps.doc}")
                ok = False
        return params if ok else None

    def _state_names(self, value: ast.Expr) -> tuple[int, ...] | None:
        """The state indices an output map names (``y = (theta1, theta2)``), or None (reported)."""
        plant = self.plant
        assert plant is not None
        items = value.items if isinstance(value, (ast.Tuple, ast.Vector)) else (value,)
        out: list[int] = []
        for it in items:
            if not isinstance(it, ast.Name):
                self.error("bad-output-map", "the output map y of an affine atom is a list of state names",
                           it.span, "write `y = (theta1, theta2)`")
                return None
            if it.id not in plant.state_names:
                self._unknown("state", it.id, it.span, plant.state_names)
                return None
            out.append(plant.state_index(it.id))
        if len(set(out)) != len(out):
            self.error("bad-output-map", "the output map names a state twice", value.span)
            return None
        return tuple(out)

    def _design(self, info: AtomInfo) -> None:
        plant = self.plant
        assert plant is not None
        a = info.decl
        call = a.call if isinstance(a, ast.AffineAtom) else a.controller
        cname = call.name.id
        cspec = library.CONTROLLERS.get(cname)
        if cspec is None:
            self._unknown_controller(cname, call.name.span)
            info.ok = False
            return
        src = self.points[info.source] if info.source else None
        tgt = self.points[info.target] if info.target else None

        def request(params: dict[str, Any]) -> library.DesignRequest:
            r = library.DesignRequest(
                plant=plant, kind=info.kind,
                source=src.state if src else np.zeros(plant.n_states),
                target=tgt.state if tgt else np.zeros(plant.n_states),
                u_max=plant.u_max, rate_hz=self.rate, params=params, turns=info.turns,
                u_eq=tgt.u_eq if tgt else None, delay_samples=self.delay_samples,
            )
            if tgt is not None and tgt.kind == "orbit" and tgt.orbit is not None:
                r.params.setdefault("orbit", tgt.orbit)
            return r

        why: str | None = None
        if info.kind not in cspec.kinds or cspec.refuses_plant(plant) is not None:
            why = cspec.refuses(request({}))  # the kind and the plant: no points needed
        elif info.ok:
            why = self._refuses(cspec, request({}))  # the move itself, between its points
        if why is not None:
            self.error("wrong-controller", f"{info.kind} {info.name}: {cname} cannot serve it: {why}",
                       call.name.span, self._serving_hint(info, request))
            info.ok = False
            return
        params = self._controller_params(call, cspec)
        if params is None or not info.ok:
            info.ok = False
            return
        req = request(params)
        key = _design_key(cname, req)
        if not self._budget(key if key is not None else ("design", id(info)), call.span):
            info.ok = False
            return
        try:
            info.design = self._designed(cname, req, key)
        except DmdlError as exc:
            # the error says what it is (exc.code) and which parameter is at fault (exc.param):
            # point at that parameter's value when the script gives it, else at the call
            msg = str(exc)
            code = exc.code if exc.code != "error" else "design-failed"
            kw = call.kwarg(exc.param) if exc.param else None
            if kw is not None:
                self.error(code, f"{cname}: {msg}", kw.value.span, _design_hint(code, cname))
            else:
                where = f"{info.kind} {info.name}"
                hint = _design_hint(code, cname)
                if exc.param and exc.param in plant.params:
                    where += f" (plant parameter {exc.param} = {plant.params[exc.param]:g})"
                    hint = f"the plant's parameters and their defaults: `dmdl plants {plant.name}`"
                self.error(code, f"{where}: {msg}", call.span, hint or (
                    "choose another point or controller, or other weights" if info.kind == "hold" else None))
            info.ok = False
            return
        except NUMERIC_ERRORS as exc:  # (after DmdlError: a ParameterError is a ValueError too)
            detail = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            self.error("design-failed", f"{info.kind} {info.name}: the design on the model failed "
                       f"numerically ({type(exc).__name__}: {detail})", call.span,
                       "are the plant's parameters and the controller's weights in range?")
            info.ok = False
            return
        region = info.design.region
        if info.kind == "hold" and region is not None and region.empty:
            if np.any(region.u_eff <= 0.0):
                why, hint = (f"the point's feed-forward u_eq = {_fmt_bound(region.u_eq)} uses the whole bound",
                             "the point needs more input than the bound leaves to the feedback")
            else:
                why, hint = ("the bound is too small for any state to fit: its square underflows",
                             "give an input bound in the plant's units, e.g. `input |u| <= 20 rad/s^2`")
            self.error("empty-region", f"hold {info.name}: the region of attraction under |u| <= "
                       f"{_fmt_bound(plant.u_max)} is empty ({why})", call.span, hint)
            info.ok = False

    def _unknown_controller(self, cname: str, span: ast.Span) -> None:
        """A controller name that is not usable: a plugin's that does not load (its error), or unknown."""
        try:
            library.spec(cname)
        except library.ControllerEntryPointError as exc:
            self.error(exc.code, str(exc), span, "`dmdl controllers` lists the controllers that load")
            return
        except DmdlError:
            pass
        self._unknown("controller", cname, span, library.CONTROLLERS)

    def _refuses(self, cspec: library.ControllerSpec, req: library.DesignRequest) -> str | None:
        try:
            return cspec.refuses(req)
        except (DmdlError, *NUMERIC_ERRORS) as exc:  # a predicate that cannot judge this plant
            return str(exc)

    def _serving_hint(self, info: AtomInfo, request: Callable[[dict[str, Any]], library.DesignRequest]) -> str:
        """The controllers that can serve this atom, judged by each one's own predicate (so a
        hint never names a controller that would then refuse), or where to look."""
        plant = self.plant
        assert plant is not None
        if info.source is not None and info.target is not None:
            fits = [c.name for c in library.CONTROLLERS.values() if self._refuses(c, request({})) is None]
        else:
            fits = [c.name for c in library.CONTROLLERS.values() if info.kind in c.kinds
                    and c.refuses_plant(plant) is None]
        what = f"{info.kind} {info.source} -> {info.target}" if info.kind == "move" else f"{info.kind}"
        if fits:
            return f"controllers that can make this {what} on {plant.name}: {', '.join(fits)}"
        return (f"no controller of dmdl makes this {what} on {plant.name}; `dmdl controllers` lists the "
                "plants and moves each one serves")

    def _triggers(self, info: AtomInfo) -> None:
        a = info.decl
        if a.until is None or not info.ok:
            return
        spec = self.trigger(a.until, info)
        if spec is not None:
            info.until = spec

    def trigger(self, t: ast.Trigger, owner: AtomInfo) -> G.GuardSpec | None:
        """The specification of trigger ``t``, plain data that :func:`dmdl.automaton.guards.lower`
        makes fresh guards of (or None after reporting errors)."""
        plant = self.plant
        assert plant is not None
        names = RuntimeNames(plant.state_names, plant.input_names, self.energy)
        text = _source_text(self.script.source, t.span)
        try:
            if isinstance(t, ast.After):
                T = self.convert(t.duration, Value.as_time)
                if T is None:
                    return None
                if not T > 0:
                    # `after 0 s` fires at once and `after -2 s` before the atom began
                    self.error("bad-duration", f"a duration must be > 0, got {T:g} s", t.duration.span)
                    return None
                return G.AfterSpec(T)
            if isinstance(t, ast.Compare):
                # compiled here for the located errors; lowering compiles the same expressions again
                compile_expr(t.left, names), compile_expr(t.right, names)
                return G.CompareSpec(t.left, t.op, t.right, text, tuple(names.states), tuple(names.inputs),
                                     names.energy)
            if isinstance(t, ast.Crosses):
                n = t.coord.id
                if n not in plant.state_names:
                    self._unknown("state", n, t.coord.span, plant.state_names)
                    return None
                i = plant.state_index(n)
                v = self.convert(t.value, Value.as_number)
                if v is None:
                    return None
                direction = {"upward": 1, "downward": -1, None: 0}[t.direction]
                return G.CrossingSpec(i, float(v), n in plant.angles, direction, text)
            if isinstance(t, ast.InRoa):
                target = self.atoms.get(t.atom.id)
                if target is None:
                    self._unknown("atom", t.atom.id, t.atom.span, self.atoms)
                    return None
                if target.kind != "hold":
                    self.error("roa-not-hold", f"in roa({t.atom.id}): {t.atom.id} is a {target.kind} atom; "
                               "only holds have a region of attraction", t.atom.span)
                    return None
                if target.design is None or target.design.region is None:
                    self.error("no-region", f"in roa({t.atom.id}): the hold has no region of attraction "
                               "(its design failed or its controller has none)", t.atom.span)
                    return None
                if owner.kind == "move" and owner.target is not None and target.source is not None \
                        and not self.same_point(owner.target, target.source):
                    self.error("guard-wrong-point",
                               f"move {owner.name} goes to {owner.target}, but its guard names the hold "
                               f"{t.atom.id} at {target.source}", t.atom.span,
                               f"end the move on a hold at {owner.target}",
                               related=((target.decl.span, f"{t.atom.id} holds {target.source}"),))
                    return None
                region = target.design.region
                if owner.name == target.name:
                    owner.handles_exit = True
                return G.InRegionSpec(target.name, region, text)
            if isinstance(t, ast.Near):
                p = self.points.get(t.point.id)
                if p is None:
                    self._unknown("point", t.point.id, t.point.span, self.points)
                    return None
                if p.kind == "orbit":
                    # the distance to an orbit is not the distance to the point it goes around
                    self.error("orbit-not-point", f"near {t.point.id}: {t.point.id} is a periodic orbit, not a "
                               "point; `near` measures the distance to a point", t.point.span,
                               "end on the orbit's states instead, e.g. `until abs(wrap(theta3)) <= 0.3 and "
                               "abs(theta3_dot) >= 2`")
                    return None
                r = self.convert(t.radius, Value.as_number)
                if r is None:
                    return None
                if r <= 0:
                    self.error("bad-radius", f"a radius must be > 0, got {r:g}", t.radius.span)
                    return None
                return G.NearSpec(p.name, tuple(float(q) for q in p.state), float(r), text)
            if isinstance(t, (ast.And, ast.Or)):
                parts = [self.trigger(o, owner) for o in t.operands]
                if any(p is None for p in parts):
                    return None
                cls = G.AllSpec if isinstance(t, ast.And) else G.AnySpec
                return cls(tuple(p for p in parts if p is not None), text)
            if isinstance(t, ast.Not):
                inner = self.trigger(t.operand, owner)
                if inner is None:
                    return None
                if isinstance(t.operand, ast.Crosses):
                    self.error("not-crossing", "`not` of a crossing is always true between crossings", t.span,
                               "negate a comparison instead, e.g. `not theta2 > 0.5`")
                    return None
                if isinstance(t.operand, ast.InRoa) and t.operand.atom.id == owner.name:
                    owner.handles_exit = True
                return G.NotSpec((inner,), text)
        except CompileError as exc:
            self.error(exc.code, exc.message, exc.span, exc.hint)
            return None
        self.error("bad-trigger", "this trigger cannot be used here", t.span)  # pragma: no cover
        return None

    # -- 4. the string ----------------------------------------------------------------------

    def same_point(self, a: str, b: str) -> bool:
        if a == b:
            return True
        key = (a, b)
        if key not in self._same:  # 200,000 uses compare the same few pairs
            self._same[key] = self._same_point(a, b)
        return self._same[key]

    def _same_point(self, a: str, b: str) -> bool:
        pa, pb = self.points.get(a), self.points.get(b)
        if pa is None or pb is None or pa.kind == "orbit" or pb.kind == "orbit":
            return False
        assert self.plant is not None
        return bool(np.max(np.abs(self.plant.difference(pa.state, pb.state))) <= STATE_TOL)

    def expand(self, items: tuple[ast.Item, ...], stack: tuple[str, ...], out: list[tuple[AtomInfo, ast.Node, float | None]],
               outer_duration: float | None = None) -> bool:
        """Flatten a sequence into ``out`` as (atom, the use's node, duration); False on errors."""
        ok = True
        for it in items:
            if len(out) > MAX_USES:
                self.error("too-long", f"the expanded string has more than {MAX_USES} atoms", it.span,
                           "lower the repeat counts")
                return False
            if self.expanded > MAX_EXPANDED:
                self.error("too-long", f"the run and the choreographies expand to more than {MAX_EXPANDED:,} "
                           "atom uses in all", it.span, "lower the repeat counts, or use fewer choreographies")
                return False
            if isinstance(it, ast.AtomRef) or isinstance(it, ast.ChoreoRef):
                n = it.name.id
                dur = None
                if it.duration is not None:
                    dur = self.convert(it.duration.value, Value.as_time)
                    if dur is not None and dur <= 0:
                        self.error("bad-duration", f"a duration must be > 0, got {dur:g} s", it.duration.span)
                        ok = False
                if n in self.atoms:
                    out.append((self.atoms[n], it, dur))
                    self.expanded += 1
                elif n in self._overlong:  # expanded once already: too long on its own
                    self.error("too-long", f"choreography {n} expands to more than {MAX_USES} atoms", it.span,
                               "lower the repeat counts")
                    return False
                elif n in self.choreos:
                    if n in stack:
                        cycle = frozenset(stack[stack.index(n):])
                        if cycle not in self._cycles:
                            self._cycles.add(cycle)
                            self.error("recursive-choreography", f"choreography {n} uses itself" + (
                                f" (through {', '.join(stack[stack.index(n) + 1:])})" if len(cycle) > 1 else ""),
                                it.name.span, related=((self.choreos[n].name.span, f"{n} is defined here"),))
                        ok = False
                        continue
                    start = len(out)
                    ok &= self.expand(self.choreos[n].items, stack + (n,), out)
                    if len(out) - start > MAX_USES:
                        self._overlong.add(n)
                    if dur is not None and len(out) > start:
                        # a duration on a choreography's use bounds its last atom
                        a, node, _ = out[-1]
                        out[-1] = (a, node, dur)
                else:
                    known = [*self.atoms, *self.choreos]
                    if n not in self.script_atom_names:  # (defined but invalid: reported there)
                        self._unknown("atom", n, it.name.span, known)
                    # a placeholder: where the plant is after it is unknown, and the rule resumes
                    # at the next atom whose point is known
                    out.append((AtomInfo(None, n, "unknown", None, None, ok=False), it, None))  # type: ignore[arg-type]
                    self.expanded += 1
                    ok = False
            elif isinstance(it, ast.Repeat):
                count = int(it.count.value) if float(it.count.value).is_integer() else -1
                if count < 1:
                    self.error("bad-repeat", f"repeat needs a whole number >= 1, got {it.count.text}", it.count.span)
                    ok = False
                    continue
                body: list[tuple[AtomInfo, ast.Node, float | None]] = []
                ok &= self.expand(it.items, stack, body)
                if not body:
                    continue
                if count * len(body) + len(out) > MAX_USES:
                    self.error("too-long", f"repeat {count} makes the string longer than {MAX_USES} atoms",
                               it.count.span, "lower the repeat count")
                    return False
                first, last = body[0][0], body[-1][0]
                if count > 1 and first.source and last.target and not self.same_point(last.target, first.source):
                    self.error("repeat-not-closed",
                               f"the repeat body ends at {last.target} but begins at {first.source}, so it "
                               "cannot follow itself", it.span,
                               self._bridge_hint(last.target, first.source),
                               related=((body[-1][1].span, f"{last.name} ends at {last.target}"),
                                        (body[0][1].span, f"{first.name} begins at {first.source}")))
                    ok = False
                self.expanded += count * len(body)
                for k in range(count):
                    out.extend(body)
                    if k == 0 and count > 1:
                        # the rule is checked on the first pass; later passes repeat it
                        pass
                if it.duration is not None:
                    dur = self.convert(it.duration.value, Value.as_time)
                    if dur is not None and out:
                        a, node, _ = out[-1]
                        out[-1] = (a, node, dur)
            else:  # pragma: no cover
                ok = False
        return ok

    def first_constraining(self, items: tuple[ast.Item, ...]) -> AtomInfo | None:
        """The first atom use of ``items`` with a point of its own (not a context-free affine
        atom), expanded item by item and only looking: errors are reported by the real pass."""
        n_diags, n_dropped, n_expanded = len(self.diags), self.dropped, self.expanded
        try:
            for it in items:
                uses: list[tuple[AtomInfo, ast.Node, float | None]] = []
                self.expand((it,), (), uses)
                for a, _node, _dur in uses:
                    if a.kind == "unknown":
                        return None
                    if a.source is not None:
                        return a
            return None
        finally:
            del self.diags[n_diags:]
            self.dropped, self.expanded = n_dropped, n_expanded

    # -- memoised physics, within a budget ---------------------------------------------------

    def _budget(self, key: Any, span: ast.Span) -> bool:
        """Whether one more model computation (a point's stationarity, a controller design) may
        run: identical ones are computed once; past :data:`MAX_DESIGNS` distinct ones, one
        located ``too-many-designs`` error, and the rest are not checked."""
        if key in self._computed:
            return True
        if len(self._computed) >= MAX_DESIGNS:
            if not self._budget_reported:
                self._budget_reported = True
                self.error("too-many-designs", f"more than {MAX_DESIGNS:,} distinct points and controller "
                           "designs: the points and atoms from here on are not checked", span,
                           "a script needs few: reuse points and atoms (identical ones are designed once)")
            return False
        self._computed.add(key)
        return True

    def _stationary(self, x: NDArray) -> tuple[float, NDArray]:
        """The smallest residual and its input at ``x``, evaluated with the angles wrapped (the
        model is periodic in them; 1e5 rad would cost the residual its digits)."""
        key = x.tobytes()
        if key not in self._residuals:
            assert self.plant is not None
            self._residuals[key] = self.plant.stationary_residual(self.plant.wrap(x))
        return self._residuals[key]

    def _stationary_tol(self, x: NDArray, u: NDArray) -> float:
        """The residual allowed at ``x``: :data:`STATE_TOL` carried to ``f`` by the Jacobian."""
        assert self.plant is not None
        A, _ = self.plant.linearize(self.plant.wrap(x), u)
        scale = float(np.linalg.norm(A, 2)) if np.all(np.isfinite(A)) else math.inf
        return STATE_TOL * max(1.0, scale)

    def _designed(self, cname: str, req: library.DesignRequest, key: Any) -> library.Design:
        """``library.design(cname, req)``, checked finite; an identical request (``key``) is
        designed once, its design or its error reused."""
        cached = self._designs.get(key) if key is not None else None
        plant = req.plant
        gkey = None if key is None else (type(plant).__qualname__, plant.name, tuple(sorted(plant.params.items())),
                                         plant.u_max.tobytes(), key)
        if cached is None and gkey is not None and gkey in _DESIGN_CACHE:
            # designed by an earlier check in this process (the REPL checks every fragment
            # against the same declarations: an LQR is ~20 ms of LAPACK holding the GIL, which
            # the live control thread of a rig cannot spare)
            _DESIGN_CACHE.move_to_end(gkey)
            cached = _DESIGN_CACHE[gkey]
            self._designs[key] = cached
        if cached is None:
            try:
                d = library.design(cname, req)
                _check_design(d)
                cached = d
            except (DmdlError, *NUMERIC_ERRORS) as exc:
                cached = exc
            if key is not None:
                self._designs[key] = cached
                if gkey is not None and isinstance(cached, library.Design) and _cacheable(cname):
                    _DESIGN_CACHE[gkey] = cached
                    while len(_DESIGN_CACHE) > _DESIGN_CACHE_SIZE:
                        _DESIGN_CACHE.popitem(last=False)
        if isinstance(cached, BaseException):
            raise cached.with_traceback(None)
        return cached

    def _bridge_hint(self, frm: str, to: str) -> str | None:
        key = (frm, to)
        if key not in self._bridges:  # once per pair: 10,000 chain breaks need not scan 10,000 atoms each
            self._bridges[key] = self._find_bridge(frm, to)
        return self._bridges[key]

    def _find_bridge(self, frm: str, to: str) -> str | None:
        bridges = [a.name for a in self.atoms.values() if a.ok and a.source and a.target
                   and self.same_point(a.source, frm) and self.same_point(a.target, to)]
        if bridges:
            return f"insert {bridges[0]} ({frm} -> {to}) between them"
        return f"no atom of this script goes from {frm} to {to}: define one, e.g. `atom go = move {frm} -> {to} with ...`"

    def check_string(self, items: tuple[ast.Item, ...], run: ast.RunDecl | None) -> list[tuple[AtomInfo, ast.Node, float | None]] | None:
        uses: list[tuple[AtomInfo, ast.Node, float | None]] = []
        expanded = self.expand(items, (), uses)
        if not uses:
            return uses if expanded else None
        plant = self.plant
        assert plant is not None
        angle_idx = [i for i, n in enumerate(plant.state_names) if n in plant.angles]
        winding = [0] * len(angle_idx)
        reported: set[tuple[str, str, int]] = set()
        prev: tuple[AtomInfo, ast.Node] | None = None
        here: str | None = self.start_point
        self.resolved = []
        ok = True
        for k, (a, node, _dur) in enumerate(uses):
            if a.kind not in ("affine",) and (a.source is None or a.target is None):
                # the atom's own points were rejected (and reported): where it leads is unknown,
                # so the rule cannot be checked across it
                here, prev = None, (a, node)
                ok = False
                continue
            if a.source is not None and here is not None and not self.same_point(here, a.source):
                key = (here, a.name, id(node))
                if key not in reported:
                    reported.add(key)
                    if prev is None and self.live:
                        # a live fragment: the plant is somewhere now, it does not start
                        self.error("start-mismatch",
                                   f"the plant is at {here} now, but the fragment's first atom, {a.name}, "
                                   f"begins at {a.source}", node.span, self._bridge_hint(here, a.source))
                    elif prev is None:
                        self.error("start-mismatch",
                                   f"the plant starts at {here} but the first atom, {a.name}, begins at {a.source}",
                                   node.span, self._bridge_hint(here, a.source),
                                   related=((self.script.plant.span, f"the plant starts at {here}"),))
                    else:
                        pa, pnode = prev
                        self.error("chain-break",
                                   f"{a.name} begins at {a.source}, but the previous atom, {pa.name}, ends at {here}: "
                                   "consecutive atoms must share a stationary point", node.span,
                                   self._bridge_hint(here, a.source),
                                   related=((pnode.span, f"{pa.name} ends at {here}"),
                                            (a.decl.span, f"{a.name} begins at {a.source}")))
                    ok = False
            if a.kind == "turn" and a.target is not None:
                # a pulse-train turn adds 2 pi n to the angle it turns (the link of (2.5))
                link = len(angle_idx) - 1
                if link >= 0:
                    winding[link] += a.turns
            src = a.source if a.source is not None else here
            tgt = a.target if a.target is not None else here
            if k < 2000 or k == len(uses) - 1:
                self.resolved.append({"index": k, "name": a.name, "kind": a.kind, "source": src, "target": tgt,
                                      "winding": list(winding), "line": node.span.line})
            here = tgt
            prev = (a, node)
        self.final_winding = winding
        return uses if ok and expanded else None


_CONTRACT_KEYS = ("file", "line", "column", "end_line", "end_column", "code", "message", "hint",
                  "severity", "related")


def _contract(d: Diagnostic) -> dict[str, Any]:
    """A diagnostic as the ``--json`` contract has it (docs/language.md, "Diagnostics"): exactly
    these ten keys; ``related`` is a list (possibly empty) of located notes, each with ``file,
    line, column, end_line, end_column, message``."""
    j = d.to_json()
    return {k: j.get(k) for k in _CONTRACT_KEYS}


def _dedupe(diags: list[Diagnostic]) -> list[Diagnostic]:
    """One copy of each diagnostic: a choreography checked on its own and again at each use
    (or the run's first item, expanded also to find the start) must not repeat its errors."""
    seen: set[tuple[Any, ...]] = set()
    out = []
    for d in diags:
        key = (d.code, d.span.start_pos, d.span.end_pos, d.message)
        if key not in seen:
            seen.add(key)
            out.append(d)
    return out


def _region_invariant(region: library.Region | CertifiedRegion, name: str) -> G.InRegionSpec:
    """The hold's invariant, as a specification: stay in its region of attraction."""
    what = f"the certified region of attraction of {name}" if isinstance(region, CertifiedRegion) \
        else f"the region of attraction L({name})"
    return G.InRegionSpec(name, region, what)


def _design_hint(code: str, cname: str) -> str | None:
    hint = _DESIGN_HINTS.get(code)
    return None if hint is None else hint.format(cname=cname)


def _dimension_words(want: tuple[int, int] | None) -> str:
    from dmdl.parser.units import Dimension

    if want is None:
        return "as a plain number (the model is normalised)"
    return f"in {Dimension(*want).unit()} or a plain number"


def _bound_hint(cls: type[Plant], iname: str, want: tuple[int, int] | None) -> str:
    from dmdl.parser.units import Dimension

    default = cls.default_u_max[cls.input_names.index(iname)]
    if want is None:
        return f"{cls.name}'s input {iname} is normalised: write e.g. `|{iname}| <= {default:g}`"
    return f"{cls.name}'s input {iname} is in {Dimension(*want).unit()}: write e.g. " \
           f"`|{iname}| <= {default:g} {Dimension(*want).unit()}`"


def _model_not_finite(plant: Plant) -> str | None:
    """Where the model's dynamics or linearisation are not finite (parameters such as
    ``m2l2 = -1e308``), or None: checked at each named equilibrium and at the zero state."""
    u0 = np.zeros(plant.n_inputs)
    for name, x in [("the zero state", np.zeros(plant.n_states)), *plant.equilibria.items()]:
        try:
            f = plant.f(x, u0)
            A, B = plant.linearize(x, u0)
        except NUMERIC_ERRORS as exc:
            return f"at {name}: {type(exc).__name__}"
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
            return f"its dynamics at {name}"
    return None


#: designs shared by the checks of one process, least recently used first (see _designed);
#: keyed by everything a design depends on, plant parameters included (_design_key)
_DESIGN_CACHE: OrderedDict[Any, library.Design] = OrderedDict()
_DESIGN_CACHE_SIZE = 256


def _cacheable(cname: str) -> bool:
    """The built-in controllers' designs depend only on the request; a user's may not."""
    return library.origin(cname) == library.BUILTIN


def _design_key(cname: str, req: library.DesignRequest) -> tuple[Any, ...] | None:
    """What a design depends on, hashable; None when a parameter is not plain data (an orbit)."""
    parts: list[Any] = []
    for k, v in sorted(req.params.items()):
        if isinstance(v, (int, float, str)) or v is None:
            parts.append((k, v))
        elif isinstance(v, np.ndarray) and v.dtype.kind in "fiu":
            parts.append((k, v.shape, v.tobytes()))
        else:
            return None
    u_eq = None if req.u_eq is None else np.asarray(req.u_eq, dtype=float).tobytes()
    return (cname, req.kind, np.asarray(req.source, dtype=float).tobytes(),
            np.asarray(req.target, dtype=float).tobytes(), u_eq, req.rate_hz, req.turns, req.delay_samples,
            tuple(parts))


def _check_design(d: library.Design) -> None:
    """A design whose numbers are not finite (a gain of NaN from weights of 1e308) fails."""
    region = d.region
    parts = [(key, v) for key, v in d.info.items()]
    if region is not None:
        parts += [(f"the region's {key}", getattr(region, key, None)) for key in ("K", "gain", "u_eff", "alpha0")]
    for key, v in parts:
        if isinstance(v, (int, float, complex, np.number, np.ndarray)):
            arr = np.asarray(v)
            if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
                raise FloatingPointError(f"{key} is not finite")


def _matrix_or_scalar(v: Value) -> Any:
    if v.is_scalar:
        return float(v.as_number())
    return v.as_matrix()


def _fmt_state(plant: Plant, x: NDArray) -> str:
    parts = [f"{n}: {v:.4g}" for n, v in zip(plant.state_names, x) if abs(v) > 1e-12]
    return "{" + ", ".join(parts) + "}" if parts else "{} (every state 0)"


def _fmt_bound(b: NDArray) -> str:
    return "/".join(f"{v:g}" for v in b)


def _source_text(source: str, span: ast.Span) -> str:
    return " ".join(source[span.start_pos:span.end_pos].split())


def check_script(script: ast.Script, *, start: str | None = None, x0_override: NDArray | None = None,
                 live: bool = False, delay_samples: int = 0, simulate: bool = True) -> CheckResult:
    """Check a parsed script; see the module docstring for the passes.

    ``start`` and ``x0_override`` replace the plant's declared start (the REPL checks a fragment
    against where the plant is now: the point it holds, and its measured state).  ``live``: the
    string may end on an open-ended hold (the REPL keeps it running until the next fragment).
    ``delay_samples``: the backend applies each command that many samples late (the rig: 1);
    every hold is verified on that sampled loop.  ``simulate=False`` skips the last pass, the
    nominal simulation (:mod:`dmdl.checker.nominal`): for tests of the executor's own faults.

    Never raises: a failure inside the checker (a bug) is one ``internal-error`` diagnostic,
    located at the plant declaration, so that ``dmdl check --json`` still prints its result.
    """
    try:
        with np.errstate(all="ignore"):  # what overflows is reported where it matters, not warned
            return _check_script(script, start=start, x0_override=x0_override, live=live,
                                 delay_samples=delay_samples, simulate=simulate)
    except ScriptErrors as exc:  # located already (an expression evaluated deep in a design)
        return CheckResult(False, list(exc.diagnostics)[:MAX_KEPT], script.source, script.filename,
                           script=script)
    except Exception as exc:  # noqa: BLE001 - a bug in dmdl, reported as a result, not a crash
        detail = str(exc).splitlines()[0][:200] if str(exc) else ""
        diag = Diagnostic("internal-error", f"the checker failed on this script: {type(exc).__name__}"
                          + (f": {detail}" if detail else ""), script.plant.span,
                          "this is a bug in dmdl: please report it with the script")
        return CheckResult(False, [diag], script.source, script.filename, script=script)


def _check_script(script: ast.Script, *, start: str | None, x0_override: NDArray | None,
                  live: bool, delay_samples: int = 0, simulate: bool = True) -> CheckResult:
    c = _Checker(script)
    c.live = live
    c.delay_samples = delay_samples
    c.check_plant()
    result = CheckResult(False, c.diags, script.source, script.filename, script=script)
    if c.plant is None:
        return result
    c.check_points()
    plant = c.plant
    # the start: a point, or a state matched to the first atom's point
    pdecl = script.plant
    x0: NDArray | None = None
    start_name: str | None = None
    if start is not None:
        if start not in c.points:
            c._unknown("point", start, pdecl.span, c.points)
        else:
            start_name, x0 = start, c.points[start].state.copy()
        if x0_override is not None:
            x0 = np.asarray(x0_override, dtype=float).copy()
    elif pdecl.start is None:
        start_name = None
    elif isinstance(pdecl.start, ast.Name):
        sp = c.points.get(pdecl.start.id)
        if sp is None:
            c._unknown("point", pdecl.start.id, pdecl.start.span, c.points)
        elif sp.kind == "orbit":
            c.error("orbit-not-point", "the plant must start at a point, not on an orbit", pdecl.start.span)
        else:
            start_name, x0 = sp.name, sp.state.copy()
    else:
        x0 = c.state_of(pdecl.start)
    c.check_atoms()
    for ch in script.choreographies:
        if ch.name.id in c.choreos or ch.name.id in c.atoms:
            first_span = c.choreos[ch.name.id].name.span if ch.name.id in c.choreos else c.atoms[ch.name.id].decl.name.span
            c.error("duplicate-choreography", f"{ch.name.id} is defined twice", ch.name.span,
                    related=((first_span, "first defined here"),))
            continue
        c.choreos[ch.name.id] = ch
    # the start state: match it to the first atom's source point
    run = script.run
    if run is not None and x0 is not None and start_name is None and start is None:
        # the start state is matched to the first atom that constrains it (a context-free
        # affine atom does not: the rule passes through it, so the next one must fit the start)
        a0 = c.first_constraining(run.items)
        if a0 is not None:
            assert a0.source is not None
            p0 = c.points[a0.source]
            region = a0.design.region if a0.design else None
            linear = getattr(region, "linear", region)
            # inside the certified region: proven; inside L only: accepted, and the nominal
            # simulation (which starts there) must show the hold catching it
            inside = region is not None and linear is not None and (bool(region.contains(x0))
                                                                    or bool(linear.contains(x0)))
            dist = float(np.linalg.norm(plant.difference(x0, p0.state)))
            if inside or (dist <= START_RADIUS and region is None):
                start_name = a0.source
            elif region is not None:
                # a hold catches only what its region holds: 0.03 rad from up with |u| <= 0.5
                # is outside it, and the link falls
                c.error("start-mismatch", f"the start state is outside the region of attraction of {a0.name}, "
                        f"the first atom (the state is {dist:.3g} from {a0.source}; `dmdl check --json` "
                        "describes the region)", pdecl.start.span,  # type: ignore[union-attr]
                        f"start at {a0.source}, or nearer to it; a larger input bound widens the region")
            else:
                c.error("start-mismatch", f"the start state is {dist:.3g} away from {a0.source}, where the first "
                        f"atom {a0.name} begins (and outside its region of attraction)", pdecl.start.span,  # type: ignore[union-attr]
                        f"start at {a0.source}, or nearer to it")
    if x0 is None and start_name is None:
        first = None
        if run is not None:
            a_first = c.first_constraining(run.items)
            first = a_first.source if a_first is not None else None
        if first is not None:
            start_name, x0 = first, c.points[first].state.copy()
        else:
            eq = next(iter(plant.equilibria.items()), None)
            if eq is not None:
                start_name, x0 = eq[0], eq[1].copy()
            else:
                x0 = np.zeros(plant.n_states)
    c.start_point = start_name
    # every choreography is checked as a string on its own (its own start is its first atom)
    for ch in c.choreos.values():
        saved, c.start_point = c.start_point, None
        c.check_string(ch.items, None)
        c.start_point = saved
    # what the result reports (the resolved atoms, the winding) is the run's string only, not
    # the last choreography's: a script without a run line has no atom string
    c.resolved, c.final_winding = [], None
    uses = None
    total = None
    run_duration_rejected = False
    if run is not None:
        if run.duration is not None:
            total = c.convert(run.duration.value, Value.as_time)
            if total is not None and total <= 0:
                c.error("bad-duration", f"a duration must be > 0, got {total:g} s", run.duration.span)
                total = None
            run_duration_rejected = total is None
        uses = c.check_string(run.items, run)
        if uses:
            last, lnode, ldur = uses[-1]
            if not live and last.ok and not run_duration_rejected and total is None and ldur is None and last.duration is None and last.until is None \
                    and not (last.design and last.kind == "turn"):
                c.error("never-ends", f"the run never ends: its last atom, {last.name}, has no duration or guard",
                        lnode.span, "give the run a duration: `run ... for 10 s`, or the atom one: `... for 5 s`")
                uses = None
    result.atoms = c.resolved
    result.plant = plant
    errors = [d for d in _dedupe(c.diags) if d.severity == "error"]
    result.diagnostics = sorted(_dedupe(c.diags), key=lambda d: (d.span.line, d.span.column))
    result.dropped = c.dropped
    result.ok = not errors and not c.dropped
    result.info = {"rate_hz": c.rate, "start": start_name, "winding": c.final_winding}
    if result.ok and uses and x0 is not None:
        plan = _plan(c, uses, x0, total, start_name or "", script.filename)
        if not live:
            static = _outlasts(c, uses, total, run)
            found = [static] if static is not None else _nominal(c, plan, uses) if simulate else []
            result.diagnostics.extend(found)
            if any(d.severity == "error" for d in found):
                result.ok = False
            else:
                result.plan = plan
        else:
            result.plan = plan
    return result


def run_for_cuts(out: Any, plan: Plan) -> bool:
    """Whether the run's own ``for`` (not the checker's budget) cut the nominal string."""
    return plan.duration is not None and out.simulated_to >= plan.duration - 1e-9


def _outlasts(c: _Checker, uses: list[tuple[AtomInfo, ast.Node, float | None]], total: float | None,
              run: ast.RunDecl | None) -> Diagnostic | None:
    """A run line `for T` longer than a string of fixed durations: it would fault ``no-atom``
    when the string ends, by construction (``run east, north for 10 s`` with 1 s atoms)."""
    if total is None or run is None or run.duration is None:
        return None
    fixed = 0.0
    for a, _node, dur in uses:
        d = dur if dur is not None else a.duration
        if d is None or a.until is not None:
            return None  # an open end (a hold the run's `for` ends) or a guard: not fixed
        fixed += d
    if fixed < total - 1e-9:
        return Diagnostic("run-outlasts-string", f"the run lasts {total:g} s, but its string ends by itself at "
                          f"{fixed:g} s, and nothing would run after it", run.duration.span,
                          f"write `for {fixed:g} s` or drop it, or end the string on a hold without a duration "
                          "(the run's `for` ends it)")
    return None


def _nominal(c: _Checker, plan: Plan, uses: list[tuple[AtomInfo, ast.Node, float | None]]) -> list[Diagnostic]:
    """The nominal simulation pass (:mod:`dmdl.checker.nominal`): a fault of the string on the
    model itself, or the run's own `for` cutting it, is an error at the atom use it happened in;
    otherwise each guarded move, turn and circle gets its limit from when it ended.  A guarded
    atom the budget cut before it ended is a warning: its limit is the documented default."""
    from dmdl.checker import nominal

    try:
        out = nominal.simulate(plan)
    except (DmdlError, *NUMERIC_ERRORS) as exc:  # the simulation could not run: say so, do not pass
        return [Diagnostic("fails-nominal", f"the nominal simulation of the run could not be carried out: {exc}",
                           c.script.run.span if c.script.run else c.script.plant.span)]
    d = _nominal_error(c, plan, uses, out)
    if d is not None:
        return [d]
    k = len(out.uses) - 1
    if out.status == "cut" and 0 <= k < len(uses) and out.uses[k][1] is None and plan.atoms[k].limit is not None \
            and plan.atoms[k].limit_reason.startswith("the default"):
        return [Diagnostic("not-shown-to-end", f"{plan.atoms[k].name} had not ended when the checker's nominal "
                           f"simulation stopped at {out.simulated_to:g} s: it is limited to "
                           f"{plan.atoms[k].limit:g} s ({plan.atoms[k].limit_reason})", uses[k][1].span,
                           "give it a duration if it may take that long", severity="warning")]
    return []


def _nominal_error(c: _Checker, plan: Plan, uses: list[tuple[AtomInfo, ast.Node, float | None]],
                   out: Any) -> Diagnostic | None:
    if out.status == "cut" and out.cut is not None and run_for_cuts(out, plan):
        k = len(out.uses) - 1
        node = uses[k][1] if 0 <= k < len(uses) else (c.script.run or c.script.plant)
        cut = out.cut
        return Diagnostic("fails-nominal", f"in the nominal simulation from the start, the run's `for "
                          f"{plan.duration:g} s` cuts the string at t = {float(cut['t']):.3f} s, in {cut['atom']}, "
                          "before it finishes", node.span,
                          "the atom's guard was not met in time: lengthen the run's `for`, or check the guard, "
                          "the controller's parameters and the input bound")
    if out.status != "faulted" or out.fault is None:
        return None
    k = out.fault_use()
    f = out.fault
    node = uses[k][1] if k is not None and k < len(uses) else (c.script.run or c.script.plant)
    kind = f.get("kind")
    hint = {
        "never-ended": "its guard was never met on the model: check the guard, the controller's parameters "
                       "and the input bound, or give the atom a duration (`... for 5 s`)",
        "no-atom": "the string ends before the run's `for`: end it on a hold without a duration, or shorten `for`",
        "never-caught": "the hold never caught the state: the atom before it does not bring the plant into its "
                        "region (see `dmdl run --plot`)",
        "left-region": "the state left the hold's certified region: the hold cannot keep it there on the model",
    }.get(str(kind), "run it with `dmdl run --plot` to see the trajectory")
    return Diagnostic("fails-nominal", f"in the nominal simulation from the start, the run faults "
                      f"({kind}) at t = {float(f.get('t', 0.0)):.3f} s: {f.get('message')}", node.span, hint)


def _plan(c: _Checker, uses: list[tuple[AtomInfo, ast.Node, float | None]], x0: NDArray, total: float | None,
          start: str, filename: str) -> Plan:
    plant = c.plant
    assert plant is not None
    atoms: list[AtomPlan] = []
    for a, _node, dur in uses:
        d = a.design
        assert d is not None
        region = d.region
        inv: G.GuardSpec | None = None
        if a.kind == "hold" and region is not None:
            inv = _region_invariant(region, a.name)
        call = a.decl.call if isinstance(a.decl, ast.AffineAtom) else a.decl.controller
        atoms.append(AtomPlan(
            name=a.name, kind=a.kind, make_controller=d.make,
            source=a.source or "", target=a.target or "",
            duration=dur if dur is not None else a.duration,
            until=a.until, invariant=inv, plant=plant,
            on_exit="continue" if a.handles_exit else "fault",
            controller_name=call.name.id, region=region,
            point=c.points[a.target].state.copy() if a.target and a.kind == "hold" else None,
        ))
        if a.kind in ("move", "turn", "circle") and atoms[-1].duration is None and a.until is not None:
            # an end the checker can see: the default, until the nominal simulation measures one
            atoms[-1].limit = DEFAULT_ATOM_LIMIT_S
            atoms[-1].limit_reason = f"the default limit of {DEFAULT_ATOM_LIMIT_S:g} s"
    return Plan(plant=plant, rate_hz=c.rate, u_max=plant.u_max.copy(), x0=x0, atoms=atoms, duration=total,
                start=start, filename=filename, energy=c.energy,
                points={k: v.state for k, v in c.points.items() if v.kind != "orbit"})


def check_source(text: str, filename: str = "<string>") -> CheckResult:
    """Parse and check script text."""
    return check_bytes(text, filename)


class ScriptFileError(DmdlError, OSError):
    """The script file cannot be read (a usage error: exit 2)."""


def check_file(path: str | Path, *, delay_samples: int = 0, simulate: bool = True) -> CheckResult:
    """Read, parse and check a script file; an unreadable file raises :class:`ScriptFileError`.

    ``delay_samples``: the backend's command delay in samples (the rig declares 1).
    ``simulate=False`` skips the nominal simulation pass (see :func:`check_script`)."""
    return check_bytes(read_script_file(path), str(path), delay_samples=delay_samples, simulate=simulate)


def read_script_file(path: str | Path) -> bytes:
    """A script file's bytes, read no further than one byte past the parser's limit (a pipe or
    /dev/zero ends there; the parser then says the script is too large); an unreadable file
    raises :class:`ScriptFileError`."""
    from dmdl.parser.core import MAX_SCRIPT_BYTES

    name = str(path)
    try:
        with open(path, "rb") as f:
            return f.read(MAX_SCRIPT_BYTES + 1)  # no further: /dev/zero, an endless pipe
    except IsADirectoryError:
        raise ScriptFileError(f"cannot read {name}: it is a directory") from None
    except OSError as exc:
        raise ScriptFileError(f"cannot read {name}: {exc.strerror or exc}") from None


def check_bytes(data: bytes | str, filename: str, *, delay_samples: int = 0, simulate: bool = True) -> CheckResult:
    """Parse and check script bytes (decoded as UTF-8) or text."""
    from dmdl.parser import parse

    try:
        script = parse(data, filename)
    except ScriptErrors as exc:
        text = exc.source if exc.source else (data if isinstance(data, str) else data.decode("utf-8", "replace"))
        return CheckResult(False, list(exc.diagnostics)[:MAX_KEPT], text, filename,
                           dropped=max(len(exc.diagnostics) - MAX_KEPT, 0))
    except Exception as exc:  # noqa: BLE001 - a bug in the parser: a result, not a crash
        detail = str(exc).splitlines()[0][:200] if str(exc) else ""
        diag = Diagnostic("internal-error", f"the parser failed on this script: {type(exc).__name__}"
                          + (f": {detail}" if detail else ""), ast.Span(filename, 1, 1, 1, 2, 0, 1),
                          "this is a bug in dmdl: please report it with the script")
        return CheckResult(False, [diag], "", filename)
    return check_script(script, delay_samples=delay_samples, simulate=simulate)


DECLARATION_KEYWORDS = ("atom", "point", "orbit", "choreography")
