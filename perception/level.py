"""A LiDAR scan to the level frame: rotated, motion-compensated, cleaned, cropped and voxel-downsampled.

The level frame is world-aligned and centred on the vehicle: its axes are NED (x north, y east, z down)
and its origin is the vehicle's position *now*. Everything downstream (the policy encoding, the collision
heuristic of Algorithm 1) reads points in this frame, so that a bearing in it is a bearing in NED.

Pure: no clock, no I/O. The same inputs always give the same bits, whatever the order of the points and
however many times a point is repeated in the scan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from perception.cloud import Cloud
from perception.frames import quat_wxyz_to_matrix
from perception.jit import jit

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
    sensor_to_level: (A (3, 3), b (3,)), the map p_level = A @ p_sensor + b the points were made with
    (`sensor_to_level_transform`): how to take a level point back to the sensor's azimuth.
    """

    points: np.ndarray
    raw_count: int
    dropped_nonfinite: int
    in_range_count: int
    age_s: float
    sensor_to_level: tuple[np.ndarray, np.ndarray]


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
    a, b = sensor_to_level_transform(quaternion, velocity, age_s, mount_translation, mount_quaternion)
    points, finite_count, in_range_count = _level_voxels(
        points_sensor, a, b, config.min_range_m, config.max_range_m, config.voxel_size_m
    )
    return LevelCloud(
        points=points,
        raw_count=raw_count,
        dropped_nonfinite=raw_count - finite_count,
        in_range_count=in_range_count,
        age_s=age_s,
        sensor_to_level=(a, b),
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
    return _level_voxels(points, np.eye(3), np.zeros(3), 0.0, math.inf, voxel_size_m)[0]


def _level_voxels(
    points_sensor: np.ndarray, a: np.ndarray, b: np.ndarray, min_range_m: float, max_range_m: float, voxel_size_m: float
) -> tuple[np.ndarray, int, int]:
    """`preprocess`'s work on the points: (level points (M, 3) float32, finite rows, finite rows in range).

    points_sensor (N, 3) goes through p_level = a @ p + b, the range crop and the voxel filter in two
    compiled passes around one numpy sort (numpy's is faster than numba's: docs/BENCHMARKS.md, "Implementation
    choices")."""
    points = kernel_input(points_sensor)
    voxel_quanta = round(voxel_size_m / _QUANTUM_M)
    residual_bits = max(1, int(voxel_quanta - 1).bit_length())
    voxel_bits = (63 - 3 * residual_bits) // 3
    args = (points, a, b, float(min_range_m), float(max_range_m))
    if 3 * residual_bits <= 33:  # the voxel and the offset in it fit one int64 key (a LiDAR's few metres)
        keys, finite_count, fits = _voxel_keys(*args, voxel_quanta, voxel_bits, residual_bits)
        if fits:
            # Sorted keys group the voxels in index order and put equal points side by side.
            keys.sort()
            return _centroids(keys, voxel_quanta, voxel_bits, residual_bits, _QUANTUM_M), finite_count, keys.shape[0]
    coordinates, finite_count = _in_range(*args)
    return _voxel_downsample_general(coordinates, voxel_quanta), finite_count, coordinates.shape[0]


def kernel_input(points: np.ndarray) -> np.ndarray:
    """points as a C-contiguous float32 or float64 array, the layouts the compiled kernels are built for;
    any other dtype becomes float64 (exact for the integers and halves a test may pass)."""
    points = np.asarray(points)
    if points.dtype != np.float32:
        points = points.astype(np.float64, copy=False)
    return np.ascontiguousarray(points)


@jit
def _to_level(points, i, a, b, min_range_m, max_range_m):
    """Point i of points (N, 3) in the level frame, and whether it is finite and within the range bounds:
    (finite, in_range, x, y, z). The arithmetic of `a @ p + b` and of the range written out per row,
    in this order (float64): x = a00 px + a01 py + a02 pz + b0, range = sqrt(x^2 + y^2 + z^2)."""
    px, py, pz = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
    if not (np.isfinite(px) and np.isfinite(py) and np.isfinite(pz)):
        return False, False, 0.0, 0.0, 0.0
    x = px * a[0, 0]
    x += py * a[0, 1]
    x += pz * a[0, 2]
    x += b[0]
    y = px * a[1, 0]
    y += py * a[1, 1]
    y += pz * a[1, 2]
    y += b[1]
    z = px * a[2, 0]
    z += py * a[2, 1]
    z += pz * a[2, 2]
    z += b[2]
    range_m = x * x
    range_m += y * y
    range_m += z * z
    range_m = np.sqrt(range_m)
    return True, (range_m >= min_range_m) and (range_m <= max_range_m), x, y, z


@jit
def _voxel_keys(points, a, b, min_range_m, max_range_m, voxel_quanta, voxel_bits, residual_bits):
    """One int64 key per finite point in range: the point's voxel index on x, y and z (voxel_bits each,
    offset to be non-negative) above its offset in the voxel (residual_bits each), x before y before z,
    so that keys sort by voxel, then by point. Returns (keys (K,), finite rows, fits); fits is False
    (and the keys unusable) when a voxel index does not fit its field.

    Points are first rounded to the 0.1 mm quantum (np.rint: halves to even, -0.0 and 0.0 alike), so
    that a voxel is an exact floor division and equal points are equal keys. The integers are kept in
    float64 (exact below 2^53) until the key: floor(q / voxel_quanta) of an integer q is exact, since a
    quotient that is not an integer is at least 1 / voxel_quanta from one, and a 64-bit integer division
    per axis would cost more than the rest of the pass."""
    n = points.shape[0]
    keys = np.empty(n, dtype=np.int64)
    inverse_quantum = 1.0 / 1e-4  # the 1 / _QUANTUM_M of numpy's `coordinates * (1.0 / _QUANTUM_M)`
    quanta = np.float64(voxel_quanta)
    offset = 1 << (voxel_bits - 1)
    limit = np.float64(offset - 1)
    count = 0
    finite_count = 0
    for i in range(n):
        finite, in_range, x, y, z = _to_level(points, i, a, b, min_range_m, max_range_m)
        finite_count += finite
        if not in_range:
            continue
        qx, qy, qz = np.rint(x * inverse_quantum), np.rint(y * inverse_quantum), np.rint(z * inverse_quantum)
        vx, vy, vz = np.floor(qx / quanta), np.floor(qy / quanta), np.floor(qz / quanta)
        if max(abs(vx), abs(vy), abs(vz)) >= limit:
            return keys[:0], finite_count, False
        voxel = (np.int64(vx) + offset) << voxel_bits | (np.int64(vy) + offset)
        voxel = voxel << voxel_bits | (np.int64(vz) + offset)
        residual = np.int64(qx - vx * quanta) << residual_bits | np.int64(qy - vy * quanta)
        residual = residual << residual_bits | np.int64(qz - vz * quanta)
        keys[count] = (voxel << (3 * residual_bits)) | residual
        count += 1
    return keys[:count], finite_count, True


@jit
def _centroids(keys, voxel_quanta, voxel_bits, residual_bits, quantum_m):
    """From sorted `_voxel_keys`: one point per voxel (M, 3) float32, the centroid of its distinct points.

    A voxel's points are voxel * voxel_quanta + residual (integers), so their sum is count * voxel *
    voxel_quanta plus the residuals' sum: exact, whatever the order they come in. Then, as numpy would:
    total / count in float64, times the quantum, rounded to float32."""
    n = keys.shape[0]
    out = np.empty((n, 3), dtype=np.float32)
    residual_mask = (1 << residual_bits) - 1
    voxel_mask = (1 << voxel_bits) - 1
    offset = 1 << (voxel_bits - 1)
    shift = 3 * residual_bits
    m = 0
    i = 0
    while i < n:
        voxel = keys[i] >> shift
        sum_x = sum_y = sum_z = 0
        count = 0
        previous = -1  # keys are non-negative
        while i < n and (keys[i] >> shift) == voxel:
            key = keys[i]
            if key != previous:  # a repeated point counts once
                sum_x += (key >> (2 * residual_bits)) & residual_mask
                sum_y += (key >> residual_bits) & residual_mask
                sum_z += key & residual_mask
                count += 1
                previous = key
            i += 1
        for axis, residual_sum in ((0, sum_x), (1, sum_y), (2, sum_z)):
            index = ((voxel >> (voxel_bits * (2 - axis))) & voxel_mask) - offset
            total = index * count * voxel_quanta + residual_sum
            out[m, axis] = np.float32(total / np.float64(count) * quantum_m)
        m += 1
    return out[:m]


@jit
def _in_range(points, a, b, min_range_m, max_range_m):
    """The finite points in range, in the level frame (K, 3) float64, and the count of finite rows."""
    n = points.shape[0]
    out = np.empty((n, 3), dtype=np.float64)
    count = 0
    finite_count = 0
    for i in range(n):
        finite, in_range, x, y, z = _to_level(points, i, a, b, min_range_m, max_range_m)
        finite_count += finite
        out[count, 0], out[count, 1], out[count, 2] = x, y, z
        count += in_range
    return out[:count], finite_count


def _voxel_downsample_general(coordinates: np.ndarray, voxel_quanta: int) -> np.ndarray:
    """The voxel filter for points (N, 3) float64 too far out for `_voxel_keys` (within +-104 m): the same
    result by sorting point keys and voxel keys separately."""
    if coordinates.shape[0] == 0:
        return np.zeros((0, 3), dtype=np.float32)
    quantised = np.rint(coordinates * (1.0 / _QUANTUM_M)).astype(np.int64)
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


@jit
def within_box(points, low, high):
    """The finite points of points (M, 3) within the box low <= p <= high (each (3,), inclusive), as rows
    of coordinates (3, K) float64, in their order: the heuristic's cut to what can matter."""
    out = np.empty((3, points.shape[0]), dtype=np.float64)
    count = 0
    for i in range(points.shape[0]):
        x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
        # Comparisons with NaN are false, and an infinite coordinate is outside any finite box.
        if low[0] <= x <= high[0] and low[1] <= y <= high[1] and low[2] <= z <= high[2]:
            if np.isfinite(x) and np.isfinite(y) and np.isfinite(z):
                out[0, count], out[1, count], out[2, count] = x, y, z
                count += 1
    return out[:, :count]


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
