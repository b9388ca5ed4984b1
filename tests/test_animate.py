"""Animations (dmdl.automaton.animate, ``dmdl animate``, ``dmdl run --animate``).

The frame times are checked against a brute-force reference; the GIF is decoded back with
Pillow and compared frame by frame with the frames drawn (the GIF streams only the changed
rectangle of each frame, so this checks that the pieces compose), and its delays sum to the
run's time; the MP4 is probed with ffprobe.  Bad input is refused before any work: an unknown
format, a missing ffmpeg, a place that cannot be written, a file dmdl did not write, a log of
another plant.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from conftest import ROOT, SCRIPTS, dmdl, run_quiet  # noqa: E402
from dmdl.automaton import animate as A  # noqa: E402
from dmdl.automaton.plot import log_context, trace_of_log  # noqa: E402
from dmdl.io.logread import read_log  # noqa: E402


@pytest.fixture(scope="module")
def short_logs(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("animlogs")
    out = {}
    for name, until in (("swingup", "1.5"), ("torus", "1"), ("turns", "1.2"), ("cart_swingup", "1"),
                        ("circling", "1"), ("double_dd", "1")):
        out[name] = d / f"{name}.jsonl"
        run_quiet(SCRIPTS / f"{name}.chor", out[name], "--until", until)
    return out


@pytest.mark.parametrize("rate, fps, speed", [(60.0, 30.0, 1.0), (200.0, 30.0, 1.0), (7.0, 30.0, 1.0),
                                              (50.0, 30.0, 2.0), (100.0, 24.0, 0.5)])
def test_each_frame_shows_the_latest_sample_at_its_time(rate, fps, speed):
    t = np.arange(0, int(3.3 * rate)) / rate
    idx = A.frame_indices(t, fps, speed)
    # the reference: frame f at time f * speed / fps shows the last sample with t <= that time
    n = int(np.floor((t[-1] - t[0]) * fps / speed + 1e-9)) + 1
    ref = [max(k for k in range(t.size) if t[k] <= f * speed / fps + 1e-9) for f in range(n)]
    if ref[-1] != t.size - 1:
        ref.append(t.size - 1)
    assert idx.tolist() == ref
    # real speed: the frames cover the run's time at fps frames a second
    assert abs(len(idx) / fps - (t[-1] - t[0]) / speed) <= 2 / fps


def test_a_gif_plays_at_real_speed_and_holds_the_frames_drawn(short_logs, tmp_path):
    from PIL import Image

    log = read_log(short_logs["swingup"])
    tr = trace_of_log(log, log_context(log))
    out = tmp_path / "a.gif"
    info = A.animate(tr, out)
    idx = A.frame_indices(tr.t, 30.0)
    assert info.frames == len(idx) and out.stat().st_size == info.bytes
    g = Image.open(out)
    assert g.n_frames == len(idx) and g.size == (info.width, info.height)
    delays = []
    decoded = []
    for k in range(g.n_frames):
        g.seek(k)
        delays.append(g.info["duration"])
        if k in (0, 1, len(idx) // 2, len(idx) - 1):
            decoded.append((k, np.asarray(g.convert("RGB"), dtype=int)))
    assert set(delays) <= {30, 40}  # 3 or 4 centiseconds: 30 a second on average
    assert abs(sum(delays) / 1000 - len(idx) / 30) <= 0.011
    scene = A._Scene(tr)
    try:
        for k, rgb in decoded:
            ref = scene.frame(int(idx[k])).astype(int)
            diff = np.abs(rgb - ref)
            # one palette of 255 colours for antialiased lines: small errors, no misplaced piece
            assert diff.mean() < 1.0 and np.percentile(diff, 99.5) < 40, (k, diff.mean())
    finally:
        scene.close()


def test_an_mp4_through_ffmpeg(short_logs, tmp_path):
    if shutil.which("ffmpeg") is None or shutil.which("ffprobe") is None:
        pytest.skip("ffmpeg is not installed")
    out = tmp_path / "a.mp4"
    p = dmdl("animate", str(short_logs["torus"]), "-o", str(out))
    assert p.returncode == 0, p.stderr
    probe = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0", "-show_entries",
                            "stream=nb_read_frames,width,height,r_frame_rate:format_tags=comment", "-of", "json",
                            str(out)], capture_output=True, text=True, check=True)
    d = json.loads(probe.stdout)
    log = read_log(short_logs["torus"])
    assert int(d["streams"][0]["nb_read_frames"]) == len(A.frame_indices(log.t, 30.0))
    assert d["streams"][0]["r_frame_rate"] == "30/1" and d["format"]["tags"]["comment"].startswith("dmdl ")
    # its own file is replaced by the next animation; no stray temporary file is left
    assert dmdl("animate", str(short_logs["torus"]), "-o", str(out)).returncode == 0
    assert sorted(f.name for f in tmp_path.iterdir()) == ["a.mp4"]


def test_without_ffmpeg_an_mp4_is_refused_before_anything_runs(tmp_path):
    bare = tmp_path / "bin"
    bare.mkdir()
    env = dict(os.environ, PATH=str(bare))
    log = tmp_path / "run.csv"
    proc = subprocess.run([sys.executable, "-m", "dmdl", "run", str(SCRIPTS / "torus.chor"), "--log", str(log),
                           "--animate", str(tmp_path / "a.mp4")], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=300)
    assert proc.returncode == 2 and "ffmpeg" in proc.stderr and "not on PATH" in proc.stderr
    assert not log.exists() and not (tmp_path / "a.mp4").exists()  # nothing ran
    proc = subprocess.run([sys.executable, "-m", "dmdl", "animate", str(log), "-o", str(tmp_path / "a.mp4")],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert proc.returncode == 2 and "ffmpeg" in proc.stderr


@pytest.mark.parametrize("name, message", [("a.avi", "expected a .gif or .mp4"), ("none/a.gif", "does not exist"),
                                           ("mine.gif", "refusing to overwrite"), ("link.gif", "symbolic link"),
                                           ("adir", "directory")])
def test_run_animate_refuses_a_bad_output_before_therun_quiet(tmp_path, name, message):
    (tmp_path / "mine.gif").write_bytes(b"GIF89a my own drawing")
    (tmp_path / "link.gif").symlink_to(tmp_path / "mine.gif")
    (tmp_path / "adir").mkdir()
    log = tmp_path / "run.csv"
    p = dmdl("run", str(SCRIPTS / "torus.chor"), "--log", str(log), "--animate", str(tmp_path / name))
    assert p.returncode == 2 and message in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not log.exists()
    assert (tmp_path / "mine.gif").read_bytes() == b"GIF89a my own drawing"


def test_run_animate_writes_the_run_and_the_next_run_replaces_it(tmp_path):
    from PIL import Image

    out = tmp_path / "t.gif"
    for _ in range(2):
        p = dmdl("run", str(SCRIPTS / "torus.chor"), "--until", "1", "--animate", str(out))
        assert p.returncode == 4, p.stderr  # cut by --until
        assert f"animation: {out}" in p.stdout
    assert Image.open(out).n_frames == 31  # 1 s at 30 a second, from t = 0 to 1


def test_dmdl_animate_refuses_a_foreign_file_and_a_log_of_another_plant(short_logs, tmp_path):
    notes = tmp_path / "notes.jsonl"
    notes.write_text('{"hello": 1}\n')
    for args, msg in (([str(notes)], "not a dmdl log"),
                      ([str(short_logs["torus"]), "--script", str(SCRIPTS / "swingup.chor")], "is a log of torus"),
                      ([str(short_logs["torus"]), "--frame", "1"], "--frame picks the one frame")):
        p = dmdl("animate", *args, "-o", str(tmp_path / "x.gif"))
        assert p.returncode == 2 and msg in p.stderr and "Traceback" not in p.stderr, p.stderr
        assert not (tmp_path / "x.gif").exists()


@pytest.mark.parametrize("name", ["swingup", "torus", "turns", "cart_swingup", "circling", "double_dd"])
def test_one_frame_of_each_plant(short_logs, tmp_path, name):
    from PIL import Image

    out = tmp_path / f"{name}.png"
    p = dmdl("animate", str(short_logs[name]), "-o", str(out), "--frame", "0.5")
    assert p.returncode == 0, p.stderr
    im = np.asarray(Image.open(out).convert("RGB"))
    # something is drawn in the plant's half (not a blank frame)
    left = im[:, : im.shape[1] // 2]
    assert (left.min(axis=2) < 200).mean() > 0.005


@pytest.mark.parametrize("plant", ["double_integrator", "counter", "ball_beam_cart", "cart_double_pendulum",
                                   "rotary_double_pendulum"])
def test_plants_without_a_script_animate(tmp_path, plant):
    # a plant dmdl has no picture of (its states as bars), one of a single state (no phase panel)
    from dmdl import plants
    from dmdl.automaton.plot import Trace

    p = plants.load(plant)
    t = np.linspace(0, 1, 21)
    x = np.outer(np.sin(3 * t), np.ones(p.n_states)) + 0.1
    u = np.zeros((t.size, p.n_inputs))
    tr = Trace(t=t, x=x, u=u, mode=["a"] * 10 + ["b"] * 11, transitions=[], plant=p, u_max=None, title=plant)
    info = A.animate(tr, tmp_path / "a.gif")
    assert info.frames == 31


def test_link_lengths_come_from_the_models_parameters():
    from dmdl import plants

    p = plants.load("rotary_pendulum")
    L1, l2 = A.link_lengths(p)
    # a uniform rod: I = m l^2 / 3 and ml = m l / 2, so l = 1.5 I / ml
    assert L1 == p.params["L1"] and l2 == pytest.approx(1.5 * p.params["I2"] / p.params["m2l2"])
    assert A.link_lengths(plants.load("pendulum")) == [1.0]


def test_an_animation_of_another_dmdl_version_is_still_dmdls_own(tmp_path):
    # outputs.is_previous_output knows the animations' comment, "dmdl <version> animation",
    # whatever the version that wrote it; a GIF or MP4 without it is not dmdl's
    from dmdl.io.outputs import is_previous_output

    gif, mp4, other = tmp_path / "a.gif", tmp_path / "a.mp4", tmp_path / "b.gif"
    gif.write_bytes(b"GIF89a" + b"\x00" * 100 + b"dmdl 0.0.1 animation" + b"\x00" * 100)
    mp4.write_bytes(b"\x00\x00\x00\x20ftypisom" + b"\x00" * 200_000 + b"comment\x00dmdl 9.9 animation")
    other.write_bytes(b"GIF89a" + b"\x00" * 100 + b"made by dmdl, by hand")
    assert is_previous_output(gif, "plot") and is_previous_output(mp4, "plot")
    assert not is_previous_output(other, "plot")
