"""Hostile and unlucky inputs at run time, and the security rules (docs/safety.md).

Triggers that overflow, go complex or hit a domain error; a bound that underflows; a stiff
plant; a bad seed; a full disk under ``--log``; log size limits; outputs that would overwrite a
file dmdl did not write or follow a symlink; device URLs that are not rig links; the parser's
table cache, which must never be loaded from a place another user can write.
"""

from __future__ import annotations

import errno
import json
import os
import pickle
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, SCRIPTS, dmdl, read_csv

BASE = (SCRIPTS / "swingup.chor").read_text()


def variant(tmp_path: Path, name: str, old: str, new: str) -> Path:
    text = BASE.replace(old, new, 1)
    assert text != BASE, f"{old!r} is not in swingup.chor"
    path = tmp_path / f"{name}.chor"
    path.write_text(text)
    return path


SETTLE = "atom settle  = hold down with lqr(Q = diag(1, 1, 10, 1)) for 2 s"


def settle_until(trigger: str) -> tuple[str, str]:
    return SETTLE, SETTLE.replace("for 2 s", f"until {trigger}")


# -- triggers: a located check error where it can be known, else a clean fault -------------


@pytest.mark.parametrize("trigger, col_text", [("theta1 >= 1e308^2", "1e308^2"), ("t > 1/0", "1/0"),
                                               ("theta1 > sqrt(-1)", "sqrt(-1)"), ("theta1 > 1e309", "1e309")])
def test_a_constant_part_of_a_trigger_that_is_not_finite_is_a_check_error(tmp_path, trigger, col_text):
    script = variant(tmp_path, "t", *settle_until(trigger))
    proc = dmdl("check", str(script), "--json")
    assert proc.returncode == 1, proc.stderr
    (err,) = json.loads(proc.stdout)["errors"]
    line = script.read_text().splitlines()[err["line"] - 1]
    assert err["code"] in ("bad-number", "not-finite") and line[err["column"] - 1:].startswith(col_text[:3])


@pytest.mark.parametrize("trigger, words", [
    ("theta1 ^ 0.5 > 3", "is not a real number"),  # theta1 < 0 within a few samples
    ("theta2 * 1e308 * 10 - theta2 * 1e308 * 10 > 1", "undefined (NaN)"),  # inf - inf
    ("sin(theta2 * 1e308 * 10) > 2", "sin(inf) is undefined"),
])
def test_a_trigger_undefined_at_run_time_is_a_clean_fault(tmp_path, trigger, words):
    script = variant(tmp_path, "t", *settle_until(trigger))
    # the checker's nominal simulation meets the fault first: refused, located, nothing run
    proc = dmdl("run", str(script))
    assert proc.returncode == 1, proc.stderr
    assert "error[fails-nominal]" in proc.stderr and "(trigger)" in proc.stderr and words in proc.stderr
    assert "internal error" not in proc.stderr
    # the executor's own handling, on the plan the checker would have built
    res, rows = run_unsimulated(script, tmp_path / "run.csv")
    assert res["status"] == "faulted" and res["fault"]["kind"] == "trigger"
    assert "a trigger of atom 'settle'" in res["fault"]["message"] and words in res["fault"]["message"]
    assert res["max_abs_u"] <= 20.0
    # the log is complete up to the fault: one row per sample taken before it
    assert len(rows) == res["samples"]
    assert all(float(r["t"]) < res["fault"]["t"] + 1e-9 for r in rows[-1:])


def run_unsimulated(script, log_path):
    """Check ``script`` without the nominal simulation pass and run its plan with a CSV log."""
    from dmdl.automaton.executor import Executor
    from dmdl.checker import check_script
    from dmdl.io.log import RunLog
    from dmdl.parser import parse
    from dmdl.plants.sim import SimBackend

    r = check_script(parse(script.read_text(), str(script)), simulate=False)
    assert r.ok and r.plan is not None, r.render()
    plan = r.plan
    log = RunLog(log_path, list(plan.plant.state_names), list(plan.plant.input_names))
    res = Executor(plan, SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max), log=log).run()
    return res.to_dict(), read_csv(log_path)


def test_a_bound_whose_square_underflows_is_an_empty_region(tmp_path):
    script = variant(tmp_path, "tiny", "input |u| <= 20 rad/s^2", "input |u| <= 4.9e-324 rad/s^2")
    proc = dmdl("check", str(script))
    assert proc.returncode == 1
    assert "error[empty-region]" in proc.stderr and "underflows" in proc.stderr
    assert "internal error" not in proc.stderr


# -- the command line's own numbers -----------------------------------------------------------


@pytest.mark.parametrize("args, words", [(("--seed", "-1"), "--seed"), (("--seed", "x"), "--seed"),
                                         (("--noise", "nan"), "--noise"), (("--noise", "inf"), "--noise"),
                                         (("--log-limit", "0"), "--log-limit"),
                                         (("--log-limit", "lots"), "--log-limit")])
def test_bad_run_options_are_usage_errors(args, words):
    proc = dmdl("run", str(SCRIPTS / "torus.chor"), *args)
    assert proc.returncode == 2 and words in proc.stderr and "internal error" not in proc.stderr


# -- a stiff plant faults instead of stalling ------------------------------------------------


def test_a_stiff_plant_faults_naming_its_stiffness(tmp_path):
    script = tmp_path / "stiff.chor"
    script.write_text("plant pendulum(damping = 1e9)\n  input |u| <= 100\n  rate 200 Hz\n  start at {x: 0.5}\n"
                      "atom a = affine(u = [1]) for 2 s\nrun a\n")
    proc = dmdl("run", str(script), timeout=120)
    assert proc.returncode == 1 and "error[fails-nominal]" in proc.stderr, proc.stderr
    assert "too stiff to simulate" in proc.stderr and "|lambda| = 1e+09" in proc.stderr
    res, _rows = run_unsimulated(script, tmp_path / "run.csv")
    assert res["fault"]["kind"] == "plant" and res["samples"] <= 1
    assert "too stiff to simulate" in res["fault"]["message"] and "|lambda| = 1e+09" in res["fault"]["message"]


# -- logs: a full disk, a size limit ------------------------------------------------------------


class FullDisk:
    """A text file that takes ``room`` writes, then fails as a full disk does."""

    def __init__(self, fh, room: int) -> None:
        self.fh, self.room = fh, room

    def write(self, text: str) -> int:
        if self.room <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= 1
        return self.fh.write(text)

    def flush(self) -> None:
        if self.room <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.fh.flush()

    @property
    def closed(self) -> bool:
        return self.fh.closed

    def close(self) -> None:
        self.fh.close()
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # even closing fails


def test_a_full_disk_under_log_is_a_clean_fault(tmp_path, monkeypatch, capsys):
    import dmdl.io.log as log_mod
    from dmdl.cli import main

    real = log_mod.open_output
    monkeypatch.setattr(log_mod, "open_output", lambda *a, **k: FullDisk(real(*a, **k), 50))
    path = tmp_path / "run.csv"
    code = main(["run", str(SCRIPTS / "swingup.chor"), "--json", "--log", str(path)])
    out = capsys.readouterr()
    assert code == 3, out.err
    res = json.loads(out.out)
    assert res["status"] == "faulted" and res["fault"]["kind"] == "error"
    assert "cannot write log" in res["fault"]["message"] and "No space left" in res["fault"]["message"]
    rows = read_csv(path)
    assert len(rows) == 49  # 50 writes: the header and 49 rows, all kept
    assert res["max_abs_u"] <= 20.0


@pytest.mark.parametrize("suffix", ["csv", "jsonl"])
def test_a_log_stops_at_its_size_limit_and_says_so(tmp_path, suffix):
    path = tmp_path / f"run.{suffix}"
    proc = dmdl("run", str(SCRIPTS / "turns.chor"), "--json", "--log", str(path), "--log-limit", "40k")
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert res["status"] == "completed"  # the run goes on
    info = res["log"]
    assert info["truncated_at"] is not None and 0 < info["truncated_at"] < res["duration_s"]
    assert path.stat().st_size <= 40 * 1024 and info["bytes"] == path.stat().st_size
    assert "reached its limit of 40,960 bytes" in proc.stderr
    if suffix == "csv":
        assert len(read_csv(path)) == info["rows"]
    else:
        lines = [json.loads(ln) for ln in path.read_text().splitlines()]
        assert lines[-1]["type"] == "truncated" and lines[-1]["max_bytes"] == 40960
        assert sum(r["type"] == "sample" for r in lines) == info["rows"]


def test_history_memory_is_bounded_and_keeps_every_mode():
    from dmdl.automaton.history import History

    h = History(max_samples=1000, max_transitions=10)
    for k in range(1_000_000):  # a 10^4 s run at 100 Hz
        mode = "a" if k < 400_000 else "b" if k != 777_777 else "c"
        h.on_sample(k * 0.01, 0, mode, mode, np.array([float(k)]), np.zeros(1))
    for k in range(100):
        h.on_transition({"t": float(k)})
    t, x, _ = h.arrays()
    assert 500 <= len(t) <= 1000 + 3
    assert t[0] == 0.0 and t[-1] == pytest.approx(9999.99)  # the first and the latest sample
    assert [m for m, _, _ in h.segments()] == ["a", "b", "c", "b"]  # a one-sample mode survives
    assert np.all(np.diff(t) > 0)
    assert len(h.transitions) == 10 and h.dropped_transitions == 90
    assert h.transitions[0]["t"] == 0.0 and h.transitions[-1]["t"] == 99.0


def test_the_repl_history_file_is_trimmed(tmp_path):
    from prompt_toolkit.history import FileHistory

    from dmdl.repl.app import trim_history

    path = tmp_path / "repl_history"
    h = FileHistory(str(path))
    for i in range(2500):
        h.store_string(f"pump, balance  # {i}")
    trim_history(path, keep=1000)
    kept = list(FileHistory(str(path)).load_history_strings())  # newest first
    assert len(kept) == 1000 and kept[0].endswith("# 2499") and kept[-1].endswith("# 1500")
    trim_history(path, keep=1000, max_bytes=2000)
    assert path.stat().st_size <= 2000 and list(FileHistory(str(path)).load_history_strings())[0].endswith("# 2499")


# -- outputs: no overwriting what dmdl did not write, no symlinks -------------------------------


def test_log_and_plot_refuse_a_file_dmdl_did_not_write(tmp_path):
    pytest.importorskip("matplotlib")
    mine = tmp_path / "notes.csv"
    mine.write_text("my,precious,data\n")
    proc = dmdl("run", str(SCRIPTS / "torus.chor"), "--log", str(mine))
    assert proc.returncode == 2 and "refusing to overwrite" in proc.stderr and "--force" in proc.stderr
    assert mine.read_text() == "my,precious,data\n"
    pic = tmp_path / "holiday.png"
    pic.write_bytes(b"\x89PNG\r\n\x1a\nnot ours")
    proc = dmdl("run", str(SCRIPTS / "torus.chor"), "--plot", str(pic))
    assert proc.returncode == 2 and "refusing to overwrite" in proc.stderr
    assert pic.read_bytes() == b"\x89PNG\r\n\x1a\nnot ours"
    # --force replaces them; a previous output of the same kind is replaced without it
    assert dmdl("run", str(SCRIPTS / "torus.chor"), "--log", str(mine), "--plot", str(pic), "--force").returncode == 0
    assert mine.read_text().startswith("t,j,mode,atom,")
    for _ in range(2):
        proc = dmdl("run", str(SCRIPTS / "torus.chor"), "--log", str(mine), "--plot", str(pic))
        assert proc.returncode == 0, proc.stderr
    jl = tmp_path / "run.jsonl"
    for _ in range(2):
        assert dmdl("run", str(SCRIPTS / "torus.chor"), "--log", str(jl)).returncode == 0


@pytest.mark.parametrize("text", [b"notes: plotted with dmdl 0.1 yesterday\n",
                                  b"\x89PNG\r\n\x1a\n not a plot dmdl drew",
                                  b"%PDF-1.4 typed by hand, mentions dmdl here"])
def test_a_file_that_only_mentions_dmdl_is_not_one_of_its_pictures(tmp_path, text):
    from dmdl.io.outputs import is_previous_output

    for suffix in (".png", ".svg", ".pdf"):
        f = tmp_path / f"notes{suffix}"
        f.write_bytes(text)
        assert not is_previous_output(f, "plot"), (suffix, text)


@pytest.mark.parametrize("fmt", ["png", "svg", "pdf"])
def test_a_previous_picture_is_recognised_in_every_format_dmdl_marks(tmp_path, fmt):
    pytest.importorskip("matplotlib")
    from dmdl.io.outputs import is_previous_output

    pic = tmp_path / f"run.{fmt}"
    assert dmdl("run", str(SCRIPTS / "torus.chor"), "--plot", str(pic)).returncode == 0
    assert is_previous_output(pic, "plot") and not is_previous_output(pic, "log")


def test_outputs_never_follow_a_symlink(tmp_path):
    target = tmp_path / "elsewhere" / "victim.csv"
    target.parent.mkdir()
    target.write_text("t,j,mode,atom,u\n")  # even a log dmdl wrote: not through a link
    link = tmp_path / "run.csv"
    link.symlink_to(target)
    proc = dmdl("run", str(SCRIPTS / "torus.chor"), "--log", str(link), "--force")
    assert proc.returncode == 2 and "symbolic link" in proc.stderr
    assert target.read_text() == "t,j,mode,atom,u\n"
    dot = tmp_path / "g.dot"
    dot.symlink_to(target)
    proc = dmdl("check", str(SCRIPTS / "torus.chor"), "--dot", str(dot))
    assert proc.returncode == 2 and "symbolic link" in proc.stderr


def test_o_nofollow_refuses_a_link_planted_after_the_check(tmp_path):
    from dmdl.io.outputs import OutputError, open_output

    victim = tmp_path / "victim"
    victim.write_text("keep")
    path = tmp_path / "run.csv"
    path.symlink_to(victim)
    with pytest.raises(OutputError, match="symbolic link"):
        open_output(path, "log", force=True)
    assert victim.read_text() == "keep"


def test_dot_files_carry_dmdls_header_and_are_replaced_only_when_they_are_dmdls(tmp_path):
    dot = tmp_path / "modes.dot"
    assert dmdl("check", str(SCRIPTS / "swingup.chor"), "--dot", str(dot)).returncode == 0
    assert dot.read_text().startswith("// written by dmdl check --dot\ndigraph")
    assert dmdl("check", str(SCRIPTS / "swingup.chor"), "--dot", str(dot)).returncode == 0
    other = tmp_path / "mine.dot"
    other.write_text("digraph mine {}\n")
    proc = dmdl("check", str(SCRIPTS / "swingup.chor"), "--dot", str(other))
    assert proc.returncode == 2 and "refusing to overwrite" in proc.stderr
    assert other.read_text() == "digraph mine {}\n"


def test_repl_log_and_plot_follow_the_same_rules(tmp_path):
    from dmdl.repl.session import open_session
    from dmdl.repl.shell import Shell

    mine = tmp_path / "mine.csv"
    mine.write_text("precious\n")
    session = open_session(SCRIPTS / "swingup.chor", realtime=False)
    try:
        shell = Shell(session)
        r = shell.handle(f":log {mine}")
        assert not r.ok and "refusing to overwrite" in r.message and mine.read_text() == "precious\n"
        r = shell.handle(":plot nowhere/x.png")
        assert not r.ok and not r.quit  # an error message; the session goes on
        r = shell.handle(f":log {mine} --force")
        assert r.ok, r.message
        assert shell.handle(":log off").ok
        assert mine.read_text().startswith("t,j,mode,atom,")
    finally:
        session.close()


# -- device URLs ------------------------------------------------------------------------------


@pytest.mark.parametrize("url, words", [
    ("spy://loop://?file=/tmp/trace.txt", "writes a trace"),
    ("hwgrep://ttyUSB", "whichever port"),
    ("alt:///dev/ttyS0?class=PosixPollSerial", "implementation class"),
    ("cp2110://0001:0002:00", "not a rig link"),
    ("nosuch://x", "unknown scheme"),
    ("/dev/tty\x1b[2J", "control characters"),
])
def test_device_urls_other_than_rig_links_are_refused(url, words, tmp_path):
    from dmdl.errors import LinkError
    from dmdl.io.transport import open_transport

    with pytest.raises(LinkError, match="refused|unknown scheme|control characters") as e:
        open_transport(url)
    assert words in str(e.value)
    if "control" not in words:
        assert "socket://host:port" in str(e.value)  # what is expected instead
    assert not (tmp_path / "trace.txt").exists()


def test_the_cli_refuses_a_spy_url_before_anything_moves():
    proc = dmdl("run", str(SCRIPTS / "rig_swingup.chor"), "--device", "spy://loop://?file=/tmp/dmdl-spy.txt")
    assert proc.returncode == 2 and "refused" in proc.stderr and "internal error" not in proc.stderr
    assert not Path("/tmp/dmdl-spy.txt").exists()


# -- the parser's table cache ------------------------------------------------------------------


class _Planted:
    """A pickle that, when loaded, creates ``marker``: what an attacker would plant."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


def _check_in_fresh_process(env_extra: dict[str, str],
                            script: Path = SCRIPTS / "torus.chor") -> subprocess.CompletedProcess:
    env = {**os.environ, **env_extra, "DMDL_PARSER_CACHE": "1"}
    return subprocess.run([sys.executable, "-m", "dmdl", "check", str(script)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)


def _lark_check_in_fresh_process(env_extra: dict[str, str], tmp_path: Path) -> subprocess.CompletedProcess:
    """A check that needs Lark's parser, hence its cache: a valid script is parsed from the
    table cache (JSON, no Lark), a syntax error by Lark for its diagnostic."""
    bad = tmp_path / "syntax-error.chor"
    bad.write_text("plant pendulum\natom a = hold\n")
    proc = _check_in_fresh_process(env_extra, bad)
    assert proc.returncode == 1 and "error[" in proc.stderr, proc.stderr
    return proc


def _lark_cache_file(cache: Path) -> Path:
    (target,) = list((cache / "dmdl").glob("parser-*.pickle"))
    return target


def _cache_env(tmp_path: Path) -> tuple[dict[str, str], Path]:
    shared, cache = tmp_path / "shared-tmp", tmp_path / "home-cache"
    shared.mkdir()
    cache.mkdir(mode=0o700)
    return {"TMPDIR": str(shared), "XDG_CACHE_HOME": str(cache)}, cache


def _plant(path: Path, marker: Path) -> None:
    # Lark's cache format: a hash line, then pickles; the first pickle runs before any check
    path.write_bytes(b"0" * 64 + b"\n" + pickle.dumps(_Planted(str(marker))))


def test_nothing_is_cached_or_loaded_in_the_shared_temp_directory(tmp_path):
    env, cache = _cache_env(tmp_path)
    proc = _check_in_fresh_process(env)
    assert proc.returncode == 0, proc.stderr
    assert list(Path(env["TMPDIR"]).iterdir()) == []  # Lark's cache=True would have written here
    files = sorted(p.name for p in (cache / "dmdl").iterdir() if p.name != "verdicts")
    # Lark's tables (a pickle) and the fast path's (JSON), and the kept verdict, nothing else
    assert len(files) == 2 and files[0].endswith(".pickle") and files[1].startswith("parser-table-"), files
    assert all(name.startswith("parser-") for name in files)
    assert stat.S_IMODE((cache / "dmdl").stat().st_mode) == 0o700
    verdicts = list((cache / "dmdl" / "verdicts").iterdir())
    assert len(verdicts) == 1 and stat.S_IMODE(verdicts[0].stat().st_mode) == 0o600
    assert stat.S_IMODE((cache / "dmdl" / "verdicts").stat().st_mode) == 0o700


@pytest.mark.parametrize("how", ["group-writable-file", "world-writable-dir", "symlink"])
def test_a_cache_file_another_user_could_have_written_is_never_loaded(tmp_path, how):
    from dmdl.parser.loader import grammar_text, parser_cache_file

    env, cache = _cache_env(tmp_path)
    marker = tmp_path / "pwned"
    assert _check_in_fresh_process(env).returncode == 0  # creates the private cache
    target = _lark_cache_file(cache)
    if how == "group-writable-file":
        _plant(target, marker)
        target.chmod(0o666)
    elif how == "world-writable-dir":
        _plant(target, marker)
        (cache / "dmdl").chmod(0o777)
    else:
        evil = tmp_path / "evil.pickle"
        _plant(evil, marker)
        target.unlink()
        target.symlink_to(evil)
    _lark_check_in_fresh_process(env, tmp_path)
    assert not marker.exists(), "dmdl loaded a parser cache another user could have written"
    old = dict(os.environ)
    try:
        os.environ["XDG_CACHE_HOME"] = env["XDG_CACHE_HOME"]
        assert parser_cache_file(grammar_text()) is None  # the check that kept it out
    finally:
        os.environ.clear()
        os.environ.update(old)


def test_the_private_cache_is_trusted_like_the_users_own_files(tmp_path):
    # the control: the same planted file with private permissions IS loaded (so the test
    # above would see it), and dmdl still works afterwards because Lark rebuilds
    env, cache = _cache_env(tmp_path)
    marker = tmp_path / "loaded"
    assert _check_in_fresh_process(env).returncode == 0
    target = _lark_cache_file(cache)
    _plant(target, marker)
    target.chmod(0o644)
    _lark_check_in_fresh_process(env, tmp_path)
    assert marker.exists()


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="needs root to chown")
def test_a_cache_file_owned_by_another_user_is_never_loaded(tmp_path):
    env, cache = _cache_env(tmp_path)
    marker = tmp_path / "pwned"
    assert _check_in_fresh_process(env).returncode == 0
    target = _lark_cache_file(cache)
    _plant(target, marker)
    os.chown(target, 65534, 65534)  # nobody
    _lark_check_in_fresh_process(env, tmp_path)
    assert not marker.exists()


# -- stdout stays one JSON document; a bad fragment does not end a live session ---------------


def test_run_json_keeps_stdout_clean_of_what_lapack_prints(tmp_path):
    # LAPACK prints "** On entry to DLASCL" to fd 1 on this plant: stdout must not carry it
    script = variant(tmp_path, "lapack", "plant rotary_pendulum\n", "plant rotary_pendulum(m2l2 = -1e308)\n")
    proc = dmdl("run", str(script), "--json")
    assert proc.returncode == 1 and "DLASCL" not in proc.stdout and "internal error" not in proc.stderr
    ok = dmdl("run", str(SCRIPTS / "torus.chor"), "--json")
    assert ok.returncode == 0 and json.loads(ok.stdout)["status"] == "completed"


def test_a_repl_fragment_with_a_bad_unit_is_an_error_message_and_the_session_goes_on():
    from dmdl.repl.session import open_session
    from dmdl.repl.shell import Shell

    session = open_session(SCRIPTS / "swingup.chor", realtime=False)
    try:
        session.start()
        shell = Shell(session)
        r = shell.handle("settle for 1 ms^-400")
        assert not r.ok and not r.quit and "bad-unit" in r.message
        r = shell.handle(":where")
        assert r.ok and r.where == "down"
    finally:
        session.close()
