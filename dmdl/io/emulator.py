"""A rig emulator: the DEVICE side of rig protocol v1 over a pseudo-terminal, loopback TCP or in process.

:class:`RigEmulator` stands in for a pendulum rig's controller board
(docs/protocol.md) so that the host side of dmdl can be exercised without
hardware: it simulates any catalogue plant (:func:`dmdl.plants.load`) in real time, answers
HELLO with INFO, streams SAMPLE frames at its sample rate, obeys ARM / DISARM / COMMAND, runs
the device watchdog and the safety limits, and can misbehave on purpose (byte drops and
corruption, a throttled link with a small overrunning buffer, stalls, hang-ups).

It is three parts, each with its own module and its own documentation of what it emulates:

* the **physics**, :class:`~dmdl.io.emu_plant.EmulatedPlant`: the plant integrated in real time
  under the motor driver's law (drive at the commanded acceleration, or brake to rest and hold),
  and what the board measures (motor angle and velocity, link counts);
* the **device**, :class:`~dmdl.io.emu_device.EmulatedDevice`: the protocol state machine on its
  own thread (HELLO, ARM, DISARM, COMMAND, the sample timer, the watchdog, the limits, FAULTs);
* the **link**, :class:`~dmdl.io.emu_link.EmulatedLink`: the port and the byte timing (baud, FIFO,
  latency, drops, corruption) with its two I/O threads.

This class checks the configuration, puts the three together, and is what tests and
``dmdl rig-emulator`` use.  The preset ``link="thesis"`` is the double-pendulum rig's radio
(thesis Section 3.2): 50 samples/s, 10 ms latency, 12-bit counts, 19 200 bit/s, 180-byte buffer.

Transports: ``transport="pty"`` opens a pseudo-terminal in raw mode and serves its master side;
the host opens :attr:`RigEmulator.path` (``/dev/pts/N``) as a serial device.  ``"tcp"``
listens on ``127.0.0.1:port`` (0: any free port) for one host at a time, at
:attr:`RigEmulator.url` (``socket://127.0.0.1:PORT``).  A new TCP connection starts silent until
its HELLO.  ``"memory"`` is an in-process byte pipe (:attr:`RigEmulator.memory_port`), on any OS:
the pyserial URL ``emu://PLANT?option=value&...`` (:mod:`dmdl.io.protocol_emu`) runs an emulator
on it.  :meth:`RigEmulator.hangup` closes the port for good: the device is gone.

Example
-------
>>> with RigEmulator("rotary_pendulum", link="thesis") as emu:   # doctest: +SKIP
...     print(emu.address)                                     # /dev/pts/7
...     emu.wait_for_event("DISARM received", timeout=10.0)
"""

from __future__ import annotations

__all__ = ["RigEmulator", "LINK_PRESETS", "DEFAULT_LIMITS", "BRAKE_TAU", "FAULT_DIRECTIONS", "TRANSPORTS",
           "parse_start"]

import math
import threading
import time
from collections import deque
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.errors import LinkError, ParameterError, UnknownNameError
from dmdl.io.emu_device import EmulatedDevice
from dmdl.io.emu_link import FAULT_DIRECTIONS, EmulatedLink, MemoryPort, Port, PtyPort, TcpPort
from dmdl.io.emu_plant import BRAKE_TAU, EmulatedPlant
from dmdl.io.protocol import MAX_NAME, Info, Sample, encode
from dmdl.plants import Plant, load

FloatArray = NDArray[np.float64]

LINK_PRESETS: Mapping[str, Mapping[str, float | int]] = {
    # The double pendulum's radio (thesis Section 3.2): 50 readings/s, ~10 ms delay,
    # 12-bit ADC, RS-232 at 19.2 kbit/s, a 180-byte FIFO that drops bytes on overrun.
    "thesis": {"rate_hz": 50, "latency_s": 0.010, "adc_bits": 12, "baud": 19200, "rx_buffer": 180},
}
"""Named link presets: values used for the arguments left at None."""

DEFAULT_LIMITS: tuple[float, float] = (4.0 * math.pi, 50.0)
"""The board's safe range: ``|theta1| <= 4 pi`` rad (two turns), ``|theta1_dot| <= 50`` rad/s."""

TRANSPORTS = ("pty", "tcp", "memory")
"""Where the emulated board listens: a pseudo-terminal, loopback TCP, or an in-process pipe."""

_EVENTS_KEEP = 10000


def _positive(name: str, value: Any, *, integer: bool = False, maximum: float | None = None) -> Any:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"rig emulator {name}: expected a number > 0, got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ParameterError(f"rig emulator {name}: expected a finite number > 0, got {value!r}")
    if integer:
        if v != int(v):
            raise ParameterError(f"rig emulator {name}: expected a whole number, got {value!r}")
        v = int(v)
    if maximum is not None and v > maximum:
        raise ParameterError(f"rig emulator {name}: expected at most {maximum:g}, got {value!r}")
    return v


def _probability(name: str, value: Any) -> float:
    try:
        p = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"rig emulator {name}: expected a probability in [0, 1], got {value!r}") from None
    if not 0.0 <= p <= 1.0:  # also refuses NaN
        raise ParameterError(f"rig emulator {name}: expected a probability in [0, 1], got {value!r}")
    return p


def parse_start(text: str) -> str | list[float]:
    """An initial state as text (``--start``, ``emu://...?start=``): an equilibrium's name
    (``down``) or the state's values (``0,0,3.1,0``)."""
    parts = [p for p in text.replace(",", " ").split() if p]
    if not parts:
        raise ParameterError("--start: expected an equilibrium name or state values, got an empty string")
    try:
        return [float(p) for p in parts]
    except ValueError:
        if len(parts) == 1:
            return parts[0]
        raise ParameterError(f"--start: expected a name or numbers separated by commas, got {text!r}") from None


class RigEmulator:
    """The device side of rig protocol v1, simulating a catalogue plant in real time.

    Parameters
    ----------
    plant : a :class:`~dmdl.plants.Plant` or a catalogue name (``"rotary_pendulum"``).
    transport : ``"pty"`` (a pseudo-terminal, :attr:`path`), ``"tcp"`` (:attr:`url`) or
        ``"memory"`` (in process, :attr:`memory_port`).
    port : TCP port on 127.0.0.1 (0 = a free one); only with ``transport="tcp"``.
    link : a preset of :data:`LINK_PRESETS` (``"thesis"``) for the arguments left at None.
    rate_hz : samples per second (default 50).
    u_max : the device's clamp on COMMAND (default the plant's bound on its first input).
    adc_bits : resolution of the link counts (default 12, as the thesis's ADC).
    watchdog_ms : the device watchdog (default 100, the protocol's).
    latency_s : added delay of the device-to-host stream (default 0).
    baud : bits/s of each direction (None = unthrottled).
    rx_buffer : FIFO bytes in front of each wire, dropping on overrun (None = unlimited).
    drop_rate, corrupt_rate : per-byte probabilities of loss and corruption on the air.
    fault_direction : where those act: ``"to_host"``, ``"to_device"`` or ``"both"``.
    seed : seed of the fault injection's random generators.
    initial_state : a state vector or an equilibrium's name (default ``"down"`` or
        ``"down_down"`` if the plant has one, else its first equilibrium, else zeros).
    name : INFO's device name (at most 16 ASCII characters).
    limits : ``(max |theta1| rad, max |theta1_dot| rad/s)``, either may be None; None = no limits.

    Attributes
    ----------
    physics, device, link : the three parts (see the module docstring); ``link`` is None until
        :meth:`start`.
    """

    def __init__(
        self,
        plant: Plant | str = "rotary_pendulum",
        *,
        transport: Literal["pty", "tcp", "memory"] = "pty",
        port: int = 0,
        link: str | None = None,
        rate_hz: float | None = None,
        u_max: float | None = None,
        adc_bits: int | None = None,
        watchdog_ms: int = 100,
        latency_s: float | None = None,
        baud: float | None = None,
        rx_buffer: int | None = None,
        drop_rate: float = 0.0,
        corrupt_rate: float = 0.0,
        fault_direction: str = "to_host",
        seed: int = 0,
        initial_state: ArrayLike | str | None = None,
        name: str = "dmdl-emu",
        limits: tuple[float | None, float | None] | None = DEFAULT_LIMITS,
    ) -> None:
        self.plant: Plant = load(plant) if isinstance(plant, str) else plant
        if not isinstance(self.plant, Plant):
            raise ParameterError(f"rig emulator plant: expected a Plant or a catalogue name, got {plant!r}")
        if transport not in TRANSPORTS:
            raise UnknownNameError("rig emulator transport", str(transport), TRANSPORTS)
        self.transport = transport
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ParameterError(f"rig emulator port: expected an integer in 0..65535, got {port!r}")
        self._port_req = port

        preset: Mapping[str, float | int] = {}
        if link is not None:
            if link not in LINK_PRESETS:
                raise UnknownNameError("link preset", str(link), LINK_PRESETS)
            preset = LINK_PRESETS[link]
        self.link_preset = link

        def pick(value: Any, key: str, default: Any) -> Any:
            return value if value is not None else preset.get(key, default)

        rate = _positive("rate_hz", pick(rate_hz, "rate_hz", 50), maximum=65535)
        if rate != int(rate):
            raise ParameterError(f"rig emulator rate_hz: INFO carries a whole number (u16), got {rate_hz!r}")
        self.rate_hz: int = int(rate)
        self.period = 1.0 / self.rate_hz
        self.u_max = float(_positive("u_max", self.plant.u_max[0] if u_max is None else u_max))
        self.adc_bits: int = _positive("adc_bits", pick(adc_bits, "adc_bits", 12), integer=True, maximum=16)
        self.watchdog_ms: int = _positive("watchdog_ms", watchdog_ms, integer=True, maximum=65535)
        lat = pick(latency_s, "latency_s", 0.0)
        try:
            lat = float(lat)
        except (TypeError, ValueError):
            lat = float("nan")
        if not (math.isfinite(lat) and lat >= 0.0):
            raise ParameterError(f"rig emulator latency_s: expected a finite number >= 0, got {latency_s!r}")
        self.latency_s = lat
        b = pick(baud, "baud", None)
        self.baud: float | None = None if b is None else float(_positive("baud", b))
        rb = pick(rx_buffer, "rx_buffer", None)
        self.rx_buffer: int | None = None if rb is None else _positive("rx_buffer", rb, integer=True)
        self.drop_rate = _probability("drop_rate", drop_rate)
        self.corrupt_rate = _probability("corrupt_rate", corrupt_rate)
        if fault_direction not in FAULT_DIRECTIONS:
            raise UnknownNameError("fault direction", str(fault_direction), FAULT_DIRECTIONS)
        self.fault_direction = fault_direction
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise ParameterError(f"rig emulator seed: expected an integer, got {seed!r}")
        self.seed = seed
        try:
            raw_name = name.encode("ascii")
        except (UnicodeEncodeError, AttributeError):
            raise ParameterError(f"rig emulator name: expected ASCII text, got {name!r}") from None
        if len(raw_name) > MAX_NAME:
            raise ParameterError(f"rig emulator name: expected at most {MAX_NAME} ASCII characters, got {len(raw_name)}")
        self.name = name
        self.limits = self._check_limits(limits)
        self._initial_state = initial_state
        self._events: deque[tuple[float, str]] = deque(maxlen=_EVENTS_KEEP)
        self._event_cond = threading.Condition()
        self._t0 = 0.0
        # the physics checks the initial state and the channels: an error here, not at start()
        self.physics = EmulatedPlant(self.plant, initial_state, u_max=self.u_max, log=self._log)
        self._fresh(physics=False)

    # -- construction helpers ----------------------------------------------------------------

    @staticmethod
    def _check_limits(limits: Any) -> tuple[float | None, float | None]:
        if limits is None:
            return (None, None)
        try:
            a, v = limits
        except (TypeError, ValueError):
            raise ParameterError(
                f"rig emulator limits: expected (max |theta1|, max |theta1_dot|) or None, got {limits!r}"
            ) from None
        out = []
        for what, x in (("angle", a), ("velocity", v)):
            out.append(None if x is None else float(_positive(f"{what} limit", x)))
        return (out[0], out[1])

    def _fresh(self, *, physics: bool) -> None:
        """A new device, no port and no link (construction); with ``physics``, also the plant
        back at its initial state and an empty event log (a start after a stop or a hang-up)."""
        if physics:
            self.physics = EmulatedPlant(self.plant, self._initial_state, u_max=self.u_max, log=self._log)
            with self._event_cond:
                self._events.clear()
        self._port: Port | None = None
        self.link: EmulatedLink | None = None
        self._threads: list[threading.Thread] = []
        self._running = threading.Event()
        self.device = EmulatedDevice(self.physics, rate_hz=self.rate_hz, u_max=self.u_max, adc_bits=self.adc_bits,
                                     watchdog_ms=self.watchdog_ms, name=self.name, limits=self.limits,
                                     transmit=self._transmit, log=self._log)

    def _transmit(self, wire: bytes) -> None:
        link = self.link
        if link is not None:
            link.transmit(wire)

    def _log(self, text: str) -> None:
        with self._event_cond:
            self._events.append((round(time.monotonic() - self._t0, 6), text))
            self._event_cond.notify_all()

    # -- public API ----------------------------------------------------------------------------

    @property
    def channels(self) -> int:
        """INFO ``channels``: the number of link angles in each SAMPLE."""
        return len(self.physics.channel_names)

    @property
    def channel_names(self) -> tuple[str, ...]:
        """The states sent as link counts, in order (``theta2``, ``theta3``)."""
        return self.physics.channel_names

    @property
    def motor_state(self) -> str | None:
        """The state the board reads as the motor angle (``theta1``), or None."""
        return self.physics.motor_state

    @property
    def info(self) -> Info:
        """The INFO message this device answers HELLO with."""
        return self.device.info

    @property
    def address(self) -> str:
        """What the host opens: the pty's slave path or ``socket://127.0.0.1:PORT``
        (``"in-process"`` for the memory transport: the host uses :attr:`memory_port`)."""
        if self._port is None:
            raise LinkError("rig emulator: not started (call start() first)")
        return self._port.address

    @property
    def path(self) -> str:
        """The pseudo-terminal's slave path (``/dev/pts/N``), for ``transport="pty"``."""
        if not isinstance(self._port, PtyPort):
            raise LinkError(f"rig emulator: no pseudo-terminal (transport {self.transport!r}, started: {self.running})")
        return self._port.path

    @property
    def url(self) -> str:
        """The host's URL: ``socket://127.0.0.1:PORT`` for TCP, the device path for a pty."""
        return self.address

    @property
    def port(self) -> int:
        """The TCP port listened on, for ``transport="tcp"``."""
        if not isinstance(self._port, TcpPort):
            raise LinkError(f"rig emulator: no TCP port (transport {self.transport!r}, started: {self.running})")
        return self._port.port

    @property
    def memory_port(self) -> MemoryPort:
        """The in-process pipe (its ``host_*`` methods are the host's end), for ``transport="memory"``."""
        if not isinstance(self._port, MemoryPort):
            raise LinkError(f"rig emulator: no in-process port (transport {self.transport!r}, started: {self.running})")
        return self._port

    @property
    def start_time(self) -> float:
        """``time.monotonic()`` at :meth:`start`: the zero of SAMPLE's ``device_time_us``."""
        return self._t0

    @property
    def running(self) -> bool:
        return self._running.is_set()

    @property
    def stalled(self) -> bool:
        return self.device.stalled

    @property
    def hung_up(self) -> bool:
        return self.link is not None and self.link.hung_up.is_set()

    @property
    def state(self) -> FloatArray:
        """The plant's state at the device's last integration step (a copy)."""
        return self.physics.state

    @property
    def events(self) -> list[tuple[float, str]]:
        """The event log: ``(seconds since start, text)``, e.g. ``(3.2, "DISARM received")``."""
        with self._event_cond:
            return list(self._events)

    @property
    def sent_frames(self) -> dict[int, bytes]:
        """The most recent frames the device sent, ``seq -> wire bytes`` (before link faults)."""
        return self.device.sent_frames

    # the device's counters, read by tests and the CLI (written by the device's thread only)

    @property
    def armed(self) -> bool:
        return self.device.armed

    @property
    def hello_count(self) -> int:
        return self.device.hello_count

    @property
    def arm_count(self) -> int:
        return self.device.arm_count

    @property
    def disarm_count(self) -> int:
        return self.device.disarm_count

    @property
    def commands_received(self) -> int:
        return self.device.commands_received

    @property
    def commands_ignored(self) -> int:
        return self.device.commands_ignored

    @property
    def last_command(self) -> float | None:
        return self.device.last_command

    @property
    def frames_bad(self) -> int:
        return self.device.frames_bad

    @property
    def samples_sent(self) -> int:
        return self.device.samples_sent

    @property
    def frames_sent(self) -> int:
        return self.device.frames_sent

    @property
    def watchdog_trips(self) -> int:
        return self.device.watchdog_trips

    @property
    def limit_trips(self) -> int:
        return self.device.limit_trips

    @property
    def missed_ticks(self) -> int:
        return self.device.missed_ticks

    @property
    def faults_sent(self) -> list[tuple[int, int]]:
        return self.device.faults_sent

    @property
    def tx_lost_bytes(self) -> int:
        """Bytes the port would not take (the host not reading)."""
        return self.link.tx_lost_bytes if self.link is not None else 0

    def counters(self) -> dict[str, object]:
        """A snapshot of the counters (commands, arming, frames, link losses)."""
        d = self.device
        link = self.link.counters() if self.link is not None else {
            k: 0 for k in ("tx_lost_bytes", "to_host_overrun", "to_host_dropped", "to_host_corrupted",
                           "to_device_overrun", "to_device_dropped", "to_device_corrupted")}
        return {
            "armed": d.armed,
            "hello_count": d.hello_count,
            "arm_count": d.arm_count,
            "disarm_count": d.disarm_count,
            "commands_received": d.commands_received,
            "commands_ignored": d.commands_ignored,
            "last_command": d.last_command,
            "frames_bad": d.frames_bad,
            "samples_sent": d.samples_sent,
            "frames_sent": d.frames_sent,
            "watchdog_trips": d.watchdog_trips,
            "limit_trips": d.limit_trips,
            "missed_ticks": d.missed_ticks,
            **link,
        }

    def frame_bytes(self) -> int:
        """Wire bytes of one SAMPLE (COBS + delimiter), for link budgets: ``10 x this / baud`` s."""
        probe = Sample(0xFFFFFFFF, 0xFF, 1.0, 1.0, tuple([0xFFFF] * self.channels))
        return len(encode(probe, 0xFFFF))

    def wait_for_event(self, text: str, timeout: float = 5.0) -> bool:
        """Wait until an event containing ``text`` is logged; True if it was (within ``timeout``)."""
        deadline = time.monotonic() + timeout
        with self._event_cond:
            while True:
                if any(text in e for _, e in self._events):
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._event_cond.wait(left)

    def start(self) -> RigEmulator:
        """Open the port and start the device; returns ``self``."""
        if self.running:
            return self
        if self._port is not None:
            self._fresh(physics=True)  # started before: the board powers up again
        port: Port
        if self.transport == "pty":
            port = PtyPort()
        elif self.transport == "tcp":
            port = TcpPort(self._port_req)
        else:
            port = MemoryPort()
        self._port = port
        self.link = EmulatedLink(port, baud=self.baud, rx_buffer=self.rx_buffer, latency_s=self.latency_s,
                                 drop_rate=self.drop_rate, corrupt_rate=self.corrupt_rate,
                                 fault_direction=self.fault_direction, seed=self.seed,
                                 deliver=self.device.deliver, log=self._log)
        self._t0 = time.monotonic()
        self.physics.start_clock(self._t0)
        self._running.set()
        self._log(f"started: {self.plant.name} on {port.address}, {self.rate_hz} Hz, {self.channels} channel(s)")
        device = threading.Thread(target=self.device.run, args=(self._t0, self._running),
                                  name="rig-emulator-device", daemon=True)
        self._threads = [device, *self.link.threads(self._running)]
        for th in self._threads:
            th.start()
        return self

    def stop(self) -> None:
        """Stop the device and close the port (idempotent)."""
        if not self._running.is_set() and not self._threads:
            return
        self._running.clear()
        if self.link is not None:
            self.link.wake()
        self.device.deliver(time.monotonic(), "wake")
        for th in self._threads:
            if th is not threading.current_thread():
                th.join(timeout=2.0)
        self._threads = []
        if self._port is not None:
            self._port.close()
        self._log("stopped")

    def stall(self) -> None:
        """Stop sending SAMPLEs (the port stays open; commands are still processed)."""
        self.device.stalled = True
        self._log("stalled: SAMPLEs stopped")

    def resume(self) -> None:
        """Undo :meth:`stall`."""
        self.device.stalled = False
        self._log("resumed: SAMPLEs again")

    def hangup(self, timeout: float = 1.0) -> None:
        """Close the port for good (pty master / TCP connection and listener / the in-process
        pipe): the device is gone."""
        if self.link is None:
            raise LinkError("rig emulator: not started (call start() first)")
        self.link.hangup(timeout)

    def __enter__(self) -> RigEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def __repr__(self) -> str:
        where = self._port.address if self._port is not None else "not started"
        return f"RigEmulator({self.plant.name!r}, {self.transport}, {where}, {self.rate_hz} Hz)"
