"""The rig emulator (device side of rig protocol v1) through a real pty and real TCP.

Each test drives the emulator with a minimal host written here on top of the codec
(:mod:`dmdl.io.framing`, :mod:`dmdl.io.protocol`) and checks what the protocol document
(docs/protocol.md) and the models say the device must do.  Timing tolerances
are generous: the machine is shared, and only the device's own clock (``device_time_us``) is
exact.
"""

from __future__ import annotations

import math
import os
import select
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from dmdl.errors import ParameterError, ShapeError, UnknownNameError
from dmdl.io.emulator import RigEmulator
from dmdl.io.framing import FrameDecoder, encode_frame
from dmdl.io.protocol import (
    ARM,
    DISARM,
    STATUS_ARMED,
    STATUS_CLAMPED,
    STATUS_WATCHDOG,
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
from dmdl.plants import load

TWO_PI = 2.0 * math.pi


class Host:
    """A minimal host: raw pty fd or TCP socket, the FrameDecoder, and a receive loop."""

    def __init__(self, address: str) -> None:
        self.sock: socket.socket | None = None
        self.fd: int | None = None
        if address.startswith("socket://"):
            host, port = address[len("socket://") :].rsplit(":", 1)
            self.sock = socket.create_connection((host, int(port)), timeout=2.0)
            self.sock.setblocking(False)
        else:
            self.fd = os.open(address, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        self.decoder = FrameDecoder()
        self.seq = 0
        self.eof = False
        # (host arrival time, seq, message, body)
        self.log: list[tuple[float, int, object, bytes]] = []

    def fileno(self) -> int:
        return self.sock.fileno() if self.sock is not None else self.fd  # type: ignore[return-value]

    def send(self, msg: object) -> None:
        wire = encode(msg, self.seq)  # type: ignore[arg-type]
        self.seq = (self.seq + 1) & 0xFFFF
        self.write(wire)

    def write(self, data: bytes) -> None:
        if self.sock is not None:
            self.sock.sendall(data)
        else:
            os.write(self.fd, data)  # type: ignore[arg-type]

    def _read(self) -> bytes:
        try:
            data = self.sock.recv(4096) if self.sock is not None else os.read(self.fd, 4096)  # type: ignore[arg-type]
        except BlockingIOError:
            return b""
        except OSError:  # EIO on a pty whose master is gone
            data = b""
        if not data:
            self.eof = True
        return data

    def pump(self, seconds: float, command: float | None = None, until=None) -> list[tuple[float, int, object, bytes]]:
        """Receive for ``seconds`` (or until ``until(msg)``); answer each SAMPLE with COMMAND(command)."""
        out = []
        end = time.monotonic() + seconds
        while not self.eof:
            left = end - time.monotonic()
            if left <= 0:
                break
            r, _, _ = select.select([self.fileno()], [], [], min(left, 0.01))
            if not r:
                continue
            data = self._read()
            now = time.monotonic()
            for body in self.decoder.feed(data):
                seq, msg = decode(body)
                entry = (now, seq, msg, body)
                out.append(entry)
                self.log.append(entry)
                if command is not None and isinstance(msg, Sample):
                    self.send(Command(command))
                if until is not None and until(msg):
                    return out
        return out

    def hello(self) -> Info:
        self.send(Hello())
        got = self.pump(2.0, until=lambda m: isinstance(m, Info))
        infos = [m for _, _, m, _ in got if isinstance(m, Info)]
        assert infos, "no INFO within 2 s of HELLO"
        return infos[0]

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
        elif self.fd is not None:
            try:
                os.close(self.fd)
            except OSError:
                pass


def samples(entries) -> list[Sample]:
    return [m for _, _, m, _ in entries if isinstance(m, Sample)]


def others(entries) -> list[object]:
    return [m for _, _, m, _ in entries if not isinstance(m, Sample)]


@pytest.fixture(params=["pty", "tcp"])
def rig(request):
    """A rotary pendulum (hanging) on each transport, with a host that has said HELLO."""
    emu = RigEmulator("rotary_pendulum", transport=request.param).start()
    host = Host(emu.address)
    try:
        yield emu, host
    finally:
        host.close()
        emu.stop()


# -- INFO, the stream and the counts ------------------------------------------------------------


def test_hello_info_fields(rig):
    emu, host = rig
    info = host.hello()
    p = load("rotary_pendulum")
    # INFO row of the protocol table: proto 1, channels = vertical links (theta2 only), 12-bit
    # counts, flags 0, the rate, the 100 ms watchdog, u_max = the plant's bound, the name.
    assert info == Info(
        proto=1, channels=1, adc_bits=12, flags=0, sample_rate_hz=50, watchdog_ms=100, u_max=float(p.u_max[0]), name="dmdl-emu"
    )
    assert emu.wait_for_event("HELLO received", 1.0)


def test_samples_at_rate_and_hanging_counts(rig):
    emu, host = rig
    host.hello()
    got = samples(host.pump(1.0))
    # 50 Hz for 1 s: 50 expected; +/- 20 % for scheduling on a shared machine.
    assert 40 <= len(got) <= 60
    # The device's clock is exact: consecutive samples 1/50 s = 20000 us apart.
    dts = np.diff([s.device_time_us for s in got])
    assert np.all(dts % 20000 == 0) and np.median(dts) == 20000
    for s in got:
        # Hanging at rest: theta2 = pi is half a turn, 2^12 / 2 = 2^11 = 2048 counts.
        assert s.counts == (2048,)
        assert s.motor_angle == 0.0 and s.motor_velocity == 0.0
        assert s.status == 0  # not armed, nothing clamped, no watchdog
    seqs = [seq for _, seq, m, _ in host.log if isinstance(m, Sample)]
    assert np.all(np.diff(seqs) == 1)


def test_counts_follow_the_model_angle():
    # The torus (theta1dot = u1, theta2dot = u2) stays where it is when disarmed (u = 0), so the
    # count is a fixed function of theta2: round(2^12 theta2 / 2 pi) mod 2^12.
    for theta2, want in ((1.0, round(4096 / TWO_PI)), (-1.0, 4096 - round(4096 / TWO_PI)), (TWO_PI + 0.5, round(2048 / TWO_PI))):
        with RigEmulator("torus", initial_state=[0.3, theta2], adc_bits=12) as emu:
            host = Host(emu.path)
            try:
                info = host.hello()
                assert info.channels == 1  # theta2; theta1 is the motor
                got = samples(host.pump(0.15))
                assert got and all(s.counts == (want,) for s in got)
                assert all(abs(s.motor_angle - 0.3) < 1e-7 for s in got)  # f32 of 0.3
            finally:
                host.close()


@pytest.mark.parametrize("name, channels", [("rotary_pendulum", 1), ("rotary_double_pendulum", 2), ("cart_pendulum", 1), ("pendulum", 1), ("double_integrator", 0)])
def test_channel_count_per_plant(name, channels):
    emu = RigEmulator(name)
    assert emu.channels == channels and emu.info.channels == channels


def test_rotary_double_hanging_counts():
    with RigEmulator("rotary_double_pendulum", transport="tcp") as emu:
        host = Host(emu.address)
        try:
            assert host.hello().channels == 2
            got = samples(host.pump(0.2))
            assert got and all(s.counts == (2048, 2048) for s in got)  # both links down: pi, pi
        finally:
            host.close()


# -- ARM, COMMAND, DISARM ------------------------------------------------------------------------


def test_arm_command_moves_the_motor_as_the_integral_of_u(rig):
    emu, host = rig
    host.hello()
    host.send(Arm())
    u = 3.0
    got = host.pump(0.6, command=u)
    assert Ack(ARM) in others(got)
    armed = [s for s in samples(got) if s.status & STATUS_ARMED]
    assert len(armed) >= 8
    # theta1ddot = u (3.16): with u held over a whole sample period T, the velocity grows by
    # u T and the angle's second difference is u T^2.  Skip the first samples (u switched on
    # mid-period).  Tolerance 2e-5: f32 rounding of angles ~1 rad.
    # Times from the device's clock, which is exact even if a loaded machine skipped a tick.
    steady = armed[3:]
    v = np.array([s.motor_velocity for s in steady])
    a = np.array([s.motor_angle for s in steady])
    t = np.array([s.device_time_us for s in steady]) * 1e-6
    assert np.allclose(np.diff(v), u * np.diff(t), atol=2e-5)
    tau = t - t[0]
    assert np.allclose(a, a[0] + v[0] * tau + 0.5 * u * tau**2, atol=2e-5)
    assert emu.commands_received >= len(steady) - 3 and emu.last_command == u  # a few in flight
    assert all(not (s.status & STATUS_CLAMPED) for s in armed)


def test_command_is_clamped_to_u_max():
    with RigEmulator("rotary_pendulum", transport="tcp", u_max=5.0) as emu:
        host = Host(emu.address)
        try:
            assert host.hello().u_max == 5.0
            host.send(Arm())
            got = samples(host.pump(0.5, command=40.0))
            steady = [s for s in got if s.status & STATUS_ARMED][3:]
            assert steady and all(s.status & STATUS_CLAMPED for s in steady)
            dv = np.diff([s.motor_velocity for s in steady])
            dt = np.diff([s.device_time_us for s in steady]) * 1e-6
            assert np.allclose(dv, 5.0 * dt, atol=2e-5)  # acceleration = u_max, not 40
        finally:
            host.close()


def test_disarm_brings_the_motor_to_rest_and_ignores_commands(rig):
    emu, host = rig
    host.hello()
    host.send(Arm())
    # u = 15 for ~0.5 s (longer if the machine is loaded): the motor spins at > 5 rad/s.
    got = samples(host.pump(2.0, command=15.0, until=lambda m: isinstance(m, Sample) and m.motor_velocity > 7.0))
    assert got[-1].motor_velocity > 5.0
    host.send(Disarm())
    # The host misbehaves: COMMANDs while disarmed.  From ~7 rad/s the stop takes ~0.35 s at
    # u_max, then the 0.05 s servo; wait for rest (up to 2.5 s), then 0.3 s more to see it held.
    rest = lambda m: isinstance(m, Sample) and not m.status & STATUS_ARMED and abs(m.motor_velocity) < 1e-4  # noqa: E731
    got = host.pump(2.5, command=15.0, until=rest)
    got += host.pump(0.3, command=15.0)
    assert Ack(DISARM) in others(got)
    assert emu.wait_for_event("DISARM received", 1.0) and emu.disarm_count == 1
    after = [s for s in samples(got) if not s.status & STATUS_ARMED]
    v = np.array([s.motor_velocity for s in after])
    t = np.array([s.device_time_us for s in after]) * 1e-6
    # Decelerated with |u| <= u_max = 20: |dv| <= 20 dt between samples (plus f32 slack) ...
    assert np.all(np.abs(np.diff(v)) <= 20.0 * np.diff(t) + 1e-5)
    # ... to rest, and held there.
    i_rest = next(i for i, s in enumerate(after) if rest(s))
    assert t[i_rest] - t[0] < 1.0
    held = after[i_rest:]
    assert len(held) >= 5 and all(abs(s.motor_velocity) < 1e-4 for s in held)
    assert max(s.motor_angle for s in held) - min(s.motor_angle for s in held) < 1e-4
    assert emu.commands_ignored > 10


# -- the device watchdog, limits, frame errors -----------------------------------------------


def test_watchdog_disarms_and_faults_after_watchdog_ms(rig):
    emu, host = rig
    host.hello()
    host.pump(0.1)  # some unarmed samples first
    host.send(Arm())
    got = host.pump(0.6)  # no COMMAND at all
    t_ack = next(t for t, _, m, _ in got if m == Ack(ARM))
    t_fault = next(t for t, _, m, _ in got if m == Fault(1, 0))
    assert t_fault - t_ack <= 0.5  # host clock: loose, a loaded machine delays either
    # On the device's clock (exact): ARM came after the last unarmed sample ``t_before`` and by
    # the first armed one ``t_first``; the trip is 100 ms after ARM, so the first sample with
    # the watchdog bit is at >= t_before + 0.1 and the last armed one at <= t_first + 0.1.
    ss = samples(host.log)
    i_first = next(i for i, s in enumerate(ss) if s.status & STATUS_ARMED)
    t_before, t_first = ss[i_first - 1].device_time_us * 1e-6, ss[i_first].device_time_us * 1e-6
    armed_t = [s.device_time_us * 1e-6 for s in ss if s.status & STATUS_ARMED]
    tripped = [s for s in ss if s.status & STATUS_WATCHDOG]
    assert tripped and all(not s.status & STATUS_ARMED for s in tripped)
    assert tripped[0].device_time_us * 1e-6 >= t_before + 0.1 - 1e-6
    assert max(armed_t) <= t_first + 0.1 + 1e-6
    assert emu.watchdog_trips == 1 and not emu.armed
    # A new ARM clears the watchdog bit.
    host.send(Arm())
    got = samples(host.pump(0.2, command=0.0))
    assert any(s.status == STATUS_ARMED for s in got)


def test_commands_keep_the_watchdog_quiet(rig):
    emu, host = rig
    host.hello()
    host.send(Arm())
    got = host.pump(0.5, command=0.0)
    assert not any(isinstance(m, Fault) for m in others(got)) and emu.armed


def test_limit_fault_on_motor_velocity():
    with RigEmulator("rotary_pendulum", transport="tcp", limits=(100.0, 2.0)) as emu:
        host = Host(emu.address)
        try:
            host.hello()
            host.send(Arm())
            # u = 20: |theta1_dot| passes 2 rad/s after 0.1 s.
            got = host.pump(0.5, command=20.0)
            assert Fault(2, 2) in others(got)
            assert emu.limit_trips == 1 and not emu.armed
        finally:
            host.close()


def test_host_frame_errors_reported_at_most_once_per_second():
    with RigEmulator("rotary_pendulum", transport="tcp") as emu:
        host = Host(emu.address)
        try:
            host.hello()
            t0 = time.monotonic()
            host.write(b"\x05garbage\x00")  # a COBS/CRC-bad frame
            got = host.pump(0.5, until=lambda m: isinstance(m, Fault))
            assert Fault(3, 1) in others(got)
            first = next(t for t, _, m, _ in got if isinstance(m, Fault))
            assert first - t0 < 0.3  # the first burst is reported at once
            good = encode(Hello(), 7)
            host.write(good[:-3] + b"\xAA\xBB\x00")  # a CRC error
            host.write(b"\x01\x01\x01\x00")  # decodes to 3 bytes: too short a frame
            host.write(encode_frame(b"\x7f\x00\x00"))  # good CRC, unknown message type
            got = host.pump(1.5, until=lambda m: isinstance(m, Fault))
            faults = [(t, m) for t, _, m, _ in got if isinstance(m, Fault)]
            assert faults and faults[0][1] == Fault(3, 3)
            assert faults[0][0] - first >= 0.95  # not before a second since the last FAULT(3)
            assert emu.frames_bad == 4
        finally:
            host.close()


# -- stall, hang-up -------------------------------------------------------------------------------


def test_stall_stops_samples_but_keeps_the_port(rig):
    emu, host = rig
    host.hello()
    assert samples(host.pump(0.2))
    emu.stall()
    host.pump(0.05)  # frames already on their way
    assert samples(host.pump(0.3)) == []
    info = host.hello()  # the port is still open and the device still answers
    assert info.channels == 1
    emu.resume()
    assert samples(host.pump(0.2))


def test_hangup_closes_the_pty():
    with RigEmulator("rotary_pendulum") as emu:
        host = Host(emu.path)
        try:
            host.hello()
            emu.hangup()
            host.pump(1.0)
            assert host.eof and emu.hung_up
        finally:
            host.close()


def test_hangup_closes_the_tcp_connection():
    with RigEmulator("rotary_pendulum", transport="tcp") as emu:
        host = Host(emu.address)
        try:
            host.hello()
            port = emu.port
            emu.hangup()
            host.pump(1.0)
            assert host.eof
            with pytest.raises(OSError):
                socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
        finally:
            host.close()


# -- fault injection and the thesis's link ---------------------------------------------------


def test_drop_and_corrupt_make_bad_frames_never_wrong_ones():
    with RigEmulator("rotary_double_pendulum", rate_hz=100, drop_rate=0.01, corrupt_rate=0.01, seed=3) as emu:
        host = Host(emu.path)
        try:
            host.send(Hello())
            got = host.pump(1.5)
            assert host.decoder.errors > 0  # ~1 - 0.98^24 = 38 % of frames hit
            sent = emu.sent_frames
            # Every frame the host accepted is bit for bit a frame the device sent.
            assert got and all(encode_frame(body) == sent[seq] for _, seq, _, body in got)
            c = emu.counters()
            assert c["to_host_dropped"] > 0 and c["to_host_corrupted"] > 0
        finally:
            host.close()


def test_thesis_link_carries_50_samples_per_second():
    emu = RigEmulator("rotary_double_pendulum", link="thesis")
    # A two-channel SAMPLE: body 3 + 13 + 2 x 2, crc 2, COBS +1, delimiter +1 = 24 bytes, i.e.
    # 24 x 10 / 19200 = 12.5 ms on the wire: 62.5 % of the 20 ms period.
    assert emu.frame_bytes() == 24
    with emu:
        host = Host(emu.path)
        try:
            info = host.hello()
            assert (info.sample_rate_hz, info.adc_bits) == (50, 12)
            got = [e for e in host.pump(1.5) if isinstance(e[2], Sample)]
            assert 65 <= len(got) <= 85  # 75 expected
            assert host.decoder.errors == 0 and emu.counters()["to_host_overrun"] == 0
            assert np.all(np.diff([seq for _, seq, _, _ in got]) == 1)
            # Age at the host = 10 ms latency + 12.5 ms on the wire (+ up to 1 ms of pacing, and the
            # scheduling of a shared machine: hence the loose upper bound; it cannot be earlier).
            ages = [t - (emu.start_time + m.device_time_us * 1e-6) for t, _, m, _ in got]
            assert 0.0215 <= float(np.median(ages)) <= 0.045
        finally:
            host.close()


def test_thesis_link_overruns_at_200_samples_per_second():
    # 200 x 24 bytes/s = 4800 B/s > 19200 / 10 = 1920 B/s (so even a loaded machine that skips
    # ticks overruns): the 180-byte buffer fills in about 180 / 2880 s and then drops bytes,
    # as the thesis's radio did when the ADC outran it.
    with RigEmulator("rotary_double_pendulum", link="thesis", rate_hz=200) as emu:
        host = Host(emu.path)
        try:
            host.send(Hello())
            got = host.pump(1.5)
            assert emu.counters()["to_host_overrun"] > 0
            sent = emu.sent_frames
            assert got and all(encode_frame(body) == sent[seq] for _, seq, _, body in got)
            # Once full, the buffer takes what the wire drained (~10 of each 24-byte frame) and
            # drops the rest, delimiters included: whole frames come through only while it fills
            # (the first ~15), then garbage; the host's watchdog must notice.  ~300 were sent.
            n = len(samples(got))
            assert 5 <= n < 0.3 * emu.samples_sent
        finally:
            host.close()


# -- construction errors and the command line ------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, error",
    [
        ({"rate_hz": 0}, ParameterError),
        ({"rate_hz": float("nan")}, ParameterError),
        ({"drop_rate": 1.5}, ParameterError),
        ({"latency_s": -0.01}, ParameterError),
        ({"u_max": -1.0}, ParameterError),
        ({"adc_bits": 17}, ParameterError),
        ({"name": "a-name-longer-than-16"}, ParameterError),
        ({"link": "radio"}, UnknownNameError),
        ({"transport": "usb"}, UnknownNameError),
        ({"fault_direction": "up"}, UnknownNameError),
        ({"initial_state": [0.0, 1.0]}, ShapeError),
        ({"initial_state": "sideways"}, UnknownNameError),
    ],
)
def test_bad_parameters(kwargs, error):
    with pytest.raises(error) as exc:
        RigEmulator("rotary_pendulum", **kwargs)
    assert "expected" in str(exc.value) or "unknown" in str(exc.value)


def test_unknown_plant_suggests():
    with pytest.raises(UnknownNameError, match="rotary_pendulum"):
        RigEmulator("rotary_pendulm")


def test_cli_prints_a_pty_path_that_opens():
    proc = subprocess.Popen(
        [sys.executable, "-m", "dmdl", "rig-emulator", "--pty", "--plant", "rotary_pendulum", "--rate", "60"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        r, _, _ = select.select([proc.stdout], [], [], 20.0)
        assert r, "no address on stdout within 20 s"
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/")
        host = Host(path)
        try:
            info = host.hello()
            assert info.sample_rate_hz == 60 and info.channels == 1
        finally:
            host.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5.0) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("armed", [True, False])
def test_device_dynamics_match_an_independent_integration(armed):
    # Armed (a held COMMAND) the device integrates with the simulated backend's DOP853,
    # compiled when built; disarmed its velocity servo makes u depend on the state and
    # solve_ivp runs.  Either way the plant is the model: compare with a tight solve_ivp.
    from scipy.integrate import solve_ivp

    from dmdl.plants.integrate import NativeIntegrator, native_available

    emu = RigEmulator("rotary_pendulum", initial_state=[0.1, 0.5, 2.8, -0.4])
    physics = emu.physics  # the physics part of the emulator, on its own
    if native_available():
        assert isinstance(physics._held, NativeIntegrator)
    physics.set_law(armed, 3.0)
    plant, x0 = emu.plant, emu.state
    seg = physics.solve(0.05, dense=True)
    assert seg is not None and seg.t1 == pytest.approx(0.05)

    def law(y):
        return physics.control(y)

    ref = solve_ivp(lambda _t, y: plant.f(y, law(y)), (0.0, 0.05), x0, method="DOP853",
                    rtol=1e-12, atol=1e-13, dense_output=True)
    np.testing.assert_allclose(seg.x1, ref.y[:, -1], rtol=0, atol=1e-7)
    np.testing.assert_allclose(seg.at(0.02), ref.sol(0.02), rtol=0, atol=1e-7)
