"""What the sensor cannot see any more because it is too close: the near field of a LiDAR with a minimum range.

An Ouster OS1 or a Velodyne VLP-16 returns nothing nearer than 0.5 m (an OS0 0.3 m). A vehicle that closes on
a wall sees the wall's points move in until they pass that range, and then sees nothing there at all: the
policies, the switch and the guard would take the gap for free space (on the six paper missions both
sensors collided in 2 of 6 for this: docs/BENCHMARKS.md, "Sensor presets"). So `NearFieldMemory` keeps, in
the world frame (NED, the vehicle's position estimate then), the points each scan saw within
`blind_m + keep_margin_m` of the sensor, and adds to each step's cloud those of them that are now inside
`blind_m` of it, where the sensor cannot see them, for at most `max_age_s`. A remembered point outside the
blind zone now is forgotten: there the scan itself is the truth. Points of the scan itself are never added
twice.

Off (blind_m 0) for a sensor whose minimum range is within the level frame's own crop
(perception.level.LevelConfig.min_range_m, 0.12 m: the paper's sensor), so that those decisions are
unchanged. Pure: no clock, no I/O; state is what the Brain is given, so replay is exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from perception.cloud import Cloud
from perception.level import LevelCloud


@dataclass(frozen=True)
class NearFieldConfig:
    """blind_m: the sensor's minimum range, metres (0: off). keep_margin_m: points seen within blind_m plus
    this are remembered (at 1.5 m/s a scan period of 0.1 s moves the vehicle 0.15 m: 0.6 m keeps four scans'
    worth of approach). max_age_s: the oldest a remembered point may be (a box crossing at 0.35 m/s moves
    0.7 m in 2 s: its ghost is left behind, never ahead of it). max_points: the memory's bound (the nearest
    are kept)."""

    blind_m: float = 0.0
    keep_margin_m: float = 0.6
    max_age_s: float = 2.0
    max_points: int = 4096

    def __post_init__(self) -> None:
        for name in ("blind_m", "keep_margin_m", "max_age_s"):
            value = getattr(self, name)
            if not (value >= 0.0 and math.isfinite(value)):
                raise ValueError(f"NearFieldConfig: {name} must be finite and not negative, got {value}")
        if self.max_points < 1:
            raise ValueError(f"NearFieldConfig: max_points must be positive, got {self.max_points}")

    @property
    def on(self) -> bool:
        return self.blind_m > 0.0


def near_field_for(min_range_m: float, level_min_range_m: float) -> NearFieldConfig:
    """The memory for a sensor of this minimum range: on when the sensor is blinder than the level frame's
    own crop, off otherwise."""
    return NearFieldConfig(blind_m=float(min_range_m)) if min_range_m > level_min_range_m else NearFieldConfig()


_NONE = np.zeros((0, 3))


class NearFieldMemory:
    """The near field's points, for one flight. `fill` once per step."""

    def __init__(self, config: NearFieldConfig | None = None):
        self.config = config or NearFieldConfig()
        self.reset()

    def reset(self) -> None:
        self._world = _NONE  # (M, 3) float64 NED
        self._seen_s = np.zeros(0)  # (M,) the capture time of the scan each came from
        self._scan_id: int | None = None
        self._fresh = 0  # how many of the memory's points (the last ones) are the current scan's own

    def fill(self, cloud: Cloud, level: LevelCloud, points_level: np.ndarray, position_ned) -> tuple[np.ndarray, int]:
        """`points_level` (the step's cloud in the level frame: the scan's, and what perception.sectors filled
        in) with the remembered points now inside the blind zone added; and how many were added. The first
        step of a new scan (a new scan id) also updates the memory."""
        cfg = self.config
        if not cfg.on:
            return points_level, 0
        position = np.asarray(position_ned, dtype=np.float64).reshape(3)
        origin = np.asarray(level.sensor_to_level[1], dtype=np.float64)  # the sensor, in the level frame
        t_s = float(cloud.capture_time_s)
        if cloud.scan_id != self._scan_id:
            self._scan_id = cloud.scan_id
            self._store(np.asarray(level.points, dtype=np.float64), origin, position, t_s)
        old = self._world[: len(self._world) - self._fresh] - position
        if not len(old):
            return points_level, 0
        blind = (np.linalg.norm(old - origin, axis=1) < cfg.blind_m) & (t_s - self._seen_s[: len(old)] <= cfg.max_age_s)
        added = old[blind]
        if not len(added):
            return points_level, 0
        return np.concatenate([points_level, added.astype(points_level.dtype)]), int(len(added))

    def _store(self, scan_level: np.ndarray, origin: np.ndarray, position: np.ndarray, t_s: float) -> None:
        """Keep what is still in the blind zone and young enough, and add the scan's near points."""
        cfg = self.config
        old = self._world - position
        keep = (np.linalg.norm(old - origin, axis=1) < cfg.blind_m) & (t_s - self._seen_s <= cfg.max_age_s)
        near = scan_level[np.linalg.norm(scan_level - origin, axis=1) < cfg.blind_m + cfg.keep_margin_m]
        world = np.concatenate([self._world[keep], near + position])
        seen = np.concatenate([self._seen_s[keep], np.full(len(near), t_s)])
        if len(world) > cfg.max_points:  # the nearest to the sensor, in their order
            d = np.linalg.norm(world - position - origin, axis=1)
            chosen = np.sort(np.argsort(d, kind="stable")[: cfg.max_points])
            fresh = int(np.count_nonzero(chosen >= len(world) - len(near)))
            world, seen = world[chosen], seen[chosen]
        else:
            fresh = len(near)
        self._world, self._seen_s, self._fresh = world, seen, fresh
