"""The point cloud as the decision core receives it: points in the sensor's own frame, the time they
were captured and how the sensor is mounted on the body. Pure data; no I/O."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class SensorMount:
    """Where the LiDAR sits on the vehicle: its origin in the body frame (FRD, metres) and the rotation
    from the sensor frame to the body frame as a quaternion (w, x, y, z). The default is a sensor at the
    body origin with its axes on the body's (x forward, y right, z down)."""

    translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quaternion_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Cloud:
    """One LiDAR scan.

    points_sensor: (N, 3) float32, metres, in the sensor frame; may hold NaN or infinite rows from a
    real driver (perception drops and counts them). capture_time_s: when the scan was taken, on the
    vehicle's clock (MAVLink time_boot_ms / 1000). scan_id: increasing per scan, for loss accounting.
    """

    points_sensor: np.ndarray
    capture_time_s: float
    scan_id: int = 0
    mount: SensorMount = field(default_factory=SensorMount)
