"""The normalised cart pendulum (3.19)/(4.1), the setting of Chapter 4."""

from __future__ import annotations

__all__ = ["CartPendulum"]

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

    @staticmethod
    def equations(x, u, k, m):
        """(3.19): ``theta1ddot = u``, ``theta2ddot = sin theta2 + u cos theta2``."""
        _, th1d, th2, th2d = x
        (v,) = u
        return (th1d, v, th2d, m.sin(th2) + v * m.cos(th2))

    def vertical_link(self):
        from dmdl.plants.base import VerticalLink

        return VerticalLink(angle=2, rate=3, w0sq=1.0)  # (3.19) is normalised: w0 = 1

    def _equilibria(self):
        return {"up": [0.0, 0.0, 0.0, 0.0], "down": [0.0, 0.0, np.pi, 0.0]}
