"""Moving obstacles: clusters of the level-frame cloud, tracked from scan to scan, each with a velocity.

The brake guard (policies.guard) bounds the command against where the points are; an obstacle that moves
(the paper's dynamic case, a box crossing the path) is somewhere else by the time the vehicle has
stopped. The tracker gives the guard each moving cluster's points and velocity, and the guard adds the
points' predicted positions over the stopping time to those it stops short of (GuardMemory.hidden).

Per new scan (`Tracker.update`):
1. Cluster: the points within `range_m` horizontally, and more than `ground_clearance_m` above the
   ground plane of the local frame (z = 0: PX4's home; the ground's ring of returns moves with the
   vehicle and would look like a mover), are binned into a horizontal grid of `cell_m` cells; occupied
   cells that touch (8-neighbours) form one cluster. Obstacles here are upright, so the top view
   separates them. A cluster wider than `max_extent_m` (a wall, a rack, a ground the plane missed)
   or with fewer than `min_points` points is not tracked: it is treated as static.
2. Associate: each track's centroid is predicted by its velocity to the scan's time; cluster-track pairs
   nearer than `gate_m` are matched greedily, the nearest first. An unmatched cluster starts a track; a
   track unmatched for `max_misses` scans ends. At most `max_tracks` tracks, the nearest to the vehicle.
3. Velocity: the least-squares slope of the track's centroids (world frame, horizontal) over the last
   `window_s`. A track is *moving* when it has at least `min_history` centroids spanning `min_span_s`,
   they lie on their line within `max_residual_m` (RMS), and its speed is at least `min_speed_mps`
   plus the view's drift, and at most `max_speed_mps` (faster is a mis-association).
   The view's drift: the centroid of what the LiDAR sees of a static obstacle moves as the vehicle
   passes it (the visible face turns), by about half the cluster's extent times the turn rate of the
   line of sight (the vehicle's speed across it over the range); `drift_gain` times that is added to
   the threshold for a track to start moving (once moving, min_speed_mps alone keeps it so: a mover
   the vehicle nears turns the line of sight fast). A cluster whose extent jumps (two obstacles
   merging in the top view, one coming out from behind another) restarts its track's fit. Without
   these, static worlds showed far more "moving" tracks (docs/BENCHMARKS.md, "The safety envelope on
   the PX4-like vehicle"). A static cluster taken for a mover only makes the guard stop
   short of where it would have gone: it costs time, not safety.

Pure and deterministic: it reads the clouds, positions and capture times it is handed, nothing else.
NaN or infinite points are never clustered.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from perception.jit import jit
from perception.level import kernel_input


@dataclass(frozen=True)
class TrackerConfig:
    """The tracker's parameters (see the module docstring for each step).

    cell_m: the clustering grid's cell (m); range_m: the horizontal half-width of the area clustered (m);
    ground_clearance_m: points lower than this above z = 0 are ground; max_extent_m, min_points: the
    clusters tracked; gate_m: the association's gate (m); max_misses: scans a track survives unmatched;
    max_tracks: the most tracks kept; window_s: the velocity fit's window (s); min_history, min_span_s:
    what a fit needs; min_speed_mps, max_speed_mps: the speeds that make a track moving; drift_gain: the
    view's drift allowed for on top of min_speed_mps, in units of half the cluster's extent times the
    line of sight's turn rate; max_jump_m: a cluster whose extent changed by more than this since the
    last scan (two obstacles merged, or split, or one came out from behind another) restarts its track's
    fit; max_residual_m: a fit whose centroids scatter more than this (RMS) about its line is no
    velocity."""

    cell_m: float = 0.25
    range_m: float = 4.0
    ground_clearance_m: float = 0.3
    max_extent_m: float = 2.0
    min_points: int = 3
    gate_m: float = 0.6
    max_misses: int = 3
    max_tracks: int = 32
    window_s: float = 1.0
    min_history: int = 4
    min_span_s: float = 0.3
    min_speed_mps: float = 0.2
    max_speed_mps: float = 3.0
    drift_gain: float = 1.0
    max_jump_m: float = 0.3
    max_residual_m: float = 0.08

    def __post_init__(self) -> None:
        for name in ("cell_m", "range_m", "max_extent_m", "gate_m", "window_s", "min_span_s", "max_speed_mps"):
            value = getattr(self, name)
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"TrackerConfig: {name} must be positive and finite, got {value}")
        if self.min_points < 1 or self.max_misses < 0 or self.max_tracks < 1 or self.min_history < 2:
            raise ValueError(
                "TrackerConfig: need min_points >= 1, max_misses >= 0, max_tracks >= 1 and min_history >= 2"
            )
        if not (0.0 <= self.min_speed_mps < self.max_speed_mps):
            raise ValueError("TrackerConfig: need 0 <= min_speed_mps < max_speed_mps")


@dataclass
class Track:
    """One tracked cluster: its centroids [(time s, north m, east m), ...] (world frame, the newest
    last), its velocity (3,) NED m/s (vertical 0), whether it moves, its latest points (K, 3) world
    NED, the scans it has gone unmatched, and its latest cluster's extent (m)."""

    history: list[tuple[float, float, float]]
    velocity_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    moving: bool = False
    points_ned: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    misses: int = 0
    extent_m: float = 0.0

    def predicted(self, t_s: float) -> np.ndarray:
        t, north, east = self.history[-1]
        return np.array([north, east]) + self.velocity_ned[:2] * (t_s - t)


def cluster(points_level: np.ndarray, height_m: float, config: TrackerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Clusters of a level cloud (M, 3) seen from height_m above z = 0: (labels (M,) int64, -1 for points
    not clustered; stats (L, 7): count, sum north, sum east, min north, max north, min east, max east,
    level frame)."""
    z_max = height_m - config.ground_clearance_m  # level frame: down is positive
    return _cluster_grid(kernel_input(points_level), config.cell_m, config.range_m, z_max)


@jit
def _cluster_grid(points, cell_m, half_m, z_max):
    """8-connected components of the occupied cells of a horizontal grid (see `cluster`)."""
    n = int(2.0 * half_m / cell_m) + 1
    cells = np.full(points.shape[0], -1, dtype=np.int64)
    grid = np.full(n * n, -1, dtype=np.int64)
    for i in range(points.shape[0]):
        x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
        if not (abs(x) < half_m and abs(y) < half_m and z < z_max):  # also NaN
            continue
        c = int((x + half_m) / cell_m) * n + int((y + half_m) / cell_m)
        cells[i] = c
        grid[c] = -2  # occupied, not labelled yet
    stack = np.empty(n * n, dtype=np.int64)
    labels = 0
    for start in range(n * n):
        if grid[start] != -2:
            continue
        grid[start] = labels
        top = 0
        stack[top] = start
        top += 1
        while top > 0:
            top -= 1
            c = stack[top]
            ci, cj = c // n, c % n
            for di in range(-1, 2):
                for dj in range(-1, 2):
                    i2, j2 = ci + di, cj + dj
                    if 0 <= i2 < n and 0 <= j2 < n and grid[i2 * n + j2] == -2:
                        grid[i2 * n + j2] = labels
                        stack[top] = i2 * n + j2
                        top += 1
        labels += 1
    out = np.full(points.shape[0], -1, dtype=np.int64)
    stats = np.zeros((labels, 7))
    for k in range(labels):
        stats[k, 3], stats[k, 5] = np.inf, np.inf
        stats[k, 4], stats[k, 6] = -np.inf, -np.inf
    for i in range(points.shape[0]):
        if cells[i] < 0:
            continue
        k = grid[cells[i]]
        out[i] = k
        x, y = np.float64(points[i, 0]), np.float64(points[i, 1])
        stats[k, 0] += 1.0
        stats[k, 1] += x
        stats[k, 2] += y
        stats[k, 3] = min(stats[k, 3], x)
        stats[k, 4] = max(stats[k, 4], x)
        stats[k, 5] = min(stats[k, 5], y)
        stats[k, 6] = max(stats[k, 6], y)
    return out, stats


class Tracker:
    """Tracks of the clusters of successive scans (module docstring). `update` once per new scan;
    `moving()` the tracks that move. A new Tracker is a new flight."""

    def __init__(self, config: TrackerConfig):
        self.config = config
        self.tracks: list[Track] = []

    def update(
        self, points_level: np.ndarray, position_ned: np.ndarray, t_s: float, velocity_ned: np.ndarray | None = None
    ) -> None:
        """Add a scan: its level cloud (M, 3) seen from position_ned (3,) NED m at time t_s (s), the
        vehicle flying velocity_ned (3,) m/s (None: at rest)."""
        cfg = self.config
        position = np.asarray(position_ned, dtype=float)
        velocity = np.zeros(3) if velocity_ned is None else np.asarray(velocity_ned, dtype=float)
        labels, stats = cluster(points_level, -float(position[2]), cfg)
        extent = np.maximum(stats[:, 4] - stats[:, 3], stats[:, 6] - stats[:, 5]) if len(stats) else np.zeros(0)
        keep = np.nonzero((stats[:, 0] >= cfg.min_points) & (extent <= cfg.max_extent_m))[0] if len(stats) else []
        centroids = {int(k): stats[k, 1:3] / stats[k, 0] + position[:2] for k in keep}
        # Associate: the nearest pairs within the gate first.
        pairs = []
        for j, track in enumerate(self.tracks):
            guess = track.predicted(t_s)
            for k, c in centroids.items():
                d = float(np.hypot(*(c - guess)))
                if d < cfg.gate_m:
                    pairs.append((d, j, k))
        pairs.sort()
        matched_tracks, matched_clusters = set(), set()
        level = np.asarray(points_level, dtype=float)
        for _, j, k in pairs:
            if j in matched_tracks or k in matched_clusters:
                continue
            matched_tracks.add(j)
            matched_clusters.add(k)
            self._extend(
                self.tracks[j], t_s, centroids[k], level[labels == k] + position, float(extent[k]), position, velocity
            )
        survivors = []
        for j, track in enumerate(self.tracks):
            if j not in matched_tracks:
                track.misses += 1
                if track.misses > cfg.max_misses:
                    continue
            survivors.append(track)
        for k, c in centroids.items():
            if k not in matched_clusters:
                survivors.append(
                    Track(
                        [(t_s, float(c[0]), float(c[1]))],
                        points_ned=level[labels == k] + position,
                        extent_m=float(extent[k]),
                    )
                )
        if len(survivors) > cfg.max_tracks:
            survivors.sort(key=lambda tr: float(np.hypot(*(tr.predicted(t_s) - position[:2]))))
            survivors = survivors[: cfg.max_tracks]
        self.tracks = survivors

    def _extend(self, track, t_s, centroid, points_ned, extent_m, position, velocity) -> None:
        cfg = self.config
        jumped = abs(extent_m - track.extent_m) > cfg.max_jump_m
        kept = [] if jumped else [h for h in track.history if h[0] >= t_s - cfg.window_s]
        track.history = [*kept, (t_s, float(centroid[0]), float(centroid[1]))]
        track.points_ned, track.misses, track.extent_m = points_ned, 0, extent_m
        h = np.array(track.history)
        span = float(h[-1, 0] - h[0, 0])
        if len(h) < cfg.min_history or span < cfg.min_span_s:
            track.velocity_ned, track.moving = np.zeros(3), False
            return
        dt = h[:, 0] - h[:, 0].mean()
        centred = h[:, 1:] - h[:, 1:].mean(axis=0)
        slope = (dt @ centred) / float(dt @ dt)
        residual = float(np.sqrt(np.mean(np.sum((centred - np.outer(dt, slope)) ** 2, axis=1))))
        speed = float(np.hypot(*slope))
        track.velocity_ned = np.array([slope[0], slope[1], 0.0])
        # The view's drift: half the extent times the line of sight's turn rate.
        sight = centroid - position[:2]
        range_m = max(float(np.hypot(*sight)), 0.3)
        across = abs(float(velocity[0] * sight[1] - velocity[1] * sight[0])) / range_m
        threshold = cfg.min_speed_mps
        if not track.moving:  # to become moving; a track once moving stays so while it is fast enough
            threshold += cfg.drift_gain * 0.5 * extent_m * across / range_m
        track.moving = residual <= cfg.max_residual_m and threshold <= speed <= cfg.max_speed_mps

    def moving(self) -> list[Track]:
        """The tracks that move, seen in the latest scan."""
        return [t for t in self.tracks if t.moving and t.misses == 0]  # unseen now: its points are old


def swept_points(
    tracks: list[Track], scan_time_s: float, t_s: float, position_ned: np.ndarray, horizon_s: float, step_s: float
) -> np.ndarray:
    """Where the moving tracks' points will be from t_s to t_s + horizon_s (every step_s, the last at the
    horizon), relative to position_ned (the vehicle at t_s): (K, 3) float64. Each track's points were
    seen at scan_time_s; they move at the track's velocity."""
    if not tracks:
        return np.zeros((0, 3))
    steps = max(1, math.ceil(horizon_s / step_s))
    ahead = np.linspace(horizon_s / steps, horizon_s, steps)
    position = np.asarray(position_ned, dtype=float)
    out = []
    for track in tracks:
        for tau in ahead:
            out.append(track.points_ned + track.velocity_ned * (t_s - scan_time_s + tau) - position)
    return np.concatenate(out)
