"""What the vehicle last saw in the sectors of a scan that did not arrive.

The cloud stream loses datagrams, and each datagram is one azimuth sector of a scan
(docs/cloud-stream.md); the scan's `Coverage` names the sectors that did not arrive whole. Dropping
the scan for that would leave the vehicle blind (version 1 of the stream did: at 10 % datagram loss it
held for 90 s); using only what arrived would show it an empty sector where a wall stood a scan ago.
So `SectorMemory` keeps, for every sector, the points last seen there, in the world frame (NED, the
vehicle's position estimate at the time), and for a sector that is missing now it adds them to the
decision's cloud, moved to the level frame around the vehicle's position now: the motion compensation
of a static obstacle. A remembered sector older than `max_age_s` (measured against the scan's capture
time) is not used: that sector is *unknown*, and `unknown_points` gives the brake guard a wall of
virtual points `unknown_range_m` away across it, so that the guard brakes towards what it cannot see.

The policies and the collision heuristic see the fresh and remembered points; only the guard sees the
virtual ones. Pure: no clock, no I/O; state is what the Brain is given, so replay is exact. A cloud
without a Coverage (the bench's simulated scans) passes through untouched.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from perception.cloud import Cloud, sector_of
from perception.level import LevelCloud


@dataclass(frozen=True)
class SectorConfig:
    """max_age_s: the oldest a remembered sector may be (from its scan's capture time to the current
    scan's) and still stand in for a missing one: 0.5 s, five scans at 10 Hz (docs/BENCHMARKS.md,
    "Partial scans": at 0.5 s a box crossing at 0.35 m/s has moved 0.18 m, under the guard's 0.30 m
    radius less the 0.25 m collision distance plus its 0.1 m margin). unknown_range_m: how far from the
    vehicle the guard's virtual wall across an unknown sector stands: at 0.6 m it lets the vehicle
    approach at about 0.5 m/s and stop 0.1 m short of the wall (the guard's stopping model), so that an
    unseen sector is entered slowly, never at full speed. unknown_step_rad: the wall's points are this
    far apart in azimuth (at 0.6 m, 2 deg is 2 cm: no 0.30 m sphere passes between them).
    """

    max_age_s: float = 0.5
    unknown_range_m: float = 0.6
    unknown_step_rad: float = math.radians(2.0)

    def __post_init__(self) -> None:
        for name in ("max_age_s", "unknown_range_m", "unknown_step_rad"):
            value = getattr(self, name)
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"SectorConfig: {name} must be positive and finite, got {value}")


@dataclass(frozen=True)
class Filled:
    """A step's cloud with the missing sectors filled in.

    points: (M, 3), level frame, in the dtype of the scan's level cloud: the scan's points and the
    remembered ones of the missing sectors. remembered: sectors filled from memory; unknown: indices of the sectors with
    nothing fresh enough (the guard brakes towards them). unknown_points: (K, 3) float64, level frame,
    the guard's virtual wall across the unknown sectors (empty when none).
    """

    points: np.ndarray
    remembered: int
    unknown: tuple[int, ...]
    unknown_points: np.ndarray


_NONE = np.zeros((0, 3))


class SectorMemory:
    """The last points seen in each sector, for one flight. `fill` once per step."""

    def __init__(self, config: SectorConfig | None = None):
        self.config = config or SectorConfig()
        self.reset()

    def reset(self) -> None:
        self._count: int | None = None  # the sector count of the stream (a change resets the memory)
        self._world: list[np.ndarray] = []  # per sector, (M_s, 3) float64 NED, metres
        self._seen_s: list[float] = []  # per sector, the capture time of the scan those points came from
        self._scan_id: int | None = None

    def fill(self, cloud: Cloud, level: LevelCloud, position_ned: np.ndarray) -> Filled:
        """The step's cloud: `level` (perception.level.preprocess of `cloud`) with the missing sectors filled,
        the vehicle at position_ned. The first step of a new scan (a new scan id) also stores its arrived
        sectors; later steps on the same scan only fill."""
        points_level = level.points
        coverage = cloud.coverage
        if coverage is None:
            return Filled(points_level, 0, (), _NONE)
        n = coverage.sector_count
        if n != self._count:
            self.reset()
            self._count = n
            self._world = [_NONE] * n
            self._seen_s = [-math.inf] * n
        position = np.asarray(position_ned, dtype=np.float64).reshape(3)
        a, b = level.sensor_to_level
        missing = set(coverage.missing)
        t_s = float(cloud.capture_time_s)
        if cloud.scan_id != self._scan_id:
            self._scan_id = cloud.scan_id
            self._store(points_level, a, b, position, missing, t_s)
        remembered, unknown, parts = 0, [], [points_level]
        for sector in coverage.missing:
            if t_s - self._seen_s[sector] <= self.config.max_age_s:
                if self._world[sector].shape[0]:
                    parts.append(self._world[sector] - position)
                remembered += 1
            else:
                unknown.append(sector)
        # In the level cloud's own dtype (float32 from preprocess): the kernels downstream see one signature.
        points = (
            np.concatenate([np.asarray(p, dtype=points_level.dtype) for p in parts]) if len(parts) > 1 else points_level
        )
        return Filled(points, remembered, tuple(unknown), self._wall(unknown, n, a))

    def _store(self, points_level, a, b, position, missing: set[int], t_s: float) -> None:
        """Keep the scan's points of every sector that arrived whole (in the world frame)."""
        n = self._count
        points = np.asarray(points_level, dtype=np.float64)
        sensor = (points - b) @ a  # A is a rotation: A^T (p - b), row by row
        sectors = sector_of(sensor, n)
        order = np.argsort(sectors, kind="stable")
        bounds = np.searchsorted(sectors[order], np.arange(n + 1))
        world = points[order] + position
        for sector in range(n):
            if sector not in missing:
                self._world[sector] = world[bounds[sector] : bounds[sector + 1]]
                self._seen_s[sector] = t_s

    def _wall(self, unknown: list[int], n: int, a: np.ndarray) -> np.ndarray:
        """Virtual points unknown_range_m away across each unknown sector, at the sensor's horizon, in the
        level frame (relative to the vehicle)."""
        if not unknown:
            return _NONE
        width = 2.0 * math.pi / n
        steps = max(2, math.ceil(width / self.config.unknown_step_rad) + 1)
        azimuth = np.concatenate([-math.pi + width * (s + np.linspace(0.0, 1.0, steps)) for s in unknown])
        rays = np.column_stack([np.cos(azimuth), np.sin(azimuth), np.zeros_like(azimuth)])
        return (self.config.unknown_range_m * rays) @ a.T
