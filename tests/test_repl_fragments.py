"""REPL fragments are located in what was typed, and no bad command ends a live session.

A fragment is checked against the script's declarations without splicing its text into the
script's (dmdl/checker/fragment.py): its diagnostics cite ``<repl>:1:COL``, the column counted in
the typed line, and show that line with a caret; the script's own places keep its file and line;
declarations typed earlier are ``<repl:N>``.  Where the plant is comes from the session: the
messages say where it *is* now (thesis Section 2.2: a fragment's first atom must begin at the
stationary point the plant is at).

A bad argument to a REPL command (a :plot path that cannot be written, ...) is a message; the
session goes on and the plant keeps holding: on a rig, ending the session would DISARM it in
the middle of a balance.  All on the simulated plant.
"""

from __future__ import annotations

import io
import os
import re
from pathlib import Path

import pytest

from conftest import SCRIPTS

SCRIPT = SCRIPTS / "swingup.chor"
HEAD = re.compile(r"^(?P<file><repl(?::\d+)?>|[^:\s]+):(?P<line>\d+):(?P<col>\d+): (error|warning|note)")


def located(rendered: str) -> list[tuple[str, int, int]]:
    """(file, line, column) of every diagnostic and note head line in a rendering."""
    return [(m["file"], int(m["line"]), int(m["col"])) for m in map(HEAD.match, rendered.splitlines()) if m]


def caret_under(rendered: str, head: int, text: str) -> str:
    """The text above the caret of the ``head``-th located entry (its excerpt's two lines)."""
    lines = rendered.splitlines()
    heads = [i for i, ln in enumerate(lines) if HEAD.match(ln)]
    src, marks = lines[heads[head] + 1], lines[heads[head] + 2]
    bar = src.index("| ") + 2
    assert src[bar:] == text, src
    lo = marks.index("^")
    hi = len(marks.rstrip())
    return src[lo:hi]


def check(fragment: str, at: str | None = "down"):
    from dmdl.checker.fragment import check_fragment

    return check_fragment(SCRIPT.read_text(), fragment, at=at, filename=str(SCRIPT))


# -- where a fragment's diagnostics point ------------------------------------------------------


def test_an_unknown_atom_cites_the_typed_line_with_a_caret_under_the_name():
    result, _ = check("pump, balanse")
    assert not result.ok
    out = result.render()
    assert located(out)[0] == ("<repl>", 1, 7)
    assert "error[unknown-atom]" in out.splitlines()[0]
    assert caret_under(out, 0, "pump, balanse") == "balanse"


def test_columns_count_in_the_line_as_typed():
    result, _ = check("   pmp")
    assert located(result.render())[0] == ("<repl>", 1, 4)


def test_a_syntax_error_in_a_fragment_cites_the_fragment():
    result, _ = check("pump balance")
    out = result.render()
    assert located(out)[0] == ("<repl>", 1, 6) and "missing-comma" in out
    assert caret_under(out, 0, "pump balance") == "balance"


def test_a_first_atom_elsewhere_says_where_the_plant_is_now():
    result, _ = check("balance", at="down")
    out = result.render()
    assert result.diagnostics[0].code == "start-mismatch"
    assert located(out)[0] == ("<repl>", 1, 1)
    assert caret_under(out, 0, "balance") == "balance"
    first = out.splitlines()[0]
    assert "is at down" in first and "begins at up" in first
    assert "starts at" not in first  # the plant started long ago; what matters is where it is


def test_a_chain_break_cites_the_fragment_and_the_script_where_the_atom_is_declared():
    text = SCRIPT.read_text()
    result, _ = check("pump, settle", at="down")
    out = result.render()
    assert [d.code for d in result.diagnostics] == ["chain-break"]
    places = located(out)
    assert places[0] == ("<repl>", 1, 7)
    assert caret_under(out, 0, "pump, settle") == "settle"
    # the note about settle cites the script's real line, shown from the script
    line = next(i for i, ln in enumerate(text.splitlines(), 1) if ln.startswith("atom settle"))
    assert (str(SCRIPT), line, 1) in places
    assert f" {line} | atom settle" in out
    assert "ends at up" in out  # where the plant will be when settle would begin


def test_no_diagnostic_points_into_synthesised_text():
    """The old check spliced ``run FRAGMENT`` after the script's declarations: its errors cited a
    line of the script file that does not exist.  Every place cited now is real."""
    n_lines = len(SCRIPT.read_text().splitlines())
    for fragment in ("pmp", "balance", "pump, settle", "pump,", "settle for -1 s", "atom x = hold nowhere with lqr()"):
        result, _ = check(fragment)
        assert not result.ok, fragment
        out = result.render()
        assert "run " + fragment not in out
        for file, line, _col in located(out):
            assert file == "<repl>" and line == 1 or file == str(SCRIPT) and line <= n_lines, (fragment, out)


def test_the_json_contract_of_a_fragments_diagnostics():
    result, _ = check("pump, balanse")
    errors = result.to_json()["errors"]
    assert errors and {k: errors[0][k] for k in ("file", "line", "column", "end_line", "end_column", "code")} == \
        {"file": "<repl>", "line": 1, "column": 7, "end_line": 1, "end_column": 14, "code": "unknown-atom"}
    result, _ = check("pump, settle")
    err = result.to_json()["errors"][0]
    assert (err["file"], err["line"], err["column"]) == ("<repl>", 1, 7)
    assert {r["file"] for r in err["related"]} == {"<repl>", str(SCRIPT)}


def test_the_checker_exports_the_fragment_checker_and_the_repl_uses_it():
    import dmdl.checker
    import dmdl.repl.session
    from dmdl.checker import fragment

    assert dmdl.checker.check_fragment is fragment.check_fragment
    assert dmdl.repl.session.check_fragment is fragment.check_fragment


# -- declarations typed in the session ----------------------------------------------------------


def test_declarations_are_kept_as_entries_and_cited_there():
    from dmdl.checker.fragment import check_fragment

    result, decls = check("atom wait = hold up with lqr() for 1 s")
    assert result.ok and result.plan is None
    assert [e.file for e in decls.entries] == ["<repl:1>"]
    result, decls2 = check_fragment(decls, "pump, wait, balance", at="down")
    assert result.ok and [a.name for a in result.plan.atoms] == ["pump", "wait", "balance"]
    assert decls2 is decls  # a run adds nothing
    result, decls3 = check_fragment(decls, "atom wait = hold down with lqr()", at="down")
    out = result.render()
    assert not result.ok and decls3 is decls  # rejected: not kept
    assert located(out)[:2] == [("<repl>", 1, 6), ("<repl:1>", 1, 6)]
    assert "note: first defined here" in out
    assert caret_under(out, 1, "atom wait = hold up with lqr() for 1 s") == "wait"


def test_a_trigger_typed_in_the_session_reads_its_own_text():
    from dmdl.checker.fragment import check_fragment

    _, decls = check("atom lift = move down -> up with swingup(h = 80 ms, delta = 0.02) until in roa(balance)")
    result, _ = check_fragment(decls, "lift, balance", at="down")
    assert result.ok
    guard = result.plan.atoms[0].make_until()
    assert "in roa(balance)" in str(getattr(guard, "description", guard))


@pytest.fixture
def session():
    from dmdl.repl.session import open_session

    s = open_session(SCRIPT, realtime=False)
    s.start()
    assert s.wait_settled(timeout=30)
    assert s.where().status == "holding" and s.where().point == "down"
    yield s
    s.close()


def test_a_declaration_then_a_run_of_it_in_the_session(session):
    from dmdl.repl.shell import Shell

    sh = Shell(session)
    r = sh.handle("atom wait = hold down with lqr() for 0.5 s")
    assert r.ok and "defined wait" in r.message, r.message
    r = sh.handle("wait")
    assert r.ok and r.message.startswith(("running wait", "queued wait")), r.message
    assert session.wait_settled(timeout=30)
    assert session.where().atom == "wait" and session.where().status == "holding"
    r = sh.handle("wiat")
    assert not r.ok and located(r.message)[0] == ("<repl>", 1, 1) and "did you mean 'wait'?" in r.message


def test_a_rejected_fragment_in_the_session_cites_repl_and_says_where_the_plant_is(session):
    from dmdl.repl.shell import Shell

    r = Shell(session).handle("balance")
    assert not r.ok and r.where == "down"
    assert located(r.message)[0] == ("<repl>", 1, 1)
    assert "is at down" in r.message.splitlines()[0]
    assert session.where().status == "holding"


# -- a bad argument to a command is a message; the session goes on ------------------------------


def _bad_commands(tmp: Path) -> list[tuple[str, str]]:
    (tmp / "notes.png").write_text("my own picture")
    (tmp / "notes.csv").write_text("my own table")
    (tmp / "link.png").symlink_to(tmp / "notes.png")
    (tmp / "link.csv").symlink_to(tmp / "notes.csv")
    (tmp / "afile").write_text("")
    return [
        (":where now", "takes no argument"),
        (":state x", "takes no argument"),
        (":atoms up", "takes no argument"),
        (":stop please", "takes no argument"),
        (":help me", "takes no argument"),
        (":quit now", "takes no argument"),
        (":plto x.png", "unknown command :plto"),
        (f":plot {tmp}/no/such/dir/p.png", "does not exist"),
        (f":plot {tmp}/p.xyz", "unsupported picture format .xyz"),
        (f":plot {tmp}/notes.png", "--force"),
        (f":plot {tmp}/link.png", "symbolic link"),
        (f":plot {tmp}/link.png --force", "symbolic link"),
        (f":plot {tmp}", "directory"),
        (f":plot {tmp}/afile/p.png", "does not exist"),
        (":plot a\x00b.png", "NUL byte"),
        (":plot --force", "needs a file name"),
        (f":log {tmp}/no/such/dir/l.csv", "does not exist"),
        (f":log {tmp}/l.xyz", ".csv or .jsonl"),
        (f":log {tmp}/notes.csv", "--force"),
        (f":log {tmp}/link.csv", "symbolic link"),
        (":log a\x00b.csv", "NUL byte"),
        (":log --force", "needs a file name"),
    ]


def test_every_command_with_a_bad_argument_is_a_message_and_the_plant_keeps_holding(session, tmp_path):
    pytest.importorskip("matplotlib")
    from dmdl.repl.shell import Shell

    sh = Shell(session)
    for line, says in _bad_commands(tmp_path):
        reply = sh.handle(line)
        assert not reply.ok and not reply.quit, (line, reply)
        assert says in reply.message, (line, reply.message)
        assert "\x00" not in reply.message
        assert session._thread is not None and session._thread.is_alive(), line
        w = session.where()
        assert w.status == "holding" and w.point == "down", (line, w.describe())
    assert not session.faults
    assert not (tmp_path / "p.xyz").exists() and (tmp_path / "notes.png").read_text() == "my own picture"
    assert session.log is None


def test_plot_or_log_to_an_unwritable_directory_is_a_message(session, tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    from dmdl.repl.shell import Shell

    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    real_access = os.access

    def access(path, mode, *a, **k):  # root may write anywhere: the directory is not writable
        return False if str(path).startswith(str(ro)) and mode & os.W_OK else real_access(path, mode, *a, **k)

    monkeypatch.setattr(os, "access", access)
    try:
        for line in (f":plot {ro}/p.png", f":log {ro}/l.csv"):
            reply = Shell(session).handle(line)
            assert not reply.ok and ("permission denied" in reply.message or "not writable" in reply.message), \
                reply.message
            assert session.where().status == "holding"
        assert not list(ro.iterdir())
    finally:
        ro.chmod(0o700)


def test_a_bug_inside_a_command_is_a_message_too(session, monkeypatch):
    from dmdl.repl.shell import Shell

    def broken(*_a, **_k):
        raise RuntimeError("boom")

    monkeypatch.setattr(session, "plot", broken)
    reply = Shell(session).handle(":plot p.png")
    assert not reply.ok and not reply.quit
    assert reply.message.startswith("internal error in :plot: RuntimeError: boom")
    assert "holding" in reply.message  # the plant is as it was
    assert session._thread.is_alive() and session.where().status == "holding"


def test_the_scripted_front_end_goes_on_after_bad_commands(session, tmp_path):
    pytest.importorskip("matplotlib")
    from dmdl.repl.app import run_script
    from dmdl.repl.shell import Shell

    lines = [line for line, _ in _bad_commands(tmp_path)] + ["pmp", ":where"]
    out = io.StringIO()
    run_script(Shell(session), io.StringIO("".join(f"{ln}\n" for ln in lines)), out)
    text = out.getvalue()
    assert text.count("rejected: ") == len(lines) - 1
    assert "rejected: <repl>:1:1: error[unknown-atom]" in text
    assert text.rstrip().splitlines()[-1].startswith("holding settle at down")
