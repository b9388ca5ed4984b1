"""Controllers and analysis: LQR and the thesis's Riccati, bounded-input regions of attraction,
swing-up, pulse trains, feedback linear approximation, minimal-gain design, circling orbits.

Two gain conventions live here and are never confused: :func:`lqr` is python-control's
(``u = -K x``, ``K = R^-1 B'S``, Chapter 6), :func:`thesis_riccati` is the thesis's (4.5) with
the law ``u = -b'K x`` (4.4) (:func:`thesis_gain`).
"""

from __future__ import annotations

import sys
import types
from typing import TYPE_CHECKING, Any

from dmdl.lazy import lazy_getattr

if TYPE_CHECKING:
    from dmdl.control.base import Controller, LinearFeedback
    from dmdl.control.circling import CirclingController, TransitionController, top_link_energy
    from dmdl.control.fla import FLAFeedback, FLAResult, fla, fla_plant, fla_weighted
    from dmdl.control.hold import HoldController
    from dmdl.control.lqr import controllable, lqr, stabilizable, thesis_gain, thesis_riccati
    from dmdl.control.mingain import MinGainResult, min_gain, min_gain_result
    from dmdl.control.pulses import BeanTrain, DumbbellTrain, pulse_count, winding_count
    from dmdl.control.roa import Region, StationarySet, region_of_attraction, stationary_set
    from dmdl.control.swingup import EnergyControl, SwingUpPulse, link_energy

# name -> module: each is imported when first asked for, so that importing one controller's
# module (dmdl.control.base, by the executor) does not import every other (a fast start)
_LAZY: dict[str, str] = {
    "Controller": "dmdl.control.base",
    "LinearFeedback": "dmdl.control.base",
    "CirclingController": "dmdl.control.circling",
    "TransitionController": "dmdl.control.circling",
    "top_link_energy": "dmdl.control.circling",
    "FLAFeedback": "dmdl.control.fla",
    "FLAResult": "dmdl.control.fla",
    "fla": "dmdl.control.fla",
    "fla_plant": "dmdl.control.fla",
    "fla_weighted": "dmdl.control.fla",
    "HoldController": "dmdl.control.hold",
    "controllable": "dmdl.control.lqr",
    "lqr": "dmdl.control.lqr",
    "stabilizable": "dmdl.control.lqr",
    "thesis_gain": "dmdl.control.lqr",
    "thesis_riccati": "dmdl.control.lqr",
    "MinGainResult": "dmdl.control.mingain",
    "min_gain": "dmdl.control.mingain",
    "min_gain_result": "dmdl.control.mingain",
    "BeanTrain": "dmdl.control.pulses",
    "DumbbellTrain": "dmdl.control.pulses",
    "pulse_count": "dmdl.control.pulses",
    "winding_count": "dmdl.control.pulses",
    "Region": "dmdl.control.roa",
    "StationarySet": "dmdl.control.roa",
    "region_of_attraction": "dmdl.control.roa",
    "stationary_set": "dmdl.control.roa",
    "EnergyControl": "dmdl.control.swingup",
    "SwingUpPulse": "dmdl.control.swingup",
    "link_energy": "dmdl.control.swingup",
}

__all__ = [
    "Controller",
    "LinearFeedback",
    "HoldController",
    "lqr",
    "thesis_riccati",
    "thesis_gain",
    "controllable",
    "stabilizable",
    "stationary_set",
    "region_of_attraction",
    "Region",
    "StationarySet",
    "SwingUpPulse",
    "EnergyControl",
    "link_energy",
    "DumbbellTrain",
    "BeanTrain",
    "winding_count",
    "pulse_count",
    "fla",
    "fla_plant",
    "fla_weighted",
    "FLAResult",
    "FLAFeedback",
    "min_gain",
    "min_gain_result",
    "MinGainResult",
    "CirclingController",
    "TransitionController",
    "top_link_energy",
]


__getattr__ = lazy_getattr(__name__, _LAZY, globals())


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


class _Package(types.ModuleType):
    """Importing the submodule ``dmdl.control.lqr`` binds the package's attribute ``lqr`` to that
    module; the package's ``lqr`` is the function (as is ``fla``): resolve it on access."""

    def __getattribute__(self, name: str) -> Any:
        value = super().__getattribute__(name)
        if name in _SHADOWED and isinstance(value, types.ModuleType):
            value = getattr(value, name)
            setattr(self, name, value)
        return value


_SHADOWED = frozenset(n for n, m in _LAZY.items() if m.rsplit(".", 1)[1] == n)
sys.modules[__name__].__class__ = _Package
