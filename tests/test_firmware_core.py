"""The reference firmware's portable core (firmware/core/) on the host, against dmdl's own codec.

``make -C firmware host-test`` builds the core (framing, the protocol state machine, the step
profile) with the host's ``cc`` into ``firmware/build/host/host_test``, a small program that
takes commands on stdin (its header comment lists them) and prints what the core sends. The
tests here check, against :mod:`dmdl.io.framing` and :mod:`dmdl.io.protocol` (independent
code: the host's side) and against docs/protocol.md's rules:

* CRC and COBS, byte for byte both ways; the C receiver counts bad frames exactly as
  :class:`~dmdl.io.framing.FrameDecoder` does on the same corrupted stream;
* every frame the core sends is what ``dmdl.io.protocol.encode`` makes of the same message;
* the state machine's answers to HELLO, ARM, COMMAND and DISARM, the clamp, the status bits,
  FAULT 3 at most once a second, the board's limits and e-stop;
* the device watchdog at exactly 100 ms of silence;
* the step profile: the step count is the double integral of u (u T^2 / 2 in microsteps, to
  within one), each step is where the trajectory crosses it, the rate stays within
  MAX_STEP_HZ, the interval between steps changes smoothly, braking stops the arm.

And ``make -C firmware`` (into a temporary build directory) builds the AVR ELF, which
``avr-size`` shows fits the ATmega2560's flash and RAM. Each part skips, with the reason, when
its compiler is missing.
"""

from __future__ import annotations

import math
import random
import re
import shutil
import struct
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

from dmdl.io.framing import FrameDecoder, cobs_encode, crc16, encode_frame
from dmdl.io.protocol import (
    ARM,
    DISARM,
    Ack,
    Arm,
    Command,
    Disarm,
    Fault,
    Hello,
    Info,
    Message,
    Sample,
    decode,
    encode,
)

ROOT = Path(__file__).resolve().parents[1]
FW = ROOT / "firmware"

RUN, BRAKE, HALT = 0, 1, 2  # the core's motor actions (firmware/core/rig.h)


def _need(tool: str, why: str) -> str:
    path = shutil.which(tool)
    if path is None:
        pytest.skip(f"{tool} not found on PATH: {why}")
    return path


@pytest.fixture(scope="module")
def exe() -> Path:
    _need("make", "the firmware builds with make")
    _need("cc", "the firmware's portable core is compiled for the host with cc")
    r = subprocess.run(["make", "-C", str(FW), "host-test"], check=False, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"make -C firmware host-test failed:\n{r.stdout}\n{r.stderr}"
    assert "warning:" not in r.stderr, r.stderr  # -Wall -Wextra clean
    path = FW / "build" / "host" / "host_test"
    assert path.exists()
    return path


def run(exe: Path, *commands: str) -> list[str]:
    """The core's output lines for a list of commands (one fresh process: a powered-up board)."""
    r = subprocess.run([str(exe)], input="\n".join(commands) + "\n", capture_output=True, text=True,
                       timeout=120, check=True)
    out = r.stdout.splitlines()
    assert not any(line.startswith("error") for line in out), out
    return out


@pytest.fixture(scope="module")
def config(exe: Path) -> dict[str, str]:
    (line,) = run(exe, "config")[2:]  # after the boot's "tx 00" and "motor 1 0"
    assert line.startswith("config ")
    return dict(kv.split("=", 1) for kv in line.split()[1:])


def hexs(data: bytes) -> str:
    return data.hex()


# -- CRC, COBS, frames -------------------------------------------------------------------


def _random_blobs(seed: int, count: int, max_len: int) -> list[bytes]:
    rng = random.Random(seed)
    blobs = [b"", b"\x00", b"\x00\x00", bytes(range(1, 256)), b"\x01" * 280, bytes(254) + b"\x07",
             bytes(range(1, 255)), bytes(range(1, 254)) + b"\x00"]
    for _ in range(count):
        n = rng.randrange(1, max_len)
        blobs.append(bytes(rng.choice((0, 0, 1, 0xFF, rng.randrange(256))) for _ in range(n)))
    return blobs


def test_crc_and_cobs_match_dmdl_byte_for_byte(exe: Path):
    blobs = _random_blobs(11, 150, 300)
    cmds = ["crc " + b"123456789".hex()]
    for b in blobs:
        cmds += [f"crc {hexs(b)}", f"cobs {hexs(b)}", f"uncobs {hexs(cobs_encode(b))}"]
    out = run(exe, *cmds)[2:]
    assert out[0] == "crc 29b1 29b1"  # the check value of docs/protocol.md (table, bitwise)
    for i, b in enumerate(blobs):
        crc, enc, dec = out[1 + 3 * i: 4 + 3 * i]
        assert crc == f"crc {crc16(b):04x} {crc16(b):04x}"
        assert enc == f"cobs {hexs(cobs_encode(b))}", b.hex()
        assert dec == f"uncobs {hexs(b)}"
    # invalid encodings are refused by both
    for bad in ("00", "05112233", "0311"):
        assert run(exe, f"uncobs {bad}")[2] == "uncobs error"


def test_frames_built_by_the_core_are_dmdls(exe: Path):
    rng = random.Random(2)
    bodies = [bytes([t, s & 0xFF, s >> 8]) + bytes(rng.randrange(256) for _ in range(n))
              for t, s, n in [(0x81, 0, 20), (0x82, 65535, 15), (0x84, 256, 2), (0x01, 0, 0), (0x82, 17, 59)]]
    bodies += [bytes(rng.choice((0, rng.randrange(256))) for _ in range(rng.randrange(3, 63))) for _ in range(60)]
    out = run(exe, *(f"frame {hexs(b)}" for b in bodies))[2:]
    for body, line in zip(bodies, out):
        wire = bytes.fromhex(line.split()[1])
        assert wire == encode_frame(body)
        assert FrameDecoder().feed(wire) == [body]


def test_the_receiver_counts_bad_frames_as_dmdl_does(exe: Path):
    """A stream of good HELLOs and every kind of damage, fed to both receivers byte by byte."""
    rng = random.Random(7)
    stream = bytearray()
    for i in range(400):
        wire = bytearray(encode(Hello(), i % 65536))
        damage = rng.randrange(9)
        if damage == 0:
            wire[rng.randrange(len(wire) - 1)] ^= 1 << rng.randrange(8)  # a flipped bit
        elif damage == 1:
            del wire[rng.randrange(len(wire) - 1)]  # a lost byte
        elif damage == 2:
            wire[rng.randrange(len(wire) - 1)] = 0  # an inserted delimiter
        elif damage == 3:
            wire = bytearray(rng.randrange(1, 256) for _ in range(rng.randrange(60, 140)))  # no 0x00
        elif damage == 4:
            wire = bytearray(cobs_encode(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 5))))) + b"\x00"
        elif damage == 5:  # a good frame, zeros anywhere (also first), that is not a HELLO
            body = bytes(rng.choice((0, 0, rng.randrange(256))) for _ in range(rng.randrange(3, 63)))
            wire = bytearray(encode_frame(body if body[:1] != b"\x01" else b"\x00" + body[1:]))
        stream += wire
        if rng.random() < 0.1:
            stream += b"\x00"  # idle delimiters: not errors
    ref = FrameDecoder()
    good = ref.feed(bytes(stream))
    hellos = sum(1 for body in good if body[0] == 0x01 and len(body) == 3)
    assert ref.errors > 50 and hellos > 100
    for feed in ("rx", "rxb"):  # in chunks (the main loop's way) and byte by byte
        out = session(exe, *(f"{feed} 5 {hexs(bytes(stream[i:i + 500]))}" for i in range(0, len(stream), 500)),
                      "stats")
        infos = sum(1 for m in out.messages if isinstance(m, Info))
        stats = dict(kv.split("=") for kv in out.events[-1][1].split())
        assert int(stats["cobs_errors"]) == ref.cobs_errors, feed
        assert int(stats["length_errors"]) == ref.length_errors, feed
        assert int(stats["crc_errors"]) == ref.crc_errors, feed
        assert infos == hellos, feed
        # good frames that are not HELLOs (damage that kept a valid CRC) are counted too
        assert int(stats["frames_bad"]) == ref.errors + (len(good) - hellos), feed


# -- the state machine -------------------------------------------------------------------


@dataclass
class Out:
    """What the core did, in order: ("tx", seq, message) and ("motor", action, u)."""

    events: list[tuple]

    @property
    def frames(self) -> list[tuple[int, Message]]:
        return [(e[1], e[2]) for e in self.events if e[0] == "tx"]

    @property
    def messages(self) -> list[Message]:
        return [m for _, m in self.frames]

    @property
    def motor(self) -> list[tuple[int, float]]:
        return [(e[1], e[2]) for e in self.events if e[0] == "motor"]


def session(exe: Path, *commands: str) -> Out:
    events: list[tuple] = []
    for line in run(exe, *commands)[2:]:
        tag, _, rest = line.partition(" ")
        if tag == "tx":
            wire = bytes.fromhex(rest)
            bodies = FrameDecoder().feed(wire)
            assert len(bodies) == 1, f"not one frame: {rest}"
            seq, msg = decode(bodies[0])
            assert encode(msg, seq) == wire, "the core's frame differs from dmdl's encoding of it"
            events.append(("tx", seq, msg))
        elif tag == "motor":
            action, u = rest.split()
            events.append(("motor", int(action), float(u)))
        else:
            events.append((tag, rest))
    return Out(events)


def rx(t_ms: int, *msgs: Message, seq: int = 0) -> str:
    return f"rx {t_ms} " + "".join(hexs(encode(m, seq + i)) for i, m in enumerate(msgs))


def f32(x: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


def test_info_answers_every_hello_and_samples_stream_from_the_first(exe: Path, config: dict[str, str]):
    out = session(exe, "sample 1000 0.5 0.25 2048", rx(10, Hello()), "sample 20000 0.125 -2.0 2048",
                  rx(30, Hello(), seq=1), "sample 36666 0 0 100")
    info = Info(proto=1, channels=1, adc_bits=int(config["ADC_BITS"]), flags=0,
                sample_rate_hz=int(config["RATE_HZ"]), watchdog_ms=100, u_max=float(config["U_MAX"]),
                name=config["NAME"])
    assert out.frames == [(0, info), (1, Sample(20000, 0, 0.125, -2.0, (2048,))), (2, info),
                          (3, Sample(36666, 0, 0.0, 0.0, (100,)))]
    assert info.adc_bits == 12 and info.u_max == 20.0 and len(info.name) <= 16


def test_arm_command_disarm(exe: Path):
    out = session(
        exe,
        rx(0, Hello()),
        rx(5, Command(3.0)),                     # disarmed: ignored
        rx(10, Arm()),
        "sample 20000 0 0 2048",
        rx(15, Command(-1.5)),
        "sample 40000 -0.0003 -0.03 2048",
        rx(20, Command(25.0)),                   # above u_max: clamped, status bit 1
        "sample 60000 0 0 2048",
        rx(25, Command(-1e30)),
        rx(26, Command(5.0)),                    # the bit reflects the latest COMMAND
        "sample 80000 0 0 2048",
        rx(27, Command(50.0)),
        rx(28, Arm()),                           # re-arm: ACKed, clamp bit cleared
        "sample 100000 0 0 2048",
        rx(30, Disarm()),
        rx(31, Command(4.0)),                    # disarmed again: ignored
        "sample 120000 0 0 2048",
        rx(32, Disarm()),                        # DISARM while disarmed: ACKed too
        "stats",
    )
    msgs = out.messages
    acks = [m for m in msgs if isinstance(m, Ack)]
    assert acks == [Ack(ARM), Ack(ARM), Ack(DISARM), Ack(DISARM)]
    assert [m.status for m in msgs if isinstance(m, Sample)] == [0x01, 0x01, 0x03, 0x01, 0x01, 0x00]
    # ARM (0 until the first COMMAND), COMMANDs clamped to u_max, DISARM's brake
    assert out.motor == [(RUN, 0.0), (RUN, -1.5), (RUN, 20.0), (RUN, -20.0), (RUN, 5.0),
                         (RUN, 20.0), (RUN, 0.0), (BRAKE, 0.0), (BRAKE, 0.0)]
    # one sequence number per frame, of every type
    seqs = [s for s, _ in out.frames]
    assert seqs == list(range(len(seqs)))
    stats = out.events[-1][1]
    assert "commands_ignored=2" in stats and "frames_bad=0" in stats and "armed=0" in stats


def test_first_sample_after_ack_is_armed_as_in_the_documents_exchange(exe: Path):
    """docs/protocol.md's complete exchange, the device's side: the same messages."""
    out = session(exe, rx(0, Hello()), "sample 1000000 0 0 2048", rx(10, Arm(), seq=1),
                  "sample 1020000 0 0 2048", rx(20, Command(-1.5), seq=2),
                  "sample 1040000 -0.0003 -0.03 2048", rx(30, Disarm(), seq=3))
    names = [type(m).__name__ for m in out.messages]
    assert names == ["Info", "Sample", "Ack", "Sample", "Sample", "Ack"]
    assert out.messages[4] == Sample(1040000, 1, f32(-0.0003), f32(-0.03), (2048,))
    assert [s for s, _ in out.frames] == [0, 1, 2, 3, 4, 5]


@pytest.mark.parametrize("last", ["arm", "command"])
def test_watchdog_at_exactly_100_ms_of_silence(exe: Path, last: str):
    t0 = 1000 if last == "arm" else 1060
    cmds = [rx(0, Hello()), rx(1000, Arm())]
    if last == "command":
        cmds.append(rx(1060, Command(2.0)))
    cmds += [f"poll {t0 + 99}", "sample 0 0 0 0", f"poll {t0 + 100}", "sample 0 0 0 0", f"poll {t0 + 5000}"]
    out = session(exe, *cmds)
    faults = [(i, m) for i, m in enumerate(out.messages) if isinstance(m, Fault)]
    assert [m for _, m in faults] == [Fault(1, 0)]  # once, at t0 + 100
    samples = [m for m in out.messages if isinstance(m, Sample)]
    assert samples[0].status == 0x01  # 99 ms: still armed
    assert samples[1].status == 0x04  # 100 ms: disarmed, watchdog bit set
    assert out.messages.index(samples[1]) > faults[0][0]
    assert out.motor[-1] == (BRAKE, 0.0)  # brought to rest and held
    # the next ARM clears the bit
    out = session(exe, rx(0, Hello()), rx(1000, Arm()), "poll 1100", rx(1200, Arm(), seq=1), "sample 0 0 0 0")
    assert out.messages[-1].status == 0x01


def test_a_nonfinite_command_does_not_feed_the_watchdog(exe: Path):
    nan = "rx 50 " + hexs(encode_frame(bytes([0x04, 5, 0]) + struct.pack("<f", math.nan)))
    out = session(exe, rx(0, Hello()), rx(0, Arm(), seq=1), nan, "poll 99", "poll 100")
    assert [m for m in out.messages if isinstance(m, Fault)] == [Fault(3, 1), Fault(1, 0)]
    assert (RUN, math.nan) not in out.motor and out.motor[-1] == (BRAKE, 0.0)


def test_fault3_at_once_then_at_most_once_a_second(exe: Path):
    bad = f"{hexs(encode(Hello(), 0)[:-3])}0000"  # a frame whose CRC bytes are damaged
    wrong = [encode_frame(bytes([0x81, 0, 0]) + bytes(12)),   # a device-to-host type
             encode_frame(bytes([0x7F, 0, 0])),               # an unknown type
             encode_frame(bytes([0x01, 0, 0, 9])),            # HELLO with a payload
             encode_frame(bytes([0x04, 0, 0, 1, 2, 3]))]      # COMMAND of 3 bytes
    out = session(exe, rx(0, Hello()), f"rx 10 {bad}", "poll 10", f"rx 20 {bad}",
                  "rx 30 " + "".join(hexs(w) for w in wrong), "poll 1009", "poll 1010", "poll 3000",
                  f"rx 3100 {bad}", "poll 3100")
    faults = [m for m in out.messages if isinstance(m, Fault)]
    assert faults == [Fault(3, 1), Fault(3, 5), Fault(3, 1)]
    assert out.motor == []  # nothing acted on


def test_fault3_count_saturates_at_255(exe: Path):
    bad = hexs(b"\x05\x01\x02\x03\x04\x00")  # a CRC error each
    out = session(exe, f"rx 0 {bad}", "poll 0", f"rx 1 {bad * 300}", "poll 999", "poll 1000")
    assert [m for m in out.messages if isinstance(m, Fault)] == [Fault(3, 1), Fault(3, 255)]


def test_board_limits_and_estop(exe: Path, config: dict[str, str]):
    travel = float(config["ARM_TRAVEL_RAD"])
    assert travel == pytest.approx(4 * math.pi)
    out = session(exe, rx(0, Hello()), f"sample 1000 {travel + 0.01} 0 2048",  # disarmed: no limit
                  rx(1, Arm(), seq=1), rx(2, Command(1.0), seq=2), f"sample 2000 {travel - 0.01} 0 2048",
                  f"sample 3000 {-(travel + 0.01)} 0 2048", "sample 4000 0 0 2048")
    msgs = out.messages
    assert [m for m in msgs if isinstance(m, Fault)] == [Fault(2, 1)]
    assert [m.status for m in msgs if isinstance(m, Sample)] == [0, 1, 0, 0]
    assert out.motor[-1] == (HALT, 0.0)  # the travel limit stops at once
    # e-stop: FAULT 4 and a halt, armed or not; while asserted, ARM is answered by FAULT 4
    out = session(exe, rx(0, Hello()), rx(1, Arm(), seq=1), "fault 4 0 2", "inhibit 4 0", rx(5, Arm(), seq=2),
                  "sample 1000 0 0 2048", "inhibit 0 0", rx(9, Arm(), seq=3), "sample 2000 0 0 2048")
    kinds = [m for m in out.messages if not isinstance(m, (Info, Sample))]
    assert kinds == [Ack(ARM), Fault(4, 0), Fault(4, 0), Ack(ARM)]
    assert [m.status for m in out.messages if isinstance(m, Sample)] == [0, 1]
    assert (HALT, 0.0) in out.motor
    from dmdl.io.protocol import FAULT_ESTOP, FAULT_NAMES

    assert FAULT_ESTOP == 4 and FAULT_NAMES[4] == "e-stop" and "e-stop" in Fault(4, 0).describe()


# -- the step profile --------------------------------------------------------------------


@dataclass
class Profile:
    times: list[int]  # timer counts of each step
    dirs: list[int]
    steps: int
    target: int
    rate_q: int


def profile(exe: Path, *phases: tuple[str | float, int]) -> Profile:
    args = " ".join(f"{u} {n}" for u, n in phases)
    times, dirs = [], []
    end = None
    for line in run(exe, f"profile {args}")[2:]:
        tag, *vals = line.split()
        if tag == "step":
            times.append(int(vals[0]))
            dirs.append(int(vals[1]))
        elif tag == "end":
            end = [int(v) for v in vals]
        else:
            raise AssertionError(line)
    assert end is not None
    return Profile(times, dirs, end[0], end[1], end[2])


@dataclass
class Cfg:
    f_cpu: float
    tick_s: float
    delay_s: float
    spr: float  # microsteps per radian
    max_hz: float
    u_max: float


@pytest.fixture(scope="module")
def cfg(config: dict[str, str]) -> Cfg:
    f_cpu = float(config["F_CPU"])
    return Cfg(f_cpu, 1.0 / float(config["PROFILE_HZ"]), float(config["SEG_DELAY"]) / f_cpu,
               int(config["STEPS_PER_REV"]) * int(config["MICROSTEPS"]) / (2 * math.pi),
               float(config["MAX_STEP_HZ"]), float(config["U_MAX"]))


@pytest.mark.parametrize("u, ms", [(20.0, 1500), (3.0, 2000), (-7.0, 1200), (0.5, 3000), (-0.05, 4000)])
def test_step_count_is_u_t2_over_2(exe: Path, cfg: Cfg, u: float, ms: int):
    """Constant u from rest: the count is u T^2 / 2 microsteps within one, at every step."""
    p = profile(exe, (u, ms))
    a = u * cfg.spr  # microsteps / s^2
    T = ms * cfg.tick_s
    assert abs(a) * T < cfg.max_hz  # below the rate clamp: the exact double integral applies
    assert p.steps == p.target
    assert abs(p.steps - a * T * T / 2) <= 1.0
    assert all(d == (1 if u > 0 else -1) for d in p.dirs)
    # step k is where the trajectory crosses k - 1/2 microsteps (the count is the position
    # rounded), one segment delay later. Tolerance: 0.003 microsteps for the linear
    # interpolation within a tick (a tick^2 / 8 = 0.0013 at u_max) and the timer's rounding,
    # plus the acceleration's own rounding to Q24 microsteps per tick^2 (relative 0.5 / a_q)
    a_q = abs(a) * cfg.tick_s**2 * 2**24
    for k, t in enumerate(p.times, start=1):
        s = t / cfg.f_cpu - cfg.delay_s
        assert abs(abs(a) * s * s / 2 - (k - 0.5)) <= 0.003 + (k - 0.5) * 0.5 / a_q, (k, t)
    # and the count at any instant: within one microstep of u t^2 / 2
    for k in range(0, len(p.times), max(1, len(p.times) // 50)):
        s = p.times[k] / cfg.f_cpu - cfg.delay_s
        assert abs((k + 1) - abs(a) * s * s / 2) <= 1.0


def _clamped_position(phases: list[tuple[float, float]], v_max: float) -> tuple[float, float]:
    """Position and velocity of a double integrator whose velocity is clamped at +-v_max, for
    accelerations held over durations (exact, piecewise)."""
    x = v = 0.0
    for a, dur in phases:
        t = 0.0
        while t < dur - 1e-15:
            if (a > 0 and v >= v_max) or (a < 0 and v <= -v_max) or a == 0:
                x += v * (dur - t)  # at the clamp (or coasting): constant velocity
                break
            lim = v_max if a > 0 else -v_max
            t_hit = (lim - v) / a
            h = min(dur - t, t_hit)
            x += v * h + a * h * h / 2
            v += a * h
            t += h
    return x, v


def test_rate_never_exceeds_max_step_hz_and_no_step_is_lost(exe: Path, cfg: Cfg):
    phases = [(20.0, 3000), (-20.0, 6000), (20.0, 2000)]  # to +max, through zero to -max, back
    p = profile(exe, *phases)
    min_interval = cfg.f_cpu / cfg.max_hz
    iv = [b - a for a, b in zip(p.times, p.times[1:])]
    assert min(iv) >= min_interval - 1  # one timer count of rounding
    # the clamp was reached (so the bound above is the clamp's, not the acceleration's)
    assert sum(1 for i in iv if i < min_interval * 1.001) > 1000
    x, _ = _clamped_position([(u * cfg.spr, n * cfg.tick_s) for u, n in phases], cfg.max_hz)
    net = sum(p.dirs)
    assert net == p.steps == p.target
    assert abs(net - x) <= 1.5  # one microstep, plus the clamp's tick quantisation
    assert p.dirs.count(-1) > 10000 and p.dirs.count(1) > 10000


def test_step_interval_changes_smoothly(exe: Path, cfg: Cfg):
    """Between consecutive steps the rate changes by no more than the acceleration allows over
    the two intervals and one profile tick (the rate is updated once a tick), also across
    jumps of u from +u_max to -u_max."""
    phases = [(20.0, 800), (-20.0, 300), (5.0, 500), (-20.0, 1500)]
    p = profile(exe, *phases)
    a_max = cfg.u_max * cfg.spr
    tick = cfg.tick_s * cfg.f_cpu
    checked = 0
    for i in range(len(p.times) - 2):
        if p.dirs[i] != p.dirs[i + 1] or p.dirs[i + 1] != p.dirs[i + 2]:
            continue  # the reversal: the rate passes through zero
        i1 = p.times[i + 1] - p.times[i]
        i2 = p.times[i + 2] - p.times[i + 1]
        r1, r2 = cfg.f_cpu / i1, cfg.f_cpu / i2
        allowed = a_max * (tick + i1 + i2) / cfg.f_cpu + r1 * 2.0 / i1  # + two counts of rounding
        assert abs(r2 - r1) <= allowed, (i, i1, i2)
        checked += 1
    assert checked > 5000


def test_brake_stops_the_arm_at_the_boards_acceleration(exe: Path, cfg: Cfg):
    u, ms = 10.0, 1000
    p = profile(exe, (u, ms), ("brake", 1500))
    a = u * cfg.spr
    v = a * ms * cfg.tick_s
    run_up = a * (ms * cfg.tick_s) ** 2 / 2
    braking = v * v / (2 * cfg.u_max * cfg.spr)  # decelerating at u_max
    assert p.rate_q == 0
    assert abs(p.steps - (run_up + braking)) <= 1.5
    t_stop = (ms * cfg.tick_s + v / (cfg.u_max * cfg.spr) + cfg.delay_s + cfg.tick_s) * cfg.f_cpu
    assert p.times[-1] <= t_stop  # at rest by then: no step after it


# -- the AVR build -----------------------------------------------------------------------

_FLASH = 256 * 1024 - 8 * 1024  # the ATmega2560's flash less the Mega's 8 KiB bootloader section
_RAM = 8 * 1024


@pytest.mark.parametrize("rate", [60, 1000])
def test_avr_build_fits_the_atmega2560(tmp_path: Path, rate: int):
    _need("make", "the firmware builds with make")
    _need("avr-gcc", "the AVR firmware needs avr-gcc and avr-libc (Debian: gcc-avr avr-libc)")
    size = _need("avr-size", "the size check needs avr-size (Debian: binutils-avr)")
    build = tmp_path / "avr"
    cmd = ["make", "-C", str(FW), f"BUILD={build}", f"RATE_HZ={rate}", "firmware"]
    if rate > 500:
        cmd.append("BAUD=1000000")  # docs/protocol.md's bandwidth rule: 1 kHz needs a faster link
    r = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"{' '.join(cmd)} failed:\n{r.stdout}\n{r.stderr}"
    assert "warning:" not in r.stderr, r.stderr  # -Wall -Wextra clean
    elf = build / "dmdl-rig.elf"
    assert elf.exists() and (build / "dmdl-rig.hex").exists()
    sections = {}
    for line in subprocess.run([size, "-A", str(elf)], capture_output=True, text=True, check=True).stdout.splitlines():
        m = re.match(r"^(\.\w+)\s+(\d+)\s+\d+", line)
        if m:
            sections[m.group(1)] = int(m.group(2))
    flash = sections[".text"] + sections.get(".data", 0)
    ram = sections.get(".data", 0) + sections.get(".bss", 0) + sections.get(".noinit", 0)
    assert flash < _FLASH
    assert ram < _RAM - 2048, "leave at least 2 KiB of the 8 KiB RAM for the stack"
    nm = shutil.which("avr-nm")
    if nm:
        symbols = subprocess.run([nm, str(elf)], capture_output=True, text=True, check=True).stdout
        assert not re.search(r"\b(malloc|free|printf)\b", symbols), "fixed buffers only: no malloc, no stdio"
        for vector in ("__vector_17", "__vector_18", "__vector_32", "__vector_1", "__vector_3",
                       "__vector_25", "__vector_26"):  # T1 COMPA/B, T3 COMPA, INT0, INT2, USART0 RX/UDRE
            assert re.search(rf"\b{vector}\b", symbols), vector
