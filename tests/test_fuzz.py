"""``dmdl check`` never crashes: every input ends in ok or in located diagnostics, in bounded time.

(a) one test per class of input that once crashed, hung or ran out of memory (issue 15), through
the real CLI; (b) a seeded, time-bounded fuzz run in process over the generators of
bench/fuzz_check.py (the full campaign, 100,000 inputs, is that script, run by hand).  The
limits met here are in docs/language.md, "Limits".
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import ROOT, dmdl

LOCATED = re.compile(r"^(?P<file>[^\n]+?):(?P<line>\d+):(?P<col>\d+): error\[(?P<code>[a-z0-9-]+)\]: ", re.M)


def check(tmp_path: Path, text: str | bytes, *extra: str, name: str = "fuzz.chor",
          timeout: float = 120) -> subprocess.CompletedProcess:
    path = tmp_path / name
    if isinstance(text, str):
        path.write_text(text, encoding="utf-8")
    else:
        path.write_bytes(text)
    return dmdl("check", str(path), *extra, timeout=timeout)


def codes(proc: subprocess.CompletedProcess) -> list[tuple[int, int, str]]:
    """(line, column, code) of each located error on stderr."""
    return [(int(m["line"]), int(m["col"]), m["code"]) for m in LOCATED.finditer(proc.stderr)]


def assert_rejected(proc: subprocess.CompletedProcess, code: str, line: int | None = None,
                    col: int | None = None) -> None:
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "internal error" not in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    found = codes(proc)
    assert any(c == code and (line is None or ln == line) and (col is None or cl == col)
               for ln, cl, c in found), (code, line, col, proc.stderr[:3000])
    # each located error is followed by its source line with a caret (except for input that is
    # not shown: too-large, binary)
    if code not in ("too-large", "binary-file", "not-utf8"):
        assert re.search(r"^ +\d+ \| .*\n +\| +\^+", proc.stderr, re.M), proc.stderr[:3000]


def json_errors(proc: subprocess.CompletedProcess) -> list[dict]:
    out = json.loads(proc.stdout)  # the whole of stdout is one JSON document
    assert out["ok"] is False
    return out["errors"]


# -- (a) the reproducers ------------------------------------------------------------------------

@pytest.mark.parametrize("unit", ["ms^-400", "s/ms^400", "s^" + "9" * 4301, "s^13", "rad/s^-2"])
def test_unit_with_a_huge_exponent_is_bad_unit(tmp_path: Path, unit: str) -> None:
    proc = check(tmp_path, f"plant rotary_pendulum\n  input |u| <= 1 {unit}\n")
    if unit == "rad/s^-2":  # not a unit at all (the grammar has no negative exponent after /)
        assert proc.returncode == 1 and codes(proc), proc.stderr
        return
    assert_rejected(proc, "bad-unit", 2, 16)
    assert len(proc.stderr) < 3000  # the 4,301 digits are not echoed whole


def test_units_up_to_the_limit_are_fine(tmp_path: Path) -> None:
    # exponents of 12 (the limit), in a bound that still has the input's dimension, rad/s^2
    proc = check(tmp_path, "plant rotary_pendulum\n  input |u| <= 1e-30 rad*ms^10/ms^12\n  rate 1e-6 ms^-1\n")
    assert proc.returncode == 0, proc.stderr


def test_turn_count_that_overflows_is_bad_number(tmp_path: Path) -> None:
    text = "plant pendulum\natom t = turn 1e999 times at down with dumbbell()\nrun t\n"
    proc = check(tmp_path, text)
    assert_rejected(proc, "bad-number", 2, 15)
    proc = check(tmp_path, text.replace("1e999", "1e300"))
    assert_rejected(proc, "out-of-range", 2, 15)
    proc = check(tmp_path, text.replace("1e999", "2.5"))
    assert_rejected(proc, "not-integer", 2, 15)


def test_bare_literal_that_overflows_is_located(tmp_path: Path) -> None:
    proc = check(tmp_path, "plant rotary_double_pendulum\npoint p = {theta3: -1e309}\n")
    assert_rejected(proc, "bad-number", 2, 21)
    assert "expected finite entries" not in proc.stderr
    proc = check(tmp_path, "plant pendulum\npoint p = [" + "9" * 400 + ", 0]\n")
    assert_rejected(proc, "bad-number", 2, 12)


@pytest.mark.parametrize("k", [148, 149, 150, 151])
def test_odd_bracket_nesting_is_too_deep_or_fine(tmp_path: Path, k: int) -> None:
    proc = check(tmp_path, "plant pendulum\nrate " + "-" * k + "[[1]]\n")
    assert proc.returncode == 1, proc.stderr
    assert "internal error" not in proc.stderr, proc.stderr
    assert codes(proc), proc.stderr


def test_model_that_overflows_is_bad_plant_and_json_stays_json(tmp_path: Path) -> None:
    text = ("plant rotary_pendulum(m2l2 = -1e308)\npoint down = {theta2: pi}\n"
            "atom settle = hold down with lqr(Q = diag(1, 1, 10, 1)) for 2 s\nrun settle\n")
    proc = check(tmp_path, text)
    assert_rejected(proc, "bad-plant", 1, 1)
    proc = check(tmp_path, text, "--json")
    assert proc.returncode == 1
    errors = json_errors(proc)
    assert [e["code"] for e in errors] == ["bad-plant"] and errors[0]["line"] == 1


def test_weights_of_1e308_are_design_errors_and_json_stays_json(tmp_path: Path) -> None:
    text = ("plant rotary_pendulum\npoint down = {theta2: pi}\n"
            "atom a = hold down with lqr(Q = diag(1e308, 1e308, 1e308, 1e308)) for 2 s\n"
            "atom b = hold down with fla(Q = diag(1e308, 1e308, 1e308, 1e308)) for 2 s\n"
            "atom c = hold down with min_gain(sigma = -1e308) for 2 s\n"
            "run a, b, c\n")
    proc = check(tmp_path, text, "--json")
    assert proc.returncode == 1, proc.stderr
    errors = json_errors(proc)
    assert {e["line"] for e in errors} == {3, 4, 5}, errors
    assert all(e["code"] in ("design-failed", "not-stabilisable", "bad-parameter", "wrong-shape")
               for e in errors), errors
    assert "DLASCL" not in proc.stdout


def test_stdout_is_one_json_document_whatever_a_library_prints(tmp_path: Path) -> None:
    """A native library writing to fd 1 during the check (as LAPACK does) lands on stderr."""
    code = ("import os, sys\n"
            "import dmdl.checker.check as c\n"
            "real = c.check_bytes\n"
            "def noisy(*a, **k):\n"
            "    os.write(1, b' ** On entry to DLASCL parameter number  4 had an illegal value\\n')\n"
            "    return real(*a, **k)\n"
            "c.check_bytes = noisy\n"
            "from dmdl.cli import main\n"
            f"sys.exit(main(['check', {str(ROOT / 'scripts' / 'swingup.chor')!r}, '--json']))\n")
    # checked afresh: a kept verdict (dmdl.checker.verdicts) would answer without the patched check
    env = {**os.environ, "DMDL_NO_CACHE": "1"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT,
                          env=env)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["ok"] is True
    assert "DLASCL" in proc.stderr


def test_diag_of_15000_entries_is_too_many_entries(tmp_path: Path) -> None:
    text = ("plant rotary_pendulum\npoint down = {theta2: pi}\n"
            "atom a = hold down with lqr(Q = diag(" + ", ".join(["1"] * 15_000) + ")) for 1 s\nrun a\n")
    t0 = time.perf_counter()
    proc = check(tmp_path, text)
    assert time.perf_counter() - t0 < 60
    assert_rejected(proc, "too-many-entries", 3, 33)
    for value in ["[" + ", ".join(["1"] * 10_001) + "]", "eye(101)", "zeros(1000, 1000)",
                  "ones(1000, 1) * ones(1, 1000)"]:
        proc = check(tmp_path, f"plant pendulum\npoint p = {value}\n")
        assert_rejected(proc, "too-many-entries", 2, 11)


def test_ten_thousand_chain_breaks_are_capped_and_quick(tmp_path: Path) -> None:
    head = ("plant pendulum\natom a = hold down with lqr() for 1 s\natom b = hold up with lqr() for 1 s\n")
    text = head + "run " + ", ".join(["a", "b"] * 5_000) + "\n"
    t0 = time.perf_counter()
    proc = check(tmp_path, text)
    assert time.perf_counter() - t0 < 60
    assert_rejected(proc, "chain-break", 4)
    assert len(codes(proc)) == 50
    assert re.search(r"^\.\.\. and 9,?949 more diagnostics not shown$", proc.stderr, re.M), proc.stderr[-500:]
    assert proc.stderr.rstrip().endswith("9999 errors")
    # each excerpt of the 30,000-character run line is a window around its caret
    excerpts = re.findall(r"^ +4 \| (.*)$", proc.stderr, re.M)
    assert excerpts and all(len(x) <= 125 for x in excerpts)
    assert all(x.startswith("\u2026") or x.startswith("run a, b") for x in excerpts)
    proc = check(tmp_path, text, "--json")
    out = json.loads(proc.stdout)
    assert len(out["errors"]) == 50 and out["not_shown"] == 9949


def test_a_megabyte_of_chain_breaks_ends_in_time(tmp_path: Path) -> None:
    head = ("plant pendulum\natom a = hold down with lqr() for 1 s\natom b = hold up with lqr() for 1 s\n")
    text = (head + "run " + ", ".join(["a", "b"] * 300_000))[: (1 << 20) - 10] + "\n"
    text = text[: text.rfind(",")] + "\n"
    t0 = time.perf_counter()
    proc = check(tmp_path, text, timeout=120)
    assert time.perf_counter() - t0 < 90
    assert_rejected(proc, "chain-break")
    assert len(proc.stderr) < 100_000


def test_many_distinct_designs_are_bounded(tmp_path: Path) -> None:
    lines = ["plant torus"] + [f"atom a{i} = hold origin with lqr(Q = diag({i + 1}, 1)) for 1 s" for i in range(1500)]
    lines.append("run a0")
    t0 = time.perf_counter()
    proc = check(tmp_path, "\n".join(lines) + "\n")
    assert time.perf_counter() - t0 < 90
    assert_rejected(proc, "too-many-designs", 1002)
    # identical atoms are designed once: 1,500 of them are fine
    lines = ["plant torus"] + [f"atom a{i} = hold origin with lqr(Q = diag(2, 1)) for 1 s" for i in range(1500)]
    proc = check(tmp_path, "\n".join(lines + ["run " + ", ".join(f"a{i}" for i in range(1500))]) + "\n")
    assert proc.returncode == 0, proc.stderr[:2000]


def test_too_large_file_is_rejected_at_once(tmp_path: Path) -> None:
    text = "plant pendulum\n" + "# filler line\n" * 800_000  # 11 MB
    t0 = time.perf_counter()
    proc = check(tmp_path, text)
    assert time.perf_counter() - t0 < 30
    assert_rejected(proc, "too-large", 1, 1)
    assert len(proc.stderr) < 2000
    proc = check(tmp_path, text, "--json")
    errors = json_errors(proc)
    assert [e["code"] for e in errors] == ["too-large"]
    # exactly at the limit: read and checked (a comment-only script has no plant)
    at_limit = ("plant pendulum\n" + "#" * ((1 << 20) - 16)) + "\n"
    assert len(at_limit.encode()) == 1 << 20
    proc = check(tmp_path, at_limit)
    assert proc.returncode == 0, proc.stderr[:2000]


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="no /dev/zero")
def test_dev_zero_ends_at_once() -> None:
    t0 = time.perf_counter()
    proc = dmdl("check", "/dev/zero", timeout=60)
    assert time.perf_counter() - t0 < 30
    assert_rejected(proc, "too-large", 1, 1)


@pytest.mark.skipif(not Path("/dev/stdin").exists(), reason="no /dev/stdin")
def test_endless_stdin_ends_at_once() -> None:
    proc = subprocess.Popen([sys.executable, "-m", "dmdl", "check", "/dev/stdin"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
    assert proc.stdin is not None

    def feed() -> None:  # `yes | dmdl check /dev/stdin`
        try:
            while True:
                proc.stdin.write(b"y\n" * 4096)  # type: ignore[union-attr]
        except (BrokenPipeError, ValueError, OSError):
            pass

    writer = threading.Thread(target=feed, daemon=True)
    writer.start()
    timer = threading.Timer(60, proc.kill)  # a hang fails the test instead of blocking it
    timer.start()
    try:
        err = proc.stderr.read()  # type: ignore[union-attr]  # (stdin stays open and endless)
        rc = proc.wait(timeout=60)
    finally:
        timer.cancel()
        proc.kill()
    text = err.decode()
    assert rc == 1, text
    assert "error[too-large]" in text and "/dev/stdin:1:1:" in text


def test_long_names_and_messages_are_clipped(tmp_path: Path) -> None:
    proc = check(tmp_path, "plant " + "p" * 200_000 + "\n")
    assert_rejected(proc, "unknown-plant", 1, 7)
    assert len(proc.stderr) < 3000


# -- (b) a seeded, time-bounded fuzz run in process ------------------------------------------------

def _campaign():
    spec = importlib.util.spec_from_file_location("fuzz_check", ROOT / "bench" / "fuzz_check.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _Slow(BaseException):
    pass


@pytest.mark.slow
def test_seeded_fuzz_ends_in_ok_or_located_diagnostics() -> None:
    """A few thousand generated inputs (seed 15), each checked in process: never an exception,
    an internal error or an unlocated diagnostic, none slower than 20 s; at most ~50 s in all."""
    fz = _campaign()
    n, budget, per_input = 3000, 50.0, 20.0
    use_timer = hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()

    def on_alarm(signum, frame):
        raise _Slow()

    old = signal.signal(signal.SIGALRM, on_alarm) if use_timer else None
    failures: list[str] = []
    seen: dict[str, int] = {}
    done = 0
    t0 = time.perf_counter()
    try:
        for i, gen, data in fz.generate(15, n, max_bytes=20_000):
            if time.perf_counter() - t0 > budget:
                break
            if use_timer:
                signal.setitimer(signal.ITIMER_REAL, per_input)
            try:
                cls, detail = fz.classify(data)
            except _Slow:
                cls, detail = "timeout", f"over {per_input:g} s"
            finally:
                if use_timer:
                    signal.setitimer(signal.ITIMER_REAL, 0)
            done += 1
            seen[gen] = seen.get(gen, 0) + 1
            if cls not in ("ok", "diagnostics"):
                failures.append(f"#{i} ({gen}) {cls}: {detail}\n  input: {data[:300]!r}")
    finally:
        if use_timer:
            signal.signal(signal.SIGALRM, old)
    elapsed = time.perf_counter() - t0
    print(f"\nfuzz: {done} inputs in {elapsed:.1f} s: {seen}")
    assert not failures, "\n".join(failures[:10])
    assert done >= 500, f"only {done} inputs in {elapsed:.0f} s"
    assert len(seen) == len(fz.GENERATORS) or done < n
