"""The pyserial URL handler ``emu://``: the rig emulator in the host's own process.

``serial.serial_for_url("emu://rotary_pendulum?link=thesis&rate=60")`` starts a
:class:`~dmdl.io.emulator.RigEmulator` on an in-process byte pipe
(:class:`~dmdl.io.emu_link.MemoryPort`) and returns a pyserial port on its host end: no
pseudo-terminal, no TCP port, any OS.  pyserial finds this module by the URL's scheme in
``serial.protocol_handler_packages``, to which :mod:`dmdl.io.transport` adds ``"dmdl.io"``
(importing :mod:`dmdl.io` is enough).  So ``dmdl run SCRIPT --device "emu://..."`` and
``dmdl repl SCRIPT --device "emu://..."`` drive the emulated rig exactly as they drive a board.

The URL is ``emu://PLANT?option=value&...``: ``PLANT`` a catalogue name (default
``rotary_pendulum``), the options those of ``dmdl rig-emulator`` (:data:`OPTIONS`), written
without the leading dashes (``fault-direction`` or ``fault_direction``).  The port's own
``baudrate`` (the host's ``--baud``) does not throttle the emulated link: ``baud=`` (or the
``thesis`` preset) does, as the radio would whatever the host's UART is set to.  Closing the
port stops the emulator; ``hangup-after`` closes it from the device's side, as a pulled cable.

A URL that is not one (an unknown option, a bad value, an unknown plant) is an
:class:`EmulatorURLError` when the port is opened: a :class:`~dmdl.errors.LinkError` for dmdl,
a ``serial.SerialException`` for pyserial's users.
"""

from __future__ import annotations

__all__ = ["Serial", "EmulatorURL", "EmulatorURLError", "OPTIONS", "parse_url"]

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlsplit

from serial.serialutil import PortNotOpenError, SerialBase, SerialException, to_bytes

from dmdl.errors import DmdlError, LinkError, did_you_mean

if TYPE_CHECKING:
    from dmdl.io.emu_link import MemoryPort
    from dmdl.io.emulator import RigEmulator

DEFAULT_PLANT = "rotary_pendulum"


class EmulatorURLError(LinkError, SerialException):
    """An ``emu://`` URL that cannot be run: a dmdl :class:`~dmdl.errors.LinkError` and a
    pyserial ``SerialException`` (both ``OSError``)."""


def _number(key: str, text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"option {key}: expected a number, got {text!r}") from None


def _integer(key: str, text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"option {key}: expected a whole number, got {text!r}") from None


def _text(key: str, text: str) -> str:
    return text


def _milliseconds(key: str, text: str) -> float:
    return _number(key, text) / 1000.0


def _seconds(key: str, text: str) -> float:
    v = _number(key, text)
    if not v >= 0:
        raise ValueError(f"option {key}: expected seconds >= 0, got {text!r}")
    return v


def _start(key: str, text: str) -> str | list[float]:
    from dmdl.io.emulator import parse_start

    return parse_start(text)


#: The URL's options: the query key (``dmdl rig-emulator``'s option without ``--``), the
#: :class:`~dmdl.io.emulator.RigEmulator` argument it sets (``stall_after``, ``hangup_after``:
#: the handler's timers), how its text is read, and what it is.
OPTIONS: dict[str, tuple[str, Callable[[str, str], Any], str]] = {
    "rate": ("rate_hz", _number, "samples per second (default 50)"),
    "link": ("link", _text, "a link preset: thesis (50 Hz, 10 ms latency, 12-bit counts, 19200 baud, 180-byte buffer)"),
    "drop": ("drop_rate", _number, "probability that a byte to the host is lost"),
    "corrupt": ("corrupt_rate", _number, "probability that a byte to the host is garbled"),
    "fault-direction": ("fault_direction", _text, "where drop and corrupt act: to_host, to_device, both"),
    "latency": ("latency_s", _milliseconds, "added delay of the samples, ms"),
    "baud": ("baud", _number, "bits per second of the emulated link (default unthrottled)"),
    "buffer": ("rx_buffer", _integer, "link FIFO size, bytes; overruns drop bytes"),
    "watchdog": ("watchdog_ms", _integer, "device watchdog, ms (default 100)"),
    "u-max": ("u_max", _number, "the device's clamp on COMMAND (default the plant's)"),
    "stall-after": ("stall_after", _seconds, "stop sending samples after S seconds"),
    "hangup-after": ("hangup_after", _seconds, "close the port after S seconds"),
    "seed": ("seed", _integer, "seed of the fault injection (default 0)"),
    "start": ("initial_state", _start, "initial state: an equilibrium name (down, up) or values (0,0,3.1,0)"),
    "name": ("name", _text, "the device name INFO reports (<= 16 ASCII characters)"),
}

_FORMAT = "emu://PLANT?option=value&... (e.g. emu://rotary_pendulum?link=thesis&rate=60)"


@dataclass(frozen=True)
class EmulatorURL:
    """An ``emu://`` URL, read: the plant's name, the emulator's arguments, the timers."""

    plant: str
    options: dict[str, Any] = field(default_factory=dict)
    stall_after: float | None = None
    hangup_after: float | None = None


def _error(url: str, reason: str) -> EmulatorURLError:
    return EmulatorURLError(f"emu:// URL {url!r}: {reason} (expected {_FORMAT}; options: {', '.join(OPTIONS)})")


def parse_url(url: str) -> EmulatorURL:
    """Read ``emu://PLANT?option=value&...`` (module docstring); an :class:`EmulatorURLError`
    says what is wrong with it.  The values' ranges are checked when the emulator is made."""
    try:
        parts = urlsplit(url)
    except ValueError as e:
        raise _error(url, str(e)) from None
    if parts.scheme.lower() != "emu":
        raise _error(url, f"not an emu:// URL (scheme {parts.scheme!r})")
    if parts.path not in ("", "/"):
        raise _error(url, f"unexpected path {parts.path!r} after the plant's name")
    if parts.fragment:
        raise _error(url, f"unexpected fragment #{parts.fragment}")
    plant = parts.netloc or DEFAULT_PLANT  # an unknown name: the catalogue says so, with a suggestion
    try:
        query = parse_qs(parts.query, keep_blank_values=True, strict_parsing=bool(parts.query))
    except ValueError as e:
        raise _error(url, f"the query is not option=value&...: {e}") from None
    options: dict[str, Any] = {}
    timers: dict[str, float] = {}
    for raw_key, values in query.items():
        key = raw_key.strip().lower().replace("_", "-")
        if key not in OPTIONS:
            hint = did_you_mean(key, OPTIONS)
            raise _error(url, f"unknown option {raw_key!r}" + (f"; did you mean {hint!r}?" if hint else ""))
        if len(values) > 1:
            raise _error(url, f"option {key} is given {len(values)} times")
        arg, read, _what = OPTIONS[key]
        try:
            value = read(key, values[0])
        except (ValueError, DmdlError) as e:
            raise _error(url, str(e)) from None
        if arg in ("stall_after", "hangup_after"):
            timers[arg] = value
        else:
            options[arg] = value
    return EmulatorURL(plant, options, timers.get("stall_after"), timers.get("hangup_after"))


class Serial(SerialBase):
    """A pyserial port whose other end is a :class:`~dmdl.io.emulator.RigEmulator` in this process.

    Opened by ``serial.serial_for_url("emu://...")``; :attr:`emulator` is the running emulator
    (its events and counters, for tests).  Reads and writes are those of a serial port: ``read``
    waits up to the port's ``timeout`` (None: until ``size`` bytes come, 0: not at all), and after
    the emulator hung up, a read with nothing left or a write raises ``SerialException``.
    """

    is_open: bool  # SerialBase's

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._emulator: RigEmulator | None = None
        self._pipe: MemoryPort | None = None
        self._timers: list[threading.Timer] = []
        super().__init__(*args, **kwargs)

    @property
    def emulator(self) -> RigEmulator | None:
        """The emulator behind the port while it is open."""
        return self._emulator

    def open(self) -> None:
        """Read the URL, make and start the emulator; :class:`EmulatorURLError` if the URL is bad."""
        if self.is_open:
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        url = str(self._port)
        spec = parse_url(url)
        from dmdl.io.emulator import RigEmulator

        try:
            emu = RigEmulator(spec.plant, transport="memory", **spec.options)
        except DmdlError as e:
            raise _error(url, str(e)) from None
        self._reconfigure_port()
        emu.start()
        self._emulator, self._pipe = emu, emu.memory_port
        if spec.stall_after is not None:
            self._timers.append(threading.Timer(spec.stall_after, emu.stall))
        if spec.hangup_after is not None:
            self._timers.append(threading.Timer(spec.hangup_after, emu.hangup))
        for t in self._timers:
            t.daemon = True
            t.start()
        self.is_open = True

    def close(self) -> None:
        """Stop the emulator (idempotent)."""
        for t in self._timers:
            t.cancel()
        self._timers = []
        emu, self._emulator, self._pipe = self._emulator, None, None
        self.is_open = False
        if emu is not None:
            emu.stop()
        super().close()

    def _reconfigure_port(self) -> None:
        # the host's settings do not shape the emulated link (its baud= does); they must be sane
        if not isinstance(self._baudrate, int) or not 0 < self._baudrate < 2**32:
            raise ValueError(f"invalid baudrate: {self._baudrate!r}")

    def _open_pipe(self) -> MemoryPort:
        if not self.is_open or self._pipe is None:
            raise PortNotOpenError()
        return self._pipe

    @property
    def in_waiting(self) -> int:
        """Bytes from the emulated board waiting to be read."""
        return self._open_pipe().host_pending()

    @property
    def out_waiting(self) -> int:
        """0: what is written reaches the emulated link at once (its own timing applies there)."""
        self._open_pipe()
        return 0

    def read(self, size: int = 1) -> bytes:
        pipe = self._open_pipe()
        data = pipe.host_read(size, self._timeout)
        if not data and size > 0 and pipe.closed:
            raise SerialException(f"{self._port}: the emulated rig hung up (port closed)")
        return data

    def write(self, data: Any) -> int:
        pipe = self._open_pipe()
        raw = to_bytes(data)
        n = pipe.host_write(raw)
        if raw and n == 0:
            raise SerialException(f"{self._port}: the emulated rig hung up (port closed)")
        return n

    def reset_input_buffer(self) -> None:
        self._open_pipe().host_clear()

    def reset_output_buffer(self) -> None:
        # nothing waits on the host's side: written bytes are already on the emulated link
        self._open_pipe()

    # The emulated board has no modem or break lines (DTR does not reset it): setting them
    # changes nothing, as on a USB CDC board that ignores them.
    def _update_dtr_state(self) -> None:
        self._open_pipe()

    def _update_rts_state(self) -> None:
        self._open_pipe()

    def _update_break_state(self) -> None:
        self._open_pipe()
