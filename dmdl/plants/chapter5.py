"""The simpler members of the hierarchy of Section 5.2: the ball, beam and cart (5.2) and the
double pendulum on a cart (5.6).

Both are written as the thesis writes them, ``F(q) qddot + G(q, qdot) + V(q) = u b(q)`` with
``q1ddot = u`` (direct control of the cart's acceleration), and both solve the remaining 2 x 2
block of ``F`` by explicit formula, vectorised and complex-safe.
"""

from __future__ import annotations

__all__ = ["BallBeamCart", "CartDoublePendulum"]

import numpy as np

from dmdl.plants.base import Plant
from dmdl.plants.rotary_double import TwoLinkPlant, two_link, two_link_constants


class BallBeamCart(Plant):
    """Ball and beam on a cart, (5.2).

    ``x = (x1, x3, x5)``: cart position (m), beam angle (rad), ball position along the beam
    measured from the beam's joint (m); states interleave each with its rate, as in the thesis's
    numbering ``(x1, x2 = x1dot, x3, x4 = x3dot, x5, x6 = x5dot)``.  With ``x1ddot = u``,

    ``F = [[1, 0, 0], [0, m5 x5^2 + I5 + I3, -I5/r5], [0, -I5/r5, m5 + I5/r5^2]]``,
    ``G = (0, 2 m5 x5 x3dot x5dot, -m5 x5 x3dot^2)``,
    ``V = (0, -m3 l3 g sin x3 + m5 g x5 cos x3, m5 g sin x3)``,
    ``b = (1, m5 x5 sin x3 + m3 l3 cos x3, -m5 cos x3)``.

    ``x3 = 0`` is the beam level with its centre of mass ``l3`` above the joint (the potential is
    ``m5 g x5 sin x3 + m3 g l3 cos x3``): the equilibrium ``level`` at which (5.3) linearises.
    ``x3 = pi`` (``flipped``) is the beam turned over, centre of mass below the joint; the model
    keeps the ball on the beam there (bilateral contact), which a real ball would not.

    Departure: the printed ``b`` has ``m3 x5 sin x3``; the Lagrangian the thesis prints just above
    gives ``m5 x5 sin x3`` (the ball's term), used here.  It vanishes at ``x5 = 0`` so (5.3) is
    unaffected.  The thesis gives no numbers for this system; the defaults are a documented
    choice (a 0.1 kg, 2 cm solid ball on a 0.5 kg beam).
    """

    name = "ball_beam_cart"
    source = "(5.2)"
    description = "ball and beam on a cart, cart acceleration input"
    state_names = ("x1", "x1_dot", "x3", "x3_dot", "x5", "x5_dot")
    angles = ("x3",)
    defaults = {
        "g": 9.81,
        "m3": 0.5,
        "l3": 0.02,
        "I3": 0.05,
        "m5": 0.1,
        "r5": 0.02,
        "I5": 1.6e-5,
    }
    positive = frozenset({"g", "m3", "I3", "m5", "r5", "I5"})
    param_doc = {
        "g": "gravity, N/kg",
        "m3": "mass of the beam, kg (choice: the thesis gives no values)",
        "l3": "distance of the beam's centre of mass above its joint, m (choice)",
        "I3": "inertia of the beam about its joint, kg m^2 (choice)",
        "m5": "mass of the ball, kg (choice)",
        "r5": "radius of the ball, m (choice)",
        "I5": "inertia of the ball about its centre, kg m^2 (choice: 2/5 m5 r5^2, a solid ball)",
    }
    default_u_max = (10.0,)
    departures = (
        "(5.2) b2 = m5 x5 sin x3 + m3 l3 cos x3 (printed m3 x5 sin x3; the printed Lagrangian gives m5)",
        "(5.5) p20 = +m5^2 r5^2 g (printed with a minus sign)",
        "(5.5) p32 = -m5 r5^2 (I3 + I5) + m3 l3 I5 r5 (printed without the last r5)",
        "(5.5) p30 = 0 (printed 2 m3 m5 l3 r5 g): the ball's steady offset under constant acceleration is 0",
        "(5.5) q0 = -m5^2 r5^2 g^2 (printed with g, not g^2)",
        "parameters, input bound 10 m/s^2: choices (the thesis gives no values for this system)",
    )

    def constants(self):
        p = self.params
        return {
            "m5": p["m5"], "g": p["g"], "m3l3": p["m3"] * p["l3"], "I5": p["I5"], "I3": p["I3"],
            "Ib": p["I5"] / p["r5"],  # the rolling coupling I5 / r5
            "F33": p["m5"] + p["I5"] / p["r5"] ** 2,
        }

    @staticmethod
    def equations(x, u, k, m):
        """(5.2), rows 2 and 3 solved by Cramer's rule: ``[F22 F23; F23 F33] [x3ddot; x5ddot] = u b - G - V``."""
        _, x1d, x3, w3, x5, w5 = x
        (v,) = u
        s3, c3 = m.sin(x3), m.cos(x3)
        r3 = v * (k.m5 * x5 * s3 + k.m3l3 * c3) - 2.0 * k.m5 * x5 * w3 * w5 + k.m3l3 * k.g * s3 - k.m5 * k.g * x5 * c3
        r5 = -v * k.m5 * c3 + k.m5 * x5 * (w3 * w3) - k.m5 * k.g * s3
        F22 = k.m5 * (x5 * x5) + k.I5 + k.I3
        F23 = -k.Ib
        det = F22 * k.F33 - F23 * F23  # > 0: F22 F33 - (I5/r5)^2 = (m5 x5^2 + I3) F33 + I5 m5
        return (x1d, v, w3, (k.F33 * r3 - F23 * r5) / det, w5, (F22 * r5 - F23 * r3) / det)

    def _equilibria(self):
        return {"level": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], "flipped": [0.0, 0.0, np.pi, 0.0, 0.0, 0.0]}


class CartDoublePendulum(TwoLinkPlant):
    """Double pendulum on a cart, (5.6), with cart-acceleration input ``theta1ddot = u``.

    ``F = [[1, 0, 0], [0, I2 + m3 L2^2, m3l3 L2 cos(theta2 - theta3)], [0, ., I3]]``,
    ``G = (0, m3l3 L2 theta3dot^2 sin(theta2 - theta3), -m3l3 L2 theta2dot^2 sin(theta2 - theta3))``,
    ``V = (0, -(m2 g l2 + m3 g L2) sin theta2, -m3 g l3 sin theta3)``,
    ``b = (1, -(m2l2 + m3 L2) cos theta2, -m3l3 cos theta3)``.

    ``theta1`` is the cart's position in metres (not an angle); ``theta2, theta3`` are 0 up,
    pi down, as in (3.11).  This is (3.11) without the centrifugal ``theta1dot^2`` terms and with
    the arm length replaced by 1: the thesis notes that its linearisation is that of the rotary
    double pendulum with ``theta1`` replaced by ``L1 theta1``.  The thesis gives no cart
    parameters; the links default to those of the rotary rig (Section 3.3), and the input bound
    16 m/s^2 is the rotary default 50 rad/s^2 times ``L1 = 0.32`` m, so that experiments carry over.
    """

    name = "cart_double_pendulum"
    source = "(5.6)"
    description = "double pendulum on a cart, cart acceleration input"
    state_names = ("theta1", "theta1_dot", "theta2", "theta2_dot", "theta3", "theta3_dot")
    angles = ("theta2", "theta3")
    defaults = {
        "g": 9.81,
        "L2": 0.264,
        "m2l2": -0.0042,
        "m3l3": 0.0023,
        "m3": 0.0795,
        "I2": 0.0241,
        "I3": 7.5642e-4,
    }
    positive = frozenset({"g", "L2", "m3", "I2", "I3"})
    param_doc = {
        "g": "gravity, N/kg",
        "L2": "length of link 2 (joint to joint), m (the rotary rig's, Section 3.3)",
        "m2l2": "mass times centre-of-mass distance of link 2, kg m (rotary rig's; negative: counterweighted)",
        "m3l3": "mass times centre-of-mass distance of link 3, kg m (rotary rig's)",
        "m3": "mass of link 3, kg (rotary rig's)",
        "I2": "inertia of link 2 about its joint, kg m^2 (rotary rig's)",
        "I3": "inertia of link 3 about its joint, kg m^2 (rotary rig's)",
    }
    default_u_max = (16.0,)
    departures = (
        "parameters: the thesis gives none for the cart; the rotary rig's links (Section 3.3) are used",
        "input bound 16 m/s^2 is a choice (= 50 rad/s^2 x L1 of the rotary rig)",
        "(5.9) q4 = (I2 + m3 L2^2) I3 - (m3l3 L2)^2 (printed without the coupling term)",
        "(5.9) q0 = (m2l2 + m3 L2) m3l3 g^2 (printed with an extra -m3l3 L2^2 term)",
        "(5.9) p22 = -L1 [(m2l2 + m3 L2) I3 - m3l3^2 L2], p32 = -L1 m3l3 [I2 - m2l2 L2], "
        "p20 = p30 = L1 (m2l2 + m3 L2) m3l3 g (printed forms differ); on the cart L1 = 1",
    )

    def constants(self):
        # L1 = 1: b2 = -(m2l2 + m3 L2) cos theta2, no arm between the input and the links
        return two_link_constants(self.params, L1=1.0, plant=self.name)

    @staticmethod
    def equations(x, u, k, m):
        """(5.6): the two links of :func:`two_link` without the centrifugal terms, ``L1 = 1``."""
        return two_link(x, u, k, m, centrifugal=False)
