"""A fast start (issue 11, item 6), tested by what is imported, never by how long it takes
(the timings are in bench/bench_startup.py).

- ``dmdl --help`` imports none of numpy, scipy, lark or rich: the commands are listed from
  their one-line help, their modules not imported; the listing is the one the modules give;
- a valid script, once the parser's table is cached, is checked without importing lark;
- the CLI gives OpenBLAS one thread unless the user chose a number;
- the parser's table cache: a cached table parses exactly as Lark does, and a stale, corrupt or
  foreign one is rebuilt (never trusted), one another user could write never read.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, SCRIPTS

HEAVY = ("numpy", "scipy", "lark", "rich", "prompt_toolkit", "matplotlib")

#: runs ``dmdl ARGV...`` in this process, then prints the heavy packages it imported (JSON)
PROBE = r"""
import json, os, sys
from dmdl.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as exc:  # --help and --version exit from argparse
    code = exc.code
heavy = sorted({m.split(".")[0] for m in sys.modules} & set(json.loads(os.environ["PROBE_HEAVY"])))
print("PROBE", json.dumps({"code": code, "heavy": heavy, "blas": os.environ.get("OPENBLAS_NUM_THREADS")}))
"""


def probe(*argv: str, tmp_path: Path, **env_extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                                             "GOTO_NUM_THREADS", "DMDL_PARSER_CACHE")}
    env.update(XDG_CACHE_HOME=str(tmp_path / "cache"), PROBE_HEAVY=json.dumps(HEAVY), **env_extra)
    (tmp_path / "cache").mkdir(mode=0o700, exist_ok=True)
    proc = subprocess.run([sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, timeout=300,
                          cwd=ROOT, env=env)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("PROBE ")]
    assert lines, proc.stdout + proc.stderr
    return json.loads(lines[-1][len("PROBE "):])


@pytest.mark.parametrize("argv", [["--help"], [], ["--version"], ["nonsense"], ["check", "--help"]])
def test_the_front_imports_no_numpy_scipy_lark_or_rich(argv, tmp_path):
    out = probe(*argv, tmp_path=tmp_path)
    assert out["code"] in (0, 2)
    assert out["heavy"] == []


def test_the_command_list_of_help_is_the_one_the_modules_give():
    from dmdl.cli import COMMANDS, SUMMARIES, build_parser

    full, front = build_parser(), build_parser(only="")
    assert front.format_help() == full.format_help()
    assert set(SUMMARIES) == set(COMMANDS)


def test_a_command_is_parsed_by_its_own_module_even_where_the_front_did_not_see_it(capsys, monkeypatch):
    import dmdl.cli

    # should the look for the command word miss it, the stand-in parses the command and main()
    # parses again with every module: the real check command runs and rejects the missing file
    monkeypatch.setattr(dmdl.cli, "_command", lambda argv: None)
    assert dmdl.cli.main(["check", str(ROOT / "no-such-script.chor")]) == 2
    assert "no-such-script.chor" in capsys.readouterr().err


def test_a_valid_script_is_checked_without_lark_once_the_table_is_cached(tmp_path):
    script = str(SCRIPTS / "torus.chor")
    first = probe("check", script, tmp_path=tmp_path)
    assert first["code"] == 0
    files = sorted(p.name for p in (tmp_path / "cache" / "dmdl").iterdir())
    assert any(name.startswith("parser-table-") and name.endswith(".json") for name in files), files
    again = probe("check", script, tmp_path=tmp_path)
    assert again["code"] == 0 and "lark" not in again["heavy"], again
    # a syntax error still gets Lark's diagnostics
    bad = tmp_path / "bad.chor"
    bad.write_text("plant pendulum\natom a = hold\n")
    broken = probe("check", str(bad), tmp_path=tmp_path)
    assert broken["code"] == 1 and "lark" in broken["heavy"]


def test_an_installed_copy_caches_the_table_where_it_runs(tmp_path):
    # the layout of the wheel (tests/test_packaging.py builds one): the grammar is package data
    # in dmdl/grammar/, nothing of the source tree is on the path
    import shutil

    site = tmp_path / "site"
    shutil.copytree(ROOT / "dmdl", site / "dmdl", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "grammar", site / "dmdl" / "grammar", ignore=shutil.ignore_patterns("__pycache__"))
    work = tmp_path / "elsewhere"
    work.mkdir()
    script = work / "swingup.chor"
    script.write_text((SCRIPTS / "swingup.chor").read_text())
    code = ("import sys, dmdl\nassert dmdl.__file__.startswith(sys.argv[1]), dmdl.__file__\n"
            "from dmdl.checker import check_file\nassert check_file(sys.argv[2]).ok\nprint('lark' in sys.modules)\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "DMDL_PARSER_CACHE")}
    env.update(PYTHONPATH=str(site), XDG_CACHE_HOME=str(tmp_path / "cache"))
    (tmp_path / "cache").mkdir(mode=0o700)
    runs = [subprocess.run([sys.executable, "-c", code, str(site), str(script)], cwd=work, env=env,
                           capture_output=True, text=True, timeout=300) for _ in range(2)]
    assert [r.returncode for r in runs] == [0, 0], runs[0].stderr + runs[1].stderr
    assert [r.stdout.strip() for r in runs] == ["True", "False"]  # built once, then read back
    assert list((tmp_path / "cache" / "dmdl").glob("parser-table-*.json"))


def test_openblas_gets_one_thread_unless_the_user_chose(tmp_path):
    assert probe("--version", tmp_path=tmp_path)["blas"] == "1"
    assert probe("--version", tmp_path=tmp_path, OPENBLAS_NUM_THREADS="2")["blas"] == "2"
    assert probe("--version", tmp_path=tmp_path, OMP_NUM_THREADS="2")["blas"] is None


# -- the parser's table cache ---------------------------------------------------------------------


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    """An empty private cache directory, and the parser's in-process caches emptied around."""
    from dmdl.parser import loader

    cache = tmp_path / "xdg"
    cache.mkdir(mode=0o700)
    monkeypatch.setenv("XDG_CACHE_HOME", str(cache))
    monkeypatch.delenv("DMDL_PARSER_CACHE", raising=False)
    monkeypatch.setattr(loader, "_ARRAY_WRITES", 0)  # this process's write budget, afresh
    loader.get_fast_table.cache_clear()
    yield cache / "dmdl"
    loader.get_fast_table.cache_clear()


def _table_path() -> Path:
    from dmdl.parser.loader import grammar_text, table_cache_file

    path = table_cache_file(grammar_text())
    assert path is not None
    return Path(path)


EXAMPLES = sorted(SCRIPTS.glob("*.chor"))


def test_the_cached_table_parses_every_script_as_lark_does(fresh_cache, monkeypatch):
    from dmdl.parser import loader
    from dmdl.parser.fast import fast_parse

    built = loader.get_fast_table()  # no table yet: built from Lark's parser, then written
    path = _table_path()
    assert path.is_file() and oct(path.stat().st_mode & 0o777) == oct(0o600)
    loader.get_fast_table.cache_clear()
    # read back from the file: Lark is not needed (get_parser would build it)
    with monkeypatch.context() as m:
        m.setattr(loader, "get_parser", lambda: pytest.fail("the cached table needed Lark"))
        cached = loader.get_fast_table()
    assert cached is not built
    parser, builder = loader.get_parser()
    with loader.PARSER_LOCK:
        for script in EXAMPLES:
            text = script.read_text()
            builder.file = script.name
            via_file = fast_parse(cached, text)  # type: ignore[arg-type]
            via_lark = parser.parse(text)
            assert via_file == via_lark and len(via_file) >= 2, script


@pytest.mark.parametrize("damage", ["garbage", "truncated", "other-grammar", "other-format", "not-a-table"])
def test_a_stale_or_corrupt_table_is_rebuilt(fresh_cache, damage):
    from dmdl.parser import loader
    from dmdl.parser.core import parse

    loader.get_fast_table()
    path = _table_path()
    good = json.loads(path.read_text())
    if damage == "garbage":
        path.write_text("{not json")
    elif damage == "truncated":
        path.write_text(path.read_text()[: len(path.read_text()) // 2])
    elif damage == "other-grammar":
        path.write_text(json.dumps({**good, "grammar": "0" * 64}))
    elif damage == "other-format":
        path.write_text(json.dumps({**good, "format": -1}))
    else:  # the right keys, but its rules do not fit the states
        path.write_text(json.dumps({**good, "rules": []}))
    loader.get_fast_table.cache_clear()
    script = (SCRIPTS / "swingup.chor").read_text()
    assert parse(script, "swingup.chor").run is not None
    assert json.loads(path.read_text()) == good  # rewritten as it should be


def test_a_table_another_user_could_write_is_neither_read_nor_replaced(fresh_cache, monkeypatch):
    from dmdl.parser import loader

    loader.get_fast_table()
    path = _table_path()
    path.write_text("{}")
    path.chmod(0o666)
    assert loader.table_cache_file(loader.grammar_text()) is None
    loader.get_fast_table.cache_clear()
    loader.get_fast_table()
    assert path.read_text() == "{}"


def test_no_table_is_written_with_the_cache_off(fresh_cache, monkeypatch):
    from dmdl.parser import loader

    monkeypatch.setenv("DMDL_PARSER_CACHE", "0")
    loader.get_fast_table()
    assert not fresh_cache.exists() or not any(fresh_cache.glob("parser-table-*"))


def test_the_lark_version_is_read_without_importing_lark():
    import lark

    from dmdl.parser.loader import lark_version

    assert lark_version() == lark.__version__


# -- the private cache of computed arrays (for designs: a Riccati solution, a matrix exponential) --


def test_cached_arrays_give_back_the_very_bits(fresh_cache, monkeypatch):
    import numpy as np

    from dmdl.parser.loader import cached_arrays

    rng = np.random.default_rng(3)
    A, B = rng.standard_normal((6, 6)), rng.standard_normal((6, 1))
    calls = []

    def compute():
        calls.append(1)
        return np.linalg.inv(A) @ B * 1e-300, np.array([-0.0, np.nan, np.inf]), np.arange(3)

    first = cached_arrays("test_kind", compute, A, B, 0.25)
    again = cached_arrays("test_kind", compute, A, B, 0.25)
    assert len(calls) == 1 and len(list(fresh_cache.glob("test_kind-*.json"))) == 1
    for a, b in zip(first, again):
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes() and b.flags.writeable
    # other inputs (one bit of one number, a dtype, a shape) are other entries
    cached_arrays("test_kind", compute, A, B, np.nextafter(0.25, 1))
    cached_arrays("test_kind", compute, A, B.astype(np.float32), 0.25)
    cached_arrays("test_kind", compute, A, B.reshape(1, 6), 0.25)
    assert len(calls) == 4
    monkeypatch.setenv("DMDL_NO_CACHE", "1")
    cached_arrays("test_kind", compute, A, B, 0.25)
    assert len(calls) == 5


def test_cached_arrays_never_keep_a_failure_nor_trust_a_bad_file(fresh_cache):
    import numpy as np

    from dmdl.parser.loader import cached_arrays

    def fail():
        raise ZeroDivisionError("no")

    with pytest.raises(ZeroDivisionError):
        cached_arrays("test_fail", fail, np.eye(2))
    assert not list(fresh_cache.glob("test_fail-*"))
    good = cached_arrays("test_bad", lambda: (np.eye(2),), np.eye(2))
    (path,) = fresh_cache.glob("test_bad-*.json")
    key = json.loads(path.read_text())["key"]
    for damage in ("{", json.dumps({"key": "other", "arrays": []}),
                   json.dumps({"key": key, "arrays": [["<f8", [3], "00"]]})):  # 1 byte for 3 numbers
        path.write_text(damage)
        assert cached_arrays("test_bad", lambda: (np.eye(2),), np.eye(2))[0].tobytes() == good[0].tobytes()
    path.write_text(json.dumps({"key": key, "arrays": [["<f8", [1], "00" * 8]]}))
    path.chmod(0o666)  # another user could have written it: not read
    assert cached_arrays("test_bad", lambda: (np.eye(2),), np.eye(2))[0].tobytes() == good[0].tobytes()
    with pytest.raises(ValueError):
        cached_arrays("../escape", lambda: (np.eye(2),))
