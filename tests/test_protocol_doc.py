"""docs/protocol.md against the code: every worked frame, the payload tables, the CRC check
value, the COBS pairs and the C reference implementations.

The worked frames are blocks of the form::

    #2  device -> host  INFO seq=0 proto=1 ... name="dmdl-emu"
        frame  81 00 00 ...          (the decoded frame: type, seq, payload, crc)
        wire   02 81 01 ... 00       (COBS + the 0x00 delimiter)

Each is decoded with :mod:`dmdl.io.framing` / :mod:`dmdl.io.protocol` and compared with the
fields of its header line, and the message of the header line is encoded and compared with the
bytes, so a wrong byte, field or offset in the document fails here.
"""

from __future__ import annotations

import itertools
import math
import random
import re
import shutil
import struct
import subprocess
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import pytest

from dmdl.io.framing import FrameDecoder, cobs_decode, cobs_encode, crc16
from dmdl.io.protocol import (
    TYPE_NAMES,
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
    encode_body,
)

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"
TEXT = DOC.read_text(encoding="utf-8")

CLASSES: dict[str, type] = {
    "HELLO": Hello,
    "ARM": Arm,
    "DISARM": Disarm,
    "COMMAND": Command,
    "INFO": Info,
    "SAMPLE": Sample,
    "ACK": Ack,
    "FAULT": Fault,
}

_HEADER = re.compile(r"^#(\d+)\s+(host -> device|device -> host)\s+([A-Z]+)\s+seq=(\d+)(.*)$")
_FIELD = re.compile(r'(\w+)=("[^"]*"|\[[^\]]*\]|\S+)')
_HEX = re.compile(r"^\s+(frame|wire)\s+((?:[0-9a-fA-F]{2}\s*)+)$")


@dataclass
class Example:
    number: int
    direction: str
    name: str
    seq: int
    values: dict[str, Any]
    frame: bytes
    wire: bytes
    section: str


def _value(text: str) -> Any:
    if text.startswith('"'):
        return text[1:-1]
    if text.startswith("["):
        inner = text[1:-1].strip()
        return tuple(int(v, 0) for v in inner.split(",")) if inner else ()
    if re.fullmatch(r"[+-]?(0x[0-9a-fA-F]+|\d+)", text):
        return int(text, 0)
    return float(text)


def _examples() -> list[Example]:
    out: list[Example] = []
    section = ""
    lines = TEXT.splitlines()
    for i, line in enumerate(lines):
        if line.startswith("## "):
            section = line[3:].strip()
        m = _HEADER.match(line)
        if not m:
            continue
        hexes: dict[str, bytes] = {}
        for follow in lines[i + 1 : i + 3]:
            h = _HEX.match(follow)
            assert h, f"example #{m.group(1)}: expected 'frame' and 'wire' lines, got {follow!r}"
            hexes[h.group(1)] = bytes.fromhex(h.group(2))
        values = {k: _value(v) for k, v in _FIELD.findall(m.group(5))}
        out.append(
            Example(int(m.group(1)), m.group(2), m.group(3), int(m.group(4)), values,
                    hexes["frame"], hexes["wire"], section)
        )
    return out


EXAMPLES = _examples()


def _message(ex: Example) -> Any:
    cls = CLASSES[ex.name]
    names = {f.name for f in fields(cls)}
    assert set(ex.values) == names, f"#{ex.number} {ex.name}: fields {sorted(ex.values)}, expected {sorted(names)}"
    return cls(**ex.values)


def _f32(x: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


def test_the_document_has_worked_frames_of_every_message_type():
    assert len(EXAMPLES) >= 10
    numbers = [ex.number for ex in EXAMPLES]
    assert len(set(numbers)) == len(numbers), "example numbers must be unique"
    assert {ex.name for ex in EXAMPLES} == set(TYPE_NAMES.values())


@pytest.mark.parametrize("ex", EXAMPLES, ids=lambda ex: f"#{ex.number}-{ex.name}")
def test_worked_frame_decodes_to_its_fields(ex: Example):
    # the wire bytes: COBS of the frame, one delimiter, no other zero
    assert ex.wire.endswith(b"\x00") and b"\x00" not in ex.wire[:-1]
    assert cobs_decode(ex.wire[:-1]) == ex.frame
    assert 5 <= len(ex.frame) <= 64
    body, crc = ex.frame[:-2], int.from_bytes(ex.frame[-2:], "little")
    assert crc16(body) == crc
    assert FrameDecoder().feed(ex.wire) == [body]
    seq, msg = decode(body)
    assert seq == ex.seq
    assert type(msg) is CLASSES[ex.name] and msg.TYPE == ex.frame[0]
    host_to_device = ex.direction == "host -> device"
    assert (msg.TYPE < 0x80) == host_to_device
    for name, want in ex.values.items():
        got = getattr(msg, name)
        if isinstance(want, float):
            assert got == _f32(want), f"#{ex.number} {name}: decoded {got}, the document says {want}"
        else:
            assert got == want, f"#{ex.number} {name}: decoded {got!r}, the document says {want!r}"


@pytest.mark.parametrize("ex", EXAMPLES, ids=lambda ex: f"#{ex.number}-{ex.name}")
def test_worked_frame_is_what_the_encoder_sends(ex: Example):
    msg = _message(ex)
    assert encode(msg, ex.seq) == ex.wire
    body = encode_body(msg, ex.seq)
    assert body + crc16(body).to_bytes(2, "little") == ex.frame


def test_complete_exchange_numbers_each_direction_by_one():
    exchange = [ex for ex in EXAMPLES if ex.section == "A complete exchange"]
    assert [ex.name for ex in exchange][:4] == ["HELLO", "INFO", "SAMPLE", "ARM"]
    assert {"COMMAND", "DISARM", "ACK"} <= {ex.name for ex in exchange}
    for direction in ("host -> device", "device -> host"):
        seqs = [ex.seq for ex in exchange if ex.direction == direction]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), (direction, seqs)
    # the device's clock steps by one period of INFO's rate
    info = next(ex for ex in exchange if ex.name == "INFO")
    times = [ex.values["device_time_us"] for ex in exchange if ex.name == "SAMPLE"]
    period_us = 10**6 // info.values["sample_rate_hz"]
    assert all(b - a == period_us for a, b in itertools.pairwise(times))


def test_crc_check_value_of_the_document():
    m = re.search(r"`123456789`[^\n]*?`0x([0-9A-Fa-f]{4})`", TEXT)
    assert m, "the CRC table must state the check value of ASCII 123456789"
    assert int(m.group(1), 16) == crc16(b"123456789") == 0x29B1
    # the parameters stated beside it are the ones crc16 implements (checked bit by bit)
    assert "`0x1021`" in TEXT and "`0xFFFF`" in TEXT

    def crc_bitwise(data: bytes) -> int:
        crc = 0xFFFF
        for byte in data:
            crc ^= byte << 8
            for _ in range(8):
                crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
        return crc

    rng = random.Random(5)
    for n in (0, 1, 2, 9, 31, 64):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert crc_bitwise(data) == crc16(data)


def test_cobs_pairs_of_the_document():
    pairs = re.findall(r"COBS\(([0-9a-f ]+)\) = ([0-9a-f ]+)", TEXT)
    assert len(pairs) >= 3
    for data, enc in pairs:
        assert cobs_encode(bytes.fromhex(data)).hex(" ") == enc.strip()
        assert cobs_decode(bytes.fromhex(enc)) == bytes.fromhex(data)


# -- the payload tables: offsets and types against the codec ----------------------------------

_SIZES = {"u8": "<B", "u16": "<H", "u32": "<I", "f32": "<f"}

#: a message with a distinct value in every field, per payload table
_PROBES = {
    "INFO": Info(proto=1, channels=2, adc_bits=12, flags=0, sample_rate_hz=200, watchdog_ms=150,
                 u_max=17.5, name="bench-rig"),
    "SAMPLE": Sample(device_time_us=123456789, status=0x05, motor_angle=-1.25, motor_velocity=3.5,
                     counts=(1000, 3000)),
    "COMMAND": Command(u=-7.25),
    "ACK": Ack(acked=0x03),
    "FAULT": Fault(code=2, detail=1),
}


def _payload_table(name: str) -> list[tuple[str, str, str]]:
    """Rows (offset, field, type) of the table after "NAME's payload"."""
    start = TEXT.index(f"{name}'s payload")
    rows = []
    started = False
    for line in TEXT[start:].splitlines()[1:]:
        if line.startswith("|"):
            started = True
            cells = [c.strip() for c in line.strip("|").split("|")]
            if cells[0] in ("offset", "---"):
                continue
            rows.append((cells[0], cells[1].strip("`"), cells[2]))
        elif started:
            break
    assert rows, f"no payload table for {name}"
    return rows


@pytest.mark.parametrize("name", sorted(_PROBES))
def test_payload_tables_match_the_codec(name: str):
    msg = _PROBES[name]
    payload = msg.payload()
    rows = _payload_table(name)
    seen = set()
    for offset, field, typ in rows:
        if field.startswith("counts"):
            # "13 + 2i": channel i at that offset, one u16 each
            base = int(offset.split("+")[0])
            assert typ == "u16"
            for i, want in enumerate(msg.counts):
                (got,) = struct.unpack_from("<H", payload, base + 2 * i)
                assert got == want
            assert len(payload) == base + 2 * len(msg.counts)
            seen.add("counts")
            continue
        off = int(offset)
        want = getattr(msg, field)
        if field == "name":
            assert payload[off:].decode("ascii") == want
        else:
            (got,) = struct.unpack_from(_SIZES[typ], payload, off)
            assert got == (_f32(want) if typ == "f32" else want), (name, field)
        seen.add(field)
    assert seen == {f.name for f in fields(type(msg))}, f"{name}: the table misses a field"


def test_stated_wire_sizes():
    assert "`20 + 2 x channels`" in TEXT and "a COMMAND 11" in TEXT
    for n in range(24):
        assert len(encode(Sample(0, 0, 0.0, 0.0, (0,) * n), 0)) == 20 + 2 * n
    assert len(encode(Command(1.0), 0)) == 11
    # INFO's payload is 12 to 28 bytes, SAMPLE's 13 + 2 x channels
    assert len(Info(1, 1, 12, 0, 50, 100, 20.0, "").payload()) == 12
    assert len(Info(1, 1, 12, 0, 50, 100, 20.0, "x" * 16).payload()) == 28


def test_angle_conversion_of_the_document():
    assert "angle = 2 pi count / 2^adc_bits" in TEXT
    from dmdl.io.protocol import counts_to_angle

    assert counts_to_angle(2048, 12) == pytest.approx(math.pi)
    assert counts_to_angle(0, 12) == 0.0


# -- the C reference implementations ---------------------------------------------------------

_HARNESS = r"""
#include <stdio.h>
#include <string.h>
int main(int argc, char **argv)
{
    printf("%04X\n", crc16((const uint8_t *)"123456789", 9));
    for (int a = 1; a < argc; a++) {
        uint8_t in[300], enc[310], dec[310];
        size_t n = strlen(argv[a]) / 2;
        for (size_t i = 0; i < n; i++) {
            unsigned v;
            sscanf(argv[a] + 2 * i, "%2x", &v);
            in[i] = (uint8_t)v;
        }
        size_t m = cobs_encode(in, n, enc);
        for (size_t i = 0; i < m; i++)
            printf("%02x", enc[i]);
        int d = cobs_decode(enc, m, dec, sizeof dec);
        printf(" %d %04X\n", d == (int)n && memcmp(dec, in, n) == 0, crc16(in, n));
    }
    return 0;
}
"""


def test_c_reference_implementations(tmp_path: Path):
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        pytest.skip("no C compiler")
    blocks = re.findall(r"```c\n(.*?)```", TEXT, flags=re.DOTALL)
    assert len(blocks) >= 2, "expected the C code of COBS and of the CRC"
    src = tmp_path / "ref.c"
    src.write_text("\n".join(blocks) + _HARNESS)
    exe = tmp_path / "ref"
    r = subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", str(src), "-o", str(exe)],
                       check=False, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rng = random.Random(3)
    cases = [ex.frame for ex in EXAMPLES] + [bytes(range(1, 256)), b"\x01" * 280, bytes(254) + b"\x07"]
    for _ in range(60):
        n = rng.randrange(1, 80)
        cases.append(bytes(rng.choice((0, 0, 1, 0xFF, rng.randrange(256))) for _ in range(n)))
    out = subprocess.run([str(exe), *(c.hex() for c in cases)], capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert out[0] == "29B1"
    for data, line in zip(cases, out[1:]):
        enc, ok, crc = line.split()
        assert enc == cobs_encode(data).hex(), data.hex()
        assert ok == "1" and int(crc, 16) == crc16(data)
