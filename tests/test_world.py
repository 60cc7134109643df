"""The world model: distances, clearances and rays against analytic values for every obstacle kind, and
moving obstacles where their velocity has carried them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flight.mission import COLLISION_CLEARANCE_M, parse_mission
from perception.frames import yaw_matrix_ned
from sitl.world import World
from tests.conftest import mission_text

# Tessellated round surfaces are inscribed in the true ones: allow their (sub-millimetre) sag.
ROUND_TOL_M = 2e-3
rng = np.random.default_rng(7)


def world_of(obstacles: str) -> World:
    return World.from_mission(parse_mission(mission_text(obstacles)))


def analytic_box(q, center, size, yaw):
    local = (q - center) @ yaw_matrix_ned(yaw)  # world -> box frame (R^T q)
    half = np.asarray(size) / 2
    d = np.abs(local) - half
    outside = np.linalg.norm(np.maximum(d, 0.0), axis=1)
    inside = np.minimum(np.max(d, axis=1), 0.0)
    return outside + inside


def analytic_cylinder(q, center, r, h):
    rel = q - center
    dr = np.hypot(rel[:, 0], rel[:, 1]) - r
    dz = np.abs(rel[:, 2]) - h / 2
    outside = np.hypot(np.maximum(dr, 0), np.maximum(dz, 0))
    return outside + np.minimum(np.maximum(dr, dz), 0.0)


def analytic_hoop(q, center, ring_r, tube_r, yaw):
    local = (q - center) @ yaw_matrix_ned(yaw)
    axial = local[:, 0]
    radial = np.hypot(local[:, 1], local[:, 2])
    return np.hypot(radial - ring_r, axial) - tube_r


def random_points(center, spread, n=400):
    return np.asarray(center) + rng.uniform(-spread, spread, size=(n, 3))


def test_box_distances_match_analytic_inside_and_out():
    center, size, yaw = np.array([6.0, 1.0, -2.5]), [1.5, 1.6, 5.0], 0.3
    world = world_of(f"[{{kind: box, center: {center.tolist()}, size: {size}, yaw_rad: {yaw}}}]")
    q = random_points(center, 3.0)
    np.testing.assert_allclose(world.clearance(q), analytic_box(q, center, size, yaw), atol=1e-5)
    # By hand: 1 m outside the face along the box's own x axis, and at its centre.
    x_axis = yaw_matrix_ned(yaw)[:, 0]
    assert world.clearance(center + x_axis * (0.75 + 1.0)) == pytest.approx(1.0, abs=1e-5)
    assert world.clearance(center) == pytest.approx(-0.75, abs=1e-5)


def test_cylinder_distances_match_analytic():
    center, r, h = np.array([9.0, -1.0, -2.5]), 0.665, 5.0
    world = world_of(f"[{{kind: cylinder, center: {center.tolist()}, radius_m: {r}, height_m: {h}}}]")
    q = random_points(center, 3.2)
    np.testing.assert_allclose(world.clearance(q), analytic_cylinder(q, center, r, h), atol=ROUND_TOL_M)
    assert world.clearance(np.array([9.0, 1.0, -2.0])) == pytest.approx(2.0 - r, abs=ROUND_TOL_M)
    assert world.clearance(np.array([9.0, -1.0, -6.0])) == pytest.approx(1.0, abs=1e-5)  # above the top


def test_sphere_distances_match_analytic():
    center, r = np.array([12.0, 0.0, -2.0]), 0.5
    world = world_of(f"[{{kind: sphere, center: {center.tolist()}, radius_m: {r}}}]")
    q = random_points(center, 2.0)
    np.testing.assert_allclose(world.clearance(q), np.linalg.norm(q - center, axis=1) - r, atol=ROUND_TOL_M)


@pytest.mark.parametrize("yaw", [0.0, 0.7, -math.pi / 2])
def test_hoop_distances_match_analytic(yaw):
    center, ring_r, tube_r = np.array([14.0, 0.0, -2.0]), 0.8, 0.08
    world = world_of(
        f"[{{kind: hoop, center: {center.tolist()}, radius_m: {ring_r}, tube_m: {tube_r}, yaw_rad: {yaw}}}]"
    )
    q = random_points(center, 1.5)
    np.testing.assert_allclose(world.clearance(q), analytic_hoop(q, center, ring_r, tube_r, yaw), atol=ROUND_TOL_M)
    # The middle of the hoop is ring - tube from the tube; flying through it is clear of a collision.
    assert world.clearance(center) == pytest.approx(ring_r - tube_r, abs=ROUND_TOL_M)
    assert not world.collides(center)
    # Rays along the axis go through the hole; across the ring they hit the tube.
    axis = yaw_matrix_ned(yaw)[:, 0]
    across = yaw_matrix_ned(yaw)[:, 1]
    start = center - 3.0 * axis
    assert world.cast_rays(start, axis[None, :], ground=False)[0] == math.inf
    hit = world.cast_rays(center, across[None, :], ground=False)[0]
    assert hit == pytest.approx(ring_r - tube_r, abs=ROUND_TOL_M)


def test_collision_threshold_is_a_quarter_metre():
    world = world_of("[{kind: box, center: [5, 0, -2], size: [2, 2, 2]}]")
    q = np.array([[5, 1.24, -2], [5, 1.26, -2], [5, 0, -2]])
    np.testing.assert_array_equal(world.collides(q), [True, False, True])
    assert COLLISION_CLEARANCE_M == 0.25


def test_moving_obstacle_is_where_its_velocity_carried_it():
    world = world_of("[{kind: box, center: [4, 0, -2], size: [0.8, 0.8, 2.5], velocity_mps: [-0.1, 0.2, 0]}]")
    for t in (0.0, 3.0, 12.5):
        c = np.array([4.0 - 0.1 * t, 0.2 * t, -2.0])
        q = random_points(c, 2.0, 100)
        np.testing.assert_allclose(world.clearance(q, t), analytic_box(q, c, [0.8, 0.8, 2.5], 0.0), atol=1e-5)
        ray = world.cast_rays(c - [3.0, 0, 0], np.array([[1.0, 0, 0]]), t, ground=False)[0]
        assert ray == pytest.approx(2.6, abs=1e-5)
    # Per-point times: one query, each point at its own time (a flown trajectory).
    times = np.array([0.0, 10.0])
    q = np.array([[4.0, 0.0, -2.0], [4.0, 0.0, -2.0]])
    d = world.clearance(q, times)
    assert d[0] == pytest.approx(-0.4, abs=1e-5) and d[1] == pytest.approx(math.hypot(1.0 - 0.4, 2.0 - 0.4), abs=1e-5)
    np.testing.assert_allclose(world.meshes_at(10.0)[0][1].mean(axis=0), [3.0, 2.0, -2.0], atol=1e-9)


def test_static_and_moving_obstacles_together():
    world = world_of(
        "[{kind: sphere, center: [0, 5, -2], radius_m: 1}, {kind: sphere, center: [0, -5, -2], radius_m: 1,"
        " velocity_mps: [0, 1, 0]}]"
    )
    assert world.clearance(np.array([0.0, 0.0, -2.0]), 0.0) == pytest.approx(4.0, abs=ROUND_TOL_M)
    assert world.clearance(np.array([0.0, 0.0, -2.0]), 3.0) == pytest.approx(1.0, abs=ROUND_TOL_M)


def test_ground_is_seen_by_rays_but_is_no_obstacle():
    world = world_of("[{kind: cylinder, center: [3, 0, -2.5], radius_m: 0.5, height_m: 5}]")
    origin = np.array([0.0, 0.0, -2.0])
    down_slant = np.array(
        [[0.0, 0.0, 1.0], [0.0, math.sqrt(0.5), math.sqrt(0.5)], [0.0, 1.0, 0.0], [1.0, 0, 0], [0.0, 0.0, -1.0]]
    )
    hits = world.cast_rays(origin, down_slant)
    np.testing.assert_allclose(hits[:2], [2.0, 2.0 * math.sqrt(2)], atol=1e-9)
    assert hits[2] == math.inf and hits[4] == math.inf  # level and up: nothing there
    assert hits[3] == pytest.approx(2.5, abs=1e-5)
    assert world.clearance(np.array([0.0, 0.0, -0.1])) > 2.0  # near the ground is not a collision
    assert world.height_above_ground(origin) == 2.0


def test_empty_world():
    world = world_of("[]")
    assert not world.has_obstacles
    assert world.clearance(np.array([1.0, 2.0, -3.0])) == math.inf
    assert world.cast_rays(np.zeros(3) - [0, 0, 1], np.array([[0, 0, 1.0]]))[0] == pytest.approx(1.0)


def test_max_range_leaves_every_hit_within_it():
    world = world_of(
        "[{kind: box, center: [3, 0, -2], size: [1, 1, 4]}, {kind: sphere, center: [0, -12, -2], radius_m: 1,"
        " velocity_mps: [0, 1, 0]}]"
    )
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for origin, t in (([0.0, 0.0, -2.0], 0.0), ([0.0, 0.0, -2.0], 9.0), ([-9.0, 0.0, -1.0], 0.0)):
        origin = np.array(origin)
        exact = world.cast_rays(origin, d, t)
        for max_range in (1.0, 4.0, 20.0):
            ranged = world.cast_rays(origin, d, t, max_range_m=max_range)
            near = exact <= max_range
            np.testing.assert_array_equal(ranged[near], exact[near])
            assert np.all(ranged[~near] > max_range)  # farther, or inf where a far obstacle was not cast
    # From x = -9 the box is 11.5 m away: out of a 4 m range it is not cast, but the ground still is.
    ranged = world.cast_rays(np.array([-9.0, 0, -1]), np.array([[1.0, 0, 0], [0, 0, 1.0]]), max_range_m=4.0)
    assert ranged[0] == math.inf and ranged[1] == pytest.approx(1.0)
