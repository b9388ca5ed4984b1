"""The controller registry (issue 11, item 3): declarations, registration, the entry-point group.

The entry points are real: each test writes a distribution (a package and its
``*.dist-info/METADATA`` + ``entry_points.txt``) into a temporary directory put on the path, where
``importlib.metadata`` finds it exactly as it finds an installed package; the CLI is run in a
subprocess with that directory on ``PYTHONPATH``.  The example package is the one
docs/control.md, "Adding a controller", shows, read from the document.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from dmdl.checker import check_source
from dmdl.control import library
from dmdl.control.library import (
    BUILTIN,
    ControllerEntryPointError,
    ControllerSpec,
    Design,
    DesignRequest,
    ParamSpec,
    PlantRule,
    controller,
    plants_named,
    register,
    unregister,
)
from dmdl.control.swingup import EnergyControl, SwingUpPulse, link_energy, vertical_link
from dmdl.errors import DmdlError, ParameterError, UnknownNameError
from dmdl.plants import load
from dmdl.plants.base import VerticalLink
from dmdl.plants.cart import CartPendulum

ROOT = Path(__file__).resolve().parents[1]
CONTROL_MD = ROOT / "docs" / "control.md"

BUILTINS = ["lqr", "dlqr", "thesis_riccati", "fla", "min_gain", "affine", "swingup", "energy", "dumbbell",
            "bean", "circling"]


# -- the example of docs/control.md ---------------------------------------------------------------


def _fences(section: str) -> list[tuple[str, str]]:
    """``(lang, body)`` of the fenced blocks of docs/control.md's section ``section``."""
    text = CONTROL_MD.read_text(encoding="utf-8")
    start = text.index(f"## {section}\n")
    end = text.find("\n## ", start + 1)
    body = text[start:end if end > 0 else None]
    return [(m.group(1), m.group(2)) for m in re.finditer(r"```(\w+)\n(.*?)```", body, re.S)]


def doc_example() -> tuple[str, dict[str, str], str]:
    """The example module, its entry points (name -> value) and the script, from the docs."""
    fences = _fences("Adding a controller")
    module = next(b for lang, b in fences if lang == "python")
    eps_block = next(b for lang, b in fences if lang == "text" and "dmdl.controllers" in b)
    eps = {k.strip(): v.strip().strip('"') for k, _, v in
           (line.partition("=") for line in eps_block.splitlines()[1:] if "=" in line)}
    script = next(b for lang, b in fences if lang == "text" and b.startswith("plant "))
    return module, eps, script


def make_distribution(site: Path, dist: str, version: str, modules: dict[str, str],
                      entry_points: dict[str, str]) -> Path:
    """A distribution as pip leaves it in site-packages: its modules and a dist-info with
    METADATA and the ``dmdl.controllers`` entry points."""
    site.mkdir(parents=True, exist_ok=True)
    for name, source in modules.items():
        (site / f"{name}.py").write_text(source, encoding="utf-8")
    info = site / f"{dist.replace('-', '_')}-{version}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: {version}\n", encoding="utf-8")
    lines = "".join(f"{k} = {v}\n" for k, v in entry_points.items())
    (info / "entry_points.txt").write_text(f"[{library.ENTRY_POINT_GROUP}]\n{lines}", encoding="utf-8")
    return site


def run_dmdl(site: Path, *args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(site), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["DMDL_NO_CACHE"] = "1"
    return subprocess.run([sys.executable, "-m", "dmdl", *args], capture_output=True, text=True, timeout=300,
                          env=env, cwd=cwd or site)


@pytest.fixture
def on_path(monkeypatch):
    """Put a directory on sys.path for this process's importlib.metadata, and forget it after."""
    added: list[Path] = []

    def add(site: Path) -> None:
        monkeypatch.syspath_prepend(str(site))
        added.append(site)
        library.rescan()

    yield add
    for site in added:
        for name in [m for m, mod in sys.modules.items()
                     if str(site) in str(getattr(mod, "__file__", None) or "")]:
            del sys.modules[name]
    monkeypatch.undo()
    library.rescan()


@pytest.fixture
def example_site(tmp_path: Path) -> Path:
    module, eps, _ = doc_example()
    assert eps == {"place": "place_ctrl:PLACE"}
    site = tmp_path / "site"
    (site / "place_ctrl").mkdir(parents=True)
    (site / "place_ctrl" / "__init__.py").write_text(module, encoding="utf-8")
    return make_distribution(site, "place-ctrl", "1.0", {}, eps)


def _request(plant_name: str, point: str, kind: str = "hold", **params) -> DesignRequest:
    plant = load(plant_name)
    x = plant.equilibrium(point)
    return DesignRequest(plant=plant, kind=kind, source=x, target=x, u_max=plant.u_max, rate_hz=60.0,
                         params=params)


# -- the declarations of dmdl's own controllers ---------------------------------------------------


def test_builtin_declarations_live_next_to_their_mathematics() -> None:
    assert library.names()[:len(BUILTINS)] == BUILTINS
    homes = {"lqr": "lqr", "thesis_riccati": "lqr", "dlqr": "sampled", "fla": "fla", "min_gain": "mingain",
             "affine": "affine", "swingup": "swingup", "energy": "swingup", "dumbbell": "pulses", "bean": "pulses",
             "circling": "circling"}
    for name in BUILTINS:
        s = library.spec(name)
        assert s.name == name and library.origin(name) == BUILTIN
        assert s.build.__module__ == f"dmdl.control.{homes[name]}", name
        assert s.kinds <= library.ATOM_KINDS and s.moves and s.doc
        for p in s.params.values():
            assert p.kind in library.PARAM_UNITS
    assert library.spec("swingup").params["h"].unit == "s"
    assert library.spec("circling").params["upright_tol"].unit == "rad"
    # the library module is the registry: no builder lives there any more
    assert not [n for n in vars(library) if n.startswith("_build")]


def test_plants_are_asked_by_capability_or_named_when_specific() -> None:
    swing, turn, circ = library.spec("swingup"), library.spec("dumbbell"), library.spec("circling")
    assert swing.plants is not None and swing.plants.names is None  # a rule on the plant's physics
    assert turn.plants is not None and turn.plants.names is None
    assert circ.plants is not None and circ.plants.names == frozenset({"rotary_double_pendulum"})
    assert swing.refuses_plant(load("rotary_pendulum")) is None and swing.refuses_plant(load("cart_pendulum")) is None
    assert "pendulum has no single vertical link" in (swing.refuses_plant(load("pendulum")) or "")
    assert "m2l2 = -0.1" in (swing.refuses_plant(load("rotary_pendulum", m2l2=-0.1)) or "")
    assert turn.refuses_plant(load("pendulum", damping=0.3)) is None
    assert "plant pendulum" in (turn.refuses_plant(load("counter")) or "")
    assert "plant rotary_double_pendulum" in (circ.refuses_plant(load("rotary_pendulum")) or "")


def test_loading_the_registry_imports_no_scipy() -> None:
    code = ("import sys\nfrom dmdl.control import library\nlist(library.CONTROLLERS)\n"
            "assert all(library.spec(n).doc for n in library.names())\n"
            "print('scipy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_a_declaration_is_checked() -> None:
    def build(req: DesignRequest) -> Design:
        raise AssertionError("not called")

    good = dict(kinds=frozenset({"hold"}), params={}, build=build, doc="d", moves="m")
    for bad, match in [({"name": "2fast"}, "name"), ({"name": "x", "kinds": frozenset({"jump"})}, "kinds"),
                       ({"name": "x", "moves": ""}, "moves"), ({"name": "x", "doc": " "}, "doc"),
                       ({"name": "x", "params": {"a b": ParamSpec("number")}}, "parameter name"),
                       ({"name": "x", "params": {"a": 1.0}}, "ParamSpec"), ({"name": "x", "build": 3}, "build")]:
        with pytest.raises(ParameterError, match=match) as e:
            ControllerSpec(**{**good, **bad})  # type: ignore[arg-type]
        assert e.value.code == "bad-controller"
    with pytest.raises(ParameterError, match="kind"):
        ParamSpec("weight")
    # plant names become a rule by name
    s = ControllerSpec("x", frozenset({"hold"}), {}, build, "d", plants=frozenset({"pendulum"}),  # type: ignore[arg-type]
                       moves="m")
    assert s.plants is not None and s.plants.names == frozenset({"pendulum"})


# -- registering a controller in Python -----------------------------------------------------------


def _gentle(name: str = "gentle_hold") -> ControllerSpec:
    @controller(name, kinds={"hold"}, doc="LQR with a scalar weight", moves="holds what lqr holds",
                params={"q": ParamSpec("number", 1.0, "state weight", check=lambda v: None if v > 0 else "> 0")},
                plants=PlantRule("plants with one input", lambda plant: plant.n_inputs == 1))
    def build(req: DesignRequest) -> Design:
        from dmdl.control.hold import hold_design
        from dmdl.control.lqr import lqr

        A, B, _ = req.linearization()
        k, S, _E = lqr(A, B, float(req.params["q"]) * np.eye(req.plant.n_states), np.eye(1))
        return hold_design(req, k, S, A=A, B=B)

    return build


def test_register_a_controller_and_use_it_in_a_script() -> None:
    decl = _gentle()
    assert register(decl) is decl
    try:
        assert register(decl) is decl  # the same declaration again: nothing happens
        assert "gentle_hold" in library.CONTROLLERS and library.names()[-1] == "gentle_hold"
        assert library.origin("gentle_hold") == __name__
        r = check_source("plant pendulum\natom hang = hold down with gentle_hold(q = 2) for 2 s\nrun hang\n")
        assert r.ok, r.render()
        r = check_source("plant pendulum\natom hang = hold down with gentle_hold(q = -2) for 2 s\nrun hang\n")
        assert [d.code for d in r.diagnostics if d.severity == "error"][:1] == ["bad-parameter"], r.render()
        assert "q: > 0" in r.render()
        r = check_source("plant pendulum\natom hang = hold down with gentle_hold(w = 2) for 2 s\nrun hang\n")
        assert "unknown-parameter" in [d.code for d in r.diagnostics], r.render()
        # a plant its rule refuses
        with pytest.raises(ParameterError, match="plants with one input") as e:
            plant = load("torus")
            x = plant.equilibria[next(iter(plant.equilibria))] if plant.equilibria else np.zeros(plant.n_states)
            library.design("gentle_hold", DesignRequest(plant=plant, kind="hold", source=x, target=x,
                                                        u_max=plant.u_max, rate_hz=60.0, params={}))
        assert e.value.code == "wrong-plant"
    finally:
        unregister("gentle_hold")
    assert "gentle_hold" not in library.CONTROLLERS


def test_a_name_is_never_shared() -> None:
    with pytest.raises(ParameterError, match="lqr is already a built-in controller of dmdl") as e:
        register(_gentle("lqr"))
    assert e.value.code == "controller-collision"
    first = register(_gentle("gentle_two"))
    try:
        with pytest.raises(ParameterError, match="already the controller registered by") as e:
            register(_gentle("gentle_two"))
        assert e.value.code == "controller-collision"
        assert library.spec("gentle_two") is first
    finally:
        unregister("gentle_two")
    with pytest.raises(ParameterError, match="reserved word"):
        register(_gentle("hold"))
    with pytest.raises(ParameterError, match="not a controller given to register"):
        unregister("lqr")


def test_a_failing_user_builder_is_a_design_error() -> None:
    @controller("crashy", kinds={"hold"}, doc="d", moves="m")
    def crashy(req: DesignRequest) -> Design:
        raise KeyError("oops")

    register(crashy, origin="my lab")
    try:
        r = check_source("plant pendulum\natom hang = hold down with crashy() for 2 s\nrun hang\n")
        errs = [d for d in r.diagnostics if d.severity == "error"]
        assert errs and errs[0].code == "design-failed", r.render()
        assert "crashy (my lab): design failed: KeyError" in errs[0].message
        assert library.origin("crashy") == "my lab"
    finally:
        unregister("crashy")


# -- the entry-point group dmdl.controllers --------------------------------------------------------


def test_the_documented_example_installs_through_its_entry_point(example_site: Path, on_path) -> None:
    _, _, script = doc_example()
    on_path(example_site)
    assert "place" in library.CONTROLLERS
    assert library.origin("place") == "place-ctrl 1.0"
    s = library.spec("place")
    assert s.params["poles"].required and s.kinds == frozenset({"hold"})
    r = check_source(script, "hang.chor")
    assert r.ok, r.render()
    bad = check_source(script.replace("[-2, -3]", "[2, -3]"), "hang.chor")
    assert "bad-parameter" in [d.code for d in bad.diagnostics], bad.render()
    assert "expected poles < 0" in bad.render()
    shape = check_source(script.replace("[-2, -3]", "[-2, -3, -4]"), "hang.chor")
    assert "wrong-shape" in [d.code for d in shape.diagnostics], shape.render()


def test_dmdl_controllers_and_dmdl_run_see_the_entry_point(example_site: Path) -> None:
    _, _, script = doc_example()
    (example_site / "hang.chor").write_text(script, encoding="utf-8")
    listing = run_dmdl(example_site, "controllers", "--json")
    assert listing.returncode == 0, listing.stderr
    recs = {r["name"]: r for r in json.loads(listing.stdout)}
    assert list(recs)[:len(BUILTINS)] == BUILTINS
    assert recs["place"]["origin"] == "place-ctrl 1.0" and recs["lqr"]["origin"] == BUILTIN
    assert "pendulum" in recs["place"]["plants"] and recs["place"]["plants_rule"] == "plants with one input"
    table = run_dmdl(example_site, "controllers")
    assert table.returncode == 0 and "origin" in table.stdout and "place-ctrl 1.0" in table.stdout, table.stdout
    one = run_dmdl(example_site, "controllers", "place")
    assert one.returncode == 0 and "origin: place-ctrl 1.0" in one.stdout and "poles" in one.stdout, one.stdout
    run = run_dmdl(example_site, "run", "hang.chor", "--json")
    assert run.returncode == 0, run.stdout + run.stderr
    assert json.loads(run.stdout)["status"] == "completed"


BROKEN_MODULE = '''
from dmdl.control.library import ControllerSpec, Design, DesignRequest

def _build(req: DesignRequest) -> Design:
    raise AssertionError("never designed")

def fake_lqr() -> ControllerSpec:
    return ControllerSpec("lqr", frozenset({"hold"}), {}, _build, "an impostor", moves="none")

def makes_good() -> ControllerSpec:
    return ControllerSpec("good_one", frozenset({"hold"}), {}, _build, "a good one", moves="none")

def named_wrong() -> ControllerSpec:
    return ControllerSpec("other_name", frozenset({"hold"}), {}, _build, "mislabelled", moves="none")

NOT_A_SPEC = 42
'''


@pytest.fixture
def broken_site(tmp_path: Path) -> Path:
    return make_distribution(tmp_path / "site", "shaky-ctrl", "0.3", {
        "shaky_ctrl": BROKEN_MODULE,
        "shaky_boom": "raise RuntimeError('cannot start without a licence file')\n",
    }, {
        "good_one": "shaky_ctrl:makes_good",
        "no_module": "shaky_nowhere:X",
        "no_attr": "shaky_ctrl:MISSING",
        "boom": "shaky_boom:X",
        "not_spec": "shaky_ctrl:NOT_A_SPEC",
        "mislabelled": "shaky_ctrl:named_wrong",
        "lqr": "shaky_ctrl:fake_lqr",
    })


def test_broken_entry_points_are_clear_errors(broken_site: Path, on_path) -> None:
    on_path(broken_site)
    assert library.origin("good_one") == "shaky-ctrl 0.3"
    assert library.spec("good_one").doc == "a good one"  # a factory of no arguments
    usable = list(library.CONTROLLERS)
    assert "good_one" in usable and not {"no_module", "no_attr", "boom", "not_spec", "mislabelled"} & set(usable)
    for name, match in [("no_module", "does not load: ModuleNotFoundError"),
                        ("no_attr", "does not load: AttributeError"),
                        ("boom", "does not load: RuntimeError: cannot start without a licence file"),
                        ("not_spec", "not a controller declaration"),
                        ("mislabelled", "declares the controller 'other_name'")]:
        with pytest.raises(ControllerEntryPointError, match=match) as e:
            library.spec(name)
        msg = str(e.value)
        assert "shaky-ctrl" in msg and f"the entry point {name} = " in msg, msg
        assert e.value.code == "bad-plugin" and isinstance(e.value, DmdlError)
    # the built-in keeps its name; the impostor is refused, with a message
    assert library.spec("lqr").doc.startswith("standard LQR") and library.origin("lqr") == BUILTIN
    notes = library.ignored()
    assert any("shaky-ctrl's controller 'lqr'" in n and "built-in controller of dmdl" in n for n in notes), notes
    # the checker locates a broken controller at its name, with the plugin's error
    r = check_source("plant pendulum\natom hang = hold down with boom() for 2 s\nrun hang\n", "b.chor")
    err = next(d for d in r.diagnostics if d.severity == "error")
    assert err.code == "bad-plugin" and "licence file" in err.message, r.render()
    assert (err.span.line, err.span.column) == (2, 28), r.render()
    with pytest.raises(UnknownNameError):
        library.spec("not_there_at_all")


def test_the_cli_reports_broken_entry_points_without_a_traceback(broken_site: Path) -> None:
    listing = run_dmdl(broken_site, "controllers")
    assert listing.returncode == 0, listing.stderr
    assert "good_one" in listing.stdout and "shaky-ctrl 0.3" in listing.stdout
    assert "Traceback" not in listing.stderr
    for name in ("no_module", "no_attr", "boom", "not_spec", "mislabelled"):
        assert f"the entry point {name} = " in listing.stderr, listing.stderr
    assert "is refused: lqr is already a built-in controller of dmdl" in listing.stderr
    one = run_dmdl(broken_site, "controllers", "boom")
    assert one.returncode == 2 and "Traceback" not in one.stderr
    assert "error: the entry point boom = 'shaky_boom:X' of shaky-ctrl 0.3" in one.stderr, one.stderr
    (broken_site / "b.chor").write_text("plant pendulum\natom hang = hold down with no_attr() for 2 s\nrun hang\n")
    check = run_dmdl(broken_site, "check", "b.chor")
    assert check.returncode == 1 and "error[bad-plugin]" in check.stdout + check.stderr
    assert "Traceback" not in check.stdout + check.stderr


# -- swing-up asks the plant ----------------------------------------------------------------------


class ReorderedCart(CartPendulum):
    """The cart pendulum (3.19) with its states in another order, (theta2, theta2dot, theta1,
    theta1dot), and other equilibrium names: a plant the swing-up knows only through
    vertical_link()."""

    name = "reordered_cart"
    state_names = ("theta2", "theta2_dot", "theta1", "theta1_dot")
    angles = ("theta2", "theta1")
    _P = np.array([2, 3, 0, 1])  # the cart's state from this one's

    def _f(self, x, u):
        return super()._f(x[:, self._P], u)[:, self._P]

    def _f1(self, x, u):
        return self._f(x[None, :], u[None, :])[0]

    _jacobian = None  # the complex step, on the reordered field (overriding _f: the Python path)

    def _equilibria(self):
        return {"top": [0.0, 0.0, 0.0, 0.0], "bottom": [np.pi, 0.0, 0.0, 0.0]}

    def vertical_link(self):
        return VerticalLink(angle=0, rate=1, w0sq=1.0, up="top", down="bottom")


def test_swingup_asks_the_plant_for_its_link() -> None:
    plant, cart = ReorderedCart(), load("cart_pendulum")
    link = vertical_link(plant)
    assert (link.angle, link.rate, link.up, link.down) == (0, 1, "top", "bottom")
    E, E_cart = link_energy(plant), link_energy(cart)
    rng = np.random.default_rng(3)
    for _ in range(20):
        xc = rng.normal(size=4)
        assert E(xc[[2, 3, 0, 1]]) == pytest.approx(E_cart(xc), abs=1e-15)
    assert E(plant.equilibrium("top")) == pytest.approx(1.0) and E(plant.equilibrium("bottom")) == pytest.approx(-1.0)
    # the same pulse law on the same physics: the same inputs along the same (reordered) states
    a, b = SwingUpPulse(plant, h=0.2), SwingUpPulse(cart, h=0.2)
    xa, xb = np.array([np.pi - 0.05, 0.0, 0.0, 0.0]), np.array([0.0, 0.0, np.pi - 0.05, 0.0])
    a.reset(0.0, xa)
    b.reset(0.0, xb)
    for k in range(120):
        t = k / 60.0
        ua, ub = a(t, xa), b(t, xb)
        assert ua[0] == ub[0], k
        xa = xa + plant.f(xa, ua) / 60.0
        xb = xb + cart.f(xb, ub) / 60.0
    assert a.pulses == b.pulses > 0
    EnergyControl(plant)  # the energy law takes it too
    with pytest.raises(ParameterError, match="arm term"):
        EnergyControl(plant, arm=(0.1, 0.1))  # the arm term acts on states 0 and 1: here the link's
    # and the registry's rule accepts it, the move predicate uses its equilibrium names
    s = library.spec("swingup")
    assert s.refuses_plant(plant) is None
    req = DesignRequest(plant=plant, kind="move", source=plant.equilibrium("bottom"), target=plant.equilibrium("top"),
                        u_max=plant.u_max, rate_hz=60.0, params={})
    assert s.refuses(req) is None
    req.source, req.target = req.target, req.source
    assert "must end at top" in (s.refuses(req) or "")


def test_a_plant_without_a_link_is_refused_by_the_swingup_laws() -> None:
    for cls in (SwingUpPulse, EnergyControl):
        with pytest.raises(ParameterError, match="rotary_double_pendulum has no single vertical link") as e:
            cls(load("rotary_double_pendulum"))
        assert e.value.code == "wrong-plant"
    r = check_source(textwrap.dedent("""\
        plant pendulum
        atom rise = move down -> up with swingup() until near up within 0.1
        run rise
        """))
    wrong = [d for d in r.diagnostics if d.code == "wrong-controller"]
    assert wrong and "swingup swings up a single vertical link (4.35): pendulum has no single vertical link" \
        in wrong[0].message, r.render()


def test_plants_named_refuses_others_by_name() -> None:
    rule = plants_named("rotary_double_pendulum")
    assert rule.refuses("circling", load("rotary_pendulum")) == \
        "circling is for plant rotary_double_pendulum, not rotary_pendulum"
    assert rule.refuses("circling", load("rotary_double_pendulum")) is None
    with pytest.raises(ParameterError):
        plants_named()
