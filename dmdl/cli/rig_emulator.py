"""``dmdl rig-emulator``: a pretend pendulum rig on a pseudo-terminal or a TCP port.

The command runs :class:`dmdl.io.emulator.RigEmulator` until SIGINT or SIGTERM and prints the
address a host opens (the pty's ``/dev/pts/N`` or ``socket://127.0.0.1:PORT``) as the first
line of stdout, flushed, so that scripts and tests can read it.
"""

from __future__ import annotations

__all__ = ["add_parser", "run"]

import argparse
import signal
import sys
import threading
from types import FrameType
from typing import Any

from dmdl.errors import ParameterError

DESCRIPTION = """\
Pretend to be a pendulum rig's controller board (the device side of rig protocol v1), so that
`dmdl run --device` can be tried, tested and debugged without hardware.

The emulator simulates a catalogue plant in real time (the model of `dmdl plants NAME`), answers
HELLO with INFO, streams SAMPLE frames at --rate (motor angle and velocity, and the 12-bit raw
counts of the link angles), obeys ARM, DISARM and COMMAND (clamped to the plant's u_max), and
keeps the board's safety rules: it disarms itself and sends FAULT 1 when armed and no COMMAND
came for 100 ms (the watchdog), FAULT 2 when the motor leaves its safe range, and FAULT 3 (at
most once a second) when it receives bad frames.  Disarmed, the motor is brought to rest and
held.

It can also misbehave on purpose, to see what the host does: --drop and --corrupt lose or
garble bytes on their way to the host, --baud throttles the link (with --link thesis, the
double pendulum's radio: 50 samples/s, 10 ms delay, 19.2 kbit/s, a 180-byte buffer that drops
bytes on overrun), --stall-after stops the samples while keeping the port open, and
--hangup-after closes the port (the emulator then exits).

The first line printed is the address to give the host; the emulator runs until Ctrl-C or
SIGTERM and then exits with status 0.

The same emulator also runs inside the host's own process, with no pseudo-terminal or port and on
any OS, through the device URL emu://PLANT?option=value&... (a pyserial URL handler): its query
parameters are this command's options, without the dashes of --: rate, link, drop, corrupt,
fault-direction, latency, baud, buffer, watchdog, u-max, stall-after, hangup-after, seed, start,
name.  For example  dmdl run scripts/rig_swingup.chor --device "emu://rotary_pendulum?link=thesis&rate=60"
"""

EPILOG = """\
examples (the emulator in one terminal, the host in another):
  $ dmdl rig-emulator --plant rotary_pendulum --pty --rate 60
  /dev/pts/7                              <- the device path, first line of stdout
  $ dmdl run scripts/swingup.chor --device /dev/pts/7

  --rate is the script's rate (swingup.chor: 60 Hz); without it the emulator samples at 50 Hz

  over TCP instead of a pseudo-terminal:
  $ dmdl rig-emulator --tcp 5555 --rate 60
  socket://127.0.0.1:5555
  $ dmdl run scripts/swingup.chor --device socket://127.0.0.1:5555

  a bad day on the radio:
  $ dmdl rig-emulator --link thesis --drop 0.01 --corrupt 0.005 --stall-after 10

  start elsewhere than hanging down: --start up   or   --start 0,0,0.1,0

  no emulator to start, in the host's process (any OS): the options are the URL's query
  $ dmdl run scripts/swingup.chor --device "emu://rotary_pendulum?rate=60"
"""


def _probability(text: str) -> float:
    try:
        p = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1], got {text!r}") from None
    if not 0.0 <= p <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1], got {text!r}")
    return p


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``rig-emulator`` on the ``dmdl`` subparsers."""
    parser = sub.add_parser(
        "rig-emulator",
        help="pretend to be a pendulum rig on a pseudo-terminal or TCP port (for dmdl run --device)",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--plant", default="rotary_pendulum", metavar="NAME",
                        help="the catalogue plant to simulate (default rotary_pendulum; see `dmdl plants`)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--pty", action="store_true",
                       help="serve a pseudo-terminal and print its /dev/pts/N path (the default)")
    where.add_argument("--tcp", type=int, metavar="PORT",
                       help="serve raw TCP on 127.0.0.1:PORT (0: any free port); prints socket://127.0.0.1:PORT")
    parser.add_argument("--rate", type=float, metavar="HZ", help="samples per second (default 50)")
    parser.add_argument("--link", choices=["thesis"],
                        help="a link preset: thesis = 50 Hz, 10 ms latency, 12-bit counts, 19200 baud, 180-byte buffer")
    parser.add_argument("--drop", type=_probability, default=0.0, metavar="P",
                        help="probability that a byte to the host is lost (default 0)")
    parser.add_argument("--corrupt", type=_probability, default=0.0, metavar="P",
                        help="probability that a byte to the host is garbled (default 0)")
    parser.add_argument("--fault-direction", choices=["to_host", "to_device", "both"], default="to_host",
                        help="which direction --drop and --corrupt act on (default to_host)")
    parser.add_argument("--latency", type=float, metavar="MS", help="added delay of the samples, ms (default 0)")
    parser.add_argument("--baud", type=float, metavar="N", help="bits per second of the link (default unthrottled)")
    parser.add_argument("--buffer", type=int, metavar="BYTES",
                        help="link FIFO size, bytes; overruns drop bytes (default unlimited)")
    parser.add_argument("--watchdog", type=int, default=100, metavar="MS", help="device watchdog, ms (default 100)")
    parser.add_argument("--u-max", type=float, metavar="U", help="the device's clamp on COMMAND (default the plant's)")
    parser.add_argument("--stall-after", type=float, metavar="S", help="stop sending samples after S seconds")
    parser.add_argument("--hangup-after", type=float, metavar="S", help="close the port after S seconds and exit")
    parser.add_argument("--seed", type=int, default=0, metavar="N", help="seed of the fault injection (default 0)")
    parser.add_argument("--start", metavar="STATE",
                        help="initial state: an equilibrium name (down, up) or values (0,0,3.1,0); default down")
    parser.add_argument("--name", default="dmdl-emu", help="the device name INFO reports (<= 16 ASCII characters)")
    parser.set_defaults(handler=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Run the emulator until SIGINT/SIGTERM (exit 0) or until ``--hangup-after`` (exit 0)."""
    done = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        done.set()

    # Installed before the (slow, scipy) import, so that an early Ctrl-C is a clean stop too.
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _serve(args, done)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _serve(args: argparse.Namespace, done: threading.Event) -> int:
    from dmdl.io.emulator import RigEmulator, parse_start

    for opt in ("stall_after", "hangup_after"):
        v = getattr(args, opt)
        if v is not None and not v >= 0:
            raise ParameterError(f"--{opt.replace('_', '-')}: expected seconds >= 0, got {v}")
    emu = RigEmulator(
        args.plant,
        transport="tcp" if args.tcp is not None else "pty",
        port=args.tcp or 0,
        link=args.link,
        rate_hz=args.rate,
        u_max=args.u_max,
        watchdog_ms=args.watchdog,
        latency_s=None if args.latency is None else args.latency / 1000.0,
        baud=args.baud,
        rx_buffer=args.buffer,
        drop_rate=args.drop,
        corrupt_rate=args.corrupt,
        fault_direction=args.fault_direction,
        seed=args.seed,
        initial_state=None if args.start is None else parse_start(args.start),
        name=args.name,
    )
    if done.is_set():
        return 0
    timers: list[threading.Timer] = []
    try:
        emu.start()
        print(emu.address, flush=True)
        print(
            f"rig emulator: {emu.plant.name}, {emu.rate_hz} samples/s, {emu.channels} channel(s) "
            f"({', '.join(emu.channel_names) or 'none'}), u_max {emu.u_max:g}; Ctrl-C to stop",
            file=sys.stderr,
            flush=True,
        )
        if args.stall_after is not None:
            timers.append(threading.Timer(args.stall_after, emu.stall))
        if args.hangup_after is not None:

            def hang() -> None:
                emu.hangup()
                print("rig emulator: hung up", file=sys.stderr, flush=True)
                done.set()

            timers.append(threading.Timer(args.hangup_after, hang))
        for t in timers:
            t.daemon = True
            t.start()
        # Wait in short slices: a signal handler runs only between the main thread's bytecodes.
        while not done.wait(0.2):
            pass
    finally:
        for t in timers:
            t.cancel()
        emu.stop()
    return 0
