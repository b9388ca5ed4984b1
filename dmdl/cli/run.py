"""``dmdl run SCRIPT``: check a choreography, then run it on the simulated plant or a rig."""

from __future__ import annotations

__all__ = ["add_parser", "run"]

import argparse
import io
import json
import re
import signal
import sys
from pathlib import Path
from typing import Any

from dmdl.cli import EXIT_CUT, EXIT_FAULT, EXIT_INTERRUPTED, EXIT_INVALID, EXIT_OK, EXIT_USAGE
from dmdl.errors import plural

HELP = """\
Run a choreography: the script is checked first (nothing moves if it is invalid), compiled into
a hybrid automaton, and executed on the simulated plant (the default) or on a rig over a serial
port (--device).  The control law is sampled and held at the script's rate; in simulation the
plant is integrated with error control between samples and guards are located in continuous
time.  Every input sent is saturated to the script's bound.

examples:
  dmdl run scripts/swingup.chor
  dmdl run scripts/swingup.chor --json --log run.csv --plot run.png
  dmdl run scripts/turns.chor --until 5          stop after 5 s of plant time (exit 4, cut)
  dmdl run scripts/swingup.chor --realtime       pace the simulation by the wall clock
  dmdl run scripts/torus.chor --view --until 2 --view-linger 0   a live view in the browser, URL on stderr (exit 4, cut)
  dmdl run scripts/rig_swingup.chor --device /dev/ttyUSB0
  dmdl run scripts/rig_swingup.chor --device "emu://rotary_pendulum?link=thesis&rate=60"   the emulated rig, in process

logs: PATH.csv has a header  t,j,mode,atom,u,<states>  and one row per control sample,
flushed as it goes; PATH.jsonl has the same rows as JSON lines with transition records.

statuses: completed (the string finished: its last atom ended, or a final hold with no end of
its own held, inside its region, until the run's `for`), cut (--until or the run's `for` stopped
the string before its last atom or an atom before its own end; the summary's "cut" names the
atom and the time), faulted (e.g. never-caught: a hold never entered its region; never-ended: an
atom passed its time limit), aborted.

exit codes: 0 completed, 1 script rejected by the checker, 2 usage error,
3 faulted (the plant was stopped safely), 4 cut, 130 interrupted.
"""


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("run", help="run a choreography on the simulated plant or a rig", description=HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("script", type=Path, help="the .chor script")
    p.add_argument("--log", type=Path, metavar="PATH", help="write every sample to PATH (.csv or .jsonl)")
    p.add_argument("--json", action="store_true", help="print the run's summary as JSON on stdout")
    p.add_argument("--plot", type=Path, metavar="PATH",
                   help="draw states, input, modes and the phase portrait to PATH (.png, .svg, .pdf...; a name "
                        "without a suffix gets .png, as with matplotlib); needs the plot extra, checked before the run")
    p.add_argument("--animate", type=Path, metavar="PATH",
                   help="draw the run as an animation to PATH (.gif, or .mp4 with ffmpeg on PATH; docs/plots.md); "
                        "needs the plot extra, checked before the run")
    p.add_argument("--force", action="store_true",
                   help="let --log, --plot and --animate replace a file that is not one dmdl wrote (never a symlink)")
    p.add_argument("--log-limit", type=_size, default=None, metavar="SIZE",
                   help="stop logging (not the run) when the log reaches SIZE: 500M, 2G, 100k (default 1G)")
    p.add_argument("--until", type=float, metavar="SECONDS", help="stop after this much plant time")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the simulated measurement noise (default 0)")
    p.add_argument("--noise", type=float, default=0.0, metavar="SIGMA",
                   help="standard deviation of simulated measurement noise on every state (default 0)")
    p.add_argument("--realtime", action="store_true", help="pace the run by the wall clock")
    p.add_argument("--continuous", action="store_true",
                   help="start each mode at its guard's located time, not at the next sample")
    p.add_argument("--device", metavar="URL",
                   help="drive a rig: a serial device, socket://host:port, rfc2217://..., or the emulator in "
                        "process, emu://PLANT?option=value&... (docs/rig.md)")
    p.add_argument("--baud", type=int, default=115200, help="serial speed for --device (default 115200)")
    p.add_argument("--offset", action="append", default=[], metavar="LINK=ANGLE",
                   help="calibration offset of a link encoder for --device, subtracted from its angle: "
                        "theta2=0.013 (rad) or theta2=0.7deg; repeat for theta3 (default 0: zero is upright)")
    # the conditions of `dmdl verify` (simulation only); with --sample K, its sample K replayed
    p.add_argument("--sample", type=int, default=None, metavar="K",
                   help="replay sample K of `dmdl verify` with the same --seed and flags (docs/verify.md)")
    from dmdl.cli.verify import add_perturbation_arguments

    add_perturbation_arguments(p, noise=False)  # --perturb, --param, --delay, --quantize, --u-max
    from dmdl.view.live import add_view_arguments

    add_view_arguments(p)  # --view, --view-port, --view-linger, --view-wait (docs/view.md)
    p.set_defaults(handler=run)
    return p


def _seed(text: str) -> int:
    """A noise seed: an integer 0 <= seed < 2**63 (numpy's generators take no negative seed)."""
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if not 0 <= value < 2**63:
        raise argparse.ArgumentTypeError(f"expected an integer from 0 to 2**63 - 1, got {text}")
    return value


_SIZE = re.compile(r"\s*([0-9.]+(?:e[+-]?[0-9]+)?)\s*([kmgt]?)(?:i?b)?\s*", re.I)
_SCALE = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}


def _size(text: str) -> int:
    """A size: a number of bytes with an optional k, M, G or T suffix (powers of 1024)."""
    m = _SIZE.fullmatch(text)
    if m is None:
        raise argparse.ArgumentTypeError(f"expected a size such as 500M, 2G or 100k, got {text!r}")
    value = float(m.group(1)) * _SCALE[m.group(2).lower()]
    if not (value >= 1 and value < 2**62):
        raise argparse.ArgumentTypeError(f"expected a size of at least 1 byte, got {text!r}")
    return int(value)


def _summary_text(res: Any, plan: Any) -> str:
    j = res.transitions[-1]["j"] if res.transitions else 0  # the count: old transitions may be dropped
    lines = [f"{res.status}: {plan.filename} on {res.plant} ({'rig' if res.link else 'simulated'}), "
             f"{res.duration_s:.3f} s, {plural(res.samples, 'sample')}, j = {j}"]
    for a in res.atoms:
        end = f"{a['end_s']:.3f}" if a["end_s"] is not None else "?"
        lines.append(f"  {a['name']:<16} {a['start_s']:8.3f} -> {end:>8} s   ended by {a['ended_by']}")
    hand = [t for t in res.transitions if "roa" in t["guard"]]
    if hand:
        t = hand[0]
        lines.append(f"  hand-off {t['from']} -> {t['to']} at t = {t.get('t_located', t['t']):.3f} s [{t['guard']}]")
    lines.append("  final state: " + ", ".join(f"{k} = {v:+.4f}" for k, v in res.final_state.items()))
    lines.append(f"  max |u| = {res.max_abs_u:.4g} (bound {res.u_max})")
    if res.link:
        lk = res.link
        lat = lk.get("latency_ms") or {}
        fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
        lines.append(f"  link: SAMPLE-to-COMMAND latency median {fmt(lat.get('median'))} ms, p99 {fmt(lat.get('p99'))} ms, "
                     f"max {fmt(lat.get('max'))} ms; sample gaps {lk.get('sample_gaps')}, crc errors "
                     f"{lk.get('crc_errors')}, dropped frames {lk.get('dropped_frames')}")
    if res.cut:
        c = res.cut
        rest = f"; not run: {', '.join(c['not_run'])}" if c["not_run"] else ""
        lines.append(f"  CUT by {c['by']} at t = {c['t']:.3f} s in atom {c['atom']}, "
                     f"{c['atom_elapsed_s']:.3f} s into it{rest}")
    if res.fault:
        f = res.fault
        lines.append(f"  FAULT [{f['kind']}] at t = {f['t']:.3f} s in mode {f['mode']}: {f['message']}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """``dmdl run``; with ``--json`` stdout carries the one JSON summary and nothing else."""
    if not args.json:
        return _run(args, sys.stdout)
    from dmdl.cli.check import stdout_to_stderr

    summary = io.StringIO()
    with stdout_to_stderr(True):  # what a native library prints (LAPACK) goes to stderr
        code = _run(args, summary)
    sys.stdout.write(summary.getvalue())
    sys.stdout.flush()
    return code


def _run(args: argparse.Namespace, json_out: Any) -> int:
    from dmdl.automaton.backend import device_capabilities, open_backend
    from dmdl.automaton.executor import Executor, RunResult
    from dmdl.automaton.history import History, Tee
    from dmdl.checker import ScriptFileError, check_file, verdicts
    from dmdl.cli.display import make_observer
    from dmdl.errors import DmdlError
    from dmdl.io.log import open_log, run_record
    from dmdl.plants.sim import SimBackend

    if args.until is not None and not args.until > 0:
        print("dmdl run: error: --until must be > 0 seconds", file=sys.stderr)
        return EXIT_USAGE
    if not (args.noise >= 0 and args.noise < float("inf")):
        print("dmdl run: error: --noise must be a finite number >= 0", file=sys.stderr)
        return EXIT_USAGE
    # before anything moves: matplotlib is there and the picture can be written (the file
    # written is the one printed: `--plot run` writes run.png, as matplotlib's savefig does)
    plot_file: Path | None = None
    if args.plot is not None:
        from dmdl.cli.verify import checked_plot

        checked = checked_plot(args, "run")
        if isinstance(checked, int):
            return checked
        plot_file = checked
    animate_file: Path | None = None
    if args.animate is not None:
        # as --plot: the format, the tool it needs (ffmpeg for .mp4) and the place, before the run
        from dmdl.cli.verify import checked_animation

        checked_anim = checked_animation(args, "run")
        if isinstance(checked_anim, int):
            return checked_anim
        animate_file = checked_anim
    try:
        # a rig's command delay (one sample) is part of what the holds are verified on
        delay = max(device_capabilities(args.device).input_delay_samples, max(0, args.delay))
        # the checker's nominal simulation is skipped when a kept verdict of this exact script
        # and code already passed it (dmdl.checker.verdicts); everything else is checked again
        data = verdicts.read_script(args.script)
        run_key: dict[str, object] = {"command": "run", "delay": delay}
        proven = data is not None and any(
            (v := verdicts.lookup(data, str(args.script), k)) is not None and v.ok
            for k in (run_key, {"command": "check", "json": False, "delay": delay},
                      {"command": "check", "json": True, "delay": delay}))
        result = check_file(args.script, delay_samples=delay, simulate=not proven)
        if data is not None and not proven and not any(d.code == "internal-error" for d in result.diagnostics):
            verdicts.store(data, str(args.script), run_key,
                           verdicts.Verdict(bool(result.ok), "", "", EXIT_OK if result.ok else EXIT_INVALID))
    except ScriptFileError as exc:
        print(f"dmdl run: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if not result.ok:
        print(result.render(), file=sys.stderr)
        print(f"{args.script}: rejected by the checker; nothing was run", file=sys.stderr)
        return EXIT_INVALID
    plan = result.plan
    if plan is None:
        print(f"dmdl run: error: {args.script} has no `run` line: nothing to run", file=sys.stderr)
        return EXIT_USAGE
    plant = plan.plant
    if args.offset and args.device is None:
        print("dmdl run: error: --offset calibrates a rig's encoders: it needs --device", file=sys.stderr)
        return EXIT_USAGE
    try:
        from dmdl.cli.verify import simulation_conditions

        # --sample K: the start, plant and noise stream of `dmdl verify`'s sample K
        sim = simulation_conditions(args, plan)
    except DmdlError as exc:
        print(f"dmdl run: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    backend = None
    try:
        backend = open_backend(args.device, plan, baud=args.baud, offsets=args.offset,
                               **{"noise": args.noise, "seed": args.seed, **sim})
        kind = backend.capabilities.kind
        log = open_log(args.log, list(plant.state_names), list(plant.input_names), force=args.force,
                       **({"max_bytes": args.log_limit} if args.log_limit else {}),
                       run=lambda: run_record(plan, script=args.script, backend=kind))
    except DmdlError as exc:
        print(f"dmdl run: error: {exc}", file=sys.stderr)
        if backend is not None:
            backend.stop()  # a rig opened, then the log failed: DISARM (nothing was armed) and close
        return EXIT_USAGE
    view = None
    if args.view:  # the live view in the browser: it implies --realtime (docs/view.md)
        from dmdl.view.live import LiveView

        view = LiveView.open(plan, script=str(args.script), port=args.view_port, prog="dmdl run")
        if view is not None and not view.wait(args.view_wait):
            view.close()  # Ctrl-C while waiting for a page: nothing was run
            backend.stop()
            if log is not None:
                log.close()
            return EXIT_INTERRUPTED
    caps = backend.capabilities
    stream = sys.stderr if args.json else sys.stdout
    display = make_observer(stream, list(plant.state_names), plan.nominal_duration(), plan.u_max,
                            link=backend.link_stats if caps.link else None)
    history = History() if plot_file is not None or animate_file is not None else None
    observer = Tee(display, history) if history else display
    if view is not None:
        observer = Tee(observer, view.publisher)
    ex = Executor(plan, backend, log=log, observer=observer, until=args.until,
                  continuous=args.continuous, realtime=args.realtime or view is not None)

    def stop(*_: Any) -> None:
        ex.interrupt()  # at once while waiting; else when the sample in hand is answered and logged

    # Ctrl-C and SIGTERM stop safely, at a sample's boundary
    old_int, old_term = signal.signal(signal.SIGINT, stop), signal.signal(signal.SIGTERM, stop)
    res: RunResult | None = None
    try:
        res = ex.run()
    finally:
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
        close = getattr(display, "close", None)
        if close:
            close(res)  # the live display's last frame is the run's end (None: it did not end)
    assert res is not None
    if isinstance(backend, SimBackend):
        # which integrator simulated the run: "native" (compiled) or "python" (no C build, DMDL_NATIVE=0)
        res.extra["integrator"] = backend.integrator_kind
    if view is not None:
        res.extra["view"] = view.finish(res)  # frames sent and dropped; the page shows the end
    if log is not None:
        res.extra["log"] = {"path": str(args.log), "rows": log.rows, "bytes": log.bytes_written,
                            "truncated_at": log.truncated_at}
    code = {"completed": EXIT_OK, "cut": EXIT_CUT, "faulted": EXIT_FAULT, "aborted": EXIT_INTERRUPTED}[res.status]
    if plot_file is not None and history is not None:
        try:
            from dmdl.automaton.plot import plot_run

            plot_file = plot_run(history, plan, plot_file, res, force=args.force)
        except DmdlError as exc:
            print(f"dmdl run: error: {exc}", file=sys.stderr)
            plot_file = None
            if code == EXIT_OK:
                code = EXIT_USAGE
    if animate_file is not None and history is not None:
        try:
            from dmdl.automaton.animate import animate_run

            info = animate_run(history, plan, animate_file, res, force=args.force)
            animate_file = info.path
            res.extra["animation"] = {"path": str(info.path), "frames": info.frames, "bytes": info.bytes}
        except DmdlError as exc:
            print(f"dmdl run: error: {exc}", file=sys.stderr)
            animate_file = None
            if code == EXIT_OK:
                code = EXIT_USAGE
    if args.json:
        print(json.dumps(res.to_dict(), indent=2), file=json_out)
    else:
        print(_summary_text(res, plan), file=stream)
        if args.log:
            print(f"  log: {args.log}", file=stream)
        if plot_file is not None:
            print(f"  plot: {plot_file}", file=stream)
        if animate_file is not None:
            print(f"  animation: {animate_file}", file=stream)
    if log is not None and log.truncated_at is not None:
        print(f"dmdl run: warning: the log {args.log} reached its limit of {log.max_bytes:,} bytes at "
              f"t = {log.truncated_at:.3f} s; the rest of the run was not logged (--log-limit SIZE to change it)",
              file=sys.stderr)
    if view is not None:
        view.close(args.view_linger)  # the page stays up this long (Ctrl-C ends it; the code stays)
    return code
