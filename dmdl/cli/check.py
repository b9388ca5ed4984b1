"""``dmdl check SCRIPT``: is this choreography valid for its plant?"""

from __future__ import annotations

__all__ = ["add_parser", "run"]

import argparse
import contextlib
import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path

from dmdl.cli import EXIT_INVALID, EXIT_OK, EXIT_USAGE
from dmdl.errors import plural

HELP = """\
Check a choreography script before anything moves: its syntax; its names (with did-you-mean),
units and dimensions; the stationary-point rule of DMDL (each atom must begin at the
stationary point where the previous one ended; angles compare modulo 2 pi, turns add to the
winding number); and its physics on the plant model: points really stationary under the input
bound; every hold stable on its linearisation and on the sampled loop at the script's rate;
each hold's region of attraction certified on the nonlinear, saturated, sampled loop; each
controller serving the move it is asked to make; every atom able to end.  Every error is
reported, each with file:line:column, the source line with a caret, and a hint.  What is
proven and what is not: docs/language.md, "What `dmdl check` guarantees".

examples:
  dmdl check scripts/swingup.chor
  dmdl check scripts/swingup.chor --json            machine-readable result
  dmdl check scripts/swingup.chor --automaton       the hybrid automaton's mode graph
  dmdl check scripts/swingup.chor --dot modes.dot   Graphviz (dot -Tpng modes.dot -o modes.png)
  dmdl check scripts/rig_swingup.chor --delay 1     as the rig runs it: each command one sample late

exit codes: 0 valid, 1 invalid (also a file that is not text, or larger than 1 MiB), 2 usage
error or unreadable file.  At most 50 diagnostics are shown, then a count of the rest.
"""


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("check", help="check a choreography script", description=HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("script", type=Path, help="the .chor script")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    p.add_argument("--automaton", action="store_true", help="print the mode graph of a valid script")
    p.add_argument("--dot", type=Path, metavar="PATH", help="write the mode graph as Graphviz to PATH")
    p.add_argument("--delay", type=_delay, default=0, metavar="N",
                   help="verify the holds for a backend that applies each command N samples late "
                        "(the rig: 1; `dmdl run --device` checks with 1); default 0, the simulation")
    p.add_argument("--force", action="store_true",
                   help="let --dot replace a file that is not a DOT file dmdl wrote (never a symlink)")
    p.set_defaults(handler=run)
    return p


def _delay(text: str) -> int:
    """``--delay N``: a whole number of samples, 0 to 10."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of samples, got {text!r}") from None
    if not 0 <= n <= 10:
        raise argparse.ArgumentTypeError(f"expected 0 to 10 samples (the rig: 1), got {n}")
    return n


@contextlib.contextmanager
def stdout_to_stderr(active: bool) -> Iterator[None]:
    """With ``active``, file descriptor 1 goes to fd 2 while the body runs: whatever a native
    library prints (LAPACK's ``** On entry to DLASCL``) cannot break the one JSON document
    ``--json`` prints on stdout afterwards."""
    if not active:
        yield
        return
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):  # no fd 1 to protect
        yield
        return
    try:
        os.dup2(2, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


class _Tee:
    """A text stream that writes through to ``stream`` and keeps a copy (for the kept verdict)."""

    def __init__(self, stream: object) -> None:
        self.stream = stream
        self.parts: list[str] = []

    def write(self, text: str) -> int:
        self.parts.append(text)
        return self.stream.write(text)  # type: ignore[attr-defined, no-any-return]

    def __getattr__(self, name: str) -> object:
        return getattr(self.stream, name)


def run(args: argparse.Namespace) -> int:
    """Check the script; an unchanged script checked before is answered from its kept verdict
    (:mod:`dmdl.checker.verdicts`) without importing the checker."""
    from dmdl.checker import verdicts

    keep = not (args.dot or args.automaton)  # those need the plan's graph: always checked afresh
    data = verdicts.read_script(args.script) if keep else None
    options: dict[str, object] = {"command": "check", "json": bool(args.json), "delay": args.delay}
    if data is not None:
        kept = verdicts.lookup(data, str(args.script), options)
        if kept is not None:
            sys.stdout.write(kept.stdout)
            sys.stderr.write(kept.stderr)
            return kept.code
    out, err = _Tee(sys.stdout), _Tee(sys.stderr)
    saved = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = out, err  # type: ignore[assignment]
    try:
        code, ok = _check(args)
    finally:
        sys.stdout, sys.stderr = saved
    if data is not None and ok is not None:
        verdicts.store(data, str(args.script), options, verdicts.Verdict(ok, "".join(out.parts), "".join(err.parts), code))
    return code


def _check(args: argparse.Namespace) -> tuple[int, bool | None]:
    """The check itself: its exit code, and whether the script was accepted (None: no verdict,
    a usage error)."""
    from dmdl.checker import ScriptFileError, check_file
    from dmdl.errors import DmdlError

    if args.dot:
        # only for --dot: dmdl.io is the rig's serial stack too, which a check does without
        from dmdl.io.outputs import DOT_HEADER, check_output, open_output

        try:
            check_output(args.dot, "dot", force=args.force)  # before the work, not after
        except DmdlError as exc:
            print(f"dmdl check: error: --dot: {exc}", file=sys.stderr)
            return EXIT_USAGE, None
    try:
        with stdout_to_stderr(args.json):
            result = check_file(args.script, delay_samples=args.delay)
    except ScriptFileError as exc:
        if args.json:
            print(json.dumps({"ok": False, "errors": [{"file": str(args.script), "line": 0, "column": 0,
                                                         "end_line": 0, "end_column": 0, "code": "unreadable-file",
                                                         "message": str(exc), "hint": None, "severity": "error",
                                                         "related": []}], "warnings": [], "atoms": []}))
        else:
            print(f"dmdl check: error: {exc}", file=sys.stderr)
        return EXIT_USAGE, None
    graph = None
    if result.ok and result.plan is not None and (args.automaton or args.dot):
        from dmdl.automaton.graph import build_graph

        graph = build_graph(result.plan)
        if args.dot:
            try:
                with open_output(args.dot, "dot", force=args.force) as fh:
                    fh.write(DOT_HEADER + graph.to_dot(args.script.stem))
            except (DmdlError, OSError) as exc:
                print(f"dmdl check: error: cannot write {args.dot}: {getattr(exc, 'strerror', None) or exc}",
                      file=sys.stderr)
                return EXIT_USAGE, None
    if args.json:
        out = result.to_json()
        if graph is not None and args.automaton:
            out["automaton"] = {"modes": [m.__dict__ for m in graph.modes], "transitions": [e.__dict__ for e in graph.edges]}
        print(json.dumps(out, indent=2))
    else:
        if result.diagnostics:
            print(result.render(), file=sys.stderr)
        if result.ok:
            n = len(result.plan.atoms) if result.plan else 0
            plant = result.plant.name if result.plant else "?"
            string = ", ".join(a["name"] for a in result.atoms[:12]) + (" ..." if len(result.atoms) > 12 else "")
            where = f"; starts at {result.info.get('start')}" if result.info.get("start") else ""
            if result.plan is None:
                # declarations only: valid, and what `dmdl repl` loads, but nothing to run
                print(f"ok: {args.script}: {plant}, no run line (declarations only; "
                      f"`dmdl repl {args.script}` runs fragments of them){where}")
            else:
                print(f"ok: {args.script}: {plant}, {plural(n, 'atom use')} ({string}){where}")
            if graph is not None and args.automaton:
                print(graph.to_text())
            if args.dot:
                print(f"wrote {args.dot}")
        else:
            print(f"{args.script}: {plural(result.n_errors, 'error')}", file=sys.stderr)
    internal = any(d.code == "internal-error" for d in result.diagnostics)  # a bug: never kept
    return (EXIT_OK if result.ok else EXIT_INVALID), (None if internal else bool(result.ok))
