"""Small defects a new user met (issue 10, item 4), each driven through the real CLI:

1. ``dmdl check --dot``: labels use DOT's own line-break escape (backslash-n), not a doubled one;
2. the live display of ``dmdl run`` ends on the run's final frame (time, j, state), not on the
   last throttled one;
3. ``--plot``: the path printed is the file written (``noext`` writes ``noext.png``, as
   matplotlib's savefig does), and a plot that cannot be written (no matplotlib, no such
   directory, an unknown format) is a usage error before anything runs; the same for ``:plot``;
4. a binary file is one located diagnostic at its first bad byte, shown escaped, and no raw
   control byte reaches the terminal;
5. counts are singular for one ("1 atom use");
6. ``dmdl check --json`` diagnostics have the documented ``severity`` and ``related`` keys.
"""

from __future__ import annotations

import io
import json
import os
import random
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, SCRIPTS, dmdl, run_json

from dmdl.cli import main as cli_main

#: a DOT quoted string: escapes are a backslash and any one character
DOT_STRING = re.compile(r'"((?:[^"\\]|\\.)*)"', re.S)
#: bytes that must never reach the terminal: C0 controls but tab and line feed, DEL, C1 controls
#: (the outputs are captured with NO_COLOR: rich writes no escape sequences either)
CONTROL = re.compile("[\x00-\x08\x0b-\x1f\x7f-\x9f]")
ONE_ATOM = "plant pendulum\natom rest = hold down with lqr() for 1 s\nrun rest\n"


def quiet_env(**extra: str) -> dict[str, str]:
    return {**os.environ, "NO_COLOR": "1", "PYTHONIOENCODING": "utf-8", **extra}


# -- 1. Graphviz labels ----------------------------------------------------------------------------


def _dot_unescape(s: str) -> str:
    """What Graphviz shows for a quoted label: ``\\n`` a line break, ``\\\\`` and ``\\"`` the
    character itself."""
    return re.sub(r"\\(.)", lambda m: {"n": "\n", "l": "\n", "r": "\n"}.get(m.group(1), m.group(1)), s)


def test_dot_labels_break_lines_with_graphviz_escape(tmp_path: Path) -> None:
    dot = tmp_path / "modes.dot"
    proc = dmdl("check", str(SCRIPTS / "swingup.chor"), "--dot", str(dot))
    assert proc.returncode == 0, proc.stderr
    assert f"wrote {dot}" in proc.stdout
    text = dot.read_text(encoding="utf-8")
    assert "\\\\n" not in text  # no doubled escape: Graphviz would show a backslash
    labels = [m.group(1) for m in re.finditer(r"label=" + DOT_STRING.pattern, text)]
    modes = {lab.split("\\n")[0]: lab for lab in labels if "\\n" in lab}
    # every mode of the swing-up (the move's three phases included) is "name<newline>kind: controller"
    assert set(modes) == {"settle", "pump.pump", "pump.coast", "pump.brake", "balance"}, labels
    assert _dot_unescape(modes["settle"]) == "settle\nhold: lqr"
    assert _dot_unescape(modes["pump.coast"]) == "pump.coast\nmove: swingup"
    # every quoted string of the file is well formed: no stray quote, no dangling backslash
    assert text.count('"') == 2 * len(DOT_STRING.findall(text))
    if shutil.which("dot"):  # Graphviz installed: it reads the file and draws two lines per mode
        svg = subprocess.run(["dot", "-Tsvg", str(dot)], capture_output=True, text=True, timeout=60)
        assert svg.returncode == 0, svg.stderr
        assert ">settle</text>" in svg.stdout and ">hold: lqr</text>" in svg.stdout
        assert "\\n" not in svg.stdout


def test_dot_escapes_quotes_and_backslashes_in_guards() -> None:
    from dmdl.automaton.graph import Edge, Mode, ModeGraph

    g = ModeGraph([Mode("a", "a", "hold", "lqr")], [Edge("a", "end", 'until x > 1 "or" \\ so')])
    text = g.to_dot("t")
    assert 'label="until x > 1 \\"or\\" \\\\ so"' in text
    assert 'label="a\\nhold: lqr"' in text


# -- 2. the live display's last frame --------------------------------------------------------------


class _Terminal(io.StringIO):
    """A captured stdout that says it is a terminal: ``dmdl run`` shows its rich live display."""

    def isatty(self) -> bool:
        return True


def _live_run(script: str, monkeypatch: pytest.MonkeyPatch) -> str:
    out = _Terminal()
    monkeypatch.setattr(sys, "stdout", out)
    monkeypatch.setenv("COLUMNS", "120")
    assert cli_main(["run", str(SCRIPTS / script)]) == 0
    monkeypatch.undo()
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]|\r", "", out.getvalue())
    # the display, without the summary printed after it
    return text[:text.index("completed: ")]


def test_live_display_ends_at_the_end_of_a_timed_run(monkeypatch: pytest.MonkeyPatch) -> None:
    shown = _live_run("swingup.chor", monkeypatch)
    frames = re.findall(r"(\d+\.\d\d) / (\d+\.\d\d) s", shown)
    assert frames, shown
    assert frames[-1] == ("20.00", "20.00"), frames[-3:]  # not 19.92 / 20.00: the last sample's time
    # settle -> pump.pump -> pump.coast -> balance: j = 3, held to the end
    assert re.findall(r"atom\s+(\S+)\s+mode\s+(\S+)\s+j = (\d+)", shown)[-1] == ("balance", "balance", "3")


def test_live_display_counts_the_last_transition(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    summary, _, proc = run_json("turns_bean.chor", tmp_path)
    assert proc.returncode == 0, proc.stderr
    n, end = len(summary["transitions"]), summary["duration_s"]
    assert summary["transitions"][-1]["to"] == "end"  # the run's last jump comes after its last sample
    shown = _live_run("turns_bean.chor", monkeypatch)
    assert re.findall(r"j = (\d+)", shown)[-1] == str(n) == "3"
    assert re.findall(r"time\s+(\d+\.\d\d)(?: / \d+\.\d\d)? s", shown)[-1] == f"{end:.2f}"
    x_end = summary["final_state"]["x"]
    assert re.findall(r"state\s+x ([+-]\d+\.\d+)", shown)[-1] == f"{x_end:+.3f}"


# -- 3. --plot and :plot ---------------------------------------------------------------------------


def test_plot_without_suffix_writes_and_prints_png(tmp_path: Path) -> None:
    proc = dmdl("run", str(SCRIPTS / "turns.chor"), "--plot", "noext", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    (printed,) = re.findall(r"^  plot: (.+)$", proc.stdout, re.M)
    assert printed == "noext.png"
    assert (tmp_path / printed).read_bytes().startswith(b"\x89PNG\r\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["noext.png"]


@pytest.mark.parametrize("plot, message", [
    ("missing/run.png", "the directory missing does not exist"),
    ("run.xyz", "unsupported picture format .xyz"),
    (".", "it is a directory"),
])
def test_an_unwritable_plot_is_refused_before_the_run(tmp_path: Path, plot: str, message: str) -> None:
    log = tmp_path / "run.csv"
    proc = dmdl("run", str(SCRIPTS / "turns.chor"), "--log", str(log), "--plot", plot, cwd=tmp_path)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert proc.stderr.startswith("dmdl run: error: --plot: cannot write the plot") and message in proc.stderr
    assert proc.stdout == "" and not log.exists()  # nothing ran


WITHOUT_MATPLOTLIB = ("import sys; sys.modules['matplotlib'] = None; from dmdl.cli import main; "
                      "sys.exit(main(sys.argv[1:]))")


def test_plot_without_matplotlib_is_a_usage_error(tmp_path: Path) -> None:
    # as after `pip install dmdl` without the plot extra: matplotlib cannot be imported
    proc = subprocess.run([sys.executable, "-c", WITHOUT_MATPLOTLIB, "run", str(SCRIPTS / "turns.chor"),
                           "--plot", "run.png"], capture_output=True, text=True, timeout=300, cwd=tmp_path,
                          env=quiet_env())
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "plotting needs matplotlib" in proc.stderr and "dmdl[plot]" in proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    assert list(tmp_path.iterdir()) == []
    # and without --plot the same install runs
    ok = subprocess.run([sys.executable, "-c", WITHOUT_MATPLOTLIB, "run", str(SCRIPTS / "turns.chor")],
                        capture_output=True, text=True, timeout=300, cwd=tmp_path, env=quiet_env())
    assert ok.returncode == 0 and "completed:" in ok.stdout, ok.stderr


def _repl(tmp_path: Path, lines: list[str], *pre: str) -> list[dict]:
    inp = tmp_path / "session.txt"
    inp.write_text("\n".join(lines) + "\n")
    cmd = [*pre, "repl", str(SCRIPTS / "swingup.chor"), "--json"] if pre else \
        [sys.executable, "-m", "dmdl", "repl", str(SCRIPTS / "swingup.chor"), "--json"]
    with open(inp) as f:
        proc = subprocess.run(cmd, stdin=f, capture_output=True, text=True, timeout=120, cwd=tmp_path,
                              env=quiet_env(XDG_DATA_HOME=str(tmp_path / "data")))
    assert proc.returncode == 0, proc.stderr
    return [json.loads(s) for s in proc.stdout.splitlines()]


def test_repl_plot_checks_the_path_and_says_the_file_written(tmp_path: Path) -> None:
    out = _repl(tmp_path, [":plot missing/a.png", ":plot a.xyz", ":plot sess"])
    assert [o["ok"] for o in out] == [False, False, True], out
    assert "the directory missing does not exist" in out[0]["message"]
    assert "unsupported picture format .xyz" in out[1]["message"]
    # the reply's first line; any further lines are the plant's own events while the line ran
    # (the script's hold settles 2 s in, which a slow machine's plotting can outlast)
    first, *events = out[2]["message"].splitlines()
    assert first == "plot: sess.png"
    assert all(e.lstrip().startswith("t =") for e in events), events
    assert (tmp_path / "sess.png").read_bytes().startswith(b"\x89PNG")
    assert not (tmp_path / "sess").exists()


def test_repl_plot_without_matplotlib(tmp_path: Path) -> None:
    (o,) = _repl(tmp_path, [":plot a.png"], sys.executable, "-c", WITHOUT_MATPLOTLIB)
    assert not o["ok"] and "plotting needs matplotlib" in o["message"]
    assert not (tmp_path / "a.png").exists()


# -- 4. binary files -------------------------------------------------------------------------------


def _first_bad_byte(data: bytes) -> tuple[int, int, str]:
    """(line, column, escaped byte) of the first byte that is not text, found independently of
    dmdl: a NUL or control byte (tab, line feed, carriage return, form and line tabulation are
    text), a C1 control character, or the first byte that is not UTF-8."""
    try:
        data.decode("utf-8")
        bad_utf8 = len(data)
    except UnicodeDecodeError as exc:
        bad_utf8 = exc.start
    text = data[:bad_utf8].decode("utf-8")
    ctrl = next((i for i, ch in enumerate(text) if (ord(ch) < 32 and ch not in "\t\n\r\f\v")
                 or 127 <= ord(ch) < 160), None)
    if ctrl is not None:
        prefix, shown = text[:ctrl], (f"`\\x{ord(text[ctrl]):02x}`" if ord(text[ctrl]) < 128
                                      else f"U+{ord(text[ctrl]):04X}")
    else:
        prefix, shown = text, f"`\\x{data[bad_utf8]:02x}`"
    return prefix.count("\n") + 1, len(prefix) - (prefix.rfind("\n") + 1) + 1, shown


def _binary_cases(tmp_path: Path) -> list[Path]:
    rng = random.Random(10)
    files = []
    for k in range(4):
        f = tmp_path / f"random{k}.chor"
        f.write_bytes(bytes(rng.randrange(256) for _ in range(4096)))
        files.append(f)
    ls = Path("/bin/ls")
    if ls.is_file() and os.access(ls, os.R_OK):
        files.append(ls)
    return files


def test_binary_files_are_one_located_escaped_diagnostic(tmp_path: Path) -> None:
    for f in _binary_cases(tmp_path):
        line, col, shown = _first_bad_byte(f.read_bytes())
        proc = subprocess.run([sys.executable, "-m", "dmdl", "check", str(f)], capture_output=True,
                              text=True, encoding="utf-8", errors="strict", timeout=120, cwd=ROOT, env=quiet_env())
        both = proc.stdout + proc.stderr
        assert proc.returncode == 1, both  # read, and rejected: an invalid script (docs/language.md)
        assert not CONTROL.search(both), f"{f}: control characters in the output: {both!r}"
        assert "Traceback" not in both
        heads = re.findall(r"^(.+?):(\d+):(\d+): error\[([a-z0-9-]+)\]: (.*)$", proc.stderr, re.M)
        assert len(heads) == 1, proc.stderr
        ((file, at_line, at_col, code, msg),) = heads
        assert (file, int(at_line), int(at_col)) == (str(f), line, col), proc.stderr
        assert code in ("binary-file", "not-utf8") and shown in msg, proc.stderr
        # no source line: the diagnostic, its hint, the count
        assert proc.stderr.splitlines()[1].startswith("hint: ") and proc.stderr.splitlines()[-1] == f"{f}: 1 error"
        # --json: the same single error, located and escaped
        js = subprocess.run([sys.executable, "-m", "dmdl", "check", "--json", str(f)], capture_output=True,
                            text=True, encoding="utf-8", timeout=120, cwd=ROOT, env=quiet_env())
        assert js.returncode == 1 and not CONTROL.search(js.stdout + js.stderr)
        (err,) = json.loads(js.stdout)["errors"]
        assert (err["code"], err["line"], err["column"]) == (code, line, col) and shown in err["message"]


def test_bin_ls_points_at_its_first_byte() -> None:
    ls = Path("/bin/ls")
    if not ls.is_file() or not ls.read_bytes().startswith(b"\x7fELF"):
        pytest.skip("no ELF /bin/ls here")
    proc = dmdl("check", str(ls))
    assert proc.returncode == 1
    assert proc.stderr.startswith("/bin/ls:1:1: error[binary-file]: this is not a text file: it contains "
                                  "the control byte `\\x7f`\n"), proc.stderr
    # dmdl run and dmdl repl reject it the same way: exit 1, the same located diagnostic
    for cmd in ("run", "repl"):
        other = dmdl(cmd, str(ls), stdin=subprocess.DEVNULL)
        assert other.returncode == 1, other.stderr
        assert other.stderr.startswith("/bin/ls:1:1: error[binary-file]: "), other.stderr
        assert not CONTROL.search(other.stdout + other.stderr)


def test_control_characters_in_a_text_file_are_never_echoed(tmp_path: Path) -> None:
    # a C1 control (U+009B, an 8-bit CSI) and an escape in a text file: syntax errors, named by
    # code point, and the source line shows a replacement character in their place
    for bad in ("\u009b31m", "\x1b[31m"):
        f = tmp_path / "ctl.chor"
        f.write_text(f"plant pendulum\n{bad}\n", encoding="utf-8")
        proc = subprocess.run([sys.executable, "-m", "dmdl", "check", str(f)], capture_output=True, text=True,
                              encoding="utf-8", timeout=120, cwd=ROOT, env=quiet_env())
        assert proc.returncode == 1
        assert not CONTROL.search(proc.stdout + proc.stderr), repr(proc.stderr)
        assert f"{f}:2:1: error[unexpected-character]: unexpected control character U+{ord(bad[0]):04X}" \
            in proc.stderr


# -- 5. singular and plural ------------------------------------------------------------------------


def test_one_atom_is_one_atom_use(tmp_path: Path) -> None:
    f = tmp_path / "one.chor"
    f.write_text(ONE_ATOM)
    proc = dmdl("check", str(f), "--automaton")
    assert proc.returncode == 0, proc.stderr
    assert f"ok: {f}: pendulum, 1 atom use (rest); starts at down" in proc.stdout
    assert "\n1 mode, 2 transitions\n" in proc.stdout
    run = dmdl("run", str(f), "--until", "0.001")  # stops the 1 s hold at once: cut, exit 4
    assert run.returncode == 4 and ", 1 sample, j = 0" in run.stdout, run.stdout + run.stderr
    two = dmdl("check", str(SCRIPTS / "swingup.chor"))
    assert "3 atom uses (settle, pump, balance)" in two.stdout


@pytest.mark.parametrize("body, message", [
    ("atom a = affine(u = [1, 2]) for 1 s\nrun a", "u: expected 1 input value, got 2"),
    ("atom rest = hold down with lqr() for [1]\nrun rest", "got a vector of 1 entry"),
    ("atom rest = hold down with lqr(Q = [[1, 0], [0]]) for 1 s\nrun rest", "row 2 of the matrix has 1 entry,"),
])
def test_messages_with_a_count_of_one(body: str, message: str, capsys: pytest.CaptureFixture[str],
                                      tmp_path: Path) -> None:
    f = tmp_path / "x.chor"
    f.write_text(f"plant pendulum\n{body}\n")
    assert cli_main(["check", str(f)]) == 1
    err = capsys.readouterr().err
    assert message in err and err.splitlines()[-1] == f"{f}: 1 error", err


# -- 6. the JSON contract --------------------------------------------------------------------------

KEYS = ["file", "line", "column", "end_line", "end_column", "code", "message", "hint", "severity", "related"]
NOTE_KEYS = {"file", "line", "column", "end_line", "end_column", "message"}


def _check_json(path: Path, capsys: pytest.CaptureFixture[str]) -> dict:
    code = cli_main(["check", "--json", str(path)])
    doc = json.loads(capsys.readouterr().out)
    assert code == (0 if doc["ok"] else 1)
    return doc


def test_json_diagnostics_have_severity_and_related(capsys: pytest.CaptureFixture[str]) -> None:
    dup = SCRIPTS / "invalid" / "duplicate_atom.chor"
    (err,) = _check_json(dup, capsys)["errors"]
    assert list(err) == KEYS
    assert err["severity"] == "error" and err["code"] == "duplicate-atom" and (err["line"], err["column"]) == (4, 6)
    (note,) = err["related"]
    assert set(note) == NOTE_KEYS
    # the earlier definition: line 3, `settle` at column 6
    assert (note["file"], note["line"], note["column"]) == (str(dup), 3, 6) and note["message"] == "first defined here"
    chain = _check_json(SCRIPTS / "invalid" / "chain_break.chor", capsys)["errors"]
    brk = next(e for e in chain if e["code"] == "chain-break")
    assert any(n["message"] == "settle ends at down" for n in brk["related"]), brk["related"]
    # an error without related places still has the key: an empty list
    plant = _check_json(SCRIPTS / "invalid" / "unknown_plant.chor", capsys)["errors"]
    assert all(list(e) == KEYS and e["severity"] == "error" for e in plant)
    assert any(e["related"] == [] for e in plant)


def test_json_of_an_unreadable_file_has_the_same_keys(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["check", "--json", str(tmp_path / "nope.chor")]) == 2
    doc = json.loads(capsys.readouterr().out)
    (err,) = doc["errors"]
    assert list(err) == KEYS and err["code"] == "unreadable-file" and err["related"] == []
    assert doc["warnings"] == [] and doc["ok"] is False
