"""Kept verdicts (dmdl.checker.verdicts): an unchanged script is answered without re-checking,
and anything that could change the answer makes dmdl check again.

Each test gives the processes their own private cache (``XDG_CACHE_HOME``).  A kept answer
must be the answer: the same stdout, stderr and exit code as a fresh check, for valid and
rejected scripts alike.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"


def _dmdl(tmp_path: Path, *args: str, env_extra: dict[str, str] | None = None, importtime: bool = False):
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"))
    env.pop("DMDL_NO_CACHE", None)
    env.update(env_extra or {})
    (tmp_path / "cache").mkdir(mode=0o700, exist_ok=True)
    cmd = [sys.executable, *(["-X", "importtime"] if importtime else []), "-m", "dmdl", *args]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)


def _checker_imported(proc: subprocess.CompletedProcess[str]) -> bool:
    return any(line.rstrip().endswith("dmdl.checker.check") for line in proc.stderr.splitlines()
               if line.startswith("import time:"))


def _without_importtime(text: str) -> str:
    return "\n".join(line for line in text.splitlines() if not line.startswith("import time:"))


@pytest.mark.parametrize("script", ["swingup.chor", "invalid/sampled_unstable.chor"])
@pytest.mark.parametrize("json_flag", [[], ["--json"]])
def test_a_kept_verdict_is_the_fresh_answer_and_needs_no_checker(tmp_path, script, json_flag):
    path = tmp_path / Path(script).name
    path.write_bytes((SCRIPTS / script).read_bytes())
    first = _dmdl(tmp_path, "check", path.name, *json_flag, importtime=True)
    second = _dmdl(tmp_path, "check", path.name, *json_flag, importtime=True)
    assert _checker_imported(first) and not _checker_imported(second)
    assert (second.returncode, second.stdout) == (first.returncode, first.stdout)
    assert _without_importtime(second.stderr) == _without_importtime(first.stderr)
    assert first.returncode == (0 if script == "swingup.chor" else 1)


def test_a_changed_script_or_option_is_checked_afresh(tmp_path):
    path = tmp_path / "s.chor"
    path.write_bytes((SCRIPTS / "swingup.chor").read_bytes())
    assert _dmdl(tmp_path, "check", "s.chor").returncode == 0
    # the same bytes but one: the bound below what the swing-up needs is rejected, not remembered
    path.write_text(path.read_text().replace("run settle, pump, balance for 20 s", "run settle, pump, balance for 2.5 s"))
    changed = _dmdl(tmp_path, "check", "s.chor", importtime=True)
    assert _checker_imported(changed) and changed.returncode == 1 and "fails-nominal" in changed.stderr
    for opts in (["--delay", "1"], ["--json"]):
        assert _checker_imported(_dmdl(tmp_path, "check", "s.chor", *opts, importtime=True))
    # an environment variable that changes the numbers (the integrator) is part of the key
    assert _checker_imported(_dmdl(tmp_path, "check", "s.chor", env_extra={"DMDL_NATIVE": "0"}, importtime=True))


def test_nothing_is_kept_with_dmdl_no_cache(tmp_path):
    path = tmp_path / "s.chor"
    path.write_bytes((SCRIPTS / "torus.chor").read_bytes())
    for _ in range(2):
        proc = _dmdl(tmp_path, "check", "s.chor", env_extra={"DMDL_NO_CACHE": "1"}, importtime=True)
        assert proc.returncode == 0 and _checker_imported(proc)
    assert not (tmp_path / "cache" / "dmdl" / "verdicts").exists()


def test_a_verdict_file_another_user_could_have_written_is_never_read(tmp_path):
    path = tmp_path / "s.chor"
    path.write_bytes((SCRIPTS / "torus.chor").read_bytes())
    assert _dmdl(tmp_path, "check", "s.chor").returncode == 0
    (kept,) = (tmp_path / "cache" / "dmdl" / "verdicts").iterdir()
    kept.write_text(kept.read_text().replace('"code":0', '"code":1'))  # a forged verdict...
    kept.chmod(0o664)  # ...in a file the group could have written
    proc = _dmdl(tmp_path, "check", "s.chor", importtime=True)
    assert proc.returncode == 0 and _checker_imported(proc)


PLUGIN = '''
from dmdl.plants import Plant

class Drift(Plant):
    name = "drift_verdict"
    state_names = ("q", "q_dot")
    defaults = {"w": 2.0}
    default_u_max = (BOUND,)

    @staticmethod
    def equations(x, u, k, m):
        return (x[1], -k.w * x[0] - x[1] + u[0])

    def _equilibria(self):
        return {"rest": [0.0, 0.0]}
'''


def test_a_changed_plugin_invalidates_the_verdict(tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    (site / "drift_plugin.py").write_text(PLUGIN.replace("BOUND", "5.0"))
    info = site / "driftpkg-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: driftpkg\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text("[dmdl.plants]\ndrift_verdict = drift_plugin:Drift\n")
    (tmp_path / "d.chor").write_text(
        "plant drift_verdict\n  rate 50 Hz\n  start at {q: 0.1}\npoint rest = {q: 0}\n"
        "atom settle = hold rest with lqr(Q = diag(1, 1))\nrun settle for 2 s\n")
    env = {"PYTHONPATH": str(site)}
    assert _dmdl(tmp_path, "check", "d.chor", env_extra=env).returncode == 0
    assert not _checker_imported(_dmdl(tmp_path, "check", "d.chor", env_extra=env, importtime=True))
    # the plugin's source changes (an editable install, say): its module is part of the verdict
    import time

    time.sleep(0.01)
    (site / "drift_plugin.py").write_text(PLUGIN.replace("BOUND", "-1.0"))  # an invalid bound now
    proc = _dmdl(tmp_path, "check", "d.chor", env_extra=env, importtime=True)
    assert _checker_imported(proc) and proc.returncode == 1


def test_run_skips_only_the_nominal_simulation_a_kept_verdict_passed(tmp_path, monkeypatch):
    # in process: with a kept verdict the nominal simulation is not run again; without one it is
    import dmdl.checker.nominal as nominal
    from dmdl.cli import main

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("DMDL_NO_CACHE", raising=False)
    (tmp_path / "cache").mkdir(mode=0o700)
    script = tmp_path / "torus.chor"
    script.write_bytes((SCRIPTS / "torus.chor").read_bytes())
    calls = []
    real = nominal.simulate
    monkeypatch.setattr(nominal, "simulate", lambda plan, *a, **k: calls.append(1) or real(plan, *a, **k))
    assert main(["run", str(script)]) == 0 and len(calls) == 1  # checked, simulated, kept
    assert main(["run", str(script)]) == 0 and len(calls) == 1  # proven: not simulated again
    script.write_text(script.read_text() + "\n# an edit\n")
    assert main(["run", str(script)]) == 0 and len(calls) == 2  # changed: simulated again
