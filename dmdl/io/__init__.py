"""Serial rig I/O: COBS framing, CRC, the protocol v1 codec, transports, logs."""
