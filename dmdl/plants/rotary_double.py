"""The rotary double pendulum of Section 3.3 (the resolver-based rig of Section 3.2).

The two vertical links obey (3.11): with the motor's acceleration as the input
(``theta1ddot = u``), the links' accelerations solve a 2 x 2 linear system whose matrix is the
lower block of ``F(theta)`` in (5.7).  The same two-link core, without the centrifugal
``theta1dot^2`` terms and with ``L1 = 1``, is the double pendulum on a cart (5.6) of
:mod:`dmdl.plants.chapter5`; both are written with :func:`two_link` below.
"""

from __future__ import annotations

__all__ = ["RotaryDoublePendulum", "TwoLinkPlant", "two_link", "two_link_constants"]

from collections.abc import Mapping

import numpy as np

from dmdl.errors import ParameterError
from dmdl.plants.base import Plant


def two_link_constants(p: Mapping[str, float], *, L1: float, mu2: float = 0.0, mu3: float = 0.0,
                       plant: str = "two-link plant") -> dict[str, float]:
    """The constants of :func:`two_link` from the thesis's link parameters ``p`` (I2, I3, L2,
    m2l2, m3l3, m3, g): ``J2 = I2 + m3 L2^2``, ``c = m3l3 L2``, ``k2 = m2l2 + m3 L2``,
    ``k3 = m3l3`` (3.11).

    Raises :class:`ParameterError` unless the mass matrix is positive definite for every angle
    (``J2 I3 > c^2``) and the frictions are >= 0.
    """
    k = {
        "J2": p["I2"] + p["m3"] * p["L2"] ** 2,
        "I3": p["I3"],
        "c": p["m3l3"] * p["L2"],
        "k2": p["m2l2"] + p["m3"] * p["L2"],
        "k3": p["m3l3"],
        "g": p["g"],
        "L1": L1,
        "mu2": mu2,
        "mu3": mu3,
    }
    worst = k["J2"] * k["I3"] - k["c"] ** 2  # det M at cos(theta2 - theta3) = +-1
    if not worst > 0:
        raise ParameterError(
            f"{plant}: expected a positive definite mass matrix, "
            f"(I2 + m3 L2^2) I3 > (m3l3 L2)^2, got {k['J2'] * k['I3']:.6g} <= {k['c'] ** 2:.6g}"
        )
    for key in ("mu2", "mu3"):
        if k[key] < 0:
            raise ParameterError(f"parameter {key} of {plant}: expected friction >= 0, got {k[key]}")
    return k


def two_link(x, u, k, m, *, centrifugal: bool):  # type: ignore[no-untyped-def]  # the model form
    """The two vertical links of (3.11) / (5.6) in the form ``M(theta) [a2, a3] = r(x, u)``.

    With ``J2 = I2 + m3 L2^2`` and ``c = m3l3 L2`` the mass matrix is
    ``M = [[J2, c cos(theta2 - theta3)], [c cos(theta2 - theta3), I3]]`` and

    ``r2 = -mu2 w2 + (J2/2 sin 2theta2 + c cos theta2 sin theta3) w1^2 - c w3^2 sin(theta2 - theta3)
    + k2 g sin theta2 - u k2 L1 cos theta2``,

    ``r3 = -mu3 w3 + (I3/2 sin 2theta3 + c sin theta2 cos theta3) w1^2 + c w2^2 sin(theta2 - theta3)
    + k3 g sin theta3 - u k3 L1 cos theta3``,

    where ``k2 = m2l2 + m3 L2`` and ``k3 = m3l3`` (so ``k2 g = m2 g l2 + m3 g L2``, ``k3 g = m3 g l3``)
    and ``w_i = theta_i dot``.  ``centrifugal = False`` drops the ``w1^2`` terms (the cart of (5.6),
    whose base translates instead of turning).  The 2 x 2 solve is Cramer's rule, written out:
    it is the same straight-line formula in every evaluation of the model.
    """
    _, w1, q2, w2, q3, w3 = x
    (v,) = u
    c = k.c
    s2, c2, s3, c3 = m.sin(q2), m.cos(q2), m.sin(q3), m.cos(q3)
    sd, cd = m.sin(q2 - q3), m.cos(q2 - q3)
    r2 = -k.mu2 * w2 - c * w3 * w3 * sd + k.k2 * k.g * s2 - v * k.k2 * k.L1 * c2
    r3 = -k.mu3 * w3 + c * w2 * w2 * sd + k.k3 * k.g * s3 - v * k.k3 * k.L1 * c3
    if centrifugal:  # a property of the model, not of the state: each model traces one branch
        w1sq = w1 * w1
        r2 = r2 + (k.J2 * s2 * c2 + c * c2 * s3) * w1sq
        r3 = r3 + (k.I3 * s3 * c3 + c * s2 * c3) * w1sq
    m12 = c * cd
    det = k.J2 * k.I3 - m12 * m12
    return (w1, v, w2, (k.I3 * r2 - m12 * r3) / det, w3, (k.J2 * r3 - m12 * r2) / det)


_LINK_EQUILIBRIA = {
    # first word = link 2 (theta2), second = link 3 (theta3); 0 is up, pi is down
    "down_down": [0.0, 0.0, np.pi, 0.0, np.pi, 0.0],
    "down_up": [0.0, 0.0, np.pi, 0.0, 0.0, 0.0],
    "up_down": [0.0, 0.0, 0.0, 0.0, np.pi, 0.0],
    "up_up": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
}


class TwoLinkPlant(Plant):
    """A plant whose two vertical links are :func:`two_link`: the four equilibria of (3.12)."""

    def _equilibria(self):
        return dict(_LINK_EQUILIBRIA)


class RotaryDoublePendulum(TwoLinkPlant):
    """Rotary double pendulum with motor-acceleration input, (3.11).

    ``theta1ddot = u`` and, for the two vertical links,

    ``(I2 + m3 L2^2) theta2ddot + m3l3 L2 cos(theta2 - theta3) theta3ddot + mu2 theta2dot
    - ((1/2)(I2 + m3 L2^2) sin 2theta2 + m3l3 L2 cos theta2 sin theta3) theta1dot^2
    + m3l3 L2 theta3dot^2 sin(theta2 - theta3) - (m2 g l2 + m3 g L2) sin theta2
    = -u (m2l2 + m3 L2) L1 cos theta2``,

    ``m3l3 L2 cos(theta2 - theta3) theta2ddot + I3 theta3ddot + mu3 theta3dot
    - ((1/2) I3 sin 2theta3 + m3l3 L2 sin theta2 cos theta3) theta1dot^2
    - m3l3 L2 theta2dot^2 sin(theta2 - theta3) - m3 g l3 sin theta3 = -u m3l3 L1 cos theta3``.

    Angles are 0 up and pi down (the potential (3.6) is ``m2 g l2 cos theta2 + ...``).  The rig's
    ``m2l2`` is negative: link 2's centre of mass lies below its joint (a counterweight).
    The four equilibria (3.12) are ``down_down``, ``down_up``, ``up_down``, ``up_up``: first word
    link 2, second word link 3.  The linearisation is analytic at every point and reduces to
    (3.12)-(3.14) at the equilibria; at ``up_up`` it gives ``a43 = 5.649, a45 = -0.621,
    a63 = -4.535, a65 = 30.33, b4 = -0.1640, b6 = -0.8414`` (the printed (3.14) up-up numbers are
    misprints; see docs/plants.md, "Departures from the printed thesis").

    The input bound (50 rad/s^2) is a choice of this package: the thesis gives none.
    """

    input_dimension = (-2, 1)
    name = "rotary_double_pendulum"
    source = "(3.11)"
    description = "rotary double pendulum, motor acceleration input"
    state_names = ("theta1", "theta1_dot", "theta2", "theta2_dot", "theta3", "theta3_dot")
    angles = ("theta1", "theta2", "theta3")
    defaults = {
        "g": 9.81,
        "L1": 0.32,
        "L2": 0.264,
        "m2l2": -0.0042,
        "m3l3": 0.0023,
        "m3": 0.0795,
        "I2": 0.0241,
        "I3": 7.5642e-4,
        "mu2": 0.0,
        "mu3": 0.0,
    }
    positive = frozenset({"g", "L1", "L2", "m3", "I2", "I3"})
    param_doc = {
        "g": "gravity, N/kg",
        "L1": "length of the horizontal (motor) arm, m",
        "L2": "length of vertical link 2 (joint to joint), m",
        "m2l2": "mass times centre-of-mass distance of link 2, kg m (negative: counterweighted)",
        "m3l3": "mass times centre-of-mass distance of link 3, kg m",
        "m3": "mass of link 3, kg",
        "I2": "inertia of link 2 about its joint, kg m^2",
        "I3": "inertia of link 3 about its joint, kg m^2",
        "mu2": "viscous friction of joint 2, N m s (thesis: 0, 'artificial')",
        "mu3": "viscous friction of joint 3, N m s (thesis: 0, 'artificial')",
    }
    default_u_max = (50.0,)
    departures = (
        "input bound 50 rad/s^2 is a choice: the thesis gives no bound for this rig",
        "(3.14) up-up: computed a43=5.649, a45=-0.621, a63=-4.535, a65=30.33, b4=-0.1640, "
        "b6=-0.8414 (printed 5.6453, -0.6328, -4.5720, 30.6070, -0.1635, -0.8493)",
        "Section 3.3 transfer function: the theta3 numerator is b6 s^2 + a63 b4 - a43 b6 "
        "(printed formula has the opposite constant sign; the printed number 5.4966 is right)",
        "(5.9) q4 = (I2 + m3 L2^2) I3 - (m3l3 L2)^2 (printed without the coupling term)",
        "(5.9) q0 = (m2l2 + m3 L2) m3l3 g^2 (printed with an extra -m3l3 L2^2 term)",
        "(5.9) p22 = -L1 [(m2l2 + m3 L2) I3 - m3l3^2 L2], p32 = -L1 m3l3 [I2 - m2l2 L2], "
        "p20 = p30 = L1 (m2l2 + m3 L2) m3l3 g (printed forms differ)",
    )

    def constants(self):
        p = self.params
        return two_link_constants(p, L1=p["L1"], mu2=p["mu2"], mu3=p["mu3"], plant=self.name)

    @staticmethod
    def equations(x, u, k, m):
        """(3.11): ``theta1ddot = u`` and the two links of :func:`two_link`, centrifugal terms included."""
        return two_link(x, u, k, m, centrifugal=True)
