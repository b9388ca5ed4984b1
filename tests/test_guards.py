"""Guards as witness functions: levels, wrap-aware crossings with hysteresis, composites."""

from __future__ import annotations

import math

import numpy as np

from dmdl.automaton import guards as G
from dmdl.plants.base import wrap_angle


def ctx(t, *x, u=0.0):
    return G.GuardContext(t, np.array(x, dtype=float), np.array([u]))


def test_level_fires_when_value_nonnegative_and_respects_dwell():
    g = G.Level(lambda c: c.x[0] - 1.0, "x >= 1", min_dwell=0.5)
    assert not g.fires(ctx(0.0, 0.5))
    assert not g.fires(ctx(0.1, 2.0))  # true, but within the dwell
    assert g.fires(ctx(0.6, 2.0))
    assert g.value(ctx(0.0, 3.0)) == 2.0


def test_crossing_direction_and_wrap_jump():
    fn = lambda c: float(wrap_angle(c.x[0] - math.pi))  # noqa: E731  theta crosses pi
    up = G.Crossing(fn, "theta crosses pi upward", direction=1)
    up.reset(ctx(0, 3.0))
    assert not up.fires(ctx(0.1, 3.1))
    assert up.fires(ctx(0.2, 3.2))  # from below pi to above
    down = G.Crossing(fn, "down", direction=-1)
    down.reset(ctx(0, 3.0))
    assert not down.fires(ctx(0.1, 3.2))  # upward is not downward
    # the wrap on the far side (theta passing 0, where wrap(theta - pi) jumps by 2 pi) is no crossing
    either = G.Crossing(fn, "either", direction=0)
    either.reset(ctx(0, -0.1))
    assert not either.fires(ctx(0.1, 0.1))


def test_crossing_hysteresis_rearms_only_after_leaving():
    g = G.Crossing(lambda c: c.x[0], "x crosses 0", direction=0, hysteresis=0.1)
    g.reset(ctx(0, -0.5))
    assert g.fires(ctx(0.1, 0.01))
    assert not g.fires(ctx(0.2, -0.01))  # chatter near zero: not armed
    assert not g.fires(ctx(0.3, 0.02))
    assert not g.fires(ctx(0.4, 0.5))  # leaves by more than the hysteresis: re-armed
    assert g.fires(ctx(0.5, -0.2))


def test_composites_combine_values_and_firing():
    a = G.Level(lambda c: c.x[0], "x >= 0")
    b = G.Level(lambda c: c.x[1], "y >= 0")
    both = G.AllOf([a, b], "x >= 0 and y >= 0")
    any_ = G.AnyOf([a, b], "x >= 0 or y >= 0")
    neg = G.Negation([a], "not x >= 0")
    c1 = ctx(0, 1.0, -2.0)
    assert not both.fires(c1) and any_.fires(c1) and not neg.fires(c1)
    assert both.value(c1) == -2.0 and any_.value(c1) == 1.0 and neg.value(c1) == -1.0
    assert both.fires(ctx(0, 1.0, 0.0))


def test_after_is_time_in_mode():
    g = G.after(2.0)
    assert not g.fires(ctx(1.999, 0.0))
    assert g.fires(ctx(2.0, 0.0))
    assert g.description == "after 2 s"
