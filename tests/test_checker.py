"""The semantic checker through the real ``dmdl check`` command line, and in-process.

* every script of ``scripts/invalid/`` carries its expectation on its first line,
  ``# expect: <code> at <line>:<col>: <message substring>`` (optionally followed by
  ``# expect-hint: <hint substring>``); the place was counted by hand from the source text, the
  physics ones re-derived by hand (the counter at x = 1/4 needs u = sin(pi/2) = 1; the thesis's
  up-up FLA gain of Section 5.5 leaves a pair near +0.47 +/- 4.0i on the model's (3.14), a
  value re-derived independently);
* every valid script of ``scripts/`` checks, with each atom use's source and target point
  agreeing with its declaration and the stationary-point rule (thesis Section 2.2, Fig. 2.3);
* unreadable inputs are usage errors (exit 2), odd bytes are located diagnostics, never a
  traceback; a property test mutates valid scripts and asks the same of ``check_bytes``.

The CLI runs as a subprocess (``python -m dmdl check``), all the runs of this module started
together on every core.  A subprocess costs about a second (numpy and scipy imports), so to keep
the suite near a minute the invalid scripts outside a sample that covers every stage of the
checker (``TEXT_SUBPROCESS_SAMPLE``, ``JSON_SUBPROCESS_SAMPLE``) go through the same CLI entry
point in-process (``dmdl.cli.main``, the same argparse and handler, stderr and exit code);
every valid script runs as a subprocess.  ``DMDL_TEST_ALL_SUBPROCESS=1`` runs every check of
every script as a subprocess (about two minutes on two busy cores).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dmdl.checker import CheckResult, check_bytes, check_file, check_source
from dmdl.cli import main as cli_main

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = ROOT / "scripts"
INVALID = sorted((SCRIPTS / "invalid").glob("*.chor"))
VALID = sorted(SCRIPTS.glob("*.chor"))
ALL_SUBPROCESS = os.environ.get("DMDL_TEST_ALL_SUBPROCESS") == "1"

#: the keys of every error object of ``dmdl check --json``: exactly these (the CLI's contract,
#: docs/language.md "Diagnostics"); each ``related`` note has RELATED_KEYS
JSON_KEYS = {"file", "line", "column", "end_line", "end_column", "code", "message", "hint", "severity", "related"}
RELATED_KEYS = {"file", "line", "column", "end_line", "end_column", "message"}

#: invalid scripts whose text form runs as a subprocess: each stage (syntax, bytes, plant, units,
#: points, designs, triggers, the string) and each rendering (hint, notes, Unicode)
TEXT_SUBPROCESS_SAMPLE = {
    "syntax_missing_with.chor", "syntax_unclosed_bracket.chor", "unicode_homoglyph.chor", "comment_only.chor",
    "unknown_plant.chor", "bad_bound_negative.chor", "wrong_dimension_rate.chor", "not_stationary.chor",
    "not_stabilisable.chor", "empty_region.chor", "bound_exceeded.chor", "unknown_name_trigger.chor",
    "chain_break.chor", "start_mismatch.chor", "repeat_not_closed.chor", "guard_wrong_point.chor",
    "recursive_choreography.chor", "never_ends.chor",
}
#: invalid scripts whose --json form also runs as a subprocess
JSON_SUBPROCESS_SAMPLE = {
    "syntax_missing_with.chor", "unknown_plant.chor", "not_stationary.chor", "not_stabilisable.chor",
    "chain_break.chor", "unicode_homoglyph.chor", "comment_only.chor",
}

EXPECT = re.compile(r"^# expect: (?P<code>[a-z0-9-]+) at (?P<line>\d+):(?P<col>\d+): (?P<msg>.+)$")
EXPECT_HINT = re.compile(r"^# expect-hint: (?P<hint>.+)$")


@dataclass(frozen=True)
class Expectation:
    code: str
    line: int
    column: int
    message: str
    hint: str | None


def expectation(path: Path) -> Expectation:
    lines = path.read_text(encoding="utf-8").splitlines()
    m = EXPECT.match(lines[0]) if lines else None
    assert m, f"{path.name}: the first line must be `# expect: <code> at <line>:<col>: <substring>`"
    hint = None
    for extra in lines[1:4]:
        h = EXPECT_HINT.match(extra)
        if h:
            hint = h.group("hint")
    return Expectation(m.group("code"), int(m.group("line")), int(m.group("col")), m.group("msg"), hint)


def rel(path: Path) -> str:
    """The path as given on the command line (run from the checkout's root)."""
    try:
        return str(path.relative_to(ROOT))
    except ValueError:
        return str(path)


def run_cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONIOENCODING": "utf-8", "NO_COLOR": "1"}
    return subprocess.run([sys.executable, "-m", "dmdl", "check", *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, encoding="utf-8", timeout=300)


@pytest.fixture(scope="module")
def cli_runs() -> dict[tuple[str, ...], subprocess.CompletedProcess[str]]:
    """Every subprocess run of this module, started together (they are import-bound)."""
    jobs: list[tuple[str, ...]] = []
    for p in INVALID:
        if ALL_SUBPROCESS or p.name in TEXT_SUBPROCESS_SAMPLE:
            jobs.append((rel(p),))
        if ALL_SUBPROCESS or p.name in JSON_SUBPROCESS_SAMPLE:
            jobs.append(("--json", rel(p)))
    for p in VALID:
        jobs.append(("--json", rel(p)))
        if ALL_SUBPROCESS:
            jobs.append((rel(p),))
    with ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 2)) as pool:
        done = list(pool.map(lambda a: run_cli(*a), jobs))
    return dict(zip(jobs, done))


@pytest.fixture(autouse=True)
def _at_root(monkeypatch: pytest.MonkeyPatch) -> None:
    """Script paths are given relative to the checkout, as a user at its root types them."""
    monkeypatch.chdir(ROOT)


def json_in_process(path: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, dict]:
    """``dmdl check --json PATH`` through the CLI's own entry point, in this process."""
    capsys.readouterr()
    rc = cli_main(["check", "--json", rel(path)])
    return rc, json.loads(capsys.readouterr().out)


def assert_error_objects(errors: list[dict], file: str) -> None:
    for e in errors:
        assert set(e) == JSON_KEYS, f"keys {sorted(e)}"
        assert e["file"] == file
        assert isinstance(e["code"], str) and re.fullmatch(r"[a-z0-9]+(-[a-z0-9]+)*", e["code"])
        assert isinstance(e["message"], str) and e["message"]
        assert e["hint"] is None or (isinstance(e["hint"], str) and e["hint"])
        assert e["severity"] in ("error", "warning")
        assert isinstance(e["related"], list)
        for r in e["related"]:
            assert set(r) == RELATED_KEYS and isinstance(r["message"], str) and r["message"], r
            assert isinstance(r["line"], int) and r["line"] >= 1 and isinstance(r["column"], int) and r["column"] >= 1
        for k in ("line", "column", "end_line", "end_column"):
            assert isinstance(e[k], int) and e[k] >= 1, (k, e)
        assert (e["end_line"], e["end_column"]) >= (e["line"], e["column"])


def find_expected(errors: list[dict], exp: Expectation) -> dict:
    hits = [e for e in errors if e["code"] == exp.code and (e["line"], e["column"]) == (exp.line, exp.column)
            and exp.message in e["message"]]
    assert hits, f"no {exp.code} at {exp.line}:{exp.column} with {exp.message!r}; got " + \
        "; ".join(f"{e['code']} at {e['line']}:{e['column']}: {e['message']}" for e in errors)
    if exp.hint is not None:
        assert any(exp.hint in (e["hint"] or "") for e in hits), [e["hint"] for e in hits]
    return hits[0]


# -- scripts/invalid: one script per error class ------------------------------------------------


def test_invalid_scripts_cover_the_error_classes() -> None:
    """The brief's list of classes, each with its script (more are welcome)."""
    codes = {expectation(p).code for p in INVALID}
    required = {
        "unknown-plant", "unknown-parameter", "unknown-state", "unknown-point", "unknown-atom",
        "unknown-controller", "wrong-controller", "duplicate-point", "duplicate-atom", "wrong-dimension",
        "bad-bound", "not-stationary", "not-stabilising", "empty-region", "chain-break",
        "start-mismatch", "repeat-not-closed", "guard-wrong-point", "roa-not-hold", "move-never-ends",
        "never-ends", "recursive-choreography", "zero-turns", "bad-duration", "no-plant",
        "unexpected-character",
        # soundness: the sampled loop, turns, what a controller serves, the nominal simulation
        "unstable-sampled", "cannot-turn", "bound-exceeded", "orbit-not-point", "run-outlasts-string",
        "fails-nominal",
    }
    assert required <= codes, sorted(required - codes)
    # unknown-parameter on the plant and on a controller; wrong-dimension of `for` and of `rate`
    kinds = {(expectation(p).code, expectation(p).message.split()[0]) for p in INVALID}
    assert ("unknown-parameter", "pendulum") in kinds and ("unknown-parameter", "lqr") in kinds
    dims = {expectation(p).message for p in INVALID if expectation(p).code == "wrong-dimension"}
    assert {"expected a time, got a frequency", "expected a frequency, got a time"} <= dims


def test_subprocess_samples_name_real_scripts() -> None:
    names = {p.name for p in INVALID}
    assert TEXT_SUBPROCESS_SAMPLE <= names and JSON_SUBPROCESS_SAMPLE <= names


@pytest.mark.parametrize("path", INVALID, ids=[p.stem for p in INVALID])
def test_invalid_script_text(path: Path, cli_runs: dict, capsys: pytest.CaptureFixture[str]) -> None:
    """Exit 1; ``file:line:col: error[code]: message``, the source line, a caret under the
    column, the hint where the checker gives one, and a count of the errors."""
    exp = expectation(path)
    _, doc = json_in_process(path, capsys)  # the hints to look for
    proc = cli_runs.get((rel(path),))
    if proc is not None:
        rc, err = proc.returncode, proc.stderr
        assert proc.stdout == ""
    else:
        rc = cli_main(["check", rel(path)])
        out, err = capsys.readouterr()
        assert out == ""
    assert rc == 1, err
    assert "Traceback" not in err
    want = find_expected(doc["errors"], exp)
    lines = err.splitlines()
    head = f"{rel(path)}:{exp.line}:{exp.column}: error[{exp.code}]: "
    starts = [i for i, s in enumerate(lines) if s.startswith(head) and want["message"] in s]
    assert starts, f"no line starting {head!r} in\n{err}"
    i = starts[0]
    src_line = path.read_text(encoding="utf-8").splitlines()[exp.line - 1].replace("\t", " ")
    assert lines[i + 1] == f" {exp.line} | {src_line}"
    caret = re.fullmatch(r" +\| ( *)(\^+)", lines[i + 2])
    assert caret, lines[i + 2]
    assert len(caret.group(1)) == exp.column - 1
    if want["hint"]:
        block = []
        for s in lines[i + 3:]:
            if re.match(r"\S+:\d+:\d+: error\[", s):
                break
            block.append(s)
        assert f"hint: {want['hint']}" in block
    n = len(doc["errors"])
    assert lines[-1] == f"{rel(path)}: {n} error{'s' if n != 1 else ''}"


@pytest.mark.parametrize("path", INVALID, ids=[p.stem for p in INVALID])
def test_invalid_script_json(path: Path, cli_runs: dict, capsys: pytest.CaptureFixture[str]) -> None:
    """``--json``: exit 1, ok false, the expected error, every error object well formed."""
    exp = expectation(path)
    rc, doc = json_in_process(path, capsys)
    sub = cli_runs.get(("--json", rel(path)))
    if sub is not None:
        assert sub.returncode == rc == 1
        assert sub.stderr == "" and json.loads(sub.stdout) == doc
    assert rc == 1
    assert doc["ok"] is False and doc["errors"]
    assert_error_objects(doc["errors"], rel(path))
    find_expected(doc["errors"], exp)


def test_not_stabilisable_pole_is_the_models(capsys: pytest.CaptureFixture[str]) -> None:
    """The pole the message names is an eigenvalue of A - B k on the model's own linearisation at
    up-up (computed here with numpy), near +0.47 +/- 4.0i (re-derived independently from (3.14)
    and the printed gain of thesis Section 5.5)."""
    from dmdl.plants import load

    _, doc = json_in_process(SCRIPTS / "invalid" / "not_stabilisable.chor", capsys)
    (err,) = [e for e in doc["errors"] if e["code"] == "not-stabilising"]
    m = re.search(r"pole at ([-+]?[\d.]+)([-+][\d.]+)j", err["message"])
    assert m, err["message"]
    reported = complex(float(m.group(1)), float(m.group(2)))
    plant = load("rotary_double_pendulum", u_max=50.0)
    A, B = plant.linearize(plant.equilibria["up_up"], np.zeros(1))
    k = np.array([[0.7, 2.18, 200, 79.2, -126, -27.4]])
    eig = np.linalg.eigvals(A - B @ k)
    worst = max(eig, key=lambda z: (z.real, z.imag))
    assert abs(reported - complex(worst.real, abs(worst.imag))) < 5e-3 * abs(worst)  # 3 digits printed
    assert 0.3 < worst.real < 0.7 and abs(abs(worst.imag) - 4.0) < 0.2  # re-derived: about +0.47 +/- 4.0i


# -- valid scripts --------------------------------------------------------------------------------

_DECL = [
    (re.compile(r"^atom\s+(\w+)\s*=\s*hold\s+(\w+)", re.M), lambda m: (m[2], m[2])),
    (re.compile(r"^atom\s+(\w+)\s*=\s*move\s+(\w+)\s*->\s*(\w+)", re.M), lambda m: (m[2], m[3])),
    (re.compile(r"^atom\s+(\w+)\s*=\s*turn\s+[^\n]*?\bat\s+(\w+)", re.M), lambda m: (m[2], m[2])),
    (re.compile(r"^atom\s+(\w+)\s*=\s*circle\s+(\w+)", re.M), lambda m: (m[2], m[2])),
]


def declared_points(text: str) -> dict[str, tuple[str, str] | None]:
    """Each atom's (source, target) read from its declaration; None for a context-free MDL atom."""
    out: dict[str, tuple[str, str] | None] = {m[1]: None for m in re.finditer(r"^atom\s+(\w+)", text, re.M)}
    for rx, points in _DECL:
        for m in rx.finditer(text):
            out[m[1]] = points(m)
    return out


def expand_run(text: str) -> list[str]:
    """The run line's atom names in order, ``repeat N (...)`` unrolled (scripts without
    choreographies only): an expansion written here, independent of the checker's."""
    code = "\n".join(s.split("#")[0] for s in text.splitlines())
    m = re.search(r"^run\s+(.*)$", code, re.M)
    assert m
    toks = re.findall(r"\d+(?:\.\d+)?|\w+|[(),]", m.group(1))

    def seq(i: int) -> tuple[list[str], int]:
        names: list[str] = []
        while i < len(toks) and toks[i] != ")":
            t = toks[i]
            if t == ",":
                i += 1
            elif t == "repeat":
                n = int(toks[i + 1])
                i += 2 + (toks[i + 2] == "times")
                assert toks[i] == "("
                body, i = seq(i + 1)
                names += body * n
                i += 1
            elif t == "for":
                i += 2 + (i + 2 < len(toks) and toks[i + 2] in ("s", "ms"))
            else:
                names.append(t)
                i += 1
        return names, i

    return seq(0)[0]


@pytest.mark.parametrize("path", VALID, ids=[p.stem for p in VALID])
def test_valid_script(path: Path, cli_runs: dict, capsys: pytest.CaptureFixture[str]) -> None:
    """Exit 0, ``ok: true``, and the atom uses: the run line's names in order, each use's source
    and target as declared, each beginning where the previous one ended (Section 2.2)."""
    proc = cli_runs[("--json", rel(path))]
    assert proc.returncode == 0, proc.stdout + proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["ok"] is True and doc["errors"] == []
    text_run = cli_runs.get((rel(path),))
    if text_run is not None:
        rc, out, err = text_run.returncode, text_run.stdout, text_run.stderr
    else:
        capsys.readouterr()
        rc = cli_main(["check", rel(path)])
        out, err = capsys.readouterr()
    assert rc == 0 and err == "" and out.startswith(f"ok: {rel(path)}: "), out + err
    text = path.read_text(encoding="utf-8")
    uses = doc["atoms"]
    assert [a["name"] for a in uses] == expand_run(text)
    assert [a["index"] for a in uses] == list(range(len(uses)))
    decl = declared_points(text)
    start = re.search(r"^\s*start at (\w+)", text, re.M)
    here = start[1] if start else uses[0]["source"]
    for a in uses:
        pts = decl[a["name"]]
        if pts is not None:
            assert (a["source"], a["target"]) == pts, a
        else:  # an MDL affine atom is context free: it neither needs nor leaves a point
            assert a["source"] == a["target"] == here, a
        assert a["source"] == here, f"{a['name']} begins at {a['source']}, the previous use ended at {here}"
        here = a["target"]


@pytest.mark.parametrize("name", ["turns.chor", "turns_bean.chor"])
def test_turns_wind_the_pendulum(name: str, cli_runs: dict) -> None:
    """A turn of n times adds n to the winding number of the pendulum's angle (2.5): 0 before the
    turn, n from it on; the point stays `down` (mod 2 pi)."""
    path = SCRIPTS / name
    n = int(re.search(r"\bturn\s+(\d+)\s+times", path.read_text(encoding="utf-8"))[1])
    assert n == 3
    doc = json.loads(cli_runs[("--json", rel(path))].stdout)
    kinds = [a["kind"] for a in doc["atoms"]]
    k = kinds.index("turn")
    assert all(a["winding"] == [0] for a in doc["atoms"][:k])
    assert all(a["winding"] == [n] for a in doc["atoms"][k:])
    assert {a["source"] for a in doc["atoms"]} == {"down"}


def test_winding_adds_over_uses() -> None:
    """Two uses of a 2-turn atom wind 4 (a choreography used twice)."""
    r = check_source(
        "plant pendulum\n"
        "atom spin = turn 2 times at down with dumbbell(w = 20)\n"
        "atom rest = hold down with lqr() for 1 s\n"
        "choreography c = rest, spin\n"
        "run c, c, rest\n", "w.chor")
    assert r.ok, r.render()
    assert [a["winding"] for a in r.atoms] == [[0], [2], [2], [4], [4]]


# -- every error in one pass ---------------------------------------------------------------------

THREE_ERRORS = """\
plant rotary_pendulum
  input |u| <= 20 rad/s^2
  rate 3 s
  start at down
point tilted = {theta2: pi / 3}
atom settle  = hold down with lqr() for 2 s
atom balance = hold up with lqr(Q = diag(1, 1, 100, 1)) for 5 s
run settle, balance
"""


def test_every_error_in_one_pass() -> None:
    """A unit error in the plant, a physics error in a point, a rule error in the string: three
    passes, three errors, each where it stands (rotary pendulum (3.16): at theta2 = pi/3 the
    link falls whatever the bounded arm does, since theta1ddot = u and gravity acts)."""
    r = check_source(THREE_ERRORS, "three.chor")
    assert not r.ok
    got = sorted((d.code, d.span.line, d.span.column) for d in r.diagnostics)
    assert got == sorted([("wrong-dimension", 3, 8), ("not-stationary", 5, 16), ("chain-break", 8, 13)])


def test_every_error_in_one_pass_cli(tmp_path: Path) -> None:
    path = tmp_path / "three.chor"
    path.write_text(THREE_ERRORS, encoding="utf-8")
    proc = run_cli(path)
    assert proc.returncode == 1
    heads = re.findall(r"^\S+?:(\d+):(\d+): error\[([a-z-]+)\]", proc.stderr, re.M)
    assert sorted(heads) == sorted([("3", "8", "wrong-dimension"), ("5", "16", "not-stationary"),
                                    ("8", "13", "chain-break")])
    assert proc.stderr.splitlines()[-1] == f"{path}: 3 errors"


# -- unreadable, binary, empty, odd Unicode ------------------------------------------------------


def _usage_error(proc: subprocess.CompletedProcess[str], what: str) -> None:
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    assert proc.stderr.startswith("dmdl check: error: cannot read") and what in proc.stderr, proc.stderr


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.chor"
    _usage_error(run_cli(path), "No such file")
    proc = run_cli("--json", path)
    assert proc.returncode == 2
    (err,) = json.loads(proc.stdout)["errors"]
    assert err["code"] == "unreadable-file" and set(err) == JSON_KEYS and str(path) in err["message"]


def test_directory(tmp_path: Path) -> None:
    d = tmp_path / "dir.chor"
    d.mkdir()
    _usage_error(run_cli(d), "it is a directory")


def test_path_through_a_file(tmp_path: Path) -> None:
    f = tmp_path / "plain"
    f.write_text("x")
    _usage_error(run_cli(f / "x.chor"), str(f / "x.chor"))


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root reads any file")
def test_unreadable_file(tmp_path: Path) -> None:
    f = tmp_path / "secret.chor"
    f.write_text("plant pendulum\n")
    f.chmod(0)
    try:
        _usage_error(run_cli(f), "ermission")
    finally:
        f.chmod(0o600)


def test_binary_file(tmp_path: Path) -> None:
    """A NUL byte is a located error (1:15 is the NUL after `plant pendulum`), exit 1."""
    f = tmp_path / "bin.chor"
    f.write_bytes(b"plant pendulum\x00\nrun x\n")
    proc = run_cli(f)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith(f"{f}:1:15: error[binary-file]: ")


@pytest.mark.parametrize("data, code, where", [
    (b"", "no-plant", (1, 1)),
    (b"\n\n   \n", "no-plant", (1, 1)),
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", "not-utf8", (1, 1)),
    (b"plant pendulum\n\xff\xfe atom", "not-utf8", (2, 1)),
    (bytes(range(256)), None, None),
])
def test_odd_bytes(data: bytes, code: str | None, where: tuple[int, int] | None,
                   tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "odd.chor"
    f.write_bytes(data)
    capsys.readouterr()
    assert cli_main(["check", "--json", str(f)]) == 1
    doc = json.loads(capsys.readouterr().out)
    assert_error_objects(doc["errors"], str(f))
    if code is not None:
        assert (doc["errors"][0]["code"], doc["errors"][0]["line"], doc["errors"][0]["column"]) == (code, *where)
    assert cli_main(["check", str(f)]) == 1
    assert "Traceback" not in capsys.readouterr().err


def test_unicode_comments_bom_and_crlf_are_fine() -> None:
    """A byte-order mark, CRLF line ends, tabs and any Unicode in comments do not matter."""
    text = ("\ufeff# 振り付け — café ✓\r\nplant\tpendulum\r\n  input |u| <= 100   # ½ ≤ ∞\r\n"
            "atom rest = hold down with lqr() for 1 s  # ünïcödé\r\nrun rest\r\n")
    r = check_bytes(text.encode("utf-8"), "u.chor")
    assert r.ok, r.render()
    assert [a["name"] for a in r.atoms] == ["rest"]


# -- the property: mutated scripts never raise -----------------------------------------------------

SOURCES = [p.read_bytes() for p in VALID]
TOKEN = re.compile(rb"\s+|[A-Za-z_][A-Za-z0-9_]*|\d+(?:\.\d*)?|[^\sA-Za-z0-9_]")


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    data = draw(st.sampled_from(SOURCES))
    for _ in range(draw(st.integers(1, 3))):
        how = draw(st.sampled_from(["del-token", "dup-token", "swap-tokens", "swap-lines", "del-line",
                                    "dup-line", "insert-bytes"]))
        if how.endswith("line") or how.endswith("lines"):
            parts = data.split(b"\n")
        else:
            parts = TOKEN.findall(data)
        if not parts:
            break
        i = draw(st.integers(0, len(parts) - 1))
        j = draw(st.integers(0, len(parts) - 1))
        if how.startswith("del"):
            del parts[i]
        elif how.startswith("dup"):
            parts.insert(i, parts[i])
        elif how.startswith("swap"):
            parts[i], parts[j] = parts[j], parts[i]
        else:
            parts.insert(i, draw(st.binary(min_size=1, max_size=6)))
        data = (b"\n" if how.endswith("line") or how.endswith("lines") else b"").join(parts)
    return data


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(mutated())
def test_mutated_scripts_never_raise(data: bytes) -> None:
    """``check_bytes`` returns a CheckResult for any bytes; an invalid result has located
    diagnostics (line, column >= 1) that render and serialise."""
    r = check_bytes(data, "m.chor")
    assert isinstance(r, CheckResult)
    assert r.ok == (not any(d.severity == "error" for d in r.diagnostics))
    if not r.ok:
        assert r.diagnostics
        for d in r.diagnostics:
            assert d.span.line >= 1 and d.span.column >= 1, d
            assert d.span.file == "m.chor"
    r.render()
    json.dumps(r.to_json())


# -- the automaton ---------------------------------------------------------------------------------


def test_automaton_modes() -> None:
    """The swing-up move is three modes (pump at the bottom passes, coast, brake: Lemma 4.2.1,
    Thm 4.2.1) between the two holds."""
    proc = run_cli("--automaton", "scripts/swingup.chor")
    assert proc.returncode == 0, proc.stderr
    modes = re.findall(r"^\s*mode (\S+)", proc.stdout, re.M)
    assert {"pump.pump", "pump.coast", "balance"} <= set(modes), proc.stdout
    assert modes.index("pump.pump") < modes.index("balance")


def test_automaton_dot(tmp_path: Path) -> None:
    out = tmp_path / "modes.dot"
    proc = run_cli("scripts/swingup.chor", "--dot", out)
    assert proc.returncode == 0, proc.stderr
    text = out.read_text(encoding="utf-8")
    assert text.startswith("// written by dmdl check --dot\ndigraph")  # dmdl's mark: see docs/safety.md
    assert "pump.pump" in text and text.rstrip().endswith("}")


# -- a long string ---------------------------------------------------------------------------------


def long_script(n: int = 10_000) -> str:
    """``n`` uses of two holds at the torus's origin, alternating, written out (no repeat)."""
    uses = ", ".join("a" if k % 2 == 0 else "b" for k in range(n))
    return ("plant torus\n"
            "atom a = hold origin with lqr() for 10 ms\n"
            "atom b = hold origin with lqr(Q = diag(2, 2)) for 10 ms\n"
            f"run {uses}\n")


def test_ten_thousand_uses() -> None:
    text = long_script()
    t0 = time.perf_counter()
    r = check_source(text, "long.chor")
    dt = time.perf_counter() - t0
    print(f"\n10,000 atom uses: parse and check in {dt:.3f} s")
    assert r.ok, r.render()[:2000]
    assert r.plan is not None and len(r.plan.atoms) == 10_000
    assert [a.name for a in r.plan.atoms[:4]] == ["a", "b", "a", "b"] and r.plan.atoms[-1].name == "b"
    assert dt < 30.0  # not a benchmark (bench/bench_check.py is): only a guard against blow-ups


# -- each error once, no follow-on errors (regressions of bugs found while writing these tests) ------


def _codes(text: str) -> list[tuple[str, int, int]]:
    return [(d.code, d.span.line, d.span.column) for d in check_source(text, "b.chor").diagnostics]


def test_error_in_first_run_item_reported_once() -> None:
    """Was: the run's first item, expanded twice (once to find the start), reported twice."""
    assert _codes("plant torus\natom east = affine(u = [1, 0]) for 1 s\nrun eest\n") == [("unknown-atom", 3, 5)]


def test_error_in_choreography_reported_once() -> None:
    """Was: a choreography's body, checked alone and again at each use, reported per check."""
    text = "plant torus\natom east = affine(u = [1, 0]) for 1 s\nchoreography walk = east, eest\nrun east, walk\n"
    assert _codes(text) == [("unknown-atom", 3, 27)]


def test_no_chain_break_after_an_atom_with_an_unknown_point() -> None:
    """Was: an atom with an unknown point was taken as context free, and the next atom got a
    chain-break against the plant's first equilibrium (`settle ends at up`)."""
    text = ("plant rotary_pendulum\n"
            "atom settle  = hold dwn with lqr() for 2 s\n"
            "atom pump    = move down -> up with swingup(h = 80 ms) until in roa(balance)\n"
            "atom balance = hold up with lqr(Q = diag(1, 1, 100, 1)) for 5 s\n"
            "run settle, pump, balance\n")
    assert _codes(text) == [("unknown-point", 2, 21)]


def test_rejected_point_is_not_also_unknown() -> None:
    """Was: a point rejected as not stationary was then an `unknown point` where used."""
    text = ("plant counter\n  input |u| <= 0.5\npoint quarter = {x: 0.25}\n"
            "atom keep = hold quarter with lqr() for 1 s\nrun keep\n")
    assert _codes(text) == [("not-stationary", 3, 17)]


def test_rejected_duration_does_not_also_say_never_ends() -> None:
    """Was: an atom's duration given but rejected still gave never-ends (`has no duration`)."""
    text = "plant rotary_pendulum\natom settle = hold down with lqr() for 2 Hz\nrun settle\n"
    assert _codes(text) == [("wrong-dimension", 2, 40)]



# -- known checker bugs (reported to the lead; strict: each flags when fixed) -------------------------


def test_rejected_run_duration_does_not_also_say_never_ends() -> None:
    text = "plant rotary_pendulum\natom h = hold down with lqr()\nrun h for -2 s\n"
    assert _codes(text) == [("bad-duration", 3, 7)]


def test_unknown_atom_does_not_hide_an_earlier_chain_break() -> None:
    """settle ends at down, balance begins at up: that break precedes the unknown `setle`."""
    text = ("plant rotary_pendulum\n  start at down\n"
            "atom settle  = hold down with lqr() for 2 s\n"
            "atom balance = hold up with lqr(Q = diag(1, 1, 100, 1)) for 5 s\n"
            "run settle, balance, setle\n")
    assert _codes(text) == [("chain-break", 5, 13), ("unknown-atom", 5, 22)]


def test_a_script_without_a_run_line_has_no_atom_string(tmp_path: Path) -> None:
    # declarations only (what `dmdl repl` loads): valid, with no atom uses; the choreographies
    # are checked on their own, and the last one checked must not leak into the result
    script = tmp_path / "norun.chor"
    script.write_text(
        "plant pendulum\n  input |u| <= 5\n  rate 50 Hz\npoint down = {x: 0}\n"
        "atom a = hold down with lqr(Q = diag(1, 1)) for 1 s\n"
        "atom b = hold down with lqr(Q = diag(2, 1)) for 1 s\n"
        "choreography c1 = a, b\nchoreography c2 = b\n", encoding="utf-8")
    res = check_file(script)
    assert res.ok and res.plan is None and res.atoms == [] and res.info["winding"] is None
    proc = subprocess.run([sys.executable, "-m", "dmdl", "check", str(script)], capture_output=True, text=True)
    assert proc.returncode == 0 and "no run line" in proc.stdout, proc.stdout + proc.stderr
