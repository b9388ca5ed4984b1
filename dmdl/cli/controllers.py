"""``dmdl controllers [NAME] [--json]``: the controllers a script can name, and what each serves.

Without NAME: one row per controller (the atom kinds it serves, the plants, the moves, where it
comes from: built in, or the distribution that adds it through the entry-point group
``dmdl.controllers``).  With NAME: its parameters with their kind, unit, default and meaning.
The checker refuses a controller for a plant or a move it does not serve, with the same words;
its hints name only controllers that would accept the atom.
"""

from __future__ import annotations

__all__ = ["add_parser", "run", "controller_record", "markdown_table", "served_plants"]

import argparse
import functools
import json
import sys
from typing import TYPE_CHECKING, Any

from rich import box
from rich.console import Console
from rich.table import Table

if TYPE_CHECKING:
    from dmdl.control.library import ControllerSpec
    from dmdl.plants.base import Plant

EXIT_OK = 0
EXIT_USAGE = 2  # as dmdl.cli.EXIT_USAGE

DESCRIPTION = """\
List the controllers a choreography script can name after `with`, or show one in detail.

Each serves some atom kinds (hold, move, turn, circle, affine), on some plants, and some
moves: the swing-up laws pump a link from below up to the upright, so `move down -> up with
swingup()` is theirs and `move up -> down` is not; the circling law's transition starts from
up_down.  `dmdl check` refuses a controller outside what it serves, before designing it.

Besides dmdl's own controllers, an installed package can add some through the entry-point group
`dmdl.controllers` (docs/control.md, "Adding a controller"); the origin column names the
distribution each comes from.  An entry point that does not load, or takes a built-in's name,
is reported on stderr.
"""

EPILOG = """\
examples:
  dmdl controllers                  every controller: kinds, plants, moves
  dmdl controllers swingup          one controller: its parameters, defaults and meaning
  dmdl controllers --json           machine-readable

exit codes: 0 ok, 2 unknown controller name (with a did-you-mean hint), or a controller of an
entry point that does not load.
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


@functools.lru_cache(maxsize=1)
def _catalogue(user: bool = True) -> tuple[Plant, ...]:
    """Every plant that loads (the catalogue's, then those of installed packages) with its default
    parameters: what a rule on plants is shown on."""
    from dmdl.plants import PlantEntryPointError, load, names

    out = []
    for name in names(user=user):
        try:
            out.append(load(name))
        except PlantEntryPointError:  # `dmdl plants` reports it; here it just serves nothing
            continue
    return tuple(out)


def served_plants(c: ControllerSpec, *, user: bool = True) -> list[str] | None:
    """The plants (the catalogue's and installed ones, default parameters) that controller ``c``
    serves; None: every plant.  A rule on what the plant provides serves any other plant that provides it too."""
    if c.plants is None:
        return None
    if c.plants.names is not None:
        return sorted(c.plants.names)
    return sorted(p.name for p in _catalogue(user) if c.refuses_plant(p) is None)


def controller_record(name: str) -> dict[str, Any]:
    """A controller as plain data: origin, kinds, plants (the catalogue's it serves, None: every
    plant) and the rule behind them, moves, parameters."""
    from dmdl.control import library

    c = library.spec(name)
    return {
        "name": c.name,
        "origin": library.origin(name),
        "kinds": sorted(c.kinds),
        "plants": served_plants(c),
        "plants_rule": None if c.plants is None else c.plants.text,
        "moves": c.moves,
        "doc": c.doc,
        "params": {k: {"kind": p.kind, "unit": p.unit, "default": _plain(p.default), "required": p.required,
                       "doc": p.doc} for k, p in c.params.items()},
    }


def _plants_cell(c: ControllerSpec, user: bool = True) -> str:
    served = served_plants(c, user=user)
    if served is None:
        return "every plant"
    listed = ", ".join(f"`{p}`" for p in served) or "none of the catalogue"
    assert c.plants is not None
    return listed if c.plants.names is not None else f"{c.plants.text}: {listed}"


def markdown_table() -> str:
    """dmdl's own controllers as the Markdown table of docs/language.md, "Controllers" (a test
    keeps the two equal, so the doc cannot drift from the declarations)."""
    from dmdl.control import library

    def params(c: ControllerSpec) -> str:
        parts = []
        for k, p in c.params.items():
            default = "" if p.default is None else f", default {p.default}" + (f" {p.unit}" if p.unit else "")
            extra = default + (", required" if p.required else "")
            parts.append(f"`{k}` ({p.kind}{extra}): {p.doc}")
        return "; ".join(parts) or "none"

    rows = ["| controller | atoms | plants | moves | parameters | what it is |", "|---|---|---|---|---|---|"]
    for c in library.CONTROLLERS.values():
        if library.origin(c.name) != library.BUILTIN:
            continue
        rows.append(f"| `{c.name}` | {', '.join(sorted(c.kinds))} | {_plants_cell(c, user=False)} | {c.moves} | {params(c)} "
                    f"| {c.doc} |")
    return "\n".join(rows)


def _problems() -> list[str]:
    """Why controllers of the entry points cannot be used: those that do not load, and those not
    taken (a built-in's name, a name taken twice)."""
    from dmdl.control import library

    out = []
    for name in library.names():
        if name not in library.CONTROLLERS:
            try:
                library.spec(name)
            except library.ControllerEntryPointError as exc:
                out.append(str(exc))
    return out + library.ignored()


def _plain(v: Any) -> Any:
    return v if isinstance(v, (int, float, str, bool)) or v is None else repr(v)


def run(args: argparse.Namespace) -> int:
    from dmdl.control import library
    from dmdl.errors import DmdlError

    if args.name is not None:
        try:
            rec = controller_record(args.name)
        except DmdlError as exc:  # unknown (did-you-mean), or an entry point that does not load
            print(f"dmdl controllers: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
        if args.json:
            print(json.dumps(rec, indent=2))
            return EXIT_OK
        console = Console(highlight=False)
        console.print(f"[bold]{rec['name']}[/bold]: {rec['doc']}", markup=True)
        console.print(f"origin: {rec['origin']}", markup=False)
        plants = "every plant" if rec["plants"] is None else ", ".join(rec["plants"]) or "none of the installed plants"
        if rec["plants_rule"] is not None and rec["plants_rule"] != " and ".join(f"plant {p}" for p in rec["plants"]):
            plants = f"{rec['plants_rule']} (of the installed plants: {plants})"
        console.print(f"serves: {', '.join(rec['kinds'])} atoms, on {plants}", markup=False)
        if rec["moves"]:
            console.print(f"moves: {rec['moves']}", markup=False)
        if rec["params"]:
            t = Table(box=box.SIMPLE, show_edge=False)
            for col in ("parameter", "kind", "default", "meaning"):
                t.add_column(col)
            for k, p in rec["params"].items():
                unit = f" {p['unit']}" if p["unit"] else ""
                default = "required" if p["required"] else ("-" if p["default"] is None else f"{p['default']}{unit}")
                t.add_row(k, p["kind"], default, p["doc"])
            console.print(t)
        else:
            console.print("parameters: none")
        return EXIT_OK
    recs = [controller_record(n) for n in library.CONTROLLERS]
    if args.json:
        print(json.dumps(recs, indent=2))
    else:
        t = Table(box=box.SIMPLE, show_edge=False)
        t.add_column("controller", no_wrap=True)
        for col in ("atoms", "plants", "moves"):
            t.add_column(col, overflow="fold")
        t.add_column("origin", no_wrap=True)
        for r in recs:
            t.add_row(r["name"], ", ".join(r["kinds"]),
                      "every plant" if r["plants"] is None else ", ".join(r["plants"]), r["moves"], r["origin"])
        Console(highlight=False).print(t)
    for note in _problems():  # one broken package does not hide the others
        print(f"dmdl controllers: warning: {note}", file=sys.stderr)
    return EXIT_OK
