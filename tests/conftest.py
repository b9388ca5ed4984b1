"""Shared helpers: run the real CLI as a user would."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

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
