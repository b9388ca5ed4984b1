"""The log reader (dmdl.io.logread) and the run record of a JSON-lines log (dmdl.io.log).

Every script in scripts/ is run once to a CSV and once to a JSON-lines log; the reader must
give the same samples from both, agree with the CSV as the csv module reads it (an independent
reader), find the plant that made each log, and handle what a run can leave behind: a log
cut at a line (a size limit), a last line cut mid-write (a killed run), and files that are not
dmdl logs at all.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import SCRIPTS, read_csv, run_quiet
from dmdl.io.logread import LogFormatError, infer_plant, plant_candidates, read_log

ALL = sorted(p for p in SCRIPTS.glob("*.chor"))


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, tuple[Path, Path, int]]:
    d = tmp_path_factory.mktemp("logs")
    out = {}
    for s in ALL:
        csv_log, jl = d / f"{s.stem}.csv", d / f"{s.stem}.jsonl"
        code = run_quiet(s, csv_log)
        assert run_quiet(s, jl) == code
        out[s.stem] = (csv_log, jl, code)
    return out


def _plant_of(script: Path) -> str:
    from dmdl.checker import check_file

    res = check_file(script, simulate=False)
    assert res.plan is not None
    return res.plan.plant.name


@pytest.mark.parametrize("script", ALL, ids=[s.stem for s in ALL])
def test_csv_and_jsonl_logs_of_every_script_agree(logs, script):
    csv_log, jl, _ = logs[script.stem]
    a, b = read_log(csv_log), read_log(jl)
    assert (a.kind, b.kind) == ("csv", "jsonl")
    assert a.n == b.n > 0 and a.state_names == b.state_names and a.input_names == b.input_names
    assert a.mode == b.mode and a.atom == b.atom and np.array_equal(a.j, b.j)
    # the CSV keeps 6 decimals of t and 12 significant digits of a state, 9 of an input
    assert np.allclose(a.t, b.t, rtol=0, atol=5e-7)
    assert np.allclose(a.x, b.x, rtol=1e-11, atol=1e-11, equal_nan=True)
    assert np.allclose(a.u, b.u, rtol=1e-8, atol=1e-12, equal_nan=True)
    assert not a.truncated and not b.truncated
    # against the csv module's own reading of the file
    rows = read_csv(csv_log)
    assert len(rows) == a.n
    for k in (0, a.n // 2, a.n - 1):
        assert float(rows[k]["t"]) == a.t[k] and rows[k]["mode"] == a.mode[k]
        for i, name in enumerate(a.state_names):
            assert float(rows[k][name]) == a.x[k, i] or (math.isnan(a.x[k, i]) and rows[k][name] == "nan")
    # the run record names the script's plant, its bound and rate; the CSV's plant is inferred
    plant = _plant_of(script)
    assert b.meta["plant"] == plant and Path(b.meta["script"]) == script.resolve()
    assert b.meta["states"] == list(b.state_names) and len(b.meta["u_max"]) == len(b.input_names)
    assert b.meta["rate_hz"] == pytest.approx(1.0 / float(np.median(np.diff(b.t))), rel=1e-3)
    assert a.meta == {}
    assert infer_plant(a)[0] == plant and plant in plant_candidates(a.state_names, a.input_names)
    # transitions: recorded in the JSON lines; for the CSV the changes of j, the same ones
    recorded = {(tr["j"], tr["to"]) for tr in b.transitions}
    derived = {(tr["j"], tr["to"]) for tr in a.transitions}
    assert derived <= recorded
    assert [tr["j"] for tr in a.transitions] == sorted(set(a.j.tolist()) - {int(a.j[0])})


def test_the_run_record_is_the_first_line_and_the_csv_stays_plain(logs):
    csv_log, jl, _ = logs["swingup"]
    first = json.loads(jl.read_text().splitlines()[0])
    assert first["type"] == "run" and first["plant"] == "rotary_pendulum" and first["u_max"] == [20.0]
    assert csv_log.read_text().splitlines()[0] == "t,j,mode,atom,u,theta1,theta1_dot,theta2,theta2_dot"
    assert not any(line.startswith("#") for line in csv_log.read_text().splitlines())


def test_a_log_cut_at_a_line_reads_its_rows(logs, tmp_path):
    for src in logs["turns"][:2]:
        lines = src.read_text().splitlines(keepends=True)
        cut = tmp_path / f"cut{src.suffix}"
        cut.write_text("".join(lines[:101]))
        full, part = read_log(src), read_log(cut)
        n = part.n
        assert 0 < n <= 100 and not part.truncated
        assert np.array_equal(part.x, full.x[:n]) and part.mode == full.mode[:n]


def test_a_log_cut_mid_line_drops_the_partial_row_and_says_so(logs, tmp_path):
    for src in logs["swingup"][:2]:
        data = src.read_bytes()
        full = read_log(src)
        end = [i for i, c in enumerate(data) if c == ord("\n")][200]
        cut = tmp_path / f"killed{src.suffix}"
        cut.write_bytes(data[:end + 25])  # 25 bytes into the next row
        part = read_log(cut)
        complete = data[:end + 1].decode()
        expected = complete.count('"type": "sample"') if src.suffix == ".jsonl" else complete.count("\n") - 1
        assert part.truncated and part.n == expected
        assert np.array_equal(part.x, full.x[:part.n])


def test_a_jsonl_log_at_its_size_limit_is_truncated(tmp_path):
    log = tmp_path / "small.jsonl"
    assert run_quiet(SCRIPTS / "turns.chor", log, "--log-limit", "20k") == 0
    data = read_log(log)
    assert data.truncated and 0 < data.n and log.stat().st_size <= 20 * 1024


def test_a_log_that_a_previous_dmdl_wrote_is_read_without_a_record(logs, tmp_path):
    # a JSON-lines log from before the run record: the columns in the first sample's order
    _, jl, _ = logs["torus"]
    old = tmp_path / "old.jsonl"
    old.write_text("".join(ln for ln in jl.read_text().splitlines(keepends=True) if '"type": "run"' not in ln))
    a, b = read_log(old), read_log(jl)
    assert a.meta == {} and a.state_names == b.state_names and a.input_names == ("u1", "u2")
    assert np.array_equal(a.x, b.x) and infer_plant(a)[0] == "torus"


@pytest.mark.parametrize("content, message", [
    (b"", "empty"),
    (b"\x89PNG\r\n\x1a\n\x00\x00binary", "not a dmdl log"),
    (b"my,precious,data\n1,2,3\n", "not a dmdl log"),
    (b'{"name": "a json file"}\n', "not a dmdl log"),
    (b"[1, 2, 3]\n", "not a dmdl log"),
    (b"t,j,mode,atom,x\n", "input column"),
    (b"t,j,mode,atom,u\n", "no state column"),
    (b"t,j,mode,atom,u,x,x_dot\n0,0,a,a,0,1,2\n0.1,0,a,a,0,1\n0.2,0,a,a,0,1,2\n", ":3: expected 7 fields"),
    (b"t,j,mode,atom,u,x,x_dot\n0,0,a,a,0,1,2\n0.1,0,a,a,zero,1,2\n", ":3: column u"),
    (b"t,j,mode,atom,u,x,x_dot\n0,0,a,a,0,1,2\n0.1,0.5,a,a,0,1,2\n", "whole j"),
    (b"t,j,mode,atom,u,x,x_dot\n1,0,a,a,0,1,2\n0.5,0,a,a,0,1,2\n", "time runs backwards"),
    (b'{"type": "sample", "t": 0, "j": 0, "mode": "a", "atom": "a", "u": 0, "x": 1}\nnot json\n'
     b'{"type": "sample", "t": 1, "j": 0, "mode": "a", "atom": "a", "u": 0, "x": 1}\n', ":2: not a JSON record"),
    (b'{"type": "sample", "t": 0, "j": 0, "mode": "a", "atom": "a", "u": 0, "x": 1}\n'
     b'{"type": "sample", "t": 1, "j": 0, "mode": "a", "u": 0, "x": 1}\n', ":2: sample without atom"),
])
def test_foreign_and_damaged_files_are_refused_with_file_and_line(tmp_path, content, message):
    f = tmp_path / "notalog.csv"
    f.write_bytes(content)
    with pytest.raises(LogFormatError) as exc:
        read_log(f)
    assert str(f) in str(exc.value) and message in str(exc.value)
    assert isinstance(exc.value, ValueError)


def test_a_missing_file_and_a_directory_are_log_format_errors(tmp_path):
    for p, msg in ((tmp_path / "nope.csv", "cannot read"), (tmp_path, "directory")):
        with pytest.raises(LogFormatError, match=msg):
            read_log(p)


def test_non_finite_values_read_as_nan(tmp_path):
    f = tmp_path / "nan.jsonl"
    f.write_text('{"type": "sample", "t": 0, "j": 0, "mode": "a", "atom": "a", "u": null, "x": 1, "x_dot": 2}\n'
                 '{"type": "sample", "t": 0.1, "j": 1, "mode": "b", "atom": "b", "u": 0, "x": null, "x_dot": 2}\n')
    d = read_log(f)
    assert math.isnan(d.u[0, 0]) and math.isnan(d.x[1, 0]) and d.x[1, 1] == 2
    assert d.state_names == ("x", "x_dot") and d.meta == {} and d.transitions == ()
    c = tmp_path / "nan.csv"
    c.write_text("t,j,mode,atom,u,x,x_dot\r\n0,0,a,a,nan,1,2\r\n0.1,1,b,b,0,inf,2\r\n")
    d = read_log(c)
    assert math.isnan(d.u[0, 0]) and d.x[1, 0] == math.inf
    assert d.transitions == ({"t": 0.1, "j": 1, "from": "a", "to": "b", "derived": True},)


def test_a_jsonl_log_is_replaced_by_the_next_run_and_a_foreign_one_is_not(tmp_path):
    jl = tmp_path / "r.jsonl"
    for _ in range(2):
        assert run_quiet(SCRIPTS / "torus.chor", jl) == 0
    mine = tmp_path / "mine.jsonl"
    mine.write_text('{"type": "run", "note": "not dmdl"}\n')
    assert run_quiet(SCRIPTS / "torus.chor", mine) == 2
    assert mine.read_text() == '{"type": "run", "note": "not dmdl"}\n'
