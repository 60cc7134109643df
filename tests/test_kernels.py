"""The compiled kernels (perception.jit) against plain numpy statements of what they compute.

Each reference below is the readable definition: numpy expressions, np.unique, np.arctan2. The kernels
must give the same bits where they do the same arithmetic (the level frame, the voxel filter, the range
image's ranges), the same cells where they replace an arctangent by comparisons with bin edges, and
the guard's distances to rounding.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.cloud import Cloud, SensorMount
from perception.encoding import EncodingConfig, _pseudo_angle, encode_nearest_range
from perception.frames import euler_to_quat_wxyz
from perception.level import kernel_input, preprocess, sensor_to_level_transform, within_box
from policies.brain import warm_up
from policies.guard import _free_distances

QUANTUM_M = 1e-4


def reference_level(points_sensor, a, b, min_range_m, max_range_m, voxel_m):
    """preprocess's points by definition: the affine map and the range written as numpy expressions (in
    the kernel's order), then the mean of the distinct 0.1 mm-rounded points of each voxel."""
    p = points_sensor.astype(np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    x, y, z = (a[i, 0] * p[:, 0] + a[i, 1] * p[:, 1] + a[i, 2] * p[:, 2] + b[i] for i in range(3))
    r = np.sqrt(x * x + y * y + z * z)
    keep = (r >= min_range_m) & (r <= max_range_m)
    q = np.unique(np.rint(np.stack([x[keep], y[keep], z[keep]], axis=1) * (1.0 / QUANTUM_M)).astype(np.int64), axis=0)
    quanta = round(voxel_m / QUANTUM_M)
    voxels, inverse = np.unique(np.floor_divide(q, quanta), axis=0, return_inverse=True)
    sums = np.zeros((len(voxels), 3), dtype=np.int64)
    np.add.at(sums, inverse.ravel(), q)
    counts = np.bincount(inverse.ravel(), minlength=len(voxels)).astype(np.float64)
    return (sums / counts[:, None] * QUANTUM_M).astype(np.float32), int(keep.sum())


def reference_range_image(points, config):
    """The nearest-range image by its definition, with np.arctan2 for the bearings and elevations."""
    p = points.astype(np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    north, east, down = p.T
    range_m = np.sqrt(down * down + (north * north + east * east))
    azimuth = np.arctan2(east, north)
    elevation = np.arctan2(-down, np.sqrt(north * north + east * east))
    keep = (range_m > 0) & (elevation >= config.elevation_min_rad) & (elevation <= config.elevation_max_rad)
    width = 2 * math.pi / config.n_azimuth_bins
    height = (config.elevation_max_rad - config.elevation_min_rad) / config.n_elevation_bins
    column = np.floor((azimuth[keep] + math.pi) / width).astype(np.int64) % config.n_azimuth_bins
    row = np.clip(np.floor((elevation[keep] - config.elevation_min_rad) / height).astype(np.int64), 0, None)
    row = np.minimum(row, config.n_elevation_bins - 1)
    image = np.ones(config.size)
    np.minimum.at(image, row * config.n_azimuth_bins + column, np.minimum(range_m[keep] / config.max_range_m, 1.0))
    return image.reshape(config.shape).astype(np.float32)


def scan(rng, n, nan_rows=0):
    points = rng.normal(size=(n, 3)) * rng.uniform(0.05, 3.0, size=(n, 1))
    if n:
        points[rng.integers(0, n, nan_rows)] = np.nan
    return points.astype(np.float32)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(0, 3000),
    nan_rows=st.integers(0, 20),
    yaw_deg=st.floats(-180, 180),
    pitch_deg=st.floats(-30, 30),
    voxel_m=st.sampled_from([0.02, 0.08, 0.25]),
)
def test_the_level_kernel_is_its_definition_bit_for_bit(seed, n, nan_rows, yaw_deg, pitch_deg, voxel_m):
    rng = np.random.default_rng(seed)
    points = scan(rng, n, nan_rows)
    if n:
        points = np.vstack([points, points[: n // 3]])  # repeated rows count once
    quaternion = euler_to_quat_wxyz(0.0, math.radians(pitch_deg), math.radians(yaw_deg))
    velocity = rng.normal(size=3)
    mount = SensorMount((0.05, -0.02, 0.03), (0.995, 0.0, 0.0998, 0.0))
    cloud = Cloud(points, capture_time_s=9.93, mount=mount)
    from perception.level import LevelConfig

    config = LevelConfig(0.12, 4.0, voxel_m)
    out = preprocess(cloud, quaternion, velocity, 10.0, config)
    a, b = sensor_to_level_transform(
        quaternion / np.linalg.norm(quaternion), velocity, 0.07, mount.translation_m, np.array(mount.quaternion_wxyz)
    )
    expected, in_range = reference_level(points, a, b, 0.12, 4.0, voxel_m)
    np.testing.assert_array_equal(out.points, expected)
    assert out.in_range_count == in_range
    assert out.dropped_nonfinite == int((~np.isfinite(points).all(axis=1)).sum())


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(0, 3000),
    grid=st.sampled_from([(36, 5, -30.0, 30.0), (72, 7, -45.0, 20.0), (8, 3, -90.0, 90.0), (1, 1, -10.0, 10.0)]),
)
def test_the_range_image_kernel_puts_every_point_in_the_cell_of_its_arctangents(seed, n, grid):
    n_az, n_el, low_deg, high_deg = grid
    config = EncodingConfig(n_az, n_el, math.radians(low_deg), math.radians(high_deg))
    points = scan(np.random.default_rng(seed), n, nan_rows=3)
    np.testing.assert_array_equal(encode_nearest_range(points, config), reference_range_image(points, config))


def test_points_on_the_axes_and_straight_up_or_down_go_where_atan2_puts_them():
    config = EncodingConfig(n_azimuth_bins=8, n_elevation_bins=3, elevation_min_rad=-math.pi / 2,
                            elevation_max_rad=math.pi / 2)  # fmt: skip
    for point in ([1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [1, 1, 0], [-1, -1, 0], [0, 0, 1], [0, 0, -1],
                  [-1, 1e-30, 0], [-1, -1e-30, 0], [2, 0, -2], [2, 0, 2]):  # fmt: skip
        points = np.array([point], dtype=np.float64)
        np.testing.assert_array_equal(encode_nearest_range(points, config), reference_range_image(points, config))


def test_the_pseudo_angle_increases_with_the_bearing_and_keeps_atan2s_signed_zeros():
    angles = np.linspace(-math.pi, math.pi, 20001)[1:]  # (-pi, pi]
    pseudo = np.array([_pseudo_angle(math.cos(t), math.sin(t)) for t in angles])
    assert np.all(np.diff(pseudo) > 0)
    assert -2.0 < pseudo.min() and pseudo.max() <= 2.0
    assert _pseudo_angle(-1.0, 0.0) == 2.0 and _pseudo_angle(-1.0, -0.0) == 2.0  # pi and -pi: the same cell
    assert _pseudo_angle(0.0, 0.0) == 0.0 and _pseudo_angle(-0.0, 0.0) == 2.0
    assert _pseudo_angle(1.0, 0.0) == 0.0 and _pseudo_angle(0.0, 1.0) == 1.0 and _pseudo_angle(0.0, -1.0) == -1.0


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 2000))
def test_the_box_cut_keeps_exactly_the_finite_points_in_the_box(seed, n):
    rng = np.random.default_rng(seed)
    points = scan(rng, n, nan_rows=5)
    if n:
        points[rng.integers(0, n, 3)] = np.inf
    low, high = -rng.uniform(0.1, 2.0, 3), rng.uniform(0.1, 2.0, 3)
    p = points.astype(np.float64)
    inside = np.isfinite(p).all(axis=1) & np.all((p >= low) & (p <= high), axis=1)
    np.testing.assert_array_equal(within_box(kernel_input(points), low, high), p[inside].T)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 2000), reach_m=st.floats(0.3, 5.0))
def test_free_distances_are_the_sphere_sweep_formula(seed, n, reach_m):
    rng = np.random.default_rng(seed)
    points = scan(rng, n, nan_rows=2)
    directions = rng.normal(size=(2, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radius = 0.3
    out = _free_distances(kernel_input(points), directions, radius, reach_m)
    p = points.astype(np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    p = p[np.sum(p * p, axis=1) <= (reach_m + 0.01) ** 2]
    for k, e in enumerate(directions):
        along = p @ e
        lateral2 = np.sum(p * p, axis=1) - along**2
        ahead = (along > 0) & (lateral2 < radius**2)
        expected = np.maximum(0.0, along[ahead] - np.sqrt(radius**2 - lateral2[ahead])).min() if ahead.any() else np.inf
        assert out[k] == pytest.approx(expected, rel=1e-12, abs=1e-12)


def test_kernels_take_any_numeric_dtype_and_layout():
    rng = np.random.default_rng(3)
    points = scan(rng, 500)
    config = EncodingConfig()
    image = encode_nearest_range(points, config)
    np.testing.assert_array_equal(encode_nearest_range(np.asfortranarray(points), config), image)
    assert kernel_input(np.array([[1, 2, 3]])).dtype == np.float64
    assert kernel_input(points).dtype == np.float32
    with pytest.raises(ValueError, match="shape"):
        encode_nearest_range(np.zeros((4, 2)), config)


def test_warm_up_compiles_every_point_kernel_for_float32_and_float64_clouds():
    from perception import encoding, level
    from policies import guard

    warm_up()
    kernels = [level._voxel_keys, encoding._nearest_range, level.within_box, guard._free_distances]
    kernels += [guard._beside_within]
    for kernel in kernels:
        dtypes = {str(signature[0].dtype) for signature in kernel.signatures}
        assert {"float32", "float64"} <= dtypes, (kernel, kernel.signatures)
    assert level._centroids.signatures and guard._out_of_view.signatures
    from perception import heuristic
    from policies import brain, observations, reference

    for kernel in (heuristic._blocked_states, observations._trt_features, observations._next_command):
        assert kernel.signatures, kernel
    assert brain._response_step.signatures and reference._nearest_kernel.signatures
    from policies import tracks

    assert {str(signature[0].dtype) for signature in tracks._cluster_grid.signatures} >= {"float32", "float64"}
