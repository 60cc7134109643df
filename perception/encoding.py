"""What pi_cva sees of the point cloud: a fixed-size vector built from the level-frame cloud.

The paper ("Collision Avoidance", "Simulation setup") gives the policy the 200 points left after voxel
downsampling, as an unordered list. A network reading such a list sees the same scene differently for
every ordering and every point count, so our policies read a range image instead: for each azimuth x
elevation cell around the vehicle, the nearest range in it. That is fixed-size, and does not change when
the points are permuted or repeated. The paper's list is kept as `encode_raw_points`, the ablation
baseline.

Pure: no clock, no I/O.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from perception.jit import jit
from perception.level import kernel_input


@dataclass(frozen=True)
class EncodingConfig:
    """The range image's grid, in the level frame (NED axes, origin at the vehicle).

    n_azimuth_bins: cells around the vertical axis. Azimuth is atan2(east, north): 0 is north, +pi/2
    east. Cell j covers [-pi + j * w, -pi + (j + 1) * w), w = 2 pi / n_azimuth_bins. The default 36
    (10 deg) makes a cell 0.26 m wide at 1.5 m, the heuristic's trigger range: about the vehicle's
    collision radius (0.25 m), so an obstacle the avoider must steer around spans at least a cell.
    n_elevation_bins: cells from elevation_min_rad to elevation_max_rad. Elevation is positive up:
    atan2(-down, horizontal range). Row i covers [min + i * h, min + (i + 1) * h), the top row closed.
    The default 5 over the LiDAR's [-30, +30] deg gives 12 deg rows, an odd count so that the middle row
    (-6..+6 deg) is centred on the vehicle's own altitude, the one it flies through. Points outside the
    span (seen only when the vehicle tilts) are left out, so that a cell means the same at any attitude.
    max_range_m: the normalisation: a cell holds min(range, max_range_m) / max_range_m, and 1.0 when
    nothing is within range. The sensor's maximum range (4 m).

    The default grid is 5 x 36 = 180 floats, fewer than the paper's 200 x 3 = 600.

    representation: "range_image" (the above, the default) or "raw_points", the paper's list for the
    ablation: `encode_raw_points` of n_points points, each coordinate divided by max_range_m
    (n_points x 3 floats). `encode` picks the one configured.
    """

    n_azimuth_bins: int = 36
    n_elevation_bins: int = 5
    elevation_min_rad: float = math.radians(-30.0)
    elevation_max_rad: float = math.radians(30.0)
    max_range_m: float = 4.0
    representation: str = "range_image"
    n_points: int = 200

    def __post_init__(self) -> None:
        if self.representation not in ("range_image", "raw_points"):
            raise ValueError(
                f"EncodingConfig: representation must be 'range_image' or 'raw_points', got {self.representation!r}"
            )
        if self.n_points < 1:
            raise ValueError(f"EncodingConfig: n_points must be at least 1, got {self.n_points}")
        if self.n_azimuth_bins < 1 or self.n_elevation_bins < 1:
            raise ValueError(
                f"EncodingConfig: bin counts must be at least 1, got {self.n_azimuth_bins} x {self.n_elevation_bins}"
            )
        if not (-math.pi / 2 <= self.elevation_min_rad < self.elevation_max_rad <= math.pi / 2):
            raise ValueError(
                "EncodingConfig: need -pi/2 <= elevation_min_rad < elevation_max_rad <= pi/2, got "
                f"{self.elevation_min_rad}, {self.elevation_max_rad}"
            )
        if not (self.max_range_m > 0.0 and math.isfinite(self.max_range_m)):
            raise ValueError(f"EncodingConfig: max_range_m must be positive and finite, got {self.max_range_m}")

    @property
    def shape(self) -> tuple[int, int]:
        """The shape of `encode`'s output: (n_elevation_bins, n_azimuth_bins), or (n_points, 3)."""
        if self.representation == "raw_points":
            return (self.n_points, 3)
        return (self.n_elevation_bins, self.n_azimuth_bins)

    @property
    def size(self) -> int:
        """The number of floats in the encoding: n_elevation_bins * n_azimuth_bins, or 3 n_points."""
        return self.shape[0] * self.shape[1]

    @property
    def name(self) -> str:
        """The encoding's part of an observation layout's name: r5x36 (range image) or p200 (raw points)."""
        if self.representation == "raw_points":
            return f"p{self.n_points}"
        return f"r{self.n_elevation_bins}x{self.n_azimuth_bins}"


def encode(points_level: np.ndarray, config: EncodingConfig | None = None) -> np.ndarray:
    """The configured encoding of a level-frame cloud (M, 3): float32 of `config.shape`, in [-1, 1]."""
    config = config or EncodingConfig()
    if config.representation == "raw_points":
        return encode_raw_points(points_level, config.n_points) / np.float32(config.max_range_m)
    return encode_nearest_range(points_level, config)


def encode_nearest_range(points_level: np.ndarray, config: EncodingConfig | None = None) -> np.ndarray:
    """The nearest range per azimuth x elevation cell, normalised to [0, 1].

    points_level: (M, 3), metres, in the level frame (`perception.level.preprocess`); M may be 0.
    Non-finite rows and points at the origin are ignored.
    Returns (n_elevation_bins, n_azimuth_bins) float32: [i, j] is the nearest range in elevation row i
    (row 0 lowest) and azimuth cell j, over max_range_m; 1.0 where the cell holds no point within
    max_range_m. Cell 0 starts due south (-pi) and the cells go on through west, north (the default's
    cell 18 is [0, 10) deg) and east. `.ravel()` gives the policy's flat vector, elevation-major.

    A minimum over each cell: the result depends only on the set of points, not their order or count.
    """
    config = config or EncodingConfig()
    points = kernel_input(points_level)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3), got {points.shape}")
    azimuth_edges, azimuth_table, elevation_slopes = _grid(config)
    image = _nearest_range(
        points, azimuth_edges, azimuth_table, elevation_slopes, config.n_azimuth_bins, config.max_range_m
    )
    return image.reshape(config.shape).astype(np.float32)


def rows_seen(elevations_rad, config: EncodingConfig | None = None) -> np.ndarray:
    """Which elevation rows of the range image (lowest first) a sensor's beams reach: bool
    (n_elevation_bins,), True where at least one of `elevations_rad` (the beams' elevations in the level
    frame, a level vehicle) falls in the row. A row no beam reaches always reads "nothing within range":
    the policy is blind there (docs/companion.md, "Sensors")."""
    config = config or EncodingConfig()
    e = np.asarray(elevations_rad, dtype=float).ravel()
    height_rad = (config.elevation_max_rad - config.elevation_min_rad) / config.n_elevation_bins
    row = np.floor((e - config.elevation_min_rad) / height_rad).astype(int)
    row[e == config.elevation_max_rad] = config.n_elevation_bins - 1  # the top row is closed
    inside = (row >= 0) & (row < config.n_elevation_bins)
    seen = np.zeros(config.n_elevation_bins, dtype=bool)
    seen[row[inside]] = True
    return seen


@functools.lru_cache(maxsize=8)
def _grid(config: EncodingConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cell edges of a range image, as the kernel compares them (see `_nearest_range`).

    azimuth_edges (n_azimuth_bins - 1,): the pseudo-angles (`_pseudo_angle`) of the inner azimuth edges,
    -pi + j * w for j = 1 .. n - 1, increasing. azimuth_table (K,) int64: for the K equal slices of the
    pseudo-angle's range (-2, 2], the count of edges below the slice's start (a little below, for
    rounding), where the kernel starts counting; K = 8 n makes the slices narrower than any cell, so
    that it counts on by one edge at most. elevation_slopes (n_elevation_bins + 1,): tan of each row
    edge, from elevation_min_rad to elevation_max_rad; -inf and +inf stand for -pi/2 and +pi/2."""
    width_rad = 2.0 * math.pi / config.n_azimuth_bins
    edges_rad = -math.pi + np.arange(1, config.n_azimuth_bins) * width_rad
    azimuth_edges = np.array([_pseudo_angle(math.cos(a), math.sin(a)) for a in edges_rad], dtype=np.float64)
    slices = 8 * config.n_azimuth_bins
    starts = np.arange(slices) * (4.0 / slices) - 2.0 - 1e-9
    azimuth_table = np.searchsorted(azimuth_edges, starts, side="right").astype(np.int64)
    height_rad = (config.elevation_max_rad - config.elevation_min_rad) / config.n_elevation_bins
    rows_rad = [config.elevation_min_rad + i * height_rad for i in range(config.n_elevation_bins)]
    slopes = [math.tan(e) if abs(e) < math.pi / 2 else math.copysign(math.inf, e) for e in rows_rad]
    top = config.elevation_max_rad
    slopes.append(math.tan(top) if top < math.pi / 2 else math.inf)
    return azimuth_edges, azimuth_table, np.array(slopes, dtype=np.float64)


@jit
def _pseudo_angle(north, east):
    """A stand-in for atan2(east, north) that increases with it over (-pi, pi], in (-2, 2]: east / (|north|
    + |east|), folded onto the left half-plane. Comparing it with an edge's pseudo-angle tells on which
    side of the edge a bearing lies, with no arctangent (27 ns a point in a compiled loop, more than the
    rest of the encoding). atan2's signed zeros are kept: (-0.0, 0.0) is pi, (0.0, 0.0) is 0."""
    total = abs(north) + abs(east)
    if total == 0.0:
        return 2.0 if np.signbit(north) else 0.0
    ratio = east / total
    # Written as selects rather than branches: the quadrant of one point says nothing of the next one's.
    # east = -0.0 with north < 0 goes to 2 (atan2 gives -pi there, the same cell as pi).
    fold = 2.0 if east >= 0.0 else -2.0
    return fold - ratio if north < 0.0 else ratio


@jit
def _nearest_range(points, azimuth_edges, azimuth_table, elevation_slopes, n_azimuth_bins, max_range_m):
    """The range image of finite points (M, 3), level frame, flat (elevation-major), float64.

    Per point, as the module's definition says, in float64: range = sqrt(down^2 + (north^2 + east^2)),
    horizontal = sqrt(north^2 + east^2). The azimuth cell is the count of inner edges at or below the
    bearing (atan2(east, north) = pi folds into cell 0, with -pi); elevation atan2(-down, horizontal) is
    at or above an edge e when -down >= horizontal * tan(e), so the row is the count of inner row edges
    at or below it, and a point outside [min, max] (or at the origin) is left out."""
    n_rows = elevation_slopes.shape[0] - 1
    n_edges = azimuth_edges.shape[0]
    n_slices = azimuth_table.shape[0]
    slice_scale = n_slices / 4.0
    image = np.ones(n_rows * n_azimuth_bins, dtype=np.float64)
    bottom, top = elevation_slopes[0], elevation_slopes[n_rows]
    for i in range(points.shape[0]):
        north, east, down = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
        if not (np.isfinite(north) and np.isfinite(east) and np.isfinite(down)):
            continue
        planar = north * north
        planar += east * east
        range_m = down * down
        range_m += planar
        range_m = np.sqrt(range_m)
        horizontal_m = np.sqrt(planar)
        rise = -down
        if not (range_m > 0.0):
            continue
        if bottom != -np.inf and not (rise >= horizontal_m * bottom):
            continue
        if top != np.inf and not (rise <= horizontal_m * top):
            continue
        row = 0
        for k in range(1, n_rows):
            row += rise >= horizontal_m * elevation_slopes[k]
        bearing = _pseudo_angle(north, east)
        if bearing >= 2.0:  # pi
            column = 0
        else:  # the count of edges <= bearing, from where the table says it starts
            column = azimuth_table[min(max(np.int64((bearing + 2.0) * slice_scale), 0), n_slices - 1)]
            while column < n_edges and azimuth_edges[column] <= bearing:
                column += 1
        normalised = min(range_m / max_range_m, 1.0)
        cell = row * n_azimuth_bins + column
        image[cell] = min(image[cell], normalised)
    return image


def encode_raw_points(points_level: np.ndarray, n: int = 200) -> np.ndarray:
    """The paper's representation, as an ablation baseline: the n nearest points, nearest first.

    points_level: (M, 3), metres, in the level frame, after voxel downsampling (the paper's 200 "filtered
    points"); non-finite rows are ignored. Returns (n, 3) float32, metres: the n nearest points sorted by
    range (ties by north, east, down, so that the order is unique), then rows of zeros if M < n. A zero
    row cannot be a real point, since the crop removes everything within 0.12 m of the vehicle.
    """
    if n < 0:
        raise ValueError(f"encode_raw_points: n must be non-negative, got {n}")
    points = _finite_rows(points_level)
    range_m = np.sqrt(points[:, 0] ** 2 + points[:, 1] ** 2 + points[:, 2] ** 2)
    if 0 < n < points.shape[0]:
        # Only the n nearest need sorting. Everything tied with the n-th range is kept, so that which
        # of equal points make the cut is decided by the sort below, not by the input order.
        nth_range_m = np.partition(range_m, n - 1)[n - 1]
        candidates = range_m <= nth_range_m
        points, range_m = points[candidates], range_m[candidates]
    order = np.lexsort((points[:, 2], points[:, 1], points[:, 0], range_m))[:n]
    out = np.zeros((n, 3), dtype=np.float32)
    out[: order.shape[0]] = points[order]
    return out


def _finite_rows(points: np.ndarray) -> np.ndarray:
    """points as (M, 3) float64 without its non-finite rows; ValueError if it is not (M, 3).

    Usually every row is finite (`preprocess` drops the others), and then the points come back as they
    are. Otherwise the row mask goes column by column and np.compress gathers the rows, which is faster than
    `points[np.all(np.isfinite(points), axis=1)]` (docs/BENCHMARKS.md, "Implementation choices"), with the
    same rows in the same order.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3), got {points.shape}")
    if np.isfinite(points).all():
        return points
    finite = np.isfinite(points[:, 0]) & np.isfinite(points[:, 1]) & np.isfinite(points[:, 2])
    return np.compress(finite, points, axis=0)
