"""Shared helpers: run the real CLI as a user would."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"


def dmdl(*args: str, timeout: float = 300, check: bool = False, **kw) -> subprocess.CompletedProcess:
    """``python -m dmdl ARGS`` with output captured (never on a terminal: plain output)."""
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    proc = subprocess.run([sys.executable, "-m", "dmdl", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=kw.pop("cwd", ROOT), env=env, **kw)
    if check and proc.returncode != 0:
        raise AssertionError(f"dmdl {' '.join(args)} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}")
    return proc


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def run_json(script: str, tmp_path: Path, *extra: str) -> tuple[dict, list[dict[str, str]], subprocess.CompletedProcess]:
    log = tmp_path / f"{Path(script).stem}.csv"
    proc = dmdl("run", str(SCRIPTS / script), "--json", "--log", str(log), *extra)
    assert proc.stdout.strip(), proc.stderr
    return json.loads(proc.stdout), read_csv(log), proc


@pytest.fixture
def scripts_dir() -> Path:
    return SCRIPTS


def start_run_on(device: str, script: Path, log: Path, *extra: str) -> subprocess.Popen:
    """``dmdl run SCRIPT --device DEVICE --json --log LOG ...`` started in the background, its
    output unbuffered (the rig tests signal it and read its summary)."""
    args = [sys.executable, "-m", "dmdl", "run", str(script), "--device", device, "--json", "--log", str(log),
            *extra]
    return subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


def finish_run(proc: subprocess.Popen, timeout: float) -> tuple[str, str]:
    """A background ``dmdl run``'s (stdout, stderr); killed, and the test failed, if it hangs."""
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"dmdl run hung (killed after {timeout} s); stderr:\n{err}") from None


@pytest.fixture(scope="session")
def built_wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """dmdl's wheel, built once from this tree with pip (the packaging and view tests install it)."""
    wheels = tmp_path_factory.mktemp("wheels")
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(ROOT)],
                           capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stderr
    (wheel,) = wheels.glob("dmdl-*.whl")
    return wheel


def run_quiet(script: Path, log: Path, *extra: str) -> int:
    """``dmdl run SCRIPT --log LOG ...`` in this process, its output swallowed; the exit code."""
    import contextlib
    import io

    from dmdl.cli import main

    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        return main(["run", str(script), "--log", str(log), *extra])


def col(rows: list[dict[str, str]], name: str) -> np.ndarray:
    """A CSV log's column as floats."""
    return np.array([float(r[name]) for r in rows])


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a, dtype=float) + math.pi) % (2 * math.pi) - math.pi


def link_disturbed(summary: dict, period: float) -> bool:
    """Did the host's loop miss its timing on a rig (the machine was busy)?  A SAMPLE gap over
    1.5 periods, or a SAMPLE-to-COMMAND latency over half a period (the summary's link stats)."""
    lk = summary.get("link") or {}
    lat = (lk.get("latency_ms") or {}).get("max")
    return bool(lk.get("sample_gaps")) or (lat is not None and lat > 0.5 * period * 1e3)
