"""``dmdl roa SCRIPT ATOM [--slice A,B] -o PNG``: a hold's certified region and its linear L."""

from __future__ import annotations

__all__ = ["add_parser", "run"]

import argparse
import sys
from pathlib import Path

from dmdl.cli import EXIT_INVALID, EXIT_OK, EXIT_USAGE

HELP = """\
Draw a hold's region of attraction on a 2-D slice through its point: the certified set
x'Px <= c on which the sampled, saturated, nonlinear loop is proven to converge (an ellipse on
any slice through the point), the region L of the linearisation (Thm 4.1.2) it lies in, and
the lines where the hold's linear law reaches the input bound.  The slice is the pendulum
link's angle and rate unless --slice names two states; the other states are at the point.

examples:
  dmdl roa scripts/swingup.chor balance -o balance.png
  dmdl roa scripts/swingup.chor balance --slice theta1,theta2 -o balance-arm.png
  dmdl roa scripts/double_ud.chor hold_ud --slice theta3,theta3_dot -o hold_ud.png
  dmdl roa scripts/swingup.chor balance --samples 400 -o balance-basin.png   with the empirical basin

exit codes: 0 drawn, 1 the script is rejected by the checker, 2 usage error (an unknown atom or
state, an atom that is not a hold, an output that cannot be written, no matplotlib).
"""


def _pair(text: str) -> tuple[str, str]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2 or not all(parts):
        raise argparse.ArgumentTypeError(f"expected two state names A,B (e.g. theta2,theta2_dot), got {text!r}")
    return parts[0], parts[1]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("roa", help="draw a hold's certified region and its linear L on a 2-D slice",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("script", type=Path, help="the .chor script")
    p.add_argument("atom", help="the hold whose region to draw")
    p.add_argument("--slice", type=_pair, metavar="A,B", dest="slice_",
                   help="the two states of the slice (default: the link's angle and rate)")
    p.add_argument("-o", "--output", type=Path, metavar="PATH",
                   help="the picture (.png, .svg, .pdf...; default ATOM-roa.png)")
    p.add_argument("--force", action="store_true",
                   help="replace a file that is not a picture dmdl drew (never a symlink)")
    p.add_argument("--samples", type=int, default=0, metavar="N",
                   help="also draw the empirical basin: N starts on the slice, each running the hold alone "
                        "(the batch engine of dmdl verify)")
    p.add_argument("--seed", type=int, default=0, help="seed of the --samples starts (default 0)")
    p.set_defaults(handler=run)
    return p


def run(args: argparse.Namespace) -> int:
    from dmdl.automaton.plot import plot_path, plot_roa
    from dmdl.checker import check_file
    from dmdl.errors import DmdlError

    if args.samples < 0:  # before the checker's work
        print(f"dmdl roa: error: --samples must be >= 0, got {args.samples}", file=sys.stderr)
        return EXIT_USAGE
    out = args.output if args.output is not None else Path(f"{args.atom}-roa.png")
    try:
        out = plot_path(out, force=args.force)  # before the checker's work
        result = check_file(args.script, simulate=False)
    except DmdlError as exc:  # an unreadable script (ScriptFileError) among them
        print(f"dmdl roa: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if not result.ok or result.plan is None:
        if not result.ok:
            print(result.render(), file=sys.stderr)
            print(f"{args.script}: rejected by the checker; no region to draw", file=sys.stderr)
            return EXIT_INVALID
        print(f"dmdl roa: error: {args.script} has no `run` line: its holds are not designed", file=sys.stderr)
        return EXIT_USAGE
    try:
        written = plot_roa(result.plan, args.atom, out, slice_=args.slice_, force=args.force,
                           samples=args.samples, seed=args.seed)
    except DmdlError as exc:
        print(f"dmdl roa: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"roa: {written}")
    return EXIT_OK
