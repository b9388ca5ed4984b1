"""The host side of the rig protocol v1: transport, velocity tracker and RigBackend.

Runs on ``loop://`` and on a pseudo-terminal (os.openpty) with a minimal fake device written
here from docs/protocol.md: a thread that answers HELLO with INFO (optionally only
after a few HELLOs, as a board that resets when the port opens), ACKs ARM and DISARM, and
streams SAMPLEs at its rate.  No hardware.
"""

from __future__ import annotations

import math
import os
import select
import threading
import time

import numpy as np
import pytest

from dmdl.errors import LinkError, ParameterError, PlantFault, ShapeError, UnknownNameError
from dmdl.io.framing import FrameDecoder, cobs_encode, encode_frame
from dmdl.io.protocol import (
    Ack,
    Arm,
    Command,
    Disarm,
    Fault,
    Hello,
    Info,
    Sample,
    decode,
    encode,
)
from dmdl.io.rig import RigBackend, parse_offsets, plant_links
from dmdl.io.transport import open_transport
from dmdl.io.velocity import AlphaBetaVelocity, alpha_beta_gains
from dmdl.plants import load
from dmdl.plants.base import Plant

pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs a POSIX pseudo-terminal")


# -- a fake device ------------------------------------------------------------------------


class FakeDevice(threading.Thread):
    """The device side of protocol v1 on the master end of a pty, from the document only.

    ``ignore_hellos``: HELLOs ignored before the first INFO (a board still booting);
    ``silent_after``: stop sending SAMPLEs after this many while armed (host watchdog);
    ``fault_after``: send FAULT(fault) after this many armed SAMPLEs; ``hangup_after``: close
    the pty after this many armed SAMPLEs; ``counts``: function of the sample index.
    """

    def __init__(self, *, channels=1, adc_bits=12, rate_hz=50, watchdog_ms=100, u_max=20.0, name="fake",
                 ignore_hellos=0, silent_after=None, fault_after=None, fault=(2, 0), hangup_after=None,
                 counts=None, clock=None, repeat_every=None, info_payload=None):
        super().__init__(daemon=True)
        self.master, self.slave = os.openpty()
        self.path = os.ttyname(self.slave)
        self.info = Info(1, channels, adc_bits, 0, rate_hz, watchdog_ms, u_max, name)
        self.period = 1.0 / rate_hz
        self.ignore_hellos = ignore_hellos
        self.silent_after = silent_after
        self.fault_after = fault_after
        self.fault = fault
        self.hangup_after = hangup_after
        self.counts = counts or (lambda k: (2048,) * channels)
        # clock(k, t_us) -> device_time_us of the k-th SAMPLE (a hostile clock); repeat_every:
        # every n-th frame is sent twice with the same seq; info_payload: raw INFO payload bytes
        self.clock = clock
        self.repeat_every = repeat_every
        self.info_payload = info_payload
        self.frames_out = 0
        self.received: list[tuple[float, object]] = []
        self.hellos = 0
        self.armed = False
        self.streaming = False
        self.armed_samples = 0
        self.samples_sent = 0
        self.last_sample_sent = math.nan
        self.seq = 0
        self.decoder = FrameDecoder()
        self._halt = threading.Event()
        self.closed = False

    def send(self, msg):
        frame = encode(msg, self.seq)
        if isinstance(msg, Info) and self.info_payload is not None:
            body = bytes([0x81]) + self.seq.to_bytes(2, "little") + self.info_payload
            frame = encode_frame(body)
        os.write(self.master, frame)
        self.frames_out += 1
        if self.repeat_every and self.frames_out % self.repeat_every == 0:
            os.write(self.master, frame)  # a duplicated frame: same seq, same content
        self.seq = (self.seq + 1) & 0xFFFF

    def hang_up(self):
        if not self.closed:
            self.closed = True
            os.close(self.master)

    def run(self):
        next_t = None
        try:
            while not self._halt.is_set() and not self.closed:
                now = time.monotonic()
                wait = 0.05 if next_t is None else max(0.0, next_t - now)
                r, _, _ = select.select([self.master], [], [], wait)
                if r:
                    try:
                        data = os.read(self.master, 4096)
                    except OSError:
                        data = b""
                    for body in self.decoder.feed(data):
                        self.handle(decode(body)[1])
                now = time.monotonic()
                if self.streaming and next_t is not None and now >= next_t:
                    next_t += self.period
                    self.tick()
                elif self.streaming and next_t is None:
                    next_t = now
        except OSError:
            pass

    def handle(self, msg):
        self.received.append((time.monotonic(), msg))
        if isinstance(msg, Hello):
            self.hellos += 1
            if self.hellos > self.ignore_hellos:
                self.send(self.info)
                self.streaming = True
        elif isinstance(msg, Arm):
            self.armed = True
            self.armed_samples = 0
            self.send(Ack(0x02))
        elif isinstance(msg, Disarm):
            self.armed = False
            self.send(Ack(0x03))

    def tick(self):
        if self.armed:
            self.armed_samples += 1
            k = self.armed_samples
            if self.hangup_after is not None and k > self.hangup_after:
                self.hang_up()
                return
            if self.fault_after is not None and k > self.fault_after:
                self.armed = False
                self.send(Fault(*self.fault))
                self.fault_after = None
            if self.silent_after is not None and k > self.silent_after:
                return
        u = self.commands[-1] if self.commands else 0.0
        status = (1 if self.armed else 0) | (2 if abs(u) > self.info.u_max else 0)
        t_us = int(self.samples_sent * self.period * 1e6) & 0xFFFFFFFF
        if self.clock is not None:
            t_us = self.clock(self.samples_sent, t_us) & 0xFFFFFFFF
        self.send(Sample(t_us, status, 0.01 * self.samples_sent, u, tuple(self.counts(self.samples_sent))))
        self.samples_sent += 1
        self.last_sample_sent = time.monotonic()

    @property
    def commands(self):
        return [m.u for _, m in self.received if isinstance(m, Command)]

    def got(self, kind):
        return [t for t, m in self.received if isinstance(m, kind)]

    def close(self):
        self._halt.set()
        self.join(timeout=2)
        self.hang_up()
        try:
            os.close(self.slave)
        except OSError:
            pass


@pytest.fixture
def device_factory():
    made = []

    def make(**kw):
        d = FakeDevice(**kw)
        d.start()
        made.append(d)
        return d

    yield make
    for d in made:
        d.close()


class TwoLinkPlant(Plant):
    """A stand-in with the rotary double pendulum's state names (the test needs only names)."""

    name = "two_link_test"
    state_names = ("theta1", "theta1_dot", "theta2", "theta2_dot", "theta3", "theta3_dot")
    angles = ("theta1", "theta2", "theta3")

    def _f(self, x, u):
        return np.zeros_like(x)


ROTARY = load("rotary_pendulum")


# -- transport ---------------------------------------------------------------------------


def test_transport_loop_round_trip_with_garbage():
    with open_transport("loop://") as tr:
        msgs = [Hello(), Arm(), Command(3.5), Disarm()]
        for m in msgs:
            tr.send(m)
        tr.port.write(b"\x11\x22\x33\x00")  # garbage ending in a delimiter: one COBS error
        body = bytes([0x83, 0, 0, 2])
        tr.port.write(cobs_encode(body + b"\x00\x00") + b"\x00")  # CRC 0x0000 is wrong here
        got = []
        while (r := tr.recv(0.05)) is not None:
            got.append((r.seq, r.msg))
        assert got == list(enumerate(msgs))
        assert tr.decoder.cobs_errors == 1 and tr.decoder.crc_errors == 1
        assert tr.recv(0.0) is None


def test_transport_counts_seq_gaps():
    with open_transport("loop://") as tr:
        # 7 and 8 missing, then 10..65534 in three runs (each shorter than 32768: a longer
        # jump reads as a frame from behind, a duplicate or reordered one) and the wrap to 0
        for seq in (5, 6, 9, 20000, 40000, 65535, 0):
            tr.port.write(encode(Ack(2), seq))
        n = 0
        while tr.recv(0.05) is not None:
            n += 1
        assert n == 7
        assert tr.rx_dropped == 2 + (65535 - 10 - 2) and tr.rx_stale == 0


@pytest.mark.parametrize("url", ["nosuch://x", "http://localhost:1"])
def test_unknown_scheme_says_what_is_expected(url):
    with pytest.raises(LinkError, match=r"socket://host:port") as e:
        open_transport(url)
    assert isinstance(e.value, OSError)


def test_missing_device_path_is_a_link_error():
    with pytest.raises(LinkError, match="cannot open rig link"):
        open_transport("/dev/does-not-exist-dmdl")


def test_transport_parameters_checked():
    with pytest.raises(ParameterError, match="baud"):
        open_transport("loop://", baud=0)


# -- velocity tracker ----------------------------------------------------------------------


def test_alpha_beta_gains_place_a_double_pole():
    # Error dynamics z^2 - (2 - alpha - beta) z + (1 - alpha): both roots at exp(-2 pi f T).
    for f, T in [(5.0, 0.02), (2.0, 0.01), (20.0, 1 / 60)]:
        a, b = alpha_beta_gains(f, T)
        roots = np.roots([1.0, -(2 - a - b), 1 - a])
        assert np.allclose(roots, math.exp(-2 * math.pi * f * T), atol=1e-6)


def test_velocity_on_quantised_sinusoid():
    """The link swinging at the rig's 0.88 Hz (Section 3.1), amplitude 1 rad, sampled at 50 Hz by
    a 12-bit encoder.  Lag and gain against the tracker's transfer function computed here from
    its state-space form; noise against the steady-state formula; and far below a raw difference."""
    T, f0, bw, A = 0.02, 0.88, 5.0, 1.0
    w = 2 * math.pi * f0
    q = 2 * math.pi / 4096
    t = np.arange(0, 30, T)
    y = np.round(A * np.sin(w * t) / q) * q  # 12-bit quantisation
    est = AlphaBetaVelocity(1, bw)
    v = np.array([est.update([yk], tk)[0] for yk, tk in zip(y, t)])
    keep = t > 2.0  # after the start-up transient (time constant 1/(2 pi 5) = 32 ms)
    tk, vk = t[keep], v[keep]
    # Least-squares fit of v = a cos(wt) + b sin(wt) + c: gain and phase of the estimate.
    M = np.column_stack([np.cos(w * tk), np.sin(w * tk), np.ones_like(tk)])
    (a, b, c), *_ = np.linalg.lstsq(M, vk, rcond=None)
    gain = math.hypot(a, b) / (A * w)
    phase = math.atan2(-b, a)  # v_true = A w cos(wt); v = |.| cos(wt + phase)
    # Expected: H(z) from the measured angle to the velocity estimate, x+ = (I - K C) F x + K y.
    alpha, beta = alpha_beta_gains(bw, T)
    F = np.array([[1, T], [0, 1]])
    K = np.array([[alpha], [beta / T]])
    C = np.array([[1.0, 0.0]])
    Acl = (np.eye(2) - K @ C) @ F
    z = np.exp(1j * w * T)
    H = (np.array([[0.0, 1.0]]) @ np.linalg.solve(z * np.eye(2) - Acl, z * K))[0, 0]
    Hn = H / (1j * w)  # relative to the true velocity j w Y
    assert gain == pytest.approx(abs(Hn), rel=0.01)
    assert phase == pytest.approx(np.angle(Hn), abs=0.01)
    # The documented low-frequency lag T (alpha / beta - 1/2): 55 ms here; gain within 4 %.
    assert -phase / w == pytest.approx(T * (alpha / beta - 0.5), abs=0.003)
    assert abs(gain - 1) < 0.04
    # Noise: the residual of the fit against Kalata's steady-state variance for quantisation
    # noise q^2/12 (uniform), and against a raw difference of the same samples.
    resid = vk - M @ np.array([a, b, c])
    sigma_v = math.sqrt(2 * beta**2 / (alpha * (4 - 2 * alpha - beta))) * (q / math.sqrt(12)) / T
    assert np.std(resid) == pytest.approx(sigma_v, rel=0.35)
    raw = np.diff(y)[keep[1:]] / T
    raw_resid = raw - A * w * np.cos(w * (t[1:][keep[1:]] - T / 2))
    assert np.std(resid) < np.std(raw_resid) / 4


def test_velocity_with_model_acceleration_on_a_free_swing():
    """The rotary pendulum (3.16, corrected) swinging freely from 1 rad off the bottom, integrated
    by scipy, sampled at 50 Hz with 12-bit quantisation: fed the model's acceleration at its
    last estimate and the step's midpoint (as the rig backend does), the tracker follows theta2_dot without the lag
    T (alpha/beta - 1/2) of the constant-velocity tracker."""
    from scipy.integrate import solve_ivp

    plant = load("rotary_pendulum")
    T, q = 0.02, 2 * math.pi / 4096
    t = np.arange(0, 6, T)
    sol = solve_ivp(lambda _t, x: plant.f(x, [0.0]), (0, t[-1]), [0.0, 0.0, math.pi - 1.0, 0.0],
                    t_eval=t, rtol=1e-9, atol=1e-10)
    th2, th2d = sol.y[2], sol.y[3]
    y = np.round(th2 / q) * q
    plain, model = AlphaBetaVelocity(1, 5.0), AlphaBetaVelocity(1, 5.0)
    v_plain, v_model = [], []
    for k, tk in enumerate(t):
        v_plain.append(plain.update([y[k]], tk)[0])
        acc = None
        if k:  # the link acceleration at the midpoint of the step, from the last estimate
            x_est = np.array([0.0, 0.0, y[k - 1], v_model[-1]])
            acc = plant.f(x_est + 0.5 * T * plant.f(x_est, [0.0]), [0.0])[3:4]
        v_model.append(model.update([y[k]], tk, acc)[0])
    keep = t > 1.0
    err_plain = np.sqrt(np.mean((np.array(v_plain) - th2d)[keep] ** 2))
    err_model = np.sqrt(np.mean((np.array(v_model) - th2d)[keep] ** 2))
    amp = np.max(np.abs(th2d))  # about 5 rad/s
    assert err_plain > 0.1 * amp  # the lag: ~0.3 rad of phase at 0.88 Hz
    # With the model: close to the quantisation noise level (Kalata's formula: 0.0053 rad/s).
    assert err_model < 0.01
    assert err_model < err_plain / 30


def test_velocity_ramp_and_dropped_sample():
    est = AlphaBetaVelocity(2, 5.0)
    ts = [k * 0.02 for k in range(200) if k != 120]  # one sample lost
    for tk in ts:
        v = est.update([2.0 * tk, -1.0 * tk + 3.0], tk)
    assert v == pytest.approx([2.0, -1.0], abs=1e-9)  # a ramp is tracked exactly (type-2 loop)
    with pytest.raises(ShapeError, match=r"expected shape \(2,\)"):
        est.update([1.0], 5.0)
    with pytest.raises(ParameterError, match="finite"):
        est.update([1.0, math.nan], 5.0)
    with pytest.raises(ParameterError, match="> 0 Hz"):
        AlphaBetaVelocity(1, 0.0)


# -- the rig backend -------------------------------------------------------------------------


def rig_for(dev, plant=ROTARY, **kw):
    kw.setdefault("rate_hz", dev.info.sample_rate_hz)
    kw.setdefault("u_max", 10.0)
    kw.setdefault("hello_timeout", 2.0)
    return RigBackend(dev.path, plant, **kw)


def test_plant_links():
    assert plant_links(ROTARY) == 1
    assert plant_links(TwoLinkPlant()) == 2
    with pytest.raises(ParameterError, match="theta1, theta1_dot, theta2, theta2_dot"):
        plant_links(load("pendulum"))


def test_handshake_waits_out_a_reset(device_factory):
    dev = device_factory(ignore_hellos=2, name="booting")
    rig = rig_for(dev)
    t0 = time.monotonic()
    info = rig.open()
    elapsed = time.monotonic() - t0
    rig.stop()
    assert info == dev.info
    assert dev.hellos == 3
    # HELLO every 250 ms: the third goes out at 0.5 s.
    assert 0.45 <= elapsed < 1.2
    hellos = dev.got(Hello)
    # (as the device saw them: its thread may be scheduled late on a loaded machine)
    assert all(0.15 < b - a < 0.5 for a, b in zip(hellos, hellos[1:]))


def test_no_info_on_loopback_is_a_link_error():
    rig = RigBackend("loop://", ROTARY, rate_hz=50, u_max=10.0, hello_timeout=0.6)
    t0 = time.monotonic()
    with pytest.raises(LinkError, match=r"no INFO from loop:// within 0.6 s \(3 HELLOs"):
        rig.open()
    assert time.monotonic() - t0 < 1.0
    rig.stop()  # nothing left to stop: no error


@pytest.mark.parametrize(
    "dev_kw,rig_kw,match",
    [
        ({"channels": 2}, {}, r"it has 2 link channel\(s\), the plant 'rotary_pendulum' needs 1 \(theta2\)"),
        ({"channels": 1}, {"plant": TwoLinkPlant()}, r"it has 1 link channel\(s\).*needs 2 \(theta2, theta3\)"),
        ({"rate_hz": 60}, {"rate_hz": 50}, "it samples at 60 Hz, the script runs at 50 Hz"),
        ({"u_max": 5.0}, {"u_max": 10.0}, "the script's u_max 10 exceeds the rig's u_max 5"),
        ({"watchdog_ms": 15}, {}, r"its watchdog \(15 ms\) is not longer than the sample period \(20 ms\)"),
    ],
)
def test_mismatched_info_rejected_before_arm(device_factory, dev_kw, rig_kw, match):
    dev = device_factory(**dev_kw)
    with pytest.raises(ParameterError, match=match) as e:
        rig_for(dev, **rig_kw).open()
    assert "not armed" in str(e.value)
    time.sleep(0.05)
    assert dev.got(Arm) == [] and dev.commands == []


def test_u_max_equal_after_f32_rounding_is_accepted(device_factory):
    dev = device_factory(u_max=0.1)  # INFO carries f32(0.1) = 0.10000000149
    with rig_for(dev, u_max=0.1) as rig:
        rig.open()
        rig.start()
        rig.step(1.0)
    assert dev.commands[0] <= 0.1  # never more than u_max, even by f32 rounding


def test_run_one_command_per_sample(device_factory):
    counts = lambda k: (2048 + 8 * k,)  # noqa: E731 - the link turns at 8 counts per sample
    dev = device_factory(counts=counts)
    # use_model=False: the fake link turns at a constant rate, which no pendulum model predicts.
    with rig_for(dev, u_max=10.0, offsets=[0.0], use_model=False) as rig:
        rig.open()
        t, x = rig.start()
        assert x.shape == (4,)
        times = [t]
        inputs = [3.0, -50.0, 50.0] + [1.0] * 27
        for u in inputs:
            t, x = rig.step(u)
            times.append(t)
        stats = rig.link_stats()
    # The device's clock: one period per step, unless the host fell behind (a loaded machine
    # can stall this process for a few periods); it then skips to the newest SAMPLE and counts
    # each one it skipped, so the steps are whole periods and the skipped ones add up.
    periods = np.diff(times) / 0.02
    assert np.allclose(periods, np.round(periods), atol=1e-4) and periods.min() >= 1 - 1e-4
    assert int(np.round(periods).sum()) - len(inputs) == stats["late_samples"]
    # Saturated to u_max = 10 before sending; one COMMAND per SAMPLE.
    assert dev.commands[:3] == [3.0, -10.0, 10.0]
    assert len(dev.commands) == len(inputs) and max(abs(u) for u in dev.commands) <= 10.0
    # theta1 = motor_angle, theta1_dot = motor_velocity (here the last command echoed back)
    s = rig.last_sample
    assert x[0] == pytest.approx(s.motor_angle) and x[1] == pytest.approx(s.motor_velocity)
    # theta2 from the counts (2 pi c / 4096), theta2_dot -> 8 counts per 20 ms = 0.6136 rad/s
    assert x[2] == pytest.approx(2 * math.pi * s.counts[0] / 4096, abs=1e-12)
    assert x[3] == pytest.approx(2 * math.pi * 8 / 4096 / 0.02, rel=1e-3)
    assert stats["commands_sent"] == len(inputs) and stats["samples"] == len(inputs) + 1
    assert stats["crc_errors"] == 0 and stats["dropped_frames"] == 0
    lat = stats["latency_ms"]
    assert 0 <= lat["median"] <= lat["p99"] <= lat["max"] and lat["median"] < 20
    # The fake device is a Python thread on a shared machine: gaps can happen, but the counter
    # and the maximum must agree (a gap is an interval > 1.5 periods = 30 ms).
    assert stats["max_gap_ms"] >= 15
    assert (stats["sample_gaps"] > 0) == (stats["max_gap_ms"] > 30)
    # stop() on leaving the block: DISARM sent and acknowledged; the statistics survive it
    assert rig.link_stats()["disarm_acked"] and dev.got(Disarm)
    assert rig.link_stats()["commands_sent"] == len(inputs)


def test_link_angles_unwrap_and_offsets(device_factory):
    # Counts pass through the 4095 -> 0 wrap going up by 100 per sample.
    counts = lambda k: ((3900 + 100 * k) % 4096,)  # noqa: E731
    dev = device_factory(counts=counts)
    offset = 0.5
    with rig_for(dev, offsets=[offset]) as rig:
        _, x0 = rig.start()
        angles = [x0[2]]
        for _ in range(10):
            angles.append(rig.step(0.0)[1][2])
    d = np.diff(angles)
    assert np.allclose(d, 2 * math.pi * 100 / 4096, atol=1e-12)  # continuous across the wrap
    assert 0.0 <= angles[0] < 2 * math.pi
    c0 = (angles[0] + offset) / (2 * math.pi) * 4096 % 4096
    assert c0 == pytest.approx(round(c0), abs=1e-9)


def test_host_watchdog_fires_and_disarms(device_factory):
    dev = device_factory(silent_after=5)
    rig = rig_for(dev)
    rig.start()
    with pytest.raises(PlantFault, match="host watchdog: no valid SAMPLE for 3 sample periods"):
        for _ in range(20):
            rig.step(0.5)
    t_fault = time.monotonic()
    # Within 3 periods + 100 ms of the last sample the device sent.
    assert t_fault - dev.last_sample_sent < 3 * 0.02 + 0.1
    time.sleep(0.05)
    disarms = dev.got(Disarm)
    assert disarms and disarms[0] - dev.last_sample_sent < 3 * 0.02 + 0.1
    rig.stop()
    rig.stop()  # idempotent


def test_fault_frame_disarms_and_names_the_fault(device_factory):
    dev = device_factory(fault_after=4, fault=(2, 0))
    rig = rig_for(dev)
    rig.start()
    with pytest.raises(PlantFault, match=r"FAULT 2 \(limit"):
        for _ in range(20):
            rig.step(0.0)
    time.sleep(0.05)
    assert dev.got(Disarm)
    rig.stop()


def test_hang_up_is_link_lost_and_stop_does_not_raise(device_factory):
    dev = device_factory(hangup_after=3)
    rig = rig_for(dev)
    rig.start()
    with pytest.raises(PlantFault, match="link lost") as e:
        for _ in range(20):
            rig.step(0.0)
    assert isinstance(e.value.__cause__, LinkError)
    rig.stop()
    rig.stop()
    assert rig.link_stats()["commands_sent"] >= 3


def test_step_rejects_bad_inputs_and_disarms(device_factory):
    dev = device_factory()
    rig = rig_for(dev)
    rig.start()
    with pytest.raises(ShapeError, match="expected one value"):
        rig.step([1.0, 2.0])
    time.sleep(0.05)
    assert dev.got(Disarm)
    with pytest.raises(PlantFault, match="step\\(\\) before start"):
        rig.step(0.0)
    rig.stop()
    rig2 = rig_for(dev)
    rig2.start()
    with pytest.raises(PlantFault, match="non-finite"):
        rig2.step(math.nan)
    rig2.stop()
    assert all(math.isfinite(u) for u in dev.commands)


def test_backend_parameters_checked():
    with pytest.raises(ParameterError, match="rate_hz"):
        RigBackend("loop://", ROTARY, rate_hz=0, u_max=1.0)
    with pytest.raises(ParameterError, match="u_max"):
        RigBackend("loop://", ROTARY, rate_hz=50, u_max=math.nan)
    with pytest.raises(ShapeError, match="one per link channel"):
        RigBackend("loop://", ROTARY, rate_hz=50, u_max=1.0, offsets=[0.0, 0.1])
    with pytest.raises(ParameterError, match="rotary plant"):
        RigBackend("loop://", "pendulum", rate_hz=50, u_max=1.0)



def test_parse_offsets_names_units_and_errors():
    double, single = load("rotary_double_pendulum"), load("rotary_pendulum")
    assert parse_offsets([], single) is None
    assert parse_offsets(["theta2=0.013"], single) == [0.013]
    # channels not named get 0; degrees and an explicit rad are understood; spaces are ignored
    assert parse_offsets(["theta3 = -90deg"], double) == [0.0, -math.pi / 2]
    assert parse_offsets(["theta3=0.5rad", "theta2=1"], double) == [1.0, 0.5]
    with pytest.raises(UnknownNameError, match="did you mean 'theta2'"):
        parse_offsets(["theta=0.1"], single)
    for bad, says in (("theta2", "expected NAME=ANGLE"), ("theta2=", "expected NAME=ANGLE"),
                      ("theta2=inf", "finite"), ("theta2=1e", "a number of radians")):
        with pytest.raises(ParameterError, match=says):
            parse_offsets([bad], single)
    with pytest.raises(ParameterError, match="given twice"):
        parse_offsets(["theta2=0", "theta2=1"], single)
    with pytest.raises(ParameterError, match="rotary plant"):
        parse_offsets(["theta2=0"], load("pendulum"))


# -- a device clock the loop cannot run on, and other hostile links ------------------------

def _run_steps(rig, n):
    rig.open()
    rig.start()
    for _ in range(n):
        rig.step(0.5)


@pytest.mark.parametrize(
    "clock, match",
    [
        (lambda k, t: min(t, 200_000), "stood still"),  # freezes at 0.2 s
        (lambda k, t: 5, "stood still"),  # reads 5 us every time
        (lambda k, t: t - 40_000 if k == 12 else t, "went backwards"),
        (lambda k, t: 0xFFFFFFFF if k == 12 else t, "ran ahead|went backwards"),  # one wild SAMPLE
        (lambda k, t: t + 4_000_000_000 if k >= 12 else t, "ran ahead"),  # a jump that stays
        (lambda k, t: 3 * t, "ran ahead"),  # a clock at three times the rate
        (lambda k, t: int(t * 0.55), "fell behind"),  # a clock at 0.55 times the rate
    ],
    ids=["frozen", "constant", "backwards", "wild-sample", "jump", "fast", "slow"],
)
def test_a_broken_device_clock_is_a_link_fault_that_disarms(device_factory, clock, match):
    dev = device_factory(clock=clock)
    with rig_for(dev, use_model=False) as rig:
        with pytest.raises(PlantFault, match=rf"link fault, the device clock ({match}).*disarmed") as e:
            _run_steps(rig, 200)  # 4 s at 50 Hz: every case faults well before
        assert not rig.running
    assert dev.got(Disarm), "DISARM must go out on a clock fault"
    assert len(dev.commands) < 200
    assert "device time" in str(e.value) or "SAMPLE at" in str(e.value)


def test_a_good_clock_across_its_u32_wrap_is_accepted(device_factory):
    # 71.6 minutes into the device's life: its microsecond counter wraps during the run
    dev = device_factory(clock=lambda k, t: t + 0xFFFFFFFF - 100_000)
    with rig_for(dev, use_model=False) as rig:
        rig.open()
        t0, _ = rig.start()
        for _ in range(20):
            t, _ = rig.step(0.0)
    assert t - t0 == pytest.approx(20 * 0.02, abs=1e-5)


def test_duplicated_frames_are_dropped_not_counted_as_65535_lost(device_factory):
    dev = device_factory(repeat_every=3)
    with rig_for(dev, use_model=False) as rig:
        _run_steps(rig, 30)
        stats = rig.link_stats()
    assert stats["dropped_frames"] == 0
    assert stats["stale_frames"] >= 8  # one in three frames came twice
    assert stats["commands_sent"] == 30


def test_transport_counts_reordered_frames_as_stale():
    with open_transport("loop://") as tr:
        for seq in (0, 1, 3, 2, 4, 4, 5):  # 2 arrives after 3; 4 twice
            tr.port.write(encode_frame(bytes([0x83, seq & 0xFF, seq >> 8, 0x02])))
        got = []
        while (r := tr.recv(0.05)) is not None:
            got.append(r.seq)
        assert got == [0, 1, 3, 4, 5]
        assert tr.rx_dropped == 1  # 2 was missing when 3 came; it is stale when it arrives
        assert tr.rx_stale == 2


@pytest.mark.parametrize(
    "name, match",
    [(b"caf\xc3\xa9", "INFO name: expected ASCII bytes"), (b"n" * 17, "INFO: expected a payload of")],
    ids=["not-ascii", "too-long"],
)
def test_an_unreadable_info_is_named_not_taken_for_silence(device_factory, name, match):
    import struct

    payload = struct.pack("<BBBBHHf", 1, 1, 12, 0, 50, 100, 20.0) + name
    dev = device_factory(info_payload=payload)
    rig = rig_for(dev)
    t = time.monotonic()
    with pytest.raises(LinkError, match=rf"answered HELLO with an INFO that is not protocol v1: {match}") as e:
        rig.open()
    assert "is the board powered" not in str(e.value)
    assert time.monotonic() - t < 1.5  # said at the first bad INFO, not after the 2 s timeout


def test_the_latency_summary_is_bounded(device_factory, monkeypatch):
    import dmdl.io.rig as rig_mod

    monkeypatch.setattr(rig_mod, "LATENCY_WINDOW", 16)
    dev = device_factory(rate_hz=200)
    with rig_for(dev, use_model=False, u_max=10.0) as rig:
        _run_steps(rig, 60)
        assert rig._latencies.shape == (16,)  # a ring, not a list growing with the run
        stats = rig.link_stats()
    lat = stats["latency_ms"]
    assert stats["commands_sent"] == 60
    assert 0 <= lat["median"] <= lat["p99"] <= lat["max"]
