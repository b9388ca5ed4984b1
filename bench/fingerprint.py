"""A fingerprint of every result dmdl computes for the scripts in scripts/, at full precision.

For each script (and each one in scripts/invalid/) it records the checker's JSON result (every
diagnostic, with the numbers it quotes), a digest of each designed controller (every float and
array it holds, as ``repr``) and, for a runnable script, the simulated run: every transition
(from, to, guard, j, the sample it happened at, ``t`` and ``t_located`` unrounded) and the final
state.  Two fingerprints compare bitwise: a change that moves any last digit shows.

    python bench/fingerprint.py record /tmp/fingerprint_before.json
    python bench/fingerprint.py compare /tmp/fingerprint_before.json [AFTER.json]

``compare`` without AFTER records afresh and compares; it names every key that differs and, for
numbers, by how much (absolute and in units of the last place).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def _digest(obj: Any, depth: int = 0, seen: set[int] | None = None) -> Any:
    """The numbers an object holds, as reprs: floats, ints, arrays, and those of its attributes."""
    import numpy as np

    seen = set() if seen is None else seen
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, (int, float, np.floating, np.integer)):
        return repr(float(obj)) if isinstance(obj, (float, np.floating)) else int(obj)
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "fc":
            return [repr(v) for v in obj.ravel().tolist()] + [list(obj.shape)]
        return repr(obj.tolist())
    if depth > 3 or id(obj) in seen or callable(obj) and not hasattr(obj, "__dict__"):
        return None
    seen.add(id(obj))
    if isinstance(obj, (list, tuple)):
        return [_digest(v, depth + 1, seen) for v in obj]
    if isinstance(obj, dict):
        return {str(k): _digest(v, depth + 1, seen) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    attrs = getattr(obj, "__dict__", None)
    if attrs is None:
        return None
    # the plant is the same object everywhere: its numbers are recorded once, not per controller
    return {k: _digest(v, depth + 1, seen) for k, v in sorted(attrs.items())
            if not k.startswith("__") and k != "plant"}


def _drop_timings(obj: Any) -> Any:
    """Without the wall-clock ``seconds`` a certificate records of its own computation."""
    if isinstance(obj, dict):
        return {k: _drop_timings(v) for k, v in obj.items() if k != "seconds"}
    if isinstance(obj, list):
        return [_drop_timings(v) for v in obj]
    return obj


def fingerprint_script(path: Path) -> dict[str, Any]:
    from dmdl.automaton.executor import Executor
    from dmdl.checker import check_file
    from dmdl.plants.sim import SimBackend

    res = check_file(path)
    out: dict[str, Any] = {"check": _drop_timings(json.loads(json.dumps(res.to_json(), default=repr)))}
    plan = res.plan
    if not res.ok or plan is None:
        return out
    out["controllers"] = _drop_timings({f"{i}:{a.name}": _digest(a.make_controller())
                                        for i, a in enumerate(plan.atoms)})
    raw: list[dict[str, Any]] = []
    orig = Executor._jump

    def jump(self, t, src, dst, guard, x, t_located=None):  # the unrounded times
        raw.append({"j": self.j + 1, "from": src, "to": dst, "guard": guard, "sample": round(t * plan.rate_hz),
                    "t": repr(float(t)), "t_located": None if t_located is None else repr(float(t_located)),
                    "x": [repr(float(v)) for v in x]})
        return orig(self, t, src, dst, guard, x, t_located)

    Executor._jump = jump  # type: ignore[method-assign]
    try:
        backend = SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max)
        run = Executor(plan, backend).run()
    finally:
        Executor._jump = orig  # type: ignore[method-assign]
    out["run"] = {"status": run.status, "samples": run.samples, "integrator": backend.integrator_kind,
                  "duration_s": repr(float(run.duration_s)), "max_abs_u": repr(float(run.max_abs_u)),
                  "atoms": run.atoms, "fault": json.loads(json.dumps(run.fault, default=repr)),
                  "transitions": raw, "final_state": {k: repr(float(v)) for k, v in run.final_state.items()}}
    return out


def record() -> dict[str, Any]:
    import os

    os.chdir(ROOT)  # relative paths: diagnostics name the file, wherever the tree is
    scripts = sorted(Path("scripts").glob("*.chor")) + sorted(Path("scripts", "invalid").glob("*.chor"))
    return {str(p): fingerprint_script(p) for p in scripts}


def _ulps(a: float, b: float) -> float:
    if a == b:
        return 0.0
    return abs(a - b) / math.ulp(max(abs(a), abs(b)))


def compare(before: Any, after: Any, key: str = "") -> list[str]:
    """Every difference between two fingerprints, one line each."""
    if isinstance(before, dict) and isinstance(after, dict):
        lines = [f"{key}.{k}: only before" for k in before.keys() - after.keys()]
        lines += [f"{key}.{k}: only after" for k in after.keys() - before.keys()]
        for k in before.keys() & after.keys():
            lines += compare(before[k], after[k], f"{key}.{k}")
        return lines
    if isinstance(before, list) and isinstance(after, list):
        if len(before) != len(after):
            return [f"{key}: {len(before)} items before, {len(after)} after"]
        lines = []
        for i, (b, a) in enumerate(zip(before, after)):
            lines += compare(b, a, f"{key}[{i}]")
        return lines
    if before == after:
        return []
    try:
        fb, fa = float(before), float(after)
        return [f"{key}: {before} -> {after} (|d| = {abs(fa - fb):.3g}, {_ulps(fa, fb):.0f} ulp)"]
    except (TypeError, ValueError):
        return [f"{key}: {before!r} -> {after!r}"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("out", type=Path)
    c = sub.add_parser("compare")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path, nargs="?")
    for p in (r, c):
        p.add_argument("--brentq-port", action="store_true",
                       help="locate guards with dmdl.automaton.guards.brentq instead of scipy's (an A/B test)")
    args = ap.parse_args(argv)
    if args.brentq_port:
        import dmdl.automaton.executor as executor
        from dmdl.automaton.guards import brentq

        executor.brentq = brentq  # type: ignore[attr-defined]
    if args.cmd == "record":
        fp = record()
        args.out.write_text(json.dumps(fp, indent=1, sort_keys=True))
        runs = sum(1 for v in fp.values() if "run" in v)
        print(f"recorded {len(fp)} scripts ({runs} runs) to {args.out}")
        return 0
    before = json.loads(args.before.read_text())
    after = json.loads(args.after.read_text()) if args.after else json.loads(json.dumps(record()))
    diffs = compare(before, after)
    for line in sorted(diffs):
        print(line)
    print("identical" if not diffs else f"{len(diffs)} differences")
    return 0 if not diffs else 1


if __name__ == "__main__":
    sys.exit(main())
