"""A Furuta pendulum whose arm is driven by a DC motor, with the motor voltage as the input.

The catalogue's ``rotary_pendulum`` takes the arm's angular acceleration as its input (the
thesis's rig has an acceleration-controlled servo).  A lab motor driven by a voltage amplifier
is better described by a first-order model of the arm's speed,

    tau * theta1ddot + theta1dot = K * V,

(``tau`` the mechanical time constant, ``K`` the speed per volt at steady state), which gives
the arm acceleration ``a = (K V - theta1dot) / tau`` that drives the link exactly as in the
rotary pendulum of dmdl (thesis (3.16), corrected):

    theta2ddot = sin(theta2) cos(theta2) theta1dot^2 + w0^2 sin(theta2) - a b cos(theta2),

with ``w0^2 = m2l2 g / I2`` and ``b = m2l2 L1 / I2``; theta2 = 0 is upright.
"""

from __future__ import annotations

__all__ = ["DCFuruta"]

import math

from dmdl.plants import Plant, VerticalLink


class DCFuruta(Plant):
    """A small Furuta pendulum (a 30 cm, 100 g link on a 20 cm arm) driven by a 12 V DC motor."""

    name = "dc_furuta"
    source = "furuta_lab: the rotary pendulum (3.16) with a first-order DC motor"
    description = "Furuta pendulum driven by a DC motor, voltage input"
    state_names = ("theta1", "theta1_dot", "theta2", "theta2_dot")
    angles = ("theta1", "theta2")
    input_names = ("V",)
    input_unit = "V"  # a voltage: scripts write the bound as a plain number, `input |V| <= 12`
    defaults = {"g": 9.81, "L1": 0.2, "m2l2": 0.015, "I2": 0.003, "tau": 0.25, "K": 10.0}
    positive = frozenset({"g", "L1", "m2l2", "I2", "tau", "K"})
    param_doc = {
        "g": "gravity, N/kg",
        "L1": "arm length, m",
        "m2l2": "link mass times centre-of-mass distance, kg m",
        "I2": "link inertia about its joint, kg m^2",
        "tau": "motor and arm mechanical time constant, s",
        "K": "arm speed per volt at steady state, rad/s/V",
    }
    default_u_max = (12.0,)

    def constants(self):
        p = self.params
        return {"w0sq": p["m2l2"] * p["g"] / p["I2"], "b": p["m2l2"] * p["L1"] / p["I2"],
                "tau": p["tau"], "K": p["K"]}

    @staticmethod
    def equations(x, u, k, m):
        # written once: dmdl derives the numpy batch path, the linearisation and the C from it
        _, th1d, th2, th2d = x
        (volts,) = u
        a = (k.K * volts - th1d) / k.tau  # the motor: tau theta1ddot + theta1dot = K V
        s, c = m.sin(th2), m.cos(th2)
        return (th1d, a, th2d, s * c * th1d * th1d + k.w0sq * s - a * k.b * c)

    def _equilibria(self):
        return {"up": [0.0, 0.0, 0.0, 0.0], "down": [0.0, 0.0, math.pi, 0.0]}

    # -- the physics a controller may ask of this plant ------------------------------------

    def vertical_link(self):
        return VerticalLink(angle=2, rate=3, w0sq=self._k.w0sq)

    def voltage_for(self, accel: float, theta1_dot: float) -> float:
        """The voltage that gives the arm the acceleration ``accel`` at speed ``theta1_dot``
        (the motor model solved for V)."""
        return (self._k.tau * accel + theta1_dot) / self._k.K
