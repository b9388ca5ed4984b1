"""Plant models by name: the thesis's catalogue and the plants other packages add.

``load("rotary_pendulum", L1=0.45)`` builds a model with parameter overrides.  The catalogue
maps a name to its model class, imported when first loaded.  A package adds plants through the
entry-point group ``dmdl.plants`` (as pytest finds its plugins)::

    # the user's pyproject.toml
    [project.entry-points."dmdl.plants"]
    dc_furuta = "furuta_lab.plant:DCFuruta"

after which ``plant dc_furuta`` works in a script and ``dmdl plants`` lists it with the
distribution it comes from.  docs/extending.md walks through a complete example.

Nothing here imports numpy until a model is loaded (``dmdl --help`` stays fast).
"""

from __future__ import annotations

__all__ = ["Plant", "VerticalLink", "PlantEntryPointError", "PlantOrigin", "ignored", "load", "names", "model_class", "origins", "wrap_angle", "CATALOGUE",
           "ENTRY_POINT_GROUP"]

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from dmdl.errors import DmdlError, UnknownNameError

if TYPE_CHECKING:
    from dmdl.plants.base import Plant, VerticalLink, wrap_angle

#: the entry-point group through which other packages add plants
ENTRY_POINT_GROUP = "dmdl.plants"

# name -> "module:Class".  Kept lazy so that loading one plant imports only its module.
CATALOGUE: dict[str, str] = {
    "pendulum": "dmdl.plants.pendulum:DampedPendulum",
    "double_integrator": "dmdl.plants.kinematic:DoubleIntegrator",
    "torus": "dmdl.plants.kinematic:Torus",
    "counter": "dmdl.plants.kinematic:AnalogCounter",
    "cart_pendulum": "dmdl.plants.cart:CartPendulum",
    "rotary_pendulum": "dmdl.plants.rotary:RotaryPendulum",
    "rotary_double_pendulum": "dmdl.plants.rotary_double:RotaryDoublePendulum",
    "ball_beam_cart": "dmdl.plants.chapter5:BallBeamCart",
    "cart_double_pendulum": "dmdl.plants.chapter5:CartDoublePendulum",
}


class PlantEntryPointError(DmdlError, ImportError):
    """A plant added through the ``dmdl.plants`` entry points cannot be used."""

    default_code = "bad-plugin"


@dataclass(frozen=True)
class PlantOrigin:
    """Where a plant comes from: ``"dmdl"`` (the catalogue) or a distribution's name and version,
    and the ``module:Class`` it is."""

    distribution: str
    version: str
    target: str

    def __str__(self) -> str:
        return "built-in" if self.distribution == "dmdl" else f"{self.distribution} {self.version}"


_USER: dict[str, tuple[PlantOrigin, Any]] | None = None  # name -> (origin, entry point)
_IGNORED: list[str] = []  # why an entry point was not taken (for `dmdl plants`)


def _user_plants() -> dict[str, tuple[PlantOrigin, Any]]:
    """The entry points of the group ``dmdl.plants``, read once per process."""
    global _USER
    if _USER is None:
        from importlib.metadata import entry_points

        found: dict[str, tuple[PlantOrigin, Any]] = {}
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            dist = getattr(ep, "dist", None)
            origin = PlantOrigin(getattr(dist, "name", None) or "an unnamed distribution",
                                 getattr(dist, "version", None) or "?", ep.value)
            if ep.name in CATALOGUE:  # a script's `plant rotary_pendulum` always means the thesis's
                _IGNORED.append(f"{origin.distribution}'s plant {ep.name!r} ({ep.value}) is ignored: "
                                "the name is the catalogue's")
            elif ep.name in found:
                _IGNORED.append(f"{origin.distribution}'s plant {ep.name!r} ({ep.value}) is ignored: "
                                f"{found[ep.name][0].distribution} already adds a plant of that name")
            else:
                found[ep.name] = (origin, ep)
        _USER = found
    return _USER


def _refresh() -> None:
    """Forget the entry points read so far (after installing a package into the running process)."""
    global _USER
    _USER = None
    _IGNORED.clear()
    model_class.cache_clear()


def ignored() -> list[str]:
    """Why entry points of ``dmdl.plants`` were not taken (a name of the catalogue, or twice)."""
    _user_plants()
    return list(_IGNORED)


def names(*, user: bool = True) -> list[str]:
    """The plant names: the catalogue's, in catalogue order, then (``user=True``) those added
    through entry points, sorted."""
    out = list(CATALOGUE)
    if user:
        out += sorted(_user_plants())
    return out


def origins() -> dict[str, PlantOrigin]:
    """Every plant name with its origin (``str(origin)`` is ``"built-in"`` or ``"dist 1.0"``)."""
    out = {name: PlantOrigin("dmdl", "", target) for name, target in CATALOGUE.items()}
    out.update({name: origin for name, (origin, _) in _user_plants().items()})
    return out


def _model_class(name: str) -> type[Plant]:
    from dmdl.plants.base import Plant

    if isinstance(name, str) and name in CATALOGUE:
        module, _, cls = CATALOGUE[name].partition(":")
        return getattr(importlib.import_module(module), cls)  # type: ignore[no-any-return]
    entry = _user_plants().get(name) if isinstance(name, str) else None
    if entry is None:
        raise UnknownNameError("plant", str(name), names())
    origin, ep = entry
    where = f"the entry point {name} = {origin.target!r} of {origin.distribution} (group {ENTRY_POINT_GROUP})"
    try:
        cls = ep.load()
    except Exception as exc:  # noqa: BLE001 - any failure of third-party code is reported as its fault
        raise PlantEntryPointError(f"{where} does not load: {type(exc).__name__}: {exc} "
                                   f"(reinstall {origin.distribution}, or check its module)") from None
    if not (isinstance(cls, type) and issubclass(cls, Plant)):
        raise PlantEntryPointError(f"{where} is {cls!r}, not a subclass of dmdl.plants.Plant")
    if not getattr(cls, "name", ""):
        cls.name = name  # the entry point names it: messages and logs then say which plant
    elif cls.name != name:
        raise PlantEntryPointError(f"{where} names the class {cls.__qualname__}, whose name is {cls.name!r}: "
                                   f"set name = {name!r} on the class, or rename the entry point")
    if not cls.state_names:
        raise PlantEntryPointError(f"{where}: {cls.__qualname__} declares no state_names")
    return cls


import functools  # noqa: E402 - the cache wraps the function defined above

model_class = functools.lru_cache(maxsize=None)(_model_class)
model_class.__doc__ = """The model class registered under ``name`` (the catalogue, then the entry points).

Raises :class:`~dmdl.errors.UnknownNameError` (with the valid names) for an unknown name, and
:class:`PlantEntryPointError` when an entry point does not load or is not a :class:`Plant`."""


def load(name: str, **params: float) -> Plant:
    """A plant by name, with parameter overrides by name.

    ``u_max`` sets the input bound; every other keyword overrides a model parameter.
    Unknown names raise :class:`~dmdl.errors.UnknownNameError` with the valid ones.
    """
    return model_class(name)(**params)


def __getattr__(name: str) -> Any:
    # Plant and wrap_angle import numpy: resolved on first use, not on ``import dmdl.plants``
    if name in ("Plant", "VerticalLink", "wrap_angle"):
        from dmdl.plants import base

        return getattr(base, name)
    raise AttributeError(f"module 'dmdl.plants' has no attribute {name!r}")
