"""One backend interface (issue 11, item 5): the declared :class:`~dmdl.automaton.backend.Backend`,
the one place a ``--device`` value becomes a backend, and the emulator as the pyserial URL
handler ``emu://``.

1. Both backends implement the interface and declare their capabilities; the executor uses only
   the interface (a backend that fails the test on any other attribute runs every kind of run)
   and follows the capabilities (the input sent before the row is logged, no pacing of a backend
   on its own clock).
2. :func:`~dmdl.automaton.backend.open_backend`: the simulation, the in-process emulator, and bad
   URLs (an unknown scheme, a refused one, a malformed one, a port that does not open, a bad
   ``emu://`` query), each a dmdl error that says what is wrong.
3. ``emu://`` through pyserial itself, and through the real ``dmdl run`` (exit 0, completed; a
   bad query exits 2 with a clear message).
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import time
from typing import Any

import numpy as np
import pytest
import serial

from conftest import ROOT, SCRIPTS, dmdl
from dmdl.automaton.backend import Backend, Capabilities, CapabilityError, device_capabilities, open_backend
from dmdl.automaton.executor import Executor, Observer, run_plan
from dmdl.checker import check_file
from dmdl.errors import DmdlError, LinkError, ParameterError, PlantFault
from dmdl.io.protocol import Hello, Info
from dmdl.io.protocol_emu import EmulatorURLError, parse_url
from dmdl.io.rig import RigBackend
from dmdl.io.transport import Transport, url_schemes
from dmdl.plants.sim import SimBackend

RIG_SCRIPT = SCRIPTS / "rig_swingup.chor"
EMU = "emu://rotary_pendulum?link=thesis&rate=60"


def plan_of(path, delay: int = 0):
    r = check_file(path, delay_samples=delay)
    assert r.ok and r.plan is not None, r.render()
    return r.plan


@pytest.fixture(scope="module")
def rig_plan():
    return plan_of(RIG_SCRIPT, delay=1)


# -- 1. the interface ---------------------------------------------------------------------------


def test_both_backends_implement_the_interface_and_declare_their_capabilities(rig_plan):
    sim = SimBackend(rig_plan.plant, rig_plan.rate_hz, u_max=rig_plan.u_max)
    rig = RigBackend("loop://", rig_plan.plant, rate_hz=60, u_max=20)  # not opened: nothing sent
    for b in (sim, rig):
        assert isinstance(b, Backend)  # structurally (a runtime-checkable Protocol) ...
    assert Backend in SimBackend.__mro__ and Backend in RigBackend.__mro__  # ... and explicitly
    assert sim.capabilities == Capabilities(kind="simulated", can_locate=True, realtime=False, split_step=False,
                                            input_delay_samples=0, link=False)
    assert rig.capabilities == Capabilities(kind="rig", can_locate=False, realtime=True, split_step=True,
                                            input_delay_samples=1, link=True)
    with pytest.raises(dataclasses.FrozenInstanceError):
        sim.capabilities.can_locate = False  # type: ignore[misc]
    # what a rig cannot do is a dmdl error (and a NotImplementedError), not an AttributeError
    for call in (rig.dense, lambda: rig.rewind(0.0, np.zeros(4))):
        with pytest.raises(CapabilityError) as e:
            call()
        assert isinstance(e.value, DmdlError) and isinstance(e.value, NotImplementedError)
    assert sim.link_stats() is None and sim.resume() is None
    # an abstract member left out is refused when the class is instantiated
    class Half(Backend):
        def start(self, x0):  # pragma: no cover - never called
            raise AssertionError

    with pytest.raises(TypeError, match="abstract"):
        Half()  # type: ignore[abstract]


def test_a_subclass_that_keeps_no_dense_output_says_so_in_its_capabilities(rig_plan):
    sim = SimBackend(rig_plan.plant, rig_plan.rate_hz)
    sim.can_locate = False  # as bench/bench_run.py's solve_ivp backend does
    assert sim.capabilities.can_locate is False
    assert Executor(rig_plan, sim, continuous=True).continuous is False
    with pytest.raises(CapabilityError):
        sim.dense()


class StrictBackend(Backend):
    """A simulated plant behind the interface and nothing else: asking for any other attribute
    (``getattr(backend, "x", None)``, ``hasattr``) fails the test instead of answering."""

    def __init__(self, inner: Backend, caps: Capabilities | None = None) -> None:
        self._inner = inner
        self._caps = caps or inner.capabilities
        self.plant = inner.plant
        self.rate_hz = inner.rate_hz
        self.calls: list[str] = []

    def __getattr__(self, name: str) -> Any:
        raise AssertionError(f"the executor probed the backend for {name!r}, outside the interface")

    @property
    def capabilities(self) -> Capabilities:
        return self._caps

    def _call(self, name: str, *args: Any) -> Any:
        self.calls.append(name)
        return getattr(self._inner, name)(*args)

    def start(self, x0):
        return self._call("start", x0)

    def step(self, u):
        return self._call("step", u)

    def send_command(self, u):
        return self._call("send_command", u)

    def await_sample(self):
        return self._call("await_sample")

    def safe_stop(self):
        return self._call("safe_stop")

    def resume(self):
        return self._call("resume")

    def stop(self):
        return self._call("stop")

    def link_stats(self):
        return self._call("link_stats")

    def dense(self):
        return self._call("dense")

    def rewind(self, t, x):
        return self._call("rewind", t, x)


@pytest.mark.parametrize("continuous", [False, True])
def test_the_executor_uses_the_interface_only(continuous):
    # swingup.chor: guards located in continuous time (dense), --continuous rewinds the plant
    plan = plan_of(SCRIPTS / "swingup.chor")
    want = Executor(plan_of(SCRIPTS / "swingup.chor"), SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max),
                    continuous=continuous).run().to_dict()
    strict = StrictBackend(SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max))
    got = Executor(plan, strict, continuous=continuous).run().to_dict()
    assert got == want  # the same run, through the interface alone
    assert {"start", "step", "dense", "stop", "link_stats"} <= set(strict.calls)
    assert ("rewind" in strict.calls) == continuous
    assert any("t_located" in t for t in got["transitions"])


def test_the_executor_source_does_not_probe_the_backend():
    from dmdl.automaton import executor

    src = inspect.getsource(executor)
    assert "getattr(" not in src and "hasattr(" not in src


class _Order(Observer):
    def __init__(self, calls: list[str]) -> None:
        self.calls = calls

    def on_sample(self, t, j, mode, atom, x, u):
        self.calls.append("publish")


def settle_only(seconds: float):
    """rig_swingup.chor's first hold alone, for ``seconds``: a run that completes by itself."""
    plan = plan_of(SCRIPTS / "rig_swingup.chor")
    plan.atoms = [dataclasses.replace(plan.atoms[0], duration=seconds)]
    plan.duration = None
    return plan


def test_a_split_step_backend_gets_its_input_before_the_row_and_is_never_paced():
    plan = settle_only(2.0)
    on_its_clock = dataclasses.replace(SimBackend.CAPABILITIES, realtime=True, split_step=True, link=True)
    strict = StrictBackend(SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max), on_its_clock)
    ex = Executor(plan, strict, observer=_Order(strict.calls), realtime=True)
    assert ex.realtime is False  # the backend keeps its own clock: the executor does not pace it
    t0 = time.monotonic()
    res = ex.run()
    assert time.monotonic() - t0 < 1.5  # 2 s of plant time, not paced by the wall clock
    assert res.status == "completed" and res.samples == 120
    loop = [c for c in strict.calls if c in ("send_command", "publish", "await_sample", "step")]
    assert "step" not in loop
    assert loop == ["send_command", "publish", "await_sample"] * 120
    assert res.link is None  # link_stats() answered (the simulation has none)


def test_a_simulated_run_is_paced_when_asked():
    plan = settle_only(0.5)
    t0 = time.monotonic()
    res = run_plan(plan, realtime=True)
    assert res.status == "completed" and time.monotonic() - t0 >= 0.45


# -- 2. one factory: a --device value becomes a backend --------------------------------------------


def test_no_device_is_the_simulation(rig_plan):
    b = open_backend(None, rig_plan, noise=0.01, seed=3)
    assert isinstance(b, SimBackend) and b.rate_hz == 60 and b.noise == 0.01
    assert device_capabilities(None) is SimBackend.CAPABILITIES
    for device in ("/dev/ttyUSB0", "socket://127.0.0.1:5555", EMU):
        assert device_capabilities(device) is RigBackend.CAPABILITIES  # the checker's delay: 1
    with pytest.raises(ParameterError, match="need a device"):
        open_backend(None, rig_plan, offsets=["theta2=0.1"])


def test_an_emu_url_is_an_opened_rig_in_this_process(rig_plan):
    b = open_backend(EMU, rig_plan, offsets=["theta2=1deg"])
    try:
        assert isinstance(b, RigBackend)
        assert b.info is not None and b.info.sample_rate_hz == 60 and b.info.name == "dmdl-emu"
        assert b.offsets.tolist() == pytest.approx([np.radians(1.0)])
        t, x = b.start()
        assert x.shape == (4,) and abs(x[2] - (np.pi - np.radians(1.0))) < 0.01  # hanging, calibrated
        for _ in range(10):
            t1, x = b.step(np.zeros(1))
        periods = (t1 - t) * 60  # the board's clock: whole periods (more if the host was late)
        assert periods >= 10 - 1e-4 and abs(periods - round(periods)) < 1e-3
    finally:
        b.stop()
    assert b.link_stats()["disarm_acked"] is True


BAD_URLS = [
    ("nosuch://x", "unknown scheme 'nosuch'"),
    ("scoket://127.0.0.1:1", "did you mean 'socket'"),
    ("spy://loop://?file=trace.txt", "refused"),
    ("loop://?foo=1", "is not valid"),
    ("socket://127.0.0.1:1", "something listening there (dmdl rig-emulator --tcp PORT)"),
    ("/dev/does-not-exist-dmdl", "the dialout group"),
    ("emu://rotary_pendulum?rat=60", "unknown option 'rat'; did you mean 'rate'?"),
    ("emu://rotary_pendulm?rate=60", "did you mean 'rotary_pendulum'?"),
    ("emu://rotary_pendulum?rate=sixty", "option rate: expected a number, got 'sixty'"),
    ("emu://rotary_pendulum?rate=60&rate=50", "option rate is given 2 times"),
    ("emu://rotary_pendulum/extra?rate=60", "unexpected path '/extra'"),
    ("emu://rotary_pendulum?rate=60&drop=2", "drop_rate: expected a probability in [0, 1]"),
    ("emu://rotary_pendulum?rate=60&link=radio", "unknown link preset 'radio'"),
    ("emu://rotary_pendulum?rate=60&hangup-after=-1", "expected seconds >= 0"),
]


@pytest.mark.parametrize("url, words", BAD_URLS, ids=[u for u, _ in BAD_URLS])
def test_a_bad_url_is_a_link_error_that_says_what_is_wrong(rig_plan, url, words, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(LinkError) as e:
        open_backend(url, rig_plan)
    assert isinstance(e.value, DmdlError) and isinstance(e.value, OSError)
    assert words in str(e.value), str(e.value)
    if url.startswith("emu://"):
        assert "expected emu://PLANT?option=value" in str(e.value)  # the format, and the options
    elif "cannot open rig link" not in str(e.value):
        assert "socket://host:port" in str(e.value)  # a URL that is not one: what is expected instead
    assert not (tmp_path / "trace.txt").exists()


def test_a_rig_that_does_not_fit_is_refused_before_arming_with_the_url_to_fix(rig_plan):
    with pytest.raises(ParameterError, match=r"samples at 50 Hz.*the URL `rate=60`.*\(not armed\)"):
        open_backend("emu://rotary_pendulum?rate=50", rig_plan)


def test_the_known_schemes_are_pyseriais_own_lookup_with_dmdls_handler():
    known = url_schemes()
    assert {"emu", "loop", "socket", "rfc2217"} <= set(known)
    assert not {"spy", "hwgrep", "alt", "cp2110"} & set(known)
    assert "dmdl.io" in serial.protocol_handler_packages


# -- 3. emu:// through pyserial and the real CLI -----------------------------------------------------


def test_pyserial_opens_the_emulator_in_process():
    from dmdl.io.protocol_emu import Serial

    port = serial.serial_for_url("emu://rotary_pendulum?rate=60&latency=10&start=0,0,3.0,0", timeout=0.005)
    try:
        assert isinstance(port, Serial) and port.is_open
        emu = port.emulator
        assert emu is not None and emu.transport == "memory" and emu.running
        assert emu.rate_hz == 60 and emu.latency_s == pytest.approx(0.01)
        assert emu.state[2] == pytest.approx(3.0, abs=0.05)  # it starts swinging at once
        assert port.read(1) == b""  # silent until HELLO: the read times out
        tr = Transport(port, "emu://rotary_pendulum")
        tr.send(Hello())
        r = tr.recv_until(2.0, Info)
        assert r is not None and r.msg == emu.info
        assert emu.wait_for_event("HELLO received", timeout=2.0)
    finally:
        port.close()
    assert port.emulator is None and not emu.running  # closing the port stopped the emulator
    with pytest.raises(serial.SerialException):
        port.read(1)


def test_a_bad_emu_url_is_a_serial_exception_for_pyserials_users():
    with pytest.raises(serial.SerialException) as e:
        serial.serial_for_url("emu://rotary_pendulum?baudrate=9600")
    assert isinstance(e.value, EmulatorURLError) and isinstance(e.value, LinkError)
    assert "unknown option 'baudrate'" in str(e.value)


def test_the_url_options_mirror_the_emulator_command():
    u = parse_url("emu://rotary_double_pendulum?rate=100&fault_direction=both&drop=0.01&corrupt=0.002"
                  "&latency=10&baud=19200&buffer=180&watchdog=50&u-max=15&seed=7&start=up_up&name=bench"
                  "&stall-after=3&hangup_after=5&link=thesis")
    assert u.plant == "rotary_double_pendulum"
    assert u.options == {"rate_hz": 100.0, "fault_direction": "both", "drop_rate": 0.01, "corrupt_rate": 0.002,
                         "latency_s": 0.01, "baud": 19200.0, "rx_buffer": 180, "watchdog_ms": 50, "u_max": 15.0,
                         "seed": 7, "initial_state": "up_up", "name": "bench", "link": "thesis"}
    assert (u.stall_after, u.hangup_after) == (3.0, 5.0)
    assert parse_url("emu://").plant == "rotary_pendulum" and parse_url("emu://").options == {}
    # every option of `dmdl rig-emulator` but where it listens has its query key
    from dmdl.cli import build_parser
    from dmdl.io.protocol_emu import OPTIONS

    emulator = next(a for a in build_parser()._actions if hasattr(a, "choices") and a.choices
                    and "rig-emulator" in a.choices).choices["rig-emulator"]
    flags = {o[2:] for a in emulator._actions for o in a.option_strings if o.startswith("--")}
    assert flags - {"help", "pty", "tcp", "plant"} == set(OPTIONS)


def test_a_hang_up_of_the_in_process_emulator_is_a_lost_link(rig_plan):
    rig = RigBackend("emu://rotary_pendulum?rate=60&hangup-after=0.5", rig_plan.plant, rate_hz=60, u_max=20)
    try:
        rig.open()
        rig.start()
        with pytest.raises(PlantFault, match="link lost"):
            for _ in range(600):
                rig.step(np.zeros(1))
    finally:
        rig.stop()


def test_dmdl_run_on_the_in_process_emulator_completes():
    # 20 s of real time, host and board in one process: a stall of the shared machine can trip a
    # watchdog (the run then stops safely, exit 3); that is retried once.
    for attempt in (1, 2):
        proc = dmdl("run", str(RIG_SCRIPT), "--device", EMU, timeout=120)
        if proc.returncode == 3 and attempt == 1:
            continue
        break
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "completed: " in proc.stdout and re.search(r"on rotary_pendulum \(rig\), 20\.0\d\d s", proc.stdout)
    assert "ended by until in roa(balance)" in proc.stdout and "link: SAMPLE-to-COMMAND latency" in proc.stdout
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("url, words", [
    (EMU.replace("rate=", "rat="), "unknown option 'rat'; did you mean 'rate'?"),
    ("emu://rotary_pendulum?link=thesis&rate=50", "the URL `rate=60`"),
    ("scoket://127.0.0.1:5555", "did you mean 'socket'?"),
])
def test_dmdl_run_refuses_a_bad_device_url_with_exit_2(url, words):
    proc = dmdl("run", str(RIG_SCRIPT), "--device", url, timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert proc.stderr.startswith("dmdl run: error: ") and words in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_the_clis_choose_their_backend_in_one_place():
    for name in ("dmdl/cli/run.py", "dmdl/repl/session.py"):
        src = (ROOT / name).read_text()
        assert "open_backend(" in src and "RigBackend(" not in src and "SimBackend(" not in src, name
