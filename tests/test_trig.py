"""dmdl's own sine and cosine (dmdl/plants/dmdl_math.h), the ones the compiled catalogue models call.

They exist so that the batch engine's vectorised fields give a single run's bits (a libm's scalar
calls do not vectorise, and a vector libm rounds differently).  What they must be:

- **accurate**: within one ulp of the C library's sin and cos (glibc's are correctly rounded in
  practice; two results each within an ulp of the true value, a faithful rounding, are at most
  one ulp apart), on random arguments, on arguments next to multiples of pi/2 (where a short
  reduction loses everything) and on tiny ones;
- **defined everywhere**: bounded for every finite x (0 and 1 from 2**50 on, where a double
  resolves no finer than a quarter radian), NaN for NaN and the infinities, as libm;
- **the algorithm written down**: bit for bit the Python transcription below of fdlibm's
  method as the header states it, so a compiler that reorders or fuses the arithmetic fails here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

_native = pytest.importorskip("dmdl.plants._native")

from trig_reference import _INVPIO2, sincos_reference  # noqa: E402


def native_sincos(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = np.ascontiguousarray(x, dtype=float)
    s, c = np.empty_like(x), np.empty_like(x)
    _native.sincos(x, s, c)
    return s, c


def ulps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The distance in units in the last place, counted along the doubles (signs included)."""
    def ordered(v: np.ndarray) -> np.ndarray:
        i = v.view(np.int64)
        return np.where(i < 0, np.int64(-(2**63)) - i, i)

    return np.abs(ordered(np.asarray(a, float)) - ordered(np.asarray(b, float)))


def arguments(rng: np.random.Generator, count: int) -> np.ndarray:
    near = np.round(rng.uniform(-1e6, 1e6, count)) * (math.pi / 2)  # next to multiples of pi/2
    near += rng.integers(-3, 4, count) * np.spacing(near)
    return np.concatenate([
        rng.uniform(-10.0, 10.0, count),
        rng.uniform(-2.0**20 * math.pi / 2, 2.0**20 * math.pi / 2, count),
        near,
        rng.uniform(-1e-3, 1e-3, count),
        rng.uniform(-1e-300, 1e-300, count // 10),
        np.array([0.0, -0.0, math.pi / 4, -math.pi / 4, math.pi / 2, math.pi]),
    ])


def test_within_an_ulp_of_the_c_library():
    x = arguments(np.random.default_rng(11), 50_000)
    s, c = native_sincos(x)
    ref_s = np.array([math.sin(v) for v in x])
    ref_c = np.array([math.cos(v) for v in x])
    assert ulps(s, ref_s).max() <= 1, x[np.argmax(ulps(s, ref_s))]
    assert ulps(c, ref_c).max() <= 1, x[np.argmax(ulps(c, ref_c))]
    # the check has teeth: an argument reduced with a pi/2 good to 53 bits only is far off next
    # to the multiples of pi/2
    naive = np.sin(x - np.round(x * _INVPIO2) * (math.pi / 2))
    assert ulps(np.abs(naive), np.abs(ref_s)).max() > 1000


def test_beyond_exact_reduction_within_the_arguments_own_resolution():
    # above 2**20 pi/2 the product n * pio2_1 is no longer exact: the error is then of the order
    # of an ulp of x, the resolution x itself has (a state that large has long diverged)
    rng = np.random.default_rng(13)
    x = rng.uniform(2.0**20 * math.pi / 2, 2.0**30, 20_000) * rng.choice([-1.0, 1.0], 20_000)
    s, c = native_sincos(x)
    assert (np.abs(s - np.sin(x)) <= np.spacing(np.abs(x))).all()
    assert (np.abs(c - np.cos(x)) <= np.spacing(np.abs(x))).all()


def test_bit_for_bit_the_written_algorithm():
    x = np.concatenate([arguments(np.random.default_rng(12), 5_000),
                        [2.0**40, -(2.0**45), 2.0**50, 1e300, math.inf, -math.inf, math.nan]])
    s, c = native_sincos(x)
    ref = np.array([sincos_reference(float(v)) for v in x])
    assert np.array_equal(np.isnan(s), np.isnan(ref[:, 0])) and np.array_equal(np.isnan(c), np.isnan(ref[:, 1]))
    fin = ~np.isnan(ref[:, 0])
    assert s[fin].tobytes() == ref[fin, 0].tobytes()
    assert c[fin].tobytes() == ref[fin, 1].tobytes()


def test_bounded_for_every_finite_argument_nan_for_the_others():
    s, c = native_sincos(np.array([math.nan, math.inf, -math.inf]))
    assert np.isnan(s).all() and np.isnan(c).all()
    s, c = native_sincos(np.array([2.0**50, -(2.0**50), 1e300, -1e17, np.finfo(float).max]))
    assert (s == 0.0).all() and (c == 1.0).all()
    # up to 2**50 the reduction stays within a fraction of a radian: values on the circle
    rng = np.random.default_rng(14)
    x = np.exp(rng.uniform(math.log(2.0**30), math.log(2.0**50), 20_000)) * rng.choice([-1.0, 1.0], 20_000)
    x = np.append(x, [np.nextafter(2.0**50, 0.0), -np.nextafter(2.0**50, 0.0)])
    s, c = native_sincos(x)
    assert np.isfinite(s).all() and np.isfinite(c).all()
    assert np.abs(s * s + c * c - 1.0).max() < 1e-12


def test_sincos_checks_its_arguments():
    x = np.zeros(4)
    with pytest.raises(TypeError, match="3 arguments"):
        _native.sincos(x, x)
    with pytest.raises(TypeError, match="s: expected 4 float64 values"):
        _native.sincos(x, np.empty(3), np.empty(4))
    with pytest.raises(TypeError, match="float64"):
        _native.sincos(np.zeros(4, dtype=np.float32), np.empty(4), np.empty(4))
