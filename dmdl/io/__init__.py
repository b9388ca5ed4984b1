"""Serial rig I/O: COBS framing, CRC, the protocol v1 codec, transports, the rig backend, logs,
and the rig emulator (the device side, for tests without hardware).

Importing this package registers it with pyserial as a URL handler package
(:mod:`dmdl.io.transport`), so that ``serial.serial_for_url("emu://PLANT?...")`` runs the
emulator in process (:mod:`dmdl.io.protocol_emu`)."""

from __future__ import annotations

__all__ = ["RigBackend", "open_transport", "RunLog", "open_log"]

from dmdl.io.log import RunLog, open_log
from dmdl.io.rig import RigBackend
from dmdl.io.transport import open_transport
