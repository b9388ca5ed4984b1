"""``dmdl verify SCRIPT --samples N``: a statistical verdict from many perturbed runs at once."""

from __future__ import annotations

__all__ = ["add_parser", "run", "add_perturbation_arguments", "perturbations_from", "read_script", "replay_hint",
           "simulation_conditions", "summary_text"]

import argparse
import json
import sys
from pathlib import Path
from typing import Any, cast

from dmdl.cli import EXIT_INTERRUPTED, EXIT_INVALID, EXIT_OK, EXIT_USAGE
from dmdl.errors import DmdlError, plural

HELP = """\
Run a checked choreography N times at once on the simulated plant, each run (a sample) with
its own draw of the perturbations, and report how often it succeeds: successes out of N, the
probability with a two-sided 95 % Clopper-Pearson interval, the outcomes grouped by status,
fault and atom, the hand-off times, and the failing samples.  A sample completes when its run
would say `completed` (dmdl run's statuses).  Every sample has its own seed stream: the verdict
is the same for any number of workers or machines, and `dmdl run SCRIPT --seed S --sample K`
with the same flags replays sample K as a single run.  docs/verify.md explains the numbers.

perturbations (each sample draws its own, uniform within the width):
  --perturb NAME=W   a start coordinate, units as in scripts: theta2=5deg, theta2_dot=0.2rad/s
  --param NAME=P%    a plant parameter, a percentage of the script's value (or NAME=W absolute);
                     the controllers stay designed on the script's plant
conditions (the same for every sample):
  --noise SIGMA      sensor noise (standard deviation, every state)
  --delay K          K samples of input delay (the holds are checked with that delay)
  --quantize BITS    angles read through a BITS-bit resolver
  --u-max U          the actuator's bound, tighter than the script's

examples:
  dmdl verify scripts/swingup.chor --samples 200 --perturb theta2=5deg
  dmdl verify scripts/swingup.chor --samples 200 --perturb theta2=5deg --param m2l2=5% --delay 1 --quantize 12 --json
  dmdl verify scripts/double_uu.chor --samples 100 --perturb theta2=1deg --perturb theta3=1deg --workers 1

exit codes: 0 verdict given (whatever it says; --require P makes it 3 when the interval's lower
end is below P), 1 script rejected by the checker, 2 usage error, 130 interrupted (the verdict so
far is printed, labelled partial).
"""

EXIT_BELOW = 3  # --require: the verdict's lower confidence bound is below the requirement


def add_perturbation_arguments(p: argparse.ArgumentParser, *, noise: bool = True) -> None:
    """The perturbation flags shared by ``dmdl verify``, ``dmdl sweep`` and ``dmdl run --sample``."""
    p.add_argument("--perturb", action="append", default=[], metavar="NAME=W",
                   help="a start coordinate uniform within +-W (theta2=5deg); repeatable")
    p.add_argument("--param", action="append", default=[], metavar="NAME=P%",
                   help="a plant parameter uniform within +-P %% of the script's value, or +-W absolute; repeatable")
    if noise:
        p.add_argument("--noise", type=float, default=0.0, metavar="SIGMA", help="sensor noise, every state (default 0)")
    p.add_argument("--delay", type=int, default=0, metavar="K", help="samples of input delay (default 0)")
    p.add_argument("--quantize", type=int, default=None, metavar="BITS", help="angles read through a BITS-bit resolver")
    p.add_argument("--u-max", type=float, default=None, metavar="U", help="the actuator's bound, tighter than the script's")


def perturbations_from(args: argparse.Namespace, plant: Any) -> Any:
    """The :class:`~dmdl.automaton.ensemble.Perturbations` of the flags (errors: PerturbationError)."""
    from dmdl.automaton.ensemble import Perturbations, check_perturbations, parse_param, parse_perturb

    starts = tuple(parse_perturb(t, plant) for t in args.perturb)
    params = tuple(parse_param(t, plant) for t in args.param)
    pert = Perturbations(starts, params, float(args.noise), int(args.delay), args.quantize, args.u_max)
    check_perturbations(pert, plant)
    return pert


def simulation_conditions(args: argparse.Namespace, plan: Any) -> dict[str, Any]:
    """``dmdl run``'s options of the simulated plant from the verify flags: with ``--sample K``
    the plan's start becomes sample K's and the options carry its plant and noise generator;
    an error (PerturbationError) for a flag that needs ``--sample`` or does not apply."""
    from dmdl.automaton.ensemble import PerturbationError, Perturbations, check_perturbations, sample_setup

    if args.sample is None:
        if args.perturb or args.param:
            raise PerturbationError("--perturb and --param draw a sample: give --sample K (and the verify's --seed)")
        pert = Perturbations(noise=float(args.noise), delay=int(args.delay), quantize=args.quantize, u_max=args.u_max)
        check_perturbations(pert, plan.plant)
        out: dict[str, Any] = {}
    else:
        if args.sample < 0:
            raise PerturbationError(f"--sample: expected a sample index >= 0, got {args.sample}")
        pert = perturbations_from(args, plan.plant)
        x0, plant, noise = sample_setup(plan, pert, args.seed, args.sample)
        plan.x0 = x0
        out = {"plant": plant if pert.params else None, "seed": noise}
    if pert.delay:
        out["delay_samples"] = pert.delay
    if pert.quantize is not None:
        out["quantize_bits"] = pert.quantize
    if pert.u_max is not None:
        out["u_max"] = pert.u_max
    return out


def checked_plot(args: argparse.Namespace, command: str) -> Path | None | int:
    """The file ``--plot`` will write, checked before any work (None: no ``--plot``), or the
    usage error's exit code (the error printed)."""
    if args.plot is None:
        return None
    from dmdl.automaton.plot import plot_path

    return _checked(plot_path, args.plot, "--plot", command, args.force)


def checked_animation(args: argparse.Namespace, command: str) -> Path | None | int:
    """:func:`checked_plot` for ``--animate``: its format, the tool it needs (ffmpeg for .mp4)
    and its place."""
    if args.animate is None:
        return None
    from dmdl.automaton.animate import animation_path

    return _checked(animation_path, args.animate, "--animate", command, args.force)


def _checked(check: Any, path: Path, flag: str, command: str, force: bool) -> Path | int:
    try:
        return cast(Path, check(path, force=force))
    except DmdlError as exc:
        print(f"dmdl {command}: error: {flag}: {exc}", file=sys.stderr)
        return EXIT_USAGE


def replay_hint(script: str, seed: int, args: argparse.Namespace) -> str:
    """The ``dmdl run`` flags that replay a sample (``K`` stands for its index)."""
    parts = [f"dmdl run {script} --seed {seed} --sample K"]
    parts += [f"--perturb {t}" for t in args.perturb] + [f"--param {t}" for t in args.param]
    if args.noise:
        parts.append(f"--noise {args.noise:g}")
    if args.delay:
        parts.append(f"--delay {args.delay}")
    if args.quantize is not None:
        parts.append(f"--quantize {args.quantize}")
    if args.u_max is not None:
        parts.append(f"--u-max {args.u_max:g}")
    return " ".join(parts)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("verify", help="run a choreography from many perturbed starts at once: a statistical verdict",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("script", type=Path, help="the .chor script")
    p.add_argument("--samples", type=int, required=True, metavar="N", help="number of samples (runs)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of every sample's draws (default 0)")
    add_perturbation_arguments(p)
    p.add_argument("--json", action="store_true", help="print the verdict as one JSON object on stdout")
    p.add_argument("--plot", type=Path, metavar="PNG",
                   help="draw the empirical basin on the two most perturbed coordinates over the hold's regions")
    p.add_argument("--require", type=float, default=None, metavar="P",
                   help="exit 3 unless the interval's lower end is at least P (for CI)")
    p.add_argument("--workers", type=int, default=None, metavar="W",
                   help="local processes (default: every core; 1: in this process)")
    p.add_argument("--chunk", type=int, default=None, metavar="C", help="samples per batch (default up to 4000)")
    p.add_argument("--dask", metavar="ADDRESS", help="run the chunks on a dask.distributed scheduler (tcp://host:8786)")
    p.add_argument("--force", action="store_true", help="let --plot replace a file dmdl did not write")
    p.set_defaults(handler=run)
    return p


def _seed(text: str) -> int:
    from dmdl.cli.run import _seed as seed

    return seed(text)


def read_script(path: Path, delay: int = 0) -> tuple[str, Any] | int:
    """The script's text and its plan checked with ``delay`` samples of input delay, or an exit
    code (the error printed).  The plan is kept for the batch engine's workers."""
    from dmdl.automaton.ensemble import remember_plan

    from dmdl.checker import ScriptFileError, check_bytes
    from dmdl.checker.check import read_script_file

    try:
        data = read_script_file(path)  # as dmdl check reads it: never past the parser's limit
    except ScriptFileError as exc:
        print(f"dmdl: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        source = data.decode("utf-8")
    except UnicodeDecodeError:
        print(f"dmdl: error: {path} is not UTF-8 text", file=sys.stderr)
        return EXIT_USAGE
    try:
        res = check_bytes(source, str(path), delay_samples=delay)
    except ScriptFileError as exc:
        print(f"dmdl: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if not res.ok:
        print(res.render(), file=sys.stderr)
        with_delay = f" with {delay} samples of input delay" if delay else ""
        print(f"{path}: rejected by the checker{with_delay}; nothing was run", file=sys.stderr)
        return EXIT_INVALID
    if res.plan is None:
        print(f"dmdl: error: {path} has no `run` line: nothing to run", file=sys.stderr)
        return EXIT_USAGE
    remember_plan(source, str(path), delay, res.plan)
    return source, res.plan


def _progress(total: int, quiet: bool) -> Any:
    """A rich progress bar on stderr (only on a terminal), or None."""
    if quiet or not sys.stderr.isatty():
        return None
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    return Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), console=Console(stderr=True), transient=True)


def summary_text(v: Any, hint: str) -> str:
    lo, hi = v.interval
    conf = round(v.confidence * 100)
    head = (f"{v.script}: {v.successes} of {v.samples} samples completed: p = {v.probability:.4g}, "
            f"{conf} % interval [{lo:.4g}, {hi:.4g}]")
    if v.partial:
        head += f"  (PARTIAL: interrupted after {v.samples} of {v.requested})"
    lines = [head]
    p = v.perturbations
    cond = [f"{n} +-{w:.4g}" for n, w in p["perturb"].items()] + [f"{n} +-{w}" for n, w in p["param"].items()]
    for key, fmt in (("noise", "noise {:g}"), ("delay", "input delay {}"), ("quantize", "{}-bit angles"),
                     ("u_max", "actuator |u| <= {:g}")):
        if p[key]:
            cond.append(fmt.format(plural(p[key], "sample") if key == "delay" else p[key]))
    lines.append("  perturbations: " + (", ".join(cond) if cond else "none (every sample is the nominal run)"))
    lines.append("  outcomes:")
    width = max((len(k) for k in v.outcomes), default=10)
    for k, c in v.outcomes.items():
        lines.append(f"    {k:<{width}}  {c}")
    h = v.handoff
    if h.get("n"):
        lines.append(f"  hand-off (first region guard): median {h['median']:.3f} s, 5 % {h['p5']:.3f} s, "
                     f"95 % {h['p95']:.3f} s (n = {h['n']})")
    if v.failures:
        shown = ", ".join(str(f["sample"]) for f in v.failures[:12])
        more = f" and {v.samples - v.successes - 12} more" if v.samples - v.successes > 12 else ""
        lines.append(f"  failing samples: {shown}{more}")
        lines.append(f"  replay one: {hint}")
    for atom, why in v.fallbacks.items():
        lines.append(f"  slower path: atom {atom}: {why}")
    lines.append(f"  {v.samples} trajectories in {v.wall_s:.2f} s ({v.trajectories_per_s:.0f}/s, "
                 f"{v.workers} worker{'s' if v.workers != 1 else ''} ({v.engine}), {v.integrator} integrator)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from dmdl.automaton.ensemble import verify

    if args.samples <= 0:
        print(f"dmdl verify: error: --samples must be >= 1, got {args.samples}", file=sys.stderr)
        return EXIT_USAGE
    if args.workers is not None and args.workers < 1:
        print(f"dmdl verify: error: --workers must be >= 1, got {args.workers}", file=sys.stderr)
        return EXIT_USAGE
    if args.chunk is not None and args.chunk < 1:
        print(f"dmdl verify: error: --chunk must be >= 1, got {args.chunk}", file=sys.stderr)
        return EXIT_USAGE
    plot_file = checked_plot(args, "verify")
    if isinstance(plot_file, int):
        return plot_file
    if args.delay < 0:
        print(f"dmdl verify: error: --delay must be a whole number of samples >= 0, got {args.delay}", file=sys.stderr)
        return EXIT_USAGE
    got = read_script(args.script, args.delay)
    if isinstance(got, int):
        return got
    source, plan = got
    try:
        pert = perturbations_from(args, plan.plant)
    except DmdlError as exc:
        print(f"dmdl verify: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.dask:
        _check_scheduler(args.dask)
    bar = _progress(args.samples, args.json)
    task = None
    if bar is not None:
        bar.start()
        task = bar.add_task("verifying", total=args.samples)

    def on_chunk(n: int) -> None:
        if bar is not None and task is not None:
            bar.advance(task, n)

    try:
        v = verify(source, str(args.script), pert, args.samples, seed=args.seed, workers=args.workers,
                   chunk=args.chunk, dask=args.dask, on_chunk=on_chunk)
    finally:
        if bar is not None:
            bar.stop()
    hint = replay_hint(str(args.script), args.seed, args)
    if args.json:
        print(json.dumps(v.to_dict(), indent=2))
    else:
        print(summary_text(v, hint))
    if plot_file is not None and v.samples:
        from dmdl.automaton.verify_plot import plot_basin

        try:
            plot_file = plot_basin(plan, pert, v, plot_file, force=args.force)
            print(f"  plot: {plot_file}", file=sys.stderr if args.json else sys.stdout)
        except DmdlError as exc:
            print(f"dmdl verify: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
    if v.partial:
        return EXIT_INTERRUPTED
    if args.require is not None and v.interval[0] < args.require:
        print(f"dmdl verify: the interval's lower end {v.interval[0]:.4g} is below --require {args.require:g}",
              file=sys.stderr)
        return EXIT_BELOW
    return EXIT_OK


def _check_scheduler(address: str) -> None:
    """Fail fast (within a few seconds) on a scheduler that is not there."""
    from dmdl.automaton.ensemble import ClusterError

    try:
        from dask.distributed import Client
    except ImportError:
        raise ClusterError("--dask needs dask.distributed: pip install 'dmdl[cluster]'") from None
    try:
        Client(address, timeout="5s").close()
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterError(f"--dask {address}: cannot reach the scheduler ({exc})") from None
