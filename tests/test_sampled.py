"""Holds as the executor runs them: sampled, held, possibly a sample late (dmdl.control.sampled).

Reference values, each computed here by a route independent of the module's:

* the zero-order hold of the double integrator, ``Ad = [[1, dt], [0, 1]]``, ``Bd = [dt^2/2, dt]``
  (exact), and of the rotary pendulum's upright linearisation by a fine RK4 integration of
  ``dx/dt = A x + B u`` over one sample with ``u`` held;
* the spectral radius of the balance LQR of ``scripts/swingup.chor`` (rotary pendulum at up,
  ``Q = diag(1, 1, 100, 1)``, ``R = 1``, Chapter 6's convention) from the RK4 model's eigenvalues:
  about 0.987 at the rig's 60 Hz (Section 3.1's camera), about 1.80 at 5 Hz (divergent);
* the discrete LQR gain from scipy's own ``solve_discrete_are`` on the RK4 model;
* the affine holds of the damped pendulum (2.5) by hand: at up ``A = [[0, 1], [1, -1]]`` has the
  pole ``(-1 + sqrt 5) / 2 = 0.618``; at down ``u = 5 x`` gives ``x'' + x' - 4 x = 0``, the pole
  ``(-1 + sqrt 17) / 2 = 1.562`` (positive feedback on the angle), while ``u = -5 x`` gives
  ``x'' + x' + 6 x = 0``, stable.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from dmdl.checker import check_source
from dmdl.control import library
from dmdl.control.lqr import lqr
from dmdl.control.sampled import (
    MAX_RATE_HZ,
    SIGMA_MIN,
    dlqr,
    min_rate,
    rho_max,
    sampled_loop,
    zoh,
)
from dmdl.errors import ControlDesignError, ParameterError, ShapeError
from dmdl.plants import load

ROOT = Path(__file__).resolve().parent.parent

ROTARY = load("rotary_pendulum", u_max=20.0)
A_UP, B_UP = ROTARY.linearize(ROTARY.equilibria["up"], np.zeros(1))
Q_UP = np.diag([1.0, 1.0, 100.0, 1.0])
K_UP = lqr(A_UP, B_UP, Q_UP, 1.0)[0]

SCRIPT = """\
plant rotary_pendulum
  input |u| <= 20 rad/s^2
  rate {rate} Hz
  start at {{theta2: 0.02}}

point up = {{theta2: 0}}

atom balance = hold up with {controller}(Q = diag(1, 1, 100, 1), R = 1)
run balance for 5 s
"""


def rk4_zoh(A: np.ndarray, B: np.ndarray, dt: float, steps: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """``Ad`` and ``Bd`` column by column: RK4 on ``x' = A x + B u``, ``u`` held over ``dt``.

    The local error of RK4 is about ``(|A| h)^5 / 120``; with ``|A| <= 70`` here and
    ``h = dt / 2000 <= 1e-4`` that is below 1e-16 a step, so what remains is rounding, a few
    1e-16 a step over 2000 steps: 1e-12 is a safe bound on the difference from the exact hold.
    """
    n, m = B.shape
    h = dt / steps

    def run(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        def f(z: np.ndarray) -> np.ndarray:
            return A @ z + B @ u

        for _ in range(steps):
            k1 = f(x)
            k2 = f(x + 0.5 * h * k1)
            k3 = f(x + 0.5 * h * k2)
            k4 = f(x + h * k3)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    Ad = np.column_stack([run(np.eye(n)[:, i], np.zeros(m)) for i in range(n)])
    Bd = np.column_stack([run(np.zeros(n), np.eye(m)[:, j]) for j in range(m)])
    return Ad, Bd


def request(plant, point: str, *, kind: str = "hold", rate: float = 60.0, delay: int = 0,
            **params) -> library.DesignRequest:
    x = np.asarray(plant.equilibria[point], dtype=float)
    return library.DesignRequest(plant=plant, kind=kind, source=x, target=x, u_max=plant.u_max,
                                 rate_hz=rate, params=params, delay_samples=delay)


# -- the zero-order hold -------------------------------------------------------------------------


@pytest.mark.parametrize("dt", [1e-3, 1 / 60, 0.2, 3.0])
def test_zoh_of_the_double_integrator_is_exact(dt: float) -> None:
    # entries of order dt^2 <= 9: expm is backward stable, so rounding is a few ulps of that
    Ad, Bd = zoh([[0.0, 1.0], [0.0, 0.0]], [0.0, 1.0], dt)
    np.testing.assert_allclose(Ad, [[1.0, dt], [0.0, 1.0]], rtol=0, atol=1e-14 * max(1.0, dt * dt))
    np.testing.assert_allclose(Bd, [[dt * dt / 2], [dt]], rtol=0, atol=1e-14 * max(1.0, dt * dt))


@pytest.mark.parametrize("rate", [5.0, 60.0])
def test_zoh_matches_a_fine_integration_of_the_rotary_pendulum(rate: float) -> None:
    Ad, Bd = zoh(A_UP, B_UP, 1 / rate)
    Ad_ref, Bd_ref = rk4_zoh(A_UP, B_UP, 1 / rate)
    np.testing.assert_allclose(Ad, Ad_ref, rtol=0, atol=1e-12)  # see rk4_zoh's bound
    np.testing.assert_allclose(Bd, Bd_ref, rtol=0, atol=1e-12)


def test_zoh_handles_the_singular_arm_mode() -> None:
    # A has the free arm's eigenvalue 0 (rank n - 1, Remark 4.1.2): no A^-1 is involved
    assert np.linalg.matrix_rank(A_UP) == 3
    Ad, Bd = zoh(A_UP, B_UP, 0.1)
    assert np.all(np.isfinite(Ad)) and np.all(np.isfinite(Bd))


def test_zoh_rejects_bad_input() -> None:
    with pytest.raises(ParameterError, match="dt"):
        zoh(A_UP, B_UP, 0.0)
    with pytest.raises(ParameterError, match="dt"):
        zoh(A_UP, B_UP, math.nan)
    with pytest.raises(ShapeError, match="B"):
        zoh(A_UP, np.ones(3), 0.1)


# -- the sampled loop ----------------------------------------------------------------------------


def test_balance_lqr_is_stable_at_60_hz_and_diverges_at_5_hz() -> None:
    for rate, stable in ((60.0, True), (5.0, False)):
        loop = sampled_loop(A_UP, B_UP, K_UP, 1 / rate)
        Ad, Bd = rk4_zoh(A_UP, B_UP, 1 / rate)
        rho_ref = float(np.max(np.abs(np.linalg.eigvals(Ad - Bd @ K_UP))))
        # eigenvalues move by about cond * |dPhi|: 1e-12 on Phi gives well below 1e-9 on rho
        assert loop.rho == pytest.approx(rho_ref, abs=1e-9)
        assert (loop.rho < 1.0) is stable and loop.passes is stable
    assert sampled_loop(A_UP, B_UP, K_UP, 1 / 60).rho == pytest.approx(0.98669, abs=1e-5)
    assert sampled_loop(A_UP, B_UP, K_UP, 1 / 5).rho == pytest.approx(1.7956, abs=1e-4)


def test_the_margin_is_a_decay_the_same_at_every_rate() -> None:
    # a fixed 1 - 1e-3 would refuse this LQR at 1 kHz (rho = 0.99919) and accept it at 60 Hz
    for rate in (60.0, 1000.0, MAX_RATE_HZ):
        loop = sampled_loop(A_UP, B_UP, K_UP, 1 / rate)
        assert loop.rho_max == pytest.approx(math.exp(-SIGMA_MIN / rate), rel=1e-15) == rho_max(1 / rate)
        assert loop.passes
        # rho^(1/dt) tends to e^{max Re eig(A - Bk)} = e^{-0.8118}
        assert loop.decay == pytest.approx(max(np.linalg.eigvals(A_UP - B_UP @ K_UP).real), abs=0.02)


def test_the_margin_accepts_the_slow_down_up_hold() -> None:
    # scripts/double_du.chor weights the arm by 0.01: its slowest pole is -0.0495/s, five times
    # the margin; at the resolvers' 50 Hz (Section 3.2) the sampled loop decays a little faster
    plant = load("rotary_double_pendulum", u_max=50.0)
    A, B = plant.linearize(plant.equilibria["down_up"], np.zeros(1))
    k = lqr(A, B, np.diag([0.01, 0.02, 1, 0.1, 10, 0.1]), 1.0)[0]
    assert max(np.linalg.eigvals(A - B @ k).real) == pytest.approx(-0.0495, abs=1e-4)
    loop = sampled_loop(A, B, k, 1 / 50)
    assert loop.passes and loop.decay < -5 * SIGMA_MIN


def test_a_delay_of_one_sample_is_the_augmented_loop_and_is_worse() -> None:
    dt = 1 / 60
    Ad, Bd = zoh(A_UP, B_UP, dt)
    loop = sampled_loop(A_UP, B_UP, K_UP, dt, delay=1)
    np.testing.assert_array_equal(loop.Phi, np.block([[Ad, Bd], [-K_UP, np.zeros((1, 1))]]))
    for rate in (20.0, 60.0, 200.0):
        assert sampled_loop(A_UP, B_UP, K_UP, 1 / rate, 1).rho > sampled_loop(A_UP, B_UP, K_UP, 1 / rate).rho
    # at 15 Hz the prompt law holds, the late one does not
    assert sampled_loop(A_UP, B_UP, K_UP, 1 / 15).passes
    assert not sampled_loop(A_UP, B_UP, K_UP, 1 / 15, 1).passes
    assert sampled_loop(A_UP, B_UP, K_UP, dt, 2).Phi.shape == (6, 6)
    with pytest.raises(ParameterError, match="delay"):
        sampled_loop(A_UP, B_UP, K_UP, dt, -1)


def test_min_rate_is_where_the_loop_starts_to_pass() -> None:
    r0 = min_rate(A_UP, B_UP, K_UP, 0, lo=5.0)
    r1 = min_rate(A_UP, B_UP, K_UP, 1, lo=5.0)
    assert r0 is not None and r1 is not None
    assert r0 == pytest.approx(6.05, abs=0.01) and r1 == pytest.approx(16.7, abs=0.1)
    assert r1 > r0  # the delay costs rate
    for r, d in ((r0, 0), (r1, 1)):
        assert sampled_loop(A_UP, B_UP, K_UP, 1 / r, d).passes
        assert not sampled_loop(A_UP, B_UP, K_UP, 1 / (r * 0.99), d).passes  # bisection to 0.1 %, rounded up
    assert min_rate(A_UP, B_UP, K_UP, 0, lo=60.0) == 60.0
    # an integrator under a tiny gain decays at 1e-3/s: slower than the margin at any rate
    assert min_rate([[0.0]], [[1.0]], [[1e-3]], 0, lo=1.0) is None


# -- discrete LQR --------------------------------------------------------------------------------


@pytest.mark.parametrize("rate", [5.0, 60.0])
def test_dlqr_gain_is_the_dare_gain(rate: float) -> None:
    dt = 1 / rate
    Ad, Bd = rk4_zoh(A_UP, B_UP, dt)
    R = np.eye(1)
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q_UP, R)
    k_ref = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
    d = dlqr(A_UP, B_UP, Q_UP, 1.0, dt)
    # the models agree to 1e-12 and the DARE is well conditioned here (the gain is O(60)):
    # 1e-8 relative leaves four orders for its condition number
    np.testing.assert_allclose(d.k, k_ref, rtol=1e-8, atol=1e-8)
    assert d.k_prev.shape == (1, 0)
    assert np.max(np.abs(d.E)) < 1.0
    assert sampled_loop(A_UP, B_UP, d.k, dt).passes


def test_dlqr_tends_to_the_continuous_lqr() -> None:
    d = dlqr(A_UP, B_UP, Q_UP, 1.0, 1e-4)
    # O(dt) from the continuous optimum: at 10 kHz a few 1e-4 of the gain
    np.testing.assert_allclose(d.k, K_UP, rtol=2e-3)
    S = lqr(A_UP, B_UP, Q_UP, 1.0)[1]
    np.testing.assert_allclose(d.S, S, rtol=1e-3, atol=1e-3 * np.max(np.abs(S)))


def test_dlqr_with_delay_feeds_back_the_command_in_flight() -> None:
    dt = 1 / 5
    d = dlqr(A_UP, B_UP, Q_UP, 1.0, dt, delay=1)
    assert d.k.shape == (1, 4) and d.k_prev.shape == (1, 1)
    Ad, Bd = zoh(A_UP, B_UP, dt)
    Phi = np.block([[Ad, Bd], [-d.k, -d.k_prev]])
    assert np.max(np.abs(np.linalg.eigvals(Phi))) < 1.0
    # the hold's law has no term in past inputs: without k_prev the x-only part diverges here
    assert not sampled_loop(A_UP, B_UP, d.k, dt, 1).passes


def test_dlqr_refuses_what_lqr_refuses() -> None:
    with pytest.raises(ControlDesignError) as exc:
        dlqr([[1.0, 0.0], [0.0, 2.0]], [1.0, 0.0], np.eye(2), 1.0, 0.1)
    assert exc.value.code == "not-stabilisable"
    with pytest.raises(ParameterError) as pexc:
        dlqr(A_UP, B_UP, Q_UP, 0.0, 0.1)
    assert pexc.value.param == "R"


# -- the library: every hold verified sampled ----------------------------------------------------


def test_library_holds_carry_their_sampled_loop() -> None:
    d = library.design("lqr", request(ROTARY, "up", rate=60.0, Q=Q_UP, R=1.0))
    s = d.info["sampled"]
    assert s["rate_hz"] == 60.0 and s["delay"] == 0
    assert s["rho"] == pytest.approx(sampled_loop(A_UP, B_UP, K_UP, 1 / 60).rho, rel=1e-12)


@pytest.mark.parametrize("controller, params", [
    ("lqr", {"Q": Q_UP, "R": 1.0}),
    ("thesis_riccati", {"Q": Q_UP}),
    ("fla", {"eps": 1.0, "Q": Q_UP, "R": 1.0}),
    ("min_gain", {"sigma": -1.0}),
])
def test_every_hold_is_refused_when_its_sampled_loop_diverges(controller: str, params: dict) -> None:
    with pytest.raises(ControlDesignError) as exc:
        library.design(controller, request(ROTARY, "up", rate=2.0, **params))
    assert exc.value.code == "unstable-sampled"
    msg = str(exc.value)
    assert "2 Hz" in msg and "spectral radius" in msg and "dlqr" in msg
    fix = float(msg.split("it works from ")[1].split(" Hz")[0])
    gain = library.design(controller, request(ROTARY, "up", rate=fix, **params)).info["gain"]
    assert sampled_loop(A_UP, B_UP, gain, 1 / fix).passes


def test_a_late_command_is_checked_too() -> None:
    req = request(ROTARY, "up", rate=15.0, delay=1, Q=Q_UP, R=1.0)
    with pytest.raises(ControlDesignError) as exc:
        library.design("lqr", req)
    assert exc.value.code == "unstable-sampled"
    assert "1 sample late" in str(exc.value) and "16.7 Hz" in str(exc.value)
    assert library.design("lqr", request(ROTARY, "up", rate=15.0, Q=Q_UP, R=1.0)).info["sampled"]["delay"] == 0


def test_dlqr_hold_at_5_hz() -> None:
    d = library.design("dlqr", request(ROTARY, "up", rate=5.0, Q=Q_UP, R=1.0))
    assert d.region is not None and not d.region.empty
    assert d.info["sampled"]["rho"] <= rho_max(0.2)
    np.testing.assert_allclose(d.info["gain"], dlqr(A_UP, B_UP, Q_UP, 1.0, 0.2).k)


def test_coded_parameter_errors() -> None:
    cases = [
        ("lqr", {"Q": np.eye(3)}, "wrong-shape", "Q"),
        ("lqr", {"Q": np.diag([1.0, -1.0, 1.0, 1.0])}, "bad-parameter", "Q"),
        ("lqr", {"R": 0.0}, "bad-parameter", "R"),
        ("min_gain", {"sigma": 1.0}, "bad-parameter", "sigma"),
        ("fla", {"k": [1.0, 2.0]}, "wrong-shape", "k"),
    ]
    for name, params, code, param in cases:
        with pytest.raises(ParameterError) as exc:
            library.design(name, request(ROTARY, "up", **params))
        assert (exc.value.code, exc.value.param) == (code, param), (name, params, str(exc.value))


# -- affine holds --------------------------------------------------------------------------------

PENDULUM = load("pendulum")


def test_affine_open_loop_cannot_hold_the_upright() -> None:
    with pytest.raises(ControlDesignError) as exc:
        library.design("affine", request(PENDULUM, "up", u=0.0))
    assert exc.value.code == "not-stabilising"
    assert "0.618" in str(exc.value)  # (-1 + sqrt 5) / 2


def test_affine_positive_feedback_at_down_is_refused_negative_is_a_hold() -> None:
    with pytest.raises(ControlDesignError) as exc:
        library.design("affine", request(PENDULUM, "down", K=[[5.0, 0.0]]))
    assert exc.value.code == "not-stabilising" and "1.562" in str(exc.value)  # (-1 + sqrt 17) / 2
    d = library.design("affine", request(PENDULUM, "down", K=[[-5.0, 0.0]]))
    assert d.region is not None and not d.region.empty and bool(d.region.contains(np.array([0.1, 0.0])))
    np.testing.assert_array_equal(d.info["gain"], [[5.0, 0.0]])
    c = d.make()
    c.reset(0.0, np.array([0.1, 0.0]))
    assert c(0.0, np.array([0.1, 0.0]))[0] == pytest.approx(-0.5)  # u + K (x - d) = -5 * 0.1


def test_affine_hold_must_keep_the_point() -> None:
    with pytest.raises(ParameterError) as exc:
        library.design("affine", request(PENDULUM, "down", u=1.0, K=[[-5.0, 0.0]]))
    assert (exc.value.code, exc.value.param) == ("bad-parameter", "u")
    with pytest.raises(ParameterError) as exc:
        library.design("affine", request(PENDULUM, "down", d=[0.1, 0.0], K=[[-5.0, 0.0]]))
    assert exc.value.param == "d"
    # the point's own feed-forward, written out, is fine; d one turn away is the same point
    library.design("affine", request(PENDULUM, "down", u=0.0, d=[2 * math.pi, 0.0], K=[[-5.0, 0.0]]))


def test_affine_atom_keeps_its_open_law() -> None:
    d = library.design("affine", request(PENDULUM, "down", kind="affine", u=1.0))
    assert d.region is None and "sampled" not in d.info
    assert d.make()(0.0, np.array([0.3, 0.0]))[0] == 1.0


# -- through the checker and the executor --------------------------------------------------------


def test_checker_refuses_the_5_hz_lqr_and_runs_the_5_hz_dlqr(tmp_path: Path) -> None:
    bad = check_source(SCRIPT.format(rate=5, controller="lqr"))
    errors = [d for d in bad.diagnostics if d.severity == "error"]
    assert [d.code for d in errors] == ["unstable-sampled"], errors
    assert "6.05 Hz" in errors[0].message and "dlqr" in errors[0].message
    good = SCRIPT.format(rate=5, controller="dlqr")
    assert check_source(good).ok
    f = tmp_path / "dlqr5.chor"
    f.write_text(good)
    proc = subprocess.run([sys.executable, "-m", "dmdl", "run", str(f)], check=False, cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.startswith("completed:"), proc.stdout


def test_the_invalid_script_names_the_sampled_failure() -> None:
    text = (ROOT / "scripts" / "invalid" / "sampled_unstable.chor").read_text()
    assert text.startswith("# expect: unstable-sampled at ")
    res = check_source(text)
    assert [d.code for d in res.diagnostics if d.severity == "error"] == ["unstable-sampled"]
