"""``dmdl identify LOG``: the link's natural frequency and damping, fitted to a logged free swing."""

from __future__ import annotations

__all__ = ["add_parser", "run", "identify_log", "plant_line"]

import argparse
import json
import math
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from dmdl.cli import EXIT_OK, EXIT_USAGE, positive_number

PLANT = "rotary_pendulum"

HELP = """\
Fit the rotary pendulum's link to a free swing that `dmdl run --log` recorded (the arm still,
u = 0, the link released from about 0.5 rad: scripts/identify.chor; docs/identify.md): its
natural frequency w0 = sqrt(m2l2 g / I2) and its viscous damping c (theta2ddot = ... - c
theta2dot), by nonlinear least squares of the model's own swing against the logged angle, with
1-sigma uncertainties from the fit's Jacobian.  Printed: w0 and c with their uncertainties, the
residual RMS, the periods fitted, and the `plant rotary_pendulum(...)` line with I2 = m2l2 g /
w0^2 (m2l2 and L1 kept: from --m2l2/--l1, else the log's run record, else the catalogue) to
paste into a script.  The model has no damping parameter: c is reported, not put in the line.

examples:
  dmdl run scripts/identify.chor --log swing.jsonl
  dmdl identify swing.jsonl                       the fit and the plant line
  dmdl identify swing.jsonl --plant-line-only     only the line, to paste into a script
  dmdl identify swing.jsonl --json                the fit as JSON
  dmdl identify swing.jsonl --m2l2 0.112          with the link's static moment as weighed

Rejected, with the reason (exit 2): a file that is not a dmdl log, a log of another plant, and a
log that is not a free swing (the arm driven or moved, the link over the top, too few periods).

exit codes: 0 fitted, 2 usage error or a log that cannot be fitted.
"""


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("identify", help="fit a link's natural frequency and damping from a logged free swing",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", type=Path, help="a log of dmdl run --log (.csv or .jsonl) of a free swing")
    p.add_argument("--json", action="store_true", help="print the fit as JSON on stdout")
    p.add_argument("--plant-line-only", action="store_true",
                   help="print only the `plant rotary_pendulum(...)` line")
    p.add_argument("--m2l2", type=positive_number, metavar="KGM",
                   help="the link's static moment m2l2 (kg m) kept in the plant line (default: the log's "
                        "script, else the catalogue's)")
    p.add_argument("--l1", type=positive_number, metavar="M",
                   help="the arm's length L1 (m) put in the plant line (default: the log's script, else the "
                        "catalogue's)")
    p.set_defaults(handler=run)
    return p


def _number(v: float) -> str:
    """A parameter as the script would say it: up to 6 significant digits, no exponent."""
    s = f"{v:.6g}"
    if "e" in s:
        s = f"{v:.12f}".rstrip("0").rstrip(".")
    return s


def plant_line(params: Mapping[str, float], *, i2_decimals: int) -> str:
    """``plant rotary_pendulum(L1 = ..., m2l2 = ..., I2 = ...)``, with ``g`` when not the
    catalogue's; ``I2`` with ``i2_decimals`` decimals (what its uncertainty justifies)."""
    from dmdl.plants.rotary import RotaryPendulum

    parts = []
    g = params.get("g", RotaryPendulum.defaults["g"])
    if g != RotaryPendulum.defaults["g"]:
        parts.append(f"g = {_number(g)}")
    parts.append(f"L1 = {_number(params['L1'])}")
    parts.append(f"m2l2 = {_number(params['m2l2'])}")
    parts.append(f"I2 = {params['I2']:.{i2_decimals}f}")
    return f"plant {PLANT}({', '.join(parts)})"


def identify_log(path: Path, *, m2l2: float | None = None, l1: float | None = None) -> dict[str, Any]:
    """Read the log at ``path``, fit its free swing, and return the report (the ``--json``
    document).  Raises :class:`~dmdl.errors.DmdlError` (a bad log, not a free swing)."""
    from dmdl.control.identify import IdentifyError, fit_free_swing, free_swing, significant_decimals
    from dmdl.errors import DmdlError
    from dmdl.io.logread import infer_plant, plant_candidates, read_log
    from dmdl.plants import load
    from dmdl.plants.rotary import RotaryPendulum

    log = read_log(path)
    warnings: list[str] = []
    recorded = log.meta.get("plant")
    if isinstance(recorded, str) and recorded:
        if recorded != PLANT:
            raise IdentifyError(f"{path} is a log of {recorded}, not of {PLANT}: dmdl identify fits the rotary "
                                "pendulum's link (record a free swing with scripts/identify.chor)")
    elif PLANT not in plant_candidates(log.state_names, log.input_names):
        name, _ = infer_plant(log)
        what = f"of {name}" if name else f"with the columns {', '.join(log.input_names + log.state_names)}"
        raise IdentifyError(f"{path} is a log {what}, not of {PLANT} (states theta1, theta1_dot, theta2, "
                            "theta2_dot; input u): dmdl identify fits the rotary pendulum's link")
    if log.n == 0:
        raise IdentifyError(f"{path}: the log has no samples")
    if log.truncated:
        warnings.append(f"{path} is cut short (its run was killed, or it reached its size limit): fitting its "
                        f"{log.n} samples")
    # the script's plant, as the log records it: its vertical link names the angle to fit
    raw = log.meta.get("params")
    logged: dict[str, Any] = raw if isinstance(raw, dict) else {}
    try:
        scripted = load(PLANT, **{k: float(v) for k, v in logged.items()
                                  if k in RotaryPendulum.defaults and isinstance(v, (int, float))})
    except DmdlError:
        scripted = load(PLANT)
    script_link = scripted.vertical_link()  # None: the script's link does not hang down (m2l2 <= 0)
    link = script_link or load(PLANT).vertical_link()
    if link is None:
        raise IdentifyError(f"{PLANT} has no vertical link that hangs down")
    angle, arm = scripted.state_names[link.angle], scripted.state_names[0]
    try:
        swing = free_swing(log.t, log.column(angle), theta1=log.column(arm), u=log.u)
        fit = fit_free_swing(swing)
    except IdentifyError as exc:
        raise IdentifyError(f"{path}: not a free swing that can be fitted: {exc}") from None

    # what the plant line keeps: the options, else the log's script, else the catalogue
    params: dict[str, float] = {}
    source: dict[str, str] = {}
    for key, given in (("g", None), ("L1", l1), ("m2l2", m2l2)):
        if given is not None:
            params[key], source[key] = float(given), "option"
        elif isinstance(logged.get(key), (int, float)):
            params[key], source[key] = float(logged[key]), "log"
        else:
            params[key], source[key] = float(RotaryPendulum.defaults[key]), "catalogue"
    if params["m2l2"] <= 0:
        raise IdentifyError(f"m2l2 = {params['m2l2']:g} kg m: a link that hangs down has m2l2 > 0 (give --m2l2)")
    i2, i2_sigma = fit.inertia(params["m2l2"], params["g"])
    params["I2"] = i2
    mu2, mu2_sigma = fit.mu2(params["m2l2"], params["g"])
    decimals = significant_decimals(i2, i2_sigma)
    line = plant_line(params, i2_decimals=decimals)
    logged_i2 = logged.get("I2") if isinstance(logged.get("I2"), (int, float)) else None

    if fit.periods < 10:
        warnings.append(f"only {fit.periods:.1f} periods fitted: record 10 or more for a tight fit")
    if abs(fit.rho1) > 0.5 and fit.rms > 1e-5:
        warnings.append(f"the residuals are correlated (lag-1 autocorrelation {fit.rho1:.2f}): the uncertainties "
                        "assume independent errors and are too small; unmodelled friction, a moving arm or a "
                        "disturbed swing?")
    return {
        "log": str(path),
        "plant": PLANT,
        "samples": fit.n,
        "skipped": {"before": swing.skipped_before, "after": swing.skipped_after},
        "t0_s": swing.t0,
        "duration_s": fit.duration,
        "periods": fit.periods,
        "amplitude_rad": fit.amplitude,
        "w0": {"value": fit.w0, "sigma": fit.w0_sigma, "unit": "rad/s"},
        "f0": {"value": fit.f0_hz, "sigma": fit.w0_sigma / (2 * math.pi), "unit": "Hz"},
        "damping": {"value": fit.c, "sigma": fit.c_sigma, "unit": "1/s"},
        "zeta": {"value": fit.zeta, "sigma": fit.zeta_sigma},
        "mu2": {"value": mu2, "sigma": mu2_sigma, "unit": "N m s"},
        "offset": {"value": fit.offset, "sigma": fit.offset_sigma, "unit": "rad"},
        "initial_state": {"theta2": math.pi + fit.offset + fit.phi0, "theta2_dot": fit.v0},
        "residual_rms_rad": fit.rms,
        "residual_lag1_autocorrelation": fit.rho1,
        "linear_estimate": {"w0": fit.start.w0, "damping": fit.start.c, "period_s": fit.start.period},
        "params": params,
        "params_sigma": {"I2": i2_sigma},
        "params_source": {**source, "I2": "fit"},
        "logged_I2": logged_i2,
        "logged_w0": math.sqrt(script_link.w0sq) if logged and script_link is not None else None,
        "plant_line": line,
        "warnings": warnings,
    }


def _text(rep: dict[str, Any]) -> str:
    from dmdl.control.identify import format_uncertain
    from dmdl.errors import plural

    def unc(key: str) -> str:
        return format_uncertain(rep[key]["value"], rep[key]["sigma"])

    p, src = rep["params"], rep["params_source"]
    where = {"log": "the log's script", "option": "given", "catalogue": "the catalogue's; the log records none"}
    skipped = rep["skipped"]
    left = ""
    if skipped["before"] or skipped["after"]:
        left = (f"; left out: {plural(skipped['before'], 'sample')} before the release, "
                f"{skipped['after']} after the swing")
    i2 = format_uncertain(p["I2"], rep["params_sigma"]["I2"])
    was = f" (the log's script: {_number(rep['logged_I2'])})" if rep["logged_I2"] is not None else ""
    lines = [
        f"identify: {rep['log']}: free swing of {rep['duration_s']:.2f} s from t = {rep['t0_s']:.3f} s "
        f"({rep['samples']} samples{left}), {rep['periods']:.1f} periods, amplitude {rep['amplitude_rad']:.3f} rad",
        f"  natural frequency  w0 = {unc('w0')} rad/s  (f0 = {unc('f0')} Hz)",
        f"  damping            c = {unc('damping')} 1/s  (zeta = {unc('zeta')}; mu2 = c I2 = {unc('mu2')} N m s)",
        f"  sensor offset      d = {unc('offset')} rad  (the hanging link reads theta2 = pi + d)",
        f"  residual RMS {rep['residual_rms_rad']:.3g} rad, lag-1 autocorrelation "
        f"{rep['residual_lag1_autocorrelation']:.2f}",
        f"  I2 = m2l2 g / w0^2 = {i2} kg m^2{was}, with m2l2 = {_number(p['m2l2'])} kg m "
        f"({where[src['m2l2']]})",
        rep["plant_line"],
        f"note: {PLANT} has no damping parameter: the damping above is not in the plant line",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from dmdl.errors import DmdlError

    try:
        rep = identify_log(args.log, m2l2=args.m2l2, l1=args.l1)
    except DmdlError as exc:
        print(f"dmdl identify: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if not args.json:
        for w in rep["warnings"]:
            print(f"dmdl identify: warning: {w}", file=sys.stderr)
    if args.plant_line_only:
        print(rep["plant_line"])
    elif args.json:
        print(json.dumps(rep, indent=2))
    else:
        print(_text(rep))
    return EXIT_OK
