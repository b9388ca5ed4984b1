"""The rig emulator's link: the byte transport between the host and the emulated board, and its timing.

:class:`EmulatedLink` is one of the three parts of :class:`~dmdl.io.emulator.RigEmulator`
(with the physics, :mod:`dmdl.io.emu_plant`, and the protocol state machine,
:mod:`dmdl.io.emu_device`).  It owns a *port* and two threads: one reads the host's bytes,
passes them through the host-to-device :class:`LinkDirection`, decodes the frames and delivers
them to the device; the other writes the device's frames to the port as the device-to-host
direction lets them through.

Each direction is a full-duplex 8N1 UART of ``baud`` bits/s (None: unthrottled; one byte takes
10 / baud seconds on the wire) in front of a FIFO of ``rx_buffer`` bytes that, like the
thesis's radio whose ADC ignores CTS (Section 3.2), *drops the arriving bytes* when full.
``latency_s`` delays the device-to-host stream only: the thesis measured its 10 ms on the
sensor radio, while the motor was commanded over RS-485 at 8.3 kHz.  ``drop_rate`` and
``corrupt_rate`` act per byte on the air (after the FIFO; a dropped byte still takes its wire
time), on the direction(s) chosen by ``fault_direction`` (``"to_host"``, ``"to_device"`` or
``"both"``); a corrupted byte is XORed with a random non-zero mask.  Not modelled: the radio's
half-duplex turn-around, preamble and TX hold-off (folded into the latency).

Ports: :class:`PtyPort` (the master side of a raw pseudo-terminal; the host opens its
``/dev/pts/N``), :class:`TcpPort` (``socket://127.0.0.1:PORT``, one host at a time, a new
connection silent until its HELLO) and :class:`MemoryPort` (an in-process byte pipe, any OS:
the pyserial handler ``emu://``, :mod:`dmdl.io.protocol_emu`, is its host end).
"""

from __future__ import annotations

__all__ = ["LinkDirection", "PtyPort", "TcpPort", "MemoryPort", "EmulatedLink", "Port", "FAULT_DIRECTIONS"]

import errno
import math
import os
import random
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

from dmdl.errors import DmdlError, LinkError
from dmdl.io.framing import FrameDecoder
from dmdl.io.protocol import decode

FAULT_DIRECTIONS = ("to_host", "to_device", "both")

POLL = 0.02
"""Seconds: the I/O threads' longest wait, so that stop() and hangup() act promptly."""


class LinkDirection:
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


# -- ports -----------------------------------------------------------------------------------


class Port(Protocol):
    """The device's end of a transport, as the link's threads use it."""

    kind: str
    closed: bool

    @property
    def address(self) -> str: ...

    @property
    def connected(self) -> bool: ...

    def wait(self, timeout: float) -> bool:
        """Wait at most ``timeout`` s for something to read; True if there may be."""
        ...

    def read(self) -> tuple[bytes, str | None]:
        """The bytes the host sent, and a link event ("connected", "disconnected") or None."""
        ...

    def write(self, data: bytes) -> int:
        """Bytes written towards the host (a short count loses the rest, as on a UART)."""
        ...

    def close(self) -> None: ...


def _select(fds: list[int], timeout: float) -> bool:
    if not fds:
        time.sleep(timeout)
        return False
    try:
        ready, _, _ = select.select(fds, [], [], timeout)
    except (OSError, ValueError):
        return False
    return bool(ready)


class PtyPort:
    """The master side of a raw pseudo-terminal; the host opens :attr:`path` (POSIX only)."""

    kind = "pty"

    def __init__(self) -> None:
        if not hasattr(os, "openpty"):
            raise LinkError("rig emulator: this system has no pseudo-terminals; use transport='tcp' or "
                            "the in-process URL emu://PLANT")
        import tty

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

    def wait(self, timeout: float) -> bool:
        return _select([] if self.closed else [self.master], timeout)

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


class TcpPort:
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

    def wait(self, timeout: float) -> bool:
        if self.closed:
            return _select([], timeout)
        return _select([self.conn.fileno()] if self.conn is not None else [self.listener.fileno()], timeout)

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


class MemoryPort:
    """An in-process byte pipe between a host and the emulated device, on any OS.

    The device's end is the :class:`Port` methods (``wait``, ``read``, ``write``); the host's end
    is ``host_read``, ``host_write`` and ``host_pending`` (:mod:`dmdl.io.protocol_emu` wraps it
    as a pyserial port).  Closing it (the emulator's hang-up or stop) ends both: a host read
    then finds :attr:`closed` and nothing left.
    """

    kind = "memory"
    address = "in-process"

    def __init__(self) -> None:
        lock = threading.Lock()
        self._to_device = bytearray()
        self._to_host = bytearray()
        self._device_cond = threading.Condition(lock)
        self._host_cond = threading.Condition(lock)
        self.closed = False

    @property
    def connected(self) -> bool:
        return not self.closed

    # -- the device's end ----------------------------------------------------------------------

    def wait(self, timeout: float) -> bool:
        with self._device_cond:
            if self.closed:
                self._device_cond.wait(timeout)  # nothing will come: just let the time pass
                return False
            if not self._to_device:
                self._device_cond.wait(timeout)
            return bool(self._to_device)

    def read(self) -> tuple[bytes, str | None]:
        with self._device_cond:
            data = bytes(self._to_device)
            self._to_device.clear()
        return data, None

    def write(self, data: bytes) -> int:
        with self._host_cond:
            if self.closed:
                return 0
            self._to_host += data
            self._host_cond.notify_all()
        return len(data)

    def close(self) -> None:
        with self._host_cond:
            self.closed = True
            self._host_cond.notify_all()
            self._device_cond.notify_all()

    # -- the host's end ------------------------------------------------------------------------

    def host_write(self, data: bytes) -> int:
        """Send ``data`` to the device; 0 when the port is closed."""
        with self._device_cond:
            if self.closed:
                return 0
            self._to_device += data
            self._device_cond.notify_all()
        return len(data)

    def host_read(self, size: int, timeout: float | None) -> bytes:
        """Up to ``size`` bytes from the device: waits until there are ``size``, ``timeout`` s
        have passed (None: no limit, 0: no wait) or the port is closed."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._host_cond:
            while len(self._to_host) < size and not self.closed:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    break
                self._host_cond.wait(left)
            data = bytes(self._to_host[:size])
            del self._to_host[:size]
        return data

    def host_pending(self) -> int:
        """Bytes from the device waiting to be read."""
        with self._host_cond:
            return len(self._to_host)

    def host_clear(self) -> None:
        """Drop the bytes from the device not yet read."""
        with self._host_cond:
            self._to_host.clear()


# -- the link --------------------------------------------------------------------------------


class EmulatedLink:
    """The port, both directions of the emulated UART and the two I/O threads.

    Parameters
    ----------
    port : where the host is (:class:`PtyPort`, :class:`TcpPort`, :class:`MemoryPort`).
    baud, rx_buffer, latency_s, drop_rate, corrupt_rate, fault_direction, seed : the link's
        timing and faults (module docstring).
    deliver : ``deliver(t, kind, item)`` hands the device what arrived (``"frame"``, ``"bad"``,
        ``"connected"``, ``"disconnected"``, ``"hangup"``).
    log : the emulator's event log.
    """

    def __init__(self, port: Port, *, baud: float | None, rx_buffer: int | None, latency_s: float,
                 drop_rate: float, corrupt_rate: float, fault_direction: str, seed: int,
                 deliver: Callable[[float, str, Any], None], log: Callable[[str], None]) -> None:
        self.port = port
        self._deliver = deliver
        self._log = log
        to_host = fault_direction in ("to_host", "both")
        to_dev = fault_direction in ("to_device", "both")
        self.tx = LinkDirection(baud, rx_buffer, latency_s, drop_rate if to_host else 0.0,
                                corrupt_rate if to_host else 0.0, random.Random(seed))
        self.rx = LinkDirection(baud, rx_buffer, 0.0, drop_rate if to_dev else 0.0,
                                corrupt_rate if to_dev else 0.0, random.Random(seed + 1))
        self._decoder = FrameDecoder()
        self._hangup_req = threading.Event()
        self.hung_up = threading.Event()
        self.tx_lost_bytes = 0  # bytes the port would not take (host not reading)

    def transmit(self, wire: bytes) -> None:
        """A frame from the device: on the wire now (never in the past), if a host is there."""
        if self.port.connected:
            self.tx.push(wire, time.monotonic())

    def threads(self, running: threading.Event) -> list[threading.Thread]:
        """The receiving and the sending thread (not started), alive while ``running`` is set."""
        return [threading.Thread(target=self._rx_loop, args=(running,), name="rig-emulator-rx", daemon=True),
                threading.Thread(target=self._tx_loop, args=(running,), name="rig-emulator-tx", daemon=True)]

    def wake(self) -> None:
        """Let the sending thread see a change (stop) at once."""
        with self.tx.cond:
            self.tx.cond.notify_all()

    def hangup(self, timeout: float = 1.0) -> None:
        """Close the port for good: the receiving thread does it (it waits on the port)."""
        self._hangup_req.set()
        if not self.hung_up.wait(timeout):
            self.port.close()
            self.hung_up.set()

    def counters(self) -> dict[str, int]:
        return {
            "tx_lost_bytes": self.tx_lost_bytes,
            "to_host_overrun": self.tx.overrun,
            "to_host_dropped": self.tx.dropped,
            "to_host_corrupted": self.tx.corrupted,
            "to_device_overrun": self.rx.overrun,
            "to_device_dropped": self.rx.dropped,
            "to_device_corrupted": self.rx.corrupted,
        }

    def _rx_loop(self, running: threading.Event) -> None:
        port = self.port
        bad_seen = 0
        while running.is_set():
            if self._hangup_req.is_set() and not self.hung_up.is_set():
                port.close()
                self.tx.clear()
                self._deliver(time.monotonic(), "hangup", None)
                self._log("hung up: port closed")
                self.hung_up.set()
            due = self.rx.next_due()
            timeout = POLL if due is None else min(POLL, max(0.0, due - time.monotonic()))
            ready = port.wait(timeout)
            now = time.monotonic()
            if ready:
                try:
                    data, event = port.read()
                except OSError:
                    data, event = b"", None
                if event == "disconnected":
                    self.tx.clear()  # nobody to send to: what is on the way is lost
                if event:
                    self._deliver(now, event, None)
                if data:
                    self.rx.push(data, now)
            chunk = self.rx.pop_due(now)
            if not chunk:
                continue
            for body in self._decoder.feed(chunk):
                try:
                    seq, msg = decode(body)
                except (DmdlError, ValueError):
                    self._deliver(now, "bad", 1)
                    continue
                self._deliver(now, "frame", (seq, msg))
            if self._decoder.errors != bad_seen:
                self._deliver(now, "bad", self._decoder.errors - bad_seen)
                bad_seen = self._decoder.errors

    def _tx_loop(self, running: threading.Event) -> None:
        link = self.tx
        port = self.port
        while running.is_set():
            with link.cond:
                due = link.next_due()
                now = time.monotonic()
                if due is None:
                    link.cond.wait(POLL)
                    continue
                if due > now:
                    # Sleep until the next byte is due, but no less than 1 ms: at 19.2 kbit/s a
                    # byte takes 0.52 ms, so bytes go out in pairs rather than one wake each.
                    link.cond.wait(min(POLL, max(due - now, 0.001)))
            data = link.pop_due(time.monotonic())
            if data and not self.hung_up.is_set():
                # A short write (a tty nobody reads, a full socket) loses the rest, as a UART
                # would; the host's FrameDecoder drops the torn frame.
                self.tx_lost_bytes += len(data) - port.write(data)
