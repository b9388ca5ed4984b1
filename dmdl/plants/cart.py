"""The normalised cart pendulum (3.19)/(4.1), the setting of Chapter 4."""

from __future__ import annotations

__all__ = ["CartPendulum"]

import math

import numpy as np

from dmdl.plants.base import Plant


class CartPendulum(Plant):
    """Normalised cart pendulum ``theta1ddot = u``, ``theta2ddot = sin theta2 + u cos theta2`` (3.19).

    ``theta2 = 0`` is up, ``pi`` down.  ``theta1`` is the cart's (normalised) position, which
    on the long-armed rotary rig this approximates is an angle: it is treated as living on the
    circle, so the region of attraction along ``Ker A`` is ``S^1 x B^3`` (Remark 4.1.2).
    At the top, (4.2)/(3.21): ``A[0,1] = A[2,3] = A[3,2] = 1``, ``b = (0, 1, 0, 1)``.
    """

    name = "cart_pendulum"
    source = "(3.19)/(4.1)"
    description = "normalised cart pendulum, acceleration input"
    state_names = ("theta1", "theta1_dot", "theta2", "theta2_dot")
    angles = ("theta1", "theta2")
    default_u_max = (1.0,)

    def _f(self, x, u):
        s, c = np.sin(x[:, 2]), np.cos(x[:, 2])
        v = u[:, 0]
        return np.stack([x[:, 1], v, x[:, 3], s + v * c], axis=1)

    def _f1(self, x, u):
        _, th1d, th2, th2d = x.tolist()
        v = float(u[0])
        return np.array((th1d, v, th2d, math.sin(th2) + v * math.cos(th2)))

    def _jacobian(self, x, u):
        s, c = np.sin(x[2]), np.cos(x[2])
        A = np.zeros((4, 4))
        A[0, 1] = A[2, 3] = 1.0
        A[3, 2] = c - u[0] * s
        B = np.array([[0.0], [1.0], [0.0], [c]])
        return A, B

    def _native_model(self):
        from dmdl.plants.integrate import NativeModel

        return NativeModel.CART_PENDULUM, ()

    def vertical_link(self):
        from dmdl.plants.base import VerticalLink

        return VerticalLink(angle=2, rate=3, w0sq=1.0)  # (3.19) is normalised: w0 = 1

    def _equilibria(self):
        return {"up": [0.0, 0.0, 0.0, 0.0], "down": [0.0, 0.0, np.pi, 0.0]}
