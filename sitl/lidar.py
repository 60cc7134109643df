"""The simulated 3D LiDAR: one scan of the world from the vehicle's pose, as a `Cloud` in the sensor frame.

The sensor is the paper's: 360 deg horizontally at 1 deg, [-30, +30] deg vertically at 1 deg, returns
between 0.12 m and 4 m, 10 scans a second. It is mounted on the body (`SensorMount`), so it tilts and
turns with the vehicle: a vehicle pitched nose down sees the ground sooner ahead of it.

Sensor frame: x forward, y right, z down (as the body's FRD when the mount is the identity). A ray's
azimuth turns from x towards y (clockwise seen from above, like NED yaw); its elevation is positive
above the sensor's horizontal plane, that is towards -z. So the unit direction of a ray is

    d = (cos(el) cos(az), cos(el) sin(az), -sin(el)).

All rays of a scan are cast in one `World.cast_rays` call at the scan's time, so that a moving
obstacle is where it is at that instant (a real spinning LiDAR smears over its 0.1 s sweep; the
policies were trained on the paper's instantaneous Gazebo scans, so this one is instantaneous too).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flight.mission import Mission
from perception.cloud import Cloud, SensorMount
from perception.frames import quat_wxyz_to_matrix
from sitl.world import World


@dataclass(frozen=True)
class LidarConfig:
    """The scan pattern and the measurement model of the simulated LiDAR.

    Defaults are the paper's sensor: azimuths 0, 1, ..., 359 deg (360 columns) and 60 rows of elevation
    at the centres -29.5, -28.5, ..., +29.5 deg of the 1 deg bins of the [-30, +30] deg field, so
    360 x 60 = 21,600 rays a scan. A ray returns a point when it hits a surface (an obstacle or the
    ground) at a measured range within [min_range_m, max_range_m].

    range_noise_m is the standard deviation (metres) of Gaussian noise added to each measured range,
    along its ray; dropout is the probability, per ray, that a ray which hit something returns nothing.
    """

    horizontal_fov_deg: float = 360.0
    horizontal_resolution_deg: float = 1.0
    vertical_min_deg: float = -30.0
    vertical_max_deg: float = 30.0
    vertical_resolution_deg: float = 1.0
    min_range_m: float = 0.12
    max_range_m: float = 4.0
    rate_hz: float = 10.0
    range_noise_m: float = 0.0
    dropout: float = 0.0

    def __post_init__(self) -> None:
        values = [getattr(self, f) for f in self.__dataclass_fields__]
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"LidarConfig values must be finite numbers, got {self}")
        if not 0.0 < self.horizontal_fov_deg <= 360.0 or self.horizontal_resolution_deg <= 0.0:
            raise ValueError("horizontal_fov_deg must be in (0, 360] and horizontal_resolution_deg positive")
        if self.vertical_max_deg <= self.vertical_min_deg or self.vertical_resolution_deg <= 0.0:
            raise ValueError("vertical_max_deg must exceed vertical_min_deg and vertical_resolution_deg be positive")
        rows = self.elevations_deg  # a field's edges may pass +-90 by half a row: its beams may not
        if not -90.0 - 1e-9 <= rows[0] <= rows[-1] <= 90.0 + 1e-9:
            raise ValueError("the beams' elevations must lie within [-90, 90] deg")
        if not 0.0 <= self.min_range_m < self.max_range_m:
            raise ValueError("need 0 <= min_range_m < max_range_m")
        if self.rate_hz <= 0.0 or self.range_noise_m < 0.0 or not 0.0 <= self.dropout < 1.0:
            raise ValueError("need rate_hz > 0, range_noise_m >= 0 and 0 <= dropout < 1")

    @classmethod
    def from_mission(cls, mission: Mission) -> LidarConfig:
        """The mission's `sensor:` (flight/sensors.py; the paper's sensor by default): its `channels` beams
        from vertical_min_deg to vertical_max_deg, both included, are the centres of as many bins."""
        s = mission.sensor
        step = (s.vertical_max_deg - s.vertical_min_deg) / (s.channels - 1) if s.channels > 1 else 1.0
        return cls(
            horizontal_resolution_deg=360.0 / s.columns,
            vertical_min_deg=s.vertical_min_deg - step / 2.0,
            vertical_max_deg=s.vertical_max_deg + step / 2.0,
            vertical_resolution_deg=step,
            min_range_m=float(s.min_range_m),
            max_range_m=float(s.max_range_m),
            rate_hz=float(s.rate_hz),
            range_noise_m=float(s.range_noise_m),
            dropout=float(s.dropout),
        )

    @property
    def period_s(self) -> float:
        """Time between two scans, seconds."""
        return 1.0 / self.rate_hz

    @property
    def azimuths_deg(self) -> np.ndarray:
        """Column azimuths (n_columns,), degrees from sensor x towards sensor y: 0, 1, ..., 359 by default."""
        n = max(1, round(self.horizontal_fov_deg / self.horizontal_resolution_deg))
        return np.arange(n, dtype=float) * self.horizontal_resolution_deg

    @property
    def elevations_deg(self) -> np.ndarray:
        """Row elevations (n_rows,), degrees above the sensor's horizontal plane, lowest first: the centres
        of the vertical bins, -29.5 ... +29.5 by default."""
        n = max(1, round((self.vertical_max_deg - self.vertical_min_deg) / self.vertical_resolution_deg))
        return self.vertical_min_deg + (np.arange(n, dtype=float) + 0.5) * self.vertical_resolution_deg

    @property
    def n_rays(self) -> int:
        """Rays per scan: 21,600 by default."""
        return len(self.azimuths_deg) * len(self.elevations_deg)

    def ray_directions_sensor(self) -> np.ndarray:
        """Unit ray directions (n_rays, 3), float64, in the sensor frame (x forward, y right, z down).

        Row-major: ray `row * n_columns + column` has elevation `elevations_deg[row]` and azimuth
        `azimuths_deg[column]`."""
        el = np.deg2rad(self.elevations_deg)[:, None]
        az = np.deg2rad(self.azimuths_deg)[None, :]
        d = np.stack(
            np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)),
            axis=-1,
        )
        return d.reshape(-1, 3)


def mount_from_mission(mission: Mission) -> SensorMount:
    """The mission's `sensor.mount` as a SensorMount: the body-frame origin and the sensor-to-body rotation
    of its roll, pitch and yaw (degrees, ZYX)."""
    return SensorMount.from_rpy_deg(mission.sensor.mount.translation_m, mission.sensor.mount.rpy_deg)


class LidarSimulator:
    """Scans a `World` from a pose on the vehicle's body.

    world: the mission's world. config: the scan pattern and measurement model. mount: where the sensor
    sits on the body (FRD translation, sensor-to-body rotation). seed: seeds the numpy Generator that
    draws range noise and dropout; two simulators with the same seed, world and poses give the same scans.
    directions_sensor: unit ray directions (n, 3), FRD, instead of the config's pattern (an emulated
    sensor's own beams, sitl/ouster_link.py); the config's range limits, noise and dropout still apply.
    """

    def __init__(
        self,
        world: World,
        config: LidarConfig | None = None,
        mount: SensorMount | None = None,
        seed: int = 0,
        directions_sensor: np.ndarray | None = None,
    ):
        self.world = world
        self.config = config if config is not None else LidarConfig()
        self.mount = mount if mount is not None else SensorMount()
        self._rng = np.random.default_rng(seed)
        # Computed once: the scan pattern never changes, only the pose that turns it into NED.
        if directions_sensor is None:
            self._directions_sensor = self.config.ray_directions_sensor()
        else:
            d = np.asarray(directions_sensor, dtype=float)
            if d.ndim != 2 or d.shape[1] != 3 or not np.all(np.isfinite(d)):
                raise ValueError("directions_sensor must be finite (n, 3) unit vectors")
            self._directions_sensor = d / np.linalg.norm(d, axis=1, keepdims=True)
        self._mount_translation_body = np.asarray(self.mount.translation_m, dtype=float).reshape(3)
        q = np.asarray(self.mount.quaternion_wxyz, dtype=float).reshape(4)
        # A unit quaternion, as the cloud stream (flight/cloud_wire.py) requires of the mount it sends on.
        if not (np.all(np.isfinite(self._mount_translation_body)) and np.all(np.isfinite(q))):
            raise ValueError(f"the sensor mount must be finite, got {self.mount}")
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise ValueError(f"the sensor mount's quaternion (w, x, y, z) must have unit length, got {self.mount}")
        self._mount_rotation = quat_wxyz_to_matrix(q)  # sensor -> body

    @property
    def directions_sensor(self) -> np.ndarray:
        """The scan's unit ray directions (n_rays, 3) in the sensor frame; see `LidarConfig.ray_directions_sensor`."""
        return self._directions_sensor

    def sensor_pose_ned(self, position_ned, quaternion_wxyz) -> tuple[np.ndarray, np.ndarray]:
        """The sensor's origin (3,) in NED metres and its sensor-to-NED rotation (3, 3), for a vehicle at
        `position_ned` (3,) with body(FRD)-to-NED attitude `quaternion_wxyz` (4,)."""
        r_body = quat_wxyz_to_matrix(quaternion_wxyz)
        origin = np.asarray(position_ned, dtype=float) + r_body @ self._mount_translation_body
        return origin, r_body @ self._mount_rotation

    def measure_ranges(self, position_ned, quaternion_wxyz, t_s: float) -> np.ndarray:
        """Measured range of every ray (n_rays,), metres, in the order of `directions_sensor`; +inf where the
        ray returns nothing (no hit, out of [min_range_m, max_range_m] after noise, or dropped out).

        Draws from the simulator's Generator (noise and dropout), like `scan`."""
        cfg = self.config
        origin, r_sensor_to_ned = self.sensor_pose_ned(position_ned, quaternion_wxyz)
        directions_ned = self._directions_sensor @ r_sensor_to_ned.T
        if not (cfg.range_noise_m > 0.0 or cfg.dropout > 0.0):
            # Exact ranges, nothing drawn: a ray returns its true range when that is within the limits (the
            # same numbers as below, without gathering the hits first). No hit beyond max_range_m can
            # return, so the world need not find those (it skips the obstacles that are all out of range).
            true_m = self.world.cast_rays(origin, directions_ned, t_s, ground=True, max_range_m=cfg.max_range_m)
            keep = (true_m >= cfg.min_range_m) & (true_m <= cfg.max_range_m)
            return np.where(keep, true_m, np.inf).astype(float, copy=False)
        # With noise, every hit counts: the draws are one per hit, and noise can bring a far one in range.
        true_m = self.world.cast_rays(origin, directions_ned, t_s, ground=True)
        hit = np.flatnonzero(np.isfinite(true_m))
        measured_m = true_m[hit]
        # Draw only for the rays that hit: the statistics per ray are the same, and it is cheaper.
        if cfg.range_noise_m > 0.0:
            measured_m = measured_m + self._rng.normal(0.0, cfg.range_noise_m, size=len(hit))
        keep = (measured_m >= cfg.min_range_m) & (measured_m <= cfg.max_range_m)
        if cfg.dropout > 0.0:
            keep &= self._rng.random(len(hit)) >= cfg.dropout
        out = np.full(len(true_m), np.inf)
        out[hit[keep]] = measured_m[keep]
        return out

    def scan(self, position_ned, quaternion_wxyz, t_s: float, scan_id: int = 0) -> Cloud:
        """One scan from a vehicle at `position_ned` (3,) NED metres with attitude `quaternion_wxyz` (4,)
        (body FRD to NED) at world time `t_s` seconds.

        Returns the returned points (N, 3) float32 in the SENSOR frame, in ray order, with
        capture_time_s = t_s, the given scan_id and this simulator's mount."""
        range_m = self.measure_ranges(position_ned, quaternion_wxyz, t_s)
        returned = np.flatnonzero(np.isfinite(range_m))
        # direction * range in float64, rounded once to float32 (the multiply writes into the float32 array);
        # take() gathers the rows faster than a boolean mask does (docs/BENCHMARKS.md, "Implementation choices").
        directions = self._directions_sensor.take(returned, axis=0)
        points = np.empty((len(returned), 3), dtype=np.float32)
        np.multiply(directions, range_m.take(returned)[:, None], out=points, casting="same_kind")
        return Cloud(points_sensor=points, capture_time_s=float(t_s), scan_id=int(scan_id), mount=self.mount)
