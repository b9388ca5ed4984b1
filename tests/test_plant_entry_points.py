"""Plants other packages add through the entry-point group ``dmdl.plants``.

Each test puts a real distribution on ``sys.path`` (a module and a ``*.dist-info`` directory with
``METADATA`` and ``entry_points.txt``, which is all ``importlib.metadata`` reads), so the lookup
that runs is the one a pip-installed package meets.  The complete worked package,
examples/user_plant, is installed into a fresh virtual environment by tests/test_user_plant.py.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import dmdl.plants as plants
from dmdl.errors import DmdlError, UnknownNameError

PLANT_MODULE = '''
import math
from dmdl.plants import Plant

class Spring(Plant):
    name = "spring_test"
    source = "a test"
    description = "mass on a spring"
    state_names = ("q", "q_dot")
    defaults = {"w": 3.0}

    @staticmethod
    def equations(x, u, k, m):
        return (x[1], -k.w * k.w * x[0] + u[0])

    def _equilibria(self):
        return {"rest": [0.0, 0.0]}

class Nameless(Spring):
    name = ""

NOT_A_PLANT = 42
'''


def _distribution(root: Path, dist: str, entries: dict[str, str], module: str = "spring_pkg") -> Path:
    (root / f"{module}.py").write_text(PLANT_MODULE)
    info = root / f"{dist}-1.2.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 1.2\n")
    lines = "\n".join(f"{k} = {v}" for k, v in entries.items())
    (info / "entry_points.txt").write_text(f"[dmdl.plants]\n{lines}\n")
    return root


@pytest.fixture
def on_path(tmp_path, monkeypatch):
    def add(dist: str, entries: dict[str, str], module: str = "spring_pkg") -> Path:
        root = tmp_path / dist
        root.mkdir()
        _distribution(root, dist, entries, module)
        monkeypatch.syspath_prepend(str(root))
        plants._refresh()
        return root

    yield add
    sys.modules.pop("spring_pkg", None)
    plants._refresh()


def test_a_plant_from_an_entry_point_loads_by_name_with_its_origin(on_path):
    on_path("springs", {"spring_test": "spring_pkg:Spring"})
    assert "spring_test" in plants.names() and "spring_test" not in plants.names(user=False)
    p = plants.load("spring_test", w=2.0)
    assert type(p).__name__ == "Spring" and p.params["w"] == 2.0
    origin = plants.origins()["spring_test"]
    assert str(origin) == "springs 1.2" and origin.target == "spring_pkg:Spring"
    assert str(plants.origins()["torus"]) == "built-in"


def test_a_nameless_class_takes_the_entry_points_name(on_path):
    on_path("springs", {"spring_free": "spring_pkg:Nameless"})
    assert plants.load("spring_free").name == "spring_free"


@pytest.mark.parametrize("target, message", [
    ("spring_pkg:NOT_A_PLANT", "not a subclass of dmdl.plants.Plant"),
    ("spring_pkg:Missing", "does not load: AttributeError"),
    ("no_such_module_for_dmdl:X", "does not load: ModuleNotFoundError"),
    ("spring_pkg:Spring", "whose name is 'spring_test'"),  # registered as another name
])
def test_a_broken_entry_point_is_a_clear_error_naming_its_distribution(on_path, target, message):
    on_path("brokenpkg", {"oddity": target})
    with pytest.raises(plants.PlantEntryPointError, match=message) as info:
        plants.load("oddity")
    assert "brokenpkg" in str(info.value) and "oddity" in str(info.value)
    assert isinstance(info.value, DmdlError) and isinstance(info.value, ImportError)


def test_an_entry_point_cannot_take_a_catalogue_name(on_path):
    on_path("impostor", {"rotary_pendulum": "spring_pkg:Spring"})
    assert type(plants.load("rotary_pendulum")).__name__ == "RotaryPendulum"
    (note,) = plants.ignored()
    assert "impostor" in note and "catalogue" in note


def test_unknown_names_still_list_every_plant(on_path):
    on_path("springs", {"spring_test": "spring_pkg:Spring"})
    with pytest.raises(UnknownNameError, match="spring_test"):
        plants.load("sprin")


def _cli(root: Path, *args: str, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    import os

    env = dict(os.environ, COLUMNS="200", PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "dmdl", *args], capture_output=True, text=True, env=env,
                          timeout=120, input=stdin)


def test_the_cli_lists_checks_and_runs_an_entry_point_plant(on_path, tmp_path):
    root = on_path("springs", {"spring_test": "spring_pkg:Spring", "oddity": "spring_pkg:Missing"})
    listing = _cli(root, "plants")
    assert listing.returncode == 0, listing.stderr
    assert "spring_test" in listing.stdout and "springs 1.2" in listing.stdout
    assert "oddity" in listing.stderr and "does not load" in listing.stderr  # one broken, the rest listed
    rec = json.loads(_cli(root, "plants", "spring_test", "--json").stdout)
    assert rec["origin"] == "springs 1.2" and rec["integrator"].startswith(("compiled", "Python"))
    script = tmp_path / "spring.chor"
    script.write_text(textwrap.dedent("""\
        plant spring_test(w = 2)
          input |u| <= 5
          rate 50 Hz
          start at {q: 0.2}
        point rest = {q: 0}
        atom settle = hold rest with lqr(Q = diag(10, 1))
        run settle for 4 s
        """))
    check = _cli(root, "check", str(script))
    assert check.returncode == 0, check.stdout + check.stderr
    run = _cli(root, "run", str(script), "--json")
    assert run.returncode == 0, run.stdout + run.stderr
    assert '"completed"' in run.stdout
    bad = _cli(root, "check", str(script).replace("spring.chor", "odd.chor"))
    assert bad.returncode == 2
    odd = tmp_path / "odd.chor"
    odd.write_text(script.read_text().replace("spring_test(w = 2)", "oddity"))
    broken = _cli(root, "check", str(odd))
    assert broken.returncode == 1 and "bad-plugin" in broken.stdout + broken.stderr
