"""Plant models of the thesis, by name: ``load("rotary_pendulum", L1=0.45)``.

The catalogue maps a name to its model class; models are imported when first loaded.
"""

from __future__ import annotations

__all__ = ["Plant", "load", "names", "model_class", "wrap_angle", "CATALOGUE"]

import importlib

from dmdl.errors import UnknownNameError
from dmdl.plants.base import Plant, wrap_angle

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


def names() -> list[str]:
    """The catalogue's plant names, in catalogue order."""
    return list(CATALOGUE)


def model_class(name: str) -> type[Plant]:
    """The model class registered under ``name``."""
    try:
        target = CATALOGUE[name]
    except (KeyError, TypeError):
        raise UnknownNameError("plant", str(name), CATALOGUE) from None
    module, _, cls = target.partition(":")
    return getattr(importlib.import_module(module), cls)


def load(name: str, **params: float) -> Plant:
    """A plant from the catalogue, with parameter overrides by name.

    ``u_max`` sets the input bound; every other keyword overrides a model parameter.
    Unknown names raise :class:`~dmdl.errors.UnknownNameError` with the valid ones.
    """
    return model_class(name)(**params)
