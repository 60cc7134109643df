"""Frame conversions, used only at the edges (files from other tools, plots).

Inside dualtrack everything is PX4 local NED: x north, y east, z down, metres and radians; yaw turns
about the down axis, from north towards east. Body frame is FRD. Each conversion here is named for what
it converts, so that a reader can see where a frame changes.
"""

from __future__ import annotations

import math

import numpy as np

# ENU (x east, y north, z up) and NED (x north, y east, z down) swap x and y and flip z.
_ENU_NED_SWAP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def enu_to_ned(vector_enu: np.ndarray | list[float]) -> np.ndarray:
    """A point or vector (..., 3) from ENU to NED. The same matrix converts NED back to ENU."""
    return np.asarray(vector_enu, dtype=float) @ _ENU_NED_SWAP.T


ned_to_enu = enu_to_ned


def heading_enu_to_ned(yaw_enu_rad: float) -> float:
    """The heading of a body x axis: ENU yaw (counter-clockwise from east) to NED yaw (from north)."""
    return wrap_pi(math.pi / 2.0 - yaw_enu_rad)


def wrap_pi(angle_rad: float) -> float:
    """An angle wrapped to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def yaw_matrix_ned(yaw_rad: float) -> np.ndarray:
    """Rotation (3, 3) about the NED down axis: body x at yaw 0 points north, at pi/2 east."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def ned_to_plot_top(points_ned: np.ndarray) -> np.ndarray:
    """NED points (..., 3) to a map view (..., 2): east to the right, north up."""
    points_ned = np.asarray(points_ned, dtype=float)
    return np.stack([points_ned[..., 1], points_ned[..., 0]], axis=-1)


def ned_to_plot_side(points_ned: np.ndarray, horizontal_axis: int) -> np.ndarray:
    """NED points (..., 3) to a side view (..., 2): the chosen horizontal NED axis (0 north, 1 east)
    to the right, altitude (-z) up."""
    points_ned = np.asarray(points_ned, dtype=float)
    return np.stack([points_ned[..., horizontal_axis], -points_ned[..., 2]], axis=-1)


# ---- attitude ------------------------------------------------------------------------------------
# Quaternions are Hamilton, scalar first (w, x, y, z), and rotate body (FRD) vectors into NED, as PX4's
# ATTITUDE_QUATERNION does: v_ned = R(q) @ v_body.


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of quaternions (w, x, y, z)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_wxyz_to_matrix(q_wxyz) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion (w, x, y, z); normalised first."""
    w, x, y, z = np.asarray(q_wxyz, dtype=float) / np.linalg.norm(q_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def euler_to_quat_wxyz(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Body-to-NED quaternion (w, x, y, z) from ZYX Euler angles (yaw, then pitch, then roll), as PX4."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def quat_wxyz_to_euler(q_wxyz) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in radians, ZYX, of a body-to-NED quaternion."""
    r = quat_wxyz_to_matrix(q_wxyz)
    roll = math.atan2(r[2, 1], r[2, 2])
    pitch = -math.asin(max(-1.0, min(1.0, r[2, 0])))
    yaw = math.atan2(r[1, 0], r[0, 0])
    return roll, pitch, yaw
