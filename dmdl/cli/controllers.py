"""``dmdl controllers [NAME] [--json]``: the controllers a script can name, and what each serves.

Without NAME: one row per controller (the atom kinds it serves, the plants, the moves).  With
NAME: its parameters with their kind, default and meaning.  The checker refuses a controller
for a plant or a move it does not serve, with the same words; its hints name only controllers
that would accept the atom.
"""

from __future__ import annotations

__all__ = ["add_parser", "run", "controller_record", "markdown_table"]

import argparse
import json
import sys
from typing import Any

from rich import box
from rich.console import Console
from rich.table import Table

EXIT_OK = 0
EXIT_USAGE = 2  # as dmdl.cli.EXIT_USAGE

DESCRIPTION = """\
List the controllers a choreography script can name after `with`, or show one in detail.

Each serves some atom kinds (hold, move, turn, circle, affine), on some plants, and some
moves: the swing-up laws pump a link from below up to the upright, so `move down -> up with
swingup()` is theirs and `move up -> down` is not; the circling law's transition starts from
up_down.  `dmdl check` refuses a controller outside what it serves, before designing it.
"""

EPILOG = """\
examples:
  dmdl controllers                  every controller: kinds, plants, moves
  dmdl controllers swingup          one controller: its parameters, defaults and meaning
  dmdl controllers --json           machine-readable

exit codes: 0 ok, 2 unknown controller name (with a did-you-mean hint).
"""


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``controllers`` on the ``dmdl`` subparsers."""
    parser = sub.add_parser("controllers", help="the controllers a script can name, and what each serves",
                            description=DESCRIPTION, epilog=EPILOG,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("name", nargs="?", help="one controller to show in detail")
    parser.add_argument("--json", action="store_true", help="print JSON on stdout")
    parser.set_defaults(handler=run)
    return parser


def controller_record(name: str) -> dict[str, Any]:
    """A controller as plain data: kinds, plants (None: every plant), moves, parameters."""
    from dmdl.control import library

    c = library.spec(name)
    return {
        "name": c.name,
        "kinds": sorted(c.kinds),
        "plants": None if c.plants is None else sorted(c.plants),
        "moves": c.moves,
        "doc": c.doc,
        "params": {k: {"kind": p.kind, "default": _plain(p.default), "required": p.required, "doc": p.doc}
                   for k, p in c.params.items()},
    }


def markdown_table() -> str:
    """The controllers as the Markdown table of docs/language.md, "Controllers" (a test keeps
    the two equal, so the doc cannot drift from the registry)."""
    from dmdl.control import library

    def params(c: library.ControllerSpec) -> str:
        parts = []
        for k, p in c.params.items():
            extra = ("" if p.default is None else f", default {p.default}") + (", required" if p.required else "")
            parts.append(f"`{k}` ({p.kind}{extra}): {p.doc}")
        return "; ".join(parts) or "none"

    rows = ["| controller | atoms | plants | moves | parameters | what it is |", "|---|---|---|---|---|---|"]
    for c in library.CONTROLLERS.values():
        plants = "every plant" if c.plants is None else ", ".join(f"`{p}`" for p in sorted(c.plants))
        rows.append(f"| `{c.name}` | {', '.join(sorted(c.kinds))} | {plants} | {c.moves} | {params(c)} | {c.doc} |")
    return "\n".join(rows)


def _plain(v: Any) -> Any:
    return v if isinstance(v, (int, float, str, bool)) or v is None else repr(v)


def run(args: argparse.Namespace) -> int:
    from dmdl.control import library
    from dmdl.errors import UnknownNameError

    if args.name is not None:
        try:
            rec = controller_record(args.name)
        except UnknownNameError as exc:
            print(f"dmdl controllers: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
        if args.json:
            print(json.dumps(rec, indent=2))
            return EXIT_OK
        console = Console(highlight=False)
        console.print(f"[bold]{rec['name']}[/bold]: {rec['doc']}")
        console.print(f"serves: {', '.join(rec['kinds'])} atoms, on "
                      f"{'every plant' if rec['plants'] is None else ', '.join(rec['plants'])}")
        if rec["moves"]:
            console.print(f"moves: {rec['moves']}")
        if rec["params"]:
            t = Table(box=box.SIMPLE, show_edge=False)
            for col in ("parameter", "kind", "default", "meaning"):
                t.add_column(col)
            for k, p in rec["params"].items():
                default = "required" if p["required"] else ("-" if p["default"] is None else str(p["default"]))
                t.add_row(k, p["kind"], default, p["doc"])
            console.print(t)
        else:
            console.print("parameters: none")
        return EXIT_OK
    recs = [controller_record(n) for n in library.CONTROLLERS]
    if args.json:
        print(json.dumps(recs, indent=2))
        return EXIT_OK
    t = Table(box=box.SIMPLE, show_edge=False)
    for col in ("controller", "atoms", "plants", "moves"):
        t.add_column(col, overflow="fold")
    for r in recs:
        t.add_row(r["name"], ", ".join(r["kinds"]), "every plant" if r["plants"] is None else ", ".join(r["plants"]),
                  r["moves"])
    Console(highlight=False).print(t)
    return EXIT_OK
