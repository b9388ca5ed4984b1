"""Expressions with units: the evaluator, dimensions, and the located errors with hints.

Expected values are computed here by hand or with numpy directly (deg = pi/180 rad, ms = 1e-3 s,
Hz = 1/s, thesis units: angles in rad, input of the rotary pendulums in rad/s^2, (3.11)/(3.15)).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dmdl.parser import ExpressionError, ScriptErrors, Value, evaluate, parse
from dmdl.parser import ast as A
from dmdl.parser.units import ANGLE, FREQUENCY, PLAIN, TIME, Dimension, UnitSyntaxError, parse_unit


def E(src: str) -> A.Expr:
    v = parse(f"plant p\npoint q = {src}").points[0].value
    assert not isinstance(v, A.StateLiteral)
    return v


def ev(src: str, env: dict | None = None) -> Value:  # type: ignore[type-arg]
    return evaluate(E(src), env)


def err(fn) -> ExpressionError:  # type: ignore[no-untyped-def]
    with pytest.raises(ExpressionError) as info:
        fn()
    return info.value


# ---------------------------------------------------------------- units


def test_parse_unit_table() -> None:
    assert parse_unit("s") == (1.0, TIME)
    assert parse_unit("ms") == (1e-3, TIME)
    assert parse_unit("Hz") == (1.0, FREQUENCY)
    f, d = parse_unit("deg")
    assert d == ANGLE and f == pytest.approx(math.pi / 180)
    assert parse_unit("rad/s^2") == (1.0, Dimension(-2, 1))
    f, d = parse_unit("deg/ms")
    assert d == Dimension(-1, 1) and f == pytest.approx((math.pi / 180) / 1e-3)
    assert parse_unit("s^-1")[1] == FREQUENCY
    with pytest.raises(UnitSyntaxError):
        parse_unit("furlong")


def test_dimension_words() -> None:
    assert TIME.describe() == "a time (s)" and FREQUENCY.unit() == "Hz"
    assert Dimension(-2, 1).unit() == "rad/s^2" and Dimension(2, 0).unit() == "s^2"
    assert PLAIN.describe() == "a plain number"


def test_deg_and_ms_convert_to_si() -> None:
    assert ev("180 deg").as_angle() == pytest.approx(math.pi)
    assert ev("90 deg + pi / 2").as_angle() == pytest.approx(math.pi)
    assert ev("500 ms").as_time() == pytest.approx(0.5)
    assert ev("2 s + 500 ms").as_time() == pytest.approx(2.5)
    assert ev("60 Hz").as_frequency() == 60.0


def test_products_and_quotients_carry_dimensions() -> None:
    v = ev("2 * 3 s")
    assert v.dim == TIME and v.as_time() == 6.0
    f = ev("1 / (4 s)")
    assert f.dim == FREQUENCY and f.as_frequency() == 0.25
    a = ev("20 rad/s^2")
    assert a.dim == Dimension(-2, 1) and a.data == 20.0
    # spaced units are the unit names as values: 2 rad / s == 2 rad/s
    b = ev("2 rad / s")
    assert b.dim == Dimension(-1, 1) and b.data == 2.0
    assert ev("(3 s)^2").dim == Dimension(2, 0)


def test_angle_is_compatible_with_plain_numbers() -> None:
    v = ev("pi - 5 deg")
    assert v.as_angle() == pytest.approx(math.pi - 5 * math.pi / 180)
    assert ev("0.5 rad").as_number() == 0.5


# ---------------------------------------------------------------- arithmetic


@pytest.mark.parametrize(("src", "value"), [
    ("1 + 2 * 3 ^ 2", 19.0),
    ("-2 ^ 2", -4.0),
    ("2 ^ -1", 0.5),
    ("10 - 4 - 3", 3.0),
    ("2 ^ 3 ^ 2", 512.0),
    ("(1 + 2) * 3", 9.0),
    ("8 / 4 / 2", 1.0),
    ("+3", 3.0),
    ("1.5e3", 1500.0),
    ("sqrt(16)", 4.0),
    ("abs(-2.5)", 2.5),
    ("cos(pi)", -1.0),
])
def test_arithmetic(src: str, value: float) -> None:
    assert ev(src).as_number() == pytest.approx(value)


def test_vectors_matrices_diag_eye() -> None:
    m = ev("[[1, 2], [3, 4]]").as_matrix(2, 2)
    np.testing.assert_array_equal(m, np.array([[1.0, 2.0], [3.0, 4.0]]))
    mv = ev("[[1, 2], [3, 4]] * [1, 1]").as_vector(2)
    np.testing.assert_array_equal(mv, np.array([[1, 2], [3, 4]]) @ np.array([1, 1]))
    np.testing.assert_array_equal(ev("diag(1, 1, 10, 1)").as_matrix(4, 4), np.diag([1.0, 1, 10, 1]))
    np.testing.assert_array_equal(ev("diag([2, 3])").as_matrix(2, 2), np.diag([2.0, 3.0]))
    np.testing.assert_array_equal(ev("100 * eye(6)").as_matrix(6, 6), 100 * np.eye(6))
    np.testing.assert_array_equal(ev("zeros(2, 3)").as_matrix(2, 3), np.zeros((2, 3)))
    np.testing.assert_array_equal(ev("[1, 2] + [3, 4]").as_vector(2), np.array([4.0, 6.0]))
    np.testing.assert_array_equal(ev("2 * [1, -1]").as_vector(), np.array([2.0, -2.0]))
    # a vector is one row of a matrix (a gain k for one input)
    assert ev("[0.7, 2.18, 200]").as_matrix(1, 3).shape == (1, 3)


def test_env_lookup_and_integers() -> None:
    assert ev("theta2 * 2", {"theta2": 0.25}).as_number() == 0.5
    assert ev("x", {"x": Value(3.0, TIME)}).as_time() == 3.0
    np.testing.assert_array_equal(ev("k", {"k": np.array([1.0, 2.0])}).as_vector(2), [1.0, 2.0])
    assert ev("3").as_integer(minimum=1) == 3
    assert err(lambda: ev("2.5").as_integer()).first.code == "not-integer"


# ---------------------------------------------------------------- dimension errors, located, with hints


def _atom_duration(line: str) -> tuple[A.Expr, str]:
    text = f"plant p\natom a = hold p with c {line}"
    atom = parse(text).atoms[0]
    assert atom.duration is not None
    return atom.duration.value, text


def test_for_2_hz_is_not_a_time() -> None:
    expr, text = _atom_duration("for 2 Hz")
    e = err(lambda: evaluate(expr).as_time())
    d = e.first
    assert d.code == "wrong-dimension"
    assert d.message == "expected a time, got a frequency (Hz), 2 Hz"
    assert d.hint is not None and "`0.5 s`" in d.hint  # one period of 2 Hz
    assert (d.span.line, d.span.column, d.span.end_column) == (2, text.splitlines()[1].index("2 Hz") + 1,
                                                               text.splitlines()[1].index("2 Hz") + 5)
    assert isinstance(e, ScriptErrors) and isinstance(e, ValueError)
    rendered = e.with_source(text).render()
    assert "^^^^" in rendered and "hint:" in rendered


def test_rate_3_s_is_not_a_frequency() -> None:
    text = "plant p rate 3 s"
    rate = parse(text).plant.rate
    assert rate is not None
    d = err(lambda: evaluate(rate).as_frequency()).first
    assert d.code == "wrong-dimension" and d.message.startswith("expected a frequency, got a time (s)")
    assert d.hint is not None and "0.333333 Hz" in d.hint
    assert (d.span.line, d.span.column) == (1, 14)


def test_missing_unit_on_a_duration() -> None:
    expr, _ = _atom_duration("for 2")
    d = err(lambda: evaluate(expr).as_time()).first
    assert d.code == "wrong-dimension" and "plain number" in d.message
    assert d.hint == "add a unit: `2 s` or `2 ms`"
    d2 = err(lambda: ev("60").as_frequency()).first
    assert d2.hint == "add a unit: `60 Hz`"


def test_other_wrong_dimensions() -> None:
    assert err(lambda: ev("1 s + 1 Hz")).first.code == "wrong-dimension"
    assert err(lambda: ev("2 s").as_angle()).first.code == "wrong-dimension"
    assert err(lambda: ev("2 s").as_number()).first.hint == "remove the unit"
    assert err(lambda: ev("sin(1 s)")).first.code == "wrong-dimension"
    assert err(lambda: ev("sqrt(2 s)")).first.code == "wrong-dimension"
    assert err(lambda: ev("2 ^ (1 s)")).first.code == "wrong-dimension"
    assert err(lambda: ev("(2 s) ^ 0.5")).first.code == "wrong-dimension"
    assert ev("20 rad/s^2").as_scalar(Dimension(-2, 1)) == 20.0
    assert ev("20").as_scalar(Dimension(-2, 1), plain_ok=True) == 20.0
    assert err(lambda: ev("20 s").as_scalar(Dimension(-2, 1), plain_ok=True)).first.code == "wrong-dimension"


def test_shape_errors_have_hints() -> None:
    d = err(lambda: ev("diag(1, 2, 3)").as_matrix(4, 4)).first
    assert d.code == "wrong-shape" and d.message == "expected a 4x4 matrix, got a 3x3 matrix"
    assert d.hint is not None and "diag" in d.hint
    d2 = err(lambda: ev("[1, 2, 3]").as_vector(2)).first
    assert d2.message == "expected a vector of 2 entries, got 3"
    assert err(lambda: ev("[[1, 2], [3]]")).first.code == "ragged-matrix"
    assert err(lambda: ev("[1, 2] * [3, 4]")).first.code == "wrong-shape"
    assert err(lambda: ev("[1, 2] + [1, 2, 3]")).first.code == "wrong-shape"
    assert err(lambda: ev("[1, 2]").as_time()).first.code == "wrong-shape"
    assert err(lambda: ev("eye(0)")).first.code == "out-of-range"


def test_names_functions_and_bad_values() -> None:
    d = err(lambda: ev("thta2 + 1", {"theta2": 0.0})).first
    assert d.code == "unknown-name" and d.hint == "did you mean `theta2`?"
    assert (d.span.line, d.span.column) == (2, 11)
    assert err(lambda: ev("dag(1, 2)")).first.hint == "did you mean `diag`?"
    assert err(lambda: ev("diag")).first.hint == "`diag` is a function: write `diag(...)`"
    assert err(lambda: ev("1 / (2 - 2)")).first.code == "division-by-zero"
    assert err(lambda: ev("10 ^ 400")).first.code == "not-finite"
    assert err(lambda: ev("(-8) ^ 0.5")).first.code == "not-finite"
    assert err(lambda: ev("(a, b)")).first.code == "tuple-not-value"
    assert err(lambda: ev("log(0)")).first.code == "not-finite"


def test_deep_expression_does_not_raise_recursion_error() -> None:
    # built directly (the parser refuses such depth): the evaluator still reports, never crashes
    span = A.Span("<t>", 1, 1, 1, 2, 0, 1)
    e: A.Expr = A.Number(span, 1.0, None, "1")
    for _ in range(5000):
        e = A.UnaryOp(span, "-", e)
    assert err(lambda: evaluate(e)).first.code == "too-deep"
