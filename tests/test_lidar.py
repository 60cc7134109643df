"""The LiDAR simulator sees what geometry says it should: analytic ranges to a cylinder and to the ground,
the paper's scan pattern, a cloud that turns and tilts with the vehicle, the sensor's mounting, and noise
and dropout as configured (deterministic for a seed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flight.mission import parse_mission
from perception.cloud import SensorMount
from perception.frames import euler_to_quat_wxyz
from sitl.lidar import LidarConfig, LidarSimulator
from sitl.world import World
from tests.conftest import mission_text

LEVEL = euler_to_quat_wxyz(0.0, 0.0, 0.0)
ALTITUDE_M = 2.0
VEHICLE = np.array([0.0, 0.0, -ALTITUDE_M])
# Radius 0.5 m, axis 2 m north of the vehicle, standing on the ground and 5 m tall.
CYLINDER_AXIS = np.array([2.0, 0.0])
CYLINDER_RADIUS_M = 0.5
CYLINDER_WORLD = World.from_mission(
    parse_mission(mission_text("[{kind: cylinder, center: [2, 0, -2.5], radius_m: 0.5, height_m: 5}]"))
)
EMPTY_WORLD = World.from_mission(parse_mission(mission_text("[]")))
CFG = LidarConfig()
N_COLUMNS, N_ROWS = 360, 60


def ray_grid(ranges: np.ndarray) -> np.ndarray:
    """Per-ray ranges (21600,) as (rows = elevation, lowest first, columns = azimuth 0..359)."""
    return ranges.reshape(N_ROWS, N_COLUMNS)


def row_of(elevation_deg: float) -> int:
    return int(np.flatnonzero(np.isclose(CFG.elevations_deg, elevation_deg))[0])


def analytic_cylinder_range(origin_ned, direction_ned, axis_ne, radius_m) -> float:
    """Distance along a ray to an infinite upright cylinder, +inf if it misses (ray-circle in the horizontal)."""
    o = np.asarray(origin_ned[:2]) - axis_ne
    d = np.asarray(direction_ned[:2])
    a, b, c = d @ d, 2 * o @ d, o @ o - radius_m**2
    disc = b * b - 4 * a * c
    if a == 0 or disc < 0:
        return math.inf
    t = (-b - math.sqrt(disc)) / (2 * a)
    return t if t > 0 else math.inf


def sensor_azimuth_deg(points: np.ndarray) -> np.ndarray:
    return np.rad2deg(np.arctan2(points[:, 1], points[:, 0])) % 360.0


def sensor_elevation_deg(points: np.ndarray) -> np.ndarray:
    return np.rad2deg(np.arcsin(-points[:, 2] / np.linalg.norm(points, axis=1)))


# ---- the scan pattern ----------------------------------------------------------------------------


def test_paper_scan_pattern():
    assert CFG.n_rays == 21_600
    assert np.array_equal(CFG.azimuths_deg, np.arange(360.0))
    assert CFG.elevations_deg[0] == -29.5 and CFG.elevations_deg[-1] == 29.5 and len(CFG.elevations_deg) == 60
    assert (CFG.min_range_m, CFG.max_range_m, CFG.rate_hz, CFG.period_s) == (0.12, 4.0, 10.0, 0.1)
    d = CFG.ray_directions_sensor()
    assert d.shape == (21_600, 3)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    # Ray (row, column): azimuth from x towards y (right), elevation up = -z.
    r = row_of(29.5) * N_COLUMNS + 90
    assert d[r] == pytest.approx([0.0, math.cos(math.radians(29.5)), -math.sin(math.radians(29.5))], abs=1e-12)


def test_config_from_mission_takes_the_sensor_section():
    mission = parse_mission(mission_text(extra="sensor: {rate_hz: 5, range_noise_m: 0.02, dropout: 0.1}\n"))
    cfg = LidarConfig.from_mission(mission)
    assert (cfg.rate_hz, cfg.range_noise_m, cfg.dropout) == (5.0, 0.02, 0.1)
    assert cfg.n_rays == 21_600 and cfg.max_range_m == 4.0


@pytest.mark.parametrize(
    "bad",
    [{"min_range_m": 5.0}, {"dropout": 1.0}, {"range_noise_m": -0.1}, {"rate_hz": 0.0}, {"max_range_m": math.nan}],
)
def test_config_refuses_nonsense(bad):
    with pytest.raises(ValueError):
        LidarConfig(**bad)


# ---- analytic ranges -----------------------------------------------------------------------------


def test_ranges_to_a_cylinder_match_the_analytic_distance():
    sim = LidarSimulator(CYLINDER_WORLD)
    ranges = sim.measure_ranges(VEHICLE, LEVEL, 0.0)
    d = sim.directions_sensor  # level, yaw 0: sensor frame = NED directions
    grid = ray_grid(ranges)
    # The ray straight ahead (the two rows either side of the horizon at azimuth 0): 2 - 0.5 m away.
    for el in (-0.5, 0.5):
        assert grid[row_of(el), 0] == pytest.approx(1.5 / math.cos(math.radians(0.5)), abs=1e-3)
    # Every ray within 10 deg of the axis' bearing, at every elevation that reaches the cylinder before the
    # ground: the tessellated mesh (96 segments, inscribed) is at most 0.3 mm farther than the true surface.
    checked = 0
    for row in range(N_ROWS):
        for col in [*range(0, 11), *range(350, 360)]:
            i = row * N_COLUMNS + col
            expected = analytic_cylinder_range(VEHICLE, d[i], CYLINDER_AXIS, CYLINDER_RADIUS_M)
            if expected > CFG.max_range_m or VEHICLE[2] + expected * d[i, 2] > 0.0:
                continue
            assert ranges[i] == pytest.approx(expected, abs=1e-3), (row, col)
            assert ranges[i] >= expected - 1e-5  # inscribed mesh: never nearer than the true surface
            checked += 1
    assert checked == 60 * 21
    # Nothing behind the vehicle, level or above: empty sky.
    assert np.all(np.isinf(grid[row_of(0.5) :, 90:270]))


def test_ground_is_seen_at_altitude_over_sin_elevation_and_nothing_beyond_max_range():
    sim = LidarSimulator(EMPTY_WORLD)
    altitude_m = 1.0
    grid = ray_grid(sim.measure_ranges(np.array([0.0, 0.0, -altitude_m]), LEVEL, 0.0))
    seen_rows = 0
    for row, el in enumerate(CFG.elevations_deg):
        expected = altitude_m / math.sin(math.radians(-el)) if el < 0 else math.inf
        if expected <= CFG.max_range_m:
            assert np.allclose(grid[row], expected, rtol=0, atol=1e-9), el
            seen_rows += 1
        else:
            assert np.all(np.isinf(grid[row])), el
    assert seen_rows == 16  # rows -29.5 ... -14.5 deg: 1 / sin(14.5 deg) = 3.99 m; -13.5 deg is 4.28 m
    cloud = sim.scan(np.array([0.0, 0.0, -altitude_m]), LEVEL, 0.0)
    r = np.linalg.norm(cloud.points_sensor, axis=1)
    assert len(r) == 360 * 16
    assert r.max() <= 4.0 and r.min() == pytest.approx(1.0 / math.sin(math.radians(29.5)), abs=1e-5)
    assert np.allclose(cloud.points_sensor[:, 2], altitude_m, atol=1e-5)  # level: every point 1 m below (z down)
    # At 2 m the lowest row (-29.5 deg) reaches the ground at 4.06 m: past the 4 m range, so nothing at all.
    assert len(sim.scan(VEHICLE, LEVEL, 0.0).points_sensor) == 0


def test_scan_returns_sensor_frame_float32_points_and_its_metadata():
    sim = LidarSimulator(CYLINDER_WORLD)
    cloud = sim.scan(VEHICLE, LEVEL, 3.25, scan_id=42)
    assert cloud.points_sensor.dtype == np.float32 and cloud.points_sensor.shape[1] == 3
    assert (cloud.capture_time_s, cloud.scan_id, cloud.mount) == (3.25, 42, SensorMount())
    ranges = sim.measure_ranges(VEHICLE, LEVEL, 3.25)
    assert len(cloud.points_sensor) == np.isfinite(ranges).sum()
    assert np.allclose(np.linalg.norm(cloud.points_sensor, axis=1), ranges[np.isfinite(ranges)], atol=1e-5)
    near = np.linalg.norm(cloud.points_sensor[:, :2], axis=1) < 1.6
    signed_azimuth_deg = (sensor_azimuth_deg(cloud.points_sensor[near]) + 180.0) % 360.0 - 180.0
    assert np.all(np.abs(signed_azimuth_deg) < 15.0)  # the cylinder subtends asin(0.5 / 2) = 14.5 deg


def test_nothing_nearer_than_min_range():
    # A 0.1 m sphere around the sensor: every ray hits its inside at 0.1 m, below the 0.12 m minimum.
    world = World.from_mission(parse_mission(mission_text("[{kind: sphere, center: [0, 0, -2], radius_m: 0.1}]")))
    assert len(LidarSimulator(world).scan(VEHICLE, LEVEL, 0.0).points_sensor) == 0
    near = LidarSimulator(world, LidarConfig(min_range_m=0.05)).scan(VEHICLE, LEVEL, 0.0)
    assert len(near.points_sensor) > 20_000  # all but the rays through gaps of the tessellation


def test_a_moving_obstacle_is_scanned_where_it_is_at_the_scan_time():
    mission = parse_mission(
        mission_text("[{kind: cylinder, center: [3, 0, -2.5], radius_m: 0.5, height_m: 5, velocity_mps: [-0.5, 0, 0]}]")
    )
    sim = LidarSimulator(World.from_mission(mission))
    ahead = row_of(0.5) * N_COLUMNS
    assert sim.measure_ranges(VEHICLE, LEVEL, 0.0)[ahead] == pytest.approx(2.5 / math.cos(math.radians(0.5)), abs=1e-3)
    assert sim.measure_ranges(VEHICLE, LEVEL, 2.0)[ahead] == pytest.approx(1.5 / math.cos(math.radians(0.5)), abs=1e-3)


# ---- the cloud turns and tilts with the vehicle --------------------------------------------------


def obstacle_bearing_deg(cloud) -> float:
    """Mean sensor azimuth of the points near the horizon (the cylinder's, the ground is below)."""
    p = cloud.points_sensor
    horizon = np.abs(sensor_elevation_deg(p)) < 1.0
    az = np.deg2rad(sensor_azimuth_deg(p[horizon]))
    return math.degrees(math.atan2(np.sin(az).mean(), np.cos(az).mean())) % 360.0


def test_yawing_the_vehicle_turns_the_cloud():
    sim = LidarSimulator(CYLINDER_WORLD)
    north = obstacle_bearing_deg(sim.scan(VEHICLE, LEVEL, 0.0))
    # Facing east, the cylinder (north) is on the left: sensor azimuth 270.
    east = obstacle_bearing_deg(sim.scan(VEHICLE, euler_to_quat_wxyz(0.0, 0.0, math.pi / 2), 0.0))
    assert north == pytest.approx(0.0, abs=0.5) or north == pytest.approx(360.0, abs=0.5)
    assert east == pytest.approx(270.0, abs=0.5)
    # And ray for ray: yawed by 90 deg, column c sees what column c + 90 saw.
    grid0 = ray_grid(sim.measure_ranges(VEHICLE, LEVEL, 0.0))
    grid90 = ray_grid(sim.measure_ranges(VEHICLE, euler_to_quat_wxyz(0.0, 0.0, math.pi / 2), 0.0))
    assert np.allclose(np.roll(grid0, -90, axis=1), grid90, atol=1e-4, equal_nan=False)


@pytest.mark.parametrize("pitch_deg", [10.0, 20.0])
def test_pitching_the_vehicle_moves_the_ground_hits(pitch_deg):
    sim = LidarSimulator(EMPTY_WORLD)
    position = np.array([0.0, 0.0, -1.0])
    level = ray_grid(sim.measure_ranges(position, LEVEL, 0.0))
    nose_down = ray_grid(sim.measure_ranges(position, euler_to_quat_wxyz(0.0, -math.radians(pitch_deg), 0.0), 0.0))

    def ground_range(depression_deg: float) -> float:
        r = 1.0 / math.sin(math.radians(depression_deg)) if depression_deg > 0 else math.inf
        return r if r <= CFG.max_range_m else math.inf

    for el in (-29.5, -20.5, -10.5, -5.5, 0.5):
        row = row_of(el)
        # Ahead (azimuth 0) each ray looks pitch_deg lower than on a level vehicle; behind (180) higher.
        assert nose_down[row, 0] == pytest.approx(ground_range(-el + pitch_deg), abs=1e-6), el
        assert nose_down[row, 180] == pytest.approx(ground_range(-el - pitch_deg), abs=1e-6), el
        # Sideways (azimuth 90) the pitch tips the ray about its own direction: sin(depression) shrinks by
        # cos(pitch), so the ground is farther, and the rows that saw it see it there.
        depression_deg = math.degrees(math.asin(math.cos(math.radians(pitch_deg)) * math.sin(math.radians(-el))))
        assert nose_down[row, 90] == pytest.approx(ground_range(depression_deg), abs=1e-6), el
        if np.isfinite(nose_down[row, 90]):
            assert nose_down[row, 90] == pytest.approx(level[row, 90] / math.cos(math.radians(pitch_deg)), abs=1e-6)
    if pitch_deg == 20.0:
        assert np.isfinite(nose_down[row_of(0.5), 0])  # a ray above the sensor's horizon sees the ground
    # Rolled right by 20 deg: the ground comes closer on the right (azimuth 90), goes out of range on the left.
    rolled = ray_grid(sim.measure_ranges(position, euler_to_quat_wxyz(math.radians(20.0), 0.0, 0.0), 0.0))
    row = row_of(-20.5)
    assert rolled[row, 90] == pytest.approx(1.0 / math.sin(math.radians(40.5)), abs=1e-6)
    assert np.isinf(rolled[row, 270])  # 0.5 deg below the horizon: 115 m away


# ---- the sensor's mounting -----------------------------------------------------------------------


def test_mount_translation_moves_the_ray_origins():
    # 0.2 m forward and 0.1 m up (FRD z is down) of the body origin.
    sim = LidarSimulator(CYLINDER_WORLD, mount=SensorMount(translation_m=(0.2, 0.0, -0.1)))
    grid = ray_grid(sim.measure_ranges(VEHICLE, LEVEL, 0.0))
    assert grid[row_of(0.5), 0] == pytest.approx(1.3 / math.cos(math.radians(0.5)), abs=1e-3)
    # The ground is now 2.1 m below the sensor.
    low = LidarSimulator(EMPTY_WORLD, mount=SensorMount(translation_m=(0.0, 0.0, 0.5)))
    grid = ray_grid(low.measure_ranges(VEHICLE, LEVEL, 0.0))  # sensor 1.5 m above the ground
    assert grid[row_of(-29.5), 123] == pytest.approx(1.5 / math.sin(math.radians(29.5)), abs=1e-9)
    # The offset turns with the vehicle: yawed 90 deg, "forward" is east.
    yawed = LidarSimulator(CYLINDER_WORLD, mount=SensorMount(translation_m=(0.2, 0.0, 0.0)))
    origin, _ = yawed.sensor_pose_ned(VEHICLE, euler_to_quat_wxyz(0.0, 0.0, math.pi / 2))
    assert origin == pytest.approx([0.0, 0.2, -2.0])


def test_mount_rotation_turns_the_cloud_in_the_sensor_frame():
    # The sensor turned 90 deg to the right on the body: its x axis is the body's right.
    mount = SensorMount(quaternion_wxyz=tuple(euler_to_quat_wxyz(0.0, 0.0, math.pi / 2)))
    cloud = LidarSimulator(CYLINDER_WORLD, mount=mount).scan(VEHICLE, LEVEL, 0.0)
    assert obstacle_bearing_deg(cloud) == pytest.approx(270.0, abs=0.5)
    assert cloud.mount == mount
    # Mounted upside down (rolled 180 deg): its "upper" rows (elevation > 0) now look at the ground.
    flipped = SensorMount(quaternion_wxyz=tuple(euler_to_quat_wxyz(math.pi, 0.0, 0.0)))
    grid = ray_grid(LidarSimulator(EMPTY_WORLD, mount=flipped).measure_ranges([0, 0, -1.0], LEVEL, 0.0))
    assert grid[row_of(29.5), 45] == pytest.approx(1.0 / math.sin(math.radians(29.5)), abs=1e-9)
    assert np.all(np.isinf(grid[: row_of(-0.5) + 1]))


@pytest.mark.parametrize(
    "mount",
    [SensorMount(quaternion_wxyz=(0.0, 0.0, 0.0, 0.0)), SensorMount(quaternion_wxyz=(2.0, 0.0, 0.0, 0.0)),
     SensorMount(translation_m=(math.nan, 0.0, 0.0))],
)  # fmt: skip
def test_a_mount_that_is_not_a_pose_is_refused(mount):
    with pytest.raises(ValueError):
        LidarSimulator(EMPTY_WORLD, mount=mount)


# ---- noise, dropout, determinism -----------------------------------------------------------------


def ground_truth_1m() -> np.ndarray:
    return LidarSimulator(EMPTY_WORLD).measure_ranges([0, 0, -1.0], LEVEL, 0.0)


def test_range_noise_is_gaussian_with_the_configured_sigma():
    truth = ground_truth_1m()
    sim = LidarSimulator(EMPTY_WORLD, LidarConfig(range_noise_m=0.02), seed=7)
    errors = []
    for _ in range(5):
        measured = sim.measure_ranges([0, 0, -1.0], LEVEL, 0.0)
        inside = truth < 3.8  # well inside [0.12, 4] m: no ray of these is gated by the noise
        assert np.all(np.isfinite(measured[inside]))
        errors.append(measured[inside] - truth[inside])
    e = np.concatenate(errors)
    assert len(e) > 20_000
    assert abs(e.mean()) < 0.001 and e.std() == pytest.approx(0.02, rel=0.05)
    assert np.mean(np.abs(e) < 0.02) == pytest.approx(0.6827, abs=0.02)  # one sigma
    # Noise is along the ray: every point stays on its ray (whole-degree azimuth, half-degree elevation).
    p = sim.scan([0, 0, -1.0], LEVEL, 0.0).points_sensor.astype(float)
    az, el = sensor_azimuth_deg(p), sensor_elevation_deg(p)
    assert np.all(np.abs(az - np.round(az)) < 1e-3)
    assert np.allclose(el, np.floor(el) + 0.5, atol=1e-3)
    assert np.linalg.norm(p, axis=1).max() <= 4.0


def test_dropout_removes_the_configured_fraction_of_returns():
    truth = ground_truth_1m()
    expected = np.isfinite(truth).sum()  # 5760
    sim = LidarSimulator(EMPTY_WORLD, LidarConfig(dropout=0.25), seed=3)
    kept = [np.isfinite(sim.measure_ranges([0, 0, -1.0], LEVEL, 0.0)) for _ in range(4)]
    fraction = np.mean([k.sum() / expected for k in kept])
    assert fraction == pytest.approx(0.75, abs=0.015)
    for k in kept:
        assert not np.any(k & ~np.isfinite(truth))  # dropout never invents a return
    assert not all(np.array_equal(kept[0], k) for k in kept[1:])  # a fresh draw each scan


def test_same_seed_same_scans_other_seed_other_scans():
    cfg = LidarConfig(range_noise_m=0.01, dropout=0.1)
    poses = [(np.array([0.0, 0.0, -1.0 - 0.1 * i]), euler_to_quat_wxyz(0.0, 0.05 * i, 0.3 * i)) for i in range(4)]

    def run(seed):
        sim = LidarSimulator(CYLINDER_WORLD, cfg, seed=seed)
        return [sim.scan(p, q, 0.1 * i, i).points_sensor for i, (p, q) in enumerate(poses)]

    a, b, c = run(11), run(11), run(12)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not any(x.shape == z.shape and np.array_equal(x, z) for x, z in zip(a, c, strict=True))
    # Without noise or dropout the seed does not matter at all.
    clean = [LidarSimulator(CYLINDER_WORLD, seed=s).scan(VEHICLE, LEVEL, 0.0).points_sensor for s in (1, 2)]
    assert np.array_equal(clean[0], clean[1])
