"""How fast the REPL's prompt answers while the plant runs: ``:where`` round trips at 200 Hz.

Runs ``dmdl repl`` on a pseudo-terminal (pexpect, as a user at a terminal) on a 200 Hz variant of
scripts/swingup.chor, starts ``pump, balance`` and then sends ``:where`` ``--queries`` times,
timing each from the keystrokes to the end of the answer's line.  At the end ``:state`` gives
the control loop's own timing (samples started more than one period late, the worst lateness).

    python bench/bench_repl.py [--queries 50] [--rate 200]

Prints median, p99 and max of the round trips (ms) and the control loop's figures.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pexpect

ROOT = Path(__file__).resolve().parents[1]
ANSWER = re.compile(r"(running|holding|safe) [^\r\n]*\(t = [0-9.]+ s[^\r\n]*\r?\n")


def variant(rate: float, where: Path) -> Path:
    """scripts/swingup.chor with its rate replaced."""
    text = (ROOT / "scripts" / "swingup.chor").read_text()
    text, n = re.subn(r"rate\s+60\s*Hz", f"rate {rate:g} Hz", text)
    assert n == 1, "scripts/swingup.chor no longer says `rate 60 Hz`"
    path = where / f"swingup_{rate:g}hz.chor"
    path.write_text(text)
    return path


def measure(script: Path, queries: int, home: Path) -> tuple[list[float], str]:
    env = dict(os.environ, XDG_DATA_HOME=str(home), TERM="dumb", PYTHONUNBUFFERED="1")
    child = pexpect.spawn(sys.executable, ["-m", "dmdl", "repl", str(script)], cwd=str(ROOT), env=env,
                          encoding="utf-8", timeout=30, dimensions=(50, 250))
    child.delaybeforesend = None  # pexpect's default 50 ms pause before each send would be timed too
    try:
        child.expect_exact("dmdl> ")
        child.sendline(":state")
        child.expect(r"timing: [^\r\n]*\r?\n")
        print(f"before the fragment: {child.after.strip()}")
        child.expect_exact("dmdl> ")
        child.sendline("pump, balance")
        child.expect(r"(queued|running) pump, balance")
        child.expect_exact("dmdl> ")
        child.sendline(":state")
        child.expect(r"timing: [^\r\n]*\r?\n")
        print(f"after checking it: {child.after.strip()}")
        child.expect_exact("dmdl> ")
        times = []
        for _ in range(queries):
            t0 = time.perf_counter()
            child.sendline(":where")
            child.expect(ANSWER)
            times.append(time.perf_counter() - t0)
            child.expect_exact("dmdl> ")
            time.sleep(0.05)
        child.sendline(":state")
        child.expect(r"timing: [^\r\n]*\r?\n")
        timing = child.after.strip()
        child.sendline(":quit")
        child.expect(pexpect.EOF, timeout=30)
    finally:
        child.close(force=True)
    return times, timing


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--queries", type=int, default=50)
    ap.add_argument("--rate", type=float, default=200.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        script = variant(args.rate, Path(tmp))
        times, timing = measure(script, args.queries, Path(tmp))
    ms = np.array(times) * 1e3
    print(f":where round trip at {args.rate:g} Hz over {len(ms)} queries: median {statistics.median(ms):.1f} ms, "
          f"p99 {np.percentile(ms, 99):.1f} ms, max {ms.max():.1f} ms")
    print(f"control loop: {timing}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
