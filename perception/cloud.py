"""The point cloud as the decision core receives it: points in the sensor's own frame, the time they
were captured and how the sensor is mounted on the body. Pure data; no I/O."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from perception.frames import euler_to_quat_wxyz


@dataclass(frozen=True)
class SensorMount:
    """Where the LiDAR sits on the vehicle: its origin in the body frame (FRD, metres) and the rotation
    from the sensor frame to the body frame as a quaternion (w, x, y, z). The default is a sensor at the
    body origin with its axes on the body's (x forward, y right, z down)."""

    translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quaternion_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    @classmethod
    def from_rpy_deg(cls, translation_m, rpy_deg) -> SensorMount:
        """A mount at `translation_m` (body FRD, m) turned by roll, pitch, yaw `rpy_deg` (degrees, ZYX as
        PX4's Euler angles, sensor to body): (0, 0, 0) is the identity, (180, 0, 0) upside down."""
        q = euler_to_quat_wxyz(*(math.radians(float(a)) for a in rpy_deg))
        return cls(tuple(float(v) for v in translation_m), tuple(float(v) for v in q))


def sector_of(points: np.ndarray, count: int) -> np.ndarray:
    """The azimuth sector (N,) int64 of each point (N, 3) of a scan, sensor frame, among `count` equal
    sectors (Coverage): floor((atan2(y, x) + pi) / (2 pi / count)), in [0, count); a point whose x or y is
    not finite has no azimuth and goes in sector 0. The one definition of a point's sector: the cloud
    stream's sender (flight.cloud_wire) and the decision core's memory of sectors (perception.sectors)."""
    p = np.asarray(points, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        azimuth = np.arctan2(p[:, 1], p[:, 0])
    index = np.floor((azimuth + math.pi) / (2.0 * math.pi / count))
    # Not np.isfinite(index): atan2 of an infinity is finite (atan2(inf, 1) = pi / 2), yet it is no azimuth.
    index = np.where(np.isfinite(p[:, 0]) & np.isfinite(p[:, 1]), index, 0.0)
    return np.clip(index, 0, count - 1).astype(np.int64)


@dataclass(frozen=True)
class Coverage:
    """Which azimuth sectors of a scan arrived (the cloud stream loses datagrams, and each datagram is a
    sector: docs/cloud-stream.md).

    sector_count: n sectors tiling the sensor's azimuth, sector i spanning [-pi + 2 pi i / n,
    -pi + 2 pi (i + 1) / n) rad in the sensor frame (azimuth atan2(y, x): x forward, y right, so positive
    is to the right). missing: the indices of the sectors that did not arrive whole, increasing (empty:
    the whole scan). A cloud without a Coverage (None: a simulated scan, a log from before sectors) is
    whole and says nothing of its sectors.
    """

    sector_count: int
    missing: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if not 1 <= self.sector_count <= 65535:
            raise ValueError(f"Coverage: sector_count must be in [1, 65535], got {self.sector_count}")
        if any(not 0 <= i < self.sector_count for i in self.missing) or list(self.missing) != sorted(set(self.missing)):
            raise ValueError("Coverage: missing must be increasing sector indices below sector_count")

    @property
    def complete(self) -> bool:
        return not self.missing


@dataclass(frozen=True)
class Cloud:
    """One LiDAR scan.

    points_sensor: (N, 3) float32, metres, in the sensor frame; may hold NaN or infinite rows from a
    real driver (perception drops and counts them). capture_time_s: when the scan was taken, on the
    vehicle's clock (MAVLink time_boot_ms / 1000). scan_id: increasing per scan, for loss accounting.
    coverage: which azimuth sectors arrived (None: the whole scan, no sectors known); for the sectors that
    did not, the decision core keeps what it last saw there (perception.sectors).
    """

    points_sensor: np.ndarray
    capture_time_s: float
    scan_id: int = 0
    mount: SensorMount = field(default_factory=SensorMount)
    coverage: Coverage | None = None
