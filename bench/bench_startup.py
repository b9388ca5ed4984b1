"""Benchmark: how long the ``dmdl`` commands take from the shell, against Python's own start-up.

Runs side by side, interleaved, ``--repeat`` rounds of:

    python -c pass
    python -c "import numpy"
    dmdl --help
    dmdl check scripts/swingup.chor
    dmdl run scripts/swingup.chor --json

and reports each command's median wall time, in seconds and as a ratio to ``import numpy``
(what any numeric Python program pays), with the targets of issue 11.  One more row, not a
reference of the targets, imports numpy with one OpenBLAS thread, as dmdl's CLI does: on a
loaded machine the default thread pool's start makes ``import numpy`` itself slow, and the
ratios flatter dmdl; compare with that row before trusting them.  The targets:

    dmdl --help  <=  python -c pass + 50 ms
    dmdl check   <=  1.5 x import numpy
    dmdl run     <=  2 x import numpy

Two settings, reported apart:

- warm (the targets apply to it): dmdl's private cache (``$XDG_CACHE_HOME/dmdl``: the parser's
  table, the certified regions) filled by one run before the timing, as it is for a user from
  the second run of a script on; it lives in a temporary ``XDG_CACHE_HOME``, so the user's own
  cache is neither used nor touched;
- cold: a fresh, empty cache directory for every single run (a first run ever), which also
  shows what the cache saves.

Each command runs as the user types it, ``python -m dmdl`` with this interpreter.  Python's
bytecode cache is on for the children even where the environment says
``PYTHONDONTWRITEBYTECODE=1`` (as here): an installed package has its ``.pyc`` files, and
compiling dmdl's sources afresh in every run would measure the compiler, not dmdl.

    python bench/bench_startup.py [--repeat 11]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = "scripts/swingup.chor"

COMMANDS: dict[str, list[str]] = {
    "python -c pass": [sys.executable, "-c", "pass"],
    "python -c 'import numpy'": [sys.executable, "-c", "import numpy"],
    # numpy with the one OpenBLAS thread that dmdl's CLI asks for: the reference is not given
    # that, but on a loaded machine its thread pool's start is what makes it slow
    "  the same, OPENBLAS_NUM_THREADS=1": [sys.executable, "-c",
                                          "import os; os.environ['OPENBLAS_NUM_THREADS'] = '1'; import numpy"],
    "dmdl --help": [sys.executable, "-m", "dmdl", "--help"],
    f"dmdl check {SCRIPT}": [sys.executable, "-m", "dmdl", "check", SCRIPT],
    f"dmdl run {SCRIPT} --json": [sys.executable, "-m", "dmdl", "run", SCRIPT, "--json"],
}
PASS, NUMPY, _NUMPY1, HELP, CHECK, RUN = COMMANDS


def _env(cache: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONDONTWRITEBYTECODE", "DMDL_NO_CACHE", "DMDL_PARSER_CACHE")}
    env["XDG_CACHE_HOME"] = cache
    return env


def _time(cmd: list[str], env: dict[str, str]) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.decode()[-2000:]}")
    return elapsed


def measure(repeat: int, cold: bool, scratch: Path) -> dict[str, float]:
    """The median wall time of each command over ``repeat`` interleaved rounds."""
    warm_cache = scratch / "warm"
    warm_cache.mkdir(mode=0o700, exist_ok=True)
    times: dict[str, list[float]] = {name: [] for name in COMMANDS}
    for name, cmd in COMMANDS.items():  # fill the warm cache and the bytecode cache
        _time(cmd, _env(str(warm_cache)))
    for i in range(repeat):
        names = list(COMMANDS) if i % 2 == 0 else list(reversed(COMMANDS))  # no order bias
        for name in names:
            if cold:
                cache = Path(tempfile.mkdtemp(prefix="cold-", dir=scratch))
                cache.chmod(0o700)
                times[name].append(_time(COMMANDS[name], _env(str(cache))))
                shutil.rmtree(cache, ignore_errors=True)
            else:
                times[name].append(_time(COMMANDS[name], _env(str(warm_cache))))
    return {name: statistics.median(ts) for name, ts in times.items()}


def report(title: str, med: dict[str, float], targets: bool) -> bool:
    base = med[NUMPY]
    print(f"\n{title}")
    print(f"  {'command':<44} {'median s':>9} {'/ numpy':>8}")
    for name, t in med.items():
        print(f"  {name:<44} {t:9.3f} {t / base:8.2f}")
    if not targets:
        return True
    checks = [
        ("dmdl --help <= python -c pass + 50 ms", med[HELP] <= med[PASS] + 0.050,
         f"{(med[HELP] - med[PASS]) * 1e3:+.0f} ms"),
        ("dmdl check <= 1.5 x import numpy", med[CHECK] <= 1.5 * base, f"{med[CHECK] / base:.2f}x"),
        ("dmdl run --json <= 2 x import numpy", med[RUN] <= 2.0 * base, f"{med[RUN] / base:.2f}x"),
    ]
    for text, ok, got in checks:
        print(f"  target {text:<40} {got:>8}  {'pass' if ok else 'FAIL'}")
    return all(ok for _, ok, _ in checks)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=11, help="interleaved rounds (default 11)")
    ap.add_argument("--no-cold", action="store_true", help="skip the cold-cache rounds")
    args = ap.parse_args(argv)
    blas = {k: os.environ[k] for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS") if k in os.environ}
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} cores, median of {args.repeat} interleaved "
          f"rounds; BLAS threads from the environment: {blas or 'not set'}")
    with tempfile.TemporaryDirectory(prefix="dmdl-bench-startup-") as tmp:
        scratch = Path(tmp)
        ok = report("warm (private cache filled; the targets apply here)", measure(args.repeat, False, scratch), True)
        if not args.no_cold:
            report("cold (an empty private cache for every run)", measure(args.repeat, True, scratch), False)
    print("\nall targets met" if ok else "\nsome targets NOT met")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
