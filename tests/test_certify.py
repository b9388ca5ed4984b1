"""The certified nonlinear region of attraction of a hold (dmdl.control.certify).

Thm 4.1.2 proves the region ``L`` for the linear model; the certified set ``{V <= c}`` must lie
in ``L`` and be one where the executor's law (sampled, held, saturated, on the nonlinear plant)
makes ``V`` decrease.  The checks here are independent of the module's own: fresh samples from
another seed, scipy's solve_ivp as the reference integrator, and the executor's SimBackend.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from dmdl.checker import check_file, check_source
from dmdl.control import certify
from dmdl.control.certify import CertifiedRegion, certified_region
from dmdl.control.hold import HoldController
from dmdl.errors import ControlDesignError
from dmdl.plants.sim import SimBackend

ROOT = Path(__file__).resolve().parents[1]

PENDULUM_UP = """
plant pendulum
  input |u| <= 3
  rate 100 Hz
  start at {x: pi - 0.05}

atom balance = hold up with lqr(Q = diag(10, 1))

run balance for 2 s
"""


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    """Every test gets its own empty disk cache and an empty memory cache."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("DMDL_NO_CACHE", raising=False)
    certify.clear_memory_cache()
    yield
    certify.clear_memory_cache()


def _linear(atom):
    """The hold's linear region L of Thm 4.1.2 (the plan carries the certified region, L inside it)."""
    return getattr(atom.region, "linear", atom.region)


def _hold(plan, name):
    atom = next(a for a in plan.atoms if a.name == name)
    ctl = atom.make_controller()
    return atom, ctl


def _plan_file(script):
    r = check_file(ROOT / "scripts" / script)
    if r.plan is None:
        pytest.skip(f"{script} does not check today: {[d.message for d in r.diagnostics][:1]}")
    return r.plan


def _build(plan, name, **kw):
    atom, ctl = _hold(plan, name)
    cr = certified_region(plan.plant, _linear(atom), ctl.k, atom.point, ctl.u_eq, 1.0 / plan.dt, **kw)
    return atom, ctl, cr


@pytest.fixture(scope="module")
def pendulum_up():
    r = check_source(PENDULUM_UP)
    assert r.plan is not None, [d.message for d in r.diagnostics]
    return r.plan


@pytest.fixture(scope="module")
def rotary_up():
    return _plan_file("swingup.chor")


def _uniform(rng, cr, N, shrink=1.0):
    """Deviations uniform in {e'Pe <= shrink c}, drawn here independently of the module."""
    n = cr.n
    C = np.linalg.cholesky(cr.P)
    z = rng.normal(size=(N, n))
    z /= np.linalg.norm(z, axis=1)[:, None]
    z *= rng.uniform(size=(N, 1)) ** (1.0 / n)
    e = math.sqrt(shrink * cr.c) * np.linalg.solve(C.T, z.T).T
    return e


def test_certified_inside_linear_region(pendulum_up, rotary_up):
    rng = np.random.default_rng(12345)
    for plan, name in ((pendulum_up, "balance"), (rotary_up, "balance"), (rotary_up, "settle")):
        atom, _, cr = _build(plan, name, n_samples=2000, cache=False)
        assert isinstance(cr, CertifiedRegion) and not cr.empty and cr.c > 0
        assert cr.violations == 0 and cr.confidence_bound == pytest.approx(3.0 / 2000)
        e = _uniform(rng, cr, 3000)
        if cr.quotient:
            e = e + np.outer(rng.uniform(-5, 5, size=len(e)), cr.stationary.w)
        x = atom.point + e
        assert np.all(cr.contains(x))
        # E(K, 0) ⊂ L analytically, so these are inside L by a margin, not by rounding
        assert np.all(np.asarray(_linear(atom).margin(x)) >= -1e-9 * math.sqrt(_linear(atom).alpha0))
        # the hot path agrees with the batched margin (same formula, one compiled call)
        for xi in x[:50]:
            assert cr.guard_margin(np.ascontiguousarray(xi)) == pytest.approx(
                cr.margin(xi, normalized=True), abs=1e-12)
        assert cr.guard_margin(np.ascontiguousarray(atom.point, dtype=float)) == pytest.approx(1.0)


def test_decrease_against_solve_ivp(pendulum_up, rotary_up):
    """V(F(e)) < V(e) on fresh points (another seed), F integrated by solve_ivp (DOP853).

    rtol 1e-11 / atol 1e-13 leaves an integration error ~1e-11 |e|, far below the relative
    decrease of V over one sample (>= 1/lambda_max(P), ~1e-3 here); the test requires the
    decrease to exceed 1e-9 V, i.e. 100 times that error, so it does not depend on rounding.
    """
    rng = np.random.default_rng(2024)
    for plan, name in ((pendulum_up, "balance"), (rotary_up, "balance")):
        atom, ctl, cr = _build(plan, name, n_samples=2000, cache=False)
        plant, dt = plan.plant, plan.dt
        # 150 interior points and 50 on the boundary V = c (uniform points scaled out)
        b = _uniform(rng, cr, 50)
        b *= np.sqrt(cr.c / np.einsum("ij,jk,ik->i", b, cr.P, b))[:, None]
        e = np.vstack([_uniform(rng, cr, 150), b])
        for ei in e:
            u = np.clip(ctl.u_eq - ctl.k @ ei, -plan.u_max, plan.u_max)
            sol = solve_ivp(lambda t, x, u=u, f=plant.f: f(x, u), (0.0, dt), atom.point + ei, method="DOP853",
                            rtol=1e-11, atol=1e-13)
            e1 = sol.y[:, -1] - atom.point
            V0, V1 = ei @ cr.P @ ei, e1 @ cr.P @ e1
            assert V1 < V0 * (1.0 - 1e-9), (ei, V0, V1)


def test_simulation_converges(pendulum_up, rotary_up):
    """A few hundred starts in the set converge in the executor's SimBackend, none faulting."""
    rng = np.random.default_rng(7)
    for plan, name, count in ((pendulum_up, "balance", 200), (rotary_up, "balance", 150)):
        atom, ctl, cr = _build(plan, name, n_samples=2000, cache=False)
        rate = 1.0 / plan.dt
        e = _uniform(rng, cr, count)
        if cr.quotient:
            e = e + np.outer(rng.uniform(-2, 2, size=count), cr.stationary.w)
        backend = SimBackend(plan.plant, rate, u_max=plan.u_max)
        hold = HoldController(ctl.k, atom.point, u_eq=ctl.u_eq, angles=cr.angles, region=cr)
        for x0 in atom.point + e:
            t, x = backend.start(x0)
            hold.reset(t, x)
            for _ in range(int(10 * rate)):
                t, x = backend.step(hold(t, x))
                assert cr.guard_margin(x) >= 0.0  # the hold's invariant never fires
            assert cr.level(x) < 1e-3 * cr.c


def test_issue_state_not_certified():
    """The rotary double pendulum at up_down: states of L that leave L at the next sample."""
    plan = _plan_file("double_ud.chor")
    atom, ctl, cr = _build(plan, "hold_ud", n_samples=2000, cache=False)
    L = _linear(atom)
    states = np.array([
        [0.0, -13.9, 0.329, 0.321, 3.85, -6.912],
        [0.0, -13.9, 0.576, -0.925, 3.85, 15.627],
        [0.0, -13.9, 2.111, -4.68, 3.85, 6.854],
    ])
    for x0 in states:
        assert L.contains(x0)  # the linear region says yes ...
        backend = SimBackend(plan.plant, 1.0 / plan.dt, u_max=plan.u_max)
        hold = HoldController(ctl.k, atom.point, u_eq=ctl.u_eq, angles=L.angles, region=L)
        t, x = backend.start(x0)
        hold.reset(t, x)
        t, x = backend.step(hold(t, x))
        assert L.guard_margin(x) < 0.0  # ... and the next sample is outside it (left-region)
        assert not cr.contains(x0)
    assert cr.contains(atom.point)


def test_unstable_sampled_loop(pendulum_up):
    atom, ctl = _hold(pendulum_up, "balance")
    with pytest.raises(ControlDesignError) as info:
        certified_region(pendulum_up.plant, _linear(atom), 200.0 * ctl.k, atom.point, ctl.u_eq, 5.0, cache=False)
    assert info.value.code == "unstable-sampled"


def test_cache_hit_and_corrupt_file(pendulum_up, tmp_path):
    atom, ctl = _hold(pendulum_up, "balance")
    args = (pendulum_up.plant, _linear(atom), ctl.k, atom.point, ctl.u_eq, 1.0 / pendulum_up.dt)
    first = certified_region(*args, n_samples=1000)
    folder = Path(os.environ["XDG_CACHE_HOME"]) / "dmdl"
    files = list(folder.glob("certify-*.json"))
    assert len(files) == 1
    assert (folder.stat().st_mode & 0o777) == 0o700
    assert certified_region(*args, n_samples=1000) is first  # memory
    certify.clear_memory_cache()
    second = certified_region(*args, n_samples=1000)  # disk: JSON keeps floats exactly (repr)
    assert second.c == first.c and np.array_equal(second.P, first.P) and np.array_equal(second.M, first.M)
    assert second.certificate == json.loads(json.dumps(first.certificate))
    # a corrupt file is ignored and recomputed (and rewritten)
    files[0].write_text("{not json")
    certify.clear_memory_cache()
    third = certified_region(*args, n_samples=1000)
    assert third.c == first.c
    assert json.loads(files[0].read_text())["c"] == first.c
    # another seed is another key
    certify.clear_memory_cache()
    certified_region(*args, n_samples=1000, seed=1)
    assert len(list(folder.glob("certify-*.json"))) == 2


def test_no_disk_cache(pendulum_up, monkeypatch):
    monkeypatch.setenv("DMDL_NO_CACHE", "1")
    assert certify.cache_directory() is None
    atom, ctl = _hold(pendulum_up, "balance")
    certified_region(pendulum_up.plant, _linear(atom), ctl.k, atom.point, ctl.u_eq, 100.0, n_samples=500)
    assert not (Path(os.environ["XDG_CACHE_HOME"]) / "dmdl").exists()


def test_symlinked_cache_refused(tmp_path, monkeypatch):
    real = tmp_path / "elsewhere"
    real.mkdir(mode=0o700)
    base = tmp_path / "xdg"
    base.mkdir()
    (base / "dmdl").symlink_to(real)
    monkeypatch.setenv("XDG_CACHE_HOME", str(base))
    assert certify.cache_directory() is None


def test_region_interface(pendulum_up, rotary_up):
    for plan, name in ((pendulum_up, "balance"), (rotary_up, "balance")):
        atom, _, cr = _build(plan, name, n_samples=500, cache=False)
        L = _linear(atom)
        for attr in ("kind", "stationary", "center", "angles", "u_max", "u_eq", "u_eff", "K", "alpha0",
                     "gain", "limit"):
            assert getattr(cr, attr) is getattr(L, attr)
        assert cr.linear is L and cr.empty is False
        x = atom.point + 1e-3
        assert isinstance(cr.contains(x), bool) and cr.contains(np.tile(x, (3, 1))).shape == (3,)
        assert cr.margin(atom.point, normalized=True) == pytest.approx(1.0)
        assert "certified region" in cr.describe() and "0 violations" in cr.describe()
        json.dumps(cr.certificate)
        cert = cr.certificate
        assert cert["violations"] == 0 and cert["samples_interior"] == 500 and cert["rk4_max_difference"] >= 0
        if cr.quotient:
            # along Ker A the rest point is free: best_v is the P-projection, and shifts keep V
            w = cr.stationary.w
            assert cr.level(x + 3.0 * w) == pytest.approx(cr.level(x), rel=1e-9, abs=1e-15)
            assert cr.best_v(x + 3.0 * w) == pytest.approx(cr.best_v(x) + 3.0, abs=1e-9)
        else:
            assert cr.best_v(x) == 0.0
