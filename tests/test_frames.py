"""Frame conversions: ENU/NED at the edges, and the body-to-NED attitude convention of PX4."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from perception.frames import (
    enu_to_ned,
    euler_to_quat_wxyz,
    ned_to_enu,
    ned_to_plot_side,
    ned_to_plot_top,
    quat_wxyz_to_euler,
    quat_wxyz_to_matrix,
    wrap_pi,
    yaw_matrix_ned,
)


def test_enu_ned_round_trip_and_plot_views():
    p = np.array([[1.0, 2.0, 3.0], [-4.0, 5.0, -6.0]])
    np.testing.assert_allclose(ned_to_enu(enu_to_ned(p)), p)
    np.testing.assert_allclose(ned_to_plot_top(np.array([3.0, 4.0, -2.0])), [4.0, 3.0])  # east right, north up
    np.testing.assert_allclose(ned_to_plot_side(np.array([3.0, 4.0, -2.0]), 0), [3.0, 2.0])  # altitude up


def test_attitude_convention():
    # Yaw pi/2: the nose points east. Pitch up: the nose rises (NED z negative). Roll right: the right
    # wing drops (NED z positive).
    np.testing.assert_allclose(
        quat_wxyz_to_matrix(euler_to_quat_wxyz(0, 0, math.pi / 2)) @ [1, 0, 0], [0, 1, 0], atol=1e-12
    )
    assert (quat_wxyz_to_matrix(euler_to_quat_wxyz(0, 0.3, 0)) @ [1, 0, 0])[2] < 0
    assert (quat_wxyz_to_matrix(euler_to_quat_wxyz(0.3, 0, 0)) @ [0, 1, 0])[2] > 0
    np.testing.assert_allclose(quat_wxyz_to_matrix(euler_to_quat_wxyz(0, 0, 0.7)), yaw_matrix_ned(0.7), atol=1e-12)


angle = st.floats(-1.4, 1.4)


@given(angle, angle, st.floats(-3.1, 3.1))
def test_euler_quaternion_round_trip(roll, pitch, yaw):
    q = euler_to_quat_wxyz(roll, pitch, yaw)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12
    np.testing.assert_allclose(quat_wxyz_to_euler(q), [roll, pitch, yaw], atol=1e-9)
    r = quat_wxyz_to_matrix(q)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)


def test_wrap_pi():
    assert wrap_pi(3 * math.pi / 2) == -math.pi / 2
    assert wrap_pi(-math.pi) == -math.pi
