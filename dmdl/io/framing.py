"""Framing of the rig protocol v1: COBS, CRC-16/CCITT-FALSE and a resynchronising decoder.

A frame on the wire is ``COBS(body + crc) + b"\\x00"`` where ``body`` is type (u8), seq (u16)
and the payload, and ``crc`` is the little-endian CRC-16/CCITT-FALSE of ``body``
(docs/protocol.md, "Framing" and "Frame layout").  Decoded frames
(body + crc) are at most :data:`MAX_FRAME` = 64 bytes.  Nothing here knows the message
types; :mod:`dmdl.io.protocol` does.

COBS (Cheshire & Baker, "Consistent Overhead Byte Stuffing", IEEE/ACM Trans. Networking 7(2),
1999) removes every zero byte from the data, so that ``0x00`` can delimit frames: a receiver
that loses bytes or sees garbage drops at most the frame it is in and resynchronises at the
next ``0x00``.
"""

from __future__ import annotations

__all__ = [
    "FramingError",
    "MAX_FRAME",
    "MIN_FRAME",
    "MAX_BODY",
    "MAX_ENCODED",
    "cobs_encode",
    "cobs_decode",
    "crc16",
    "encode_frame",
    "FrameDecoder",
]

import binascii
import struct

from dmdl.errors import DmdlError

MAX_FRAME = 64
"""Largest decoded frame (type + seq + payload + crc) in bytes."""

MIN_FRAME = 5
"""Smallest decoded frame: type (1) + seq (2) + crc (2), with an empty payload."""

MAX_BODY = MAX_FRAME - 2
"""Largest body (type + seq + payload) that :func:`encode_frame` accepts."""

MAX_ENCODED = MAX_FRAME + (MAX_FRAME + 253) // 254
"""Largest COBS encoding of a legal frame (without the delimiter): one code byte per 254 data bytes."""

_CRC = struct.Struct("<H")


class FramingError(DmdlError, ValueError):
    """Bytes that are not a valid COBS encoding or frame (what was expected and what came)."""


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode ``data``: the result contains no ``0x00`` and is ``len(data) + 1`` bytes
    for frames shorter than 254 bytes (one code byte per started block of 254 non-zero bytes).

    The delimiter is *not* appended (see :func:`encode_frame`).
    """
    data = bytes(data)
    out = bytearray(b"\x00")  # placeholder for the first code byte
    code_at: int | None = 0
    code = 1
    n = len(data)
    for i, byte in enumerate(data):
        if byte == 0:
            out[code_at] = code  # type: ignore[index]
            code_at, code = len(out), 1
            out.append(0)
        else:
            out.append(byte)
            code += 1
            if code == 0xFF:
                # A full block of 254 non-zero bytes implies no zero after it; open a new
                # block only if data follows (the canonical form: 254 non-zero bytes encode
                # as 0xFF + data, with no trailing 0x01).
                out[code_at] = code  # type: ignore[index]
                code = 1
                if i + 1 < n:
                    code_at = len(out)
                    out.append(0)
                else:
                    code_at = None
    if code_at is not None:
        out[code_at] = code
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Decode one COBS frame (without its ``0x00`` delimiter).

    Raises
    ------
    FramingError
        If ``data`` is empty, contains ``0x00``, or a code byte points past its end.
    """
    data = bytes(data)
    if not data:
        raise FramingError("COBS: expected at least one code byte, got an empty frame")
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise FramingError(f"COBS: expected no zero byte inside a frame, got 0x00 at offset {i}")
        end = i + code
        if end > n:
            raise FramingError(
                f"COBS: code 0x{code:02x} at offset {i} points past the end: expected {code - 1} data bytes, "
                f"only {n - i - 1} remain"
            )
        block = data[i + 1 : end]
        if 0 in block:
            raise FramingError(f"COBS: expected no zero byte inside a frame, got 0x00 at offset {i + 1 + block.index(0)}")
        out += block
        i = end
        # A code < 0xFF stands for its block followed by a zero, except at the very end.
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data``: poly 0x1021, init 0xFFFF, no reflection, xorout 0.

    Its check value is ``crc16(b"123456789") == 0x29B1``.
    """
    return binascii.crc_hqx(bytes(data), 0xFFFF)


def encode_frame(body: bytes) -> bytes:
    """The wire bytes of one frame: ``COBS(body + crc16(body) as u16 LE) + b"\\x00"``.

    ``body`` is type + seq + payload, 3 to :data:`MAX_BODY` bytes.
    """
    body = bytes(body)
    if not 3 <= len(body) <= MAX_BODY:
        raise FramingError(
            f"frame body: expected 3 to {MAX_BODY} bytes (type, seq, payload), got {len(body)}"
        )
    return cobs_encode(body + _CRC.pack(crc16(body))) + b"\x00"


class FrameDecoder:
    """Incremental frame decoder: bytes in, CRC-checked frame bodies out.

    :meth:`feed` accepts any chunking of the byte stream and returns the bodies (type + seq +
    payload, the CRC removed) of the good frames completed by the chunk.  A bad frame (COBS
    error, decoded length outside 5..64 bytes, CRC mismatch) is dropped and counted, and
    decoding resumes after the next ``0x00``.  Empty frames (``0x00 0x00``, idle delimiters a
    sender may use to flush a receiver) are ignored and not counted.

    Attributes
    ----------
    frames_ok, crc_errors, cobs_errors, length_errors : int
        Counts of good frames and of each kind of bad frame.
    bytes_dropped : int
        Bytes of bad frames, delimiters included.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._overflow = False
        self.frames_ok = 0
        self.crc_errors = 0
        self.cobs_errors = 0
        self.length_errors = 0
        self.bytes_dropped = 0

    @property
    def errors(self) -> int:
        """All bad frames: CRC, COBS and length errors."""
        return self.crc_errors + self.cobs_errors + self.length_errors

    def stats(self) -> dict[str, int]:
        """The counters as a dict."""
        return {
            "frames_ok": self.frames_ok,
            "crc_errors": self.crc_errors,
            "cobs_errors": self.cobs_errors,
            "length_errors": self.length_errors,
            "bytes_dropped": self.bytes_dropped,
        }

    def reset(self) -> None:
        """Forget a partial frame (the counters are kept)."""
        self._buf.clear()
        self._overflow = False

    def feed(self, data: bytes) -> list[bytes]:
        """Consume ``data``; return the bodies of the good frames it completed, in order."""
        out: list[bytes] = []
        start = 0
        data = bytes(data)
        while True:
            z = data.find(b"\x00", start)
            if z < 0:
                self._append(data[start:])
                return out
            self._append(data[start:z])
            body = self._finish()
            if body is not None:
                out.append(body)
            start = z + 1

    def _append(self, chunk: bytes) -> None:
        if self._overflow:
            # Already too long: count, do not buffer (a missing delimiter must not grow memory).
            self.bytes_dropped += len(chunk)
            return
        self._buf += chunk
        if len(self._buf) > MAX_ENCODED:
            self._overflow = True
            self.bytes_dropped += len(self._buf)
            self._buf.clear()

    def _finish(self) -> bytes | None:
        raw = bytes(self._buf)
        overflow = self._overflow
        self.reset()
        if overflow:
            self.length_errors += 1
            self.bytes_dropped += 1
            return None
        if not raw:
            return None
        try:
            frame = cobs_decode(raw)
        except FramingError:
            self.cobs_errors += 1
            self.bytes_dropped += len(raw) + 1
            return None
        if not MIN_FRAME <= len(frame) <= MAX_FRAME:
            self.length_errors += 1
            self.bytes_dropped += len(raw) + 1
            return None
        body, (crc,) = frame[:-2], _CRC.unpack(frame[-2:])
        if crc16(body) != crc:
            self.crc_errors += 1
            self.bytes_dropped += len(raw) + 1
            return None
        self.frames_ok += 1
        return body
