"""A LiDAR scan to the level frame: rotated, motion-compensated, cleaned, cropped and voxel-downsampled.

The level frame is world-aligned and centred on the vehicle: its axes are NED (x north, y east, z down)
and its origin is the vehicle's position *now*. Everything downstream (the policy encoding, the collision
heuristic of Algorithm 1) reads points in this frame, so that a bearing in it is a bearing in NED.

Pure: no clock, no I/O. The same inputs always give the same bits, whatever the order of the points and
however many times a point is repeated in the scan.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from flight.frames import quat_wxyz_to_matrix
from perception.cloud import Cloud

# Points are rounded to this grid (metres) before voxelising. On integers, the voxel of a point is an
# exact floor division and a voxel's centroid an exact sum, so the result cannot depend on the order in
# which the points arrive (floating-point sums do: Open3D's centroids change in the last bits when the
# input is permuted). 0.1 mm is far below a LiDAR's range noise (about 1 cm) and the 8 cm voxel.
_QUANTUM_M = 1e-4
# Each axis of a quantised point is packed into 21 bits of one int64 key (3 x 21 = 63 bits), offset to be
# non-negative: that holds coordinates within +-2^20 quanta, about +-104 m.
_AXIS_BITS = 21
_AXIS_OFFSET = 1 << (_AXIS_BITS - 1)
_MAX_RANGE_LIMIT_M = (_AXIS_OFFSET - 1) * _QUANTUM_M
# The voxel filter sums the three residuals of its points in one int64, in fields of this many bits.
_SUM_FIELD_BITS = 21


@dataclass(frozen=True)
class LevelConfig:
    """How a scan is cleaned. Defaults are the paper's LiDAR ("Simulation setup").

    min_range_m, max_range_m: points are kept when their distance from the vehicle (after motion
    compensation) is within [min_range_m, max_range_m], metres; the paper's sensor sees 0.12 to 4 m.
    voxel_size_m: edge of the cubic voxels, metres (the paper's 0.08 m). The voxel grid is anchored at the
    vehicle (the level frame's origin), so it does not depend on which points happen to be in the scan.
    """

    min_range_m: float = 0.12
    max_range_m: float = 4.0
    voxel_size_m: float = 0.08

    def __post_init__(self) -> None:
        if not (0.0 <= self.min_range_m < self.max_range_m <= _MAX_RANGE_LIMIT_M):
            raise ValueError(
                f"LevelConfig: need 0 <= min_range_m < max_range_m <= {_MAX_RANGE_LIMIT_M:.1f}, "
                f"got min_range_m={self.min_range_m}, max_range_m={self.max_range_m}"
            )
        if not (self.voxel_size_m >= 10 * _QUANTUM_M and np.isfinite(self.voxel_size_m)):
            raise ValueError(f"LevelConfig: voxel_size_m must be at least {10 * _QUANTUM_M} m, got {self.voxel_size_m}")


@dataclass(frozen=True)
class LevelCloud:
    """A scan in the level frame, ready for the encoding and the heuristic.

    points: (M, 3) float32, metres, level frame (NED axes, origin at the vehicle now): one point per
    occupied voxel, the centroid of the distinct in-range points in it, sorted by voxel index (north,
    then east, then down). M may be 0.
    raw_count: rows in the scan as received (N).
    dropped_nonfinite: rows dropped because a coordinate was NaN or infinite; such values never reach
    `points`.
    in_range_count: finite rows within the range bounds, before de-duplication and downsampling.
    age_s: how old the scan was at now_s, seconds, clamped at 0 (see `preprocess`).
    """

    points: np.ndarray
    raw_count: int
    dropped_nonfinite: int
    in_range_count: int
    age_s: float


def sensor_to_level_transform(
    quaternion_wxyz: ArrayLike,
    velocity_ned: ArrayLike,
    age_s: float,
    mount_translation_m: ArrayLike,
    mount_quaternion_wxyz: ArrayLike,
) -> tuple[np.ndarray, np.ndarray]:
    """The affine map from the sensor frame to the level frame: p_level = A @ p_sensor + b.

    A = R_body(q) @ R_mount, b = R_body(q) @ t_mount - velocity_ned * age_s. The last term is the motion
    compensation: the scan was taken age_s ago and the vehicle has since moved by about velocity * age_s,
    so an obstacle is that much closer (or further) now. Returns A (3, 3) and b (3,), float64.
    """
    rotation_body_to_ned = quat_wxyz_to_matrix(quaternion_wxyz)
    rotation_sensor_to_body = quat_wxyz_to_matrix(mount_quaternion_wxyz)
    a = rotation_body_to_ned @ rotation_sensor_to_body
    b = rotation_body_to_ned @ np.asarray(mount_translation_m, dtype=float) - np.asarray(velocity_ned, float) * age_s
    return a, b


def preprocess(
    cloud: Cloud,
    quaternion_wxyz: ArrayLike,
    velocity_ned: ArrayLike,
    now_s: float,
    config: LevelConfig | None = None,
) -> LevelCloud:
    """One scan to the level frame, cleaned, cropped and voxel-downsampled.

    cloud: the scan, points (N, 3) in the sensor frame, metres.
    quaternion_wxyz: body(FRD)-to-NED attitude (w, x, y, z) used to rotate the scan; normalised here.
    The best value is the attitude at cloud.capture_time_s; the latest attitude is the usual stand-in,
    wrong by the rotation since capture (at 30 deg/s and a 0.1 s old scan, 3 deg).
    velocity_ned: (3,) m/s, the vehicle's velocity, taken as constant over the scan's age.
    now_s: the decision time on the vehicle's clock, seconds (same clock as cloud.capture_time_s).
    config: range bounds and voxel size; `LevelConfig()` when None.

    The scan's age is now_s - capture_time_s. A negative age (a capture stamped after now: clock jitter
    between the sensor driver and the autopilot) is clamped to 0, i.e. no compensation, rather than
    extrapolating the vehicle backwards; the caller's staleness check sees the raw stamps.

    Rows with a NaN or infinite coordinate are dropped and counted. Duplicate rows (equal after rounding
    to 0.1 mm) count once, so that a repeated point cannot pull a voxel's centroid. The output is a
    function of the *set* of points: permuting or duplicating rows gives the same bits.

    Raises ValueError on a malformed scan (not (N, 3)), a malformed sensor mount, or non-finite attitude,
    velocity or times: those are faults the caller must handle, not something to fly on.
    """
    config = config or LevelConfig()
    points_sensor = np.asarray(cloud.points_sensor)
    if points_sensor.ndim != 2 or points_sensor.shape[1] != 3:
        raise ValueError(f"preprocess: cloud.points_sensor must have shape (N, 3), got {points_sensor.shape}")
    quaternion = np.asarray(quaternion_wxyz, dtype=float)
    velocity = np.asarray(velocity_ned, dtype=float)
    if quaternion.shape != (4,) or not np.all(np.isfinite(quaternion)) or np.linalg.norm(quaternion) < 1e-9:
        raise ValueError(f"preprocess: quaternion_wxyz must be 4 finite numbers, not all zero; got {quaternion_wxyz}")
    if velocity.shape != (3,) or not np.all(np.isfinite(velocity)):
        raise ValueError(f"preprocess: velocity_ned must be 3 finite numbers (m/s), got {velocity_ned}")
    mount_translation = np.asarray(cloud.mount.translation_m, dtype=float)
    mount_quaternion = np.asarray(cloud.mount.quaternion_wxyz, dtype=float)
    if (
        mount_translation.shape != (3,)
        or mount_quaternion.shape != (4,)
        or not np.all(np.isfinite(mount_translation))
        or not np.all(np.isfinite(mount_quaternion))
        or np.linalg.norm(mount_quaternion) < 1e-9
    ):
        raise ValueError(f"preprocess: malformed sensor mount {cloud.mount}")
    if not (np.isfinite(now_s) and np.isfinite(cloud.capture_time_s)):
        raise ValueError(f"preprocess: non-finite time: now_s={now_s}, capture_time_s={cloud.capture_time_s}")
    age_s = max(0.0, float(now_s) - float(cloud.capture_time_s))

    raw_count = int(points_sensor.shape[0])
    if not np.isfinite(points_sensor).all():  # the row mask only when there is something to drop
        points_sensor = np.compress(_finite_row_mask(points_sensor), points_sensor, axis=0)
    dropped_nonfinite = raw_count - int(points_sensor.shape[0])

    a, b = sensor_to_level_transform(quaternion, velocity, age_s, mount_translation, mount_quaternion)
    # From here on the points are rows of coordinates (3, N): see the note above `_voxel_downsample_rows`.
    coordinates = _apply_affine_rowwise(a, b, np.ascontiguousarray(points_sensor.T, dtype=np.float64))
    in_range = _range_within(coordinates, config.min_range_m, config.max_range_m)
    coordinates = np.compress(in_range, coordinates, axis=1)  # as a boolean index, several times faster
    in_range_count = int(coordinates.shape[1])

    # The crop leaves only finite coordinates within max_range_m (|x| <= range holds in floating point
    # too), so the voxel filter's own checks would always pass.
    if in_range_count == 0:
        points = np.zeros((0, 3), dtype=np.float32)
    else:
        points = _voxel_downsample_rows(coordinates, config.voxel_size_m)
    return LevelCloud(
        points=points,
        raw_count=raw_count,
        dropped_nonfinite=dropped_nonfinite,
        in_range_count=in_range_count,
        age_s=age_s,
    )


def voxel_downsample(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """Voxel-downsample finite points (N, 3), metres, within about +-104 m of the origin.

    Voxels are cubes of edge voxel_size_m (rounded to 0.1 mm) on a grid anchored at the origin: a point p
    is in voxel floor(p / voxel_size_m). Each occupied voxel gives the centroid of the distinct points in
    it, after rounding them to 0.1 mm. Returns (M, 3) float32 sorted by voxel index (x, then y, then z).

    This is the voxel filter of Open3D (`PointCloud.voxel_down_sample`, the paper's), done on integers.
    Open3D's result depends on the input: its grid is anchored at the cloud's minimum corner, so one
    far point moves every voxel; its centroids are floating-point sums whose last bits change when the
    points are permuted; a duplicated point weighs twice. Replay needs the same bits from the same scan
    however the driver ordered it, so this one has none of the three.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.shape[0] == 0:
        return np.zeros((0, 3), dtype=np.float32)
    if not np.all(np.isfinite(points)) or np.abs(points).max() > _MAX_RANGE_LIMIT_M:
        raise ValueError(
            f"voxel_downsample: points must be finite and within +-{_MAX_RANGE_LIMIT_M:.1f} m of the origin"
        )
    return _voxel_downsample_rows(np.ascontiguousarray(points.T), voxel_size_m)


# How the code below is written, and why. It works on rows of coordinates (3, N) rather than on (N, 3)
# arrays: numpy's elementwise loops run along the last axis, which has 3 elements in an (N, 3) array,
# and a loop that short costs several times more per element. And it updates arrays in place where it
# can: a scan's temporaries are hundreds of kB each, the allocator may hand freed blocks of that size
# back to the system, and then every fresh one costs page faults (about 1 us per 4 kB page here), often
# more than the arithmetic on it. Neither changes a bit: every element goes through the same operations,
# in the same order, as in the plain expressions quoted in the comments.


def _voxel_downsample_rows(coordinates: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """`voxel_downsample` of N >= 1 points given as rows of coordinates (3, N) float64, already checked
    to be finite and within range; coordinates is not modified. Returns (M, 3) float32, C-contiguous."""
    voxel_quanta = round(voxel_size_m / _QUANTUM_M)
    residual_bits = max(1, int(voxel_quanta - 1).bit_length())
    voxel_bits = (63 - 3 * residual_bits) // 3
    keys = _voxel_keys(coordinates, voxel_quanta, voxel_bits, residual_bits) if 3 * residual_bits <= 33 else None
    if keys is not None:
        # One sort of one key per point: the voxel index in the high bits, the point's offset in its
        # voxel in the low ones. Sorted keys group the voxels in index order and put equal points side
        # by side, so that duplicates drop out of the same pass. (A LiDAR's few metres always fit.)
        keys.sort()
        distinct = _first_of_runs(keys)
        if not distinct.all():  # a LiDAR scan seldom repeats a point: copy only when it does
            keys = keys[distinct]
        voxel_keys = keys >> (3 * residual_bits)
        starts = np.flatnonzero(_first_of_runs(voxel_keys))
        count = np.diff(np.append(starts, voxel_keys.shape[0]))
        voxel_keys = voxel_keys[starts]  # one per voxel
        # A voxel's points are voxel * voxel_quanta + residual: their integer sum is count * voxel *
        # voxel_quanta plus the residuals' sum, so only the residuals are unpacked for every point.
        count_float = count.astype(np.float64)  # what total / count converts count to, once
        centroids = np.empty((starts.shape[0], 3), dtype=np.float32)
        for axis, residual_sum in enumerate(_residual_sums(keys, starts, count, residual_bits)):
            field = 2 - axis  # x, y, z: from the highest field of a key down
            total = voxel_keys >> (voxel_bits * field)
            total &= (1 << voxel_bits) - 1
            total -= 1 << (voxel_bits - 1)  # now the voxel index
            total *= count  # total = count * voxel_index * voxel_quanta + residual_sum: exact integers
            total *= voxel_quanta
            total += residual_sum
            centroid = total / count_float
            centroid *= _QUANTUM_M  # total / count * _QUANTUM_M in float64, then rounded to float32
            centroids[:, axis] = centroid
        return centroids
    # Far points: sort and compare neighbours rather than np.unique (the same, several times faster).
    quantised = np.rint(coordinates.T * (1.0 / _QUANTUM_M)).astype(np.int64)
    point_keys = np.sort(pack_indices(quantised))
    quantised = unpack_indices(point_keys[_first_of_runs(point_keys)])
    voxel_keys = pack_indices(np.floor_divide(quantised, voxel_quanta))
    order = np.argsort(voxel_keys, kind="stable")
    voxel_keys, quantised = voxel_keys[order], quantised[order]
    starts = np.flatnonzero(_first_of_runs(voxel_keys))
    count = np.diff(np.append(starts, voxel_keys.shape[0]))
    # Integer sums: exact, so they cannot depend on the order the points are added in.
    centroid = np.add.reduceat(quantised, starts, axis=0) / count[:, None] * _QUANTUM_M
    return centroid.astype(np.float32)


def _voxel_keys(coordinates: np.ndarray, voxel_quanta: int, voxel_bits: int, residual_bits: int) -> np.ndarray | None:
    """One int64 key per point of coordinates (3, N): the voxel indices of x, y and z (voxel_bits each,
    offset to be non-negative) above the point's residuals in its voxel (residual_bits each), x before y
    before z in each, so that keys sort by voxel index, then by the point within its voxel. None when a
    voxel index does not fit (|index| >= 2^(voxel_bits - 1) - 1). Built a row at a time, in int32 until
    the key (quantised coordinates are within +-2^20, see _MAX_RANGE_LIMIT_M): half the memory traffic."""
    voxel_offset = 1 << (voxel_bits - 1)
    voxel_key = residual_key = None
    for row in coordinates:
        # On integers, -0.0 and 0.0 are the same point.
        quantised = row * (1.0 / _QUANTUM_M)
        np.rint(quantised, out=quantised)
        quantised = quantised.astype(np.int32)
        voxel = np.floor_divide(quantised, voxel_quanta)
        if max(voxel.max(), -voxel.min()) >= voxel_offset - 1:
            return None
        residual = quantised
        residual -= voxel * voxel_quanta  # quantised - voxel * voxel_quanta, in [0, voxel_quanta)
        voxel += voxel_offset
        if voxel_key is None:
            voxel_key, residual_key = voxel.astype(np.int64), residual.astype(np.int64)
        else:
            voxel_key <<= voxel_bits
            voxel_key |= voxel
            residual_key <<= residual_bits
            residual_key |= residual
    voxel_key <<= 3 * residual_bits
    voxel_key |= residual_key
    return voxel_key


def _residual_sums(keys: np.ndarray, starts: np.ndarray, count: np.ndarray, residual_bits: int) -> Iterator[np.ndarray]:
    """The sums of the x, y and z residuals, in this order, each (M,) int64, over each run of keys (N,)
    that starts at starts (M,) and holds count (M,) keys; a key's residuals are its low 3 * residual_bits
    bits. One axis at a time, so that only one such array is alive at once.

    np.add.reduceat costs about as much per run as all the rest per key, so the three residuals are
    summed in one pass when they can: each moved into its own 21-bit field of an int64, where the sum of
    fewer than 2^(21 - residual_bits) residuals cannot carry into the next field. Exact integers either way.
    """
    mask = (1 << residual_bits) - 1
    if count.max() >= 1 << (_SUM_FIELD_BITS - residual_bits):  # a voxel too full: one axis at a time
        for field in (2, 1, 0):
            residual = keys >> (residual_bits * field)
            residual &= mask
            yield np.add.reduceat(residual, starts)
        return
    packed = keys & mask
    for field in (1, 2):
        part = keys & (mask << (residual_bits * field))
        part <<= (_SUM_FIELD_BITS - residual_bits) * field
        packed |= part
    sums = np.add.reduceat(packed, starts)
    del packed, part
    for field in (2, 1, 0):
        residual_sum = sums >> (_SUM_FIELD_BITS * field)
        residual_sum &= (1 << _SUM_FIELD_BITS) - 1
        yield residual_sum


def _apply_affine_rowwise(a: np.ndarray, b: np.ndarray, coordinates: np.ndarray) -> np.ndarray:
    """A @ p + b for each point p, the points given as rows of coordinates (3, N) float64; returns (3, N).

    Elementwise arithmetic, not `a @ coordinates`: a BLAS kernel may round a point differently depending
    on where it sits in the array (blocked columns vs the tail), and then a permuted scan would not give
    the same bits.
    """
    x, y, z = coordinates
    out = np.empty_like(coordinates)
    term = np.empty_like(x)
    for i, row in enumerate(out):
        np.multiply(x, a[i, 0], out=row)  # row = a[i, 0] * x + a[i, 1] * y + a[i, 2] * z + b[i]
        row += np.multiply(y, a[i, 1], out=term)
        row += np.multiply(z, a[i, 2], out=term)
        row += b[i]
    return out


def _range_within(coordinates: np.ndarray, min_range_m: float, max_range_m: float) -> np.ndarray:
    """Whether each point of coordinates (3, N) has a range within [min_range_m, max_range_m]: (N,) bool.
    Elementwise, like the transform: a point's range must not depend on where it sits in the array."""
    x, y, z = coordinates
    range_m = np.square(x)  # range_m = np.sqrt(x**2 + y**2 + z**2)
    term = np.square(y)
    range_m += term
    range_m += np.square(z, out=term)
    np.sqrt(range_m, out=range_m)
    return (range_m >= min_range_m) & (range_m <= max_range_m)


def finite_coordinates(points: np.ndarray) -> np.ndarray:
    """The finite rows of points (M, 3), cast to float64, as rows of coordinates (3, M'), C-contiguous;
    ValueError if points is not (M, 3). For the encoding and the heuristic.

    Rows of coordinates only for speed: numpy's elementwise loops run along the last axis, which has 3
    elements in an (M, 3) array (the values are the same either way). The cast and the transpose are one
    copy; the row mask goes column by column and np.compress gathers: both several times faster than
    `points[np.all(np.isfinite(points), axis=1)]`, with the same rows in the same order.
    """
    if not isinstance(points, np.ndarray):
        points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3), got {points.shape}")
    coordinates = np.ascontiguousarray(points.T, dtype=np.float64)
    if np.isfinite(coordinates).all():
        return coordinates
    finite = np.isfinite(coordinates[0]) & np.isfinite(coordinates[1]) & np.isfinite(coordinates[2])
    return np.compress(finite, coordinates, axis=1)


def _finite_row_mask(points: np.ndarray) -> np.ndarray:
    """Which rows (N,) of points (N, 3) are finite; one column at a time, several times faster than
    `np.isfinite(points).all(axis=1)`, whose reduction runs over the 3 elements of each row."""
    return np.isfinite(points[:, 0]) & np.isfinite(points[:, 1]) & np.isfinite(points[:, 2])


def _first_of_runs(sorted_keys: np.ndarray) -> np.ndarray:
    """A mask (N,) of the entries of a sorted array (N >= 1) that differ from their predecessor."""
    return np.concatenate(([True], sorted_keys[1:] != sorted_keys[:-1]))


def pack_indices(index: np.ndarray) -> np.ndarray:
    """Integer triples (N, 3), each within +-2^20, to one int64 key each; the keys sort like the triples
    do lexicographically."""
    shifted = index + _AXIS_OFFSET
    return (shifted[:, 0] << (2 * _AXIS_BITS)) | (shifted[:, 1] << _AXIS_BITS) | shifted[:, 2]


def unpack_indices(keys: np.ndarray) -> np.ndarray:
    """The inverse of `pack_indices`: int64 keys (N,) to integer triples (N, 3)."""
    mask = (1 << _AXIS_BITS) - 1
    return (
        np.stack([(keys >> (2 * _AXIS_BITS)) & mask, (keys >> _AXIS_BITS) & mask, keys & mask], axis=1) - _AXIS_OFFSET
    )
