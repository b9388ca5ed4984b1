"""The message codec of the rig protocol v1 (docs/protocol.md; the host's side: docs/rig.md).

Each message is a frozen dataclass with its type code in ``TYPE``; :func:`encode` turns a
message and a sequence number into a complete wire frame (COBS, CRC and delimiter included)
and :func:`decode` turns a frame body (type + seq + payload, as :class:`FrameDecoder` yields
it) back into ``(seq, message)``.  All integers and floats are little-endian; ``f32`` is IEEE
754 single precision, so a float goes through the wire rounded to 24 significant bits.

Host to device: HELLO 0x01, ARM 0x02, DISARM 0x03, COMMAND 0x04 (u: f32).
Device to host: INFO 0x81, SAMPLE 0x82, ACK 0x83, FAULT 0x84.
"""

from __future__ import annotations

__all__ = [
    "ProtocolError",
    "PROTO_VERSION",
    "HELLO",
    "ARM",
    "DISARM",
    "COMMAND",
    "INFO",
    "SAMPLE",
    "ACK",
    "FAULT",
    "TYPE_NAMES",
    "STATUS_ARMED",
    "STATUS_CLAMPED",
    "STATUS_WATCHDOG",
    "FAULT_WATCHDOG",
    "FAULT_LIMIT",
    "FAULT_FRAME_ERRORS",
    "FAULT_ESTOP",
    "FAULT_NAMES",
    "DEFAULT_WATCHDOG_MS",
    "MAX_NAME",
    "MAX_CHANNELS",
    "Message",
    "Hello",
    "Arm",
    "Disarm",
    "Command",
    "Info",
    "Sample",
    "Ack",
    "Fault",
    "encode",
    "encode_body",
    "decode",
    "SeqCounter",
    "seq_gap",
    "counts_to_angle",
    "angle_to_counts",
]

import math
import struct
from dataclasses import dataclass, field
from typing import ClassVar, Union

from dmdl.errors import DmdlError
from dmdl.io.framing import MAX_BODY, encode_frame

PROTO_VERSION = 1

# Message types (the tables "Host to device" and "Device to host").
HELLO = 0x01
ARM = 0x02
DISARM = 0x03
COMMAND = 0x04
INFO = 0x81
SAMPLE = 0x82
ACK = 0x83
FAULT = 0x84

TYPE_NAMES: dict[int, str] = {
    HELLO: "HELLO",
    ARM: "ARM",
    DISARM: "DISARM",
    COMMAND: "COMMAND",
    INFO: "INFO",
    SAMPLE: "SAMPLE",
    ACK: "ACK",
    FAULT: "FAULT",
}

# SAMPLE status bits.
STATUS_ARMED = 0x01
STATUS_CLAMPED = 0x02
STATUS_WATCHDOG = 0x04

# FAULT codes.
FAULT_WATCHDOG = 1
FAULT_LIMIT = 2
FAULT_FRAME_ERRORS = 3
FAULT_ESTOP = 4

FAULT_NAMES: dict[int, str] = {
    FAULT_WATCHDOG: "watchdog",
    FAULT_LIMIT: "limit",
    FAULT_FRAME_ERRORS: "host frame errors",
    FAULT_ESTOP: "e-stop",
}
_FAULT_TEXT: dict[int, str] = {
    FAULT_WATCHDOG: "armed and no valid COMMAND within the device's watchdog time; the device disarmed itself",
    FAULT_LIMIT: "motor angle or velocity outside the board's safe range; the device disarmed itself",
    FAULT_FRAME_ERRORS: "the device received bad frames from the host",
    FAULT_ESTOP: "the board's e-stop input is asserted; the device stopped the motor at once and disarmed itself",
}

DEFAULT_WATCHDOG_MS = 100
MAX_NAME = 16

_HDR = struct.Struct("<BH")  # type, seq
_F32 = struct.Struct("<f")
_U8 = struct.Struct("<B")
_FAULT = struct.Struct("<BB")
_INFO = struct.Struct("<BBBBHHf")  # proto, channels, adc_bits, flags, sample_rate_hz, watchdog_ms, u_max
_SAMPLE = struct.Struct("<IBff")  # device_time_us, status, motor_angle, motor_velocity

MAX_CHANNELS = (MAX_BODY - _HDR.size - _SAMPLE.size) // 2
"""Most raw-count channels a SAMPLE can carry within the 64-byte frame limit (23)."""

_F32_MAX = 3.4028234663852886e38


class ProtocolError(DmdlError, ValueError):
    """A frame body that is not a valid v1 message (unknown type, wrong payload length...)."""


def _check_uint(what: str, value: int, bits: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < (1 << bits):
        raise ProtocolError(f"{what}: expected an integer in 0..{(1 << bits) - 1} (u{bits}), got {value!r}")
    return value


def _check_f32(what: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ProtocolError(f"{what}: expected a real number (f32), got {value!r}") from None
    if not math.isfinite(v) or abs(v) > _F32_MAX:
        raise ProtocolError(f"{what}: expected a finite f32 (|x| <= 3.4e38), got {v}")
    return v


@dataclass(frozen=True)
class Hello:
    """HELLO (0x01): ask for INFO; the device then streams SAMPLEs at its rate."""

    TYPE: ClassVar[int] = HELLO

    def payload(self) -> bytes:
        return b""


@dataclass(frozen=True)
class Arm:
    """ARM (0x02): from the device's ACK(0x02) on, COMMAND drives the motor."""

    TYPE: ClassVar[int] = ARM

    def payload(self) -> bytes:
        return b""


@dataclass(frozen=True)
class Disarm:
    """DISARM (0x03): the motor is brought to rest and held; COMMAND is ignored."""

    TYPE: ClassVar[int] = DISARM

    def payload(self) -> bytes:
        return b""


@dataclass(frozen=True)
class Command:
    """COMMAND (0x04): the input ``u`` in plant units (motor acceleration, rad/s^2), f32.

    The device clamps it to ``u_max``; the host never sends ``|u| > u_max`` in the first place.
    A decoded command may carry a non-finite ``u`` (it came from the wire); encoding one refuses it.
    """

    u: float
    TYPE: ClassVar[int] = COMMAND

    def payload(self) -> bytes:
        return _F32.pack(_check_f32("COMMAND u", self.u))


@dataclass(frozen=True)
class Info:
    """INFO (0x81): the device's description, the answer to HELLO.

    ``proto`` (= 1), ``channels`` (number of raw-count channels in a SAMPLE: links 2, 3, ...),
    ``adc_bits`` (counts per turn = 2**adc_bits), ``flags`` (0), ``sample_rate_hz``,
    ``watchdog_ms`` (the device's COMMAND watchdog), ``u_max`` (the device's clamp), ``name``
    (0 to 16 ASCII characters).
    """

    proto: int
    channels: int
    adc_bits: int
    flags: int
    sample_rate_hz: int
    watchdog_ms: int
    u_max: float
    name: str = ""
    TYPE: ClassVar[int] = INFO

    def payload(self) -> bytes:
        try:
            name = self.name.encode("ascii")
        except (UnicodeEncodeError, AttributeError):
            raise ProtocolError(f"INFO name: expected ASCII text, got {self.name!r}") from None
        if len(name) > MAX_NAME:
            raise ProtocolError(f"INFO name: expected 0 to {MAX_NAME} ASCII bytes, got {len(name)}")
        return (
            _INFO.pack(
                _check_uint("INFO proto", self.proto, 8),
                _check_uint("INFO channels", self.channels, 8),
                _check_uint("INFO adc_bits", self.adc_bits, 8),
                _check_uint("INFO flags", self.flags, 8),
                _check_uint("INFO sample_rate_hz", self.sample_rate_hz, 16),
                _check_uint("INFO watchdog_ms", self.watchdog_ms, 16),
                _check_f32("INFO u_max", self.u_max),
            )
            + name
        )


@dataclass(frozen=True)
class Sample:
    """SAMPLE (0x82): one measurement, sent by the device as soon as it is taken.

    ``device_time_us`` (u32, the device's clock, wraps after about 71.6 minutes), ``status``
    (bit 0 armed, bit 1 last COMMAND clamped, bit 2 watchdog tripped since the last ARM),
    ``motor_angle`` (rad, theta1), ``motor_velocity`` (rad/s, theta1_dot) and the raw counts of
    the link channels: channel ``i`` measures link ``i + 2`` (see :func:`counts_to_angle`).
    """

    device_time_us: int
    status: int
    motor_angle: float
    motor_velocity: float
    counts: tuple[int, ...] = field(default=())
    TYPE: ClassVar[int] = SAMPLE

    @property
    def armed(self) -> bool:
        return bool(self.status & STATUS_ARMED)

    @property
    def clamped(self) -> bool:
        return bool(self.status & STATUS_CLAMPED)

    @property
    def watchdog_tripped(self) -> bool:
        return bool(self.status & STATUS_WATCHDOG)

    def payload(self) -> bytes:
        counts = tuple(self.counts)
        if len(counts) > MAX_CHANNELS:
            raise ProtocolError(f"SAMPLE counts: expected at most {MAX_CHANNELS} channels, got {len(counts)}")
        for i, c in enumerate(counts):
            _check_uint(f"SAMPLE count {i}", c, 16)
        # Motor angle and velocity may legitimately be NaN on a broken board; only the host
        # side refuses to send non-finite values, so these are packed as they are.
        t_us = _check_uint("SAMPLE device_time_us", self.device_time_us, 32)
        status = _check_uint("SAMPLE status", self.status, 8)
        try:
            head = _SAMPLE.pack(t_us, status, float(self.motor_angle), float(self.motor_velocity))
        except (OverflowError, TypeError, ValueError, struct.error):
            raise ProtocolError(
                f"SAMPLE motor angle/velocity: expected f32 numbers, got {self.motor_angle!r}, {self.motor_velocity!r}"
            ) from None
        return head + struct.pack(f"<{len(counts)}H", *counts)


@dataclass(frozen=True)
class Ack:
    """ACK (0x83): the device acknowledges a frame of type ``acked`` (ARM or DISARM)."""

    acked: int
    TYPE: ClassVar[int] = ACK

    @property
    def acked_name(self) -> str:
        return TYPE_NAMES.get(self.acked, f"0x{self.acked:02x}")

    def payload(self) -> bytes:
        return _U8.pack(_check_uint("ACK acked", self.acked, 8))


@dataclass(frozen=True)
class Fault:
    """FAULT (0x84): ``code`` 1 watchdog, 2 limit, 3 host frame errors, 4 e-stop; ``detail`` per code
    (for code 3 the count of bad frames since the last FAULT, saturating at 255)."""

    code: int
    detail: int = 0
    TYPE: ClassVar[int] = FAULT

    @property
    def name(self) -> str:
        """The fault's short name ("watchdog", "limit", "host frame errors", "unknown fault 7")."""
        return FAULT_NAMES.get(self.code, f"unknown fault {self.code}")

    def describe(self) -> str:
        """A sentence for logs and errors."""
        text = _FAULT_TEXT.get(self.code, "a fault code this host does not know (protocol v1 defines 1 to 4)")
        return f"FAULT {self.code} ({self.name}, detail {self.detail}): {text}"

    def payload(self) -> bytes:
        return _FAULT.pack(_check_uint("FAULT code", self.code, 8), _check_uint("FAULT detail", self.detail, 8))


Message = Union[Hello, Arm, Disarm, Command, Info, Sample, Ack, Fault]


def encode_body(msg: Message, seq: int) -> bytes:
    """The frame body (type + seq + payload) of ``msg``, without CRC and COBS."""
    _check_uint("seq", seq, 16)
    try:
        payload = msg.payload()
        tp = msg.TYPE
    except AttributeError:
        raise ProtocolError(f"expected a protocol message (Hello, Arm, ..., Fault), got {type(msg).__name__}") from None
    return _HDR.pack(tp, seq) + payload


def encode(msg: Message, seq: int) -> bytes:
    """The complete wire frame of ``msg`` with sequence number ``seq``: COBS + CRC + ``0x00``."""
    return encode_frame(encode_body(msg, seq))


def _expect_len(name: str, payload: bytes, n: int) -> None:
    if len(payload) != n:
        raise ProtocolError(f"{name}: expected a payload of {n} bytes, got {len(payload)}")


def decode(body: bytes) -> tuple[int, Message]:
    """``(seq, message)`` from a frame body (type + seq + payload, CRC already checked).

    Raises
    ------
    ProtocolError
        For a body shorter than 3 bytes, an unknown type or a payload of the wrong length.
    """
    body = bytes(body)
    if len(body) < _HDR.size:
        raise ProtocolError(f"frame body: expected at least {_HDR.size} bytes (type, seq), got {len(body)}")
    tp, seq = _HDR.unpack_from(body)
    payload = body[_HDR.size :]
    msg: Message
    if tp in (HELLO, ARM, DISARM):
        _expect_len(TYPE_NAMES[tp], payload, 0)
        empty: dict[int, type[Hello | Arm | Disarm]] = {HELLO: Hello, ARM: Arm, DISARM: Disarm}
        msg = empty[tp]()
    elif tp == COMMAND:
        _expect_len("COMMAND", payload, _F32.size)
        msg = Command(_F32.unpack(payload)[0])
    elif tp == INFO:
        if not _INFO.size <= len(payload) <= _INFO.size + MAX_NAME:
            raise ProtocolError(
                f"INFO: expected a payload of {_INFO.size} to {_INFO.size + MAX_NAME} bytes, got {len(payload)}"
            )
        proto, channels, adc_bits, flags, rate_hz, watchdog_ms, u_max = _INFO.unpack_from(payload)
        raw_name = payload[_INFO.size :]
        try:
            name = raw_name.decode("ascii")
        except UnicodeDecodeError:
            raise ProtocolError(f"INFO name: expected ASCII bytes, got {raw_name!r}") from None
        msg = Info(proto, channels, adc_bits, flags, rate_hz, watchdog_ms, u_max, name=name)
    elif tp == SAMPLE:
        extra = len(payload) - _SAMPLE.size
        if extra < 0 or extra % 2:
            raise ProtocolError(
                f"SAMPLE: expected a payload of {_SAMPLE.size} + 2 x channels bytes, got {len(payload)}"
            )
        t_us, status, angle, velocity = _SAMPLE.unpack_from(payload)
        counts = struct.unpack_from(f"<{extra // 2}H", payload, _SAMPLE.size)
        msg = Sample(t_us, status, angle, velocity, tuple(counts))
    elif tp == ACK:
        _expect_len("ACK", payload, _U8.size)
        msg = Ack(payload[0])
    elif tp == FAULT:
        _expect_len("FAULT", payload, _FAULT.size)
        msg = Fault(payload[0], payload[1])
    else:
        known = ", ".join(f"0x{k:02x} {v}" for k, v in TYPE_NAMES.items())
        raise ProtocolError(f"unknown message type 0x{tp:02x} (protocol v1 knows {known})")
    return seq, msg


class SeqCounter:
    """The per-direction sequence number: starts at ``start``, +1 per frame sent, wraps at 65536."""

    def __init__(self, start: int = 0) -> None:
        self._next = _check_uint("seq start", start, 16)

    @property
    def peek(self) -> int:
        """The number the next frame will carry."""
        return self._next

    def next(self) -> int:
        """The number for the frame about to be sent (then advance)."""
        n = self._next
        self._next = (n + 1) & 0xFFFF
        return n

    __next__ = next

    def __iter__(self) -> SeqCounter:
        return self


def seq_gap(previous: int, current: int) -> int:
    """Frames missing between two received sequence numbers, modulo 65536 (0 if consecutive)."""
    return (current - previous - 1) & 0xFFFF


def counts_to_angle(count: int | float, adc_bits: int) -> float:
    """A link angle (rad) from raw counts: ``2 pi count / 2**adc_bits`` (0 = up, pi = down)."""
    return 2.0 * math.pi * float(count) / float(1 << int(adc_bits))


def angle_to_counts(angle: float, adc_bits: int) -> int:
    """The raw count an ideal ``adc_bits`` encoder reads at ``angle`` (rounded, modulo one turn)."""
    full = 1 << int(adc_bits)
    return int(round(float(angle) / (2.0 * math.pi) * full)) % full
