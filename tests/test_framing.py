"""Framing of the rig protocol v1: COBS, CRC-16/CCITT-FALSE, the resynchronising decoder.

Reference values: the COBS examples of Wikipedia's "Consistent Overhead Byte Stuffing" article
(after Cheshire & Baker 1999), and the catalogue check value of CRC-16/CCITT-FALSE
(Greg Cook's CRC catalogue: check("123456789") = 0x29B1).
"""

from __future__ import annotations

import binascii
import random
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dmdl.errors import DmdlError
from dmdl.io.framing import (
    MAX_BODY,
    MAX_FRAME,
    FrameDecoder,
    FramingError,
    cobs_decode,
    cobs_encode,
    crc16,
    encode_frame,
)

# Wikipedia's examples: data -> encoding (without the 0x00 delimiter).
R = bytes(range(256))
WIKIPEDIA = [
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x00\x11\x00", b"\x01\x02\x11\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (R[1:255], b"\xff" + R[1:255]),  # 01 02 ... FE
    (R[0:255], b"\x01\xff" + R[1:255]),  # 00 01 ... FE
    (R[1:256], b"\xff" + R[1:255] + b"\x02\xff"),  # 01 02 ... FF
    (R[2:256] + b"\x00", b"\xff" + R[2:256] + b"\x01\x01"),  # 02 ... FF 00
    (R[3:256] + b"\x00\x01", b"\xfe" + R[3:256] + b"\x02\x01"),  # 03 ... FF 00 01
]


@pytest.mark.parametrize("data,encoded", WIKIPEDIA, ids=[f"wikipedia-{i + 1}" for i in range(len(WIKIPEDIA))])
def test_cobs_known_vectors(data, encoded):
    assert cobs_encode(data) == encoded
    assert cobs_decode(encoded) == data


def test_cobs_empty_data_is_one_code_byte():
    assert cobs_encode(b"") == b"\x01"
    assert cobs_decode(b"\x01") == b""


@given(st.binary(max_size=700))
def test_cobs_round_trip_and_no_zero(data):
    enc = cobs_encode(data)
    assert 0 not in enc
    # Overhead: at most one byte per started block of 254 bytes (Cheshire & Baker), at least one.
    assert len(data) + 1 <= len(enc) <= len(data) + 1 + len(data) // 254
    assert cobs_decode(enc) == data


@pytest.mark.parametrize(
    "bad,why",
    [
        (b"", "empty"),
        (b"\x03\x11", "past"),  # code 3 needs 2 data bytes, 1 remains
        (b"\x02\x00", "zero"),  # a zero inside a frame
        (b"\x00", "zero"),
        (b"\x05\x11\x22\x33", "past"),
    ],
)
def test_cobs_malformed_raises_framing_error(bad, why):
    with pytest.raises(FramingError, match=why) as e:
        cobs_decode(bad)
    assert isinstance(e.value, DmdlError) and isinstance(e.value, ValueError)


def test_crc16_ccitt_false_check_value():
    # The catalogue's check value, and the parameters by a bitwise reference implementation.
    assert crc16(b"123456789") == 0x29B1

    def reference(data: bytes) -> int:
        crc = 0xFFFF
        for byte in data:
            crc ^= byte << 8
            for _ in range(8):
                crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
                crc &= 0xFFFF
        return crc

    rng = random.Random(1)
    for n in (0, 1, 5, 62):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert crc16(data) == reference(data)


def test_encode_frame_layout():
    body = bytes([0x82, 0x34, 0x12, 0x00, 0x7F])
    crc = binascii.crc_hqx(body, 0xFFFF)
    frame = encode_frame(body)
    assert frame[-1] == 0 and 0 not in frame[:-1]
    decoded = cobs_decode(frame[:-1])
    assert decoded == body + struct.pack("<H", crc)  # CRC little-endian after the body


@pytest.mark.parametrize("n", [0, 2, MAX_BODY + 1])
def test_encode_frame_rejects_bad_length(n):
    with pytest.raises(FramingError, match="expected 3 to 62 bytes"):
        encode_frame(b"\x01" * n)


def test_decoder_any_chunking():
    bodies = [bytes([0x82, i, 0]) + bytes(range(1, i + 1)) for i in range(0, 40, 7)]
    stream = b"".join(encode_frame(b) for b in bodies)
    for size in (1, 2, 3, 7, len(stream)):
        dec = FrameDecoder()
        out = []
        for k in range(0, len(stream), size):
            out += dec.feed(stream[k : k + size])
        assert out == bodies
        assert dec.frames_ok == len(bodies) and dec.errors == 0 and dec.bytes_dropped == 0


def test_decoder_counts_each_kind_of_error_and_resynchronises():
    good = bytes([0x83, 1, 0, 0x02])
    frame = encode_frame(good)
    # CRC mismatch: flip one bit of the decoded frame, re-encode (valid COBS, wrong CRC).
    raw = bytearray(cobs_decode(frame[:-1]))
    raw[3] ^= 0x10
    crc_bad = cobs_encode(bytes(raw)) + b"\x00"
    cobs_bad = b"\x05\x11\x22\x00"  # code 5 promises 4 bytes, 2 come before the delimiter
    short = cobs_encode(b"\x01\x02\x03\x04") + b"\x00"  # 4 < 5 bytes: no room for type+seq+crc
    long_ = cobs_encode(b"\x01" * (MAX_FRAME + 1)) + b"\x00"  # 65 > 64 decoded bytes
    dec = FrameDecoder()
    out = dec.feed(b"\x00\x00" + crc_bad + frame + cobs_bad + frame + short + long_ + frame)
    assert out == [good, good, good]
    assert (dec.frames_ok, dec.crc_errors, dec.cobs_errors, dec.length_errors) == (3, 1, 1, 2)
    assert dec.bytes_dropped == len(crc_bad) + len(cobs_bad) + len(short) + len(long_)


def test_decoder_bounded_memory_without_delimiter():
    dec = FrameDecoder()
    assert dec.feed(b"\x01" * 10_000) == []
    assert len(dec._buf) == 0  # the overflow is counted, not buffered
    frame = encode_frame(b"\x84\x00\x00\x01\x00")
    assert dec.feed(b"\x00" + frame) == [b"\x84\x00\x00\x01\x00"]
    assert dec.length_errors == 1 and dec.bytes_dropped == 10_001


bodies_st = st.lists(st.binary(min_size=3, max_size=MAX_BODY), min_size=1, max_size=12)


# derandomize: a damaged frame passes CRC-16 with probability 2**-16; a fixed example set keeps
# that from ever turning into a flaky failure (single-bit errors, always caught, are tested below).
@settings(max_examples=200, deadline=None, derandomize=True)
@given(bodies_st, st.randoms(use_true_random=False))
def test_decoder_never_yields_a_wrong_frame(bodies, rnd):
    """Random frames, then a stream with random drops, flips and garbage, in random chunks: every
    frame that comes out is one that went in, in order; the damaged ones are dropped."""
    frames = [encode_frame(b) for b in bodies]
    stream = bytearray()
    damaged: set[int] = set()
    swallows_next: set[int] = set()
    for i, f in enumerate(frames):
        f = bytearray(f)
        action = rnd.choice(["keep", "keep", "drop", "flip", "garbage", "cut"])
        if action == "drop" and len(f) > 1:
            del f[rnd.randrange(len(f) - 1)]
            damaged.add(i)
        elif action == "flip":
            k = rnd.randrange(len(f) - 1)
            f[k] ^= 1 << rnd.randrange(8)
            damaged.add(i)
        elif action == "garbage":
            # Noise before the frame merges with it (unless it happens to end in 0x00).
            stream += bytes(rnd.randrange(256) for _ in range(rnd.randrange(1, 20)))
            damaged.add(i)
        elif action == "cut":
            f = f[: rnd.randrange(len(f) - 1)]  # lose the tail and the delimiter
            damaged.add(i)
            swallows_next.add(i)
        stream += f
    stream += b"\x00"  # end the last partial frame, as the next frame's delimiter would
    dec = FrameDecoder()
    out: list[bytes] = []
    k = 0
    while k < len(stream):
        n = rnd.randrange(1, 30)
        out += dec.feed(bytes(stream[k : k + n]))
        k += n
    # `out` is a subsequence of `bodies`, and contains every undamaged frame that was not merged
    # into a damaged neighbour (a frame cut before its delimiter swallows the next one).
    it = iter(bodies)
    assert all(any(o == b for b in it) for o in out)
    assert dec.frames_ok == len(out)
    intact = [b for i, b in enumerate(bodies) if i not in damaged and (i - 1) not in swallows_next]
    for b in intact:
        assert b in out


@settings(max_examples=100, deadline=None)
@given(bodies_st, st.randoms(use_true_random=False))
def test_single_bit_errors_are_all_counted_as_crc_errors(bodies, rnd):
    """A single-bit error in body or CRC is always detected by CRC-16 (Hamming distance >= 2):
    re-encoded with valid COBS, each such frame adds exactly one to crc_errors."""
    stream = bytearray()
    flipped = 0
    expected = []
    for b in bodies:
        raw = bytearray(b + struct.pack("<H", binascii.crc_hqx(b, 0xFFFF)))
        if rnd.random() < 0.5:
            bit = rnd.randrange(8 * len(raw))
            raw[bit // 8] ^= 1 << (bit % 8)
            flipped += 1
        else:
            expected.append(b)
        stream += cobs_encode(bytes(raw)) + b"\x00"
    dec = FrameDecoder()
    assert dec.feed(bytes(stream)) == expected
    assert dec.crc_errors == flipped
    assert dec.cobs_errors == dec.length_errors == 0
