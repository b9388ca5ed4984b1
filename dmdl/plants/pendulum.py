"""The damped pendulum of Section 2.3, the plant of the pulse atoms."""

from __future__ import annotations

__all__ = ["DampedPendulum"]

import numpy as np

from dmdl.plants.base import Plant


class DampedPendulum(Plant):
    """The damped pendulum ``xddot + c xdot + sin x = u`` (2.5), thesis value ``c = 1``.

    Here ``x = 0`` is hanging down (stable) and ``x = pi`` up (unstable): (2.5) measures the
    angle from the bottom, unlike the rotary rigs of Chapter 3.  Equilibria ``(2 k pi, 0)``
    are stable and ``((2k + 1) pi, 0)`` unstable.
    """

    name = "pendulum"
    source = "(2.5)"
    description = "damped pendulum xddot + c xdot + sin x = u"
    state_names = ("x", "x_dot")
    angles = ("x",)
    defaults = {"damping": 1.0}
    param_doc = {"damping": "viscous damping c (thesis: 1)"}
    default_u_max = (100.0,)

    @staticmethod
    def equations(x, u, k, m):
        """(2.5): ``xddot = -c xdot - sin x + u``."""
        th, thd = x
        (v,) = u
        return (thd, -k.damping * thd - m.sin(th) + v)

    def pendulum_damping(self):
        return float(self.params["damping"])

    def _equilibria(self):
        return {"down": [0.0, 0.0], "up": [np.pi, 0.0]}
