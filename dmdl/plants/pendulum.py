"""The damped pendulum of Section 2.3, the plant of the pulse atoms."""

from __future__ import annotations

__all__ = ["DampedPendulum"]

import math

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

    def _f(self, x, u):
        c = self.params["damping"]
        return np.stack([x[:, 1], -c * x[:, 1] - np.sin(x[:, 0]) + u[:, 0]], axis=1)

    def _f1(self, x, u):
        th, thd = x.tolist()
        return np.array((thd, -self.params["damping"] * thd - math.sin(th) + float(u[0])))

    def _jacobian(self, x, u):
        c = self.params["damping"]
        return np.array([[0.0, 1.0], [-np.cos(x[0]), -c]]), np.array([[0.0], [1.0]])

    def _native_model(self):
        from dmdl.plants.integrate import NativeModel

        return NativeModel.PENDULUM, (self.params["damping"],)

    def pendulum_damping(self):
        return float(self.params["damping"])

    def _equilibria(self):
        return {"down": [0.0, 0.0], "up": [np.pi, 0.0]}
