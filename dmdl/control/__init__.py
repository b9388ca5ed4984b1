"""Controllers and analysis: LQR and the thesis's Riccati, bounded-input regions of attraction,
swing-up, pulse trains, feedback linear approximation, minimal-gain design, circling orbits.

Two gain conventions live here and are never confused: :func:`lqr` is python-control's
(``u = -K x``, ``K = R^-1 B'S``, Chapter 6), :func:`thesis_riccati` is the thesis's (4.5) with
the law ``u = -b'K x`` (4.4) (:func:`thesis_gain`).
"""

from __future__ import annotations

from dmdl.control.base import Controller, LinearFeedback
from dmdl.control.circling import CirclingController, TransitionController, top_link_energy
from dmdl.control.fla import FLAFeedback, FLAResult, fla, fla_plant, fla_weighted
from dmdl.control.hold import HoldController
from dmdl.control.lqr import controllable, lqr, stabilizable, thesis_gain, thesis_riccati
from dmdl.control.mingain import MinGainResult, min_gain, min_gain_result
from dmdl.control.pulses import BeanTrain, DumbbellTrain, pulse_count, winding_count
from dmdl.control.roa import Region, StationarySet, region_of_attraction, stationary_set
from dmdl.control.swingup import EnergyControl, SwingUpPulse, link_energy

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
