"""Metrics on hand-made trajectories equal hand-computed values."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from flight.mission import parse_mission
from sitl.harness.metrics import METRIC_KEYS, RUN_KEYS, compute_metrics, count_switches
from tests.conftest import mission_text

# A 10 m line north at 2 m, a cylinder of radius 0.5 whose axis stands 2 m east of its middle.
MISSION = parse_mission(mission_text("[{kind: cylinder, center: [5, 2, -2.5], radius_m: 0.5, height_m: 5}]"))


def flight(points, times):
    return np.asarray(times, dtype=float), np.asarray(points, dtype=float)


def test_detour_around_the_cylinder():
    t, p = flight([[0, 0, -2], [5, 1, -2], [10, 0, -2]], [0, 5, 10])
    m = compute_metrics(
        MISSION, t, p, policy=["trt", "cva", "cva", "trt"], step_ms=[1, 2, 3, 4, 100], agent="dual", seed=3
    )
    assert m.success and not m.collided
    assert m.L_traj_m == pytest.approx(2 * math.sqrt(26))
    assert m.T_exec_s == 10.0
    assert m.M_dev_m == pytest.approx(1.0)
    assert m.min_clearance_m == pytest.approx(0.5, abs=2e-3)  # (5, 1) is 1 m from the axis
    assert m.switches == 2
    assert m.step_ms_p50 == 3.0 and m.step_ms_p99 == pytest.approx(4 + 0.96 * 96)
    assert (m.mission, m.agent, m.seed) == ("test", "dual", 3)


def test_collision_is_not_a_success():
    t, p = flight([[0, 0, -2], [5, 1.6, -2], [10, 0, -2]], [0, 5, 10])
    m = compute_metrics(MISSION, t, p)
    assert m.collided and not m.success
    assert m.min_clearance_m == pytest.approx(-0.1, abs=2e-3)  # 0.4 m from the axis: inside


def test_crash_reported_by_the_simulator_counts():
    t, p = flight([[0, 0, -2], [10, 0, -2]], [0, 10])
    assert not compute_metrics(MISSION, t, p, crashed=True).success


def test_late_arrival_is_a_timeout():
    t, p = flight([[0, 0, -2], [10, 0, -2]], [0, 150])  # timeout_s is 120
    m = compute_metrics(MISSION, t, p)
    assert not m.success and not m.collided
    assert m.T_exec_s == 150.0


def test_never_reaching_the_goal_measures_to_the_end():
    t, p = flight([[0, 0, -2], [4, 0, -2], [7, -1, -2]], [0, 4, 8])
    m = compute_metrics(MISSION, t, p)
    assert not m.success
    assert m.L_traj_m == pytest.approx(4 + math.sqrt(10))
    assert m.T_exec_s == 8.0
    assert m.M_dev_m == pytest.approx(1.0)


def test_window_runs_from_the_start_point_to_the_goal():
    # Climb from home (t < 5), then fly; after the goal, hover off to the side (ignored).
    t, p = flight(
        [[0, 0, 0], [0, 0, -1], [0, 0, -2], [5, 0, -2], [9.8, 0, -2], [10, 3, -2]],
        [0, 2.5, 5, 10, 14.8, 20],
    )
    m = compute_metrics(MISSION, t, p, start_time_s=5.0)
    assert m.success
    assert m.L_traj_m == pytest.approx(9.8)
    assert m.T_exec_s == pytest.approx(9.8)
    assert m.M_dev_m == pytest.approx(0.0)  # the climb and the hover after the goal are not deviations


def test_collision_while_climbing_counts():
    mission = parse_mission(mission_text("[{kind: box, center: [0, 0, -0.5], size: [1, 1, 1]}]"))
    t, p = flight([[0, 0, -0.8], [0, 0, -2], [10, 0, -2]], [0, 2, 12])
    m = compute_metrics(mission, t, p, start_time_s=2.0)
    assert m.collided and not m.success


def test_moving_obstacle_is_checked_at_each_sample_time():
    mission = parse_mission(
        mission_text("[{kind: box, center: [5, 3, -2], size: [1, 1, 1], velocity_mps: [0, -0.5, 0]}]")
    )
    t, p = flight([[0, 0, -2], [5, 0, -2], [10, 0, -2]], [0, 6, 12])  # at t = 6 the box is at (5, 0)
    assert compute_metrics(mission, t, p).collided
    t2, p2 = flight([[0, 0, -2], [5, 0, -2], [10, 0, -2]], [0, 1, 2])  # at t = 1 it is 2.5 m away
    m = compute_metrics(mission, t2, p2)
    assert not m.collided and m.min_clearance_m == pytest.approx(2.0, abs=1e-5)


def test_json_has_exactly_the_design_keys():
    empty = parse_mission(mission_text("[]"))
    t, p = flight([[0, 0, -2], [10, 0, -2]], [0, 10])
    m = compute_metrics(empty, t, p, agent="apf", seed=1)
    data = json.loads(m.to_json())
    assert tuple(data) == RUN_KEYS and set(METRIC_KEYS) < set(data)
    assert data["min_clearance_m"] is None and data["step_ms_p50"] is None  # no obstacles, no timed steps
    assert data["agent"] == "apf" and data["success"] is True


def test_count_switches():
    assert count_switches([]) == 0
    assert count_switches(["trt"] * 5) == 0
    assert count_switches(["trt", "cva", "trt", "trt", "cva"]) == 3
    assert count_switches(["trt", "hold", "trt", "hold", "cva"]) == 1  # holds hand nothing over


def test_bad_trajectories_are_refused():
    with pytest.raises(ValueError, match="non-decreasing"):
        compute_metrics(MISSION, np.array([1.0, 0.0]), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="finite"):
        compute_metrics(MISSION, np.array([0.0, 1.0]), np.array([[0, 0, -2], [np.nan, 0, -2]]))
    with pytest.raises(ValueError, match="K >= 1"):
        compute_metrics(MISSION, np.zeros(0), np.zeros((0, 3)))
