"""Perception: the scan to the level frame (rotation, mount, motion compensation, NaN handling, crop,
voxel filter) and the encodings pi_cva reads. Hand-built clouds with answers worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.cloud import Cloud, SensorMount
from perception.encoding import EncodingConfig, encode_nearest_range, encode_raw_points
from perception.frames import euler_to_quat_wxyz, quat_wxyz_to_matrix
from perception.heuristic import collision_heuristic
from perception.level import LevelConfig, preprocess, voxel_downsample

LEVEL = euler_to_quat_wxyz(0.0, 0.0, 0.0)
HOVER = np.zeros(3)
# A single point comes out as its voxel's centroid, which is the point rounded to 0.1 mm.
POINT_ATOL_M = 1e-4


def level_points(points_sensor, quaternion_wxyz=LEVEL, velocity_ned=HOVER, age_s=0.0, mount=None, config=None):
    """Run preprocess on a scan given as a list of sensor-frame points, taken age_s before now (t = 10 s)."""
    cloud = Cloud(
        np.asarray(points_sensor, dtype=np.float32).reshape(-1, 3),
        capture_time_s=10.0 - age_s,
        mount=mount or SensorMount(),
    )
    return preprocess(cloud, quaternion_wxyz, velocity_ned, now_s=10.0, config=config)


# ---- the level frame ------------------------------------------------------------------------------


def test_yawed_90_deg_a_point_ahead_is_east():
    result = level_points([[2.0, 0.0, 0.0]], quaternion_wxyz=euler_to_quat_wxyz(0.0, 0.0, math.pi / 2))
    np.testing.assert_allclose(result.points, [[0.0, 2.0, 0.0]], atol=POINT_ATOL_M)
    assert result.points.dtype == np.float32


def test_pitch_up_raises_a_point_ahead_and_roll_right_lowers_a_point_on_the_right():
    pitch = math.radians(30.0)
    pitched = level_points([[2.0, 0.0, 0.0]], quaternion_wxyz=euler_to_quat_wxyz(0.0, pitch, 0.0))
    np.testing.assert_allclose(pitched.points, [[2.0 * math.cos(pitch), 0.0, -2.0 * math.sin(pitch)]], atol=1e-4)

    roll = math.radians(30.0)
    rolled = level_points([[0.0, 2.0, 0.0]], quaternion_wxyz=euler_to_quat_wxyz(roll, 0.0, 0.0))
    np.testing.assert_allclose(rolled.points, [[0.0, 2.0 * math.cos(roll), 2.0 * math.sin(roll)]], atol=1e-4)


def test_mount_translation_is_a_lever_arm_in_the_body_frame():
    # Sensor 0.1 m ahead of and 0.05 m above the body origin, vehicle facing east: a point 1 m in front
    # of the sensor is 1.1 m east of the vehicle and 0.05 m up.
    mount = SensorMount(translation_m=(0.1, 0.0, -0.05))
    result = level_points([[1.0, 0.0, 0.0]], quaternion_wxyz=euler_to_quat_wxyz(0.0, 0.0, math.pi / 2), mount=mount)
    np.testing.assert_allclose(result.points, [[0.0, 1.1, -0.05]], atol=POINT_ATOL_M)


def test_mount_rotation_rear_facing_and_down_facing_sensors():
    rear = SensorMount(quaternion_wxyz=tuple(euler_to_quat_wxyz(0.0, 0.0, math.pi)))
    # Rear-facing sensor on a vehicle facing east: the sensor looks west.
    result = level_points([[1.0, 0.0, 0.0]], quaternion_wxyz=euler_to_quat_wxyz(0.0, 0.0, math.pi / 2), mount=rear)
    np.testing.assert_allclose(result.points, [[0.0, -1.0, 0.0]], atol=POINT_ATOL_M)

    down = SensorMount(quaternion_wxyz=tuple(euler_to_quat_wxyz(0.0, -math.pi / 2, 0.0)))
    # Sensor pitched nose-down by 90 deg: its x axis is the body's down axis.
    result = level_points([[1.5, 0.0, 0.0]], mount=down)
    np.testing.assert_allclose(result.points, [[0.0, 0.0, 1.5]], atol=POINT_ATOL_M)


@settings(max_examples=50, deadline=None)
@given(
    st.tuples(*[st.floats(-math.pi, math.pi) for _ in range(6)]),
    st.tuples(*[st.floats(-0.3, 0.3) for _ in range(3)]),
)
def test_level_transform_is_body_rotation_of_the_mounted_point(angles, translation_m):
    vehicle_q = euler_to_quat_wxyz(angles[0], angles[1] / 2, angles[2])
    mount_q = euler_to_quat_wxyz(angles[3], angles[4] / 2, angles[5])
    point_sensor = np.array([1.3, -0.7, 0.4])
    mount = SensorMount(translation_m=translation_m, quaternion_wxyz=tuple(mount_q))
    expected = quat_wxyz_to_matrix(vehicle_q) @ (
        quat_wxyz_to_matrix(mount_q) @ point_sensor.astype(np.float32) + np.array(translation_m)
    )
    result = level_points([point_sensor], quaternion_wxyz=vehicle_q, mount=mount)
    np.testing.assert_allclose(result.points, [expected], atol=POINT_ATOL_M)


def test_motion_compensation_moves_points_by_velocity_times_age():
    # The scan is 0.2 s old and the vehicle flies north-east at (1.0, 0.5) m/s: it has come 0.2 m
    # closer to a point that was 2 m north, and passed 0.1 m east of it.
    result = level_points([[2.0, 0.0, 0.0]], velocity_ned=[1.0, 0.5, -0.25], age_s=0.2)
    np.testing.assert_allclose(result.points, [[1.8, -0.1, 0.05]], atol=POINT_ATOL_M)
    assert result.age_s == pytest.approx(0.2)


def test_a_capture_stamped_after_now_is_not_compensated():
    result = level_points([[2.0, 0.0, 0.0]], velocity_ned=[1.0, 0.0, 0.0], age_s=-0.5)
    assert result.age_s == 0.0
    np.testing.assert_allclose(result.points, [[2.0, 0.0, 0.0]], atol=POINT_ATOL_M)


def test_nonfinite_rows_are_dropped_counted_and_never_reach_an_output():
    nan, inf = float("nan"), float("inf")
    scan = [
        [1.0, 0.0, 0.0],
        [nan, nan, nan],
        [0.5, nan, 0.0],  # one bad coordinate spoils the row
        [inf, 0.0, 0.0],
        [0.0, -inf, 0.0],
        [0.0, 1.0, 0.0],
    ]
    result = level_points(scan, velocity_ned=[0.3, 0.0, 0.0], age_s=0.1)
    assert result.raw_count == 6
    assert result.dropped_nonfinite == 4
    assert result.in_range_count == 2
    assert result.points.shape == (2, 3)
    assert np.all(np.isfinite(result.points))
    assert np.all(np.isfinite(encode_nearest_range(result.points)))
    assert np.all(np.isfinite(encode_raw_points(result.points)))
    assert math.isfinite(collision_heuristic(result.points, [0.3, 0.0, 0.0]).value)
    # The encodings ignore non-finite rows handed to them directly, too.
    assert np.all(np.isfinite(encode_nearest_range(np.array(scan))))
    assert np.all(np.isfinite(encode_raw_points(np.array(scan))))


def test_an_all_nan_or_empty_scan_gives_no_points():
    for scan in (np.full((5, 3), np.nan), np.zeros((0, 3))):
        result = level_points(scan)
        assert result.points.shape == (0, 3)
        assert result.dropped_nonfinite == scan.shape[0]
        np.testing.assert_array_equal(encode_nearest_range(result.points), np.ones((5, 36), np.float32))


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="shape"):
        preprocess(Cloud(np.zeros((4, 2), np.float32), 0.0), LEVEL, HOVER, 0.0)
    with pytest.raises(ValueError, match="velocity_ned"):
        preprocess(Cloud(np.zeros((1, 3), np.float32), 0.0), LEVEL, [float("nan"), 0.0, 0.0], 0.0)
    with pytest.raises(ValueError, match="quaternion"):
        preprocess(Cloud(np.zeros((1, 3), np.float32), 0.0), [0.0, 0.0, 0.0, 0.0], HOVER, 0.0)
    with pytest.raises(ValueError, match="mount"):
        preprocess(
            Cloud(np.zeros((1, 3), np.float32), 0.0, mount=SensorMount(quaternion_wxyz=(0, 0, 0, 0))), LEVEL, HOVER, 0
        )
    with pytest.raises(ValueError, match="min_range_m"):
        LevelConfig(min_range_m=5.0, max_range_m=4.0)


# ---- crop -----------------------------------------------------------------------------------------


def test_crop_keeps_ranges_within_bounds():
    direction = np.array([0.6, -0.48, 0.64])  # a unit vector off the axes
    ranges_m = [0.05, 0.11, 0.13, 1.0, 3.98, 4.02, 10.0]
    result = level_points([r * direction for r in ranges_m])
    kept_m = np.sort(np.linalg.norm(result.points, axis=1))
    np.testing.assert_allclose(kept_m, [0.13, 1.0, 3.98], atol=POINT_ATOL_M)
    assert result.in_range_count == 3

    narrow = level_points([r * direction for r in ranges_m], config=LevelConfig(min_range_m=0.5, max_range_m=2.0))
    np.testing.assert_allclose(np.linalg.norm(narrow.points, axis=1), [1.0], atol=POINT_ATOL_M)


def test_crop_is_on_the_range_from_the_vehicle_now():
    # 4.1 m ahead when scanned, but the vehicle has flown 0.2 m towards it since: 3.9 m now, kept.
    result = level_points([[4.1, 0.0, 0.0]], velocity_ned=[1.0, 0.0, 0.0], age_s=0.2)
    np.testing.assert_allclose(result.points, [[3.9, 0.0, 0.0]], atol=POINT_ATOL_M)


# ---- voxel filter ---------------------------------------------------------------------------------


def test_voxel_centroid_grid_anchored_at_the_vehicle():
    # 0.01 and 0.07 m north share the voxel [0, 0.08); 0.09 is in the next. A far point does not move
    # the grid (Open3D's grid would follow the cloud's minimum corner).
    near = [[0.01, 0.02, 0.03], [0.07, 0.02, 0.05], [0.09, 0.02, 0.03]]
    expected = [[0.04, 0.02, 0.04], [0.09, 0.02, 0.03]]
    np.testing.assert_allclose(voxel_downsample(np.array(near), 0.08), expected, atol=POINT_ATOL_M)
    with_far = voxel_downsample(np.array([*near, [-3.0, -3.0, -3.0]]), 0.08)
    np.testing.assert_allclose(with_far[1:], expected, atol=POINT_ATOL_M)
    # A duplicated point does not pull the centroid.
    np.testing.assert_array_equal(
        voxel_downsample(np.array([near[0], *near]), 0.08), voxel_downsample(np.array(near), 0.08)
    )


def test_voxel_output_is_sorted_by_voxel_index():
    rng = np.random.default_rng(3)
    out = voxel_downsample(rng.uniform(-3.0, 3.0, size=(2000, 3)), 0.08)
    index = np.floor(out / 0.08).astype(int)
    order = np.lexsort((index[:, 2], index[:, 1], index[:, 0]))
    np.testing.assert_array_equal(order, np.arange(out.shape[0]))


def test_voxel_filter_agrees_with_open3d_on_a_shared_grid():
    # Open3D anchors its grid at (min corner - voxel / 2). An anchor point at -3.96 = -50 * 0.08 + 0.04
    # puts that corner on our grid. Points are kept 5 mm away from voxel faces, so that rounding to
    # 0.1 mm cannot move one across.
    voxel_m = 0.08
    rng = np.random.default_rng(7)
    centres = (rng.integers(-20, 20, size=(300, 3)) + rng.uniform(0.125, 0.875, size=(300, 3))) * voxel_m
    points = np.repeat(centres, 4, axis=0) + rng.uniform(-0.004, 0.004, size=(1200, 3))
    points = np.concatenate([points, [[-3.96, -3.96, -3.96]]])
    ours = voxel_downsample(points, voxel_m)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    theirs = np.asarray(cloud.voxel_down_sample(voxel_m).points)
    theirs = theirs[np.lexsort(np.floor(theirs / voxel_m).T[::-1])]
    assert ours.shape == theirs.shape
    np.testing.assert_allclose(ours, theirs, atol=POINT_ATOL_M)


# ---- order and duplicate independence (hypothesis) ---------------------------------------------------

# Within +-2.5 m, so that most points are in range and some voxels hold several points.
finite_coordinate = st.floats(-2.5, 2.5, allow_nan=False, width=32)
scan_rows = st.lists(st.tuples(finite_coordinate, finite_coordinate, finite_coordinate), min_size=1, max_size=120)


@settings(max_examples=60, deadline=None)
@given(
    rows=scan_rows,
    nan_rows=st.integers(0, 5),
    seed=st.integers(0, 2**32 - 1),
    yaw_rad=st.floats(-math.pi, math.pi),
    velocity_ned=st.tuples(*[st.floats(-1.5, 1.5) for _ in range(3)]),
)
def test_permuting_and_duplicating_rows_changes_nothing(rows, nan_rows, seed, yaw_rad, velocity_ned):
    rng = np.random.default_rng(seed)
    scan = np.concatenate([np.array(rows, dtype=np.float32), np.full((nan_rows, 3), np.nan, np.float32)])
    shuffled = np.concatenate([scan, scan[rng.integers(0, scan.shape[0], size=scan.shape[0])]])
    shuffled = shuffled[rng.permutation(shuffled.shape[0])]
    q = euler_to_quat_wxyz(0.05, -0.1, yaw_rad)
    mount = SensorMount(translation_m=(0.07, 0.0, -0.03), quaternion_wxyz=tuple(euler_to_quat_wxyz(0.0, 0.2, 0.1)))
    results = [
        preprocess(Cloud(s, capture_time_s=4.9, mount=mount), q, velocity_ned, now_s=5.0) for s in (scan, shuffled)
    ]
    np.testing.assert_array_equal(results[0].points, results[1].points)
    np.testing.assert_array_equal(encode_nearest_range(results[0].points), encode_nearest_range(results[1].points))
    np.testing.assert_array_equal(encode_raw_points(results[0].points), encode_raw_points(results[1].points))
    heuristics = [collision_heuristic(r.points, velocity_ned) for r in results]
    assert heuristics[0] == heuristics[1]
    # The encoding alone is order- and duplicate-independent on any points, downsampled or not.
    level = results[0].points
    repeated = np.concatenate([level, level[: level.shape[0] // 2]])[::-1]
    np.testing.assert_array_equal(encode_nearest_range(level), encode_nearest_range(repeated))


@settings(max_examples=60, deadline=None)
@given(
    rows=st.lists(st.tuples(*[st.floats(-0.25, 0.25, width=32) for _ in range(3)]), min_size=1, max_size=200),
    seed=st.integers(0, 2**32 - 1),
)
def test_voxel_filter_on_dense_points_is_the_mean_of_distinct_points_in_any_order(rows, seed):
    # A 0.5 m cube holds about 250 voxels of 0.08 m, so that voxels hold several points each.
    rng = np.random.default_rng(seed)
    points = np.array(rows, dtype=np.float64)
    shuffled = np.concatenate([points, points[rng.integers(0, len(points), size=len(points))]])
    shuffled = shuffled[rng.permutation(len(shuffled))]
    ours = voxel_downsample(points, 0.08)
    np.testing.assert_array_equal(ours, voxel_downsample(shuffled, 0.08))
    # The plain definition: round to 0.1 mm, group the distinct points by voxel, average, sort by voxel.
    distinct_quanta = np.unique(np.rint(points * 1e4).astype(int), axis=0)
    groups: dict[tuple[int, ...], list[np.ndarray]] = {}
    for quanta in distinct_quanta:
        groups.setdefault(tuple(np.floor_divide(quanta, 800)), []).append(quanta * 1e-4)
    expected = np.array([np.mean(groups[key], axis=0) for key in sorted(groups)])
    np.testing.assert_allclose(ours, expected, atol=POINT_ATOL_M)


def test_preprocess_is_deterministic():
    rng = np.random.default_rng(11)
    scan = rng.normal(0.0, 0.8, size=(5000, 3)).astype(np.float32)
    first = level_points(scan, quaternion_wxyz=euler_to_quat_wxyz(0.1, 0.2, 0.3), velocity_ned=[1, 0, 0], age_s=0.1)
    again = level_points(scan, quaternion_wxyz=euler_to_quat_wxyz(0.1, 0.2, 0.3), velocity_ned=[1, 0, 0], age_s=0.1)
    np.testing.assert_array_equal(first.points, again.points)
    assert first.points.shape[0] < first.in_range_count  # the voxel filter did merge points


# ---- encodings ------------------------------------------------------------------------------------


def test_nearest_range_encoding_by_hand():
    config = EncodingConfig()
    points = np.array(
        [
            [1.0, 1.0, 0.0],  # azimuth 45 deg -> cell floor((45 + 180) / 10) = 22; elevation 0 -> row 2
            [2.0, 2.0, 0.0],  # same cell, further: the nearer one wins
            [-2.0, 0.0, 0.0],  # due south, azimuth pi -> cell 0 (pi and -pi are one direction)
            [0.0, -1.0, -0.5],  # west, 26.6 deg up -> cell 9, row floor((26.6 + 30) / 12) = 4
            [0.0, 0.0, -1.0],  # straight up (90 deg): outside the elevation span, left out
            [0.0, 5.0, 0.0],  # beyond 4 m: as good as nothing
        ]
    )
    image = encode_nearest_range(points, config)
    assert image.shape == (5, 36) == config.shape and image.dtype == np.float32 and config.size == 180
    expected = np.ones((5, 36), dtype=np.float32)
    expected[2, 22] = math.sqrt(2.0) / 4.0
    expected[2, 0] = 2.0 / 4.0
    expected[4, 9] = math.sqrt(1.25) / 4.0
    np.testing.assert_allclose(image, expected, rtol=1e-6)


def test_nearest_range_encoding_other_grids_and_bounds():
    config = EncodingConfig(n_azimuth_bins=4, n_elevation_bins=1, max_range_m=2.0)
    # 4 cells of 90 deg from -180: [S..W), [W..N), [N..E), [E..S); the north point opens cell 2.
    image = encode_nearest_range(np.array([[1.0, 0.0, 0.0], [0.0, -0.5, 0.0]]), config)
    np.testing.assert_allclose(image, [[1.0, 0.25, 0.5, 1.0]])
    top = encode_nearest_range(np.array([[1.0, 0.0, -math.tan(math.radians(30.0))]]))  # exactly +30 deg
    assert top[4, 18] < 1.0
    assert np.all((image >= 0.0) & (image <= 1.0))


def test_raw_points_nearest_first_zero_padded():
    points = np.array([[3.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 2.0, 0.0], [0.0, 1.0, 0.0]], dtype=np.float32)
    out = encode_raw_points(points, n=6)
    assert out.shape == (6, 3) and out.dtype == np.float32
    # Ties in range (1 m west and 1 m east) are broken by north, then east: west first.
    np.testing.assert_array_equal(out[:4], [[0.0, -1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 2.0, 0.0], [3.0, 0.0, 0.0]])
    np.testing.assert_array_equal(out[4:], np.zeros((2, 3)))
    np.testing.assert_array_equal(encode_raw_points(points, n=2), out[:2])
    assert encode_raw_points(np.zeros((0, 3)), n=200).shape == (200, 3)


def test_voxel_filter_fast_path_equals_the_general_one():
    """Near clouds take a one-sort path; a single far point sends the whole cloud down the general path.
    Both must give the same voxels, bit for bit."""
    from perception.level import voxel_downsample

    rng = np.random.default_rng(11)
    near = np.round(rng.uniform(-4.0, 4.0, (20_000, 3)), 3)  # rounded: duplicates and boundary points
    far = np.array([[95.0, -90.0, 3.0]])
    fast = voxel_downsample(near, 0.08)
    general = voxel_downsample(np.vstack([near, far]), 0.08)
    keep = np.linalg.norm(general, axis=1) < 50.0
    assert np.array_equal(general[keep], fast) and (~keep).sum() == 1


def test_voxel_filter_sums_crowded_voxels_exactly():
    """The residuals of a voxel's points are summed in one int64 while fewer than 2048 (at 8 cm) share a
    voxel, and one axis at a time beyond: both give the exact mean of the distinct points, bit for bit
    the same as the general path (taken with one far point) and whatever the row order or layout."""
    rng = np.random.default_rng(5)
    clouds, expected = [], []
    for voxel_index, count in enumerate((2047, 2048, 3000)):
        i = np.arange(count)
        # Distinct points 0.1 mm apart on a grid within one voxel, quantised exactly.
        quanta = np.stack([800 * voxel_index + 5 + i % 70, 8 + i // 70, np.full(count, 30)], axis=1)
        clouds.append(quanta * 1e-4)
        expected.append((quanta.sum(axis=0) / count * 1e-4).astype(np.float32))
    points = np.concatenate([*clouds, clouds[1][:100]])  # some duplicates
    for crowded in (points, points[:2047]):  # one voxel too full for the one-pass sum, or none
        out = voxel_downsample(crowded, 0.08)
        general = voxel_downsample(np.vstack([crowded, [[95.0, -90.0, 3.0]]]), 0.08)
        np.testing.assert_array_equal(general[:-1], out)
        shuffled = np.asfortranarray(crowded[rng.permutation(len(crowded))])
        np.testing.assert_array_equal(voxel_downsample(shuffled, 0.08), out)
    np.testing.assert_array_equal(voxel_downsample(points, 0.08), np.array(expected))


def test_filters_neither_modify_their_input_nor_depend_on_its_layout():
    rng = np.random.default_rng(9)
    points = rng.uniform(-2.0, 2.0, (3000, 3))
    points[::50] = np.nan
    layouts = [points, np.asfortranarray(points), np.repeat(points, 2, axis=0)[::2], points.astype(np.float32)]
    copies = [layout.copy() for layout in layouts]
    velocity_ned = np.array([0.5, -0.4, 0.0])
    for layout, copy in zip(layouts, copies, strict=True):
        finite = np.array(layout[np.all(np.isfinite(layout), axis=1)])  # the plain way, C-contiguous
        np.testing.assert_array_equal(encode_nearest_range(layout), encode_nearest_range(finite))
        np.testing.assert_array_equal(encode_raw_points(layout), encode_raw_points(finite))
        assert collision_heuristic(layout, velocity_ned) == collision_heuristic(finite, velocity_ned)
        np.testing.assert_array_equal(voxel_downsample(np.asfortranarray(finite), 0.08), voxel_downsample(finite, 0.08))
        np.testing.assert_array_equal(layout, copy)


def test_encode_picks_the_configured_representation_and_the_layout_name_says_which():
    from perception.encoding import encode
    from policies.observations import ObservationConfig

    rng = np.random.default_rng(3)
    points = rng.uniform(-3.0, 3.0, (500, 3))
    raw = EncodingConfig(representation="raw_points", n_points=200)
    out = encode(points, raw)
    assert out.shape == (200, 3) and raw.size == 600 and np.all(np.abs(out) <= 1.0)
    np.testing.assert_array_equal(out, encode(points[rng.permutation(500)], raw))
    np.testing.assert_array_equal(encode(points), encode_nearest_range(points))
    assert ObservationConfig(encoding=raw).layout_name("cva") == "cva-p200-eg-v-c"
    assert ObservationConfig(encoding=raw).obs_dim("cva") == 609
    assert ObservationConfig().layout_name("cva") == "cva-r5x36-eg-v-c"
    with pytest.raises(ValueError, match="representation"):
        EncodingConfig(representation="voxels")
