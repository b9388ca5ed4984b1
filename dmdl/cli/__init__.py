"""The ``dmdl`` command line: ``dmdl plants``, ``dmdl check``, ``dmdl run``, ``dmdl repl``, ...

Each subcommand lives in its own module of this package, with ``add_parser(subparsers)``
registering its arguments and ``run(args) -> int`` doing the work and returning the exit code.
Modules are imported only when their command runs, so ``dmdl --help`` stays fast.
"""

from __future__ import annotations

__all__ = ["main", "EXIT_OK", "EXIT_INVALID", "EXIT_USAGE", "EXIT_FAULT", "EXIT_CUT", "EXIT_INTERRUPTED"]

import argparse
import importlib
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


def _available() -> dict[str, ModuleType]:
    mods: dict[str, ModuleType] = {}
    for name, path in COMMANDS.items():
        try:
            mods[name] = importlib.import_module(path)
        except ModuleNotFoundError as exc:
            if exc.name != path:  # a real import error inside the module: do not hide it
                raise
    return mods


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dmdl",
        description="Choreograph dynamical systems: check and run DMDL scripts on simulated or real pendulums.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"dmdl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _available().values():
        mod.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``dmdl`` console script; returns the exit code."""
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
