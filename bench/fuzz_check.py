"""Fuzz campaign: ``dmdl check`` on many odd inputs must end in ok or located diagnostics.

Every input is checked in process (:func:`dmdl.checker.check_bytes`, what ``dmdl check`` runs),
in a pool of worker processes, each with a per-input time limit (``signal.setitimer``) and a
memory guard (``resource.setrlimit(RLIMIT_AS)``).  An input *fails* when the check raises, runs
out of time or memory, reports an ``internal-error``, or reports a diagnostic that is not
located (line and column >= 1, a code, a message) or does not render / serialise to JSON.

The inputs come from seeded generators (the same ones tests/test_fuzz.py runs, fewer of them):
mutations of ``scripts/*.chor`` (bytes, tokens, lines), random bytes, extreme numbers and unit
exponents, deep and odd bracket nesting, long lines and long strings of chain breaks, large
vectors and ``diag``, repeat bombs, inputs over the size limit.  The limits they meet are in
docs/language.md, "Limits".

    python bench/fuzz_check.py [-n 100000] [--seed 1] [--jobs 2] [--timeout 30] [--memory-mb 3000]
                               [--save DIR]

The summary: how many inputs, how many ended ok / in diagnostics, the failures by class (with
the first few examples, saved under ``--save`` to reproduce with ``dmdl check FILE``), the
slowest inputs, and the peak memory of a worker.
"""

from __future__ import annotations

__all__ = ["GENERATORS", "generate", "classify", "main"]

import argparse
import json
import os
import random
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted((ROOT / "scripts").glob("*.chor")) + sorted((ROOT / "scripts" / "invalid").glob("*.chor"))
_CORPUS: list[bytes] = [p.read_bytes() for p in SCRIPTS]

#: a little more than the input limit (dmdl.parser.core.MAX_SCRIPT_BYTES, 1 MiB)
_OVER_LIMIT = (1 << 20) + 10

# ---------------------------------------------------------------------------- pieces

EXTREME_NUMBERS = [
    "1e309", "-1e309", "1e308", "-1e308", "1.7976931348623157e308", "1e-400", "4.9e-324", "0", "-0",
    "0.0", "1e999", "9" * 400, "9" * 5000, "." + "0" * 400 + "1", "1e+308", "1e-308", "2^1024",
    "10^400", "(-8)^0.5", "1/0", "0/0", "1e308*10", "-1e308-1e308", "exp(1000)", "log(0)", "sqrt(-1)",
    "1e154*1e155", "123456789012345678901234567890", "1.5", "-2.5", "1e5", "1000000000",
]
UNITS = ["s", "ms", "Hz", "rad", "deg", "rad/s", "rad/s^2", "deg/ms^3"]
EXPONENTS = ["400", "-400", "12", "-12", "13", "-13", "0", "-0", "1", "99", "9" * 50, "9" * 4301, "000012"]
TOKENS = [
    "plant", "point", "orbit", "atom", "hold", "move", "turn", "circle", "with", "for", "until", "after",
    "and", "or", "not", "crosses", "upward", "in", "roa", "near", "within", "repeat", "run",
    "choreography", "times", "->", "=", "==", "!=", "<=", ">=", "|u|", "|", ",", "(", ")", "[", "]", "{",
    "}", ":", "^", "*", "/", "+", "-", "pi", "diag(", "eye(", "zeros(", "ones(", "abs(", "sqrt(", "lqr()",
    "swingup()", "dumbbell()", "bean()", "circling()", "energy", "t", "u", "theta1", "theta2", "up",
    "down", "x", "#", "\n", "\t", " ", "\u00a0", "\u2212", "\u03b8", "\r\n", "\x0c", "\x07", "\x00",
]
PLANTS = ["pendulum", "rotary_pendulum", "rotary_double_pendulum", "cart_pendulum", "torus"]


def _num(rng: random.Random) -> str:
    if rng.random() < 0.6:
        return rng.choice(EXTREME_NUMBERS)
    return repr(rng.uniform(-1e3, 1e3)) if rng.random() < 0.5 else str(rng.randint(-10, 10))


def _unit(rng: random.Random) -> str:
    base = rng.choice(["s", "ms", "Hz", "rad", "deg"])
    e = rng.choice(EXPONENTS)
    if rng.random() < 0.5:
        return f"{base}^{e}"
    return f"{base}/{rng.choice(['s', 'ms'])}^{e.lstrip('-')}"


# ---------------------------------------------------------------------------- generators
# each takes a seeded Random and returns the bytes of one input (at most a little over 1 MiB)

def g_mutate_bytes(rng: random.Random) -> bytes:
    """A corpus script with a few bytes deleted, replaced, inserted or duplicated."""
    data = bytearray(rng.choice(_CORPUS))
    for _ in range(rng.randint(1, 8)):
        if not data:
            break
        i = rng.randrange(len(data))
        r = rng.random()
        if r < 0.3:
            del data[i:i + rng.randint(1, 20)]
        elif r < 0.55:
            data[i] = rng.randrange(256) if rng.random() < 0.3 else rng.choice(b"()[]{},:=<>|-+*/^.0123456789e \n")
        elif r < 0.8:
            data[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 4)))
        else:
            j = min(len(data), i + rng.randint(1, 200))
            data[i:i] = data[i:j] * rng.randint(1, 5)
    return bytes(data)


def g_mutate_tokens(rng: random.Random) -> bytes:
    """A corpus script with tokens, numbers or units inserted at random places."""
    text = rng.choice(_CORPUS).decode("utf-8", "replace")
    for _ in range(rng.randint(1, 10)):
        i = rng.randrange(len(text) + 1)
        r = rng.random()
        tok = rng.choice(TOKENS) if r < 0.5 else (_num(rng) if r < 0.8 else f"{_num(rng)} {_unit(rng)}")
        text = text[:i] + " " + tok + " " + text[i:]
    return text.encode("utf-8", "surrogatepass")


def g_mutate_lines(rng: random.Random) -> bytes:
    """Lines of corpus scripts shuffled, dropped, duplicated and spliced together."""
    lines: list[bytes] = []
    for _ in range(rng.randint(1, 3)):
        lines += rng.choice(_CORPUS).splitlines()
    rng.shuffle(lines) if rng.random() < 0.3 else None
    out = [ln for ln in lines if rng.random() > 0.15]
    for _ in range(rng.randint(0, 5)):
        if out:
            out.insert(rng.randrange(len(out)), rng.choice(out))
    return b"\n".join(out) + b"\n"


def g_numbers(rng: random.Random) -> bytes:
    """Extreme numbers in every place a number goes: parameters, bounds, points, weights."""
    n = _num
    u = _unit
    plant = rng.choice(PLANTS)
    return (f"plant {plant}({rng.choice(['m2l2', 'L1', 'g', 'm', 'l', 'c'])} = {n(rng)})\n"
            f"  input |u| <= {n(rng)} {u(rng) if rng.random() < 0.5 else 'rad/s^2'}\n"
            f"  rate {n(rng)} Hz\n"
            f"  start at {{theta2: {n(rng)}}}\n"
            f"point p = {{theta2: {n(rng)}, theta1: {n(rng)}, theta3: {n(rng)}, x: {n(rng)}}}\n"
            f"point q = [{n(rng)}, {n(rng)}, {n(rng)}, {n(rng)}]\n"
            f"atom a = hold {rng.choice(['p', 'q', 'up', 'down'])} with lqr(Q = diag({n(rng)}, {n(rng)}, "
            f"{n(rng)}, {n(rng)}), R = {n(rng)}) for {n(rng)} {u(rng) if rng.random() < 0.3 else 's'}\n"
            f"atom b = hold down with {rng.choice(['fla', 'min_gain', 'thesis_riccati', 'lqr'])}("
            f"{rng.choice(['sigma', 'eps', 'Q', 'k'])} = {n(rng)}) until t > {n(rng)}\n"
            f"atom c = turn {n(rng)} times at down with {rng.choice(['dumbbell', 'bean'])}(w = {n(rng)})\n"
            f"atom d = move down -> up with swingup(h = {n(rng)} ms, delta = {n(rng)}) until near up within {n(rng)}\n"
            f"run {rng.choice(['a', 'b', 'c', 'd'])}, repeat {n(rng)} (a) for {n(rng)} s\n").encode()


def g_units(rng: random.Random) -> bytes:
    """Units with huge, negative or long exponents."""
    lines = [f"plant {rng.choice(PLANTS)}", f"  input |u| <= 1 {_unit(rng)}", f"  rate 60 {_unit(rng)}",
             "point p = {theta2: pi}", f"atom a = hold p with lqr() for {_num(rng)} {_unit(rng)}", "run a"]
    return "\n".join(lines).encode()


def g_random_bytes(rng: random.Random) -> bytes:
    """Random bytes, printable text, or a plant line followed by either."""
    size = rng.choice([0, 1, 10, 100, 1000, 10_000])
    r = rng.random()
    if r < 0.3:
        body = bytes(rng.randrange(256) for _ in range(size))
    elif r < 0.7:
        body = "".join(rng.choice("abcdefghijklmnopqrstuvwxyz0123456789 \n()[]{},:=<>|-+*/^.#")
                       for _ in range(size)).encode()
    else:
        body = "".join(chr(rng.choice([rng.randrange(32, 127), rng.randrange(0x80, 0x800), rng.randrange(0x800, 0xD800)]))
                       for _ in range(size)).encode()
    return (b"plant pendulum\n" + body) if rng.random() < 0.5 else body


def g_nesting(rng: random.Random) -> bytes:
    """Deep and odd nesting: brackets, unary minus, powers, not, repeat; balanced or not."""
    depth = rng.choice([10, 100, 140, 148, 149, 150, 151, 152, 160, 300, 1000, 5000, 50_000])
    opens = rng.choice(["(", "[", "[(", "([", "-", "2^", "-(", "[[", "abs(", "diag("])
    close = "".join({"(": ")", "[": "]"}.get(ch, "") for ch in reversed(opens))
    k = max(depth // max(len(opens), 1), 1)
    inner = rng.choice(["1", "[[1]]", "pi", "1 s", "[1, 2]"])
    balanced = rng.random() < 0.6
    expr = opens * k + inner + (close * k if balanced else close * rng.randrange(k + 1))
    place = rng.random()
    if place < 0.3:
        text = f"plant pendulum\n  rate {expr}\n"
    elif place < 0.5:
        text = f"plant pendulum\npoint p = {{x: {expr}}}\n"
    elif place < 0.65:
        text = f"plant pendulum\natom a = hold down with lqr(Q = {expr})\nrun a\n"
    elif place < 0.8:
        text = ("plant pendulum\natom a = hold down with lqr() until " + "not " * k + "(" * rng.randrange(k)
                + "x > 1" + ")" * rng.randrange(k) + "\nrun a\n")
    else:
        text = "plant pendulum\natom a = hold down with lqr() for 1 s\nrun " + "repeat 2 (" * k + "a" + ")" * k + "\n"
    return text.encode()


def g_long(rng: random.Random) -> bytes:
    """Long lines and long strings: chain breaks, long names, many atoms, many errors."""
    n = rng.choice([100, 1000, 10_000, 50_000, 200_000])
    head = "plant pendulum\natom a = hold down with lqr() for 1 s\natom b = hold up with lqr() for 1 s\n"
    r = rng.random()
    if r < 0.3:
        text = head + "run " + ", ".join(["a", "b"] * (n // 2)) + "\n"
    elif r < 0.45:
        text = head + "run " + "x" * (n * 5) + "\n"
    elif r < 0.6:
        text = head + "".join(f"atom x{i} = hold up with lqr(Q = diag({i + 1}, 1)) for 1 s\n"
                              for i in range(min(n, 20_000))) + "run a, x0\n"
    elif r < 0.7:
        text = head + "".join(f"point p{i} = {{x: {i}}}\n" for i in range(min(n, 30_000)))
    elif r < 0.8:
        text = head + "".join(f"atom e{i} = hold nowhere{i} with nothing()\n" for i in range(min(n, 20_000)))
    elif r < 0.9:
        text = head + "run a, " + "b, " * (n // 4) + "\n" + "#" * n + "\n"
    else:
        text = head + "run " + "a " * n + "\n"
    return text.encode()[:_OVER_LIMIT]


def g_values(rng: random.Random) -> bytes:
    """Large values: long vectors, big diag/eye/zeros, ragged and nested matrices, products."""
    n = rng.choice([10, 101, 1000, 10_001, 15_000, 100_000])
    r = rng.random()
    if r < 0.25:
        v = "diag(" + ", ".join("1" for _ in range(n)) + ")"
    elif r < 0.45:
        v = "[" + ", ".join("1" for _ in range(n)) + "]"
    elif r < 0.6:
        m = max(int(n ** 0.5), 1)
        v = "[" + ", ".join("[" + ", ".join("1" for _ in range(m)) + "]" for _ in range(m)) + "]"
    elif r < 0.75:
        v = f"{rng.choice(['eye', 'zeros', 'ones'])}({rng.choice([1, 100, 101, 1000, 1001, 1e9, 1e309, -1, 0.5])})"
    elif r < 0.9:
        v = " * ".join([f"ones({rng.choice([1, 100, 1000])}, {rng.choice([1, 100, 1000])})"] * rng.randint(2, 6))
    else:
        v = "zeros(" + str(rng.choice([100, 1000])) + ", " + str(rng.choice([100, 1000])) + ") + 1"
    return (f"plant rotary_pendulum\npoint p = {v}\natom a = hold down with lqr(Q = {v}) for 1 s\n"
            f"run a\n").encode()


def g_bombs(rng: random.Random) -> bytes:
    """Repeat bombs, choreography fan-out and recursion."""
    k = rng.choice([2, 10, 1000, 10 ** 6, 10 ** 12])
    d = rng.choice([1, 3, 6, 20])
    head = "plant pendulum\natom a = hold down with lqr() for 1 ms\n"
    if rng.random() < 0.5:
        return (head + "run " + f"repeat {k} (" * d + "a" + ")" * d + "\n").encode()
    lines = [head, "choreography c0 = a, a\n"]
    for i in range(1, d + 1):
        lines.append(f"choreography c{i} = " + ", ".join([f"c{i - 1}"] * min(k, 50)) + "\n")
    lines.append(f"run c{d}" + (f", c{d}" if rng.random() < 0.5 else "") + "\n")
    return "".join(lines).encode()


def g_too_large(rng: random.Random) -> bytes:
    """Just over the size limit: text, or NUL bytes (/dev/zero)."""
    if rng.random() < 0.5:
        return b"\0" * _OVER_LIMIT
    return (b"plant pendulum\n" + b"# filler\n" * (_OVER_LIMIT // 9 + 1))[:_OVER_LIMIT]


#: (name, weight, generator): the campaign's mix
GENERATORS: list[tuple[str, float, Callable[[random.Random], bytes]]] = [
    ("mutate-bytes", 0.25, g_mutate_bytes),
    ("mutate-tokens", 0.20, g_mutate_tokens),
    ("mutate-lines", 0.10, g_mutate_lines),
    ("numbers", 0.12, g_numbers),
    ("units", 0.05, g_units),
    ("random-bytes", 0.08, g_random_bytes),
    ("nesting", 0.08, g_nesting),
    ("values", 0.05, g_values),
    ("bombs", 0.04, g_bombs),
    ("long", 0.025, g_long),
    ("too-large", 0.005, g_too_large),
]


def generate(seed: int, n: int, *, max_bytes: int | None = None) -> Iterator[tuple[int, str, bytes]]:
    """``n`` inputs as (index, generator name, bytes), the same for the same seed; inputs longer
    than ``max_bytes`` (if given) are cut to it (the quick test keeps them small)."""
    names = [g[0] for g in GENERATORS]
    weights = [g[1] for g in GENERATORS]
    fns = {g[0]: g[2] for g in GENERATORS}
    for i in range(n):
        rng = random.Random(f"{seed}:{i}")  # each input from its own seed: reproducible alone
        name = rng.choices(names, weights)[0]
        data = fns[name](rng)
        if max_bytes is not None and len(data) > max_bytes:
            data = data[:max_bytes]
        yield i, name, data


# ---------------------------------------------------------------------------- checking

def classify(data: bytes, filename: str = "fuzz.chor") -> tuple[str, str]:
    """Check ``data`` in process: ("ok" | "diagnostics", first code) or (failure class, detail).

    Failure classes: ``exception`` (the check raised), ``internal-error`` (the checker's own
    net caught a bug), ``unlocated`` (a diagnostic without a line, column, code or message),
    ``render`` (rendering or JSON failed)."""
    from dmdl.checker import check_bytes

    try:
        result = check_bytes(data, filename)
    except Exception as exc:  # noqa: BLE001 - what the campaign is looking for
        return "exception", f"{type(exc).__name__}: {str(exc)[:200]}"
    if result.ok:
        return "ok", ""
    if not result.diagnostics:
        return "unlocated", "rejected without a diagnostic"
    for d in result.diagnostics:
        if d.code == "internal-error":
            return "internal-error", d.message[:200]
        s = d.span
        if not (s.line >= 1 and s.column >= 1 and d.code and d.message and s.file == filename):
            return "unlocated", f"{d.code} at {s.line}:{s.column}: {d.message[:100]}"
    try:
        text = result.render()
        json.dumps(result.to_json())
    except Exception as exc:  # noqa: BLE001
        return "render", f"{type(exc).__name__}: {exc}"
    if len(text) > 200_000:
        return "render", f"the rendered diagnostics are {len(text):,} characters"
    return "diagnostics", result.diagnostics[0].code


class _Timeout(BaseException):
    """Raised in a worker by the per-input timer (a BaseException: no `except Exception` eats it)."""


def _on_alarm(signum: int, frame: Any) -> None:
    raise _Timeout()


def _worker_init(memory_mb: int) -> None:
    import resource
    import signal

    signal.signal(signal.SIGALRM, _on_alarm)
    if memory_mb > 0:
        limit = memory_mb * 1024 * 1024
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    from dmdl.checker import check_source

    check_source("plant pendulum\n")  # the parser's tables and the imports, outside any timing


def _run_one(job: tuple[int, str, bytes, float]) -> tuple[int, str, str, str, float, int]:
    import resource
    import signal

    i, gen, data, timeout = job
    t0 = time.perf_counter()
    signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        cls, detail = classify(data)
    except _Timeout:
        cls, detail = "timeout", f"over {timeout:g} s"
    except MemoryError:
        cls, detail = "memory", "MemoryError"
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
    dt = time.perf_counter() - t0
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return i, gen, cls, detail, dt, rss_kb


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-n", type=int, default=100_000, help="number of inputs (default 100,000)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes")
    ap.add_argument("--timeout", type=float, default=30.0, help="seconds per input (default 30)")
    ap.add_argument("--memory-mb", type=int, default=3000, help="address-space limit per worker (MB)")
    ap.add_argument("--save", type=Path, default=None, help="save failing and slowest inputs here")
    ap.add_argument("--progress", type=int, default=5000, help="print progress every N inputs")
    args = ap.parse_args(argv)

    import multiprocessing as mp

    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core per worker; less address space
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    t_start = time.perf_counter()
    inputs: dict[int, bytes] = {}
    counts: Counter[str] = Counter()
    by_gen: Counter[tuple[str, str]] = Counter()
    failures: dict[str, list[tuple[int, str, str]]] = {}
    slowest: list[tuple[float, int, str, str]] = []
    peak_kb = 0
    total_bytes = 0

    def jobs() -> Iterator[tuple[int, str, bytes, float]]:
        nonlocal total_bytes
        for i, gen, data in generate(args.seed, args.n):
            total_bytes += len(data)
            inputs[i] = data
            yield i, gen, data, args.timeout

    ctx = mp.get_context("fork" if sys.platform != "win32" else "spawn")
    with ctx.Pool(args.jobs, initializer=_worker_init, initargs=(args.memory_mb,), maxtasksperchild=2000) as pool:
        for k, (i, gen, cls, detail, dt, rss_kb) in enumerate(pool.imap_unordered(_run_one, jobs(), chunksize=8), 1):
            data = inputs.pop(i)
            counts[cls] += 1
            by_gen[(gen, cls)] += 1
            peak_kb = max(peak_kb, rss_kb)
            if cls not in ("ok", "diagnostics"):
                failures.setdefault(cls, []).append((i, gen, detail))
                if args.save is not None:
                    args.save.mkdir(parents=True, exist_ok=True)
                    (args.save / f"{cls}-{i}.chor").write_bytes(data)
            slowest.append((dt, i, gen, detail or cls))
            slowest.sort(reverse=True)
            if len(slowest) > 5:
                slowest.pop()
            if args.save is not None and any(s[1] == i for s in slowest):
                args.save.mkdir(parents=True, exist_ok=True)
                (args.save / f"slow-{i}.chor").write_bytes(data)
            if args.progress and k % args.progress == 0:
                print(f"  {k:,} / {args.n:,} inputs, {time.perf_counter() - t_start:.0f} s, "
                      f"failures {sum(len(v) for v in failures.values())}", flush=True)

    wall = time.perf_counter() - t_start
    n_fail = sum(len(v) for v in failures.values())
    print(f"fuzz campaign: {args.n:,} inputs (seed {args.seed}, {total_bytes / 1e6:.1f} MB in all), "
          f"{args.jobs} workers, {wall:.0f} s wall")
    print(f"  ok: {counts['ok']:,}   located diagnostics: {counts['diagnostics']:,}   failures: {n_fail:,}")
    for cls, items in sorted(failures.items()):
        print(f"  {cls}: {len(items):,}")
        for i, gen, detail in items[:5]:
            print(f"    #{i} ({gen}): {detail}")
    print("  by generator (ok / diagnostics / failures):")
    for gen, _, _ in GENERATORS:
        ok, dg = by_gen[(gen, "ok")], by_gen[(gen, "diagnostics")]
        fl = sum(v for (g, c), v in by_gen.items() if g == gen and c not in ("ok", "diagnostics"))
        print(f"    {gen:14s} {ok:7,} / {dg:7,} / {fl:5,}")
    print("  slowest inputs:")
    for dt, i, gen, what in slowest:
        print(f"    {dt:7.2f} s  #{i} ({gen}): {what}")
    print(f"  peak memory of a worker (max RSS): {peak_kb / 1024:.0f} MB")
    return 1 if n_fail else 0


if __name__ == "__main__":
    sys.exit(main())
