"""``dmdl animate LOG -o PATH``: a saved log drawn as an animation (GIF or MP4)."""

from __future__ import annotations

__all__ = ["add_parser", "run"]

import argparse
import math
import sys
import time
from pathlib import Path

from dmdl.cli import EXIT_OK, EXIT_USAGE, positive_number

HELP = """\
Draw a log that `dmdl run --log` saved (.csv or .jsonl) as an animation: the plant as it moves
(the rotary arm and its links in perspective, the cart and its poles, the damped pendulum, the
torus as a point on its unwrapped square), the time, atom and mode, each input as a bar against
its bound, and the link's phase portrait traced over each hold's region.  It plays at real
speed, 30 frames a second whatever the sample rate (--speed 2: twice as fast).  A .gif is
written with Pillow, an .mp4 with ffmpeg (which must be on PATH); a .png is one frame
(--frame SECONDS, default the last).  A CSV log records no run: give its script with --script
for the bound and the regions (a JSON-lines log names its own).

examples:
  dmdl run scripts/swingup.chor --log run.jsonl | tail -1 && dmdl animate run.jsonl -o swingup.gif
  dmdl run scripts/torus.chor --log torus.jsonl | tail -1 && dmdl animate torus.jsonl -o torus.mp4
  dmdl run scripts/swingup.chor --log run.jsonl | tail -1 && dmdl animate run.jsonl -o frame.png --frame 8.05
  dmdl run scripts/turns.chor --log turns.csv | tail -1 && dmdl animate turns.csv --script scripts/turns.chor -o turns.gif --speed 2

exit codes: 0 written, 2 usage error: a file that is not a dmdl log, a log from another plant
than the script's, an output that cannot be written, ffmpeg missing for .mp4, no matplotlib.
"""


def _time(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a time in seconds, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite time in seconds, got {text}")
    return v


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("animate", help="draw a saved log as an animation (GIF or MP4)", description=HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", type=Path, help="a log of dmdl run --log (.csv or .jsonl)")
    p.add_argument("-o", "--output", type=Path, metavar="PATH", required=True,
                   help="the animation: .gif (Pillow), .mp4 (ffmpeg), or .png for one frame")
    p.add_argument("--script", type=Path, metavar="SCRIPT",
                   help="the script that made the log (default: the one its run record names)")
    p.add_argument("--speed", type=positive_number, default=1.0, help="times real speed (default 1)")
    p.add_argument("--fps", type=positive_number, default=30.0, help="frames per second of the animation (default 30)")
    p.add_argument("--frame", type=_time, metavar="SECONDS", help="with a .png: the run time of the frame")
    p.add_argument("--force", action="store_true",
                   help="replace a file that is not an animation or picture dmdl wrote (never a symlink)")
    p.set_defaults(handler=run)
    return p


def run(args: argparse.Namespace) -> int:
    from dmdl.automaton.animate import animate, animation_path
    from dmdl.automaton.plot import trace_of_log
    from dmdl.cli.plot import load_log
    from dmdl.errors import DmdlError

    if args.frame is not None and args.output.suffix.lower() != ".png":
        print("dmdl animate: error: --frame picks the one frame of a .png output", file=sys.stderr)
        return EXIT_USAGE
    start = time.perf_counter()
    try:
        out = animation_path(args.output, force=args.force)  # before reading: ffmpeg, the place
        log, ctx = load_log(args.log, args.script, "dmdl animate")
        if log.n < 1:
            print(f"dmdl animate: error: {args.log} has no samples: nothing to animate", file=sys.stderr)
            return EXIT_USAGE
        info = animate(trace_of_log(log, ctx), out, fps=args.fps, speed=args.speed, force=args.force,
                       frame_at=args.frame)
    except DmdlError as exc:
        print(f"dmdl animate: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    took = time.perf_counter() - start
    if info.frames == 1:
        print(f"frame: {info.path} ({info.width}x{info.height}, {info.bytes:,} bytes)")
    else:
        print(f"animation: {info.path} ({info.frames} frames, {info.width}x{info.height}, {info.play_time:.1f} s "
              f"for {info.run_time:.2f} s of the run, {info.bytes:,} bytes; drawn in {took:.1f} s)")
    return EXIT_OK
