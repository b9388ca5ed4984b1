"""End to end on the emulated rig: the real ``dmdl run SCRIPT --device /dev/pts/N`` against an
in-process :class:`~dmdl.io.emulator.RigEmulator` (issue 5's acceptance).

The host is the CLI in a subprocess, exactly as a user runs it; the device is the emulator on a
pseudo-terminal with the thesis's link preset (``link="thesis"``: 10 ms latency, 12-bit counts,
19 200 baud, a 180-byte FIFO) at the script's 60 Hz.  What the device saw is read off the
emulator (its counters, its event log and the frames it sent, decoded here independently of
:mod:`dmdl.io` from the protocol document docs/protocol.md); what the host did is
read off its exit code, its ``--json`` summary and its ``--log``.

Timing bounds are measured on the device's clock where the protocol fixes them (the host
watchdog: 3 sample periods); only process start-up and exit get generous slack, because the
machine is shared.
"""

from __future__ import annotations

import binascii
import json
import math
import signal
import struct
import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, SCRIPTS, col, finish_run, link_disturbed, read_csv, start_run_on, wrap
from dmdl.io.emulator import RigEmulator

SCRIPT = SCRIPTS / "rig_swingup.chor"
RATE = 60.0  # the script's `rate 60 Hz`
PERIOD = 1.0 / RATE
U_MAX = 20.0  # the script's `input |u| <= 20 rad/s^2`
BAUD = "19200"  # the thesis's radio link, on both sides

# Wire constants of the protocol document (not imported from dmdl.io: an independent reading).
T_SAMPLE, T_FAULT = 0x82, 0x84
ST_ARMED, ST_CLAMPED = 0x01, 0x02


# -- an independent decoder of what the device sent ------------------------------------------


def _cobs_decode(data: bytes) -> bytes:
    out, i = bytearray(), 0
    while i < len(data):
        code = data[i]
        assert code != 0 and i + code <= len(data), "COBS error in a frame the device sent"
        out += data[i + 1 : i + code]
        i += code
        if code < 0xFF and i < len(data):
            out.append(0)
    return bytes(out)


def device_frames(emu: RigEmulator) -> list[tuple[int, int, bytes]]:
    """``(type, seq, payload)`` of the frames the device sent (before link faults), in order."""
    frames = []
    for _, wire in emu.sent_frames.items():
        assert wire.endswith(b"\x00") and b"\x00" not in wire[:-1]
        body = _cobs_decode(wire[:-1])
        data, crc = body[:-2], int.from_bytes(body[-2:], "little")
        assert binascii.crc_hqx(data, 0xFFFF) == crc  # CRC-16/CCITT-FALSE, as the protocol says
        frames.append((data[0], int.from_bytes(data[1:3], "little"), data[3:]))
    return frames


def device_samples(emu: RigEmulator) -> list[tuple[float, int]]:
    """``(device time s, status)`` of every SAMPLE the device sent, in order."""
    out = []
    for typ, _, payload in device_frames(emu):
        if typ == T_SAMPLE:
            t_us, status = struct.unpack_from("<IB", payload)
            out.append((t_us * 1e-6, status))
    return out


def event_times(emu: RigEmulator, text: str) -> list[float]:
    """Times (s since the emulator started) of the events that read exactly ``text``."""
    return [t for t, e in emu.events if e == text]


# -- the host: the real CLI -------------------------------------------------------------------


@pytest.fixture
def rig(request, tmp_path) -> Iterator:
    """A factory of started emulators (the thesis link at 60 Hz unless told), stopped at teardown.
    Parametrised (indirectly) with "firmware": of boards running the reference firmware on simavr
    (firmware/build/simrig, read through tests/test_firmware_sim.py's SimRig)."""
    if getattr(request, "param", "emulator") == "firmware":
        from test_firmware_sim import firmware_rigs

        yield from firmware_rigs(tmp_path)
        return
    made: list[RigEmulator] = []

    def make(**kw) -> RigEmulator:
        kw = {"link": "thesis", "rate_hz": RATE, **kw}
        emu = RigEmulator(kw.pop("plant", "rotary_pendulum"), **kw).start()
        made.append(emu)
        return emu

    yield make
    for emu in made:
        emu.stop()


def start_host(emu: RigEmulator, log: Path, *extra: str) -> subprocess.Popen:
    return start_run_on(emu.path, SCRIPT, log, "--baud", BAUD, *extra)


def finish(proc: subprocess.Popen, timeout: float = 60.0) -> tuple[str, str]:
    return finish_run(proc, timeout)


def strict_json(text: str) -> dict:
    """Parse the summary as strict JSON (NaN and Infinity are not JSON)."""
    def refuse(name: str) -> None:
        raise ValueError(f"{name} in the summary: not JSON")

    return json.loads(text, parse_constant=refuse)


def check_no_traceback(err: str) -> None:
    assert "Traceback" not in err, err


def check_log_complete(rows: list[dict[str, str]], summary: dict, emu: RigEmulator) -> None:
    """One row per sample the host used, from t = 0 up to where the run stopped, on the
    device's 60 Hz clock, and one COMMAND at the device per row (the host answers each)."""
    assert len(rows) == summary["samples"] > 0
    t = col(rows, "t")
    assert t[0] == 0.0
    steps = np.diff(t) / PERIOD
    # t is the device's clock (u32 microseconds): whole sample periods, to a microsecond
    assert np.allclose(steps, np.round(steps), atol=1e-4) and np.all(np.round(steps) >= 1)
    assert np.mean(np.round(steps) == 1) > 0.95
    if summary["status"] == "completed":
        # the sample at which the run's time is up ends it, with no row and no COMMAND
        assert 0 < summary["duration_s"] - t[-1] < 2.5 * PERIOD
    else:
        # a fault or Ctrl-C while waiting for the next SAMPLE: the last row is where it stopped
        assert t[-1] == pytest.approx(summary["duration_s"], abs=1e-6)
    if summary["fault"] is not None:
        assert t[-1] == pytest.approx(summary["fault"]["t"], abs=1e-6)
    assert np.max(np.abs(col(rows, "u"))) <= U_MAX
    # the first armed SAMPLE is the run's t = 0: the last row is the device's last armed sample used
    armed = [ts for ts, st in device_samples(emu) if st & ST_ARMED]
    assert armed, "the device never sent an armed SAMPLE"
    assert t[-1] <= armed[-1] - armed[0] + 1e-6


# -- the acceptance ---------------------------------------------------------------------------


def disturbed(summary: dict) -> bool:
    return link_disturbed(summary, PERIOD)


def test_swingup_on_the_thesis_link_as_in_simulation(rig, tmp_path):
    # 20 s of real time against real-time threads: on a loaded shared machine a scheduling stall
    # of the host (or of the emulator) can starve the device's 100 ms watchdog or upset the catch.
    # Such a run stops safely (exit 3) and is retried once, but only when the link statistics
    # show the timing disturbance; a fault on an undisturbed run fails at once.
    for attempt in (1, 2):
        emu = rig()
        log = tmp_path / f"rig{attempt}.csv"
        proc = start_host(emu, log)
        out, err = finish(proc, timeout=90)
        if proc.returncode == 3 and attempt == 1 and disturbed(first := json.loads(out)):
            warnings.warn(f"rig swing-up attempt 1 faulted after a timing disturbance (link {first['link']}): "
                          f"{first['fault']['message']}; retrying", stacklevel=1)
            continue
        break
    assert proc.returncode == 0, (err, out and json.loads(out)["fault"])
    check_no_traceback(err)
    s = strict_json(out)
    assert s["status"] == "completed" and s["fault"] is None
    # run ... for 20 s: the first sample at or after 20 s, which is later by the samples a busy
    # host skipped (the loop runs on the device's clock and takes the newest SAMPLE)
    late = s["link"]["late_samples"]
    assert 20.0 - 1e-6 <= s["duration_s"] <= 20.0 + late * PERIOD + 1e-6, (s["duration_s"], late)

    # the same string of atoms, ended the same ways, as the simulated run of the same script
    # (the pump's phases may differ: 12-bit counts and 22 ms of link delay change its pulses)
    sim = subprocess.run([sys.executable, "-m", "dmdl", "run", str(SCRIPT), "--json"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert sim.returncode == 0, sim.stderr
    sim_s = json.loads(sim.stdout)
    string = lambda summ: [(a["name"], a["ended_by"]) for a in summ["atoms"]]  # noqa: E731
    assert string(s) == string(sim_s)
    hand = [tr for tr in s["transitions"] if tr["to"] == "balance"]
    assert len(hand) == 1 and hand[0]["guard"] == "until in roa(balance)" and hand[0]["from"].startswith("pump")
    assert [a["ended_by"] for a in s["atoms"]][:2] == ["after 2 s", "until in roa(balance)"]

    rows = read_csv(log)
    check_log_complete(rows, s, emu)
    # every sample of the 20 s is logged, but for those a busy host skipped (late_samples: it
    # takes the newest SAMPLE and logs that one): none lost on a clean link
    assert round(20.0 * RATE) - late <= len(rows) <= round(20.0 * RATE), (len(rows), late)
    t, th2 = col(rows, "t"), col(rows, "theta2")
    last = t >= s["duration_s"] - 5.0
    assert np.all(np.array([r["atom"] for r in rows])[last] == "balance")
    assert np.max(np.abs(wrap(th2[last]))) < 0.05
    # |u| <= 20 in the log, the summary, and at the device: it never had to clamp a COMMAND
    assert s["u_max"] == U_MAX and s["max_abs_u"] <= U_MAX
    assert np.max(np.abs(col(rows, "u"))) <= U_MAX
    assert not any(st & ST_CLAMPED for _, st in device_samples(emu))

    # the device: one ARM, a COMMAND per logged row, and DISARM at the end
    c = emu.counters()
    assert c["arm_count"] == 1 and c["commands_received"] == len(rows) and c["frames_bad"] == 0
    assert c["disarm_count"] == 1 and not emu.armed and c["watchdog_trips"] == 0
    (t_disarm,) = event_times(emu, "DISARM received")
    assert t_disarm > event_times(emu, "ARM received")[0] + 20.0
    assert c["to_host_overrun"] == 0  # 60 SAMPLEs/s fit the 19 200 baud radio

    # the link statistics of the summary
    lk = s["link"]
    assert set(lk["latency_ms"]) == {"median", "p99", "max"}
    assert 0 < lk["latency_ms"]["median"] <= lk["latency_ms"]["p99"] <= lk["latency_ms"]["max"]
    assert lk["latency_ms"]["median"] < 0.5 * PERIOD * 1e3  # the host answers well inside a period
    for key in ("sample_gaps", "crc_errors", "cobs_errors", "dropped_frames"):
        assert isinstance(lk[key], int)
    assert lk["crc_errors"] == lk["cobs_errors"] == lk["dropped_frames"] == 0  # a clean link
    assert lk["commands_sent"] == len(rows) and lk["disarm_acked"] is True


@pytest.mark.parametrize("direction", ["to_host", "to_device", "both"])
def test_two_percent_of_bytes_dropped_succeeds_or_stops_safely(rig, tmp_path, direction):
    emu = rig(drop_rate=0.02, fault_direction=direction, seed=7)
    log = tmp_path / "drop.csv"
    proc = start_host(emu, log, "--until", "6")
    out, err = finish(proc)
    check_no_traceback(err)
    assert proc.returncode in (4, 3), err  # --until 6 stops the 20 s run: cut, unless it faulted
    s = strict_json(out) if proc.returncode == 4 else json.loads(out)
    assert s["status"] == {4: "cut", 3: "faulted"}[proc.returncode]
    if proc.returncode == 3:
        assert s["fault"]["kind"] == "plant" and len(s["fault"]["message"]) > 20
    time.sleep(0.3)  # the device's watchdog (100 ms), should the host's DISARM be lost on the air
    c = emu.counters()
    assert not emu.armed
    if direction == "to_host":
        # the host-to-device stream is clean: every DISARM the host sent arrived
        assert c["disarm_count"] >= 1 and c["watchdog_trips"] == 0
        assert event_times(emu, "DISARM received")[-1] >= max(event_times(emu, "HELLO received"))
    else:
        # a DISARM can itself be lost on a lossy link to the device; then the device's own
        # watchdog disarms it (the protocol's second line of defence)
        assert c["disarm_count"] >= 1 or c["watchdog_trips"] >= 1
    if direction in ("to_host", "both"):
        lk = s["link"]
        assert c["to_host_dropped"] > 0
        assert lk["crc_errors"] + lk["cobs_errors"] + lk["length_errors"] > 0
    if direction in ("to_device", "both"):
        assert c["to_device_dropped"] > 0 and c["frames_bad"] > 0  # the device counted them
    if s["samples"]:
        rows = read_csv(log)
        assert len(rows) == s["samples"] and np.max(np.abs(col(rows, "u"))) <= U_MAX


@pytest.mark.parametrize("rig", ["emulator", "firmware"], indirect=True)
def test_stall_disarms_within_three_periods_and_exits_3(rig, tmp_path):
    emu = rig()
    log = tmp_path / "stall.csv"
    proc = start_host(emu, log, "--until", "8")
    try:
        assert emu.wait_for_event("ARM received", timeout=30)
        time.sleep(3.0)
        emu.stall()
        t_stall = time.monotonic()
        assert emu.wait_for_event("DISARM received", timeout=5)
        out, err = finish(proc, timeout=30)
        t_exit = time.monotonic()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 3, err
    check_no_traceback(err)
    s = strict_json(out)
    assert s["status"] == "faulted"
    assert "host watchdog" in s["fault"]["message"] and "3 sample periods" in s["fault"]["message"]
    # on the device's clock: the last SAMPLE's tick to the DISARM's arrival
    last_sample = device_samples(emu)[-1][0]
    t_disarm = event_times(emu, "DISARM received")[0]
    assert 3 * PERIOD - 1e-3 <= t_disarm - last_sample <= 3 * PERIOD + 0.100
    assert t_exit - t_stall < 3.0  # the process itself: generous, it has a summary to write
    rows = read_csv(log)
    check_log_complete(rows, s, emu)
    armed = [ts for ts, st in device_samples(emu) if st & ST_ARMED]
    # complete up to the fault: the last row is the last SAMPLE the device sent
    assert col(rows, "t")[-1] == pytest.approx(armed[-1] - armed[0], abs=2e-6)
    assert emu.counters()["commands_received"] == len(rows)
    assert s["fault"]["t"] > 2.5


@pytest.mark.parametrize("rig", ["emulator", "firmware"], indirect=True)
def test_hangup_is_a_clean_fault_with_exit_3(rig, tmp_path):
    emu = rig()
    log = tmp_path / "hangup.csv"
    proc = start_host(emu, log, "--until", "8")
    try:
        assert emu.wait_for_event("ARM received", timeout=30)
        time.sleep(3.0)
        emu.hangup()
        out, err = finish(proc, timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 3, err
    check_no_traceback(err)
    s = strict_json(out)
    assert s["status"] == "faulted" and "link lost" in s["fault"]["message"]
    rows = read_csv(log)
    check_log_complete(rows, s, emu)
    assert s["fault"]["t"] > 2.5
    # the port is gone, so no DISARM can arrive; the device's watchdog disarmed the motor
    assert emu.wait_for_event("watchdog", timeout=1.0) and not emu.armed


@pytest.mark.parametrize("rig", ["emulator", "firmware"], indirect=True)
def test_sigint_disarms_and_exits_130(rig, tmp_path):
    emu = rig()
    log = tmp_path / "sigint.csv"
    proc = start_host(emu, log, "--until", "8")
    try:
        assert emu.wait_for_event("ARM received", timeout=30)
        time.sleep(3.0)
        t_sig = time.monotonic() - emu.start_time
        proc.send_signal(signal.SIGINT)
        out, err = finish(proc, timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    check_no_traceback(err)
    s = strict_json(out)
    assert s["status"] == "aborted" and s["atoms"][-1]["ended_by"] == "interrupted"
    (t_disarm,) = event_times(emu, "DISARM received")
    assert 0 <= t_disarm - t_sig < 0.5
    c = emu.counters()
    assert c["disarm_count"] == 1 and c["watchdog_trips"] == 0 and not emu.armed
    rows = read_csv(log)
    check_log_complete(rows, s, emu)
    assert c["commands_received"] == len(rows)


@pytest.mark.parametrize("device,says", [
    ({"rate_hz": 50}, "it samples at 50 Hz, the script runs at 60 Hz"),
    ({"u_max": 10.0}, "the script's u_max 20 exceeds the rig's u_max 10"),
    ({"plant": "rotary_double_pendulum"}, "it has 2 link channel(s)"),
])
def test_mismatch_is_refused_before_arming_with_exit_2(rig, tmp_path, device, says):
    emu = rig(**device)
    proc = start_host(emu, tmp_path / "mismatch.csv")
    out, err = finish(proc, timeout=30)
    assert proc.returncode == 2, err
    check_no_traceback(err)
    assert "does not fit the script" in err and says in err and "(not armed)" in err
    c = emu.counters()
    assert c["hello_count"] >= 1  # it did talk to the device...
    assert c["arm_count"] == 0 and c["commands_received"] == 0  # ...and never armed it
    assert not event_times(emu, "ARM received")


def test_rig_that_never_samples_is_refused_at_arming(rig, tmp_path):
    # INFO and ACK come, SAMPLEs never do (a board whose sampling loop is dead)
    emu = rig()
    emu.stall()
    proc = start_host(emu, tmp_path / "silent.csv")
    out, err = finish(proc, timeout=30)
    assert proc.returncode == 3, err
    check_no_traceback(err)
    s = json.loads(out)
    # the host gives up waiting for an armed SAMPLE, or the device's watchdog (100 ms after ARM
    # with no COMMAND) disarms first and says so: either way a fault before any COMMAND
    msg = s["fault"]["message"]
    assert s["status"] == "faulted" and s["samples"] == 0
    assert "armed SAMPLE" in msg or ("FAULT 1" in msg and "while arming" in msg)
    assert emu.counters()["arm_count"] == 1 and emu.counters()["disarm_count"] >= 1 and not emu.armed


def test_summary_is_strict_json_when_no_command_was_sent(rig, tmp_path):
    emu = rig()
    emu.stall()
    proc = start_host(emu, tmp_path / "silent.csv")
    out, err = finish(proc, timeout=30)
    assert proc.returncode == 3, err
    s = strict_json(out)
    assert s["link"]["latency_ms"]["median"] is None


def test_device_watchdog_when_the_host_process_freezes(rig, tmp_path):
    # A well-behaved host never starves the device; a frozen one (SIGSTOP: swapped out, a
    # debugger, a stuck kernel call) does.  The device disarms itself after 100 ms and sends
    # FAULT(1); the host, thawed, must stop with exit 3, not command a disarmed motor.
    emu = rig()
    log = tmp_path / "frozen.csv"
    proc = start_host(emu, log, "--until", "8")
    try:
        assert emu.wait_for_event("ARM received", timeout=30)
        time.sleep(2.5)
        proc.send_signal(signal.SIGSTOP)
        frozen = emu.wait_for_event("watchdog", timeout=2.0)
        time.sleep(0.1)
        proc.send_signal(signal.SIGCONT)
        out, err = finish(proc, timeout=30)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.kill()
    assert frozen
    assert proc.returncode == 3, err
    check_no_traceback(err)
    s = strict_json(out)
    c = emu.counters()
    assert c["watchdog_trips"] == 1 and (1, 0) in emu.faults_sent and not emu.armed
    msg = s["fault"]["message"]
    assert s["status"] == "faulted" and ("FAULT 1" in msg or "disarmed itself" in msg or "host watchdog" in msg)
    rows = read_csv(log)
    check_log_complete(rows, s, emu)


def test_offset_calibrates_the_link_angle(rig, tmp_path):
    # the link hangs at pi; an encoder offset of 5 deg makes the host see pi - 5 deg from the
    # first row on (the count's quantum is 2 pi / 4096 = 0.0015 rad on the thesis link)
    emu = rig()
    log = tmp_path / "offset.csv"
    proc = start_host(emu, log, "--offset", "theta2=5deg", "--until", "0.5")
    out, err = finish(proc)
    assert proc.returncode in (4, 3), err  # --until 0.5 cuts the run in its first atom
    check_no_traceback(err)
    rows = read_csv(log)
    assert rows, err
    th2 = float(rows[0]["theta2"])
    assert abs(wrap(th2 - (math.pi - math.radians(5.0)))) < 0.003, th2


@pytest.mark.parametrize("extra, says", [
    (("--offset", "theta3=0.1"), "unknown link channel of rotary_pendulum 'theta3'"),
    (("--offset", "theta2"), "expected NAME=ANGLE"),
    (("--offset", "theta2=abc"), "expected a number of radians"),
    (("--offset", "theta2=0.1", "--offset", "theta2=0.2"), "theta2 is given twice"),
])
def test_bad_offsets_are_usage_errors_before_arming(rig, tmp_path, extra, says):
    emu = rig()
    proc = start_host(emu, tmp_path / "bad.csv", *extra)
    out, err = finish(proc, timeout=30)
    assert proc.returncode == 2 and says in err, err
    check_no_traceback(err)
    assert emu.arm_count == 0


def test_offset_needs_a_device(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "dmdl", "run", str(SCRIPT), "--offset", "theta2=0.1"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--offset calibrates a rig's encoders: it needs --device" in proc.stderr
