"""``dmdl identify LOG`` (issue 13, item 5): the link's natural frequency and damping fitted to a
free swing, on logs of the real ``dmdl run`` (simulated plant, emulated rig) and, for the
damping, on swings integrated here by an independent method.

References and tolerances:

* A log of the simulated plant with known parameters: the truth is the script's plant line,
  ``w0 = sqrt(m2l2 g / I2)``.  Without noise the fit is limited by the simulator's integration
  error and the log's digits (measured: 1e-12 relative), so 1e-6 is asked; with noise the truth
  must lie within 4 of the reported 1-sigma uncertainties (a 1-in-16000 event for a Gaussian
  estimate), and within 1 % (the issue's bar) in every case.
* The emulated rig's 12-bit counts (1.5 mrad): within 1 % and within 4 sigma.
* The damping: the catalogue's model has none, so logs of dmdl give c = 0 within 4 sigma; a
  nonzero damping is checked on swings integrated here with scipy's odeint (LSODA, not the
  fit's DOP853), with noise and quantisation, within 1 % and 4 sigma.
* The uncertainties themselves: over 12 noise seeds the standardised errors must have a mean
  within 3 standard errors of 0 and a spread in (0.5, 1.6) (where 12 normal draws' spread lies
  with probability 0.99); the seeds are fixed, so the test is repeatable.
"""

from __future__ import annotations

import json
import math
import subprocess

import numpy as np
import pytest

from conftest import SCRIPTS, dmdl
from dmdl.control.identify import (IdentifyError, fit_free_swing, format_uncertain, free_swing,
                                   significant_decimals)

G = 9.81
DEFAULT_LINE = "plant rotary_pendulum(L1 = 0.452, m2l2 = 0.109, I2 = 0.035)"
#: a link unlike the catalogue's: w0 = 4.90 rad/s (0.78 Hz), 14 s = 11 periods
KNOWN = {"L1": 0.4, "m2l2": 0.095, "I2": 0.0388}


def w0_of(p: dict) -> float:
    return math.sqrt(p["m2l2"] * G / p["I2"])


def script(tmp_path, params: dict | None = None, *, seconds: float = 14.0, start: str = "pi - 0.5") -> str:
    """scripts/identify.chor with another plant line, length or start, in tmp_path."""
    text = (SCRIPTS / "identify.chor").read_text()
    assert DEFAULT_LINE in text and "for 20 s" in text and "start at {theta2: pi - 0.5}" in text
    if params is not None:
        text = text.replace(DEFAULT_LINE, "plant rotary_pendulum(" + ", ".join(f"{k} = {v}" for k, v in params.items())
                            + ")")
    text = text.replace("for 20 s", f"for {seconds:g} s").replace("start at {theta2: pi - 0.5}",
                                                                 f"start at {{{start}}}" if ":" in start else
                                                                 f"start at {{theta2: {start}}}")
    path = tmp_path / "swing.chor"
    path.write_text(text)
    return str(path)


def record(tmp_path, chor: str, log: str, *extra: str) -> str:
    out = str(tmp_path / log)
    proc = dmdl("run", chor, "--log", out, *extra)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out


def identify(log: str, *extra: str) -> dict:
    proc = dmdl("identify", log, "--json", *extra)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return json.loads(proc.stdout)


def assert_recovered(rep: dict, truth: dict, *, sigmas: float = 4.0, exact: float | None = None) -> None:
    w0 = w0_of(truth)
    got, sig = rep["w0"]["value"], rep["w0"]["sigma"]
    i2, i2_sig = rep["params"]["I2"], rep["params_sigma"]["I2"]
    assert abs(got / w0 - 1) < 0.01 and abs(i2 / truth["I2"] - 1) < 0.01, rep
    if exact is not None:
        assert abs(got / w0 - 1) < exact and abs(i2 / truth["I2"] - 1) < exact, rep
    else:
        assert abs(got - w0) <= sigmas * sig, (got, w0, sig)
        assert abs(i2 - truth["I2"]) <= sigmas * i2_sig, (i2, truth["I2"], i2_sig)
    # the catalogue's link has no damping
    c, c_sig = rep["damping"]["value"], rep["damping"]["sigma"]
    assert abs(c) <= sigmas * c_sig or abs(c) < 1e-9, (c, c_sig)
    assert rep["params"]["m2l2"] == truth["m2l2"] and rep["params"]["L1"] == truth["L1"]


# -- logs of the simulated plant ---------------------------------------------------------------------


def test_the_script_is_a_free_swing_of_ten_periods_and_more():
    proc = dmdl("check", str(SCRIPTS / "identify.chor"), "--json")
    assert proc.returncode == 0 and json.loads(proc.stdout)["ok"], proc.stdout + proc.stderr


def test_a_simulated_swing_recovers_known_parameters(tmp_path):
    log = record(tmp_path, script(tmp_path, KNOWN), "swing.jsonl")
    rep = identify(log)
    assert_recovered(rep, KNOWN, exact=1e-6)
    assert rep["periods"] > 10 and rep["params_source"]["m2l2"] == "log" and rep["logged_I2"] == KNOWN["I2"]
    assert rep["logged_w0"] == pytest.approx(w0_of(KNOWN), rel=1e-12)
    assert rep["skipped"]["after"] == 0 and rep["skipped"]["before"] <= 1
    # the amplitude matters: the swing's period is the exact pendulum's, 1.6 % above 2 pi / w0
    from scipy.special import ellipk

    period = 2 * math.pi / w0_of(KNOWN) * 2 / math.pi * ellipk(math.sin(0.25) ** 2)
    assert abs(rep["linear_estimate"]["period_s"] / period - 1) < 2e-3
    assert abs(rep["amplitude_rad"] - 0.5) < 1e-6


@pytest.mark.parametrize("noise,seed", [(0.01, 1), (0.003, 7)])
def test_a_noisy_simulated_swing_recovers_them_within_its_uncertainty(tmp_path, noise, seed):
    log = record(tmp_path, script(tmp_path, KNOWN), "noisy.csv", "--noise", str(noise), "--seed", str(seed))
    # a CSV log records no run: the static moment and the arm come from the options
    rep = identify(log, "--m2l2", str(KNOWN["m2l2"]), "--l1", str(KNOWN["L1"]))
    assert rep["params_source"] == {"g": "catalogue", "L1": "option", "m2l2": "option", "I2": "fit"}
    assert_recovered(rep, KNOWN)
    # the residual is the noise (the model explains the rest), and white
    assert abs(rep["residual_rms_rad"] / noise - 1) < 0.1 and abs(rep["residual_lag1_autocorrelation"]) < 0.2
    assert rep["w0"]["sigma"] > 0 and rep["warnings"] == []


def test_quantised_and_noisy_angles(tmp_path):
    log = record(tmp_path, script(tmp_path, KNOWN), "q.jsonl", "--noise", "0.002", "--quantize", "12", "--seed", "3")
    rep = identify(log)
    assert_recovered(rep, KNOWN)
    q = 2 * math.pi / 4096  # white noise and a uniform quantisation error add in variance
    assert abs(rep["residual_rms_rad"] / math.hypot(0.002, q / math.sqrt(12)) - 1) < 0.15


# -- the emulated rig ---------------------------------------------------------------------------


def _rig_run(argv: list[str], attempts: int = 3) -> subprocess.CompletedProcess:
    """A rig run is real time: a loaded machine can trip its watchdog (exit 3, stopped safely),
    as tests/test_examples.py allows for; such a run is tried again."""
    for _ in range(attempts):
        proc = dmdl(*argv)
        if proc.returncode != 3:
            break
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def test_the_emulated_rig_through_its_url(tmp_path):
    # the emulator simulates the catalogue's parameters, the script's defaults; 12-bit counts
    log = str(tmp_path / "rig.jsonl")
    chor = script(tmp_path, seconds=12)
    _rig_run(["run", chor, "--device", "emu://rotary_pendulum?link=thesis&rate=60&start=0,0,2.64,0", "--log", log])
    rep = identify(log)
    assert_recovered(rep, {"L1": 0.452, "m2l2": 0.109, "I2": 0.035})
    q = 2 * math.pi / 4096
    assert 0.8 < rep["residual_rms_rad"] / (q / math.sqrt(12)) < 1.2  # the quantisation, nothing else


def test_the_emulated_rig_with_a_link_of_its_own(tmp_path):
    # an emulator of a link with known, non-default parameters, over TCP, driven by the real CLI
    from dmdl.io.emulator import RigEmulator
    from dmdl.plants import load

    log = str(tmp_path / "rig.csv")
    chor = script(tmp_path, KNOWN, seconds=12)
    plant = load("rotary_pendulum", **KNOWN)
    for _ in range(3):
        with RigEmulator(plant, transport="tcp", link="thesis", rate_hz=60,
                         initial_state=[0.0, 0.0, math.pi + 0.6, 0.0]) as emu:
            proc = dmdl("run", chor, "--device", emu.address, "--log", log)
        if proc.returncode != 3:
            break
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rep = identify(log, "--m2l2", str(KNOWN["m2l2"]), "--l1", str(KNOWN["L1"]))
    assert_recovered(rep, KNOWN)


# -- the printed plant line -----------------------------------------------------------------------


def test_the_plant_line_pastes_into_a_script(tmp_path):
    log = record(tmp_path, script(tmp_path, KNOWN), "swing.jsonl", "--noise", "0.005")
    proc = dmdl("identify", log, "--plant-line-only")
    assert proc.returncode == 0, proc.stderr
    line = proc.stdout.strip()
    assert line.startswith("plant rotary_pendulum(") and "\n" not in line
    text = dmdl("identify", log).stdout
    assert line in text.splitlines()
    rep = identify(log)
    assert line == rep["plant_line"]
    # I2 to the second significant digit of its uncertainty: rounding moves it by < sigma / 10
    i2_text = line.split("I2 = ")[1].rstrip(")")
    decimals = len(i2_text.split(".")[1])
    assert decimals == significant_decimals(rep["params"]["I2"], rep["params_sigma"]["I2"])
    assert abs(float(i2_text) - rep["params"]["I2"]) <= rep["params_sigma"]["I2"] / 10
    for name in ("rig_swingup.chor", "identify.chor"):
        src = (SCRIPTS / name).read_text()
        assert DEFAULT_LINE in src
        pasted = tmp_path / f"pasted_{name}"
        pasted.write_text(src.replace(DEFAULT_LINE, line))
        check = dmdl("check", str(pasted))
        assert check.returncode == 0 and "ok:" in check.stdout, check.stdout + check.stderr


# -- what is not a free swing ----------------------------------------------------------------------


def test_bad_logs_exit_2_with_the_reason(tmp_path):
    cases: list[tuple[str, str]] = []
    cases.append((str(tmp_path / "missing.csv"), "cannot read the log"))
    foreign = tmp_path / "notes.csv"
    foreign.write_text("a,b,c\n1,2,3\n")
    cases.append((str(foreign), "not a dmdl log"))
    cases.append((str(SCRIPTS / "identify.chor"), "not a dmdl log"))
    # another plant's log (it records its plant)
    turns = record(tmp_path, str(SCRIPTS / "turns.chor"), "turns.jsonl")
    cases.append((turns, "is a log of pendulum, not of rotary_pendulum"))
    # the arm driven: the swing-up
    swingup = record(tmp_path, str(SCRIPTS / "swingup.chor"), "swingup.csv")
    cases.append((swingup, "the arm was driven"))
    # the arm moving with u = 0: it starts turning
    moving = record(tmp_path, script(tmp_path, start="theta1_dot: 0.2, theta2: pi - 0.5"), "moving.jsonl")
    cases.append((moving, "the arm moved"))
    # over the top: released with a push
    (tmp_path / "over").mkdir()
    over = record(tmp_path, script(tmp_path / "over", start="theta2: pi - 0.5, theta2_dot: 12"), "over.jsonl")
    cases.append((over, "went over the top"))
    # too short
    (tmp_path / "short").mkdir()
    short = record(tmp_path, script(tmp_path / "short", seconds=2), "short.jsonl")
    cases.append((short, "too few periods"))
    # at rest
    (tmp_path / "rest").mkdir()
    rest = record(tmp_path, script(tmp_path / "rest", start="theta2: pi"), "rest.jsonl")
    cases.append((rest, "barely moves"))
    for log, reason in cases:
        proc = dmdl("identify", log)
        assert proc.returncode == 2, (log, proc.stdout, proc.stderr)
        assert reason in proc.stderr and proc.stderr.startswith("dmdl identify: error: "), (log, proc.stderr)
        assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_help_and_usage():
    proc = dmdl("identify", "--help")
    assert proc.returncode == 0 and "examples:" in proc.stdout
    assert dmdl("identify").returncode == 2
    assert dmdl("identify", "x.csv", "--m2l2", "-1").returncode == 2


# -- the math, on swings integrated here -------------------------------------------------------------


def damped_swing(w0: float, c: float, amplitude: float, *, seconds: float = 15.0, rate: float = 60.0,
                 noise: float = 0.0, bits: int | None = None, offset: float = 0.0, hold: float = 0.0,
                 seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t, theta2, theta1)`` of a damped link released at rest ``amplitude`` from hanging,
    integrated by scipy's odeint (LSODA's Adams and BDF methods: independent of the fit's
    DOP853); with ``hold``, first lifted by hand over ``hold / 2`` s and held until ``hold``."""
    from scipy.integrate import odeint

    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 1.0 / rate)
    free = t >= hold
    y = odeint(lambda y, _t: [y[1], -w0 * w0 * math.sin(y[0]) - c * y[1]], [amplitude, 0.0], t[free] - hold,
               rtol=1e-12, atol=1e-13, mxstep=100000)
    phi = np.empty_like(t)
    phi[free] = y[:, 0]
    lift = t < hold / 2
    phi[lift] = amplitude * t[lift] / (hold / 2)
    phi[~free & ~lift] = amplitude + 0.002 * rng.standard_normal(int(np.sum(~free & ~lift)))  # a hand
    theta2 = math.pi + offset + phi + noise * rng.standard_normal(t.size)
    if bits:
        q = 2 * math.pi / 2**bits
        theta2 = np.round(theta2 / q) * q
    return t, theta2, np.zeros_like(t)


@pytest.mark.parametrize("w0,c,amplitude,noise,bits,offset", [
    (4.0, 0.10, 0.5, 0.01, None, 0.0),
    (6.3, 0.05, 1.2, 0.0, 12, 0.01),       # a large swing: the period is 9.9 % above 2 pi / w0
    (5.5, 0.30, 0.8, 0.003, 12, -0.02),
])
def test_damping_frequency_and_offset_are_recovered(w0, c, amplitude, noise, bits, offset):
    t, th2, th1 = damped_swing(w0, c, amplitude, noise=noise, bits=bits, offset=offset, seed=11)
    fit = fit_free_swing(free_swing(t, th2, theta1=th1, u=np.zeros(t.size)))
    for got, sig, truth in ((fit.w0, fit.w0_sigma, w0), (fit.c, fit.c_sigma, c), (fit.offset, fit.offset_sigma, offset)):
        assert abs(got - truth) <= 4 * sig, (got, truth, sig)
    assert abs(fit.w0 / w0 - 1) < 0.01
    # the linear estimate, the fit's start, is close but biased at a large swing
    assert abs(fit.start.w0 / w0 - 1) < 0.02


def test_an_exact_swing_is_fitted_exactly():
    # two independent integrators (the reference's LSODA, the fit's DOP853) at 1e-12 agree to
    # about 1e-11; the fit must find the parameters to that accuracy, not to a linear model's
    t, th2, _ = damped_swing(5.0, 0.08, 0.9, seconds=10)
    fit = fit_free_swing(free_swing(t, th2))
    assert abs(fit.w0 / 5.0 - 1) < 1e-8 and abs(fit.c / 0.08 - 1) < 1e-6 and abs(fit.offset) < 1e-8
    assert fit.rms < 1e-8


def test_a_link_lifted_and_held_by_hand_is_fitted_from_its_release():
    t, th2, th1 = damped_swing(5.5, 0.02, 0.5, bits=12, hold=2.0)
    swing = free_swing(t, th2, theta1=th1)
    released = int(np.searchsorted(t, 2.0))
    assert released - 2 <= swing.skipped_before <= released + 1  # at most a sample of the hand in
    fit = fit_free_swing(swing)
    assert abs(fit.w0 - 5.5) <= 4 * fit.w0_sigma and abs(fit.c - 0.02) <= 4 * fit.c_sigma
    assert abs(fit.rho1) < 0.2


def test_the_uncertainty_is_calibrated():
    # the standardised errors of 12 independent fits: mean 0 +- 3/sqrt(12), spread 1 within
    # (0.5, 1.6) (the sample spread of 12 normal draws lies there with probability 0.99)
    z_w, z_c = [], []
    for seed in range(12):
        t, th2, _ = damped_swing(5.5, 0.05, 0.5, seconds=12, noise=0.01, seed=100 + seed)
        fit = fit_free_swing(free_swing(t, th2))
        z_w.append((fit.w0 - 5.5) / fit.w0_sigma)
        z_c.append((fit.c - 0.05) / fit.c_sigma)
    for z in (np.array(z_w), np.array(z_c)):
        assert abs(z.mean()) < 3 / math.sqrt(12) and 0.5 < z.std(ddof=1) < 1.6, z


def test_what_free_swing_refuses():
    t, th2, th1 = damped_swing(5.5, 0.0, 0.5)
    with pytest.raises(IdentifyError, match="the arm was driven"):
        free_swing(t, th2, u=np.where(t > 3, 0.5, 0.0))
    with pytest.raises(IdentifyError, match="the arm moved"):
        free_swing(t, th2, theta1=0.05 * np.sin(t))
    # a trembling arm within its sensor's noise is still
    free_swing(t, th2, theta1=0.01 * np.random.default_rng(0).standard_normal(t.size))
    with pytest.raises(IdentifyError, match="over the top"):
        free_swing(t, np.pi + 1.2 * t)
    with pytest.raises(IdentifyError, match="too few periods"):
        free_swing(t[:120], th2[:120])
    with pytest.raises(IdentifyError, match="barely moves"):
        free_swing(t, np.full(t.size, np.pi))
    with pytest.raises(IdentifyError, match="times do not increase"):
        free_swing(t[::-1], th2)
    with pytest.raises(IdentifyError, match="too few samples"):
        free_swing(t[:5], th2[:5])
    assert issubclass(IdentifyError, ValueError)


def test_values_are_printed_to_their_uncertainty():
    assert format_uncertain(0.0350091, 3.5e-6) == "0.0350091 +/- 0.0000035"
    assert format_uncertain(5.52659, 0.00028) == "5.52659 +/- 0.00028"
    assert format_uncertain(5.527308825924498, 1.1e-11) == "5.52731 +/- 1.1e-11"  # at most 6 digits
    assert significant_decimals(0.035, 0.0004) == 5  # 0.03500 +/- 0.00040
