"""The rotary double pendulum of Section 3.3 (the resolver-based rig of Section 3.2).

The two vertical links obey (3.11): with the motor's acceleration as the input
(``theta1ddot = u``), the links' accelerations solve a 2 x 2 linear system whose matrix is the
lower block of ``F(theta)`` in (5.7).  The same two-link core, without the centrifugal
``theta1dot^2`` terms and with ``L1 = 1``, is the double pendulum on a cart (5.6) of
:mod:`dmdl.plants.chapter5`; both use :class:`TwoLinkCore` below.
"""

from __future__ import annotations

__all__ = ["RotaryDoublePendulum", "TwoLinkCore", "TwoLinkPlant"]

from collections.abc import Mapping
from dataclasses import dataclass

import math

import numpy as np
from numpy.typing import NDArray

from dmdl.errors import ParameterError
from dmdl.plants.base import Plant


@dataclass(frozen=True)
class TwoLinkCore:
    """The two vertical links of (3.11) / (5.6) in the form ``M(theta) [a2, a3] = r(x, u)``.

    With ``J2 = I2 + m3 L2^2`` and ``c = m3l3 L2`` the mass matrix is
    ``M = [[J2, c cos(theta2 - theta3)], [c cos(theta2 - theta3), I3]]`` and

    ``r2 = -mu2 w2 + (J2/2 sin 2theta2 + c cos theta2 sin theta3) w1^2 - c w3^2 sin(theta2 - theta3)
    + k2 g sin theta2 - u k2 L1 cos theta2``,

    ``r3 = -mu3 w3 + (I3/2 sin 2theta3 + c sin theta2 cos theta3) w1^2 + c w2^2 sin(theta2 - theta3)
    + k3 g sin theta3 - u k3 L1 cos theta3``,

    where ``k2 = m2l2 + m3 L2`` and ``k3 = m3l3`` (so ``k2 g = m2 g l2 + m3 g L2``, ``k3 g = m3 g l3``)
    and ``w_i = theta_i dot``.  ``centrifugal = False`` drops the ``w1^2`` terms (the cart of (5.6),
    whose base translates instead of turning).

    The 2 x 2 solve is written out (Cramer's rule) rather than calling ``np.linalg``: it is
    vectorised over a batch and accepts complex arrays, which the complex-step linearisation of
    :class:`~dmdl.plants.base.Plant` needs.
    """

    J2: float
    I3: float
    c: float
    k2: float
    k3: float
    g: float
    L1: float
    mu2: float = 0.0
    mu3: float = 0.0
    centrifugal: bool = True

    @classmethod
    def from_links(cls, p: Mapping[str, float], *, L1: float, mu2: float = 0.0, mu3: float = 0.0,
                   centrifugal: bool) -> TwoLinkCore:
        """The core of links with the thesis's parameters ``p`` (I2, I3, L2, m2l2, m3l3, m3, g):
        ``J2 = I2 + m3 L2^2``, ``c = m3l3 L2``, ``k2 = m2l2 + m3 L2``, ``k3 = m3l3`` (3.11)."""
        return cls(
            J2=p["I2"] + p["m3"] * p["L2"] ** 2,
            I3=p["I3"],
            c=p["m3l3"] * p["L2"],
            k2=p["m2l2"] + p["m3"] * p["L2"],
            k3=p["m3l3"],
            g=p["g"],
            L1=L1,
            mu2=mu2,
            mu3=mu3,
            centrifugal=centrifugal,
        )

    def check(self, plant: str) -> None:
        """Raise :class:`ParameterError` unless ``M`` is positive definite for every angle."""
        worst = self.J2 * self.I3 - self.c**2  # det M at cos(theta2 - theta3) = +-1
        if not worst > 0:
            raise ParameterError(
                f"{plant}: expected a positive definite mass matrix, "
                f"(I2 + m3 L2^2) I3 > (m3l3 L2)^2, got {self.J2 * self.I3:.6g} <= {self.c**2:.6g}"
            )
        for key, value in (("mu2", self.mu2), ("mu3", self.mu3)):
            if value < 0:
                raise ParameterError(f"parameter {key} of {plant}: expected friction >= 0, got {value}")

    def rhs(self, x: NDArray, u: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """``(r2, r3, M12)`` on a batch ``x`` of shape (N, 6), ``u`` of shape (N,)."""
        w1, q2, w2, q3, w3 = x[:, 1], x[:, 2], x[:, 3], x[:, 4], x[:, 5]
        c = self.c
        s2, c2, s3, c3 = np.sin(q2), np.cos(q2), np.sin(q3), np.cos(q3)
        sd, cd = np.sin(q2 - q3), np.cos(q2 - q3)
        r2 = -self.mu2 * w2 - c * w3**2 * sd + self.k2 * self.g * s2 - u * self.k2 * self.L1 * c2
        r3 = -self.mu3 * w3 + c * w2**2 * sd + self.k3 * self.g * s3 - u * self.k3 * self.L1 * c3
        if self.centrifugal:
            r2 = r2 + (0.5 * self.J2 * np.sin(2.0 * q2) + c * c2 * s3) * w1**2
            r3 = r3 + (0.5 * self.I3 * np.sin(2.0 * q3) + c * s2 * c3) * w1**2
        return r2, r3, c * cd

    def accel(self, x: NDArray, u: NDArray) -> tuple[NDArray, NDArray]:
        """``(theta2ddot, theta3ddot)`` on a batch: ``M^-1 r`` by Cramer's rule."""
        r2, r3, m12 = self.rhs(x, u)
        det = self.J2 * self.I3 - m12 * m12
        return (self.I3 * r2 - m12 * r3) / det, (self.J2 * r3 - m12 * r2) / det

    def f1(self, x: NDArray, u: NDArray) -> NDArray:
        """:meth:`f` at one real state with scalar ``math``: the integrator's hot path."""
        _, w1, q2, w2, q3, w3 = x.tolist()
        v = float(u[0])
        c = self.c
        s2, c2, s3, c3 = math.sin(q2), math.cos(q2), math.sin(q3), math.cos(q3)
        sd, cd = math.sin(q2 - q3), math.cos(q2 - q3)
        r2 = -self.mu2 * w2 - c * w3 * w3 * sd + self.k2 * self.g * s2 - v * self.k2 * self.L1 * c2
        r3 = -self.mu3 * w3 + c * w2 * w2 * sd + self.k3 * self.g * s3 - v * self.k3 * self.L1 * c3
        if self.centrifugal:
            w1sq = w1 * w1
            r2 += (self.J2 * s2 * c2 + c * c2 * s3) * w1sq
            r3 += (self.I3 * s3 * c3 + c * s2 * c3) * w1sq
        m12 = c * cd
        det = self.J2 * self.I3 - m12 * m12
        return np.array((w1, v, w2, (self.I3 * r2 - m12 * r3) / det, w3, (self.J2 * r3 - m12 * r2) / det))

    def f(self, x: NDArray, u: NDArray) -> NDArray:
        """The vector field of the six states ``(theta1, w1, theta2, w2, theta3, w3)``."""
        v = u[:, 0]
        a2, a3 = self.accel(x, v)
        return np.stack([x[:, 1], v, x[:, 3], a2, x[:, 5], a3], axis=1)

    def jacobian(self, x: NDArray, u: NDArray) -> tuple[NDArray, NDArray]:
        """Analytic ``(A, B)`` at one point: ``d(M^-1 r) = M^-1 (dr - dM a)``.

        At an equilibrium this reduces to (3.12)-(3.14):
        ``[a43 a44 a45 a46; a63 a64 a65 a66] = M^-1 [k2 g cos theta2*, -mu2, 0, 0; 0, 0, k3 g cos theta3*, -mu3]``
        and ``[b4; b6] = M^-1 [-k2 L1 cos theta2*; -k3 L1 cos theta3*]``.
        """
        w1, q2, w2, q3, w3 = (float(x[i]) for i in range(1, 6))
        v = float(u[0])
        c, L1, g, k2, k3 = self.c, self.L1, self.g, self.k2, self.k3
        s2, c2, s3, c3 = np.sin(q2), np.cos(q2), np.sin(q3), np.cos(q3)
        sd, cd = np.sin(q2 - q3), np.cos(q2 - q3)
        a2, a3 = (float(a[0]) for a in self.accel(np.asarray(x, dtype=float)[None, :], np.array([v])))

        # columns: theta1, w1, theta2, w2, theta3, w3, u
        dr = np.zeros((2, 7))
        dr[0, 2] = -c * w3**2 * cd + k2 * g * c2 + v * k2 * L1 * s2
        dr[0, 3] = -self.mu2
        dr[0, 4] = c * w3**2 * cd
        dr[0, 5] = -2.0 * c * w3 * sd
        dr[0, 6] = -k2 * L1 * c2
        dr[1, 2] = c * w2**2 * cd
        dr[1, 3] = 2.0 * c * w2 * sd
        dr[1, 4] = -c * w2**2 * cd + k3 * g * c3 + v * k3 * L1 * s3
        dr[1, 5] = -self.mu3
        dr[1, 6] = -k3 * L1 * c3
        if self.centrifugal:
            dr[0, 1] = 2.0 * w1 * (0.5 * self.J2 * np.sin(2.0 * q2) + c * c2 * s3)
            dr[0, 2] += (self.J2 * np.cos(2.0 * q2) - c * s2 * s3) * w1**2
            dr[0, 4] += c * c2 * c3 * w1**2
            dr[1, 1] = 2.0 * w1 * (0.5 * self.I3 * np.sin(2.0 * q3) + c * s2 * c3)
            dr[1, 2] += c * c2 * c3 * w1**2
            dr[1, 4] += (self.I3 * np.cos(2.0 * q3) - c * s2 * s3) * w1**2
        # M depends on theta2 - theta3 only, through M12 = c cos(theta2 - theta3)
        dm12 = -c * sd  # d M12 / d theta2 (and minus that along theta3)
        dr[0, 2] -= dm12 * a3
        dr[1, 2] -= dm12 * a2
        dr[0, 4] += dm12 * a3
        dr[1, 4] += dm12 * a2
        m12 = c * cd
        det = self.J2 * self.I3 - m12**2
        minv = np.array([[self.I3, -m12], [-m12, self.J2]]) / det
        da = minv @ dr

        A = np.zeros((6, 6))
        A[0, 1] = A[2, 3] = A[4, 5] = 1.0
        A[3, :] = da[0, :6]
        A[5, :] = da[1, :6]
        B = np.array([[0.0], [1.0], [0.0], [da[0, 6]], [0.0], [da[1, 6]]])
        return A, B


_LINK_EQUILIBRIA = {
    # first word = link 2 (theta2), second = link 3 (theta3); 0 is up, pi is down
    "down_down": [0.0, 0.0, np.pi, 0.0, np.pi, 0.0],
    "down_up": [0.0, 0.0, np.pi, 0.0, 0.0, 0.0],
    "up_down": [0.0, 0.0, 0.0, 0.0, np.pi, 0.0],
    "up_up": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
}


class TwoLinkPlant(Plant):
    """A plant whose two vertical links are a :class:`TwoLinkCore` (set as ``self._core`` in
    ``_setup``): the vector field, its fast path, the Jacobian and the four equilibria."""

    def _f(self, x, u):
        return self._core.f(x, u)

    def _f1(self, x, u):
        return self._core.f1(x, u)

    def _jacobian(self, x, u):
        return self._core.jacobian(x, u)

    def _native_model(self):
        from dmdl.plants.integrate import NativeModel

        k = self._core
        if type(k) is not TwoLinkCore:  # a subclassed core may compute something else
            return None
        return NativeModel.TWO_LINK, (
            k.J2, k.I3, k.c, k.k2, k.k3, k.g, k.L1, k.mu2, k.mu3, 1.0 if k.centrifugal else 0.0,
        )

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

    def _setup(self) -> None:
        p = self.params
        self._core = TwoLinkCore.from_links(p, L1=p["L1"], mu2=p["mu2"], mu3=p["mu3"], centrifugal=True)
        self._core.check(self.name)

