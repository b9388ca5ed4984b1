"""motor_energy: the Astrom-Furuta energy swing-up for a plant driven by a motor voltage.

dmdl's own ``energy`` controller computes an arm *acceleration* ``a`` (the input of the thesis's
rotary pendulum).  This plant's input is a voltage, so the law below keeps dmdl's energy law for
the acceleration the arm should have, adds a little damping of the arm's speed (so the arm does
not spin up while the link is pumped), and asks the plant which voltage produces that
acceleration (``plant.voltage_for(a, theta1_dot)``, the motor model solved for V).  The
controller asks the plant for the physics it needs, and it serves every plant that provides it.
"""

from __future__ import annotations

__all__ = ["MotorEnergy", "MOTOR_ENERGY"]

import numpy as np

from dmdl.control.base import Controller
from dmdl.control.library import Design, DesignRequest, ParamSpec, PlantRule, controller
from dmdl.control.swingup import EnergyControl


class MotorEnergy(Controller):
    """``V = voltage_for(sat(a_energy - damping theta1dot, a_max), theta1dot)``, saturated to the bound.

    ``a_energy`` is dmdl's Astrom-Furuta law ``k (E - 1) theta2dot cos theta2`` (with the sign of
    the link's coupling), clipped to ``a_max``; it coasts inside ``|E - 1| < delta``.
    """

    phases = ("pump", "coast")

    def __init__(self, plant, k: float, a_max: float, damping: float, delta: float, v_max: float) -> None:
        super().__init__(1)
        self.plant, self.damping, self.v_max = plant, damping, v_max
        self.a_max = a_max
        self.energy = EnergyControl(plant, k, a_max, delta=delta)

    def _reset(self, x):
        self.energy.reset(0.0, x)
        self.phase, self.phase_reason = self.energy.phase, self.energy.phase_reason

    def _u(self, t, x):
        a = float(self.energy(t, x)[0])  # dmdl's energy law: the acceleration the arm should have
        self.phase, self.phase_reason = self.energy.phase, self.energy.phase_reason
        if self.phase == "coast":
            return np.zeros(1)
        a = min(self.a_max, max(-self.a_max, a - self.damping * float(x[1])))
        volts = self.plant.voltage_for(a, float(x[1]))
        return np.array([min(self.v_max, max(-self.v_max, volts))])


def _drives_a_motor(plant) -> bool:
    return callable(getattr(plant, "voltage_for", None)) and plant.vertical_link() is not None


def _ends_up(req: DesignRequest) -> str | None:
    link = req.plant.vertical_link()
    if abs(np.cos(req.target[link.angle]) - 1.0) > 1e-9:
        return "it pumps the link to the upright: its move must end at the upright"
    if abs(np.cos(req.source[link.angle]) - 1.0) < 1e-9:
        return "it pumps energy into a link below the upright: its move cannot start at the upright"
    return None


@controller(
    "motor_energy",
    kinds={"move"},
    doc="energy swing-up (Astrom-Furuta) through a motor's voltage: V = voltage_for(a, theta1dot)",
    moves="move from below the upright to up, on a plant with a vertical link and voltage_for()",
    params={
        "k": ParamSpec("number", 50.0, "energy gain, rad/s^2 per unit of normalised energy"),
        "a_max": ParamSpec("number", 30.0, "largest arm acceleration asked of the motor, rad/s^2"),
        "damping": ParamSpec("number", 1.0, "arm speed damping while pumping, 1/s"),
        "delta": ParamSpec("number", 0.005, "coast when abs(E - 1) < delta (close to 1: the coasting link must come near the top)"),
    },
    plants=PlantRule("plants driven through a motor voltage (Plant.voltage_for) with a vertical link",
                     _drives_a_motor),
    serves=_ends_up,
)
def MOTOR_ENERGY(req: DesignRequest) -> Design:
    p = req.params
    k, a_max, damping, delta = (float(p[n]) for n in ("k", "a_max", "damping", "delta"))
    for name, value in (("k", k), ("a_max", a_max)):
        if not value > 0:
            from dmdl.errors import ParameterError

            raise ParameterError(f"{name}: expected a value > 0, got {value}", param=name)
    v_max = req.scalar_bound()

    def make() -> MotorEnergy:
        return MotorEnergy(req.plant, k, a_max, damping, delta, v_max)

    make()  # build one now: an error belongs to `dmdl check`, not to the run
    return Design(make=make, info={"k": k, "a_max": a_max})
