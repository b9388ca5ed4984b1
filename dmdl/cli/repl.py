"""``dmdl repl [SCRIPT]``: type choreography fragments while the plant keeps running."""

from __future__ import annotations

__all__ = ["add_parser", "run"]

import argparse
import signal
import sys
from pathlib import Path
from typing import Any

from dmdl.cli import EXIT_FAULT, EXIT_INTERRUPTED, EXIT_INVALID, EXIT_OK, EXIT_USAGE
from dmdl.errors import plural

HELP = """\
A live session with a plant: the script's declarations (plant, points, atoms) are loaded, its
`run` line is not executed; the plant starts (the simulation paced in real time at the script's
rate, or the rig with --device) and each line you type is either a choreography fragment,
checked against where the plant is now, or a :command.

  pump, balance            run atoms; rejected with the checker's message unless the first one
                           starts where the plant is (or where the queued atoms will end)
  atom wait = hold up with lqr() for 1 s      define an atom for later lines
  :where :state :atoms :stop :log PATH :plot PATH :help :quit

At the start the plant is at the script's start point, held by the run line's first atom if it
is a hold there (else the first hold declared at that point), else in its safe behaviour.
Between fragments the last hold keeps running; a fragment that ends without a hold leaves the
plant in its safe behaviour (u = 0 in simulation, DISARM on a rig).  Ctrl-C stops a running
fragment safely, Ctrl-D (or :quit) quits with a safe stop.

Without a terminal (input from a file or a pipe) lines are read one at a time and each fragment
runs to its end before the next line; the end of the input quits.  With --json exactly one JSON
object {"input", "ok", "where", "message"} is printed per input line (blank and comment lines
included: ok true, message "").

examples:
  dmdl repl scripts/swingup.chor
  printf 'pump, balance\\n:where\\n' | dmdl repl scripts/swingup.chor --json
  dmdl repl scripts/rig_swingup.chor --device /dev/ttyUSB0

history: $XDG_DATA_HOME/dmdl/repl_history (default ~/.local/share/dmdl/repl_history).
exit codes: 0 after :quit or the end of the input, 1 script rejected by the checker, 2 usage
error (no script, unreadable file, rig not reachable), 3 a fault happened during the session
(the plant was made safe each time and the session went on), 130 interrupted by SIGTERM.
"""

NO_SCRIPT = """\
dmdl repl: give the script whose plant and atoms to load, e.g.
  dmdl repl scripts/swingup.chor
The script's declarations (plant, points, atoms) are loaded and its run line is not executed;
then type fragments such as `pump, balance` (see dmdl repl --help)."""


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("repl", help="type choreography fragments while the plant keeps running", description=HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("script", type=Path, nargs="?", help="the .chor script whose declarations to load")
    p.add_argument("--device", metavar="URL",
                   help="drive a rig: a serial device, socket://host:port, rfc2217://..., or the emulator in "
                        "process, emu://PLANT?option=value&... (docs/rig.md)")
    p.add_argument("--baud", type=int, default=115200, help="serial speed for --device (default 115200)")
    p.add_argument("--offset", action="append", default=[], metavar="LINK=ANGLE",
                   help="calibration offset of a link encoder for --device: theta2=0.013 (rad) or "
                        "theta2=0.7deg; repeat for theta3 (default 0: zero is upright)")
    p.add_argument("--json", action="store_true", help="print one JSON object per input line")
    from dmdl.view.live import add_view_arguments

    add_view_arguments(p, wait=False)  # --view, --view-port, --view-linger (docs/view.md)
    p.set_defaults(handler=run)
    return p


class _Terminate(BaseException):
    """SIGTERM: quit with a safe stop."""


def run(args: argparse.Namespace) -> int:
    from dmdl.checker import ScriptFileError
    from dmdl.errors import DmdlError
    from dmdl.repl.app import freeze_heap, run_script, run_terminal
    from dmdl.repl.session import SessionError, open_session
    from dmdl.repl.shell import Shell

    if args.script is None:
        print(NO_SCRIPT, file=sys.stderr)
        return EXIT_USAGE
    interactive = sys.stdin.isatty() and sys.stdout.isatty()
    info = sys.stderr if (args.json or not interactive) else sys.stdout
    # the control thread samples at up to a few hundred Hz: a short GIL switch interval keeps
    # it on time while the prompt thread checks a fragment (CPython's default is 5 ms)
    sys.setswitchinterval(0.0005)
    if args.offset and args.device is None:
        print("dmdl repl: error: --offset calibrates a rig's encoders: it needs --device", file=sys.stderr)
        return EXIT_USAGE
    try:
        session = open_session(args.script, device=args.device, baud=args.baud, offsets=args.offset)
    except ScriptFileError as exc:
        print(f"dmdl repl: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except SessionError as exc:
        print(str(exc), file=sys.stderr)
        print(f"{args.script}: rejected by the checker; nothing was started", file=sys.stderr)
        return EXIT_INVALID
    except DmdlError as exc:
        print(f"dmdl repl: error: {exc}", file=sys.stderr)
        return EXIT_USAGE

    view = None
    if args.view:  # the live view: the session's executor also publishes to the page
        from dmdl.automaton.history import Tee
        from dmdl.view.live import LiveView

        view = LiveView.open(session.plan, script=str(args.script), port=args.view_port, kind="repl",
                             prog="dmdl repl")
        if view is not None:
            session.ex.observer = Tee(session.ex.observer, view.publisher)

    def on_term(*_: Any) -> None:
        raise _Terminate()

    old = signal.signal(signal.SIGTERM, on_term)
    status = EXIT_OK
    freeze_heap(interactive)
    try:
        try:
            w = session.start()
        except DmdlError as exc:
            session.close()
            print(f"dmdl repl: error: cannot start the plant: {exc}", file=sys.stderr)
            return EXIT_USAGE
        where = "rig " + args.device if args.device is not None else f"simulated, {session.plan.rate_hz:g} Hz in real time"
        print(f"dmdl repl: {args.script} on {session.plant.name} ({where}); {session.initial_note}.", file=info)
        print(f"  {w.describe()}.  :help for commands, Ctrl-D to quit.", file=info, flush=True)
        shell = Shell(session)
        try:
            if interactive:
                run_terminal(shell, json_mode=args.json)
            else:
                run_script(shell, sys.stdin, sys.stdout, json_mode=args.json)
        except _Terminate:
            status = EXIT_INTERRUPTED
    finally:
        signal.signal(signal.SIGTERM, old)
        msg = session.close()
        faults = len(session.faults)
        if faults:
            msg += f"; {plural(faults, 'fault')} during the session (the plant was made safe each time)"
        print(msg, file=info, flush=True)
        if view is not None:
            view.finish(summary={"status": "closed", "duration_s": session.ex.t, "message": msg})
            view.close(args.view_linger)
    if status == EXIT_OK and session.faults:
        status = EXIT_FAULT
    return status
