"""Kinematic and first-order examples of Chapter 2: the double integrator, the torus, the counter."""

from __future__ import annotations

__all__ = ["DoubleIntegrator", "Torus", "AnalogCounter"]

import numpy as np

from dmdl.plants.base import Plant


class DoubleIntegrator(Plant):
    """The double integrator ``thetaddot = u`` (2.2), with ``theta`` on the circle.

    A rest-to-rest full turn needs ``integral u(t)(T - t) dt = 2 pi`` and ``integral u dt = 0``
    (2.4).
    """

    input_dimension = (-2, 1)
    name = "double_integrator"
    source = "(2.2)"
    description = "double integrator thetaddot = u"
    state_names = ("theta", "theta_dot")
    angles = ("theta",)
    default_u_max = (1.0,)

    def _f(self, x, u):
        return np.stack([x[:, 1], u[:, 0]], axis=1)

    def _jacobian(self, x, u):
        return np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]])

    def _native_model(self):
        from dmdl.plants.integrate import NativeModel

        return NativeModel.DOUBLE_INTEGRATOR, ()

    def _equilibria(self):
        return {"rest": [0.0, 0.0]}


class Torus(Plant):
    """The torus ``theta1dot = u1, theta2dot = u2`` (Section 2.2): MDL's kinematic example.

    Every point is an equilibrium under ``u = 0``; the atom ``l(alpha, beta, T)`` displaces the
    angles by ``(alpha, beta)`` in time ``T``.
    """

    input_dimension = (-1, 1)
    name = "torus"
    source = "Section 2.2"
    description = "kinematic torus theta1dot = u1, theta2dot = u2"
    state_names = ("theta1", "theta2")
    angles = ("theta1", "theta2")
    input_names = ("u1", "u2")
    default_u_max = (1.0, 1.0)

    def _f(self, x, u):
        return u[:, :2] + 0.0 * x

    def _jacobian(self, x, u):
        return np.zeros((2, 2)), np.eye(2)

    def _native_model(self):
        from dmdl.plants.integrate import NativeModel

        return NativeModel.TORUS, ()

    def _equilibria(self):
        return {"origin": [0.0, 0.0]}


class AnalogCounter(Plant):
    """Brockett's analog counter ``xdot = -sin(2 pi x) + u`` (Section 2.1).

    Integers are stable equilibria and half-integers unstable ones; each pulse of ``u``
    large enough to push ``x`` past the next half-integer advances the count by one.
    """

    name = "counter"
    source = "Section 2.1"
    description = "Brockett's analog counter xdot = -sin(2 pi x) + u"
    state_names = ("x",)
    angles = ()
    default_u_max = (2.0,)

    def _f(self, x, u):
        return -np.sin(2.0 * np.pi * x) + u[:, :1]

    def _jacobian(self, x, u):
        return np.array([[-2.0 * np.pi * np.cos(2.0 * np.pi * x[0])]]), np.array([[1.0]])

    def _native_model(self):
        from dmdl.plants.integrate import NativeModel

        return NativeModel.COUNTER, ()

    def _equilibria(self):
        return {"zero": [0.0], "half": [0.5], "one": [1.0]}
