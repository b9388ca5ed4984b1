"""Guard specifications: the checker's triggers as plain data, lowered to fresh guards by
dmdl.automaton.guards.lower, with the values the trigger formulas give."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from dmdl import plants
from dmdl.automaton import guards as G
from dmdl.automaton.graph import build_graph
from dmdl.automaton.plan import AtomPlan
from dmdl.checker import check_source
from dmdl.plants.base import wrap_angle

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = """plant torus
  input |u1| <= 1, |u2| <= 1
  rate 100 Hz
  start at origin

point far = [1, -2]
atom a = affine(u = [1, 0]) for 10 s until not theta1 >= 2 or theta2 < 1 and near far within 0.5
atom b = affine(u = [0, 1]) for 10 s until after 3 s or theta2 == 0.5 or theta1 != 1
atom c = affine(u = [0, 1]) for 10 s until theta1 > 0.25 or theta2 <= -1
atom d = affine(u = [0, 1]) for 10 s until theta1 * 1e308 * 10 - theta1 * 1e308 * 10 >= 0
run a, b, c, d
"""

STATES = [(0.0, 0.0), (2.0, 0.5), (1.0, -2.0), (1.2, -1.7), (-3.0, 3.1), (0.25, 1.0)]


def ctx(t: float, x: tuple[float, ...]) -> G.GuardContext:
    return G.GuardContext(t, np.array(x, dtype=float), np.zeros(2))


@pytest.fixture(scope="module")
def plan():
    r = check_source(SCRIPT)
    assert r.ok, [d.message for d in r.diagnostics]
    return r.plan


def _until(plan, name):
    return next(a.until for a in plan.atoms if a.name == name)


def test_compare_specs_lower_to_the_comparison_margins(plan):
    a = _until(plan, "a")
    assert isinstance(a, G.AnySpec)
    notspec, allspec = a.parts
    assert isinstance(notspec, G.NotSpec) and isinstance(allspec, G.AllSpec)
    ge = notspec.parts[0]
    lt, _near = allspec.parts
    assert isinstance(ge, G.CompareSpec) and (ge.op, ge.text) == (">=", "theta1 >= 2")
    assert isinstance(lt, G.CompareSpec) and lt.op == "<"
    b = _until(plan, "b")
    _after, eq, ne = b.parts
    c = _until(plan, "c")
    gt, le = c.parts
    for x in STATES:
        k = ctx(0.5, x)
        assert G.lower(ge, plan.plant).value(k) == x[0] - 2.0
        assert G.lower(lt, plan.plant).value(k) == 1.0 - x[1] - 1e-12
        assert G.lower(eq, plan.plant).value(k) == 1e-9 - abs(x[1] - 0.5)
        assert G.lower(ne, plan.plant).value(k) == abs(x[0] - 1.0) - 1e-9
        assert G.lower(gt, plan.plant).value(k) == x[0] - 0.25 - 1e-12
        assert G.lower(le, plan.plant).value(k) == -1.0 - x[1]


def test_composites_after_and_near_lower_to_min_max_negation(plan):
    p = plants.load("torus")
    a = _until(plan, "a")
    near = a.parts[1].parts[1]
    assert near == G.NearSpec("far", (1.0, -2.0), 0.5, "near far within 0.5")
    for x in STATES:
        k = ctx(0.5, x)
        n = 0.5 - math.hypot(wrap_angle(x[0] - 1.0), wrap_angle(x[1] + 2.0))
        assert G.lower(near, p).value(k) == pytest.approx(n, abs=1e-15)
        ge = x[0] - 2.0
        neg = -ge if ge != 0 else -1e-300
        assert G.lower(a, p).value(k) == pytest.approx(max(neg, min(1.0 - x[1] - 1e-12, n)), abs=1e-15)
    after = _until(plan, "b").parts[0]
    assert after == G.AfterSpec(3.0) and after.text == "after 3 s"
    g = G.lower(after)
    for t in (0.0, 2.5, 3.0, 7.0):
        assert g.value(ctx(t, (0.0, 0.0))) == t - 3.0 + 1e-12
    assert g.description == "after 3 s"
    assert G.lower(a, p).description == a.text
    assert isinstance(G.lower(a, p), G.AnyOf)
    assert isinstance(G.lower(a.parts[0], p), G.Negation)
    assert isinstance(G.lower(a.parts[1], p), G.AllOf)


def test_an_undefined_comparison_raises_a_guard_error_naming_the_trigger(plan):
    d = _until(plan, "d")
    g = G.lower(d, plan.plant)
    assert g.value(ctx(0.0, (0.0, 0.0))) == 0.0
    with pytest.raises(G.GuardError, match=r"theta1 \* 1e308"):
        g.value(ctx(0.0, (1.0, 0.0)))


@pytest.mark.parametrize("angle", [True, False])
def test_crossing_spec_lowers_to_a_wrapped_or_plain_crossing(angle):
    spec = G.CrossingSpec(1, math.pi / 2, angle, 1, "theta2 crosses pi/2 upward")
    g = G.lower(spec)
    assert isinstance(g, G.Crossing)
    assert g.hysteresis == 1e-3 and g.direction == 1
    assert g.jump == (math.pi if angle else math.inf)
    for x in STATES:
        v = float(wrap_angle(x[1] - math.pi / 2)) if angle else x[1] - math.pi / 2
        assert g.value(ctx(0.0, x)) == v
    down = G.lower(dataclasses.replace(spec, direction=-1))
    assert down.value(ctx(0.0, (0.0, 3.0))) == (-float(wrap_angle(3.0 - math.pi / 2)) if angle
                                                 else -(3.0 - math.pi / 2))
    # fresh guards: the memory of one does not leak into the next
    g.reset(ctx(0.0, (0.0, 1.0)))
    assert g.fires(ctx(0.1, (0.0, 2.0)))
    h = G.lower(spec)
    h.reset(ctx(0.0, (0.0, 1.0)))
    assert h.fires(ctx(0.1, (0.0, 2.0)))


def test_specs_are_hashable_comparable_plain_data(plan):
    again = check_source(SCRIPT).plan
    for mine, theirs in zip(plan.atoms, again.atoms):
        assert mine.until == theirs.until
        assert hash(mine.until) == hash(theirs.until)
        d = dataclasses.asdict(mine.until)
        assert d["text"] == mine.until.text
    assert len({a.until for a in plan.atoms} | {a.until for a in again.atoms}) == len(plan.atoms)
    spec = G.CrossingSpec(0, 1.0, True, 0, "theta1 crosses 1")
    assert dataclasses.asdict(spec) == {"index": 0, "value": 1.0, "angle": True, "direction": 0,
                                        "text": "theta1 crosses 1"}
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.value = 2.0  # type: ignore[misc]


def test_checked_scripts_carry_specs():
    mdle = check_source((ROOT / "scripts" / "mdle.chor").read_text(), "mdle.chor")
    assert mdle.ok
    kinds = {a.name: type(a.until) for a in mdle.plan.atoms}
    assert kinds == {"east": G.CompareSpec, "north": G.CrossingSpec, "back": G.CompareSpec,
                     "both": G.AllSpec}
    north = next(a.until for a in mdle.plan.atoms if a.name == "north")
    assert (north.index, north.value, north.angle, north.direction) == (1, pytest.approx(math.pi / 2), True, 1)

    swing = check_source((ROOT / "scripts" / "swingup.chor").read_text(), "swingup.chor")
    assert swing.ok
    atoms = {a.name: a for a in swing.plan.atoms}
    pump, balance = atoms["pump"], atoms["balance"]
    assert isinstance(pump.until, G.InRegionSpec) and pump.until.atom == "balance"
    assert pump.until.text == "in roa(balance)"
    assert pump.until.region is balance.region
    assert isinstance(balance.invariant, G.InRegionSpec) and balance.invariant.atom == "balance"
    assert balance.until is None
    x = balance.point + np.array([0.01, -0.02, 0.03, 0.0])[: len(balance.point)]
    k = G.GuardContext(0.0, x, np.zeros(1))
    assert pump.make_until().value(k) == balance.region.guard_margin(x)
    assert balance.make_invariant().description == balance.invariant.text
    # the mode graph describes its edges from the specs' text
    text = build_graph(swing.plan).to_text()
    assert "until in roa(balance)" in text and balance.invariant.text in text


def _atom(**kw):
    return AtomPlan(name="a", kind="affine", make_controller=lambda: None, source="", target="", **kw)


def test_atom_plan_derives_factories_from_specs_unless_given():
    spec = G.AfterSpec(2.0)
    a = _atom(until=spec)
    assert a.make_until is not None and a.make_until() is not a.make_until()  # fresh each time
    assert a.make_until().description == "after 2 s"
    b = dataclasses.replace(a, until=G.AfterSpec(5.0))
    assert b.make_until().description == "after 5 s"  # a derived factory follows its spec
    explicit = _atom(make_until=lambda: G.after(9.0))
    assert explicit.until is None and explicit.make_until().description == "after 9 s"
    both = _atom(until=spec, make_until=lambda: G.after(9.0))
    assert both.make_until().description == "after 9 s"  # given explicitly: kept
    assert _atom().make_until is None and _atom().make_invariant is None
