"""The rotary single pendulum of Section 3.4 (the vision-based rig of Section 3.1)."""

from __future__ import annotations

__all__ = ["RotaryPendulum"]

import numpy as np

from dmdl.plants.base import Plant


class RotaryPendulum(Plant):
    """Rotary pendulum with motor-acceleration input (3.16), corrected.

    ``theta1ddot = u`` and
    ``I2 theta2ddot - (1/2) I2 sin(2 theta2) theta1dot^2 - m2l2 g sin theta2 = -u m2l2 L1 cos theta2``.

    Two departures from the printed thesis (misprints in (3.16) and its parameters, thesis
    Section 3.4; see docs/plants.md, "Departures from the printed thesis"): the centrifugal
    term carries its ``theta1dot^2`` (as in the double-pendulum model (3.9), of which (3.16)
    is the restriction), and ``m2l2 = 0.109`` rather than the printed 0.0109, which is what the rig's measured
    0.88 Hz natural frequency and the printed ``b4 = -3.116`` imply.  Consequently the
    linearisation at the top is ``a43 = m2l2 g / I2 = 30.55`` (not ``1 + ...`` = 31.57, which
    comes from linearising the misprinted term) and ``b4 = -m2l2 L1 / I2 = -1.408``.
    """

    input_dimension = (-2, 1)
    name = "rotary_pendulum"
    source = "(3.16), corrected"
    description = "rotary (Furuta) pendulum, motor acceleration input"
    state_names = ("theta1", "theta1_dot", "theta2", "theta2_dot")
    angles = ("theta1", "theta2")
    defaults = {"g": 9.81, "L1": 0.452, "m2l2": 0.109, "I2": 0.035}
    positive = frozenset({"g", "L1", "I2"})
    param_doc = {
        "g": "gravity, N/kg",
        "L1": "length of the horizontal arm, m",
        "m2l2": "mass times centre-of-mass distance of the vertical link, kg m (printed 0.0109: misprint)",
        "I2": "inertia of the vertical link about its joint, kg m^2",
    }
    default_u_max = (20.0,)
    departures = (
        "(3.16): the -(1/2) I2 sin(2 theta2) term carries theta1dot^2, as in (3.9)",
        "m2l2 = 0.109, not the printed 0.0109 (0.88 Hz natural frequency; b4 = -3.116 implies it)",
    )

    def constants(self):
        p = self.params
        # w0sq: (natural frequency)^2 of the link; b: the input's coupling into the link
        return {"w0sq": p["m2l2"] * p["g"] / p["I2"], "b": p["m2l2"] * p["L1"] / p["I2"]}

    @staticmethod
    def equations(x, u, k, m):
        """(3.16), corrected: ``theta1ddot = u``, ``theta2ddot = sin cos theta1dot^2 + w0^2 sin - u b cos``."""
        _, th1d, th2, th2d = x
        (v,) = u
        s, c = m.sin(th2), m.cos(th2)
        return (th1d, v, th2d, s * c * th1d * th1d + k.w0sq * s - v * k.b * c)

    def vertical_link(self):
        from dmdl.plants.base import VerticalLink

        if not self._k.w0sq > 0:  # a link that does not hang down has no swing-up energy (4.35)
            return None
        return VerticalLink(angle=2, rate=3, w0sq=self._k.w0sq)

    def _equilibria(self):
        return {"up": [0.0, 0.0, 0.0, 0.0], "down": [0.0, 0.0, np.pi, 0.0]}
