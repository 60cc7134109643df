"""Where to land: a memory of what the LiDAR saw around the goal, and the check of the column below.

The LiDAR sees 30 degrees above and below the horizon, never straight down, so at the goal the vehicle
cannot see what it would land on. It saw it on the way in: from 2 m up, the lowest rays reach the
ground about 3.5 m ahead. `LandingMap` keeps the occupied voxels of every cloud seen near the goal, in
the world frame, and `choose` answers where to land:

- on the goal, unless something stands in the column below it (a point above the ground band, within
  `clear_radius_m` of the vertical line, below the vehicle);
- otherwise on the nearest spot of a few rings around the goal whose column is clear, whose ground
  was seen (so that a column no ray reached does not pass for a clear one), and which the vehicle can
  reach in a straight line at its altitude without passing within `clear_radius_m` of a point;
- nowhere, when no such spot exists: the flight process then holds rather than descend onto the
  obstacle, and leaves the vehicle to the pilot.

A voxel above the ground counts as an obstacle under a spot only once `min_hits` scans have put a point
in it: one scan placed with a wrong attitude (a rotating sensor's sweep, a late scan on a loaded
computer) tilts the ground by a few degrees, which 3 m out lifts it 0.2-0.5 m, above the ground band,
and would refuse a clear goal; anything really there is seen by many of the scans of the approach
(10 a second, for the seconds the goal's column is in view). Obstacles at the flying altitude, which
rule out the move to a spot beside the goal, count from the first scan. `PoseHistory` gives the caller
the vehicle's pose at a scan's capture time, so that a scan is placed where it was taken.

Pure: numpy only, no clock or I/O. Frames: PX4 local NED, metres (the ground is the arming point's z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from perception.level import pack_indices, unpack_indices


@dataclass(frozen=True)
class LandingConfig:
    """clear_radius_m: the landing column's radius: the 0.25 m collision distance, the legs and a margin.
    memory_radius_m: points further than this from the goal (horizontally) are not kept. voxel_m: the
    memory's grid. ground_band_m: points within this of the ground's z are the ground. rings_m and
    headings: where the alternative spots are looked for. min_ground_voxels: ground voxels a spot's
    column must hold to count as seen."""

    clear_radius_m: float = 0.5
    memory_radius_m: float = 4.0
    voxel_m: float = 0.1
    ground_band_m: float = 0.25
    rings_m: tuple[float, ...] = (0.75, 1.25, 1.75, 2.5)
    headings: int = 16
    min_ground_voxels: int = 3
    min_hits: int = 2

    def __post_init__(self) -> None:
        if self.min_hits < 1 or self.min_ground_voxels < 0:
            raise ValueError("LandingConfig: min_hits must be >= 1 and min_ground_voxels >= 0")


@dataclass(frozen=True)
class LandingChoice:
    """spot_ned: where to land (the goal itself when its column is clear), or None: do not land.
    reason: a sentence for the log and the operator. blocking_voxels: occupied voxels in the goal's
    column."""

    spot_ned: np.ndarray | None
    reason: str
    blocking_voxels: int


class LandingMap:
    """Occupied voxels within memory_radius_m of the goal, from the clouds seen on the way in."""

    def __init__(self, goal_ned: np.ndarray, ground_z_m: float, config: LandingConfig | None = None):
        self.goal_ned = np.asarray(goal_ned, dtype=float).copy()
        self.ground_z_m = float(ground_z_m)
        self.config = config or LandingConfig()
        self._keys = np.zeros(0, dtype=np.int64)  # voxel indices packed by pack_indices, sorted, unique
        self._hits = np.zeros(0, dtype=np.int64)  # per voxel: the scans that put a point in it
        self.clouds_added = 0

    def near_enough(self, position_ned: np.ndarray, sensor_range_m: float = 4.0) -> bool:
        """Whether a cloud taken at position_ned can see into the remembered disc."""
        offset = np.asarray(position_ned, dtype=float)[:2] - self.goal_ned[:2]
        return float(np.hypot(*offset)) <= self.config.memory_radius_m + sensor_range_m

    def add(self, points_level: np.ndarray, position_ned: np.ndarray) -> None:
        """Remember a level-frame cloud (M, 3) (perception.level: NED axes, origin at the vehicle) seen
        from position_ned. Non-finite rows are ignored."""
        world = np.asarray(points_level, dtype=float) + np.asarray(position_ned, dtype=float)
        world = world[np.all(np.isfinite(world), axis=1)]
        offset = world[:, :2] - self.goal_ned[:2]
        world = world[np.einsum("ij,ij->i", offset, offset) <= self.config.memory_radius_m**2]
        if world.shape[0]:
            new = np.unique(pack_indices(np.floor(world / self.config.voxel_m).astype(np.int64)))
            keys, inverse = np.unique(np.concatenate([self._keys, new]), return_inverse=True)
            self._hits = np.bincount(inverse, weights=np.concatenate([self._hits, np.ones(new.shape[0])]))
            self._hits = self._hits.astype(np.int64)
            self._keys = keys
        self.clouds_added += 1

    @property
    def voxels(self) -> int:
        return int(self._keys.shape[0])

    def _centres(self) -> np.ndarray:
        return (unpack_indices(self._keys) + 0.5) * self.config.voxel_m

    def choose(self, altitude_z_m: float) -> LandingChoice:
        """Where to land from the goal at altitude_z_m (NED z of the vehicle, negative up)."""
        cfg = self.config
        centres = self._centres()
        ground = np.abs(centres[:, 2] - self.ground_z_m) <= cfg.ground_band_m
        # Obstacles: above the ground band and below the vehicle (what a descent would meet).
        obstacle = (centres[:, 2] < self.ground_z_m - cfg.ground_band_m) & (centres[:, 2] > altitude_z_m)
        obstacle &= self._hits >= cfg.min_hits
        obstacles, ground_points = centres[obstacle], centres[ground]
        blocking = _in_column(obstacles, self.goal_ned, cfg.clear_radius_m)
        if blocking == 0:
            return LandingChoice(self.goal_ned.copy(), "the goal's column is clear", 0)
        # Obstacles at the flying altitude, for the move to another spot.
        band = np.abs(centres[:, 2] - altitude_z_m) <= cfg.clear_radius_m
        at_altitude = centres[band & ~ground]
        spots = (
            self.goal_ned + ring_m * np.array([math.cos(heading), math.sin(heading), 0.0])
            for ring_m in cfg.rings_m
            for heading in 2.0 * math.pi * np.arange(cfg.headings) / cfg.headings
        )
        best = next(
            (
                spot
                for spot in spots
                if not _in_column(obstacles, spot, cfg.clear_radius_m)
                # never seen: not known to be clear
                and _in_column(ground_points, spot, cfg.clear_radius_m) >= cfg.min_ground_voxels
                and not _near_segment(at_altitude, self.goal_ned, spot, cfg.clear_radius_m)
            ),
            None,
        )
        if best is None:
            return LandingChoice(
                None,
                f"an obstacle stands under the goal ({blocking} occupied voxels in its column) and no clear, seen "
                f"spot lies within {max(cfg.rings_m):g} m",
                blocking,
            )
        distance = float(np.linalg.norm((best - self.goal_ned)[:2]))
        return LandingChoice(
            best,
            f"an obstacle stands under the goal ({blocking} occupied voxels in its column): landing {distance:.2f} m "
            "beside it, on ground seen clear",
            blocking,
        )


def _in_column(points: np.ndarray, spot_ned: np.ndarray, radius_m: float) -> int:
    """How many points lie within radius_m of the vertical line through spot_ned."""
    if points.shape[0] == 0:
        return 0
    offset = points[:, :2] - np.asarray(spot_ned, dtype=float)[:2]
    return int(np.count_nonzero(np.einsum("ij,ij->i", offset, offset) < radius_m * radius_m))


def _near_segment(points: np.ndarray, a_ned: np.ndarray, b_ned: np.ndarray, radius_m: float) -> bool:
    """Whether a point lies within radius_m (horizontally) of the segment a-b."""
    if points.shape[0] == 0:
        return False
    a, b = np.asarray(a_ned, dtype=float)[:2], np.asarray(b_ned, dtype=float)[:2]
    ab = b - a
    s = np.clip(((points[:, :2] - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    closest = a + s[:, None] * ab
    d = points[:, :2] - closest
    return bool(np.any(np.einsum("ij,ij->i", d, d) < radius_m * radius_m))


class PoseHistory:
    """The vehicle's recent poses on its clock, for placing a scan where it was taken: `at(t)` is the
    pose at t, interpolated between the two samples around it (position linearly, attitude by a
    normalised linear blend of the quaternions, which for samples 40 ms apart is within 0.01 deg of a
    slerp), or None when t lies outside the samples kept (then the caller uses its latest pose)."""

    def __init__(self, keep_s: float = 2.0):
        self.keep_s = float(keep_s)
        self._samples: list[tuple[float, np.ndarray, np.ndarray]] = []

    def add(self, t_s: float, quaternion_wxyz: np.ndarray, position_ned: np.ndarray) -> None:
        """A sample at t_s (seconds, increasing); earlier or non-finite samples are ignored."""
        q, p = np.asarray(quaternion_wxyz, dtype=float), np.asarray(position_ned, dtype=float)
        if not (math.isfinite(t_s) and np.all(np.isfinite(q)) and np.all(np.isfinite(p))) or np.linalg.norm(q) < 1e-9:
            return
        if self._samples and t_s <= self._samples[-1][0]:
            return
        self._samples.append((float(t_s), q / np.linalg.norm(q), p.copy()))
        while self._samples[0][0] < t_s - self.keep_s:
            self._samples.pop(0)

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(quaternion_wxyz, position_ned) at t_s, or None outside the samples kept."""
        samples = self._samples
        if not samples or not samples[0][0] <= t_s <= samples[-1][0]:
            return None
        times = [s[0] for s in samples]
        i = max(1, int(np.searchsorted(times, t_s)))
        if len(samples) == 1:
            return samples[0][1].copy(), samples[0][2].copy()
        (t0, q0, p0), (t1, q1, p1) = samples[i - 1], samples[i]
        a = (t_s - t0) / (t1 - t0)
        q1 = q1 if float(np.dot(q0, q1)) >= 0.0 else -q1  # the same rotation on the near hemisphere
        q = (1.0 - a) * q0 + a * q1
        return q / np.linalg.norm(q), (1.0 - a) * p0 + a * p1
