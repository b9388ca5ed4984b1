"""``dmdl sweep SCRIPT --grid NAME=V1,V2,... --samples N``: the verdict of ``dmdl verify`` on
every cell of a grid of plant parameters, ``rate`` or ``u_max``."""

from __future__ import annotations

__all__ = ["add_parser", "run", "cell_source", "parse_grid"]

import argparse
import itertools
import json
import math
import sys
from pathlib import Path
from typing import Any

from dmdl.cli import EXIT_INTERRUPTED, EXIT_INVALID, EXIT_OK, EXIT_USAGE
from dmdl.errors import DmdlError, UnknownNameError

HELP = """\
For every cell of a grid, the script with that cell's values is checked (its controllers are
designed for them, as if the script said so) and verified as `dmdl verify` does, with the same
samples (the same --seed) and perturbations in every cell.  A grid axis is a parameter of the
script's plant, `rate` (Hz) or `u_max` (the input bound, in the input's units).  The result is a
table, with --json one object per cell, and with --plot a heatmap of the success probability
(one axis: a line with its intervals).  A cell whose script the checker rejects is reported as
rejected (its reasons in the JSON), not run.

examples:
  dmdl sweep scripts/swingup.chor --grid u_max=15,20,25 --samples 100 --perturb theta2=5deg
  dmdl sweep scripts/swingup.chor --grid rate=50,60 --grid m2l2=0.1,0.109 --samples 50 --json

exit codes: 0 table given, 1 the script rejected as written, 2 usage error, 130 interrupted
(the cells so far, the last labelled partial).
"""


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    from dmdl.cli.verify import add_perturbation_arguments

    p = sub.add_parser("sweep", help="the verdict of dmdl verify for every cell of a grid of parameters",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("script", type=Path, help="the .chor script")
    p.add_argument("--grid", action="append", default=[], required=True, metavar="NAME=V1,V2,...",
                   help="an axis: a plant parameter, rate or u_max and its values; repeatable")
    p.add_argument("--samples", type=int, required=True, metavar="N", help="samples per cell")
    from dmdl.cli.verify import _seed

    p.add_argument("--seed", type=_seed, default=0, help="seed of every sample's draws (default 0)")
    add_perturbation_arguments(p)
    p.add_argument("--json", action="store_true", help="print the cells as one JSON object on stdout")
    p.add_argument("--plot", type=Path, metavar="PNG", help="draw the success probability as a heatmap")
    p.add_argument("--workers", type=int, default=None, metavar="W", help="local processes (default: every core)")
    p.add_argument("--dask", metavar="ADDRESS", help="run the chunks on a dask.distributed scheduler")
    p.add_argument("--force", action="store_true", help="let --plot replace a file dmdl did not write")
    p.set_defaults(handler=run)
    return p


class GridError(DmdlError, ValueError):
    """A ``--grid`` axis that cannot be swept."""


def parse_grid(texts: list[str], plant: Any) -> list[tuple[str, list[float]]]:
    """The axes of ``--grid NAME=V1,V2,...``: a plant parameter, ``rate`` or ``u_max``."""
    axes: list[tuple[str, list[float]]] = []
    valid = ["rate", "u_max", *plant.params]
    for text in texts:
        name, eq, values = text.partition("=")
        name = name.strip()
        if not eq or not name or not values.strip():
            raise GridError(f"--grid {text!r}: expected NAME=V1,V2,..., e.g. u_max=15,20,25")
        if name not in valid:
            raise GridError(str(UnknownNameError(f"grid axis of {plant.name} (a parameter, rate or u_max)", name, valid)))
        if any(a == name for a, _ in axes):
            raise GridError(f"--grid {name}: given twice")
        try:
            vals = [float(v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise GridError(f"--grid {text!r}: the values must be numbers separated by commas") from None
        if not vals or not all(math.isfinite(v) for v in vals):
            raise GridError(f"--grid {text!r}: expected finite numbers")
        if name in ("rate", "u_max") and min(vals) <= 0:
            raise GridError(f"--grid {name}: the values must be > 0")
        axes.append((name, vals))
    return axes


def cell_source(source: str, filename: str, values: dict[str, float]) -> str:
    """The script's text with its plant's parameters, ``rate`` and input bound set to ``values``
    (a parameter not written in the script is added to its parameter list)."""
    from dmdl.parser import parse

    script = parse(source, filename)
    decl = script.plant
    edits: list[tuple[int, int, str]] = []
    given = {kw.name.id: kw for kw in decl.params}
    missing = []
    for name, v in values.items():
        if name == "rate":
            if decl.rate is None:
                raise GridError(f"{filename}: the script has no rate line to sweep")
            edits.append((decl.rate.span.start_pos, decl.rate.span.end_pos, f"{v!r} Hz"))
        elif name == "u_max":
            if len(decl.inputs) != 1:
                raise GridError(f"{filename}: u_max sweeps a script with one input bound")
            b = decl.inputs[0].bound
            unit = source[b.span.start_pos:b.span.end_pos].split()
            tail = " " + unit[-1] if len(unit) > 1 and not unit[-1][0].isdigit() else ""
            edits.append((b.span.start_pos, b.span.end_pos, f"{v!r}{tail}"))
        elif name in given:
            val = given[name].value
            edits.append((val.span.start_pos, val.span.end_pos, repr(v)))
        else:
            missing.append(f"{name} = {v!r}")
    if missing:
        if decl.params:
            last = decl.params[-1]
            edits.append((last.span.end_pos, last.span.end_pos, ", " + ", ".join(missing)))
        else:
            end = decl.name.span.end_pos
            edits.append((end, end, "(" + ", ".join(missing) + ")"))
    out = source
    for start, end, text in sorted(edits, reverse=True):
        out = out[:start] + text + out[end:]
    return out


def run(args: argparse.Namespace) -> int:
    from dmdl.automaton.ensemble import remember_plan, verify
    from dmdl.checker import check_bytes
    from dmdl.cli.verify import checked_plot, perturbations_from, read_script

    if args.samples <= 0:
        print(f"dmdl sweep: error: --samples must be >= 1, got {args.samples}", file=sys.stderr)
        return EXIT_USAGE
    plot_file = checked_plot(args, "sweep")
    if isinstance(plot_file, int):
        return plot_file
    got = read_script(args.script, max(0, args.delay))
    if isinstance(got, int):
        return got
    source, plan = got
    try:
        axes = parse_grid(args.grid, plan.plant)
        pert = perturbations_from(args, plan.plant)
    except DmdlError as exc:
        print(f"dmdl sweep: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    cells: list[dict[str, Any]] = []
    names = [a for a, _ in axes]
    code = EXIT_OK
    try:
        for combo in itertools.product(*(vals for _, vals in axes)):
            values = dict(zip(names, combo))
            text = cell_source(source, str(args.script), values)
            res = check_bytes(text, str(args.script), delay_samples=pert.delay)
            cell: dict[str, Any] = {"values": values}
            if not res.ok or res.plan is None:
                cell.update(status="rejected", errors=[d.code for d in res.diagnostics if d.severity == "error"])
                cells.append(cell)
                continue
            remember_plan(text, str(args.script), pert.delay, res.plan)
            v = verify(text, str(args.script), pert, args.samples, seed=args.seed, workers=args.workers,
                       dask=args.dask)
            cell.update(status="partial" if v.partial else "verified", verdict=v.to_dict())
            cells.append(cell)
            if v.partial:
                code = EXIT_INTERRUPTED
                break
    except KeyboardInterrupt:
        code = EXIT_INTERRUPTED
    except DmdlError as exc:
        print(f"dmdl sweep: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.json:
        print(json.dumps({"script": str(args.script), "axes": dict(axes), "samples": args.samples, "seed": args.seed,
                          "perturbations": pert.describe(), "cells": cells}, indent=2))
    else:
        print(_table(args.script, names, cells, args.samples))
    if plot_file is not None and cells:
        try:
            from dmdl.automaton.verify_plot import plot_sweep

            out = plot_sweep(axes, cells, plot_file, force=args.force)
            print(f"  plot: {out}", file=sys.stderr if args.json else sys.stdout)
        except DmdlError as exc:
            print(f"dmdl sweep: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
    return code if cells or code else EXIT_INVALID


def _table(script: Path, names: list[str], cells: list[dict[str, Any]], n: int) -> str:
    head = [*names, "successes", "p", "95 % interval", "outcomes"]
    rows = []
    for c in cells:
        vals = [f"{c['values'][k]:g}" for k in names]
        if c["status"] == "rejected":
            rows.append([*vals, "-", "-", "-", "rejected: " + ", ".join(c["errors"])])
            continue
        v = c["verdict"]
        lo, hi = v["interval"]
        other = {k: m for k, m in v["outcomes"].items() if k != "completed"}
        rows.append([*vals, f"{v['successes']}/{v['samples']}", f"{v['probability']:.3f}", f"[{lo:.3f}, {hi:.3f}]",
                     ", ".join(f"{k} {m}" for k, m in other.items()) + (" (partial)" if v["partial"] else "")])
    widths = [max(len(str(r[i])) for r in [head, *rows]) for i in range(len(head))]
    lines = [f"{script}: {n} samples per cell"]
    lines.append("  " + "  ".join(h.ljust(w) for h, w in zip(head, widths)).rstrip())
    for r in rows:
        lines.append("  " + "  ".join(str(x).ljust(w) for x, w in zip(r, widths)).rstrip())
    return "\n".join(lines)
