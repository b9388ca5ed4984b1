"""The public names other parts of the project and outside checks call (issue 2's list)."""

from __future__ import annotations

import numpy as np
import pytest

import dmdl
from dmdl import control, plants
from dmdl.errors import ControlDesignError, DmdlError, ParameterError, ShapeError, UnknownNameError


def test_plant_api_on_the_cart_pendulum():
    p = plants.load("cart_pendulum")
    assert p.state_names == ("theta1", "theta1_dot", "theta2", "theta2_dot")
    A, B = p.linearize(p.equilibria["up"], 0.0)
    # (4.2): A[0,1] = A[2,3] = A[3,2] = 1, b = (0, 1, 0, 1)
    expected = np.zeros((4, 4))
    expected[0, 1] = expected[2, 3] = expected[3, 2] = 1.0
    assert np.array_equal(A, expected) and np.array_equal(B[:, 0], [0, 1, 0, 1])
    assert p.f(np.zeros((3, 4)), np.zeros((3, 1))).shape == (3, 4)


def test_control_api_names_and_conventions():
    A = np.array([[1.0, 2.0], [0.0, -1.0]])
    b = np.array([2.0, 1.0])
    Q = np.array([[14.0, 2.0], [2.0, 12.0]])
    K_thesis = control.thesis_riccati(A, b, Q)
    assert K_thesis == pytest.approx(np.array([[2, -1], [-1, 3]]), abs=1e-9)  # Example (4.30)
    K, S, E = control.lqr(A, b[:, None], Q, 0.5)
    assert S == pytest.approx(K_thesis, abs=1e-9)  # (4.5) is the ARE with R = 1/2 ...
    assert K[0] == pytest.approx(2 * b @ K_thesis, abs=1e-9)  # ... whose LQR gain is 2 b'K, not b'K
    region = control.region_of_attraction(A, b, K_thesis, 1.0)
    assert region.contains(np.zeros(2)) and region.margin(np.zeros(2)) > 0
    assert not region.contains(np.array([10.0, 10.0])) and region.margin(np.array([10.0, 10.0])) < 0
    k = control.min_gain(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([0.0, 1.0]), -1.0)
    # the double integrator: k = (s^2, -2 s), a double pole at s; the solver aims at
    # s = sigma (1 + 2e-3), just left of sigma (docs/control.md)
    s = -1.0 * (1 + 2e-3)
    assert k == pytest.approx([s * s, -2 * s], abs=1e-6)
    A_star = control.fla_weighted(np.eye(2), np.array([1.0, 0.0]), np.eye(2))
    assert A_star == pytest.approx(np.array([[0.0, 0.0], [0.0, 1.0]]))  # (I - bb'/(b'b)) A


@pytest.mark.parametrize("call,exc", [
    (lambda: plants.load("nope"), UnknownNameError),
    (lambda: plants.load("pendulum", dampin=1.0), UnknownNameError),
    (lambda: plants.load("pendulum", damping=float("nan")), ParameterError),
    (lambda: plants.load("pendulum", u_max=0), ParameterError),
    (lambda: plants.load("pendulum").f(np.zeros(3)), ShapeError),
    (lambda: control.lqr(np.eye(2), np.zeros((2, 1)), np.eye(2), 1), ControlDesignError),
])
def test_bad_input_is_a_dmdl_error_and_a_value_error(call, exc):
    with pytest.raises(exc) as info:
        call()
    assert isinstance(info.value, DmdlError) and isinstance(info.value, ValueError)
    assert "expected" in str(info.value) or "unknown" in str(info.value) or "stabilis" in str(info.value)


def test_version_and_root_error():
    assert dmdl.__version__ and issubclass(dmdl.DmdlError, Exception)
