"""A transcription in Python floats of dmdl's own sine and cosine (dmdl/plants/dmdl_math.h).

Python floats are IEEE doubles and Python never fuses a multiply and an add, so this computes the
header's algorithm bit for bit: tests/test_trig.py holds the compiled one to it, and
tests/test_native.py evaluates each catalogue model's equations with it to check the generated C
bit for bit.
"""

from __future__ import annotations

__all__ = ["SCALAR_MATH_DMDL", "sincos_reference"]

import struct
from types import SimpleNamespace

from dmdl.plants.model import SCALAR_MATH

# fdlibm's constants (FreeBSD msun: e_rem_pio2.c, k_sin.c, k_cos.c)
_INVPIO2 = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e+00
_PIO2_2, _PIO2_2T = 6.07710050630396597660e-11, 2.02226624879595063154e-21
_PIO2_3, _PIO2_3T = 2.02226624871116645580e-21, 8.47842766036889956997e-32
_S = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
      2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_C = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
      -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)
_SHIFT = 1.5 * 2.0**52
_LIMIT = 2.0**50


def _kernel_sin(x: float, y: float) -> float:
    s1, s2, s3, s4, s5, s6 = _S
    z = x * x
    w = z * z
    r = s2 + z * (s3 + z * s4) + z * w * (s5 + z * s6)
    v = z * x
    return x - ((z * (0.5 * y - v * r) - y) - v * s1)


def _kernel_cos(x: float, y: float) -> float:
    c1, c2, c3, c4, c5, c6 = _C
    z = x * x
    w = z * z
    r = z * (c1 + z * (c2 + z * c3)) + w * w * (c4 + z * (c5 + z * c6))
    hz = 0.5 * z
    c = 1.0 - hz
    return c + (((1.0 - c) - hz) + (z * r - x * y))


def sincos_reference(x: float) -> tuple[float, float]:
    """The header's algorithm in Python floats (IEEE doubles, no fused operations)."""
    if not abs(x) < _LIMIT:  # NaN too
        none = x - x  # 0 for a finite x, NaN for NaN and the infinities
        return none, 1.0 + none
    nb = x * _INVPIO2 + _SHIFT
    fn = nb - _SHIFT
    q = struct.unpack("<Q", struct.pack("<d", nb))[0] & 3
    r = x - fn * _PIO2_1
    for p, pt in ((_PIO2_2, _PIO2_2T), (_PIO2_3, _PIO2_3T)):
        t = r
        w = fn * p
        r = t - w
        w = fn * pt - ((t - r) - w)
    y0 = r - w
    y1 = (r - y0) - w
    ks, kc = _kernel_sin(y0, y1), _kernel_cos(y0, y1)
    s, c = (kc, ks) if q & 1 else (ks, kc)
    return (-s if q & 2 else s), (-c if (q + 1) & 2 else c)


SCALAR_MATH_DMDL = SimpleNamespace(**{**vars(SCALAR_MATH), "sin": lambda x: sincos_reference(x)[0],
                                      "cos": lambda x: sincos_reference(x)[1]})
"""The scalar namespace of :mod:`dmdl.plants.model` with this sine and cosine in place of math's."""
