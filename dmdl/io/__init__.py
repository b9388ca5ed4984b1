"""Serial rig I/O: COBS framing, CRC, the protocol v1 codec, transports, the rig backend, logs,
and the rig emulator (the device side, for tests without hardware).

Importing :mod:`dmdl.io.transport` (the rig backend and ``--device`` do; this package's names
are imported on first use) registers the package with pyserial as a URL handler package, so that ``serial.serial_for_url("emu://PLANT?...")`` runs the
emulator in process (:mod:`dmdl.io.protocol_emu`)."""

from __future__ import annotations

__all__ = ["RigBackend", "open_transport", "RunLog", "open_log"]

from typing import TYPE_CHECKING

from dmdl.lazy import lazy_getattr

if TYPE_CHECKING:
    from dmdl.io.log import RunLog, open_log
    from dmdl.io.rig import RigBackend
    from dmdl.io.transport import open_transport

# imported when first asked for: the executor's log writer does not need the serial stack
_LAZY = {"RunLog": "dmdl.io.log", "open_log": "dmdl.io.log", "RigBackend": "dmdl.io.rig",
         "open_transport": "dmdl.io.transport"}


__getattr__ = lazy_getattr(__name__, _LAZY, globals())
