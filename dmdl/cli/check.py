"""``dmdl check SCRIPT``: is this choreography valid for its plant?"""

from __future__ import annotations

__all__ = ["add_parser", "run"]

import argparse
import json
import sys
from pathlib import Path

from dmdl.cli import EXIT_INVALID, EXIT_OK, EXIT_USAGE

HELP = """\
Check a choreography script before anything moves: its syntax; its names (with did-you-mean),
units and dimensions; the stationary-point rule of DMDL (each atom must begin at the
stationary point where the previous one ended; angles compare modulo 2 pi, turns add to the
winding number); and its physics on the plant model (points really stationary under the input
bound, holds stabilisable, regions of attraction non-empty).  Every error is reported, each
with file:line:column, the source line with a caret, and a hint.

examples:
  dmdl check scripts/swingup.chor
  dmdl check scripts/swingup.chor --json          machine-readable result
  dmdl check scripts/swingup.chor --automaton     the hybrid automaton's mode graph
  dmdl check scripts/swingup.chor --dot modes.dot Graphviz (dot -Tpng modes.dot -o modes.png)

exit codes: 0 valid, 1 invalid, 2 usage error or unreadable file.
"""


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("check", help="check a choreography script", description=HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("script", type=Path, help="the .chor script")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    p.add_argument("--automaton", action="store_true", help="print the mode graph of a valid script")
    p.add_argument("--dot", type=Path, metavar="PATH", help="write the mode graph as Graphviz to PATH")
    p.set_defaults(handler=run)
    return p


def run(args: argparse.Namespace) -> int:
    from dmdl.checker import ScriptFileError, check_file

    try:
        result = check_file(args.script)
    except ScriptFileError as exc:
        if args.json:
            print(json.dumps({"ok": False, "errors": [{"file": str(args.script), "line": 0, "column": 0,
                                                         "end_line": 0, "end_column": 0, "code": "unreadable-file",
                                                         "message": str(exc), "hint": None}], "atoms": []}))
        else:
            print(f"dmdl check: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    graph = None
    if result.ok and result.plan is not None and (args.automaton or args.dot):
        from dmdl.automaton.graph import build_graph

        graph = build_graph(result.plan)
        if args.dot:
            try:
                args.dot.write_text(graph.to_dot(args.script.stem), encoding="utf-8")
            except OSError as exc:
                print(f"dmdl check: error: cannot write {args.dot}: {exc.strerror}", file=sys.stderr)
                return EXIT_USAGE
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
                print(f"ok: {args.script}: {plant}, {n} atom uses ({string}){where}")
            if graph is not None and args.automaton:
                print(graph.to_text())
            if args.dot:
                print(f"wrote {args.dot}")
        else:
            n_err = sum(d.severity == "error" for d in result.diagnostics)
            print(f"{args.script}: {n_err} error{'s' if n_err != 1 else ''}", file=sys.stderr)
    return EXIT_OK if result.ok else EXIT_INVALID
