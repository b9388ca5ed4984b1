"""The rig emulator's device: the board's side of rig protocol v1 as a state machine.

:class:`EmulatedDevice` is one of the three parts of :class:`~dmdl.io.emulator.RigEmulator`
(with the physics, :mod:`dmdl.io.emu_plant`, and the link, :mod:`dmdl.io.emu_link`).  It
receives decoded host frames (and link events) in its inbox, stamped with their arrival
time, and runs the board's main loop on one thread: it answers HELLO with INFO, obeys ARM,
DISARM and COMMAND, samples on its timer, and keeps the board's safety rules.  What it sends
goes out as wire frames through ``transmit`` (the link).

* **Disarmed** (at power-up, after DISARM, a watchdog or a limit fault) the motor is brought to
  rest and held (the physics' braking law); COMMANDs are ignored (``commands_ignored``).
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
  ``device_time_us`` is the scheduled sample time since the device started.  A tick missed by
  more than one period (an overloaded machine) is skipped and counted (``missed_ticks``), as a
  real board that overran its loop would.
"""

from __future__ import annotations

__all__ = ["EmulatedDevice", "FAULT3_INTERVAL"]

import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from dmdl.io.emu_plant import EmulatedPlant
from dmdl.io.protocol import (
    ARM,
    COMMAND,
    DISARM,
    FAULT_FRAME_ERRORS,
    FAULT_LIMIT,
    FAULT_WATCHDOG,
    HELLO,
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
    encode,
)

FAULT3_INTERVAL = 1.0
"""Seconds between FAULT(3) reports (host frame errors)."""

_SENT_KEEP = 8192  # frames kept for tests (seq -> wire bytes)


class EmulatedDevice:
    """The board's protocol state machine (see the module docstring).

    Parameters
    ----------
    physics : the plant and its motor driver.
    rate_hz, u_max, adc_bits, watchdog_ms, name : what INFO announces (checked by the emulator).
    limits : ``(max |theta1|, max |theta1_dot|)``, either None for no limit.
    transmit : sends one wire frame towards the host (the link; dropped when nobody listens).
    log : the emulator's event log.

    The counters (``hello_count``, ``commands_received``...) and ``armed`` are written by the
    device's thread only; other threads read them.
    """

    def __init__(self, physics: EmulatedPlant, *, rate_hz: int, u_max: float, adc_bits: int, watchdog_ms: int,
                 name: str, limits: tuple[float | None, float | None],
                 transmit: Callable[[bytes], None], log: Callable[[str], None]) -> None:
        self.physics = physics
        self.rate_hz = rate_hz
        self.period = 1.0 / rate_hz
        self.u_max = u_max
        self.adc_bits = adc_bits
        self.watchdog_ms = watchdog_ms
        self.name = name
        self.limits = limits
        self._transmit = transmit
        self._log = log
        self._inbox: queue.Queue[tuple[float, str, Any]] = queue.Queue()
        self._seq = SeqCounter()
        self._sent: deque[tuple[int, bytes]] = deque(maxlen=_SENT_KEEP)
        self.t0 = 0.0
        self.streaming = False
        self.stalled = False
        self._clamped = False
        self._wd_tripped = False
        self._last_cmd_t = 0.0
        self._bad_pending = 0
        self._last_fault3 = -math.inf
        self._k = 1
        self._next_tick = math.inf
        self._wd_s = watchdog_ms / 1000.0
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
        self.faults_sent: list[tuple[int, int]] = []

    @property
    def channels(self) -> int:
        """INFO ``channels``: the number of link angles in each SAMPLE."""
        return len(self.physics.channel_names)

    @property
    def info(self) -> Info:
        """The INFO message this device answers HELLO with."""
        return Info(proto=PROTO_VERSION, channels=self.channels, adc_bits=self.adc_bits, flags=0,
                    sample_rate_hz=self.rate_hz, watchdog_ms=self.watchdog_ms, u_max=self.u_max, name=self.name)

    @property
    def sent_frames(self) -> dict[int, bytes]:
        """The most recent frames the device sent, ``seq -> wire bytes`` (before link faults)."""
        return dict(list(self._sent))

    # -- the inbox (any thread) ------------------------------------------------------------

    def deliver(self, t: float, kind: str, item: Any = None) -> None:
        """Queue what arrived at ``t``: ``"frame"`` ``(seq, msg)``, ``"bad"`` (a count of bad
        frames), ``"connected"``, ``"disconnected"``, ``"hangup"``, or ``"wake"`` (stop)."""
        self._inbox.put((t, kind, item))

    # -- the board's main loop (the device's thread) -----------------------------------------

    def run(self, t0: float, running: threading.Event) -> None:
        """The main loop, from ``t0`` (``time.monotonic``, the zero of ``device_time_us``) while
        ``running`` is set."""
        self.t0 = t0
        self._k = 1
        self._next_tick = t0 + self.period
        self._wd_s = self.watchdog_ms / 1000.0
        try:
            while running.is_set():
                due, _ = self._next_deadline()
                try:
                    item: tuple[float, str, Any] | None = self._inbox.get(timeout=max(0.0, due - time.monotonic()))
                except queue.Empty:
                    item = None
                if item is not None:
                    self._run_until(item[0])
                    self._handle(*item)
                self._run_until(time.monotonic())
                if self._inbox.empty():
                    self.physics.prefetch(self._next_tick)
        except Exception as exc:  # a bug here must not leave a silent zombie device
            self._log(f"device loop crashed: {type(exc).__name__}: {exc}")
            raise

    def _send(self, msg: Message) -> None:
        seq = self._seq.next()
        wire = encode(msg, seq)
        self._sent.append((seq, wire))
        self.frames_sent += 1
        self._transmit(wire)

    def _disarm(self, now: float, why: str) -> None:
        self.physics.advance(now)
        self.armed = False
        self.physics.set_law(False, 0.0)
        self._log(why)

    def _frame_error(self, n: int = 1) -> None:
        self.frames_bad += n
        self._bad_pending += n

    def _handle(self, t: float, kind: str, item: Any) -> None:
        t = max(t, self.physics.t)
        if kind == "bad":
            self._frame_error(int(item))
            return
        if kind == "connected":
            self.streaming = False  # a new host: silent until its HELLO
            self._log("host connected")
            return
        if kind in ("disconnected", "hangup"):
            self.streaming = False
            if kind == "disconnected":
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
            self.streaming = True
        elif tp == ARM:
            self.physics.advance(t)
            self.armed = True
            self.arm_count += 1
            self.physics.set_law(True, 0.0)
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
                self._frame_error()
                self._log(f"COMMAND with non-finite u={u} dropped")
                return
            self.last_command = u
            if not self.armed:
                self.commands_ignored += 1
                return
            self.physics.advance(t)
            self._clamped = abs(u) > self.u_max
            u_new = min(self.u_max, max(-self.u_max, u))
            if u_new != self.physics.u_cmd:
                self.physics.set_law(True, u_new)
            self._last_cmd_t = t
        else:
            # A device-to-host type arriving at the device is not a host message.
            self._frame_error()
            self._log(f"unexpected frame type 0x{tp:02x} from the host dropped")

    def _sample(self, t: float) -> None:
        angle, velocity, counts = self.physics.measure(self.adc_bits)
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
        if not self.streaming or self.stalled:
            return
        status = (STATUS_ARMED if self.armed else 0) | (STATUS_CLAMPED if self._clamped else 0)
        status |= STATUS_WATCHDOG if self._wd_tripped else 0
        t_us = int(round((t - self.t0) * 1e6)) & 0xFFFFFFFF
        self._send(Sample(t_us, status, angle, velocity, counts))
        self.samples_sent += 1

    def _next_deadline(self) -> tuple[float, str]:
        """The device's next timed duty: a sample tick, the watchdog, or a FAULT(3) report."""
        due, what = self._next_tick, "tick"
        if self.armed and self._last_cmd_t + self._wd_s < due:
            due, what = self._last_cmd_t + self._wd_s, "watchdog"
        if self._bad_pending and self._last_fault3 + FAULT3_INTERVAL < due:
            due, what = self._last_fault3 + FAULT3_INTERVAL, "fault3"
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
                self.physics.advance(due)
                self._sample(due)
                self._k += 1
                self._next_tick = self.t0 + self._k * self.period
                now = time.monotonic()
                if self._next_tick < now - self.period:
                    skip = int((now - self._next_tick) / self.period)
                    self.missed_ticks += skip
                    self._k += skip
                    self._next_tick = self.t0 + self._k * self.period
            elif what == "watchdog":
                self.watchdog_trips += 1
                self._wd_tripped = True
                self._disarm(due, f"watchdog: no COMMAND for {self.watchdog_ms} ms; disarmed")
                self._send(Fault(FAULT_WATCHDOG, 0))
                self.faults_sent.append((FAULT_WATCHDOG, 0))
            else:
                n = min(self._bad_pending, 255)
                self._bad_pending = 0
                self._last_fault3 = time.monotonic()  # the once-a-second rule counts from the real send
                self._send(Fault(FAULT_FRAME_ERRORS, n))
                self.faults_sent.append((FAULT_FRAME_ERRORS, n))
                self._log(f"FAULT(3, {n}) sent: host frame errors")
