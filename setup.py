"""The compiled parts of dmdl; all other metadata is in pyproject.toml.

Two small C extensions (plain CPython API, no build dependency beyond a C compiler):

- ``dmdl.plants._native``: the simulated plant's integrator (DOP853) with the models' vector
  fields in C, one call per control sample;
- ``dmdl.control._kernels``: the hold's per-sample kernels (wrapped state error, quadratic
  form of its region of attraction, affine law).

Both are ``optional=True``: without a C compiler the install still succeeds and dmdl uses the
pure-Python code they mirror (also selected at run time with ``DMDL_NATIVE=0``).
``-ffp-contract=off`` keeps the arithmetic as written (no fused multiply-adds), so the compiled
results do not depend on the target's instruction set.
"""

from setuptools import Extension, setup

_FLAGS = ["-O2", "-ffp-contract=off"]

setup(ext_modules=[
    Extension("dmdl.plants._native", ["dmdl/plants/_native.c"], optional=True, extra_compile_args=_FLAGS),
    Extension("dmdl.control._kernels", ["dmdl/control/_kernels.c"], optional=True, extra_compile_args=_FLAGS),
])
