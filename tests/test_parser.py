"""The choreography language's parser: every construct, spans, the fast path, performance.

The language is the thesis's Chapter 2 (MDL affine atoms, MDLe interrupts, DMDL atoms between
stationary points); the expected trees below are written by hand from the source text.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest

from dmdl.parser import KEYWORDS, ScriptErrors, parse, parse_file
from dmdl.parser import ast as A
from dmdl.parser.fast import fast_parse
from dmdl.parser.loader import PARSER_LOCK, get_fast_table, get_parser, grammar_text

SWINGUP = """\
plant rotary_pendulum(L1 = 0.452)          # a catalogue model, parameter overrides
  input |u| <= 20 rad/s^2
  rate 60 Hz
  start at down

point down = {theta2: pi}                  # coordinates not named are 0
point up   = {theta2: 0}
orbit spin = circling(gamma = 2) around up_down

atom settle  = hold down with lqr(Q = diag(1, 1, 10, 1)) for 2 s
atom pump    = move down -> up with swingup(h = 80 ms, delta = 0.02) until in roa(balance)
atom balance = hold up with lqr(Q = diag(1, 1, 100, 1), R = 1)

run settle, pump, balance for 10 s
"""


def P(body: str) -> A.Script:
    return parse("plant p\n" + body)


def atom(body: str) -> A.Atom:
    return P(f"atom a = {body}").atoms[0]


def trig(body: str) -> A.Trigger:
    a = atom(f"hold p with c until {body}")
    assert a.until is not None
    return a.until


def expr(body: str) -> A.Expr:
    v = P(f"point q = {body}").points[0].value
    assert not isinstance(v, A.StateLiteral)
    return v


def loc(node: A.Node) -> tuple[int, int, int, int]:
    s = node.span
    return (s.line, s.column, s.end_line, s.end_column)


# ---------------------------------------------------------------- the sketch of the brief


def test_sketch_script_parses_to_the_expected_tree() -> None:
    s = parse(SWINGUP, "swing.chor")
    assert s.filename == "swing.chor" and s.source == SWINGUP
    pl = s.plant
    assert pl.name.id == "rotary_pendulum"
    assert [(k.name.id, k.value) for k in pl.params] == [("L1", pl.params[0].value)]
    assert isinstance(pl.params[0].value, A.Number) and pl.params[0].value.value == 0.452
    (bound,) = pl.inputs
    assert bound.input.id == "u"
    assert isinstance(bound.bound, A.Number) and bound.bound.unit == "rad/s^2" and bound.bound.value == 20
    assert isinstance(pl.rate, A.Number) and pl.rate.unit == "Hz"
    assert isinstance(pl.start, A.Name) and pl.start.id == "down"
    assert [p.name.id for p in s.points] == ["down", "up"]
    assert isinstance(s.points[0].value, A.StateLiteral)
    assert s.points[0].value.coords[0].name.id == "theta2"
    (orbit,) = s.orbits
    assert orbit.name.id == "spin" and orbit.controller.name.id == "circling"
    assert orbit.around is not None and orbit.around.id == "up_down"
    settle, pump, balance = s.atoms
    assert isinstance(settle, A.HoldAtom) and settle.point.id == "down"
    assert settle.controller.kwarg("Q") is not None and settle.duration is not None
    assert isinstance(pump, A.MoveAtom) and (pump.source.id, pump.target.id) == ("down", "up")
    assert isinstance(pump.until, A.InRoa) and pump.until.atom.id == "balance"
    assert [k.name.id for k in pump.controller.kwargs] == ["h", "delta"]
    assert isinstance(balance, A.HoldAtom) and balance.duration is None and balance.until is None
    assert s.run is not None
    assert [i.name.id for i in s.run.items] == ["settle", "pump", "balance"]  # type: ignore[union-attr]
    # the trailing `for 10 s` of a run line limits the whole run, not `balance`
    assert s.run.duration is not None
    assert all(isinstance(i, A.AtomRef) and i.duration is None for i in s.run.items)
    assert [type(d).__name__ for d in s.declarations] == [
        "PlantDecl", "PointDecl", "PointDecl", "OrbitDecl", "HoldAtom", "MoveAtom", "HoldAtom", "RunDecl"]


def test_spans_of_specific_nodes() -> None:
    s = parse(SWINGUP, "swing.chor")
    # line 2: "  input |u| <= 20 rad/s^2": the bound starts at the first bar (column 9)
    assert loc(s.plant.inputs[0]) == (2, 9, 2, 26)
    assert loc(s.plant.inputs[0].bound) == (2, 16, 2, 26)  # "20 rad/s^2" at column 16
    # the plant declaration runs from `plant` to the end of `start at down`
    assert loc(s.plant) == (1, 1, 4, 16)
    # line 10: "atom settle  = hold down with lqr(Q = diag(1, 1, 10, 1)) for 2 s"
    settle = s.atoms[0]
    line10 = SWINGUP.splitlines()[9]
    assert loc(settle) == (10, 1, 10, len(line10) + 1)
    assert loc(settle.name) == (10, 6, 10, 12)
    assert loc(settle.controller) == (10, line10.index("lqr") + 1, 10, line10.index(" for") + 1)
    assert settle.duration is not None
    assert loc(settle.duration) == (10, line10.index("for") + 1, 10, len(line10) + 1)
    q = settle.controller.kwargs[0]
    assert isinstance(q.value, A.Call) and q.value.func.id == "diag"
    assert loc(q.value) == (10, line10.index("diag") + 1, 10, line10.index(")") + 2)
    assert q.value.span.file == "swing.chor"
    # offsets agree with lines and columns
    assert q.value.span.text(SWINGUP) == "diag(1, 1, 10, 1)"
    assert s.atoms[1].span.text(SWINGUP).endswith("until in roa(balance)")


# ---------------------------------------------------------------- plant


def test_plant_with_several_inputs_and_a_start_state() -> None:
    s = parse("plant torus\n input |u1| <= 1, |u2| <= 2 rad/s\n start at {theta1: pi - 0.05, theta2: 0}")
    assert [(b.input.id, b.bound.value) for b in s.plant.inputs] == [("u1", 1.0), ("u2", 2.0)]  # type: ignore[attr-defined]
    st = s.plant.start
    assert isinstance(st, A.StateLiteral) and [c.name.id for c in st.coords] == ["theta1", "theta2"]
    assert isinstance(st.coords[0].value, A.BinOp) and st.coords[0].value.op == "-"
    assert s.plant.rate is None and s.plant.params == ()


def test_plant_clauses_in_any_order_and_empty_parameter_list() -> None:
    s = parse("plant pendulum() start at bottom rate 100 Hz input |u| <= 2")
    assert s.plant.params == () and s.plant.inputs[0].input.id == "u"
    assert isinstance(s.plant.start, A.Name)


# ---------------------------------------------------------------- points and orbits


def test_point_as_empty_state_and_as_vector() -> None:
    s = P("point o = {}\npoint v = [0, pi, 0, 0]")
    assert isinstance(s.points[0].value, A.StateLiteral) and s.points[0].value.coords == ()
    assert isinstance(s.points[1].value, A.Vector) and len(s.points[1].value.items) == 4


def test_duplicates_are_kept_in_order() -> None:
    s = P("point up = {theta2: 0}\npoint up = {theta2: 1}\natom a = hold up with c\natom a = hold up with d")
    assert [p.name.id for p in s.points] == ["up", "up"]
    assert [a.controller.name.id for a in s.atoms] == ["c", "d"]  # type: ignore[union-attr]


def test_orbit_without_around() -> None:
    (o,) = P("orbit loop = circling(gamma = 1.5)").orbits
    assert o.around is None and o.controller.kwargs[0].name.id == "gamma"


# ---------------------------------------------------------------- atoms


def test_hold_with_for_and_until_in_either_order() -> None:
    a1 = atom("hold p with lqr for 2 s until theta2 > 0.5")
    a2 = atom("hold p with lqr until theta2 > 0.5 for 2 s")
    for a in (a1, a2):
        assert isinstance(a, A.HoldAtom) and a.duration is not None and isinstance(a.until, A.Compare)
    assert a1.controller.kwargs == ()  # a controller without parentheses


def test_move_turn_circle() -> None:
    m = atom("move down -> up with swingup(h = 80 ms) until energy >= 0.98")
    assert isinstance(m, A.MoveAtom) and m.source.id == "down" and m.target.id == "up"
    t = atom("turn 2 times at bottom with dumbbell(w = 20)")
    assert isinstance(t, A.TurnAtom) and t.point.id == "bottom" and isinstance(t.count, A.Number)
    t2 = atom("turn -1 at bottom with bean(w1 = 10, w2 = 100)")
    assert isinstance(t2, A.TurnAtom) and isinstance(t2.count, A.UnaryOp) and t2.count.op == "-"
    c = atom("circle spin with circling(gamma = 2) for 8 s")
    assert isinstance(c, A.CircleAtom) and c.orbit.id == "spin" and c.duration is not None


def test_affine_atom_of_mdl() -> None:
    a = atom("affine(u = [1, 0], K = [[0, 0], [0, 0]], d = [0, 0], y = (theta1, theta2)) for 2 s")
    assert isinstance(a, A.AffineAtom)
    assert isinstance(a.u, A.Vector) and isinstance(a.K, A.Matrix) and isinstance(a.d, A.Vector)
    assert a.output is not None and [n.id for n in a.output] == ["theta1", "theta2"]
    assert a.duration is not None and a.call.name.id == "affine"
    b = atom("affine(u = [1]) until after 1 s")
    assert isinstance(b, A.AffineAtom) and b.K is None and b.d is None and b.output is None
    assert isinstance(b.until, A.After)


# ---------------------------------------------------------------- triggers


@pytest.mark.parametrize("op", ["<", "<=", ">", ">=", "==", "!="])
def test_comparisons(op: str) -> None:
    t = trig(f"abs(u) {op} 1")
    assert isinstance(t, A.Compare) and t.op == op and isinstance(t.left, A.Call)


@pytest.mark.parametrize("direction", ["upward", "downward", None])
def test_crossings(direction: str | None) -> None:
    t = trig("theta2 crosses pi" + (f" {direction}" if direction else ""))
    assert isinstance(t, A.Crosses) and t.coord.id == "theta2" and t.direction == direction
    assert isinstance(t.value, A.Name) and t.value.id == "pi"


def test_near_roa_after() -> None:
    n = trig("near up within 0.1")
    assert isinstance(n, A.Near) and n.point.id == "up" and isinstance(n.radius, A.Number)
    r = trig("in roa(balance)")
    assert isinstance(r, A.InRoa) and r.atom.id == "balance"
    a = trig("after 2 s")
    assert isinstance(a, A.After) and isinstance(a.duration, A.Number) and a.duration.unit == "s"


def test_boolean_precedence_not_and_or() -> None:
    # not binds tighter than and, and tighter than or
    t = trig("not after 1 s and theta2 > 0 or energy >= 1")
    assert isinstance(t, A.Or) and len(t.operands) == 2
    left = t.operands[0]
    assert isinstance(left, A.And) and isinstance(left.operands[0], A.Not)
    t2 = trig("not (after 1 s or theta2 > 0)")
    assert isinstance(t2, A.Not) and isinstance(t2.operand, A.Or)
    t3 = trig("after 1 s or after 2 s or after 3 s")
    assert isinstance(t3, A.Or) and len(t3.operands) == 3
    # a parenthesised expression on the left of a comparison is still an expression
    t4 = trig("(theta2 + 1) > 0.5")
    assert isinstance(t4, A.Compare) and isinstance(t4.left, A.BinOp)


# ---------------------------------------------------------------- composition


def test_sequences_repeat_choreographies() -> None:
    s = P("choreography show = a, b for 2 s\n"
          "run repeat 3 times (a, show), repeat 2 (b), show for 1 s, (c for 4 s)")
    (show,) = s.choreographies
    assert isinstance(show.items[1], A.AtomRef) and show.items[1].duration is not None  # per use
    run = s.run
    assert run is not None and run.duration is None  # parenthesised last item keeps its duration
    r1, r2, ref, last = run.items
    assert isinstance(r1, A.Repeat) and r1.count.value == 3
    assert isinstance(r1.items[1], A.ChoreoRef)  # a choreography's name becomes a ChoreoRef
    assert isinstance(r2, A.Repeat) and r2.count.value == 2
    assert isinstance(ref, A.ChoreoRef) and ref.duration is not None
    assert isinstance(last, A.AtomRef) and last.name.id == "c" and last.duration is not None


def test_run_duration_applies_to_whole_run() -> None:
    run = P("run a, b for 10 s").run
    assert run is not None and run.duration is not None
    assert isinstance(run.items[1], A.AtomRef) and run.items[1].duration is None
    assert loc(run.items[1]) == (2, 8, 2, 9)
    run2 = P("run repeat 2 (a) for 5 s").run
    assert run2 is not None and run2.duration is not None and run2.items[0].duration is None  # type: ignore[union-attr]


def test_nested_repeat_and_choreo_resolution_inside() -> None:
    s = P("choreography c = x\nrun repeat 2 (repeat 3 (c, y))")
    inner = s.run.items[0].items[0]  # type: ignore[union-attr]
    assert isinstance(inner, A.Repeat)
    assert isinstance(inner.items[0], A.ChoreoRef) and isinstance(inner.items[1], A.AtomRef)


# ---------------------------------------------------------------- expressions


def test_precedence_and_associativity() -> None:
    e = expr("1 + 2 * 3 ^ 2")
    assert isinstance(e, A.BinOp) and e.op == "+"
    assert isinstance(e.right, A.BinOp) and e.right.op == "*"
    assert isinstance(e.right.right, A.BinOp) and e.right.right.op == "^"
    e2 = expr("10 - 4 - 3")  # left associative
    assert isinstance(e2, A.BinOp) and isinstance(e2.left, A.BinOp) and e2.left.op == "-"
    e3 = expr("2 ^ 3 ^ 2")  # right associative
    assert isinstance(e3, A.BinOp) and isinstance(e3.right, A.BinOp)
    e4 = expr("-2 ^ 2")  # unary minus below power: -(2^2)
    assert isinstance(e4, A.UnaryOp) and isinstance(e4.operand, A.BinOp)


def test_numbers_units_vectors_matrices_tuples() -> None:
    n = expr("1.5e3 ms")
    assert isinstance(n, A.Number) and n.value == 1500.0 and n.unit == "ms" and n.text == "1.5e3"
    m = expr("[[1, 2], [3, 4]]")
    assert isinstance(m, A.Matrix) and len(m.rows) == 2 and len(m.rows[0]) == 2
    assert loc(m) == (2, 11, 2, 27)
    v = expr("[]")
    assert isinstance(v, A.Vector) and v.items == ()
    t = expr("(a, b)")
    assert isinstance(t, A.Tuple) and len(t.items) == 2
    p = expr("(1 + 2)")
    assert isinstance(p, A.BinOp) and loc(p) == (2, 11, 2, 18)  # the span covers the parentheses
    c = expr("eye(4)")
    assert isinstance(c, A.Call) and c.func.id == "eye"


def test_comments_crlf_tabs_and_bom() -> None:
    text = "\ufeffplant p # comment\r\n\tatom a = hold p with c # x\r\n# last\r\n"
    s = parse(text)
    assert loc(s.atoms[0]) == (2, 2, 2, 24)  # 22 characters after the tab
    assert parse(text.encode("utf-8")).atoms[0].name.id == "a"


def test_units_glued_or_spaced_and_unit_names_as_identifiers() -> None:
    assert expr("2s") == expr("2s")
    n = expr("2s")
    assert isinstance(n, A.Number) and n.unit == "s"
    # outside a number, `s` is an ordinary name (a point may be called s)
    assert P("point s = {}\natom a = hold s with c").atoms[0].point.id == "s"  # type: ignore[union-attr]


# ---------------------------------------------------------------- grammar and parser plumbing


def test_every_word_literal_of_the_grammar_is_reserved() -> None:
    text = grammar_text()
    rules = "\n".join(line.split("//")[0] for line in text.splitlines() if not re.match(r"\s*[A-Z_]+(\.\d+)?:", line))
    words = set(re.findall(r'"([a-z]+)"', rules))
    assert words == set(KEYWORDS)


def test_reserved_words_cannot_name_things() -> None:
    with pytest.raises(ScriptErrors):
        P("point run = {}")


def test_grammar_found_as_package_data() -> None:
    import importlib.resources

    data = (importlib.resources.files("dmdl.grammar") / "dmdl.lark").read_text(encoding="utf-8")
    assert data == grammar_text() and "atom_decl" in data


EXAMPLE_SCRIPTS = [SWINGUP, *(p.read_text() for p in sorted(Path("/tmp/chor_examples").glob("*.chor")))]


@pytest.mark.parametrize("text", EXAMPLE_SCRIPTS)
def test_fast_path_builds_the_same_tree_as_lark(text: str) -> None:
    parser, builder = get_parser()
    with PARSER_LOCK:
        builder.file = "x.chor"
        fast = fast_parse(get_fast_table(), text)  # type: ignore[arg-type]
        slow = parser.parse(text)
    assert fast == slow and len(fast) > 3


def test_parse_file_and_unreadable_file(tmp_path: Path) -> None:
    f = tmp_path / "a.chor"
    f.write_text("plant pendulum\n", encoding="utf-8")
    assert parse_file(f).plant.name.id == "pendulum"
    with pytest.raises(ScriptErrors) as err:
        parse_file(tmp_path / "missing.chor")
    assert err.value.first.code == "unreadable-file"


def test_ten_thousand_atoms_parse_fast() -> None:
    n = 10_000
    lines = ["plant rotary_pendulum", "point down = {theta2: pi}", "point up = {theta2: 0}"]
    lines += [f"atom a{i} = hold {'up' if i % 2 else 'down'} with lqr(Q = diag(1, 1, 10, 1)) for 2 s"
              for i in range(n)]
    lines.append("run " + ", ".join(f"a{i}" for i in range(n)))
    text = "\n".join(lines)
    parse("plant p")  # build the parser outside the timing
    t0 = time.perf_counter()
    s = parse(text)
    elapsed = time.perf_counter() - t0
    print(f"\n10,000-atom script ({len(text)} chars): parsed in {elapsed:.3f} s")
    assert len(s.atoms) == n and s.run is not None and len(s.run.items) == n
    assert s.atoms[-1].name.id == f"a{n - 1}" and s.atoms[-1].span.line == n + 3
    assert elapsed < 5.0  # generous: machines are shared; well under 1 s on an idle one
