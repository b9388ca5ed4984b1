"""Kinematic and first-order examples of Chapter 2: the double integrator, the torus, the counter."""

from __future__ import annotations

__all__ = ["DoubleIntegrator", "Torus", "AnalogCounter"]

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

    @staticmethod
    def equations(x, u, k, m):
        """(2.2): ``thetaddot = u``."""
        return (x[1], u[0])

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

    @staticmethod
    def equations(x, u, k, m):
        """``theta_i dot = u_i``; the ``0 x`` keeps a non-finite state non-finite."""
        return (u[0] + 0.0 * x[0], u[1] + 0.0 * x[1])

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

    @staticmethod
    def equations(x, u, k, m):
        """``xdot = -sin(2 pi x) + u``."""
        return (-m.sin(2.0 * m.pi * x[0]) + u[0],)

    def _equilibria(self):
        return {"zero": [0.0], "half": [0.5], "one": [1.0]}
