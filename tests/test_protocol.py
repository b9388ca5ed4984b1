"""The rig protocol v1 codec: every message against the byte layout of the tables in
docs/protocol.md ("Host to device", "Device to host"), assembled by hand with
struct; type codes, status bits, fault names, sequence numbers, counts to angle.
"""

from __future__ import annotations

import binascii
import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from dmdl.errors import DmdlError
from dmdl.io.framing import FrameDecoder, cobs_encode
from dmdl.io.protocol import (
    Ack,
    Arm,
    Command,
    Disarm,
    Fault,
    Hello,
    Info,
    ProtocolError,
    Sample,
    SeqCounter,
    angle_to_counts,
    counts_to_angle,
    decode,
    encode,
    seq_gap,
)


def wire(body: bytes) -> bytes:
    """The frame as the document defines it: COBS(body + CRC16 LE) + 0x00."""
    return cobs_encode(body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))) + b"\x00"


f32 = lambda x: struct.unpack("<f", struct.pack("<f", x))[0]  # noqa: E731 - rounding as on the wire

# (message, seq, hand-assembled body: type u8, seq u16 LE, payload per the tables)
CASES = [
    (Hello(), 0, bytes([0x01, 0x00, 0x00])),
    (Arm(), 1, bytes([0x02, 0x01, 0x00])),
    (Disarm(), 0x1234, bytes([0x03, 0x34, 0x12])),
    (Command(-12.5), 0xFFFF, bytes([0x04, 0xFF, 0xFF]) + struct.pack("<f", -12.5)),
    (
        Info(1, 2, 12, 0, 50, 100, 20.0, "teensy-dp"),
        7,
        bytes([0x81, 7, 0, 1, 2, 12, 0]) + struct.pack("<H", 50) + struct.pack("<H", 100) + struct.pack("<f", 20.0) + b"teensy-dp",
    ),
    (Info(1, 1, 16, 0, 1000, 250, 5.0, ""), 8, bytes([0x81, 8, 0, 1, 1, 16, 0, 0xE8, 0x03, 0xFA, 0x00]) + struct.pack("<f", 5.0)),
    (
        Sample(0xDEADBEEF, 0b101, f32(0.25), f32(-3.0), (0x0800, 0x0FFF)),
        0x0102,
        bytes([0x82, 0x02, 0x01, 0xEF, 0xBE, 0xAD, 0xDE, 0x05])
        + struct.pack("<f", 0.25)
        + struct.pack("<f", -3.0)
        + bytes([0x00, 0x08, 0xFF, 0x0F]),
    ),
    (Sample(5, 0, 0.0, 0.0, ()), 3, bytes([0x82, 3, 0, 5, 0, 0, 0, 0]) + bytes(8)),
    (Ack(0x02), 9, bytes([0x83, 9, 0, 0x02])),
    (Fault(3, 255), 10, bytes([0x84, 10, 0, 3, 255])),
]


@pytest.mark.parametrize("msg,seq,body", CASES, ids=[f"{type(c[0]).__name__}-{i}" for i, c in enumerate(CASES)])
def test_exact_byte_layout(msg, seq, body):
    assert encode(msg, seq) == wire(body)
    assert decode(body) == (seq, msg)
    # and through the frame decoder, as a receiver sees it
    assert FrameDecoder().feed(wire(body)) == [body]


def test_name_max_16_ascii():
    body = bytes([0x81, 0, 0, 1, 1, 12, 0, 50, 0, 100, 0]) + struct.pack("<f", 1.0) + b"A" * 16
    assert decode(body)[1].name == "A" * 16
    with pytest.raises(ProtocolError, match="INFO: expected a payload of 12 to 28 bytes, got 29"):
        decode(body + b"A")
    with pytest.raises(ProtocolError, match="0 to 16 ASCII"):
        encode(Info(1, 1, 12, 0, 50, 100, 1.0, "B" * 17), 0)
    with pytest.raises(ProtocolError, match="ASCII"):
        encode(Info(1, 1, 12, 0, 50, 100, 1.0, "pendule-été"), 0)
    with pytest.raises(ProtocolError, match="ASCII"):
        decode(body[:-1] + b"\xe9")


def test_sample_status_bits():
    s = Sample(0, 0b001, 0.0, 0.0, ())
    assert (s.armed, s.clamped, s.watchdog_tripped) == (True, False, False)
    s = Sample(0, 0b110, 0.0, 0.0, ())
    assert (s.armed, s.clamped, s.watchdog_tripped) == (False, True, True)


def test_fault_names():
    assert Fault(1, 0).name == "watchdog"
    assert Fault(2, 0).name == "limit"
    assert Fault(3, 4).name == "host frame errors"
    assert "unknown" in Fault(9, 0).name
    assert "limit" in Fault(2, 0).describe() and "disarmed itself" in Fault(2, 0).describe()


@pytest.mark.parametrize(
    "body,match",
    [
        (b"\x01\x00", "at least 3 bytes"),
        (b"\x05\x00\x00", "unknown message type 0x05"),
        (b"\x80\x00\x00", "unknown message type 0x80"),
        (b"\x01\x00\x00\x00", "HELLO: expected a payload of 0 bytes, got 1"),
        (b"\x02\x00\x00\x00", "ARM: expected a payload of 0 bytes"),
        (b"\x03\x00\x00\x00\x00", "DISARM: expected a payload of 0 bytes, got 2"),
        (b"\x04\x00\x00\x00\x00\x80", "COMMAND: expected a payload of 4 bytes, got 3"),
        (b"\x81\x00\x00" + bytes(11), "INFO: expected a payload of 12 to 28 bytes, got 11"),
        (b"\x82\x00\x00" + bytes(12), "SAMPLE: expected a payload of 13 \\+ 2 x channels bytes, got 12"),
        (b"\x82\x00\x00" + bytes(14), "SAMPLE: expected a payload of 13 \\+ 2 x channels bytes, got 14"),
        (b"\x83\x00\x00", "ACK: expected a payload of 1 bytes, got 0"),
        (b"\x84\x00\x00\x01", "FAULT: expected a payload of 2 bytes, got 1"),
    ],
)
def test_decode_errors(body, match):
    with pytest.raises(ProtocolError, match=match) as e:
        decode(body)
    assert isinstance(e.value, DmdlError) and isinstance(e.value, ValueError)


@pytest.mark.parametrize(
    "msg,seq,match",
    [
        (Command(math.nan), 0, "finite f32"),
        (Command(math.inf), 0, "finite f32"),
        (Command(1e39), 0, "finite f32"),
        (Hello(), 65536, "seq: expected an integer in 0..65535"),
        (Hello(), -1, "seq"),
        (Ack(256), 0, "ACK acked"),
        (Sample(2**32, 0, 0.0, 0.0, ()), 0, "device_time_us"),
        (Sample(0, 0, 0.0, 0.0, (65536,)), 0, "SAMPLE count 0"),
        (Sample(0, 0, 0.0, 0.0, (0,) * 24), 0, "at most 23 channels"),
        (Info(1, 1, 12, 0, 70000, 100, 1.0, ""), 0, "sample_rate_hz"),
    ],
)
def test_encode_errors(msg, seq, match):
    with pytest.raises(ProtocolError, match=match):
        encode(msg, seq)


def test_largest_sample_fits_in_64_bytes():
    # 23 channels: 3 + 13 + 46 + 2 (crc) = 64 decoded bytes, the frame limit.
    msg = Sample(1, 1, 0.0, 0.0, tuple(range(23)))
    frame = encode(msg, 1)
    out = FrameDecoder().feed(frame)
    assert len(out) == 1 and len(out[0]) + 2 == 64
    assert decode(out[0]) == (1, msg)


def test_command_decode_keeps_what_came():
    # A device must see a NaN command for what it is (an invalid COMMAND), not a crash.
    seq, msg = decode(b"\x04\x00\x00" + struct.pack("<f", math.nan))
    assert isinstance(msg, Command) and math.isnan(msg.u)


@given(st.floats(width=32, allow_nan=False, allow_infinity=False), st.integers(0, 65535))
def test_command_round_trip_f32(u, seq):
    body = FrameDecoder().feed(encode(Command(u), seq))[0]
    assert decode(body) == (seq, Command(u))


def test_seq_counter_wraps_at_65536():
    c = SeqCounter(65534)
    assert [c.next() for _ in range(4)] == [65534, 65535, 0, 1]
    assert c.peek == 2
    assert seq_gap(65535, 0) == 0
    assert seq_gap(65534, 1) == 2
    assert seq_gap(10, 11) == 0


def test_counts_to_angle():
    # angle = 2 pi count / 2^adc_bits: 12 bits, 2048 counts is half a turn (down), 1024 a quarter.
    assert counts_to_angle(2048, 12) == pytest.approx(math.pi, abs=1e-15)
    assert counts_to_angle(1024, 12) == pytest.approx(math.pi / 2, abs=1e-15)
    assert counts_to_angle(0, 12) == 0.0
    assert counts_to_angle(4095, 12) == pytest.approx(2 * math.pi * 4095 / 4096, abs=1e-15)
    assert counts_to_angle(1 << 15, 16) == pytest.approx(math.pi, abs=1e-15)
    assert angle_to_counts(math.pi, 12) == 2048
    assert angle_to_counts(-math.pi / 2, 12) == 3072
