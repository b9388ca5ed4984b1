"""Soundness of the checker: what `dmdl check` accepts can be run, or it is refused.

Each class of the soundness rules has its invalid scripts in scripts/invalid/ (checked by
tests/test_checker.py, one expectation each); these tests cover the rules as classes: every
input dimension, the one tolerance on wrapped angles, what controllers serve and the hints
that never send a user in a circle, the start check, errors carrying their codes, and the
nominal simulation pass that sets each move's limit.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from dmdl.automaton.executor import run_plan
from dmdl.checker import check_source
from dmdl.control import library

ROTARY = """plant rotary_pendulum
  input |u| <= {bound}
atom b = hold up with lqr(Q = diag(1, 1, 100, 1)) for 1 s
run b
"""


def codes(result) -> list[str]:
    return [d.code for d in result.diagnostics if d.severity == "error"]


# -- units and dimensions of the plant's input ------------------------------------------------


@pytest.mark.parametrize("bound, expected", [
    ("20 rad/s^2", 20.0), ("20", 20.0), ("1000 deg/s^2", 1000 * math.pi / 180),
])
def test_input_bound_in_the_plants_dimension(bound: str, expected: float) -> None:
    r = check_source(ROTARY.format(bound=bound))
    assert r.ok, r.render()
    assert r.plan is not None
    assert r.plan.u_max[0] == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("bound", ["20 Hz", "20 rad/s", "20 Hz^2", "20 deg", "20 s", "20 rad", "20 ms^-2"])
def test_input_bound_of_another_dimension_is_refused(bound: str) -> None:
    r = check_source(ROTARY.format(bound=bound))
    assert codes(r) == ["wrong-dimension"], r.render()
    d = r.diagnostics[0]
    assert "rad/s^2" in d.message and "rad/s^2" in (d.hint or "")


@pytest.mark.parametrize("bound, ok", [("2", True), ("2 deg", False), ("2 rad/s^2", False)])
def test_a_normalised_model_takes_plain_numbers(bound: str, ok: bool) -> None:
    r = check_source(f"plant pendulum\n  input |u| <= {bound}\natom h = hold down with lqr() for 1 s\nrun h\n")
    assert r.ok is ok, r.render()
    if not ok:
        assert codes(r) == ["wrong-dimension"] and "plain number" in r.diagnostics[0].message


# -- one tolerance, on wrapped angles -----------------------------------------------------------


def test_a_point_within_the_tolerance_is_the_same_point() -> None:
    # stationary to first order and the same point as down: one tolerance decides both
    r = check_source("""plant rotary_pendulum
  input |u| <= 20 rad/s^2
point dn2 = {theta2: 3.14159265}
atom h = hold dn2 with lqr() for 1 s
atom g = hold down with lqr() for 1 s
run h, g, h
""")
    assert r.ok, r.render()


@pytest.mark.parametrize("point", ["{x: 1000000.25}", "{x: 0.25}", "{x: 1e9 + 0.25}"])
def test_the_tolerance_does_not_loosen_as_a_coordinate_grows(point: str) -> None:
    # -sin(2 pi x) + u = 0 needs |u| = 1 at x = k + 1/4, whatever k
    r = check_source(f"plant counter\n  input |u| <= 0.5\npoint p = {point}\natom h = hold p with lqr() for 1 s\nrun h\n")
    assert codes(r) == ["not-stationary"], r.render()


def test_angles_are_wrapped_before_the_stationarity_test() -> None:
    wound = check_source("""plant rotary_pendulum
  input |u| <= 20 rad/s^2
point p = {theta1: 1e5, theta2: 0.002}
atom h = hold p with lqr() for 1 s
run h
""")
    assert codes(wound) == ["not-stationary"], wound.render()
    # a whole number of turns of the arm away from up is up itself, stationary
    turned = check_source("""plant rotary_pendulum
  input |u| <= 20 rad/s^2
point p = {theta1: 2 * pi * 1000}
atom h = hold p with lqr(Q = diag(1, 1, 100, 1)) for 1 s
run h
""")
    assert turned.ok, turned.render()


# -- controllers refuse what they cannot serve; hints never send the user in a circle ----------


WRONG = {
    "energy up -> down": """plant rotary_pendulum
  input |u| <= 20 rad/s^2
  start at up
atom fall = move up -> down with energy(k = 5) until near down within 0.3
atom settle = hold down with lqr() for 2 s
run fall, settle
""",
    "swingup up -> down": """plant rotary_pendulum
  input |u| <= 20 rad/s^2
  start at up
atom fall = move up -> down with swingup() until near down within 0.3
atom settle = hold down with lqr() for 2 s
run fall, settle
""",
    "turn on the rotary pendulum": """plant rotary_pendulum
atom spin = turn 1 times at down with dumbbell()
run spin
""",
    "swingup on the double pendulum": """plant rotary_double_pendulum
atom rise = move down_down -> up_up with swingup() until near up_up within 0.1
atom hold_uu = hold up_up with lqr() for 1 s
run rise, hold_uu
""",
    "circling from the bottom": """plant rotary_double_pendulum
  input |u| <= 50 rad/s^2
atom hold_ud = hold up_down with lqr(Q = diag(0.01, 0.02, 1, 0.1, 10, 1), R = 1) for 2 s
atom rise = move down_down -> up_down with circling() until in roa(hold_ud)
run rise, hold_ud
""",
    "a hold with a move's controller": """plant rotary_pendulum
atom b = hold up with swingup() for 1 s
run b
""",
}


@pytest.mark.parametrize("name", sorted(WRONG))
def test_a_controller_is_refused_for_what_it_does_not_serve(name: str) -> None:
    r = check_source(WRONG[name])
    wrong = [d for d in r.diagnostics if d.code == "wrong-controller"]
    assert wrong, r.render()
    hint = wrong[0].hint or ""
    # the hint names only controllers whose own predicate accepts the atom: each of them,
    # substituted, is not refused in turn
    named = [c for c in library.CONTROLLERS if f" {c}," in f" {hint.split(': ', 1)[-1]}," and "controllers that" in hint]
    for c in named:
        src = WRONG[name]
        line = next(ln for ln in src.splitlines() if "with " in ln and ln.startswith("atom") and
                    any(f"with {k}(" in ln for k in ("energy", "swingup", "dumbbell", "circling")))
        old = line.split("with ", 1)[1].split("(", 1)[0]
        again = check_source(src.replace(f"with {old}(", f"with {c}(", 1))
        assert "wrong-controller" not in codes(again), (c, again.render())
    if not named:
        assert "no controller of dmdl" in hint and "dmdl controllers" in hint, hint


def test_every_controller_says_what_it_serves() -> None:
    for c in library.CONTROLLERS.values():
        assert c.moves, f"{c.name} does not say which moves it serves"


def test_the_controllers_command() -> None:
    out = subprocess.run([sys.executable, "-m", "dmdl", "controllers", "--json"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    recs = {r["name"]: r for r in json.loads(out.stdout)}
    assert set(recs) == set(library.CONTROLLERS)
    assert recs["swingup"]["plants"] == ["cart_pendulum", "rotary_pendulum"]
    assert recs["lqr"]["plants"] is None and "hold" in recs["lqr"]["kinds"]
    one = subprocess.run([sys.executable, "-m", "dmdl", "controllers", "circling"], capture_output=True,
                         text=True, timeout=120)
    assert one.returncode == 0 and "up_down" in one.stdout and "gamma" in one.stdout, one.stdout
    bad = subprocess.run([sys.executable, "-m", "dmdl", "controllers", "swingp"], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and "did you mean 'swingup'" in bad.stderr, bad.stderr


# -- the start check covers the first atom that constrains the state ----------------------------


def test_the_start_state_is_matched_past_a_context_free_atom() -> None:
    # the affine atom carries the location through: the hold at down must fit the start state
    r = check_source("""plant pendulum
  input |u| <= 0.2
  start at {x: 2.5}
atom kick = affine(u = 0.1) for 1 s
atom hang = hold down with lqr() for 2 s
run kick, hang
""")
    assert "start-mismatch" in codes(r), r.render()


# -- errors carry their codes and point at the parameter ----------------------------------------


def test_a_parameter_error_points_at_the_parameter() -> None:
    text = "plant rotary_pendulum\natom b = hold up with lqr(Q = diag(1, 2), R = 1) for 1 s\nrun b\n"
    r = check_source(text)
    d = next(d for d in r.diagnostics if d.severity == "error")
    assert d.code == "wrong-shape", r.render()
    assert (d.span.line, d.span.column) == (2, text.splitlines()[1].index("diag(1, 2)") + 1)


# -- the nominal simulation pass ----------------------------------------------------------------


def test_a_moves_limit_comes_from_its_nominal_duration() -> None:
    text = open("scripts/swingup.chor").read()
    r = check_source(text)
    assert r.ok and r.plan is not None, r.render()
    pump = next(a for a in r.plan.atoms if a.name == "pump")
    # an independent run of a fresh plan: when does the pump end there?
    fresh = check_source(text).plan
    assert fresh is not None
    res = run_plan(fresh)
    rec = next(a for a in res.atoms if a["name"] == "pump")
    d = rec["end_s"] - rec["start_s"]
    assert pump.limit == pytest.approx(max(10.0, 5.0 * d), rel=1e-9, abs=1e-9)
    assert "nominal simulation" in pump.limit_reason


def test_holds_and_timed_atoms_get_no_limit() -> None:
    r = check_source(open("scripts/swingup.chor").read())
    assert r.plan is not None
    for a in r.plan.atoms:
        if a.kind == "hold":
            assert a.limit is None


def test_a_run_longer_than_its_string_is_refused_but_an_open_final_hold_is_not() -> None:
    base = """plant torus
  input |u1| <= 1, |u2| <= 1
  start at origin
atom east = affine(u = [1, 0]) for 1 s
atom stay = hold origin with lqr()
"""
    assert codes(check_source(base + "run east for 10 s\n")) == ["run-outlasts-string"]
    ok = check_source(base + "run east, stay for 10 s\n")
    assert ok.ok, ok.render()
    assert np.isfinite(ok.plan.duration)


# -- the affine atom's output map y = h(x) (Section 2.1) ----------------------------------------


def test_the_output_map_selects_the_states_k_and_d_act_on() -> None:
    # v = u + K (y - d) with y = theta1 only: theta1 is pulled to d = 1, theta2 is left alone
    r = check_source("""plant torus
  input |u1| <= 1, |u2| <= 1
  start at origin
atom pull = affine(u = [0, 0], K = [[-2], [0]], d = [1], y = (theta1)) for 3 s
run pull
""")
    assert r.ok and r.plan is not None, r.render()
    res = run_plan(r.plan)
    assert res.status == "completed"
    # an independent reference: the kinematic torus under the held, saturated input, sample
    # by sample (theta1' = u1 exactly, so the recursion is the exact sampled solution)
    dt, e = r.plan.dt, -1.0  # e = theta1 - d
    for _ in range(round(3.0 / dt)):
        e += dt * min(1.0, max(-1.0, -2.0 * e))
    assert res.final_state["theta1"] == pytest.approx(1.0 + e, abs=1e-9)
    assert res.final_state["theta2"] == 0.0


def test_an_output_map_must_name_distinct_states() -> None:
    base = "plant pendulum\natom h = hold down with affine(K = [[-5]], y = {y}) for 3 s\nrun h\n"
    assert check_source(base.format(y="(x)")).ok
    assert codes(check_source(base.format(y="(x, q)"))) == ["unknown-state"]
    assert codes(check_source(base.format(y="(x, x)"))) == ["bad-output-map"]
    assert codes(check_source(base.format(y="(1)"))) == ["bad-output-map"]


def test_the_docs_controller_table_is_the_registry() -> None:
    from pathlib import Path

    from dmdl.cli.controllers import markdown_table

    assert markdown_table() in (Path(__file__).parent.parent / "docs" / "language.md").read_text()


def test_check_with_the_rigs_delay(tmp_path) -> None:
    # at 15 Hz the balance passes on the sampled loop, and fails with one sample of command
    # delay (the least rates are 6.05 Hz and 16.7 Hz: tests/test_sampled.py)
    f = tmp_path / "slow.chor"
    f.write_text("plant rotary_pendulum\n  input |u| <= 20 rad/s^2\n  rate 15 Hz\n"
                 "atom b = hold up with lqr(Q = diag(1, 1, 100, 1), R = 1) for 1 s\nrun b\n")
    run = lambda *a: subprocess.run([sys.executable, "-m", "dmdl", "check", str(f), *a],  # noqa: E731
                                    capture_output=True, text=True, timeout=120)
    assert run().returncode == 0
    late = run("--delay", "1")
    assert late.returncode == 1 and "error[unstable-sampled]" in late.stderr, late.stderr
    bad = run("--delay", "20")
    assert bad.returncode == 2 and "0 to 10 samples" in bad.stderr
