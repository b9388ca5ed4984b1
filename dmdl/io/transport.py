"""Byte transports for the rig protocol v1, over pyserial's URL handlers.

:func:`open_transport` opens what ``serial.serial_for_url`` opens: a device path
(``/dev/ttyACM0``, ``COM3``) or a URL whose scheme pyserial finds a handler for in
``serial.protocol_handler_packages``: ``loop://`` (a loopback, for tests), ``socket://host:port``
(a raw TCP byte stream: dmdl's emulator or a serial-to-network bridge), ``rfc2217://host:port``
(a Telnet COM-port server), and dmdl's own ``emu://PLANT?...`` (the rig emulator in process,
:mod:`dmdl.io.protocol_emu`; this module registers the package ``dmdl.io`` with pyserial).
Four of pyserial's handlers are refused, as no rig link: ``spy://`` writes a trace to any file
named in the URL, ``hwgrep://`` opens whichever port first matches a pattern (possibly another
board), ``alt://`` picks an implementation class by name, ``cp2110://`` needs a HID library.

pyserial's errors become dmdl's :class:`~dmdl.errors.LinkError`, with a hint: a scheme no handler
knows (with the schemes that are known), a malformed URL, a port that cannot be opened.  The
:class:`Transport` it returns sends messages with the host-to-device sequence number and reads
decoded messages with a timeout; every error of the port becomes a ``LinkError`` saying what
happened.
"""

from __future__ import annotations

__all__ = ["Transport", "Received", "open_transport", "url_schemes", "URL_FORMATS", "DEFAULT_POLL", "STALE_GAP",
           "HANDLER_PACKAGE"]

import importlib
import pkgutil
import re
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import serial

from dmdl.errors import DmdlError, LinkError, ParameterError, did_you_mean
from dmdl.io.framing import FrameDecoder
from dmdl.io.protocol import Message, ProtocolError, SeqCounter, decode, encode, seq_gap

URL_FORMATS = (
    "a device path (/dev/ttyUSB0, /dev/ttyACM0, COM3)",
    "loop:// (loopback)",
    "socket://host:port (raw TCP)",
    "rfc2217://host:port (Telnet COM port)",
    "emu://PLANT?option=value&... (the rig emulator, in process)",
)

HANDLER_PACKAGE = "dmdl.io"
"""The package pyserial searches for dmdl's URL handlers (``protocol_emu``: ``emu://``)."""

# pyserial looks a URL's scheme up in these packages, in order; its own come first
if HANDLER_PACKAGE not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append(HANDLER_PACKAGE)

DEFAULT_POLL = 0.005
"""Seconds one blocking read of the port waits at most; :meth:`Transport.recv` loops on it."""

STALE_GAP = 0x8000
"""A device sequence number this many or more (mod 65536) past the newest one is taken as
behind it, i.e. a duplicated or reordered frame: more than 32,767 frames lost in a row would
have tripped the host watchdog long before."""

_REFUSED = {
    "spy": "it writes a trace of the link to the file its URL names",
    "hwgrep": "it opens whichever port first matches a pattern, possibly another board",
    "alt": "it chooses a serial implementation class by name",
    "cp2110": "it needs the hid package and is not a rig link dmdl supports",
}


@dataclass(frozen=True)
class Received:
    """A decoded message, its sequence number and when its frame was completed (time.monotonic)."""

    seq: int
    msg: Message
    t: float


class Transport:
    """A framed message link on an open pyserial port.

    Parameters
    ----------
    port : an open ``serial.SerialBase`` (from ``serial.serial_for_url``); its ``timeout``
        bounds one blocking read.
    url : for messages.

    Attributes
    ----------
    decoder : the :class:`~dmdl.io.framing.FrameDecoder` with its error counters
    protocol_errors : frames with a good CRC that are not v1 messages (dropped)
    last_protocol_error : ``(type byte, reason)`` of the last such frame, or None
    rx_dropped : device frames missing by sequence number (gaps in the device's seq)
    rx_stale : device frames dropped because their sequence number repeats or is behind the
        newest one received (a duplicated or reordered frame: its measurement is old news)
    frames_sent : frames written
    """

    def __init__(self, port: Any, url: str = "") -> None:
        self.port = port
        self.url = url or str(getattr(port, "portstr", "") or "")
        self.decoder = FrameDecoder()
        self.seq = SeqCounter()
        self.protocol_errors = 0
        self.last_protocol_error: tuple[int, str] | None = None
        self.rx_dropped = 0
        self.rx_stale = 0
        self.frames_sent = 0
        self._last_rx_seq: int | None = None
        self._queue: deque[Received] = deque()
        self._wlock = threading.Lock()
        self._closed = False

    # -- sending ---------------------------------------------------------------------------

    def send(self, msg: Message) -> int:
        """Write ``msg`` with the next host sequence number; return that number.

        Raises :class:`~dmdl.errors.LinkError` if the port is closed or the write fails.
        """
        with self._wlock:
            if self._closed:
                raise LinkError(f"link {self.url}: cannot send {type(msg).__name__}, the port is closed")
            seq = self.seq.peek
            frame = encode(msg, seq)
            try:
                self.port.write(frame)
            except (serial.SerialException, OSError, ValueError, TypeError) as e:
                # pyserial raises TypeError/ValueError on some backends when the port went away
                raise LinkError(f"link lost on {self.url}: write failed ({e})") from e
            self.seq.next()
            self.frames_sent += 1
            return seq

    # -- receiving -------------------------------------------------------------------------

    def recv(self, timeout: float | None) -> Received | None:
        """The next decoded device message, waiting at most ``timeout`` seconds (None: the
        port's poll once); None if nothing came in time.

        Bad frames are dropped (counted in :attr:`decoder`); frames that are not v1 messages
        are dropped and counted in :attr:`protocol_errors`.  Raises
        :class:`~dmdl.errors.LinkError` on a hang-up.
        """
        if self._queue:
            return self._queue.popleft()
        deadline = None if timeout is None else time.monotonic() + max(0.0, float(timeout))
        while True:
            self._read_some()
            if self._queue:
                return self._queue.popleft()
            if deadline is None or time.monotonic() >= deadline:
                return None

    def recv_until(self, timeout: float, *types: type) -> Received | None:
        """The next message of one of ``types`` within ``timeout`` s; other messages are kept
        for later :meth:`recv` calls, in order."""
        deadline = time.monotonic() + timeout
        kept: list[Received] = []
        try:
            while True:
                r = self.recv(max(0.0, deadline - time.monotonic()))
                if r is None:
                    return None
                if isinstance(r.msg, types):
                    return r
                kept.append(r)
        finally:
            self._queue.extendleft(reversed(kept))

    def pending(self) -> int:
        """Decoded messages waiting in the queue."""
        return len(self._queue)

    def reset_rx_seq(self) -> None:
        """Forget the last device sequence number (a board that reset starts again at 0)."""
        self._last_rx_seq = None

    def flush_input(self) -> None:
        """Drop decoded messages still queued and bytes of a partial frame."""
        self._queue.clear()
        self.decoder.reset()

    def _read_some(self) -> None:
        if self._closed:
            raise LinkError(f"link lost on {self.url}: the port is closed")
        try:
            data = self.port.read(1)
            if data:
                waiting = self.port.in_waiting
                if waiting:
                    data += self.port.read(waiting)
        except (serial.SerialException, OSError, ValueError, TypeError, AttributeError) as e:
            raise LinkError(f"link lost on {self.url}: read failed ({e})") from e
        if not data:
            return
        now = time.monotonic()
        for body in self.decoder.feed(data):
            try:
                seq, msg = decode(body)
            except ProtocolError as e:
                self.protocol_errors += 1
                self.last_protocol_error = (body[0] if body else -1, str(e))
                continue
            if self._last_rx_seq is not None:
                gap = seq_gap(self._last_rx_seq, seq)
                if gap >= STALE_GAP:
                    # the same number again, or one behind the newest: a duplicated or
                    # reordered frame, not 65,535 lost ones; drop it and keep the newest
                    self.rx_stale += 1
                    continue
                self.rx_dropped += gap
            self._last_rx_seq = seq
            self._queue.append(Received(seq, msg, now))

    # -- life ------------------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Close the port (idempotent, never raises)."""
        with self._wlock:
            if self._closed:
                return
            self._closed = True
        try:
            self.port.close()
        except Exception:  # noqa: BLE001 - closing a dead port must not mask the real error
            pass

    def stats(self) -> dict[str, int]:
        """Frame counters of both directions."""
        return {
            **self.decoder.stats(),
            "protocol_errors": self.protocol_errors,
            "rx_dropped": self.rx_dropped,
            "rx_stale": self.rx_stale,
            "frames_sent": self.frames_sent,
        }

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def url_schemes() -> list[str]:
    """The URL schemes pyserial has a handler for (its ``protocol_handler_packages``), but those
    :func:`open_transport` refuses: what a rig's URL may start with."""
    found: set[str] = set()
    for package in serial.protocol_handler_packages:
        try:
            path = importlib.import_module(package).__path__
        except (ImportError, AttributeError):
            continue
        found.update(name[len("protocol_"):] for _, name, _ in pkgutil.iter_modules(path) if name.startswith("protocol_"))
    return sorted(found - set(_REFUSED))


_NOT_KNOWN = re.compile(r"protocol '(.*)' not known")


def _open_hint(scheme: str) -> str:
    """What to check when a port of this kind does not open."""
    if not scheme:
        return ("check the device path, that the board is plugged in, and (on Linux) that you may open it: "
                "the dialout group")
    if scheme == "socket":
        return "expected socket://HOST:PORT, a numeric port with something listening there (dmdl rig-emulator --tcp PORT)"
    if scheme == "rfc2217":
        return "expected rfc2217://HOST:PORT of a Telnet COM-port server"
    return f"see the {scheme}:// handler's URL format"


def open_transport(url: str, baud: int = 115200, timeout: float = DEFAULT_POLL) -> Transport:
    """Open ``url`` (see :data:`URL_FORMATS`) at ``baud`` (8N1) and wrap it in a :class:`Transport`.

    The URL's scheme is looked up by pyserial itself (``serial.serial_for_url``), so any handler
    registered in ``serial.protocol_handler_packages`` works, dmdl's ``emu://`` among them; a
    few are refused (module docstring).  ``timeout`` is the longest one blocking read waits (the
    granularity of :meth:`Transport.recv`); it does not limit how long ``recv`` may wait.

    Raises
    ------
    LinkError
        For a scheme no handler knows or one refused (naming the formats expected), a malformed
        URL, or a port that cannot be opened; a handler's own dmdl error (``emu://``'s) as it is.
    ParameterError
        For a baud rate or timeout that is not positive.
    """
    if not isinstance(url, str) or not url:
        raise LinkError(f"rig URL: expected one of {'; '.join(URL_FORMATS)}, got {url!r}")
    if isinstance(baud, bool) or not isinstance(baud, int) or baud <= 0:
        raise ParameterError(f"baud: expected a positive integer (115200, 19200...), got {baud!r}")
    if not (isinstance(timeout, (int, float)) and timeout > 0):
        raise ParameterError(f"transport timeout: expected a positive number of seconds, got {timeout!r}")
    scheme, sep, _ = url.partition("://")
    scheme = scheme.lower() if sep else ""
    if scheme in _REFUSED:
        raise LinkError(
            f"rig URL {url!r}: pyserial's {scheme}:// is refused ({_REFUSED[scheme]}); "
            f"expected {'; '.join(URL_FORMATS)}"
        )
    if any(ord(c) < 32 or ord(c) == 127 for c in url):
        raise LinkError(f"rig URL {url!r}: control characters are not part of a device path or URL")
    try:
        port = serial.serial_for_url(url, baudrate=baud, timeout=timeout, write_timeout=1.0)
    except DmdlError:
        raise  # a dmdl handler's own error (emu://): it already says what is wrong
    except ValueError as e:
        m = _NOT_KNOWN.search(str(e))
        if m is None:  # a malformed URL or setting, in pyserial's words
            raise LinkError(f"rig URL {url!r} is not valid: {e}; expected {'; '.join(URL_FORMATS)}") from e
        known = url_schemes()
        hint = did_you_mean(m.group(1), known)
        raise LinkError(
            f"rig URL {url!r}: unknown scheme {m.group(1)!r}{f' (did you mean {hint!r}?)' if hint else ''}: "
            f"no pyserial URL handler has it (known: {', '.join(s + '://' for s in known)}); "
            f"expected {'; '.join(URL_FORMATS)}"
        ) from e
    except (KeyError, TypeError) as e:
        # pyserial 3.5's loop:// and socket:// handlers fail this way on an unknown URL option
        raise LinkError(f"rig URL {url!r} is not valid: pyserial's {scheme}:// handler cannot read it "
                        f"({type(e).__name__}: {e}); expected {'; '.join(URL_FORMATS)}") from e
    except (serial.SerialException, OSError) as e:
        raise LinkError(f"cannot open rig link {url!r}: {e} ({_open_hint(scheme)})") from e
    return Transport(port, url)
