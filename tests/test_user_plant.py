"""The worked extension, examples/user_plant, installed into a fresh virtual environment.

A real ``pip install`` of the example package (a DC-motor-driven Furuta pendulum and the
``motor_energy`` controller, both through entry points) into a new venv, then the real CLI of
that venv: ``dmdl plants`` lists the plant with its distribution, ``dmdl controllers`` the
controller, and ``dmdl check`` and ``dmdl run`` on the package's script complete, with the plant
integrated on the compiled path (its equations compiled on first use).

The venv gets dmdl and its dependencies from the environment running the tests (a ``.pth`` file
that adds this interpreter's site-packages), so nothing is downloaded; the example itself is
built and installed by pip as a user would install it.
"""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "user_plant"

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def venv(tmp_path_factory):
    if shutil.which(os.environ.get("CC") or "cc") is None:
        pytest.skip("no C compiler: the compiled path cannot be shown")
    where = tmp_path_factory.mktemp("user_plant")
    env_dir = where / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env_dir)], check=True)
    python = env_dir / "bin" / "python"
    purelib = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    # dmdl and its dependencies: this interpreter's site-packages, processed as site dirs (so
    # that an editable dmdl's own .pth finder works there too)
    dirs = [d for d in site.getsitepackages() + [site.getusersitepackages()] if os.path.isdir(d)]
    Path(purelib, "_dmdl_test_parent.pth").write_text(
        "import site; " + "; ".join(f"site.addsitedir({d!r})" for d in dirs) + "\n")
    # build the example in a copy: pip writes build/ and *.egg-info into the source tree
    src = where / "src"
    shutil.copytree(EXAMPLE, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    install = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-build-isolation",
         "--no-index", "-q", str(src)], capture_output=True, text=True, timeout=600)
    assert install.returncode == 0, install.stdout + install.stderr
    env = dict(os.environ, XDG_CACHE_HOME=str(where / "cache"), COLUMNS="200")
    env.pop("PYTHONPATH", None)
    env.pop("DMDL_NATIVE", None)
    return python, env, where


def _dmdl(venv, *args: str) -> subprocess.CompletedProcess[str]:
    python, env, where = venv
    return subprocess.run([str(python), "-m", "dmdl", *args], capture_output=True, text=True, env=env,
                          cwd=where, timeout=600)


def test_the_installed_plant_is_listed_with_its_distribution(venv):
    out = _dmdl(venv, "plants")
    assert out.returncode == 0, out.stderr
    assert "dc_furuta" in out.stdout and "furuta-lab 1.0.0" in out.stdout
    rec = json.loads(_dmdl(venv, "plants", "dc_furuta", "--json").stdout)
    assert rec["origin"] == "furuta-lab 1.0.0" and rec["class"] == "furuta_lab.plant:DCFuruta"
    assert rec["inputs"] == ["V"] and rec["input_unit"] == "V"
    assert rec["integrator"].startswith("compiled on first use"), rec["integrator"]
    ctl = _dmdl(venv, "controllers")
    assert ctl.returncode == 0 and "motor_energy" in ctl.stdout and "furuta-lab" in ctl.stdout


def test_the_examples_script_checks_and_runs_on_the_compiled_path(venv):
    python, env, where = venv
    script = subprocess.run([str(python), "-c", "import furuta_lab, pathlib; "
                             "print(pathlib.Path(furuta_lab.__file__).with_name('swingup.chor'))"],
                            capture_output=True, text=True, env=env, check=True).stdout.strip()
    check = _dmdl(venv, "check", script)
    assert check.returncode == 0, check.stdout + check.stderr
    assert "ok:" in check.stdout
    run = _dmdl(venv, "run", script, "--json")
    assert run.returncode == 0, run.stdout + run.stderr
    result = json.loads(run.stdout)
    assert result["status"] == "completed"
    assert result["integrator"] == "native"
    modes = [t["to"] for t in result["transitions"]]
    assert "balance" in modes  # the motor_energy swing-up handed the link to dmdl's LQR
    final = result["final_state"]
    assert abs(((final["theta2"] + 3.141592653589793) % 6.283185307179586) - 3.141592653589793) < 1e-3
    assert result["max_abs_u"] <= 12.0  # the bound of the script, in volts
    libs = list((where / "cache" / "dmdl" / "models").glob("*.so"))
    assert len(libs) == 1  # compiled once, into the private cache
