"""The ``dmdl`` command line: ``dmdl plants``, ``dmdl check``, ``dmdl run``, ``dmdl repl``, ...

Each subcommand lives in its own module of this package, with ``add_parser(subparsers)``
registering its arguments and ``run(args) -> int`` doing the work and returning the exit code.
Modules are imported only when their command runs, so ``dmdl --help`` stays fast.
"""

from __future__ import annotations

__all__ = ["main", "positive_number", "EXIT_OK", "EXIT_INVALID", "EXIT_USAGE", "EXIT_FAULT", "EXIT_CUT", "EXIT_INTERRUPTED"]

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Sequence
from types import ModuleType

from dmdl import __version__
from dmdl.errors import DmdlError

EXIT_OK = 0
EXIT_INVALID = 1  # a script rejected by the checker
EXIT_USAGE = 2  # bad arguments, unreadable file
EXIT_FAULT = 3  # a run that faulted and was stopped safely
EXIT_CUT = 4  # a run stopped by a limit (--until, the run's `for`) before its string finished
EXIT_INTERRUPTED = 130  # Ctrl-C

# command -> module of dmdl.cli; a module missing here is a command not yet built
COMMANDS: dict[str, str] = {
    "plants": "dmdl.cli.plants",
    "controllers": "dmdl.cli.controllers",
    "check": "dmdl.cli.check",
    "run": "dmdl.cli.run",
    "repl": "dmdl.cli.repl",
    "rig-emulator": "dmdl.cli.rig_emulator",
    "verify": "dmdl.cli.verify",
    "sweep": "dmdl.cli.sweep",
    "identify": "dmdl.cli.identify",
    "plot": "dmdl.cli.plot",
    "animate": "dmdl.cli.animate",
    "roa": "dmdl.cli.roa",
}

# The one-line help of each command, as its module's add_parser gives it: `dmdl --help` lists
# the commands without importing their modules (some import numpy and rich at their top).
# tests/test_cli_details.py checks these against the modules.
SUMMARIES: dict[str, str] = {
    "plants": "list the plant models, or show one in detail",
    "controllers": "the controllers a script can name, and what each serves",
    "check": "check a choreography script",
    "run": "run a choreography on the simulated plant or a rig",
    "repl": "type choreography fragments while the plant keeps running",
    "rig-emulator": "pretend to be a pendulum rig on a pseudo-terminal or TCP port (for dmdl run --device)",
    "verify": "run a choreography from many perturbed starts at once: a statistical verdict",
    "sweep": "the verdict of dmdl verify for every cell of a grid of parameters",
    "identify": "fit a link's natural frequency and damping from a logged free swing",
    "plot": "draw the figure of dmdl run --plot from a saved log",
    "animate": "draw a saved log as an animation (GIF or MP4)",
    "roa": "draw a hold's certified region and its linear L on a 2-D slice",
}

EPILOG = """\
examples:
  dmdl plants                       the plant catalogue
  dmdl plants rotary_pendulum       one plant: parameters, equilibria, linearisations
  dmdl controllers                  the controllers: atom kinds, plants and moves each serves
  dmdl check scripts/swingup.chor   is this choreography valid for its plant?
  dmdl run scripts/swingup.chor     run it on the simulated plant

exit codes: 0 ok, 1 script rejected, 2 usage error, 3 run faulted (stopped safely),
4 run cut short by --until or the run's `for`, 130 interrupted.
"""


def positive_number(text: str) -> float:
    """An argparse type: a finite number > 0 (the commands' sizes, lengths and speeds)."""
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return v


def _load(name: str) -> ModuleType | None:
    """The module of command ``name``, or None when it is not built."""
    path = COMMANDS[name]
    try:
        return importlib.import_module(path)
    except ModuleNotFoundError as exc:
        if exc.name != path:  # a real import error inside the module: do not hide it
            raise
        return None


def _available() -> dict[str, ModuleType]:
    mods = {name: _load(name) for name in COMMANDS}
    return {name: mod for name, mod in mods.items() if mod is not None}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``dmdl`` parser with every command's arguments; with ``only``, that command's alone,
    the others registered by their one-line help (their modules are not imported)."""
    parser = argparse.ArgumentParser(
        prog="dmdl",
        description="Choreograph dynamical systems: check and run DMDL scripts on simulated or real pendulums.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"dmdl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        if only is None or name == only:
            mod = _load(name)
            if mod is not None:
                mod.add_parser(sub)
        elif importlib.util.find_spec(COMMANDS[name]) is not None:
            # a stand-in: listed in `dmdl --help`; should it be parsed, main() parses again with
            # the real one
            stand_in = sub.add_parser(name, help=SUMMARIES.get(name), add_help=False)
            stand_in.add_argument("rest", nargs=argparse.REMAINDER)
            stand_in.set_defaults(_stand_in=name)
    return parser


def _command(argv: Sequence[str]) -> str | None:
    """The command ``argv`` names: its first word not an option (``dmdl`` has no option that
    takes a value), if a known command."""
    for word in argv:
        if word == "--":
            return None
        if not word.startswith("-"):
            return word if word in COMMANDS else None
    return None


def _one_blas_thread() -> None:
    """Unless the user chose otherwise, numpy's and scipy's OpenBLAS start one thread, not one
    per core: dmdl's matrices are at most 6x6, where a thread pool only costs its start-up (and
    the first call's wake-up). Only before numpy is imported: later it would change nothing."""
    import os

    if "numpy" in sys.modules:
        return
    if not any(os.environ.get(v) for v in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")):
        os.environ["OPENBLAS_NUM_THREADS"] = "1"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``dmdl`` console script; returns the exit code."""
    _one_blas_thread()
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(only=_command(argv) or "")
    args = parser.parse_args(argv)
    if getattr(args, "_stand_in", None):  # a command _command() did not see: parse with all of them
        parser = build_parser()
        args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return EXIT_USAGE
    try:
        return int(args.handler(args))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except DmdlError as exc:
        print(f"dmdl {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:  # `dmdl ... | head`: the reader left; nothing more to say
        return EXIT_OK
    except Exception as exc:  # a bug in dmdl: say so plainly; DMDL_DEBUG=1 shows the traceback
        import os
        import traceback

        print(f"dmdl {args.command}: internal error: {type(exc).__name__}: {exc}\n"
              "this is a bug in dmdl; please report it with the command and the script "
              "(run again with DMDL_DEBUG=1 for the traceback)", file=sys.stderr)
        if os.environ.get("DMDL_DEBUG"):
            traceback.print_exc()
        return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
