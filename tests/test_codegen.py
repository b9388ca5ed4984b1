"""The one definition of a model: tracing, the generated catalogue, user plants compiled on first use.

Every model's vector field is written once (``equations``); the scalar path, the batch path,
the linearisation and the compiled C all come from it.  These tests check that the checked-in C
is what the definitions generate, that the tracer refuses what it cannot trace with a clear
error, and that a plant from outside the catalogue is compiled and integrated natively, with the
same bits as its scalar path.
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from dmdl.errors import DmdlError
from dmdl.plants import load, names
from dmdl.plants.base import Plant
from dmdl.plants.codegen import compiled_model, generate_catalogue, model_key
from dmdl.plants.integrate import native_model, native_reason
from dmdl.plants.model import ModelFormError, trace
from dmdl.plants.sim import SimBackend

_native = pytest.importorskip("dmdl.plants._native", reason="the C extension is not built")


def test_the_checked_in_catalogue_is_what_the_equations_generate():
    from pathlib import Path

    import dmdl.plants

    header = Path(dmdl.plants.__file__).with_name("_models.h").read_text()
    assert header == generate_catalogue(), "stale: run `python -m dmdl.plants.codegen` and rebuild"
    proc = subprocess.run([sys.executable, "-m", "dmdl.plants.codegen", "--check"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


class Gyro(Plant):
    """A plant outside the catalogue, in the one-definition form (a damped, driven rotor with a
    spring on its second coordinate): compiled on first use."""

    name = "gyro_test"
    state_names = ("a", "a_dot", "b", "b_dot")
    angles = ("a",)
    defaults = {"w": 2.0, "c": 0.3, "s": 0.7}

    def constants(self):
        p = self.params
        return {"w2": p["w"] * p["w"], "c": p["c"], "s": p["s"]}

    @staticmethod
    def equations(x, u, k, m):
        a, ad, b, bd = x
        (v,) = u
        return (ad, -k.w2 * m.sin(a) - k.c * ad + v * m.cos(b), bd,
                -k.s * b ** 3 + m.tanh(ad) * m.exp(-b * b) + m.atan2(v, 1.0 + bd * bd) / m.sqrt(2.0 + a * a))


def test_a_user_plant_is_compiled_on_first_use_with_the_bits_of_its_scalar_path(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    plant = Gyro(w=1.7)
    spec = native_model(plant)
    assert spec is not None and spec.model_id == -1 and spec.address != 0
    assert str(tmp_path) in spec.origin and "compiled on first use" in native_reason(plant)
    sim = SimBackend(plant, 100)
    assert sim.integrator_kind == "native"
    rng = np.random.default_rng(7)
    for _ in range(200):
        x, u = rng.normal(0, 2, 4), rng.normal(0, 1, 1)
        assert sim.integrator.rhs(x, u).tobytes() == plant.rhs()(x, u).tobytes()
        np.testing.assert_allclose(plant.f(x, u), plant.rhs()(x, u), rtol=1e-13, atol=1e-13)
    # one library in the private cache, named by its source's hash (later processes reuse it)
    libs = list((tmp_path / "dmdl" / "models").glob("*.so"))
    assert len(libs) == 1


def test_the_linearisation_is_the_derivative_of_the_definition():
    # complex step on the batch path against central differences of the scalar path
    plant = Gyro()
    x0, u0 = np.array([0.3, -0.4, 0.2, 0.5]), np.array([0.25])
    A, B = plant.linearize(x0, u0)
    f = plant.rhs()
    h = 1e-6
    for i in range(4):
        e = np.zeros(4)
        e[i] = h
        np.testing.assert_allclose(A[:, i], (f(x0 + e, u0) - f(x0 - e, u0)) / (2 * h), atol=1e-8)
    np.testing.assert_allclose(B[:, 0], (f(x0, u0 + h) - f(x0, u0 - h)) / (2 * h), atol=1e-8)


def test_thesis_linearisations_survive_the_single_definition():
    # (3.16) corrected at the top: a43 = m2l2 g / I2 = 30.55, b4 = -m2l2 L1 / I2 = -1.408
    A, B = load("rotary_pendulum").linearize("up")
    assert A[3, 2] == pytest.approx(0.109 * 9.81 / 0.035, rel=1e-12)
    assert B[3, 0] == pytest.approx(-0.109 * 0.452 / 0.035, rel=1e-12)
    # (3.14) up-up, recomputed (the printed values are misprints): a43 = 5.649, b6 = -0.8414
    A, B = load("rotary_double_pendulum").linearize("up_up")
    assert A[3, 2] == pytest.approx(5.649, abs=1e-3) and B[5, 0] == pytest.approx(-0.8414, abs=1e-4)


def test_without_a_compiler_a_user_plant_runs_on_python_and_says_why(tmp_path, monkeypatch):
    import dmdl.plants.codegen as codegen

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("CC", "no-such-cc-for-dmdl")
    monkeypatch.setattr(codegen, "_COMPILED", {})
    plant = Gyro()
    assert native_model(plant) is None
    assert "no C compiler" in native_reason(plant)
    assert SimBackend(plant, 50).integrator_kind == "python"
    monkeypatch.delenv("CC")
    monkeypatch.setenv("DMDL_NO_JIT", "1")
    monkeypatch.setattr(codegen, "_COMPILED", {})
    assert compiled_model(plant) == "DMDL_NO_JIT is set"


@pytest.mark.parametrize("body, message", [
    (lambda x, u, k, m: (x[1], u[0] if x[0] > 0 else -u[0]), "straight-line"),
    (lambda x, u, k, m: (x[1], abs(u[0])), "straight-line"),
    (lambda x, u, k, m: (x[1],), "2 derivatives"),
    (lambda x, u, k, m: (x[1], k.nope), "cannot be traced"),
    (lambda x, u, k, m: (x[1], m.erf(x[0])), "cannot be traced"),
    (lambda x, u, k, m: (x[1], "u"), "numbers only"),
    (lambda x, u, k, m: (x[1], u[0] * "u"), "only with numbers"),
])
def test_the_tracer_refuses_what_is_not_one_formula(body, message):
    with pytest.raises(ModelFormError, match=message) as info:
        trace(body, 2, 1, ("c",))
    assert isinstance(info.value, DmdlError) and isinstance(info.value, TypeError)


def test_a_branching_user_plant_falls_back_to_python_with_the_reason(tmp_path, monkeypatch):
    import dmdl.plants.codegen as codegen

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(codegen, "_COMPILED", {})

    class Bang(Plant):
        name = "bang_test"
        state_names = ("x", "x_dot")

        @staticmethod
        def equations(x, u, k, m):
            return (x[1], u[0] if x[0] < 1 else -u[0])

    p = Bang()
    assert native_model(p) is None and "not in the traceable form" in native_reason(p)
    assert p.rhs()(np.array([0.0, 0.0]), np.array([1.0])).tolist() == [0.0, 1.0]


@pytest.mark.parametrize("name", names())
def test_every_catalogue_model_has_one_definition(name):
    cls = type(load(name))
    assert cls.equations is not None
    for attr in ("_f", "_f1", "_jacobian", "rhs"):  # nothing derived is written by hand
        assert not any(attr in vars(k) for k in cls.__mro__ if k is not Plant and k is not object), (name, attr)
    assert model_key(cls) in _native.MODELS


def test_constants_are_computed_once_from_the_parameters():
    p = load("rotary_pendulum", L1=0.5)
    assert p.constants() == {"w0sq": 0.109 * 9.81 / 0.035, "b": 0.109 * 0.5 / 0.035}
    assert native_model(p).params == (0.109 * 9.81 / 0.035, 0.109 * 0.5 / 0.035)
    assert math.isclose(p.vertical_link().w0sq, 0.109 * 9.81 / 0.035)


def test_a_compiled_model_another_user_could_have_written_is_never_loaded(tmp_path, monkeypatch):
    # loading a shared object runs its code: the cached library must be this user's own, as
    # every file of the private cache (docs/safety.md)
    import dmdl.plants.codegen as codegen

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(codegen, "_COMPILED", {})
    spec = native_model(Gyro())
    assert spec is not None
    (lib,) = (tmp_path / "dmdl" / "models").glob("*.so")
    lib.chmod(0o666)
    monkeypatch.setattr(codegen, "_COMPILED", {})
    plant = Gyro()
    assert native_model(plant) is None
    assert "no one else can write" in native_reason(plant)
    assert SimBackend(plant, 50).integrator_kind == "python"
