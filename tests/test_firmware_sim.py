"""Firmware in the loop: the reference firmware (firmware/) on simavr under ``firmware/build/simrig``
(firmware/sim/simrig.c), driven by the real ``dmdl run --device /dev/pts/N`` (issue 13, item 4).

simrig runs the AVR binary in real time on simavr's ATmega2560, bridges its UART0 to a pty,
moves a stepper arm from the STEP/DIR pins, integrates the catalogue's rotary pendulum and
drives the quadrature encoder's pins from the link angle.  What the board did is read off
simrig's trace (``--trace``: JSON lines of the frames both ways, FAULTs, the step train
starting and stopping, the switches); what the host did off its exit code, ``--json`` summary
and ``--log``.

Two programs run under simrig: ``firmware/sim/test/simtest.c``, a small AVR program of the
harness's own that checks its wiring (UART, encoder, stepper, switches, the sleep count) against
independent references, and the rig firmware itself.  The CPU load figures are cycle counts from
simavr's cycle counter (cycles not asleep per sample period): deterministic up to the few
frames that depend on the host's timing, independent of the machine.

:class:`SimRig` presents a running simrig with the reading interface of
:class:`~dmdl.io.emulator.RigEmulator` that tests/test_rig_e2e.py uses (``path``, ``events``,
``sent_frames``, ``counters()``, ``wait_for_event``, ``stall``, ``hangup``...), so that its stall,
hang-up and Ctrl-C tests run against the firmware too.

Everything is skipped, with the reason, where avr-gcc or libsimavr is missing (.ci/run installs
them).
"""

from __future__ import annotations

import json
import math
import shutil
import signal
import subprocess
import time
import warnings
from collections.abc import Callable, Iterator
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, SCRIPTS, col, finish_run, link_disturbed, read_csv, start_run_on, wrap

FIRMWARE = ROOT / "firmware"
BUILD = FIRMWARE / "build"
SIMRIG = BUILD / "simrig"
RIG_ELF = BUILD / "dmdl-rig.elf"
SIMTEST_ELF = BUILD / "sim-test" / "simtest.elf"
SCRIPT = SCRIPTS / "rig_swingup.chor"
RATE = 60.0
PERIOD = 1.0 / RATE
U_MAX = 20.0  # the script's bound and the board's braking acceleration (firmware/config.h U_MAX)
F_CPU = 16_000_000
STEPS_PER_RAD = 3200 / (2 * math.pi)
CPR = 4096
# rig_swingup.chor's plant line, which simrig's defaults repeat
PLANT = {"L1": 0.452, "m2l2": 0.109, "I2": 0.035}


def toolchain_missing() -> str | None:
    if shutil.which("avr-gcc") is None:
        return "avr-gcc is not installed (Debian: gcc-avr avr-libc; .ci/run installs them)"
    if not Path("/usr/include/simavr/sim_avr.h").is_file():
        return "libsimavr is not installed (Debian: libsimavr-dev; .ci/run installs it)"
    if shutil.which("make") is None:
        return "make is not installed"
    return None


def make(*args: str) -> None:
    proc = subprocess.run(["make", "-C", str(FIRMWARE), *args], capture_output=True, text=True, timeout=600,
                          check=False)
    assert proc.returncode == 0, f"make -C firmware {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}"


_built: set[tuple[str, ...]] = set()


def build(*args: str) -> None:
    """``make -C firmware ARGS`` once per session (skips the test where the toolchain is missing)."""
    why = toolchain_missing()
    if why:
        pytest.skip(why)
    if args not in _built:
        make(*args)
        _built.add(args)


# -- simrig, read as the tests read the emulator ----------------------------------------------


class SimRig:
    """One ``firmware/build/simrig`` process and its trace.

    Event times are on the wall clock since simrig's origin (``start_time``, a
    ``time.monotonic()`` value, as the emulator's); the trace's ``t`` is the AVR's clock, which
    the real-time throttle keeps within milliseconds of it.
    """

    def __init__(self, elf: Path, workdir: Path, *options: str, name: str = "simrig") -> None:
        self.trace_path = workdir / f"{name}.jsonl"
        self.stderr_path = workdir / f"{name}.stderr"
        self._err = open(self.stderr_path, "w")
        args = [str(SIMRIG), "--trace", str(self.trace_path), "--trace-frames", "--load", *options, str(elf)]
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=self._err, text=True)
        assert self.proc.stdout is not None
        self.path = self.proc.stdout.readline().strip()
        if not self.path.startswith("/dev/"):
            self.proc.wait(timeout=10)
            raise AssertionError(f"simrig did not start: {self.path!r}\n{self.stderr_path.read_text()}")
        self.proc.stdout.readline()  # the banner
        self.records: list[dict] = []
        self._fh = open(self.trace_path)
        self._partial = ""
        self.stdout = ""
        self.returncode: int | None = None

    # the trace

    def poll(self) -> list[dict]:
        if self._fh.closed:  # stopped: the trace is complete
            return self.records
        chunk = self._fh.read()
        if chunk:
            lines = (self._partial + chunk).split("\n")
            self._partial = lines.pop()
            self.records += [json.loads(line) for line in lines if line]
        return self.records

    def of(self, event: str, **match: object) -> list[dict]:
        return [r for r in self.poll() if r["event"] == event and all(r.get(k) == v for k, v in match.items())]

    def wait_for(self, pred: Callable[[dict], bool], timeout: float) -> dict | None:
        deadline = time.monotonic() + timeout
        while True:
            for r in self.poll():
                if pred(r):
                    return r
            if time.monotonic() > deadline or self.proc.poll() is not None:
                return None
            time.sleep(0.01)

    @property
    def start_time(self) -> float:
        r = self.wait_for(lambda r: r["event"] == "start", 5.0)
        assert r is not None, "simrig never traced its start"
        return float(r["wall_t0"])

    @staticmethod
    def _text(r: dict) -> str | None:
        ev, tp = r["event"], r.get("type")
        if ev == "rx" and tp in ("HELLO", "ARM", "DISARM"):
            return f"{tp} received"
        if ev == "tx" and tp == "FAULT":
            code, detail = r["code"], r["detail"]
            what = {1: "watchdog", 2: "limit", 3: "host frame errors", 4: "e-stop"}.get(code, "fault")
            return f"{what}: FAULT({code}, {detail}) sent"
        if ev == "tx" and tp == "ACK":
            return f"ACK({r['acked']}) sent"
        return {"stalled": "stalled: TX line cut", "hangup": "hangup: pty closed", "steps_start": "steps started",
                "steps_stop": "steps stopped"}.get(ev)

    @property
    def events(self) -> list[tuple[float, str]]:
        out = []
        for r in self.poll():
            text = self._text(r)
            if text:
                out.append((float(r["wall"]), text))
        return out

    def wait_for_event(self, text: str, timeout: float = 5.0) -> bool:
        return self.wait_for(lambda r: text in (self._text(r) or ""), timeout) is not None

    @property
    def sent_frames(self) -> dict[int, bytes]:
        """The frames that reached the pty, in order: ``index -> wire bytes``."""
        frames = [r for r in self.poll() if r["event"] == "tx" and r.get("forwarded") and "wire" in r]
        return {i: bytes.fromhex(r["wire"]) for i, r in enumerate(frames)}

    @property
    def faults_sent(self) -> list[tuple[int, int]]:
        return [(r["code"], r["detail"]) for r in self.of("tx", type="FAULT")]

    @property
    def armed(self) -> bool:
        """The board's own account: status bit 0 of its last SAMPLE, or its last ACK / FAULT."""
        armed = False
        for r in self.poll():
            if r["event"] != "tx":
                continue
            if r["type"] == "SAMPLE":
                armed = bool(r["status"] & 1)
            elif r["type"] == "ACK":
                armed = r["acked"] == 2
            elif r["type"] == "FAULT" and r["code"] != 3:
                armed = False
        return armed

    def counters(self) -> dict[str, object]:
        recs = self.poll()

        def n(ev: str, tp: str) -> int:
            return sum(1 for r in recs if r["event"] == ev and r.get("type") == tp)

        faults = self.faults_sent
        return {
            "armed": self.armed,
            "hello_count": n("rx", "HELLO"),
            "arm_count": n("rx", "ARM"),
            "disarm_count": n("rx", "DISARM"),
            "commands_received": n("rx", "COMMAND"),
            "frames_bad": sum(1 for r in recs if r["event"] == "rx_bad"),
            "samples_sent": sum(1 for r in recs if r["event"] == "tx" and r.get("type") == "SAMPLE" and r["forwarded"]),
            "watchdog_trips": sum(1 for c, _ in faults if c == 1),
            "limit_trips": sum(1 for c, _ in faults if c == 2),
            "tx_overruns": sum(1 for r in recs if r["event"] == "uart_tx_overrun"),
            "rx_overruns": sum(1 for r in recs if r["event"] == "uart_rx_overrun"),
        }

    # control

    def _signal_and_wait(self, sig: int, event: str) -> None:
        self.proc.send_signal(sig)
        assert self.wait_for(lambda r: r["event"] == event, 5.0), f"simrig did not trace {event!r}"

    def stall(self) -> None:
        """Cut the board's TX line at the next frame boundary (it keeps running and receiving)."""
        self._signal_and_wait(signal.SIGUSR1, "stalled")

    def hangup(self) -> None:
        """Close the pty: the USB cable pulled, the board still powered."""
        self._signal_and_wait(signal.SIGUSR2, "hangup")

    def stop(self) -> int:
        if self.returncode is None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
            try:
                out, _ = self.proc.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                out, _ = self.proc.communicate()
            self.stdout = out or ""
            self.returncode = self.proc.returncode
            self._err.close()
            self.poll()
            self._fh.close()
        return self.returncode

    @property
    def end(self) -> dict:
        (r,) = [r for r in self.records if r["event"] == "end"]
        return r

    @property
    def load(self) -> dict:
        (r,) = [r for r in self.records if r["event"] == "load"]
        return r

    def max_lag_ms(self) -> float:
        lags = [r["lag_ms"] for r in self.poll() if r["event"] == "behind"]
        return max(lags, default=0.0)


def firmware_rigs(tmp_path: Path) -> Iterator[Callable[..., SimRig]]:
    """A factory of simrig boards running the rig firmware (the default 60 Hz build), stopped
    at teardown; for tests/test_rig_e2e.py's ``rig`` fixture, whose emulator options it refuses."""
    build()
    made: list[SimRig] = []

    def make_rig(**kw: object) -> SimRig:
        assert not kw, f"the firmware rig takes no emulator options: {kw}"
        rig = SimRig(RIG_ELF, tmp_path, name=f"simrig{len(made)}")
        made.append(rig)
        return rig

    yield make_rig
    for rig in made:
        code = rig.stop()
        assert code == 0, rig.stderr_path.read_text()


@pytest.fixture
def sims(tmp_path: Path) -> Iterator[Callable[..., SimRig]]:
    """A factory of started simrigs ``(elf, *options)``, stopped at teardown."""
    made: list[SimRig] = []

    def make_sim(elf: Path, *options: str) -> SimRig:
        rig = SimRig(elf, tmp_path, *options, name=f"simrig{len(made)}")
        made.append(rig)
        return rig

    yield make_sim
    for rig in made:
        # 0: stopped by its SIGTERM (1 would be the firmware stopping or crashing in simavr)
        assert rig.stop() == 0, rig.stderr_path.read_text()


def start_host(device: str, log: Path, *extra: str, script: Path = SCRIPT) -> subprocess.Popen:
    return start_run_on(device, script, log, *extra)


def finish(proc: subprocess.Popen, timeout: float = 90.0) -> tuple[str, str]:
    return finish_run(proc, timeout)


def disturbed(summary: dict, rig: SimRig) -> bool:
    """Did the shared machine upset the real-time loop?  The host missed its timing (a SAMPLE gap
    over 1.5 periods, a latency over half a period) or simrig fell behind the wall clock by more
    than a period."""
    return link_disturbed(summary, PERIOD) or rig.max_lag_ms() > PERIOD * 1e3


def wait_for_rows(log: Path, pred: Callable[[list[dict[str, str]]], bool], proc: subprocess.Popen,
                  timeout: float) -> list[dict[str, str]]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if log.exists():
            rows = read_csv(log)
            if rows and pred(rows):
                return rows
        time.sleep(0.05)
    raise AssertionError(f"the run never got there (exit {proc.poll()})")


# -- the harness, with its own test program ---------------------------------------------------


class SimTest:
    """The line protocol of firmware/sim/test/simtest.c on the pty."""

    def __init__(self, rig: SimRig) -> None:
        import serial

        rig.start_time  # noqa: B018 -- 50 ms into the simulation: the program has set its UART up
        self.port = serial.Serial(rig.path, 115200, timeout=0.05)

    def ask(self, cmd: bytes, timeout: float = 2.0) -> list[str]:
        self.port.reset_input_buffer()
        self.port.write(cmd)
        buf, deadline = b"", time.monotonic() + timeout
        while time.monotonic() < deadline:
            buf += self.port.read(256)
            if buf.endswith(b"\n"):
                return buf.decode().split()
        raise AssertionError(f"no answer to {cmd!r}: {buf!r}")

    def close(self) -> None:
        self.port.close()


def rotary_reference(t_eval: np.ndarray, theta2_0: float, u_of_t: Callable[[float], float],
                     breaks: list[float]) -> np.ndarray:
    """theta2(t) of the catalogue model (dmdl.plants rotary_pendulum with the script's
    parameters) from rest at ``theta2_0``, integrated by scipy's DOP853 piece by piece between
    the input's ``breaks``: the independent reference for simrig's RK4 and its encoder."""
    from scipy.integrate import solve_ivp

    from dmdl.plants import load

    plant = load("rotary_pendulum", **PLANT)
    x = np.array([0.0, 0.0, theta2_0, 0.0])
    out = np.empty_like(t_eval)
    edges = [0.0, *[b for b in breaks if 0 < b < t_eval[-1]], float(t_eval[-1]) + 1e-9]
    for a, b in pairwise(edges):
        u = u_of_t(0.5 * (a + b))
        sol = solve_ivp(lambda _t, y, u=u: plant.f(y, u), (a, b), x, method="DOP853", rtol=1e-11, atol=1e-12,
                        dense_output=True)
        sel = (t_eval >= a) & (t_eval < b)
        out[sel] = sol.sol(t_eval[sel])[2]
        x = sol.y[:, -1]
    return out


@pytest.mark.parametrize("args, says", [
    ((), "the firmware ELF is missing"),
    (("--l1",), "--l1 needs a value"),
    (("--l1", "abc", "x.elf"), "--l1: expected a number, got 'abc'"),
    (("--tick-us", "5000", "x.elf"), "--tick-us: 5000 is outside [1, 1000]"),
    (("--bogus", "x.elf"), "unknown option '--bogus'"),
    (("/nonexistent/rig.elf",), "cannot read /nonexistent/rig.elf"),
    (("README.md",), "README.md is not an AVR firmware ELF"),
])
def test_simrig_usage_errors_exit_2(args, says):
    build()
    proc = subprocess.run([str(SIMRIG), *args], capture_output=True, text=True, timeout=30, cwd=ROOT, check=False)
    assert proc.returncode == 2 and says in proc.stderr, (proc.returncode, proc.stderr)
    assert proc.stdout == ""  # no pty was made


def test_uart_echo_switches_and_pins(sims):
    build()
    rig = sims(SIMTEST_ELF, "--limit-at", "0.8", "--estop-at", "1.2")
    board = SimTest(rig)
    try:
        assert "".join(board.ask(b"hello, board\n")) == "hello,board"  # echoed through the AVR's UART0
        assert board.ask(b"L") == ["L", "1", "1"]  # both switches released: held high
        assert rig.wait_for(lambda r: r["event"] == "switch" and r["pin"] == "estop", 10)
        assert board.ask(b"L") == ["L", "0", "0"]  # asserted: low, on the pins the firmware reads
    finally:
        board.close()
    rig.stop()
    (lim,) = rig.of("switch", pin="limit")
    (est,) = rig.of("switch", pin="estop")
    tick = 100e-6  # simrig's default physics tick
    assert 0.8 <= lim["t"] < 0.8 + tick + 1e-9 and 1.2 <= est["t"] < 1.2 + tick + 1e-9
    (uart,) = rig.of("uart")
    assert uart["ubrr"] == 16 and uart["u2x"] == 1  # the program's settings, read off the registers
    assert rig.end["tx_overruns"] == rig.end["rx_overruns"] == 0


def test_free_swing_through_the_encoder_matches_the_catalogue_model(sims):
    build()
    theta0 = math.pi - 0.4
    rig = sims(SIMTEST_ELF, "--theta2", str(theta0))
    board = SimTest(rig)
    try:
        readings = []
        for _ in range(12):
            time.sleep(0.15)
            _, count, tick = board.ask(b"C")
            readings.append((int(tick) / 10_000, int(count)))
    finally:
        board.close()
    t = np.array([r[0] for r in readings])
    counts = np.array([r[1] for r in readings])
    assert np.ptp(counts) > 300  # it swings: +-0.4 rad is +-260 counts
    ref = rotary_reference(t, theta0, lambda _t: 0.0, [])
    # the count the board's 4x decoder should hold: an incremental count, 2048 at power-up
    # (whatever the angle then), cells centred on whole counts.  One count of tolerance for
    # the encoder's edges being due on a physics tick (100 us) and the program's clock
    # starting a few microseconds after the simulation.
    expected = np.floor((ref - theta0) * CPR / (2 * math.pi) + CPR / 2 + 0.5)
    assert np.max(np.abs(counts - expected)) <= 1, np.c_[t, counts, expected]


def test_arm_steps_drive_the_link_as_the_model_says(sims):
    # simtest's profile: +20.0 rad/s^2 for 2499 ticks of 100 us, -20.0 for 2500, then rest,
    # integrated on the AVR into a step train; the link, hanging at rest, is kicked by the arm
    build()
    rig = sims(SIMTEST_ELF, "--trace-every", "0.002")
    board = SimTest(rig)
    try:
        time.sleep(0.3)
        _, tick0 = board.ask(b"P")
        time.sleep(1.5)
        _, n_steps, _ = board.ask(b"S")
    finally:
        board.close()
    rig.stop()
    acc = 1709 * 1e8 / 2**24 / STEPS_PER_RAD  # simtest's ACC_Q24 in rad/s^2
    t0 = int(tick0) / 10_000 - 1e-4  # the profile's first tick integrates from here
    t1, t2 = t0 + 2499e-4, t0 + 4999e-4
    # the arm follows the steps exactly: A T^2 (+ the accumulator's rounding), and so does simrig
    assert abs(int(n_steps) - acc * 2499e-4**2 * STEPS_PER_RAD) <= 2
    assert rig.end["steps"] == int(n_steps) and rig.end["theta1"] == pytest.approx(int(n_steps) / STEPS_PER_RAD, abs=1e-6)
    states = [r for r in rig.of("state") if t0 - 0.05 <= r["t"] <= t0 + 1.2]
    t = np.array([r["t"] for r in states])
    th2 = np.array([r["theta2"] for r in states])
    # the reference from 50 ms before the profile, its time shifted accordingly
    a, b, c = 0.05, t1 - t0 + 0.05, t2 - t0 + 0.05
    ref = rotary_reference(t - (t0 - 0.05), math.pi, lambda s: acc if a <= s < b else -acc if b <= s < c else 0.0,
                           [a, b, c])
    swing = np.max(np.abs(ref - math.pi))
    assert swing > 0.5  # a real kick: the link swings by more than half a radian
    # The link feels the rotor, which follows the staircase as a critically damped low-pass at
    # 100 Hz (simrig.c, rk4): 2 / w = 3.2 ms behind the steps, which are themselves up to a step
    # (2 ms at the start from rest) behind the ideal profile.  So the response is the model's a few
    # milliseconds late: bound by the reference's own peak link rate times 6 ms.
    lag = 2 / (2 * math.pi * 100) + 3e-3
    rate = np.max(np.abs(np.gradient(ref, t)))
    err = np.abs(th2 - ref)
    assert np.max(err) < rate * lag, (float(np.max(err)), rate * lag)
    # and a lag, not a drift: the free swing after the kick is the model's, to the same bound
    late = t > t2 + 0.1
    assert np.max(err[late]) < rate * lag


def test_cpu_load_counts_the_cycles_not_asleep(sims):
    # simtest sleeps whenever it can; 'B' adds a busy loop of exactly 16000 cycles (4000 x
    # _delay_loop_2's 4) every 10 ms, 10 % of the CPU.  The load simrig reports must grow by that.
    build()
    loads = []
    for busy in (False, True):
        rig = sims(SIMTEST_ELF, "--stop-at", "3.0")
        board = SimTest(rig)
        try:
            if busy:
                assert board.ask(b"B") == ["B", "1"]
        finally:
            board.close()
        assert rig.proc.wait(timeout=60) == 0
        rig.stop()
        ld = rig.load
        assert ld["cycles"] == pytest.approx(3.0 * F_CPU, rel=1e-3)
        loads.append((ld["overall_load"], rig.of("rx_bad")))
    idle, busy_load = loads[0][0], loads[1][0]
    # idle: the 10 kHz timer interrupt (its 32-bit step accumulator, a wake-up, the main loop's
    # look at the receive buffer: some 200 cycles of 1600) and nothing else
    assert 0 < idle < 0.2
    # the busy phases start when 'B' arrives (a few hundred ms into the 3 s): their share of the
    # run is 10 % x (3 - t_B) / 3, between 8 % and 10 %
    assert 0.08 <= busy_load - idle <= 0.1005, (idle, busy_load)


# -- the rig firmware ------------------------------------------------------------------------


def run_swingup(sims, tmp_path: Path, attempt: int, *extra: str) -> tuple[SimRig, subprocess.Popen, str, str, Path]:
    rig = sims(RIG_ELF)
    log = tmp_path / f"swingup{attempt}.csv"
    proc = start_host(rig.path, log, *extra)
    out, err = finish(proc)
    return rig, proc, out, err, log


def test_swingup_on_the_firmware_catches_and_holds(sims, tmp_path):
    build()
    for attempt in (1, 2):
        rig, proc, out, err, log = run_swingup(sims, tmp_path, attempt)
        if proc.returncode == 3 and attempt == 1 and (timing_fault(out) or disturbed(first := json.loads(out), rig)):
            first = json.loads(out)
            warnings.warn(f"firmware swing-up attempt 1 faulted after a timing disturbance (link {first['link']}, "
                          f"simrig lag {rig.max_lag_ms()} ms): {first['fault']['message']}; retrying", stacklevel=1)
            rig.stop()
            continue
        break
    assert proc.returncode == 0, (err, out and json.loads(out)["fault"])
    assert "Traceback" not in err
    s = json.loads(out)
    assert s["status"] == "completed" and s["fault"] is None
    assert [(a["name"], a["ended_by"]) for a in s["atoms"]] == [
        ("settle", "after 2 s"), ("pump", "until in roa(balance)"), ("balance", "run for 20 s")]
    rows = read_csv(log)
    t, th2 = col(rows, "t"), col(rows, "theta2")
    atoms = np.array([r["atom"] for r in rows])
    bal = atoms == "balance"
    assert bal.any() and atoms[-1] == "balance"
    t_catch = t[bal][0]
    # caught and held upright, |theta2| small, for at least the last 5 s (and from the catch on)
    assert s["duration_s"] - t_catch >= 5.0
    held = t >= t_catch + 1.0
    assert np.max(np.abs(wrap(th2[held]))) < 0.1
    last5 = t >= s["duration_s"] - 5.0
    assert np.all(bal[last5]) and np.max(np.abs(wrap(th2[last5]))) < 0.05
    assert np.max(np.abs(col(rows, "u"))) <= U_MAX
    rig.stop()
    c = rig.counters()
    assert c["arm_count"] == 1 and c["disarm_count"] >= 1 and c["commands_received"] == len(rows)
    assert c["watchdog_trips"] == 0 and not rig.armed
    assert c["tx_overruns"] == c["rx_overruns"] == 0 and c["frames_bad"] == 0
    # the step train a real driver would take: DIR settled before each STEP edge, no step
    # while the driver is off
    assert rig.end["dir_setup_violations"] == 0 and rig.end["steps_ignored"] == 0


def steps_after(rig: SimRig, t: float) -> tuple[float, bool]:
    """(the time of the last STEP edge, did the step train restart after ``t``?)"""
    restarted = any(r["t"] > t for r in rig.of("steps_start"))
    return float(rig.end["last_step_t"]), restarted


def timing_fault(out: str) -> bool:
    """A run stopped by a watchdog (the board's or the host's): on this shared machine, a host or
    simulator starved of CPU for 100 ms does that; the tests retry such a run once."""
    try:
        msg = json.loads(out)["fault"]["message"]
    except (ValueError, TypeError, KeyError):
        return False
    return "FAULT 1 (watchdog" in msg or "host watchdog" in msg


def test_host_killed_mid_balance_the_board_watchdog_stops_the_motor(sims, tmp_path):
    build()
    for attempt in (1, 2):
        rig = sims(RIG_ELF)
        log = tmp_path / f"killed{attempt}.csv"
        proc = start_host(rig.path, log)
        try:
            try:
                wait_for_rows(log, lambda rows: sum(r["atom"] == "balance" for r in rows) > RATE, proc, timeout=60)
            except AssertionError:
                out, _ = finish(proc)
                if attempt == 1 and timing_fault(out):
                    warnings.warn(f"attempt 1 stopped before the balance: {json.loads(out)['fault']['message']}; "
                                  "retrying", stacklevel=1)
                    rig.stop()
                    continue
                raise
            t_kill = time.monotonic()
            proc.kill()  # the host is gone: no DISARM, no COMMAND
            proc.communicate(timeout=10)
            fault = rig.wait_for(lambda r: r["event"] == "tx" and r.get("type") == "FAULT", 2.0)
            time.sleep(1.0)  # the motor's braking, and then some
        finally:
            if proc.poll() is None:
                proc.kill()
        break
    rig.stop()
    assert fault is not None, "no FAULT from the board after the host died"
    assert (fault["code"], fault["detail"]) == (1, 0) and fault["forwarded"]  # on the wire, to the pty
    # the watchdog counts 100 ms from the last COMMAND the board received
    (last_cmd,) = [r for r in rig.of("rx", type="COMMAND")][-1:]
    assert 0.1 - 2e-3 <= fault["t"] - last_cmd["t"] <= 0.1 + 2 * PERIOD
    assert fault["wall"] + rig.start_time >= t_kill - 0.05
    # a stopped motor: the arm brakes at no more than U_MAX and its step train ends for good
    last_step, restarted = steps_after(rig, fault["t"])
    assert not restarted
    brake = abs(fault["theta1_dot"]) / U_MAX
    assert last_step <= fault["t"] + brake + 0.02, (last_step, fault)
    assert not rig.armed
    assert rig.of("tx", type="SAMPLE")[-1]["status"] & 0x05 == 0x04  # disarmed, watchdog bit set


@pytest.mark.parametrize("switch, code", [("estop", (4, 0)), ("limit", (2, 3))])
def test_estop_and_limit_switch_stop_the_motor_and_the_run(sims, tmp_path, switch, code):
    build()
    at = 6.0  # simulated s: the host has armed by then (about 1 s in) and the pump is swinging
    for attempt in (1, 2):
        rig = sims(RIG_ELF, f"--{switch}-at", str(at))
        log = tmp_path / f"{switch}{attempt}.csv"
        proc = start_host(rig.path, log)
        out, err = finish(proc)
        rig.stop()
        if attempt == 1 and proc.returncode == 3 and timing_fault(out) and not rig.of("switch"):
            warnings.warn(f"attempt 1 stopped before the {switch}: {json.loads(out)['fault']['message']}; retrying",
                          stacklevel=1)
            continue
        break
    assert proc.returncode == 3, err
    assert "Traceback" not in err
    s = json.loads(out)
    assert s["status"] == "faulted"
    msg = s["fault"]["message"]
    assert f"FAULT {code[0]}" in msg and ("e-stop" if switch == "estop" else "limit") in msg, msg
    (sw,) = rig.of("switch", pin=switch)
    faults = rig.of("tx", type="FAULT")
    assert faults and (faults[0]["code"], faults[0]["detail"]) == code, faults
    fault = faults[0]
    assert sw["t"] <= fault["t"] <= sw["t"] + 0.005  # the switch's interrupt, not the next sample
    # stopped at once: no STEP edge after the switch closed (a step already under way aside)
    last_step, restarted = steps_after(rig, sw["t"])
    assert not restarted and last_step <= sw["t"] + 1e-3, (last_step, sw)
    assert not rig.armed and rig.counters()["disarm_count"] >= 1
    rows = read_csv(log)
    assert rows and col(rows, "t")[-1] == pytest.approx(s["fault"]["t"], abs=1e-6)


# -- CPU load ---------------------------------------------------------------------------------

# Build directories of this test's own (make does not see a changed BAUD= in objects it built
# before, so a directory built by hand with other settings is not reused).
LOAD_BUILDS = {
    60: ((), RIG_ELF, 115200),
    200: (("RATE_HZ=200", "BUILD=build/sim-load-200"), BUILD / "sim-load-200" / "dmdl-rig.elf", 115200),
    # 1 kHz of SAMPLEs needs more than 115200 baud (docs/protocol.md, "Link"): the build for it
    # runs its UART at 1 Mbaud (config.h, BAUD)
    1000: (("RATE_HZ=1000", "BAUD=1000000", "BUILD=build/sim-load-1000"), BUILD / "sim-load-1000" / "dmdl-rig.elf",
           1000000),
}


@pytest.mark.parametrize("rate", [60, 200, 1000])
def test_cpu_load_per_sample_period(sims, tmp_path, rate):
    build()
    args, elf, baud = LOAD_BUILDS[rate]
    if args:
        make(*args)
    script = tmp_path / f"rig_swingup_{rate}.chor"
    text = SCRIPT.read_text()
    assert "  rate 60 Hz\n" in text
    script.write_text(text.replace("  rate 60 Hz\n", f"  rate {rate} Hz\n"))
    # The loop proper: a period with its SAMPLE and one COMMAND (the host answers each SAMPLE
    # with one; a late host leaves periods without and then crowds two into one).  simrig
    # traces each SAMPLE with the cycles awake since the one before.  At 1 kHz the host's own
    # watchdog is 3 ms, which a busy shared machine can trip at any moment (of the host or of
    # simrig): the periods of up to ten runs are pooled until there are 20 such periods (their
    # costs are steady to a few hundred cycles, so 20 give the mean to about 1 % of the period).
    period = F_CPU / rate
    one: list[int] = []
    armed_awake = armed_cycles = armed_periods = 0
    for attempt in range(1, 11):
        rig = sims(elf)
        log = tmp_path / f"load{rate}_{attempt}.csv"
        proc = start_host(rig.path, log, "--until", "4", script=script)
        out, err = finish(proc)
        assert "Traceback" not in err
        assert proc.returncode in (4, 3), err  # cut by --until, or stopped safely by a busy machine
        rig.stop()
        ld = rig.load
        assert ld["rate_hz"] == rate and ld["cycles_per_period"] == pytest.approx(period)
        (uart,) = rig.of("uart")  # the UART the firmware set up: 115200 (UBRR0 16) or 1 Mbaud (1)
        assert uart["ubrr"] == {115200: 16, 1000000: 1}[baud] and uart["u2x"] == 1, uart
        armed = ld["armed"]
        armed_periods += armed["periods"]
        armed_awake += armed["awake_cycles"]
        armed_cycles += armed["cycles"]
        samples = rig.of("tx", type="SAMPLE")
        commands = np.array([r["t"] for r in rig.of("rx", type="COMMAND")])
        for prev, cur in pairwise(samples):
            n_cmd = int(np.sum((commands > prev["t"]) & (commands <= cur["t"])))
            if cur["status"] & 1 and prev["status"] & 1 and n_cmd == 1:
                one.append(cur["awake_cycles"])
        if len(one) >= 20:
            break
        warnings.warn(f"{rate} Hz attempt {attempt}: {len(one)} periods with one COMMAND so far "
                      f"({json.loads(out)['fault']}); again", stacklevel=1)
    assert len(one) >= 20, (len(one), armed_periods)
    loop = float(np.mean(one))
    # under half the period at 1 kHz (the requirement); the same bound at every rate
    assert 0 < loop <= 0.5 * period, (loop, period)
    # simrig's own account of all the armed periods (whatever came in them) is under it too
    assert 0 < armed_awake <= 0.5 * armed_cycles
    print(f"\n{rate} Hz: period {period:.0f} cycles; armed periods {armed_periods}: "
          f"{armed_awake / armed_periods:.0f} awake cycles ({100 * armed_awake / armed_cycles:.1f} %); "
          f"with one COMMAND ({len(one)}): {loop:.0f} ({100 * loop / period:.1f} %), max {max(one)}")
