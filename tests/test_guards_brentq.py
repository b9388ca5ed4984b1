"""dmdl.automaton.guards.brentq takes scipy.optimize.brentq's very steps: the same points
evaluated, in the same order, the same root to the last bit, the same errors."""

from __future__ import annotations

import math
import random

import pytest
from scipy.optimize import brentq as scipy_brentq

from dmdl.automaton.guards import brentq


def _functions(rng: random.Random):
    for i in range(3000):
        c, d = rng.uniform(-3, 3), rng.uniform(0.1, 5)
        kind = i % 7
        if kind == 0:
            yield lambda x, c=c, d=d: math.sin(d * x) - c / 3
        elif kind == 1:
            yield lambda x, c=c: (x - c) ** 3 + 0.01 * (x - c)
        elif kind == 2:
            yield lambda x, c=c: math.exp(x - c) - 1
        elif kind == 3:
            yield lambda x, c=c, d=d: math.tanh(d * (x - c)) + 1e-3
        elif kind == 4:
            yield lambda x, c=c: (x - c) * (x + c) * (x - 0.5)
        elif kind == 5:  # a step: bisection all the way
            yield lambda x, c=c: -1.0 if x < c else 1.0
        else:  # a guard-like margin: a root of a quadratic form's level
            yield lambda x, c=c, d=d: 1.0 - (d * (x - c)) ** 2


def _run(fn, f, a, b, **kw):
    calls: list[float] = []

    def g(x):
        calls.append(x)
        return f(x)

    try:
        return fn(g, a, b, **kw), None, calls
    except (ValueError, RuntimeError) as exc:
        return None, type(exc), calls


@pytest.mark.parametrize("xtol", [1e-12, 2e-12, 1e-6])
def test_the_same_steps_and_root_as_scipy(xtol):
    rng = random.Random(11)
    converged = 0
    for f in _functions(rng):
        a, b = rng.uniform(-5, 0), rng.uniform(0, 5)
        ours = _run(brentq, f, a, b, xtol=xtol)
        theirs = _run(scipy_brentq, f, a, b, xtol=xtol)
        assert ours == theirs, (a, b)
        converged += ours[1] is None
    assert converged > 1000  # most brackets hold a root: the comparison is not of errors only


def test_the_errors_are_scipys():
    with pytest.raises(ValueError, match="different signs"):
        brentq(lambda x: x * x + 1, -1.0, 1.0)
    with pytest.raises(ValueError, match="NaN"):
        brentq(lambda x: math.nan if x > 0.1 else -1.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="xtol"):
        brentq(lambda x: x, -1.0, 1.0, xtol=0.0)
    with pytest.raises(ValueError, match="rtol"):
        brentq(lambda x: x, -1.0, 1.0, rtol=1e-18)
    for fn in (brentq, scipy_brentq):
        with pytest.raises(RuntimeError, match="converge"):
            fn(lambda x: x ** 3 - 0.3, 0.0, 1.0, maxiter=2)
    assert brentq(lambda x: x, 0.0, 1.0) == 0.0 and brentq(lambda x: x - 1.0, 0.0, 1.0) == 1.0
