"""``dmdl plot LOG -o PNG``: the figure of ``dmdl run --plot``, drawn from a saved log."""

from __future__ import annotations

__all__ = ["add_parser", "run", "load_log"]

import argparse
import sys
from pathlib import Path
from typing import Any

from dmdl.cli import EXIT_OK, EXIT_USAGE

HELP = """\
Draw the figure of `dmdl run --plot` from a log that `dmdl run --log` saved (.csv or .jsonl):
states and input against time with the modes as bands, and the link's phase portrait with each
hold's region of attraction.  A JSON-lines log records its run (plant, bound, script), and the
regions are drawn from that script; a CSV log records none: its plant is found from its
columns and dynamics, and --script SCRIPT gives the bound and the regions.

examples:
  dmdl run scripts/swingup.chor --log run.jsonl | tail -1 && dmdl plot run.jsonl -o run.png
  dmdl run scripts/turns.chor --log turns.csv | tail -1 && dmdl plot turns.csv --script scripts/turns.chor -o turns.png

exit codes: 0 drawn, 2 usage error: a file that is not a dmdl log, a log from another plant
than the script's, an output that cannot be written, no matplotlib.
"""


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("plot", help="draw the figure of dmdl run --plot from a saved log", description=HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", type=Path, help="a log of dmdl run --log (.csv or .jsonl)")
    p.add_argument("-o", "--output", type=Path, metavar="PATH",
                   help="the picture (.png, .svg, .pdf...; default: the log's name with .png)")
    p.add_argument("--script", type=Path, metavar="SCRIPT",
                   help="the script that made the log (default: the one its run record names)")
    p.add_argument("--force", action="store_true",
                   help="replace a file that is not a picture dmdl drew (never a symlink)")
    p.set_defaults(handler=run)
    return p


def load_log(path: Path, script: Path | None, prog: str) -> tuple[Any, Any]:
    """Read a log and find what to draw it with; warnings go to stderr.  Raises DmdlError."""
    from dmdl.automaton.plot import log_context
    from dmdl.io.logread import read_log

    log = read_log(path)
    ctx = log_context(log, script)
    for w in ctx.warnings:
        print(f"{prog}: warning: {w}", file=sys.stderr)
    if log.truncated:
        print(f"{prog}: warning: {path} is cut short (its run was killed, or it reached its size limit): "
              f"drawing its {log.n} samples", file=sys.stderr)
    return log, ctx


def run(args: argparse.Namespace) -> int:
    from dmdl.automaton.plot import plot_log, plot_path
    from dmdl.errors import DmdlError

    out = args.output if args.output is not None else args.log.with_suffix(".png")
    try:
        out = plot_path(out, force=args.force)  # before the work: no figure drawn to be thrown away
        log, ctx = load_log(args.log, args.script, "dmdl plot")
        written = plot_log(log, out, ctx, force=args.force)
    except DmdlError as exc:
        print(f"dmdl plot: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"plot: {written}")
    return EXIT_OK
