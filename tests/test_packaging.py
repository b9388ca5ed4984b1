"""The installed wheel works outside the source tree: the grammar ships inside the package."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import pytest

from conftest import SCRIPTS

pytestmark = pytest.mark.slow

PROBE = r"""
import sys, dmdl, importlib.resources as r
from pathlib import Path
here = Path(dmdl.__file__).resolve()
assert str(here).startswith(sys.argv[1]), f"dmdl imported from {here}, not the wheel"
g = r.files("dmdl.grammar") / "dmdl.lark"
assert g.is_file() and str(Path(str(g)).resolve()).startswith(sys.argv[1]), g
from dmdl.checker import check_file
res = check_file(sys.argv[2])
assert res.ok, res.render()
try:
    from dmdl.plants import _native
except ImportError:
    print("native: none")
else:
    from dmdl.plants import load
    from dmdl.plants.sim import SimBackend
    kind = SimBackend(load("rotary_pendulum"), 60).integrator_kind
    print("native:", Path(_native.__file__).resolve(), kind)
from dmdl.cli import main
raise SystemExit(main(["check", sys.argv[2]]))
"""


def test_wheel_installs_and_checks_a_script_outside_the_tree(tmp_path, built_wheel):
    wheel = built_wheel
    target = tmp_path / "site"
    inst = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target),
                           str(wheel)], capture_output=True, text=True, timeout=600)
    assert inst.returncode == 0, inst.stderr
    assert (target / "dmdl" / "grammar" / "dmdl.lark").is_file()
    work = tmp_path / "elsewhere"
    work.mkdir()
    script = work / "swingup.chor"
    script.write_text((SCRIPTS / "swingup.chor").read_text())
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(target)
    probe = subprocess.run([sys.executable, "-c", PROBE, str(target.resolve()), str(script)], cwd=work, env=env,
                           capture_output=True, text=True, timeout=300)
    assert probe.returncode == 0, probe.stdout + probe.stderr
    assert "ok:" in probe.stdout
    # the compiled extensions ship in the wheel whenever they build here (they are optional: an
    # install without a C compiler falls back to Python, and so may this source tree)
    if importlib.util.find_spec("dmdl.plants._native") is not None:
        native = [line for line in probe.stdout.splitlines() if line.startswith("native:")]
        assert native and native[0].startswith(f"native: {target.resolve()}"), probe.stdout
        assert native[0].endswith(" native"), probe.stdout
    # the hold's compiled kernels were dropped (issue 11): dmdl.control is pure Python
    assert not list((target / "dmdl" / "control").glob("_kernels*")), list((target / "dmdl" / "control").iterdir())
