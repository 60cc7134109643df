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

import math
from dataclasses import dataclass

import numpy as np

from perception.level import finite_coordinates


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
    # Rows of coordinates (3, M), and in-place updates where they can be: both only for speed (as in
    # perception.level); every value goes through the operations of the plain expressions in the comments.
    north, east, down = finite_coordinates(points_level)
    planar = north * north
    planar += east * east
    range_m = down * down
    range_m += planar
    np.sqrt(range_m, out=range_m)  # range_m = np.sqrt(north * north + east * east + down * down)
    horizontal_m = np.sqrt(planar, out=planar)  # horizontal_m = np.sqrt(north * north + east * east)
    azimuth_rad = np.arctan2(east, north)
    elevation_rad = np.arctan2(-down, horizontal_m)

    keep = (range_m > 0.0) & (elevation_rad >= config.elevation_min_rad) & (elevation_rad <= config.elevation_max_rad)
    azimuth_width_rad = 2.0 * math.pi / config.n_azimuth_bins
    elevation_height_rad = (config.elevation_max_rad - config.elevation_min_rad) / config.n_elevation_bins
    # atan2 gives (-pi, pi]; azimuth +pi is the same direction as -pi, so it folds into cell 0.
    # azimuth_bin = np.floor((azimuth_rad + math.pi) / azimuth_width_rad).astype(np.int64) % n_azimuth_bins
    azimuth_rad = np.compress(keep, azimuth_rad)
    azimuth_rad += math.pi
    azimuth_rad /= azimuth_width_rad
    azimuth_bin = np.floor(azimuth_rad, out=azimuth_rad).astype(np.int64)
    if azimuth_bin.shape[0] and not (0 <= azimuth_bin.min() and azimuth_bin.max() < config.n_azimuth_bins):
        azimuth_bin %= config.n_azimuth_bins  # an integer division per point: only when some bin needs it
    # elevation_bin = np.clip(np.floor((elevation_rad - elevation_min_rad) / elevation_height_rad)
    #     .astype(np.int64), 0, n_elevation_bins - 1)
    elevation_rad = np.compress(keep, elevation_rad)
    elevation_rad -= config.elevation_min_rad
    elevation_rad /= elevation_height_rad
    elevation_bin = np.floor(elevation_rad, out=elevation_rad).astype(np.int64)
    np.clip(elevation_bin, 0, config.n_elevation_bins - 1, out=elevation_bin)
    # normalised = np.minimum(range_m / max_range_m, 1.0)
    normalised = np.compress(keep, range_m)
    normalised /= config.max_range_m
    np.minimum(normalised, 1.0, out=normalised)

    cell = elevation_bin
    cell *= config.n_azimuth_bins
    cell += azimuth_bin  # elevation_bin * n_azimuth_bins + azimuth_bin
    image = np.ones(config.size, dtype=np.float64)
    np.minimum.at(image, cell, normalised)
    return image.reshape(config.shape).astype(np.float32)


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
    are. Otherwise the row mask goes column by column and np.compress gathers the rows: both several
    times faster than `points[np.all(np.isfinite(points), axis=1)]`, with the same rows in the same order.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3), got {points.shape}")
    if np.isfinite(points).all():
        return points
    finite = np.isfinite(points[:, 0]) & np.isfinite(points[:, 1]) & np.isfinite(points[:, 2])
    return np.compress(finite, points, axis=0)
