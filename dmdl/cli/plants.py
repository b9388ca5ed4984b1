"""``dmdl plants [NAME] [--json]``: the plant catalogue, or one plant in detail.

Without NAME: one row per model (states, inputs and their bounds, equilibria, the thesis's
equation, where it comes from: built in, or the package that adds it through the entry-point
group ``dmdl.plants``).  With NAME: its parameters with their meaning, its named equilibria, where the model
departs from the printed thesis, and the linearisation ``(A, B)`` at every equilibrium with the
eigenvalues of ``A``.  ``--json`` prints the same content for programs.
"""

from __future__ import annotations

__all__ = ["add_parser", "run", "plant_record"]

import argparse
import inspect
import json
import math
import sys
from typing import Any

from typing import TYPE_CHECKING

from dmdl.errors import UnknownNameError
from dmdl.plants import PlantEntryPointError, ignored, load, names, origins

if TYPE_CHECKING:  # numpy and rich are imported when the command runs, not by `dmdl --help`
    import numpy as np
    from rich.console import Console

    from dmdl.plants.base import Plant

EXIT_OK = 0
EXIT_USAGE = 2  # as dmdl.cli.EXIT_USAGE; repeated to keep this module importable on its own

DESCRIPTION = """\
List the plant models dmdl can choreograph, or show one of them in detail.

A plant is a model xdot = f(x, u) of the thesis: named states (angles live on the circle),
bounded inputs |u_i| <= u_max[i], and named equilibria at which the stabilising atoms work.
For one plant you see its parameters (override them by name, e.g. in a script's plant line or
with dmdl.plants.load("rotary_pendulum", L1=0.5)), its equilibria, where the model departs from
the printed thesis and why, and the linearisation xdot = A x + B u at each equilibrium: an
eigenvalue of A with positive real part is an unstable direction that feedback must hold.

Plants from other packages (entry-point group dmdl.plants, see docs/extending.md) are listed
with the distribution they come from; for each plant you also see which integrator runs it
(the compiled one, or Python and why).

Conventions: rotary and cart links are 0 upright and pi hanging; the damped pendulum (2.5)
measures its angle from the bottom.
"""

EPILOG = """\
examples:
  dmdl plants                          the catalogue
  dmdl plants rotary_double_pendulum   parameters, equilibria, A and B at each equilibrium
  dmdl plants --json | jq '.[].name'   machine-readable catalogue
  dmdl plants cart_pendulum --json     one plant, machine-readable

exit codes: 0 ok, 2 unknown plant name (with a did-you-mean hint) or a plant package that does
not load.
"""


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``plants`` on the ``dmdl`` subparsers."""
    parser = sub.add_parser(
        "plants",
        help="list the plant models, or show one in detail",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "name",
        nargs="?",
        metavar="NAME",
        help="a plant name (without NAME: list them all)",
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of tables")
    parser.set_defaults(handler=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Print the catalogue or one plant; return the exit code."""
    name = getattr(args, "name", None)
    as_json = bool(getattr(args, "json", False))
    from rich.console import Console

    if name is None:
        plants, broken = [], []
        for n in names():
            try:
                plants.append(load(n))
            except PlantEntryPointError as exc:  # one broken package does not hide the others
                broken.append(str(exc))
        notes = broken + ignored()
        try:
            if as_json:
                print(json.dumps([_summary(p) for p in plants], indent=2))
            else:
                _print_catalogue(Console(), plants)
        except BrokenPipeError:
            _quiet_broken_pipe()
        for note in notes:
            print(f"dmdl plants: warning: {note}", file=sys.stderr)
        return EXIT_OK
    try:
        plant = load(name)
    except (UnknownNameError, PlantEntryPointError) as exc:
        print(f"dmdl plants: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        if as_json:
            print(json.dumps(plant_record(plant), indent=2))
        else:
            _print_plant(Console(), plant)
    except BrokenPipeError:
        _quiet_broken_pipe()
    return EXIT_OK


def _quiet_broken_pipe() -> None:
    """The reader (``| head``) went away: stop writing and say nothing, as Unix tools do."""
    import os

    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())


# -- content ----------------------------------------------------------------------------------


def _summary(plant: Plant) -> dict[str, Any]:
    from dmdl.plants.integrate import native_reason

    rec = plant.describe()
    rec["param_doc"] = {k: plant.param_doc.get(k, "") for k in plant.params}
    origin = origins().get(plant.name)
    rec["origin"] = str(origin) if origin else f"{type(plant).__module__}:{type(plant).__qualname__}"
    rec["class"] = f"{type(plant).__module__}:{type(plant).__qualname__}"
    rec["integrator"] = native_reason(plant)
    return rec


def plant_record(plant: Plant) -> dict[str, Any]:
    """Everything ``dmdl plants NAME --json`` prints: ``describe()``, parameter docs, and the
    linearisation ``{"A", "B", "eigenvalues"}`` at each named equilibrium (eigenvalues as
    ``[re, im]`` pairs, since JSON has no complex numbers)."""
    rec = _summary(plant)
    lin: dict[str, Any] = {}
    for eq in plant.equilibria:
        A, B = plant.linearize(eq)
        eig = _sorted_eigenvalues(A)
        lin[eq] = {
            "A": A.tolist(),
            "B": B.tolist(),
            "eigenvalues": [[float(e.real), float(e.imag)] for e in eig],
        }
    rec["linearizations"] = lin
    return rec


def _sorted_eigenvalues(A: np.ndarray) -> np.ndarray:
    import numpy as np

    eig = np.linalg.eigvals(A)
    # zero out rounding dust so that "0" and pure oscillations read as such
    eig = np.where(np.abs(eig.real) < 1e-12, 1j * eig.imag, eig)
    eig = np.where(np.abs(eig.imag) < 1e-12, eig.real + 0j, eig)
    return eig[np.lexsort((eig.imag, -eig.real))]


# -- formatting -------------------------------------------------------------------------------


def _num(v: float, digits: int = 6) -> str:
    """A number for people: multiples of pi/2 by name, rounding dust as 0."""
    if abs(v) < 1e-12:
        return "0"
    for k, text in ((1, "pi"), (-1, "-pi"), (0.5, "pi/2"), (-0.5, "-pi/2"), (2, "2pi"), (-2, "-2pi")):
        if math.isclose(v, k * math.pi, rel_tol=0, abs_tol=1e-12):
            return text
    return f"{v:.{digits}g}"


def _complex(z: complex) -> str:
    re, im = z.real, z.imag
    if im == 0:
        return _num(re, 5)
    if re == 0:
        return f"{_num(im, 5)}j"
    return f"{_num(re, 5)} {'+' if im > 0 else '-'} {_num(abs(im), 5)}j"


def _vector(x: np.ndarray) -> str:
    return "(" + ", ".join(_num(float(v), 5) for v in x) + ")"


def _bounds(plant: Plant) -> str:
    unit = plant.unit_of_input()
    return ", ".join(f"|{n}| <= {_num(float(b))}{' ' + unit if unit else ''}"
                     for n, b in zip(plant.input_names, plant.u_max))


def _states_short(plant: Plant) -> str:
    """``theta1*, theta2* and rates`` when the states are (q, q_dot) pairs; else all names."""
    mark = {s: s + ("*" if s in plant.angles else "") for s in plant.state_names}
    base = plant.state_names[0::2]
    pairs = len(plant.state_names) % 2 == 0 and all(
        d == q + "_dot" for q, d in zip(base, plant.state_names[1::2])
    )
    if pairs:
        return ", ".join(mark[q] for q in base) + " and rates"
    return ", ".join(mark[s] for s in plant.state_names)


def _print_catalogue(console: Console, plants: list[Plant]) -> None:
    from rich.table import Table

    table = Table(title="dmdl plants", title_justify="left")
    table.add_column("name", no_wrap=True, style="bold")
    table.add_column("states", overflow="fold")
    table.add_column("input bound", overflow="fold")
    table.add_column("equilibria", overflow="fold")
    table.add_column("source", overflow="fold")
    table.add_column("origin", overflow="fold")
    where = origins()
    for p in plants:
        table.add_row(p.name, _states_short(p), _bounds(p), ", ".join(p.equilibria), p.source,
                      str(where.get(p.name, "?")))
    console.print(table)
    console.print("* an angle (lives on the circle).  `dmdl plants NAME` shows one plant in detail.")


def _docstring(plant: Plant) -> str:
    """The model's docstring as flowing paragraphs (rich re-wraps them to the width)."""
    doc = inspect.cleandoc(type(plant).__doc__ or "").replace("``", "")
    paragraphs = [" ".join(line.strip() for line in par.splitlines()) for par in doc.split("\n\n")]
    return "\n\n".join(p for p in paragraphs if p)


def _print_plant(console: Console, plant: Plant) -> None:
    import numpy as np
    from rich import box
    from rich.table import Table

    from dmdl.plants.integrate import native_reason

    origin = origins().get(plant.name)
    source = f"thesis {plant.source}" if origin is None or origin.distribution == "dmdl" else plant.source
    console.print(f"[bold]{plant.name}[/bold]: {plant.description}" + (f"  ({source})" if source else ""))
    if origin is not None and origin.distribution != "dmdl":
        console.print(f"from {origin} ({origin.target})", markup=False, highlight=False)
    console.print(f"integrator: {native_reason(plant)}", markup=False, highlight=False)
    console.print()
    doc = _docstring(plant)
    if doc:
        console.print(doc, markup=False, highlight=False)
        console.print()

    states = Table(title="states", title_justify="left")
    states.add_column("#", justify="right")
    states.add_column("state", no_wrap=True)
    states.add_column("kind")
    for i, s in enumerate(plant.state_names):
        states.add_row(str(i), s, "angle (mod 2 pi)" if s in plant.angles else "real")
    console.print(states)
    console.print(f"inputs: {_bounds(plant)}")
    console.print()

    if plant.params:
        params = Table(title="parameters (override by name)", title_justify="left")
        params.add_column("name", no_wrap=True)
        params.add_column("value", justify="right", no_wrap=True)
        params.add_column("meaning")
        for k, v in plant.params.items():
            params.add_row(k, _num(v), plant.param_doc.get(k, ""))
        console.print(params)
    else:
        console.print("parameters: none")
    console.print()

    eqs = Table(title="equilibria (held with u = 0)", title_justify="left")
    eqs.add_column("name", no_wrap=True)
    eqs.add_column("state (" + ", ".join(plant.state_names) + ")")
    for k, x in plant.equilibria.items():
        eqs.add_row(k, _vector(x))
    console.print(eqs)
    console.print()

    if plant.departures:
        console.print("[bold]departures from the printed thesis[/bold]")
        for d in plant.departures:
            console.print(f"  - {d}", markup=False, highlight=False)
    else:
        console.print("departures from the printed thesis: none")
    console.print()

    console.print("linearisations: row i is d/dt of state i; columns are A by state index, then B")
    console.print()
    for eq in plant.equilibria:
        A, B = plant.linearize(eq)
        console.print(f"[bold]linearisation at {eq}[/bold]: xdot = A x + B u")
        table = Table(box=box.SIMPLE_HEAD)
        table.add_column("d/dt", no_wrap=True)
        for i in range(plant.n_states):
            table.add_column(str(i), justify="right", no_wrap=True)
        for n in plant.input_names:
            table.add_column(f"B:{n}", justify="right", no_wrap=True, style="bold")
        for i, s in enumerate(plant.state_names):
            table.add_row(f"{i} {s}", *(_num(float(v), 4) for v in A[i]), *(_num(float(v), 4) for v in B[i]))
        console.print(table)
        eig = _sorted_eigenvalues(A)
        unstable = int(np.sum(eig.real > 1e-9))
        verdict = f"{unstable} unstable" if unstable else "none unstable"
        console.print(f"eigenvalues of A: {', '.join(_complex(complex(e)) for e in eig)}  ({verdict})")
        console.print()
