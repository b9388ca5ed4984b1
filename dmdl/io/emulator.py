"""A rig emulator: the DEVICE side of rig protocol v1 over a pseudo-terminal or loopback TCP.

:class:`RigEmulator` stands in for a pendulum rig's controller board
(docs/protocol.md) so that the host side of dmdl can be exercised without
hardware: it simulates any catalogue plant (:func:`dmdl.plants.load`) in real time, answers
HELLO with INFO, streams SAMPLE frames at its sample rate, obeys ARM / DISARM / COMMAND, runs
the device watchdog and the safety limits, and can misbehave on purpose (byte drops and
corruption, a throttled link with a small overrunning buffer, stalls, hang-ups).

The device, as emulated
-----------------------
* **Dynamics.**  Between events the plant ``xdot = f(x, u)`` is integrated under the held
  input with the simulated backend's error-controlled DOP853 (``rtol = 1e-9``; compiled, as
  :class:`~dmdl.plants.integrate.NativeIntegrator`, when the C extension is built and the
  plant has a C model), and with ``scipy.integrate.solve_ivp`` (RK45, ``rtol = 1e-9``) while the
  disarmed velocity servo below makes ``u`` depend on the state.  A COMMAND takes
  effect the moment its last byte reaches the device (as on a motor driver), clamped to
  ``u_max``; a multi-input plant gets ``u`` on its first input and 0 on the others.  Angles are
  not wrapped inside the simulation, so the motor angle of a SAMPLE is the motor's unwrapped
  (multi-turn) angle; the link counts are absolute (wrapped), like the thesis's resolvers.
* **Channels** (INFO ``channels``; SAMPLE counts): the *motor* is the state ``theta1`` (or
  ``theta`` for the double integrator), its velocity ``theta1_dot`` (or, when the model has no
  velocity state, e.g. the kinematic torus, the rate ``f(x, u)`` of the motor angle).  The
  channels are every other angle state, in state order: ``theta2`` (and ``theta3``) for the
  rotary and cart pendulums (1 for ``rotary_pendulum``, 2 for ``rotary_double_pendulum``), the
  pendulum's ``x`` for ``pendulum`` (no motor: motor angle and velocity read 0), ``theta2`` for
  the torus, none for the double integrator and the counter.  A count is the state's value in
  the model's own convention (0 = up, pi = down on the rigs), ``round(2^bits angle / 2 pi)``
  wrapped to ``[0, 2^bits)`` (:func:`dmdl.io.protocol.angle_to_counts`).
* **Disarmed** (at power-up, after DISARM, a watchdog or a limit fault) the motor is brought to
  rest and held: a velocity servo ``u = clip(-theta1_dot / (tau b), -u_max, u_max)`` with
  ``tau = 0.05 s`` and ``b = d(theta1_ddot)/du`` (1 on every motor-driven model of the thesis)
  decelerates at most at ``u_max`` and then holds ``theta1_dot = 0``.  Plants without a motor
  velocity get ``u = 0``.  COMMANDs are ignored (counted in ``commands_ignored``).
* **Watchdog** (docs/protocol.md, "Watchdogs"): armed and no valid COMMAND for ``watchdog_ms``
  since ARM or the last COMMAND: the device disarms, sets status bit 2 until the next ARM,
  and sends FAULT(1, 0).  The check runs on its own deadline, not only at sample ticks.
* **Limits**: armed and ``|theta1| > limits[0]`` or ``|theta1_dot| > limits[1]`` at a sample:
  the device disarms and sends FAULT(2, 1) for the angle, FAULT(2, 2) for the velocity.
* **Host frame errors**: a bad frame (COBS, length or CRC error), a good frame that is not a
  host-to-device v1 message, or a COMMAND with a non-finite ``u`` is dropped and counted
  (``frames_bad``).  FAULT(3, n) reports them at most once per second: at once if no FAULT(3)
  went out in the last second, otherwise when that second is over; ``n`` is the count since
  the previous FAULT(3), saturating at 255.
* **Sampling** runs on ``time.monotonic`` at ``rate_hz`` once a HELLO has arrived (armed or not);
  ``device_time_us`` is the scheduled sample time since :meth:`RigEmulator.start`.  A tick
  missed by more than one period (an overloaded machine) is skipped and counted
  (``missed_ticks``), as a real board that overran its loop would.

The link, as emulated
---------------------
Each direction is a full-duplex 8N1 UART of ``baud`` bits/s (None: unthrottled; one byte takes
10 / baud seconds on the wire) in front of a FIFO of ``rx_buffer`` bytes that, like the
thesis's radio whose ADC ignores CTS (Section 3.2), *drops the arriving bytes* when full.
``latency_s`` delays the device-to-host stream only: the thesis measured its 10 ms on the
sensor radio, while the motor was commanded over RS-485 at 8.3 kHz.  ``drop_rate`` and
``corrupt_rate`` act per byte on the air (after the FIFO; a dropped byte still takes its wire
time), on the direction(s) chosen by ``fault_direction`` (``"to_host"``, the default,
``"to_device"`` or ``"both"``); a corrupted byte is XORed with a random non-zero mask.  The
preset ``link="thesis"`` is the double-pendulum rig's radio (thesis Section 3.2): 50 samples/s,
10 ms latency, 12-bit counts, 19 200 bit/s, 180-byte buffer.  Not modelled: the radio's
half-duplex turn-around, preamble and TX hold-off (folded into the latency).

Transports: ``transport="pty"`` opens a pseudo-terminal in raw mode and serves its master side;
the host opens :attr:`RigEmulator.path` (``/dev/pts/N``) as a serial device.  ``"tcp"``
listens on ``127.0.0.1:port`` (0: any free port) for one host at a time, at
:attr:`RigEmulator.url` (``socket://127.0.0.1:PORT``).  A new TCP connection starts silent until
its HELLO.  :meth:`RigEmulator.hangup` closes the port for good (pty master, or the TCP
connection and listener): the device is gone.

Example
-------
>>> with RigEmulator("rotary_pendulum", link="thesis") as emu:   # doctest: +SKIP
...     print(emu.address)                                     # /dev/pts/7
...     emu.wait_for_event("DISARM received", timeout=10.0)
"""

from __future__ import annotations

__all__ = ["RigEmulator", "LINK_PRESETS", "DEFAULT_LIMITS", "BRAKE_TAU", "FAULT_DIRECTIONS"]

import errno
import math
import os
import queue
import random
import select
import socket
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.integrate import solve_ivp

from dmdl.errors import DmdlError, LinkError, ParameterError, ShapeError, UnknownNameError
from dmdl.io.framing import FrameDecoder
from dmdl.io.protocol import (
    ARM,
    COMMAND,
    DISARM,
    FAULT_FRAME_ERRORS,
    FAULT_LIMIT,
    FAULT_WATCHDOG,
    HELLO,
    MAX_CHANNELS,
    MAX_NAME,
    PROTO_VERSION,
    STATUS_ARMED,
    STATUS_CLAMPED,
    STATUS_WATCHDOG,
    Ack,
    Fault,
    Info,
    Message,
    Sample,
    SeqCounter,
    angle_to_counts,
    decode,
    encode,
)
from dmdl.plants import Plant, load
from dmdl.plants.integrate import NativeIntegrator, SampleIntegrator

FloatArray = NDArray[np.float64]

LINK_PRESETS: Mapping[str, Mapping[str, float | int]] = {
    # The double pendulum's radio (thesis Section 3.2): 50 readings/s, ~10 ms delay,
    # 12-bit ADC, RS-232 at 19.2 kbit/s, a 180-byte FIFO that drops bytes on overrun.
    "thesis": {"rate_hz": 50, "latency_s": 0.010, "adc_bits": 12, "baud": 19200, "rx_buffer": 180},
}
"""Named link presets: values used for the arguments left at None."""

DEFAULT_LIMITS: tuple[float, float] = (4.0 * math.pi, 50.0)
"""The board's safe range: ``|theta1| <= 4 pi`` rad (two turns), ``|theta1_dot| <= 50`` rad/s."""

BRAKE_TAU = 0.05
"""Time constant (s) of the disarmed motor's velocity servo (bring to rest, then hold)."""

FAULT_DIRECTIONS = ("to_host", "to_device", "both")

_FAULT3_INTERVAL = 1.0  # s between FAULT(3) reports
_POLL = 0.02  # s: the I/O threads' longest wait, so stop() and hangup() act promptly
_SENT_KEEP = 8192  # frames kept for tests (seq -> wire bytes)
_EVENTS_KEEP = 10000
_RTOL, _ATOL = 1e-9, 1e-10


@dataclass
class _Segment:
    """The plant integrated from ``t0`` to ``t1`` under one control law: the end state, and the
    states in between on demand (``at``, built at its first use: most segments never need it)."""

    t0: float
    t1: float
    x1: FloatArray
    _dense: Callable[[], Callable[[float], FloatArray]] | None = None
    _at: Callable[[float], FloatArray] | None = None

    def at(self, t: float) -> FloatArray:
        if self._at is None:
            if self._dense is None:
                raise ValueError("this segment kept no dense output")
            self._at = self._dense()
        return np.asarray(self._at(t), dtype=float)


# -- the link: one direction of a throttled, lossy UART --------------------------------------


class _Link:
    """One direction of the emulated link: FIFO of ``capacity`` bytes, ``baud`` wire, latency, errors.

    ``push(data, now)`` schedules each byte's delivery time; ``pop_due(now)`` returns the bytes
    whose time has come.  Thread-safe (one lock; ``cond`` is notified on push).
    """

    def __init__(
        self,
        baud: float | None,
        capacity: int | None,
        latency: float,
        drop_rate: float,
        corrupt_rate: float,
        rng: random.Random,
    ) -> None:
        self.byte_time = 10.0 / baud if baud else 0.0  # 8N1: start + 8 data + stop bits
        self.capacity = capacity
        self.latency = latency
        self.drop_rate = drop_rate
        self.corrupt_rate = corrupt_rate
        self.rng = rng
        self.cond = threading.Condition()
        self._q: deque[tuple[float, int]] = deque()
        self._wire_free = 0.0
        self.overrun = 0  # bytes refused by the full FIFO
        self.dropped = 0  # bytes lost on the air
        self.corrupted = 0

    def push(self, data: bytes, now: float) -> None:
        bt = self.byte_time
        with self.cond:
            for b in data:
                if bt and self.capacity is not None:
                    # Bytes still in the FIFO = wire time still owed / byte time.
                    occupancy = math.ceil((self._wire_free - now) / bt - 1e-9) if self._wire_free > now else 0
                    if occupancy >= self.capacity:
                        self.overrun += 1
                        continue
                start = max(now, self._wire_free)
                self._wire_free = start + bt
                if self.drop_rate and self.rng.random() < self.drop_rate:
                    self.dropped += 1
                    continue
                if self.corrupt_rate and self.rng.random() < self.corrupt_rate:
                    b ^= self.rng.randrange(1, 256)
                    self.corrupted += 1
                self._q.append((self._wire_free + self.latency, b))
            self.cond.notify_all()

    def next_due(self) -> float | None:
        with self.cond:
            return self._q[0][0] if self._q else None

    def pop_due(self, now: float) -> bytes:
        out = bytearray()
        with self.cond:
            q = self._q
            while q and q[0][0] <= now:
                out.append(q.popleft()[1])
        return bytes(out)

    def clear(self) -> None:
        with self.cond:
            self._q.clear()


# -- transports ------------------------------------------------------------------------------


class _PtyPort:
    """The master side of a raw pseudo-terminal; the host opens :attr:`path`."""

    kind = "pty"

    def __init__(self) -> None:
        try:
            self.master, self.slave = os.openpty()
            # Raw mode on the slave: no echo, no line editing, no CR/LF translation, 8 bits.
            tty.setraw(self.slave)
            self.path = os.ttyname(self.slave)
        except OSError as exc:
            raise LinkError(f"rig emulator: cannot open a pseudo-terminal ({exc})") from None
        os.set_blocking(self.master, False)
        self.closed = False
        self._lock = threading.Lock()  # write and close exclude each other: no write to a reused fd

    @property
    def address(self) -> str:
        return self.path

    def wait_fds(self) -> list[int]:
        return [] if self.closed else [self.master]

    def read(self) -> tuple[bytes, str | None]:
        try:
            return os.read(self.master, 4096), None
        except BlockingIOError:
            return b"", None
        except OSError as exc:
            # EIO: no process holds the slave; we keep our own slave fd open, so only transient.
            if exc.errno == errno.EIO:
                return b"", None
            raise

    def write(self, data: bytes) -> int:
        with self._lock:
            if self.closed:
                return 0
            try:
                return os.write(self.master, data)
            except (BlockingIOError, InterruptedError):
                return 0  # nobody reads and the tty buffer is full: the bytes are lost, as on a UART
            except OSError:
                return 0

    @property
    def connected(self) -> bool:
        return not self.closed

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            for fd in (self.master, self.slave):
                try:
                    os.close(fd)
                except OSError:
                    pass


class _TcpPort:
    """A loopback TCP server for one host at a time (``socket://127.0.0.1:PORT``)."""

    kind = "tcp"

    def __init__(self, port: int) -> None:
        try:
            self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.listener.bind(("127.0.0.1", port))
            self.listener.listen(1)
        except OSError as exc:
            raise LinkError(f"rig emulator: cannot listen on 127.0.0.1:{port} ({exc})") from None
        self.listener.setblocking(False)
        self.port = self.listener.getsockname()[1]
        self.conn: socket.socket | None = None
        self.closed = False
        self._wlock = threading.Lock()

    @property
    def address(self) -> str:
        return f"socket://127.0.0.1:{self.port}"

    def wait_fds(self) -> list[int]:
        if self.closed:
            return []
        return [self.conn.fileno()] if self.conn is not None else [self.listener.fileno()]

    def read(self) -> tuple[bytes, str | None]:
        if self.closed:
            return b"", None
        if self.conn is None:
            try:
                conn, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return b"", None
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._wlock:
                self.conn = conn
            return b"", "connected"
        try:
            data = self.conn.recv(4096)
        except (BlockingIOError, InterruptedError):
            return b"", None
        except OSError:
            data = b""
        if not data:
            self._drop_conn()
            return b"", "disconnected"
        return data, None

    def write(self, data: bytes) -> int:
        with self._wlock:
            if self.conn is None:
                return 0
            try:
                return self.conn.send(data)
            except (BlockingIOError, InterruptedError):
                return 0
            except OSError:
                return 0

    @property
    def connected(self) -> bool:
        return self.conn is not None

    def _drop_conn(self) -> None:
        with self._wlock:
            if self.conn is not None:
                try:
                    self.conn.close()
                except OSError:
                    pass
                self.conn = None

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._drop_conn()
            try:
                self.listener.close()
            except OSError:
                pass


# -- the emulator ----------------------------------------------------------------------------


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


class RigEmulator:
    """The device side of rig protocol v1, simulating a catalogue plant in real time.

    Parameters
    ----------
    plant : a :class:`~dmdl.plants.Plant` or a catalogue name (``"rotary_pendulum"``).
    transport : ``"pty"`` (a pseudo-terminal, :attr:`path`) or ``"tcp"`` (:attr:`url`).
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
    """

    def __init__(
        self,
        plant: Plant | str = "rotary_pendulum",
        *,
        transport: Literal["pty", "tcp"] = "pty",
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
        if transport not in ("pty", "tcp"):
            raise UnknownNameError("rig emulator transport", str(transport), ("pty", "tcp"))
        self.transport = transport
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ParameterError(f"rig emulator port: expected an integer in 0..65535, got {port!r}")
        self._port_req = port

        preset: Mapping[str, float | int] = {}
        if link is not None:
            if link not in LINK_PRESETS:
                raise UnknownNameError("link preset", str(link), LINK_PRESETS)
            preset = LINK_PRESETS[link]
        self.link = link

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

        # What the board measures (module docstring, "Channels").
        names = self.plant.state_names
        motor = "theta1" if "theta1" in names else ("theta" if "theta" in names else None)
        self.motor_state: str | None = motor
        self._i_motor = names.index(motor) if motor else None
        vel = f"{motor}_dot" if motor else None
        self._i_vel = names.index(vel) if vel and vel in names else None
        self.channel_names: tuple[str, ...] = tuple(s for s in names if s in self.plant.angles and s != motor)
        if len(self.channel_names) > MAX_CHANNELS:
            raise ParameterError(
                f"rig emulator: a SAMPLE carries at most {MAX_CHANNELS} channels, {self.plant.name} has "
                f"{len(self.channel_names)}"
            )
        self._i_channels = [names.index(s) for s in self.channel_names]

        self._x0 = self._initial(initial_state)
        # Gain of the input on the motor's acceleration, for the disarmed velocity servo.
        self._brake_gain = 0.0
        if self._i_vel is not None:
            _, B = self.plant.linearize(self._x0, np.zeros(self.plant.n_inputs))
            gain = float(B[self._i_vel, 0])
            self._brake_gain = gain if abs(gain) > 1e-9 else 0.0

        self._reset_runtime()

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

    def _initial(self, initial_state: ArrayLike | str | None) -> FloatArray:
        p = self.plant
        if initial_state is None:
            # Hanging at rest, as a rig is when powered up: "down" (or "down_down"), else the
            # first equilibrium, else the origin.
            eq = p.equilibria
            for key in ("down", "down_down"):
                if key in eq:
                    return eq[key]
            return next(iter(eq.values())) if eq else np.zeros(p.n_states)
        if isinstance(initial_state, str):
            return p.equilibrium(initial_state)
        try:
            x = np.asarray(initial_state, dtype=float)
        except (TypeError, ValueError):
            raise ParameterError(f"rig emulator initial_state: expected numbers, got {initial_state!r}") from None
        if x.shape != (p.n_states,):
            raise ShapeError(
                f"rig emulator initial_state of {p.name}: expected shape ({p.n_states},) "
                f"({', '.join(p.state_names)}), got {x.shape}"
            )
        if not np.all(np.isfinite(x)):
            raise ParameterError(f"rig emulator initial_state: expected finite values, got {x.tolist()}")
        return x.copy()

    def _reset_runtime(self) -> None:
        self._port: _PtyPort | _TcpPort | None = None
        self._threads: list[threading.Thread] = []
        self._running = threading.Event()
        self._hangup_req = threading.Event()
        self._hung_up = threading.Event()
        self._inbox: queue.Queue[tuple[float, str, Any]] = queue.Queue()
        to_host = self.fault_direction in ("to_host", "both")
        to_dev = self.fault_direction in ("to_device", "both")
        self._tx = _Link(
            self.baud, self.rx_buffer, self.latency_s,
            self.drop_rate if to_host else 0.0, self.corrupt_rate if to_host else 0.0,
            random.Random(self.seed),
        )
        self._rx = _Link(
            self.baud, self.rx_buffer, 0.0,
            self.drop_rate if to_dev else 0.0, self.corrupt_rate if to_dev else 0.0,
            random.Random(self.seed + 1),
        )
        self._decoder = FrameDecoder()
        self._seq = SeqCounter()
        self._sent: deque[tuple[int, bytes]] = deque(maxlen=_SENT_KEEP)
        self._events: deque[tuple[float, str]] = deque(maxlen=_EVENTS_KEEP)
        self._event_cond = threading.Condition()
        self._t0 = 0.0
        # device state (written by the device thread only)
        self._x = self._x0.copy()
        self._t_sim = 0.0
        self._seg: _Segment | None = None  # integrated ahead of the device's time (see _prefetch)
        # the held-input integrator: one step size carried from segment to segment, as in the
        # simulated backend; compiled when the extension is built and the plant has a C model
        self._held: NativeIntegrator | SampleIntegrator = (
            NativeIntegrator.for_plant(self.plant, rtol=_RTOL, atol=_ATOL)
            or SampleIntegrator(self.plant.rhs(), rtol=_RTOL, atol=_ATOL))
        self._u_cmd = 0.0
        self._streaming = False
        self._stalled = False
        self._clamped = False
        self._wd_tripped = False
        self._last_cmd_t = 0.0
        self._bad_pending = 0
        self._last_fault3 = -math.inf
        self._k = 1
        self._next_tick = math.inf
        self._wd_s = self.watchdog_ms / 1000.0
        # counters readable by tests
        self.armed = False
        self.hello_count = 0
        self.arm_count = 0
        self.disarm_count = 0
        self.commands_received = 0
        self.commands_ignored = 0
        self.last_command: float | None = None
        self.frames_bad = 0
        self.samples_sent = 0
        self.frames_sent = 0
        self.watchdog_trips = 0
        self.limit_trips = 0
        self.missed_ticks = 0
        self.tx_lost_bytes = 0  # bytes the port would not take (host not reading)
        self.faults_sent: list[tuple[int, int]] = []

    # -- public API ----------------------------------------------------------------------------

    @property
    def channels(self) -> int:
        """INFO ``channels``: the number of link angles in each SAMPLE."""
        return len(self.channel_names)

    @property
    def info(self) -> Info:
        """The INFO message this device answers HELLO with."""
        return Info(
            proto=PROTO_VERSION,
            channels=self.channels,
            adc_bits=self.adc_bits,
            flags=0,
            sample_rate_hz=self.rate_hz,
            watchdog_ms=self.watchdog_ms,
            u_max=self.u_max,
            name=self.name,
        )

    @property
    def address(self) -> str:
        """What the host opens: the pty's slave path or ``socket://127.0.0.1:PORT``."""
        if self._port is None:
            raise LinkError("rig emulator: not started (call start() first)")
        return self._port.address

    @property
    def path(self) -> str:
        """The pseudo-terminal's slave path (``/dev/pts/N``), for ``transport="pty"``."""
        if not isinstance(self._port, _PtyPort):
            raise LinkError(f"rig emulator: no pseudo-terminal (transport {self.transport!r}, started: {self.running})")
        return self._port.path

    @property
    def url(self) -> str:
        """The host's URL: ``socket://127.0.0.1:PORT`` for TCP, the device path for a pty."""
        return self.address

    @property
    def port(self) -> int:
        """The TCP port listened on, for ``transport="tcp"``."""
        if not isinstance(self._port, _TcpPort):
            raise LinkError(f"rig emulator: no TCP port (transport {self.transport!r}, started: {self.running})")
        return self._port.port

    @property
    def start_time(self) -> float:
        """``time.monotonic()`` at :meth:`start`: the zero of SAMPLE's ``device_time_us``."""
        return self._t0

    @property
    def running(self) -> bool:
        return self._running.is_set()

    @property
    def stalled(self) -> bool:
        return self._stalled

    @property
    def hung_up(self) -> bool:
        return self._hung_up.is_set()

    @property
    def state(self) -> FloatArray:
        """The plant's state at the device's last integration step (a copy)."""
        return np.array(self._x, dtype=float)

    @property
    def events(self) -> list[tuple[float, str]]:
        """The event log: ``(seconds since start, text)``, e.g. ``(3.2, "DISARM received")``."""
        with self._event_cond:
            return list(self._events)

    @property
    def sent_frames(self) -> dict[int, bytes]:
        """The most recent frames the device sent, ``seq -> wire bytes`` (before link faults)."""
        return dict(list(self._sent))

    def counters(self) -> dict[str, object]:
        """A snapshot of the counters (commands, arming, frames, link losses)."""
        return {
            "armed": self.armed,
            "hello_count": self.hello_count,
            "arm_count": self.arm_count,
            "disarm_count": self.disarm_count,
            "commands_received": self.commands_received,
            "commands_ignored": self.commands_ignored,
            "last_command": self.last_command,
            "frames_bad": self.frames_bad,
            "samples_sent": self.samples_sent,
            "frames_sent": self.frames_sent,
            "watchdog_trips": self.watchdog_trips,
            "limit_trips": self.limit_trips,
            "missed_ticks": self.missed_ticks,
            "tx_lost_bytes": self.tx_lost_bytes,
            "to_host_overrun": self._tx.overrun,
            "to_host_dropped": self._tx.dropped,
            "to_host_corrupted": self._tx.corrupted,
            "to_device_overrun": self._rx.overrun,
            "to_device_dropped": self._rx.dropped,
            "to_device_corrupted": self._rx.corrupted,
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
        if self._hung_up.is_set() or self._port is not None:
            self._reset_runtime()
        self._port = _PtyPort() if self.transport == "pty" else _TcpPort(self._port_req)
        self._t0 = time.monotonic()
        self._t_sim = self._t0
        self._running.set()
        self._log(f"started: {self.plant.name} on {self._port.address}, {self.rate_hz} Hz, {self.channels} channel(s)")
        for target, label in ((self._device_loop, "device"), (self._rx_loop, "rx"), (self._tx_loop, "tx")):
            th = threading.Thread(target=target, name=f"rig-emulator-{label}", daemon=True)
            self._threads.append(th)
            th.start()
        return self

    def stop(self) -> None:
        """Stop the device and close the port (idempotent)."""
        if not self._running.is_set() and not self._threads:
            return
        self._running.clear()
        with self._tx.cond:
            self._tx.cond.notify_all()
        self._inbox.put((time.monotonic(), "wake", None))
        for th in self._threads:
            if th is not threading.current_thread():
                th.join(timeout=2.0)
        self._threads = []
        if self._port is not None:
            self._port.close()
        self._log("stopped")

    def stall(self) -> None:
        """Stop sending SAMPLEs (the port stays open; commands are still processed)."""
        self._stalled = True
        self._log("stalled: SAMPLEs stopped")

    def resume(self) -> None:
        """Undo :meth:`stall`."""
        self._stalled = False
        self._log("resumed: SAMPLEs again")

    def hangup(self, timeout: float = 1.0) -> None:
        """Close the port for good (pty master / TCP connection and listener): the device is gone."""
        if self._port is None:
            raise LinkError("rig emulator: not started (call start() first)")
        self._hangup_req.set()
        if not self._hung_up.wait(timeout):  # the rx thread closes the port (it selects on it)
            self._port.close()
            self._hung_up.set()

    def __enter__(self) -> RigEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def __repr__(self) -> str:
        where = self._port.address if self._port is not None else "not started"
        return f"RigEmulator({self.plant.name!r}, {self.transport}, {where}, {self.rate_hz} Hz)"

    # -- internals: logging and sending ------------------------------------------------------

    def _now(self) -> float:
        return time.monotonic()

    def _log(self, text: str) -> None:
        with self._event_cond:
            self._events.append((round(time.monotonic() - self._t0, 6), text))
            self._event_cond.notify_all()

    def _send(self, msg: Message) -> None:
        seq = self._seq.next()
        wire = encode(msg, seq)
        self._sent.append((seq, wire))
        self.frames_sent += 1
        if self._port is not None and self._port.connected:
            self._tx.push(wire, self._now())  # bytes go on the wire now, never in the past

    # -- internals: the device (one thread owns the plant and the device state) --------------

    def _control(self, x: FloatArray) -> FloatArray:
        u = np.zeros(self.plant.n_inputs)
        if self.armed:
            u[0] = self._u_cmd
        elif self._brake_gain and self._i_vel is not None:
            u[0] = min(self.u_max, max(-self.u_max, -x[self._i_vel] / (BRAKE_TAU * self._brake_gain)))
        return u

    def _law_is_held(self) -> bool:
        """True when ``u`` is constant between events (armed, or no servo to run while disarmed)."""
        return self.armed or not (self._brake_gain and self._i_vel is not None)

    def _solve(self, t_end: float, dense: bool) -> _Segment | None:
        """The plant from the device's state and time to ``t_end`` under the present law."""
        t0, x0 = self._t_sim, self._x
        if self._law_is_held():
            u = self._control(x0)
            held = self._held
            try:
                x1 = held.advance(t0, x0, t_end, u, keep=dense)
            except (DmdlError, ValueError, FloatingPointError):
                return None
            if not np.all(np.isfinite(x1)):
                return None
            # the dense output is the integrator's last interval: valid while this segment is
            # self._seg, since nothing is integrated until the segment has been dropped
            return _Segment(t0, t_end, np.array(x1, dtype=float), (lambda: held.dense(u)) if dense else None)
        f, ctrl = self.plant.f, self._control
        try:
            sol = solve_ivp(
                lambda _t, y: f(y, ctrl(y)), (self._t_sim, t_end), self._x,
                method="RK45", rtol=_RTOL, atol=_ATOL, dense_output=dense,
            )
        except (DmdlError, ValueError, FloatingPointError):
            return None
        if not sol.success or not np.all(np.isfinite(sol.y[:, -1])):
            return None
        return _Segment(float(sol.t[0]), float(sol.t[-1]), np.array(sol.y[:, -1], dtype=float),
                        (lambda: sol.sol) if dense else None)

    def _prefetch(self) -> None:
        """Integrate ahead to the next tick while idle, so that the tick's SAMPLE goes out at once.

        The segment (with its dense output) stays valid while the control law is unchanged;
        a COMMAND, ARM or DISARM in between reads the state off it and then drops it.
        """
        if self._seg is None and self._next_tick > self._t_sim:
            self._seg = self._solve(self._next_tick, dense=True)

    def _advance(self, t: float) -> None:
        """Move the plant from the device's time to ``t`` under the present control law."""
        if t <= self._t_sim:
            return
        seg = self._seg
        x1: FloatArray | None
        if seg is not None and seg.t0 <= self._t_sim and t <= seg.t1:
            x1 = seg.x1 if t == seg.t1 else seg.at(t)
        else:
            self._seg = None
            sol = self._solve(t, dense=False)
            x1 = None if sol is None else sol.x1
        if x1 is not None:
            self._x = np.array(x1, dtype=float)
        else:
            self._log(f"plant integration failed over {t - self._t_sim:.4f} s; state held")
        self._t_sim = t

    def _law_changed(self) -> None:
        self._seg = None

    def _disarm(self, now: float, why: str) -> None:
        self._advance(now)
        self.armed = False
        self._u_cmd = 0.0
        self._law_changed()
        self._log(why)

    def _handle(self, t: float, kind: str, item: Any) -> None:
        t = max(t, self._t_sim)
        if kind == "bad":
            self.frames_bad += int(item)
            self._bad_pending += int(item)
            return
        if kind == "connected":
            self._streaming = False  # a new host: silent until its HELLO
            self._log("host connected")
            return
        if kind == "disconnected":
            self._streaming = False
            self._tx.clear()
            self._log("host disconnected")
            return
        if kind != "frame":
            return
        seq, msg = item
        tp = msg.TYPE
        if tp == HELLO:
            self.hello_count += 1
            self._log("HELLO received")
            self._send(self.info)
            self._streaming = True
        elif tp == ARM:
            self._advance(t)
            self.armed = True
            self.arm_count += 1
            self._u_cmd = 0.0
            self._law_changed()
            self._clamped = False
            self._wd_tripped = False
            self._last_cmd_t = t
            self._log("ARM received")
            self._send(Ack(ARM))
        elif tp == DISARM:
            self.disarm_count += 1
            self._disarm(t, "DISARM received")
            self._send(Ack(DISARM))
        elif tp == COMMAND:
            u = float(msg.u)
            self.commands_received += 1
            if not math.isfinite(u):
                # Not a valid COMMAND: it does not feed the watchdog and counts as a frame error.
                self.frames_bad += 1
                self._bad_pending += 1
                self._log(f"COMMAND with non-finite u={u} dropped")
                return
            self.last_command = u
            if not self.armed:
                self.commands_ignored += 1
                return
            self._advance(t)
            self._clamped = abs(u) > self.u_max
            u_new = min(self.u_max, max(-self.u_max, u))
            if u_new != self._u_cmd:
                self._u_cmd = u_new
                self._law_changed()
            self._last_cmd_t = t
        else:
            # A device-to-host type arriving at the device is not a host message.
            self.frames_bad += 1
            self._bad_pending += 1
            self._log(f"unexpected frame type 0x{tp:02x} from the host dropped")

    def _sample(self, t: float) -> None:
        x = self._x
        if self._i_motor is not None:
            angle = float(x[self._i_motor])
            if self._i_vel is not None:
                velocity = float(x[self._i_vel])
            else:
                velocity = float(self.plant.f(x, self._control(x))[self._i_motor])
        else:
            angle = velocity = 0.0
        if self.armed:
            a_lim, v_lim = self.limits
            code = 0
            if a_lim is not None and abs(angle) > a_lim:
                code, what = 1, f"|theta1| = {abs(angle):.3f} rad > {a_lim:g}"
            elif v_lim is not None and abs(velocity) > v_lim:
                code, what = 2, f"|theta1_dot| = {abs(velocity):.3f} rad/s > {v_lim:g}"
            if code:
                self.limit_trips += 1
                self._disarm(t, f"limit: {what}; disarmed")
                self._send(Fault(FAULT_LIMIT, code))
                self.faults_sent.append((FAULT_LIMIT, code))
        if not self._streaming or self._stalled:
            return
        status = (STATUS_ARMED if self.armed else 0) | (STATUS_CLAMPED if self._clamped else 0)
        status |= STATUS_WATCHDOG if self._wd_tripped else 0
        counts = tuple(angle_to_counts(float(x[i]), self.adc_bits) for i in self._i_channels)
        t_us = int(round((t - self._t0) * 1e6)) & 0xFFFFFFFF
        self._send(Sample(t_us, status, angle, velocity, counts))
        self.samples_sent += 1

    def _next_deadline(self) -> tuple[float, str]:
        """The device's next timed duty: a sample tick, the watchdog, or a FAULT(3) report."""
        due, what = self._next_tick, "tick"
        if self.armed and self._last_cmd_t + self._wd_s < due:
            due, what = self._last_cmd_t + self._wd_s, "watchdog"
        if self._bad_pending and self._last_fault3 + _FAULT3_INTERVAL < due:
            due, what = self._last_fault3 + _FAULT3_INTERVAL, "fault3"
        return due, what

    def _run_until(self, horizon: float) -> None:
        """Carry out, in time order, every timed duty due at or before ``horizon``.

        Running them before a message stamped ``horizon`` is handled keeps the plant's time
        line exact when this thread is late (a loaded machine): a sample is always the state at
        its own tick, and a command never acts before a tick that preceded its arrival.
        """
        while True:
            due, what = self._next_deadline()
            if due > horizon:
                return
            if what == "tick":
                self._advance(due)
                self._sample(due)
                self._k += 1
                self._next_tick = self._t0 + self._k * self.period
                now = self._now()
                if self._next_tick < now - self.period:
                    skip = int((now - self._next_tick) / self.period)
                    self.missed_ticks += skip
                    self._k += skip
                    self._next_tick = self._t0 + self._k * self.period
            elif what == "watchdog":
                self.watchdog_trips += 1
                self._wd_tripped = True
                self._disarm(due, f"watchdog: no COMMAND for {self.watchdog_ms} ms; disarmed")
                self._send(Fault(FAULT_WATCHDOG, 0))
                self.faults_sent.append((FAULT_WATCHDOG, 0))
            else:
                n = min(self._bad_pending, 255)
                self._bad_pending = 0
                self._last_fault3 = self._now()  # the once-a-second rule counts from the real send
                self._send(Fault(FAULT_FRAME_ERRORS, n))
                self.faults_sent.append((FAULT_FRAME_ERRORS, n))
                self._log(f"FAULT(3, {n}) sent: host frame errors")

    def _device_loop(self) -> None:
        self._k = 1
        self._next_tick = self._t0 + self.period
        self._wd_s = self.watchdog_ms / 1000.0
        try:
            while self._running.is_set():
                due, _ = self._next_deadline()
                try:
                    item: tuple[float, str, Any] | None = self._inbox.get(timeout=max(0.0, due - self._now()))
                except queue.Empty:
                    item = None
                if item is not None:
                    self._run_until(item[0])
                    self._handle(*item)
                self._run_until(self._now())
                if self._inbox.empty():
                    self._prefetch()
        except Exception as exc:  # a bug here must not leave a silent zombie device
            self._log(f"device loop crashed: {type(exc).__name__}: {exc}")
            raise

    # -- internals: the I/O threads ------------------------------------------------------------

    def _rx_loop(self) -> None:
        port = self._port
        assert port is not None
        bad_seen = 0
        while self._running.is_set():
            if self._hangup_req.is_set() and not self._hung_up.is_set():
                port.close()
                self._streaming = False
                self._tx.clear()
                self._log("hung up: port closed")
                self._hung_up.set()
            fds = port.wait_fds()
            due = self._rx.next_due()
            timeout = _POLL if due is None else min(_POLL, max(0.0, due - self._now()))
            if fds:
                try:
                    ready, _, _ = select.select(fds, [], [], timeout)
                except (OSError, ValueError):
                    ready = []
            else:
                time.sleep(timeout)
                ready = []
            now = self._now()
            if ready:
                try:
                    data, event = port.read()
                except OSError:
                    data, event = b"", None
                if event:
                    self._inbox.put((now, event, None))
                if data:
                    self._rx.push(data, now)
            chunk = self._rx.pop_due(now)
            if not chunk:
                continue
            for body in self._decoder.feed(chunk):
                try:
                    seq, msg = decode(body)
                except (DmdlError, ValueError):
                    self._inbox.put((now, "bad", 1))
                    continue
                self._inbox.put((now, "frame", (seq, msg)))
            if self._decoder.errors != bad_seen:
                self._inbox.put((now, "bad", self._decoder.errors - bad_seen))
                bad_seen = self._decoder.errors

    def _tx_loop(self) -> None:
        link = self._tx
        port = self._port
        assert port is not None
        while self._running.is_set():
            with link.cond:
                due = link.next_due()
                now = self._now()
                if due is None:
                    link.cond.wait(_POLL)
                    continue
                if due > now:
                    # Sleep until the next byte is due, but no less than 1 ms: at 19.2 kbit/s a
                    # byte takes 0.52 ms, so bytes go out in pairs rather than one wake each.
                    link.cond.wait(min(_POLL, max(due - now, 0.001)))
            data = link.pop_due(self._now())
            if data and not self._hung_up.is_set():
                # A short write (a tty nobody reads, a full socket) loses the rest, as a UART
                # would; the host's FrameDecoder drops the torn frame.
                self.tx_lost_bytes += len(data) - port.write(data)
