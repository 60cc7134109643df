"""The tracker of moving clusters (policies.tracks) and the guard's use of it (policies.guard)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from policies.guard import GuardConfig, GuardMemory, guard_command
from policies.tracks import Tracker, TrackerConfig, cluster

CFG = TrackerConfig()
ALTITUDE = np.array([0.0, 0.0, -2.0])  # the vehicle 2 m above the ground plane


def box_points(center_ne, half_m=0.4, step_m=0.08) -> np.ndarray:
    """The outline of an upright box (the four faces, three rows), world NED."""
    edge = np.arange(-half_m, half_m + 1e-9, step_m)
    faces = [
        np.column_stack([np.full_like(edge, -half_m), edge]),
        np.column_stack([np.full_like(edge, half_m), edge]),
        np.column_stack([edge, np.full_like(edge, -half_m)]),
        np.column_stack([edge, np.full_like(edge, half_m)]),
    ]
    ring = np.concatenate(faces) + np.asarray(center_ne, dtype=float)
    return np.concatenate([np.column_stack([ring, np.full(len(ring), z)]) for z in (-2.3, -2.0, -1.7)])


def test_clusters_are_separate_obstacles_and_the_ground_and_nan_are_left_out():
    near = box_points([1.5, 0.0])
    far = box_points([-2.0, 2.0])
    ground = np.column_stack([np.linspace(-3, 3, 50), np.zeros(50), np.zeros(50)])  # z = 0: the ground
    nan = np.array([[np.nan, 0.0, -2.0], [1.0, np.inf, -2.0]])
    cloud = np.concatenate([near, far, ground, nan]) - ALTITUDE
    labels, stats = cluster(cloud.astype(np.float32), 2.0, CFG)
    assert len(stats) == 2
    assert set(labels[: len(near)]) == {labels[0]} and set(labels[len(near) : len(near) + len(far)]) == {
        labels[len(near)]
    }
    assert labels[0] != labels[len(near)]
    assert np.all(labels[len(near) + len(far) :] == -1)  # ground and non-finite points: not clustered
    assert stats[:, 0].sum() == len(near) + len(far)


def test_a_box_crossing_at_035_mps_is_tracked_with_its_velocity():
    tracker = Tracker(CFG)
    for k in range(12):
        t = 0.1 * k
        points = box_points([2.5, -1.0 + 0.35 * t])
        tracker.update(points - ALTITUDE, ALTITUDE, t)
    moving = tracker.moving()
    assert len(moving) == 1
    np.testing.assert_allclose(moving[0].velocity_ned, [0.0, 0.35, 0.0], atol=0.02)


def test_static_boxes_seen_from_a_vehicle_flying_past_do_not_move():
    tracker = Tracker(CFG)
    rng = np.random.default_rng(0)
    for k in range(30):
        t = 0.1 * k
        position = ALTITUDE + np.array([1.0 * t, 0.0, 0.0])
        points = np.concatenate([box_points([1.5, 1.0]), box_points([2.5, -1.2])])
        # The LiDAR sees only the faces towards it: keep the points nearer than each box's centre.
        seen = []
        for c in ([1.5, 1.0], [2.5, -1.2]):
            p = box_points(c)
            toward = np.linalg.norm(p[:, :2] - position[:2], axis=1) <= np.linalg.norm(np.array(c) - position[:2])
            seen.append(p[toward])
        points = np.concatenate(seen) + rng.normal(0.0, 0.01, (sum(len(s) for s in seen), 3))
        tracker.update(points - position, position, t, np.array([1.0, 0.0, 0.0]))
        assert tracker.moving() == []


def test_tracks_are_bounded_and_unseen_ones_end():
    config = dataclasses.replace(CFG, max_tracks=3)
    tracker = Tracker(config)
    posts = np.concatenate([box_points([x, y], half_m=0.1) for x in (-3.0, 0.0, 3.0) for y in (-3.0, 3.0)])
    tracker.update(posts - ALTITUDE, ALTITUDE, 0.0)
    assert len(tracker.tracks) == 3
    for k in range(1, config.max_misses + 2):
        tracker.update(np.zeros((0, 3)), ALTITUDE, 0.1 * k)
    assert tracker.tracks == []


def test_the_guard_stops_short_of_where_a_crossing_box_will_be():
    # The vehicle flies north at 1 m/s; a box 1.3 m ahead crosses from the west at 0.35 m/s, its east
    # face now 0.5 m west of the path: where it is, the path is free; where it will be, it is not.
    config = GuardConfig()
    memory, static = GuardMemory(config), GuardMemory(dataclasses.replace(config, tracks=None))
    velocity = np.array([1.0, 0.0, 0.0])
    command = velocity.copy()
    for k in range(8):
        t = 0.1 * k
        position = ALTITUDE + velocity * t
        level = box_points([2.0, -0.9 + 0.35 * (t - 0.7)]) - position  # 1.3 m ahead at the end
        for m in (memory, static):
            m.hidden(k, level, position, t, velocity)
    hidden = np.concatenate([memory.hidden(7, level, position), memory.moving_points(t, position, velocity)])
    out, changed = guard_command(command, velocity, level, config, hidden)
    assert changed and out[0] < 0.9
    still = static.moving_points(t, position, velocity)
    assert still.shape == (0, 3)
    out, changed = guard_command(command, velocity, level, config, static.hidden(7, level, position))
    assert not changed and np.array_equal(out, command)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_clustering_is_the_same_for_either_precision_and_any_point_order(dtype):
    cloud = (np.concatenate([box_points([1.5, 0.0]), box_points([-1.0, 1.5])]) - ALTITUDE).astype(dtype)
    labels, stats = cluster(cloud, 2.0, CFG)
    order = np.random.default_rng(1).permutation(len(cloud))
    labels2, stats2 = cluster(cloud[order], 2.0, CFG)
    sizes = sorted(np.bincount(labels).tolist())
    assert sorted(np.bincount(labels2).tolist()) == sizes
    np.testing.assert_allclose(np.sort(stats[:, 0]), np.sort(stats2[:, 0]))
