"""The collision heuristic (Algorithm 1) on hand-built level-frame clouds: heading into an obstacle,
away from it, across the +-pi seam, between two obstacles, and too slow to have a heading."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.cloud import Cloud
from perception.frames import euler_to_quat_wxyz
from perception.heuristic import (
    HeuristicConfig,
    HeuristicResult,
    Region,
    blocked_along,
    collision_heuristic,
    heading_heuristic,
    in_collision_set,
    obstacle_regions,
)
from perception.level import preprocess

CONFIG = HeuristicConfig()
BIN_RAD = 2.0 * math.pi / CONFIG.n_azimuth_bins  # regions are rounded outwards by up to one bin


def post(bearing_deg: float, distance_m: float, down_m: float = 0.0) -> np.ndarray:
    """A thin vertical post seen as one point, at a bearing (deg, from north towards east) and a
    horizontal distance from the vehicle, in the level frame."""
    bearing_rad = math.radians(bearing_deg)
    return np.array([[distance_m * math.cos(bearing_rad), distance_m * math.sin(bearing_rad), down_m]])


def cone_deg(distance_m: float) -> float:
    """Half-angle of the collision cone of a point at distance_m, degrees."""
    return math.degrees(math.asin(CONFIG.vehicle_radius_m / distance_m))


def velocity(heading_deg: float, speed_mps: float, down_mps: float = 0.0) -> list[float]:
    heading_rad = math.radians(heading_deg)
    return [speed_mps * math.cos(heading_rad), speed_mps * math.sin(heading_rad), down_mps]


def assert_clearance(result: HeuristicResult, expected_deg: float) -> None:
    """The clearance is the exact one less the outward rounding of region edges (at most one bin)."""
    assert not result.blocked and not in_collision_set(result)
    assert math.radians(expected_deg) - BIN_RAD - 1e-9 <= result.value <= math.radians(expected_deg) + 1e-9


def test_obstacle_ahead_is_in_the_collision_set_with_minus_alpha10_times_speed():
    wall = np.array([[1.0, east, down] for east in np.linspace(-0.3, 0.3, 7) for down in (-0.2, 0.0, 0.2)])
    result = collision_heuristic(wall, velocity(0.0, 1.2))
    assert result.blocked and in_collision_set(result)
    assert result.value == pytest.approx(-9.0 * 1.2)
    assert result.heading_rad == pytest.approx(0.0)
    # |v| is the full speed, as in the paper; the heading is the horizontal one.
    assert collision_heuristic(wall, [1.2, 0.0, 0.5]).value == pytest.approx(-9.0 * 1.3)
    # A heading off the centre but inside the cone is still blocked.
    assert collision_heuristic(wall, velocity(25.0, 1.0)).blocked


def test_obstacle_behind_gives_the_angular_clearance():
    result = collision_heuristic(post(180.0, 1.0), velocity(0.0, 1.0))
    assert_clearance(result, 180.0 - cone_deg(1.0))
    assert len(result.regions) == 1


def test_a_region_across_the_seam_is_one_region_and_blocks_south():
    # Points on both sides of due south: bearings 175 and -175 deg.
    points = np.concatenate([post(175.0, 1.0), post(-175.0, 1.0), post(180.0, 1.0)])
    regions = obstacle_regions(points)
    assert len(regions) == 1
    (region,) = regions
    assert region.end_rad < region.start_rad  # it crosses +-pi
    assert region.contains(math.pi) and region.contains(-math.pi)
    expected_half_deg = 5.0 + cone_deg(1.0)
    assert math.radians(2 * expected_half_deg) <= region.width_rad <= math.radians(2 * expected_half_deg) + 2 * BIN_RAD
    for heading_deg in (180.0, -179.0, 179.0, 170.0, -170.0):
        result = heading_heuristic(regions, velocity(heading_deg, 1.0))
        assert result.blocked and result.value == pytest.approx(-9.0), heading_deg
    # atan2 gives +pi for (-1, +0) and -pi for (-1, -0): both are blocked.
    assert collision_heuristic(points, [-1.0, 0.0, 0.0]).blocked
    assert collision_heuristic(points, [-1.0, -0.0, 0.0]).blocked
    # Heading north: the clearance goes round the shorter way, 180 - 5 - cone.
    assert_clearance(collision_heuristic(points, velocity(0.0, 1.0)), 180.0 - expected_half_deg)


def test_two_regions_clearance_is_the_distance_to_the_nearer():
    points = np.concatenate([post(60.0, 1.0), post(-100.0, 1.0)])
    result = collision_heuristic(points, velocity(0.0, 1.0))
    assert len(result.regions) == 2
    assert_clearance(result, 60.0 - cone_deg(1.0))
    # The paper's max over regions would have said the far one (100 - cone): the heading is 45.5 deg
    # from hitting the near post, whatever lies behind.
    assert result.value < math.radians(100.0 - cone_deg(1.0)) - BIN_RAD
    # The other gap runs from 60 deg through south to 260 (= -100) deg; heading 160 is in its middle,
    # 100 deg from each post.
    assert_clearance(collision_heuristic(points, velocity(160.0, 1.0)), 100.0 - cone_deg(1.0))


def test_a_slow_vehicle_has_no_heading_and_is_not_in_the_collision_set():
    points = post(0.0, 0.6)
    result = collision_heuristic(points, [0.01, 0.02, 0.5])  # climbing, horizontally still
    assert result.value == math.pi and not result.blocked and result.heading_rad is None
    assert not in_collision_set(result)
    assert len(result.regions) == 1  # the obstacle is still reported
    assert collision_heuristic(points, [CONFIG.min_speed_mps, 0.0, 0.0]).blocked


def test_no_obstacle_gives_pi():
    for points in (np.zeros((0, 3)), post(0.0, 1.6), post(0.0, 1.0, down_m=0.6), post(0.0, 1.0, down_m=-0.6)):
        result = collision_heuristic(points, velocity(0.0, 1.0))
        assert result.value == math.pi and result.regions == () and not result.blocked


def test_the_cone_widens_as_an_obstacle_comes_closer():
    # 25 deg off the bearing: blocked at 0.5 m (cone 30 deg), clear at 1.4 m (cone 10.3 deg).
    assert collision_heuristic(post(0.0, 0.5), velocity(25.0, 1.0)).blocked
    assert_clearance(collision_heuristic(post(0.0, 1.4), velocity(25.0, 1.0)), 25.0 - cone_deg(1.4))
    # Within the vehicle radius, a half-circle is blocked; heading straight away is not.
    close = post(90.0, 0.2)
    assert collision_heuristic(close, velocity(5.0, 1.0)).blocked
    assert_clearance(collision_heuristic(close, velocity(-90.0, 1.0)), 90.0)


def test_heading_margin_widens_every_region():
    clear = collision_heuristic(post(0.0, 1.0), velocity(20.0, 1.0))
    assert_clearance(clear, 20.0 - cone_deg(1.0))
    margin = HeuristicConfig(heading_margin_rad=math.radians(6.0))
    assert collision_heuristic(post(0.0, 1.0), velocity(20.0, 1.0), margin).blocked


def test_surrounded_every_heading_is_blocked():
    ring = np.concatenate([post(bearing, 0.6) for bearing in range(0, 360, 15)])
    (region,) = obstacle_regions(ring)
    assert region.width_rad == pytest.approx(2.0 * math.pi)
    for heading_deg in range(-180, 180, 7):
        assert collision_heuristic(ring, velocity(heading_deg, 0.5)).value == pytest.approx(-4.5)


def test_region_edges_are_inclusive():
    region = Region(start_rad=0.2, end_rad=0.5, width_rad=0.3)
    assert region.contains(0.2) and region.contains(0.5) and region.contains(0.2 + 2.0 * math.pi)
    assert not region.contains(0.19) and not region.contains(0.51)
    assert region.clearance_rad(0.6) == pytest.approx(0.1)
    assert region.clearance_rad(0.1) == pytest.approx(0.1)
    assert in_collision_set(-0.1) and not in_collision_set(0.0)


def test_from_a_sensor_frame_cloud_of_a_vehicle_facing_east():
    # A post 1 m in front of the sensor, vehicle yawed 90 deg: the post is east. Flying east is blocked;
    # flying north clears it by 90 deg less the cone.
    scan = np.array([[1.0, 0.0, dz] for dz in (-0.3, -0.1, 0.1, 0.3)] + [[np.nan] * 3], dtype=np.float32)
    level = preprocess(Cloud(scan, capture_time_s=1.0), euler_to_quat_wxyz(0.0, 0.0, math.pi / 2), [0, 1, 0], 1.0)
    assert collision_heuristic(level.points, [0.0, 1.0, 0.0]).blocked
    assert_clearance(collision_heuristic(level.points, [1.0, 0.0, 0.0]), 90.0 - cone_deg(1.0))


@settings(max_examples=60, deadline=None)
@given(
    rows=st.lists(st.tuples(*[st.floats(-2.0, 2.0, width=32) for _ in range(3)]), min_size=1, max_size=60),
    seed=st.integers(0, 2**32 - 1),
    heading_rad=st.floats(-math.pi, math.pi),
)
def test_heuristic_depends_on_the_set_of_points_only(rows, seed, heading_rad):
    rng = np.random.default_rng(seed)
    points = np.array(rows, dtype=np.float32)
    shuffled = np.concatenate([points, points[rng.integers(0, len(points), size=len(points))]])
    shuffled = shuffled[rng.permutation(len(shuffled))]
    v = [math.cos(heading_rad), math.sin(heading_rad), 0.0]
    first, second = collision_heuristic(points, v), collision_heuristic(shuffled, v)
    assert first == second
    # Either blocked at -alpha_10 |v|, or a clearance on the circle.
    if first.blocked:
        assert first.value == pytest.approx(-9.0)
    else:
        assert 0.0 <= first.value <= math.pi
    for region in first.regions:
        assert -math.pi <= region.start_rad < math.pi and -math.pi < region.end_rad <= math.pi + 1e-9


@settings(max_examples=60, deadline=None)
@given(
    rows=st.lists(st.tuples(*[st.floats(-1.6, 1.6) for _ in range(2)]), min_size=1, max_size=40),
    margin_deg=st.sampled_from([0.0, 3.0]),
)
def test_regions_match_the_bins_a_cone_touches_by_brute_force(rows, margin_deg):
    config = HeuristicConfig(heading_margin_rad=math.radians(margin_deg))
    points = np.array([[north, east, 0.0] for north, east in rows])
    regions = obstacle_regions(points, config)
    blocked_bins, ambiguous_bins = set(), set()
    for north, east in rows:
        distance_m = math.hypot(north, east)
        if not (1e-3 <= distance_m <= config.trigger_range_m):
            continue
        bearing = math.atan2(east, north)
        half = math.asin(min(1.0, config.vehicle_radius_m / distance_m)) + config.heading_margin_rad
        for j in range(config.n_azimuth_bins):
            centre = -math.pi + (j + 0.5) * BIN_RAD
            offset = abs((centre - bearing + math.pi) % (2 * math.pi) - math.pi)
            if offset <= half + BIN_RAD / 2:
                blocked_bins.add(j)
            if abs(offset - (half + BIN_RAD / 2)) < 1e-7:
                ambiguous_bins.add(j)  # the cone's edge is on the bin's edge: either answer is rounding
    # A bin is blocked exactly when its centre lies in a region.
    for j in set(range(config.n_azimuth_bins)) - ambiguous_bins:
        centre = -math.pi + (j + 0.5) * BIN_RAD
        assert any(region.contains(centre) for region in regions) == (j in blocked_bins), j


@settings(max_examples=80, deadline=None)
@given(
    rows=st.lists(st.tuples(*[st.floats(-2.5, 2.5) for _ in range(3)]), min_size=0, max_size=50),
    offsets=st.lists(st.tuples(*[st.floats(-0.8, 0.8) for _ in range(3)]), min_size=1, max_size=12),
    headings=st.lists(st.floats(-4.0, 4.0), min_size=12, max_size=12),
    speed=st.sampled_from([0.0, 0.03, 0.7, 1.5]),
)
def test_blocked_along_is_the_heuristic_of_each_moved_state(rows, offsets, headings, speed):
    """The look-ahead's batched S_col test gives, for every hypothetical state, what the heuristic says
    of the cloud seen from there (points are moved by minus the offset; the obstacles stay put)."""
    points = np.array(rows, dtype=float).reshape(-1, 3)
    offsets = np.array(offsets)
    velocities = np.array([velocity(math.degrees(h), speed) for h in headings[: len(offsets)]])
    batched = blocked_along(points, offsets, velocities)
    one_by_one = [collision_heuristic(points - o, v).blocked for o, v in zip(offsets, velocities, strict=True)]
    assert batched.tolist() == one_by_one


def test_blocked_along_a_path_into_a_post():
    """Flying north at 1 m/s towards a post 2.5 m ahead: out of the trigger range at first, in S_col
    once the post is within 1.5 m."""
    points = post(0.0, 2.5)
    offsets = np.array([[0.2 * k, 0.0, 0.0] for k in range(10)])
    blocked = blocked_along(points, offsets, np.tile(velocity(0.0, 1.0), (10, 1)))
    assert blocked.tolist() == [0.2 * k >= 1.0 - 1e-9 for k in range(10)]
    with pytest.raises(ValueError):
        blocked_along(points, offsets, np.full((10, 3), np.nan))


def test_non_finite_points_and_the_array_layout_change_nothing():
    rng = np.random.default_rng(4)
    points = rng.uniform(-2.0, 2.0, (400, 3))
    with_nan = np.concatenate([points, np.full((3, 3), np.nan), [[np.inf, 0.0, 0.0]]])[rng.permutation(404)]
    offsets = np.cumsum(np.full((8, 3), [0.1, 0.05, 0.0]), axis=0)
    velocities = np.tile(velocity(30.0, 1.0), (8, 1))
    expected = blocked_along(points, offsets, velocities).tolist()
    for layout in (with_nan, np.asfortranarray(with_nan), np.repeat(with_nan, 2, axis=0)[::2]):
        assert obstacle_regions(layout) == obstacle_regions(points)
        assert blocked_along(layout, offsets, velocities).tolist() == expected


# ---- the 3D form (issue 21) ---------------------------------------------------------------------------------

CONFIG_3D = HeuristicConfig(form="3d")


def beam(ahead_m: float, height_m: float = 0.0, thickness_m: float = 0.3) -> np.ndarray:
    """A bar across the way north (east from -3 to +3 m), ahead_m ahead, centred height_m above the vehicle."""
    east, up = np.meshgrid(np.arange(-3.0, 3.001, 0.05), np.arange(-thickness_m / 2, thickness_m / 2 + 1e-9, 0.05))
    return np.column_stack([np.full(east.size, ahead_m), east.ravel(), -(height_m + up.ravel())])


def test_a_beam_at_flight_altitude_blocks_flying_level_into_it_and_not_over_or_under_in_3d():
    """The planar form blocks every heading towards a beam, over and under included; the 3D form blocks
    only the directions that meet it, and scores the way over and the way under by their angle clear."""
    points = beam(1.0)
    level, climb, dive = np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, -1.0]), np.array([1.0, 0.0, 1.0])
    assert collision_heuristic(points, level, CONFIG_3D).blocked
    assert collision_heuristic(points, level, CONFIG_3D).value == pytest.approx(-9.0)
    for direction in (climb, dive):
        assert collision_heuristic(points, direction, CONFIG).blocked  # planar: the beam is a wall
        result = collision_heuristic(points, direction, CONFIG_3D)
        assert not result.blocked and 0.0 < result.value < math.pi / 4
    # the cone is the planar form's, on the sphere: the top edge (0.15 m up, 1 m ahead) is 8.5 deg up and
    # blocks within asin(0.25 / 1.011) = 14.3 deg of it, so up to 22.8 deg (0.398 rad)
    for elevation_rad, blocked in ((0.37, True), (0.42, False)):
        direction = np.array([math.cos(elevation_rad), 0.0, -math.sin(elevation_rad)])
        assert collision_heuristic(points, direction, CONFIG_3D).blocked == blocked


def test_a_ceiling_above_blocks_only_climbing_into_it_in_3d():
    """A ceiling 0.4 m above (a slab 3 x 3 m): inside the planar band, so the planar form blocks flying
    level under it; the 3D form does not, but does block climbing into it."""
    north, east = np.meshgrid(np.arange(-1.5, 1.501, 0.05), np.arange(-1.5, 1.501, 0.05))
    ceiling = np.column_stack([north.ravel(), east.ravel(), np.full(north.size, -0.4)])
    level = np.array([1.0, 0.0, 0.0])
    assert collision_heuristic(ceiling, level, CONFIG).blocked
    assert not collision_heuristic(ceiling, level, CONFIG_3D).blocked
    assert collision_heuristic(ceiling, np.array([0.2, 0.0, -1.0]), CONFIG_3D).blocked


def test_a_post_flown_past_level_scores_as_in_the_planar_form():
    """For an upright obstacle flown past level, the 3D clearance is the planar one (less the planar
    form's outward rounding to its 2 deg bins)."""
    points = post(0.0, 1.2)
    for heading_deg in (20.0, 35.0, 60.0, 120.0):
        v = velocity(heading_deg, 1.0)
        planar, spatial = collision_heuristic(points, v, CONFIG), collision_heuristic(points, v, CONFIG_3D)
        assert not planar.blocked and not spatial.blocked
        assert planar.value <= spatial.value <= planar.value + 2 * BIN_RAD + 1e-6


def test_the_3d_form_is_pi_with_nothing_in_reach_and_for_a_slow_vehicle():
    assert collision_heuristic(np.zeros((0, 3)), np.array([1.0, 0.0, 0.0]), CONFIG_3D).value == math.pi
    assert collision_heuristic(beam(2.0), np.array([1.0, 0.0, 0.0]), CONFIG_3D).value == math.pi  # 2 m: out of reach
    slow = collision_heuristic(beam(0.5), np.array([0.01, 0.0, 0.01]), CONFIG_3D)
    assert not slow.blocked and slow.value == math.pi and slow.heading_rad is None
    with pytest.raises(ValueError):
        HeuristicConfig(form="spherical")


@settings(max_examples=80, deadline=None)
@given(
    rows=st.lists(st.tuples(*[st.floats(-2.5, 2.5) for _ in range(3)]), min_size=0, max_size=50),
    offsets=st.lists(st.tuples(*[st.floats(-0.8, 0.8) for _ in range(3)]), min_size=1, max_size=12),
    directions=st.lists(st.tuples(*[st.floats(-1.0, 1.0) for _ in range(3)]), min_size=12, max_size=12),
    speed=st.sampled_from([0.0, 0.03, 0.7, 1.5]),
)
def test_blocked_along_in_3d_is_the_heuristic_of_each_moved_state(rows, offsets, directions, speed):
    """The look-ahead's compiled 3D test gives, for every moved state, what the 3D heuristic says of the
    cloud seen from there."""
    points = np.array(rows, dtype=float).reshape(-1, 3)
    offsets = np.array(offsets)
    velocities = []
    for d in directions[: len(offsets)]:
        d = np.array(d)
        norm = np.linalg.norm(d)
        velocities.append(speed * d / norm if norm > 1e-3 else np.array([speed, 0.0, 0.0]))
    velocities = np.array(velocities)
    batched = blocked_along(points, offsets, velocities, CONFIG_3D)
    one_by_one = [
        collision_heuristic(points - o, v, CONFIG_3D).blocked for o, v in zip(offsets, velocities, strict=True)
    ]
    assert batched.tolist() == one_by_one


def test_the_3d_form_depends_on_the_set_of_points_only():
    rng = np.random.default_rng(9)
    points = rng.uniform(-2.0, 2.0, (300, 3))
    v = np.array([0.8, -0.3, 0.2])
    expected = collision_heuristic(points, v, CONFIG_3D)
    shuffled = np.concatenate([points, points[:40], np.full((2, 3), np.nan)])[rng.permutation(342)]
    again = collision_heuristic(shuffled, v, CONFIG_3D)
    assert (again.value, again.blocked) == (expected.value, expected.blocked)
