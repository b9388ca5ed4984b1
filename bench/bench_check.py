"""Benchmark: parse and check a run line of 10,000 atom uses, written out (no ``repeat``).

The string alternates two holds at the same stationary point (the torus's ``origin``, or the
pendulum's ``down`` with ``--plant pendulum``), so every use satisfies the stationary-point rule
(thesis Section 2.2) and the checker walks all of them.  Parse time (text to AST,
:func:`dmdl.parser.parse`) and check time (AST to plan, :func:`dmdl.checker.check_script`:
names, designs, the rule, the plan) are measured separately; the figure is the median of
``--repeat`` runs after one warm-up (Lark's tables and the imports are not part of it).
Target: each under 1 s.

    python bench/bench_check.py [--uses 10000] [--repeat 5] [--plant torus|pendulum]
"""

from __future__ import annotations

__all__ = ["long_script", "measure", "main"]

import argparse
import statistics
import sys
import time

from dmdl.checker import check_script
from dmdl.parser import parse

TARGET_S = 1.0

_PLANTS = {
    "torus": ("origin", "lqr()", "lqr(Q = diag(2, 2))"),
    "pendulum": ("down", "lqr(Q = diag(10, 1))", "lqr(Q = diag(1, 1))"),
}


def long_script(n: int = 10_000, plant: str = "torus") -> str:
    """A script whose run line is ``a, b, a, b, ...``: ``n`` uses of two holds at one point."""
    point, ca, cb = _PLANTS[plant]
    uses = ", ".join("a" if k % 2 == 0 else "b" for k in range(n))
    return (f"plant {plant}\n"
            f"atom a = hold {point} with {ca} for 10 ms\n"
            f"atom b = hold {point} with {cb} for 10 ms\n"
            f"run {uses}\n")


def measure(text: str, repeat: int = 5) -> tuple[float, float, int]:
    """Median parse and check times (s) over ``repeat`` runs, and the number of planned uses."""
    script = parse(text, "bench.chor")  # warm-up: grammar tables, imports, caches
    check_script(script)
    t_parse, t_check = [], []
    n_uses = 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        script = parse(text, "bench.chor")
        t1 = time.perf_counter()
        result = check_script(script)
        t2 = time.perf_counter()
        if not result.ok or result.plan is None:
            raise SystemExit("the benchmark script does not check:\n" + result.render()[:2000])
        n_uses = len(result.plan.atoms)
        t_parse.append(t1 - t0)
        t_check.append(t2 - t1)
    return statistics.median(t_parse), statistics.median(t_check), n_uses


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--uses", type=int, default=10_000, help="atom uses in the run line (default 10000)")
    ap.add_argument("--repeat", type=int, default=5, help="runs to take the median of (default 5)")
    ap.add_argument("--plant", choices=sorted(_PLANTS), default="torus")
    args = ap.parse_args(argv)
    if args.uses < 1 or args.repeat < 1:
        ap.error("--uses and --repeat must be >= 1")
    text = long_script(args.uses, args.plant)
    tp, tc, n = measure(text, args.repeat)
    print(f"{args.plant}: {n} atom uses, {len(text):,} characters; median of {args.repeat}")
    for what, t in (("parse", tp), ("check", tc), ("total", tp + tc)):
        verdict = "" if what == "total" else ("  (target < 1 s: met)" if t < TARGET_S else "  (target < 1 s: MISSED)")
        print(f"  {what:5s} {t * 1000:8.1f} ms{verdict}")
    return 0 if tp < TARGET_S and tc < TARGET_S else 1


if __name__ == "__main__":
    sys.exit(main())
