"""The compiled parts of dmdl; all other metadata is in pyproject.toml.

One small C extension (plain CPython API, no build dependency beyond a C compiler):

- ``dmdl.plants._native``: the simulated plant's integrator (DOP853) with the models' vector
  fields in C (``_models.h``, generated from the models' one definition by
  ``python -m dmdl.plants.codegen``), one call per control sample.  Two sources: the integrator
  core in plain C (``dop853.c``, no Python API) and the thin CPython binding (``_native.c``).

It is ``optional=True``: without a C compiler the install still succeeds and dmdl uses the
pure-Python code it mirrors (also selected at run time with ``DMDL_NATIVE=0``).
``-ffp-contract=off`` keeps the arithmetic as written (no fused multiply-adds), so the compiled
results do not depend on the target's instruction set: the batch engine's 8-row code is also
built for AVX2 and AVX-512 and picked when the module loads (``DOP853_CLONES`` in ``dop853.h``),
with the same bits.
"""

from setuptools import Extension, setup

_FLAGS = ["-O3", "-ffp-contract=off"]

setup(ext_modules=[
    # dop853.c: the integrator core (plain C); _native.c: its CPython binding;
    # _models.h: the catalogue's vector fields, generated from the models' equations
    Extension("dmdl.plants._native", ["dmdl/plants/_native.c", "dmdl/plants/dop853.c"],
              depends=["dmdl/plants/dop853.h", "dmdl/plants/_models.h", "dmdl/plants/dmdl_math.h"], optional=True,
              extra_compile_args=_FLAGS),
])
