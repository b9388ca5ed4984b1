"""The rig backend: a pendulum rig driven over the rig protocol v1 (docs/rig.md).

:class:`RigBackend` is the host side of the protocol.  ``open()`` does the HELLO/INFO
handshake and checks the rig against the script's plant; ``start()`` arms the motor and
returns the first measured state; each ``step(u)`` sends one COMMAND and returns the state of
the next SAMPLE, so the control loop runs on the device's clock as on the thesis's rigs
(Sections 3.1 and 3.2: the host computes ``u`` from the last measurement and the board applies
it until the next one).  ``stop()`` disarms, whatever happened before.  It implements
:class:`~dmdl.automaton.backend.Backend`: its :attr:`RigBackend.capabilities` say it runs on
the board's clock, sends each COMMAND before the executor logs, cannot locate a guard between
samples, has link statistics, and is verified with one sample of command delay.

The state vector is the plant's, ``(theta1, theta1_dot, theta2, theta2_dot[, theta3,
theta3_dot])``: the board measures the motor angle and velocity itself; the link angles come
from the raw counts of the SAMPLE minus the calibration offsets, unwrapped continuously, and
their velocities from an alpha-beta tracker driven by the plant's predicted link accelerations
(:mod:`dmdl.io.velocity`).
"""

from __future__ import annotations

__all__ = ["RigBackend", "parse_offsets", "plant_links"]

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dmdl.automaton.backend import Backend, Capabilities, CapabilityError
from dmdl.errors import DmdlError, LinkError, ParameterError, PlantFault, ShapeError, UnknownNameError
from dmdl.errors import positive as _positive
from dmdl.io.protocol import (
    FAULT_FRAME_ERRORS,
    ARM,
    DISARM,
    INFO,
    PROTO_VERSION,
    Ack,
    Arm,
    Command,
    Disarm,
    Fault,
    Hello,
    Info,
    Sample,
    counts_to_angle,
)
from dmdl.io.transport import Transport, open_transport
from dmdl.io.velocity import DEFAULT_BANDWIDTH_HZ, AlphaBetaVelocity
from dmdl.plants.base import Plant

HELLO_RETRY = 0.25
"""Seconds between HELLOs while waiting for INFO (the protocol's 250 ms)."""

WATCHDOG_PERIODS = 3
"""The host watchdog: no valid SAMPLE for this many sample periods stops the run."""

DISARM_ACK_WAIT = 0.2
"""Seconds ``stop()`` waits for the ACK of its DISARM (best effort; it closes either way)."""

DRAIN_LIMIT = 0.05
"""Seconds ``start()`` spends at most reading the SAMPLEs queued since the handshake."""

CLOCK_MIN_STEP = 0.5
"""A SAMPLE's device time must move on by at least this many sample periods from the last one
(the device sends one SAMPLE per period; a frame lost on the way only makes the step longer)."""

CLOCK_SLACK_PERIODS = 5
"""How far (in sample periods, and at least :data:`CLOCK_SLACK_MIN` s) the device's clock may
run ahead of the host's, or fall behind it at a SAMPLE read without a backlog, before the host
calls the device clock broken."""

CLOCK_SLACK_MIN = 0.1
"""The least slack (s) between the two clocks: USB and OS scheduling delay a frame by tens of ms."""

CLOCK_DRIFT = 2e-3
"""The relative drift allowed between the two clocks on top of the slack (a crystal drifts by
1e-4 at most; a ceramic resonator by 5e-3: use a crystal)."""

LATENCY_WINDOW = 65536
"""The latency summary (median, p99) covers the last this many COMMANDs; the maximum covers all."""

_TWO_PI = 2.0 * math.pi


def plant_links(plant: Plant) -> int:
    """The number of vertical links (raw-count channels) a plant needs on the rig.

    The rig drives plants whose states are ``theta1, theta1_dot, theta2, theta2_dot[, theta3,
    theta3_dot, ...]`` with one input (the motor acceleration): rotary_pendulum needs 1
    channel, rotary_double_pendulum 2.  Any other plant raises ParameterError.
    """
    names = tuple(getattr(plant, "state_names", ()))
    k = len(names) // 2
    expected = tuple(f"theta{i}{suffix}" for i in range(1, k + 1) for suffix in ("", "_dot"))
    n_inputs = len(getattr(plant, "input_names", ()))
    if k < 2 or names != expected or n_inputs != 1:
        raise ParameterError(
            f"rig backend: expected a rotary plant with states theta1, theta1_dot, theta2, theta2_dot"
            f"[, theta3, theta3_dot] and one input (rotary_pendulum, rotary_double_pendulum), "
            f"got {getattr(plant, 'name', type(plant).__name__)!r} with states {', '.join(names) or 'none'} "
            f"and {n_inputs} input(s)"
        )
    return k - 1


def parse_offsets(specs: Sequence[str], plant: Plant) -> list[float] | None:
    """Calibration offsets from ``NAME=ANGLE`` texts (the command line's ``--offset``).

    ``NAME`` is a link channel of ``plant`` (``theta2``, and ``theta3`` on the double pendulum);
    ``ANGLE`` is in radians, or in degrees with a ``deg`` suffix (``theta2=0.013``,
    ``theta3=-1.5deg``).  Channels not named get 0.  Returns one offset per channel, in channel
    order, or None when ``specs`` is empty.  Raises ParameterError (bad text, a channel named
    twice) or UnknownNameError (not a link channel, with a suggestion).
    """
    if not specs:
        return None
    names = [f"theta{i}" for i in range(2, plant_links(plant) + 2)]
    out: dict[str, float] = {}
    for spec in specs:
        name, sep, text = spec.partition("=")
        name, text = name.strip(), text.strip()
        if not sep or not name or not text:
            raise ParameterError(f"offset {spec!r}: expected NAME=ANGLE, e.g. theta2=0.013 or theta2=0.7deg")
        if name not in names:
            raise UnknownNameError(f"link channel of {plant.name}", name, names)
        if name in out:
            raise ParameterError(f"offset {spec!r}: {name} is given twice")
        scale = 1.0
        if text.endswith("deg"):
            text, scale = text[:-3].strip(), math.pi / 180.0
        elif text.endswith("rad"):
            text = text[:-3].strip()
        try:
            value = float(text) * scale
        except ValueError:
            raise ParameterError(f"offset {spec!r}: expected a number of radians (or degrees with deg)") from None
        if not math.isfinite(value):
            raise ParameterError(f"offset {spec!r}: expected a finite angle")
        out[name] = value
    return [out.get(n, 0.0) for n in names]



def _f32_floor(x: float) -> float:
    """The largest f32 that is <= x (x > 0): what the host may send without exceeding x."""
    f = float(np.float32(x))
    if f > x:
        f = float(np.nextafter(np.float32(f), np.float32(0.0)))
    return f


class RigBackend(Backend):
    """A rotary pendulum rig on a serial link, speaking the rig protocol v1.

    Parameters
    ----------
    url : the link: a device path, ``socket://host:port``, ``rfc2217://...``, ``loop://``, the
        in-process emulator ``emu://PLANT?...``, or another URL pyserial has a handler for.
    plant : the script's plant (rotary_pendulum or rotary_double_pendulum); fixes the number
        of link channels the rig must have.
    baud : the serial speed (115200 by default; 19200 carries 50 samples/s).
    rate_hz : the script's sample rate; must equal INFO's ``sample_rate_hz``.
    u_max : the script's input bound (rad/s^2); must not exceed INFO's ``u_max``.  Every COMMAND
        is saturated to it.
    offsets : the calibration offsets (rad) subtracted from the link angles, one per channel
        (default 0: the encoder's zero is the upright position).
    hello_timeout : how long ``open()`` keeps sending HELLO (every 250 ms) before giving up.
    velocity_bandwidth_hz : the bandwidth of the link-velocity tracker.
    use_model : drive the tracker with the plant's predicted link accelerations (default), which
        removes its lag as far as the model is right; False for a constant-velocity tracker.

    Attributes
    ----------
    info : the rig's INFO, after ``open()``.
    t_last_sample_received : ``time.monotonic()`` when the last SAMPLE's frame came in.
    last_sample : the last SAMPLE.
    """

    #: on the board's clock, COMMAND sent before the executor logs, no dense output, a link.
    #: The holds are verified with one sample of command delay: the device applies a COMMAND
    #: a fraction of a millisecond after its SAMPLE, but a link's latency (the thesis's radio:
    #: 10 ms at 50 Hz) can take up to a period, and one sample bounds it (`dmdl check --delay 1`)
    CAPABILITIES = Capabilities(kind="rig", can_locate=False, realtime=True, split_step=True,
                                input_delay_samples=1, link=True)

    def __init__(
        self,
        url: str,
        plant: Plant | str,
        *,
        baud: int = 115200,
        rate_hz: float,
        u_max: float,
        offsets: Sequence[float] | None = None,
        hello_timeout: float = 5.0,
        velocity_bandwidth_hz: float = DEFAULT_BANDWIDTH_HZ,
        use_model: bool = True,
    ) -> None:
        if isinstance(plant, str):
            from dmdl.plants import load

            plant = load(plant)
        self.url = url
        self.plant = plant
        self.channels = plant_links(plant)
        self.baud = baud
        self.rate_hz = _positive("rig rate_hz", rate_hz)
        self.period = 1.0 / self.rate_hz
        self.u_max = _positive("rig u_max", u_max)
        self._u_send_max = _f32_floor(self.u_max)
        self.hello_timeout = _positive("rig hello_timeout", hello_timeout)
        if offsets is None:
            off = np.zeros(self.channels)
        else:
            off = np.asarray(offsets, dtype=float).reshape(-1)
            if off.shape != (self.channels,):
                raise ShapeError(
                    f"rig offsets: expected {self.channels} value(s), one per link channel, got shape {np.shape(offsets)}"
                )
            if not np.all(np.isfinite(off)):
                raise ParameterError(f"rig offsets: expected finite angles (rad), got {off.tolist()}")
        self.offsets = off
        self._estimator = AlphaBetaVelocity(self.channels, velocity_bandwidth_hz)
        self.use_model = bool(use_model)
        self._u_held = 0.0  # the input the motor follows: 0 until the first COMMAND

        self.info: Info | None = None
        self.last_sample: Sample | None = None
        self.t_last_sample_received: float = math.nan
        self._transport: Transport | None = None
        self._running = False
        self._stopped = False
        self._hellos = 0
        # the tracking of the link angles and the statistics: typed here, set by the resets
        self._angles: NDArray[np.float64] | None
        self._raw_prev: NDArray[np.float64] | None
        self._t_us_prev: int | None
        self._t_wraps: int
        self._t_last: float
        self._clock_origin: tuple[float, float] | None
        self._latencies: NDArray[np.float64]
        self._latency_max: float
        self.sample_gaps: int
        self.max_gap: float
        self.commands_sent: int
        self.samples: int
        self.late_samples: int
        self.clamped: int
        self.disarm_sent: int
        self.disarm_acked: bool
        self.device_frame_errors: int
        self.arm_resent: int
        self._tr_base: dict[str, int]
        self._last_tr_stats: dict[str, int]
        self._reset_tracking()
        self._reset_stats()

    # -- the run ---------------------------------------------------------------------------

    def open(self) -> Info:
        """Handshake: send HELLO every 250 ms until INFO comes (a board reset on open is waited
        out), then check INFO against the script.

        Raises
        ------
        LinkError
            If the port cannot be opened, no INFO comes within ``hello_timeout``, or the rig
            speaks another protocol version.
        ParameterError
            If the rig does not fit the script: channels, sample rate or ``u_max``.
        """
        if self._transport is not None and self.info is not None:
            return self.info
        self._stopped = False
        self._transport = open_transport(self.url, self.baud)
        try:
            info = self._handshake()
            self._check_info(info)
        except BaseException:
            self.stop()
            raise
        self.info = info
        return info

    def start(self, x0: NDArray[np.float64] | None = None) -> tuple[float, NDArray[np.float64]]:
        """Arm (ARM, wait for its ACK), wait for the first armed SAMPLE; return its device
        time (s) and the state vector.  Opens the link first if needed.

        ``x0`` is the script's intended start; the rig's own measurement is what counts (the
        executor's checks start from it), so it is not used here.
        """
        if self._running:
            raise PlantFault("rig: start() called while running; stop() first")
        if self.info is None or self._transport is None:
            self.open()
        assert self._transport is not None
        tr = self._transport
        try:
            # Samples stream since HELLO; feed the queued ones to the tracker (it starts warm)
            # and count the link's statistics from here on.
            drain_end = time.monotonic() + DRAIN_LIMIT
            while time.monotonic() < drain_end and (r := tr.recv(0.0)) is not None:
                if isinstance(r.msg, Sample):
                    self._ingest(r.msg, r.t)
            self._reset_stats()
            return self._arm(tr)
        except LinkError as e:
            self._fail(f"link lost during ARM ({e})", e)
        except PlantFault:
            self._disarm_quietly()
            raise
        raise AssertionError("unreachable")  # pragma: no cover

    @property
    def capabilities(self) -> Capabilities:
        """:attr:`CAPABILITIES`: what a rig can do."""
        return self.CAPABILITIES

    def send_command(self, u: ArrayLike | float) -> None:
        """The first half of :meth:`step`: one COMMAND with ``u`` saturated to ``u_max``, sent
        at once (the executor logs after sending, so a slow disk cannot delay the COMMAND).
        After :meth:`safe_stop` nothing is sent (the disarmed board would ignore it)."""
        if self.safe_stopped and not self._running:
            return
        if not self._running or self._transport is None:
            raise PlantFault("rig: step() before start() (or after a stop or a fault): no COMMAND sent")
        try:
            arr = np.asarray(u, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            arr = np.empty(0)
        if arr.shape != (1,):
            self._disarm_quietly()
            raise ShapeError(f"rig input: expected one value (the motor acceleration), got shape {np.shape(u)}")
        value = float(arr[0])
        if not math.isfinite(value):
            self._disarm_quietly()
            raise PlantFault(f"rig {self._name()}: the controller produced a non-finite input u = {value}; disarmed")
        value = min(max(value, -self._u_send_max), self._u_send_max)
        tr = self._transport
        try:
            t_cmd = time.monotonic()
            tr.send(Command(value))
            self._u_held = value
            self._record_latency(t_cmd - self.t_last_sample_received)
            self.commands_sent += 1
        except LinkError as e:
            self._fail(f"link lost ({e})", e)

    def await_sample(self) -> tuple[float, NDArray[np.float64]]:
        """The second half of :meth:`step`: wait for the next SAMPLE (host watchdog included).
        After :meth:`safe_stop`, the next SAMPLE of the disarmed rig (:meth:`watch`)."""
        if self.safe_stopped and not self._running:
            return self.watch()
        if not self._running or self._transport is None:
            raise PlantFault("rig: await_sample() before start() (or after a stop or a fault)")
        try:
            return self._wait_sample()
        except LinkError as e:
            self._fail(f"link lost ({e})", e)
        raise AssertionError("unreachable")  # pragma: no cover

    def step(self, u: ArrayLike | float) -> tuple[float, NDArray[np.float64]]:
        """Send one COMMAND with ``u`` saturated to ``u_max``, then wait for the next SAMPLE;
        return its device time (s) and the state vector.  After :meth:`safe_stop`, no COMMAND:
        the next SAMPLE of the disarmed rig.

        Raises
        ------
        PlantFault
            (after sending DISARM) when no valid SAMPLE comes within 3 sample periods of the
            last one, when the device sends FAULT or stops being armed, or when the link is lost.
        """
        self.send_command(u)
        return self.await_sample()

    def stop(self) -> None:
        """Send DISARM (best effort, even if the link is down), wait briefly for its ACK, close.

        Idempotent and never raises: it runs in ``finally`` blocks and on Ctrl-C.
        """
        tr = self._transport
        self._running = False
        self.safe_stopped = False  # closed: nothing to watch or re-arm
        if tr is None or self._stopped:
            return
        self._stopped = True
        try:
            if not tr.closed:
                # DISARM again every 50 ms until its ACK comes: on a lossy link one frame may not
                # arrive, and the board's watchdog should not be the only safety left
                deadline = time.monotonic() + DISARM_ACK_WAIT
                while not self.disarm_acked and (remaining := deadline - time.monotonic()) > 0:
                    tr.send(Disarm())
                    self.disarm_sent += 1
                    until = time.monotonic() + min(0.05, remaining)
                    while (left := until - time.monotonic()) > 0:
                        r = tr.recv_until(left, Ack)
                        if r is None:
                            break
                        if isinstance(r.msg, Ack) and r.msg.acked == DISARM:
                            self.disarm_acked = True
                            break
        except Exception:  # noqa: BLE001 - stop() must never raise: it runs while unwinding
            pass
        finally:
            try:
                self._last_tr_stats = tr.stats()
            except Exception:  # noqa: BLE001
                pass
            tr.close()
            self._transport = None
            self.info = None
            self._reset_tracking()

    close = stop

    # -- the live REPL: a safe stop that keeps the link, and re-arming -----------------------

    #: True between :meth:`safe_stop` and :meth:`rearm`: disarmed, the link open, SAMPLEs read
    safe_stopped: bool = False

    def safe_stop(self) -> None:
        """The rig's safe behaviour without closing the link (the live REPL, ``dmdl repl``).

        Sends DISARM (the board brings the motor to rest and holds it; COMMANDs are ignored) and
        waits briefly for its ACK, keeping the SAMPLEs that arrive meanwhile for :meth:`watch`.
        The port stays open: :meth:`watch` reads the disarmed rig, :meth:`rearm` arms it again,
        :meth:`stop` closes.  Idempotent and never raises, like :meth:`stop`.
        """
        self._running = False
        self._u_held = 0.0  # disarmed: the board holds the motor, COMMANDs are ignored
        tr = self._transport
        if tr is None or tr.closed or self._stopped:
            return
        self.safe_stopped = True
        try:
            tr.send(Disarm())
            self.disarm_sent += 1
            r = tr.recv_until(DISARM_ACK_WAIT, Ack)  # SAMPLEs stay queued, in order, for watch()
            while r is not None and not (isinstance(r.msg, Ack) and r.msg.acked == DISARM):
                r = tr.recv_until(DISARM_ACK_WAIT, Ack)
            if r is not None:
                self.disarm_acked = True
        except Exception:  # noqa: BLE001 - a safe stop must never raise; stop() tries again
            pass

    def watch(self) -> tuple[float, NDArray[np.float64]]:
        """After :meth:`safe_stop`: wait for the next SAMPLE without commanding; return its device
        time (s) and the state vector (the link angles stay unwrapped across the stop).

        Raises
        ------
        PlantFault
            When no valid SAMPLE comes within 3 sample periods (the host watchdog), when the
            board resets (INFO while running) or when the link is lost.
        """
        if not self.safe_stopped or self._transport is None:
            raise PlantFault("rig: watch() outside a safe stop (safe_stop() first)")
        tr = self._transport
        deadline = self.t_last_sample_received + WATCHDOG_PERIODS * self.period
        if not math.isfinite(deadline):
            deadline = time.monotonic() + WATCHDOG_PERIODS * self.period
        got = False
        try:
            while True:
                if got and tr.pending() == 0:
                    break
                r = tr.recv(0.0 if got else max(0.0, deadline - time.monotonic()))
                if r is None:
                    if got:
                        break
                    if time.monotonic() >= deadline:
                        raise PlantFault(
                            f"host watchdog: no valid SAMPLE for {WATCHDOG_PERIODS} sample periods "
                            f"({WATCHDOG_PERIODS * self.period * 1e3:.0f} ms) from the disarmed {self._name()}"
                        )
                    continue
                msg = r.msg
                if isinstance(msg, Sample):
                    got = True
                    self._ingest(msg, r.t)
                elif isinstance(msg, Info):
                    raise PlantFault(f"rig {self._name()} sent INFO while disarmed: the board reset?")
                # FAULTs of a disarmed rig (frame errors) and ACKs change nothing here.
        except LinkError as e:
            raise PlantFault(f"rig {self._name()}: link lost while disarmed ({e})") from e
        self._check_clock_rate()
        self.samples += 1
        return self._state()

    def rearm(self) -> tuple[float, NDArray[np.float64]]:
        """After :meth:`safe_stop`: ARM again, wait for its ACK and the first armed SAMPLE; return
        its device time (s) and the state vector.  The link statistics carry on (unlike
        :meth:`start`, which counts them afresh).

        Raises
        ------
        PlantFault
            (after sending DISARM) when the ACK or an armed SAMPLE does not come within
            the arming timeout (see :meth:`_arm`), or the rig reports FAULT while arming.
        """
        if self._running:
            raise PlantFault("rig: rearm() while armed")
        if not self.safe_stopped or self._transport is None:
            raise PlantFault("rig: rearm() outside a safe stop (safe_stop() first, or start())")
        tr = self._transport
        try:
            return self._arm(tr)
        except LinkError as e:
            self._fail(f"link lost during ARM ({e})", e)
        except PlantFault:
            self._disarm_quietly()
            raise
        raise AssertionError("unreachable")  # pragma: no cover

    def resume(self) -> tuple[float, NDArray[np.float64]] | None:
        """Leave a :meth:`safe_stop`: :meth:`rearm`, and its first armed sample; None (nothing
        done) when the rig is not safe-stopped."""
        if not self.safe_stopped:
            return None
        return self.rearm()

    def dense(self) -> Callable[[float], NDArray[np.float64]]:
        """Not on a rig: it measures at its samples only (``capabilities.can_locate`` is False)."""
        raise CapabilityError("a rig cannot locate a guard between samples: it has no dense output")

    def rewind(self, t: float, x: NDArray[np.float64]) -> None:
        """Not on a rig: a physical plant cannot be restarted (``capabilities.can_locate`` is False)."""
        raise CapabilityError("a rig cannot be rewound to a located time")

    def __enter__(self) -> RigBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._running

    # -- statistics ------------------------------------------------------------------------

    def link_stats(self) -> dict[str, Any]:
        """Link statistics since ``start()``.

        ``latency_ms`` (median, p99 over the last :data:`LATENCY_WINDOW` COMMANDs, max over
        all, from SAMPLE received to COMMAND sent), ``sample_gaps``
        (intervals between received SAMPLEs longer than 1.5 periods) and ``max_gap_ms``,
        ``crc_errors``, ``cobs_errors``, ``length_errors``, ``protocol_errors`` (bad frames from
        the device), ``dropped_frames`` (gaps in the device's sequence numbers), ``stale_frames``
        (duplicated or reordered device frames, dropped),
        ``commands_sent``, ``samples``, ``late_samples`` (samples the host was too slow for:
        skipped, the latest one used), ``clamped`` (SAMPLEs saying the device clamped the last
        COMMAND), ``hellos``, ``disarm_acked``.
        """
        lat = self._latencies[: min(self.commands_sent, LATENCY_WINDOW)] * 1e3
        lat = lat[np.isfinite(lat)]
        latency: dict[str, float | None]
        if lat.size:
            latency = {
                "median": float(np.median(lat)),
                "p99": float(np.percentile(lat, 99)),
                "max": max(float(lat.max()), self._latency_max * 1e3),
            }
        else:
            latency = {"median": None, "p99": None, "max": None}  # no COMMAND sent: JSON null
        tr_stats = self._transport.stats() if self._transport is not None else dict(self._last_tr_stats)
        base = self._tr_base
        return {
            "latency_ms": latency,
            "sample_gaps": self.sample_gaps,
            "max_gap_ms": self.max_gap * 1e3,
            "crc_errors": tr_stats.get("crc_errors", 0) - base.get("crc_errors", 0),
            "cobs_errors": tr_stats.get("cobs_errors", 0) - base.get("cobs_errors", 0),
            "length_errors": tr_stats.get("length_errors", 0) - base.get("length_errors", 0),
            "protocol_errors": tr_stats.get("protocol_errors", 0) - base.get("protocol_errors", 0),
            "dropped_frames": tr_stats.get("rx_dropped", 0) - base.get("rx_dropped", 0),
            "stale_frames": tr_stats.get("rx_stale", 0) - base.get("rx_stale", 0),
            "commands_sent": self.commands_sent,
            "samples": self.samples,
            "late_samples": self.late_samples,
            "clamped": self.clamped,
            "hellos": self._hellos,
            "disarm_acked": self.disarm_acked,
            "device_frame_errors": self.device_frame_errors,
            "arm_resent": self.arm_resent,
        }

    # -- internals -------------------------------------------------------------------------

    def _name(self) -> str:
        name = self.info.name if self.info is not None and self.info.name else ""
        return f"{name!r} on {self.url}" if name else self.url

    def _handshake(self) -> Info:
        assert self._transport is not None
        tr = self._transport
        deadline = time.monotonic() + self.hello_timeout
        self._hellos = 0
        while True:
            tr.send(Hello())
            self._hellos += 1
            wait = min(HELLO_RETRY, max(0.0, deadline - time.monotonic()))
            r = tr.recv_until(wait, Info)
            if r is not None:
                assert isinstance(r.msg, Info)
                # The board may have reset: its sequence numbers start afresh here.
                tr.reset_rx_seq()
                return r.msg
            bad = tr.last_protocol_error
            if bad is not None and bad[0] == INFO:
                # the board answers, but its INFO is not one this host can read: say why
                raise LinkError(
                    f"rig on {self.url} answered HELLO with an INFO that is not protocol v1: {bad[1]} "
                    f"(see docs/protocol.md, INFO)"
                )
            if time.monotonic() >= deadline:
                raise LinkError(
                    f"no INFO from {self.url} within {self.hello_timeout:g} s ({self._hellos} HELLOs sent at "
                    f"{self.baud} baud): is the board powered, running rig protocol v1 firmware, at this baud rate?"
                )

    def _check_info(self, info: Info) -> None:
        who = f"rig {info.name!r}" if info.name else f"rig on {self.url}"
        if info.proto != PROTO_VERSION:
            raise LinkError(f"{who} speaks protocol version {info.proto}; this host speaks version {PROTO_VERSION}")
        if not 1 <= info.adc_bits <= 16:
            raise LinkError(f"{who}: INFO adc_bits expected 1 to 16 (raw counts are u16), got {info.adc_bits}")
        problems = []
        if info.channels != self.channels:
            links = ", ".join(f"theta{i + 2}" for i in range(self.channels))
            problems.append(
                f"it has {info.channels} link channel(s), the plant {self.plant.name!r} needs {self.channels} ({links})"
            )
        if abs(info.sample_rate_hz - self.rate_hz) > 1e-9 * self.rate_hz:
            emulator = (f"the URL `rate={self.rate_hz:g}`" if self.url.lower().startswith("emu://")
                        else f"the emulator `dmdl rig-emulator --rate {self.rate_hz:g}`")
            problems.append(f"it samples at {info.sample_rate_hz} Hz, the script runs at {self.rate_hz:g} Hz "
                            f"(give the script `rate {info.sample_rate_hz} Hz`, or {emulator})")
        # INFO's u_max is an f32: allow its rounding, never more.
        if not self.u_max <= float(info.u_max) * (1.0 + 2.0**-23):
            problems.append(f"the script's u_max {self.u_max:g} exceeds the rig's u_max {info.u_max:g}")
        wd = info.watchdog_ms or 100
        if wd * 1e-3 <= self.period:
            problems.append(
                f"its watchdog ({wd} ms) is not longer than the sample period ({self.period * 1e3:g} ms)"
            )
        if problems:
            raise ParameterError(f"{who} does not fit the script: " + "; ".join(problems) + " (not armed)")

    def _arm(self, tr: Any) -> tuple[float, NDArray[np.float64]]:
        """Send ARM until its ACK comes (a lost ARM frame is sent again every
        ``max(50 ms, 3 periods)``), then wait for the first armed SAMPLE; return the state.

        The whole wait is bounded by ``max(0.5 s, 10 periods)``.  FAULT(3) (host frame errors)
        is the board's report, not a stop: it is counted; any other FAULT ends the arming.
        """
        ack_timeout = max(0.5, 10 * self.period)
        resend = max(0.05, 3 * self.period)
        start = time.monotonic()
        deadline = start + ack_timeout
        tr.send(Arm())
        next_arm = start + resend
        acked = False
        while True:
            now = time.monotonic()
            if not acked and now >= next_arm:
                tr.send(Arm())
                self.arm_resent += 1
                next_arm = now + resend
            remaining = deadline - now
            r = tr.recv(max(0.0, min(remaining, next_arm - now) if not acked else remaining))
            if r is None:
                if time.monotonic() >= deadline:
                    what = "armed SAMPLE" if acked else "ACK of ARM"
                    raise PlantFault(f"rig {self._name()}: no {what} within {ack_timeout * 1e3:.0f} ms after ARM"
                                     + (f" (ARM sent {1 + self.arm_resent} times)" if not acked else ""))
                continue
            msg = r.msg
            if isinstance(msg, Fault):
                if msg.code == FAULT_FRAME_ERRORS:
                    self.device_frame_errors += msg.detail
                    continue
                raise PlantFault(f"rig {self._name()} reported {msg.describe()} while arming")
            if isinstance(msg, Ack) and msg.acked == ARM:
                acked = True
            elif isinstance(msg, Sample):
                self._ingest(msg, r.t)
                if acked:
                    if not msg.armed:
                        raise PlantFault(
                            f"rig {self._name()}: first SAMPLE after ACK(ARM) is not armed (status 0x{msg.status:02x})"
                        )
                    self.safe_stopped = False
                    self._running = True
                    self.samples += 1
                    return self._state()

    def _wait_sample(self) -> tuple[float, NDArray[np.float64]]:
        assert self._transport is not None
        tr = self._transport
        deadline = self.t_last_sample_received + WATCHDOG_PERIODS * self.period
        got = False
        while True:
            remaining = deadline - time.monotonic()
            if got and tr.pending() == 0:
                break
            r = tr.recv(0.0 if got else max(0.0, remaining))
            if r is None:
                if got:
                    break
                if time.monotonic() >= deadline:
                    self._fail(
                        f"host watchdog: no valid SAMPLE for {WATCHDOG_PERIODS} sample periods "
                        f"({WATCHDOG_PERIODS * self.period * 1e3:.0f} ms) from {self._name()}; disarmed"
                    )
                continue
            msg = r.msg
            if isinstance(msg, Sample):
                if got:
                    self.late_samples += 1  # the host fell behind: use the newest measurement
                got = True
                self._ingest(msg, r.t)
                if not msg.armed:
                    self._fail(
                        f"rig {self._name()} disarmed itself (SAMPLE status 0x{msg.status:02x}"
                        f"{', watchdog tripped' if msg.watchdog_tripped else ''})"
                    )
                if msg.clamped:
                    self.clamped += 1
            elif isinstance(msg, Fault):
                if msg.code == FAULT_FRAME_ERRORS:
                    # the board's report of bad host frames; it stays armed (protocol v1)
                    self.device_frame_errors += msg.detail
                    continue
                self._fail(f"rig {self._name()} reported {msg.describe()}")
            elif isinstance(msg, Info):
                self._fail(f"rig {self._name()} sent INFO while running: the board reset?")
            # ACKs and echoed host frames are of no interest here.
        self._check_clock_rate()  # the newest SAMPLE, read with no backlog left
        self.samples += 1
        return self._state()

    def _ingest(self, s: Sample, t_rx: float) -> None:
        if len(s.counts) != self.channels:
            raise PlantFault(
                f"rig {self._name()}: SAMPLE with {len(s.counts)} count(s), INFO announced {self.channels}"
            )
        # Device time: u32 microseconds, unwrapped across its 71.6-minute wrap.
        wraps = self._t_wraps
        if self._t_us_prev is not None and s.device_time_us < self._t_us_prev - (1 << 31):
            wraps += 1
        t = (wraps * (1 << 32) + s.device_time_us) * 1e-6
        self._check_clock(t)
        self._t_wraps = wraps
        self._t_us_prev = s.device_time_us
        bits = self.info.adc_bits if self.info is not None else 16
        raw = np.array([counts_to_angle(c, bits) for c in s.counts]) - self.offsets
        if self._angles is None:
            # First sample: [0, 2 pi), so a rig at rest hanging down (pi) is far from the cut.
            angles = np.mod(raw, _TWO_PI)
        else:
            assert self._raw_prev is not None  # set with _angles
            step = np.mod(raw - self._raw_prev + math.pi, _TWO_PI) - math.pi
            angles = self._angles + step
        self._raw_prev = raw
        self._angles = angles
        self._estimator.update(angles, t, self._model_acc(t - self._t_last))
        if math.isfinite(self.t_last_sample_received) and self._running:
            gap = t_rx - self.t_last_sample_received
            self.max_gap = max(self.max_gap, gap)
            if gap > 1.5 * self.period:
                self.sample_gaps += 1
        self.t_last_sample_received = t_rx
        self.last_sample = s
        self._t_last = t

    def _check_clock(self, t: float) -> None:
        """Each SAMPLE's device time must move on by at least :data:`CLOCK_MIN_STEP` periods.

        The loop runs on the device's clock: one that stands still or goes backwards would
        never end a run (a link fault: DISARM, raise).  A step may be longer than a period (a
        frame lost on the way); how much longer is for :meth:`_check_clock_rate`.
        """
        if not math.isfinite(self._t_last):
            return
        step = t - self._t_last
        if step < CLOCK_MIN_STEP * self.period:
            did = "went backwards" if step < 0 else "stood still" if step == 0 else "moved on too little"
            self._clock_fault(
                f"the device clock {did}: a SAMPLE at {t:.6f} s after one at {self._t_last:.6f} s "
                f"(expected one sample period, {self.period * 1e3:g} ms, later)"
            )

    def _check_clock_rate(self) -> None:
        """At the newest SAMPLE, read with no backlog: device time and host time must agree.

        Both are counted from the first such SAMPLE. A SAMPLE read without a backlog is
        delayed by the link and the OS only, so the two clocks differ by the slack at most:
        more, and the device clock jumped, runs at the wrong rate, or froze while its SAMPLEs
        still come (a link fault: DISARM, raise).  SAMPLEs read from a backlog (the host was
        late) are not compared: their delay is the host's, not the clock's.
        """
        t, rx = self._t_last, self.t_last_sample_received
        if not (math.isfinite(t) and math.isfinite(rx)):
            return
        if self._clock_origin is None:
            self._clock_origin = (t, rx)
            return
        t0, rx0 = self._clock_origin
        dev, host = t - t0, rx - rx0
        slack = max(CLOCK_SLACK_PERIODS * self.period, CLOCK_SLACK_MIN) + CLOCK_DRIFT * max(host, 0.0)
        if dev - host > slack:
            self._clock_fault(
                f"the device clock ran ahead of the host's: {dev:.3f} s of device time in {host:.3f} s "
                "(a jump, or a clock at the wrong rate)"
            )
        if host - dev > slack:
            self._clock_fault(
                f"the device clock fell behind the host's: {dev:.3f} s of device time in {host:.3f} s "
                "(a stuck or slow clock)"
            )

    def _clock_fault(self, what: str) -> None:
        self._disarm_quietly()
        raise PlantFault(f"rig {self._name()}: link fault, {what}; disarmed")

    def _model_acc(self, dt: float) -> NDArray[np.float64] | None:
        """The links' accelerations by the plant's model over the step of ``dt`` s since the
        last state, with the input held since: evaluated at the step's midpoint (an explicit
        midpoint step from the last estimate), for the observer of :mod:`dmdl.io.velocity`.
        None before the first state or when the model gives no finite answer."""
        if self._angles is None or self.last_sample is None or not self.use_model or not dt > 0:
            return None
        _, x = self._state()
        u = [self._u_held]
        try:
            mid = x + 0.5 * dt * np.asarray(self.plant.f(x, u), dtype=float)
            acc = np.asarray(self.plant.f(mid, u), dtype=float)[3::2]
        except (DmdlError, ValueError, ArithmeticError):
            return None
        return acc if acc.shape == (self.channels,) and np.all(np.isfinite(acc)) else None

    def _state(self) -> tuple[float, NDArray[np.float64]]:
        s = self.last_sample
        assert s is not None and self._angles is not None
        x = np.empty(2 * (self.channels + 1))
        x[0] = s.motor_angle
        x[1] = s.motor_velocity
        x[2::2] = self._angles
        x[3::2] = self._estimator.velocity
        return self._t_last, x

    def _fail(self, why: str, cause: BaseException | None = None) -> None:
        self._disarm_quietly()
        raise PlantFault(why) from cause

    def _disarm_quietly(self) -> None:
        """DISARM now (best effort), keep the port for stop() to close; the run is over."""
        self._running = False
        self._u_held = 0.0  # disarmed: the board holds the motor, COMMANDs are ignored
        tr = self._transport
        if tr is None or tr.closed:
            return
        try:
            tr.send(Disarm())
            self.disarm_sent += 1
        except Exception:  # noqa: BLE001 - the link may be gone; stop() will try again
            pass

    def _reset_tracking(self) -> None:
        self._u_held = 0.0
        self._angles = None
        self._raw_prev = None
        self._t_us_prev = None
        self._t_wraps = 0
        self._t_last = math.nan
        self._clock_origin = None
        self._estimator = AlphaBetaVelocity(self.channels, self._estimator.bandwidth_hz)

    def _record_latency(self, seconds: float) -> None:
        # a ring of the last LATENCY_WINDOW values: a long run keeps a bounded summary
        if not math.isfinite(seconds):
            return
        self._latencies[self.commands_sent % LATENCY_WINDOW] = seconds
        self._latency_max = max(self._latency_max, seconds)

    def _reset_stats(self) -> None:
        self._latencies = np.full(LATENCY_WINDOW, np.nan)
        self._latency_max = 0.0
        self.sample_gaps = 0
        self.max_gap = 0.0
        self.commands_sent = 0
        self.samples = 0
        self.late_samples = 0
        self.clamped = 0
        self.disarm_sent = 0
        self.disarm_acked = False
        self.device_frame_errors = 0  # FAULT(3) counts reported by the board
        self.arm_resent = 0
        self._tr_base = self._transport.stats() if self._transport is not None else {}
        self._last_tr_stats = dict(self._tr_base)
