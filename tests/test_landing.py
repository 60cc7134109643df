"""The landing check (flight.landing): what stands under the goal, from the clouds seen on the way in."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flight.landing import LandingConfig, LandingMap, PoseHistory
from flight.log.reader import read_events
from policies.observations import ObservationConfig
from tests.conftest import DUALTRACK, REPO
from tests.policy_standins import standin_policies

LANDING_DIR = REPO / "tests" / "data" / "landing"

GOAL = np.array([10.0, 0.0, -2.0])


def grid(x0, x1, y0, y1, z, step=0.08):
    x, y = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step))
    return np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)])


def box(cx, cy, half, top_z):
    """A box on the ground: its top and its four sides, as the LiDAR would return them (NED, z up is -)."""
    top = grid(cx - half, cx + half, cy - half, cy + half, top_z)
    zs = np.arange(top_z, 0.0, 0.08)
    sides = []
    for z in zs:
        side = np.arange(-half, half, 0.08)
        sides += [
            np.column_stack([cx + side, np.full_like(side, cy + s * half), np.full_like(side, z)]) for s in (-1, 1)
        ]
        sides += [
            np.column_stack([np.full_like(side, cx + s * half), cy + side, np.full_like(side, z)]) for s in (-1, 1)
        ]
    return np.vstack([top, *sides])


def seen_from(world_points: np.ndarray, position: np.ndarray) -> np.ndarray:
    """The same points in the level frame of a vehicle at position (what LandingMap.add takes)."""
    return world_points - position


def add_scans(m: LandingMap, world_points: np.ndarray, position: np.ndarray, scans: int = 2) -> None:
    """The world seen by `scans` scans from position (an obstacle counts once min_hits scans saw it)."""
    for _ in range(scans):
        m.add(seen_from(world_points, position), position)


def ground_around(exclude_box=None):
    g = grid(GOAL[0] - 3.5, GOAL[0] + 3.5, GOAL[1] - 3.5, GOAL[1] + 3.5, 0.0)
    if exclude_box is not None:
        cx, cy, half = exclude_box
        g = g[~((np.abs(g[:, 0] - cx) < half) & (np.abs(g[:, 1] - cy) < half))]
    return g


def test_a_clear_goal_lands_on_the_goal():
    m = LandingMap(GOAL, ground_z_m=0.0)
    vehicle = np.array([7.0, 0.0, -2.0])
    m.add(seen_from(ground_around(), vehicle), vehicle)
    choice = m.choose(GOAL[2])
    assert choice.blocking_voxels == 0 and np.array_equal(choice.spot_ned, GOAL)


def test_a_box_under_the_goal_moves_the_landing_to_seen_clear_ground_beside_it():
    m = LandingMap(GOAL, ground_z_m=0.0)
    vehicle = np.array([7.0, 0.0, -2.0])
    world = np.vstack([ground_around(exclude_box=(GOAL[0], GOAL[1], 0.5)), box(GOAL[0], GOAL[1], 0.5, -1.0)])
    add_scans(m, world, vehicle)
    choice = m.choose(GOAL[2])
    assert choice.blocking_voxels > 0 and choice.spot_ned is not None
    spot = choice.spot_ned
    # Clear of the box's edge by the column's radius, at the goal's altitude, as near as the rings allow.
    assert np.max(np.abs(spot[:2] - GOAL[:2])) >= 0.5 + LandingConfig().clear_radius_m - 1e-9
    assert spot[2] == GOAL[2]
    assert np.linalg.norm(spot[:2] - GOAL[:2]) <= 1.25 + 1e-9
    assert "beside" in choice.reason


def test_ground_never_seen_is_not_taken_for_clear_ground():
    # Only the box was seen (e.g. the ground beyond the sensor's reach): nowhere to land.
    m = LandingMap(GOAL, ground_z_m=0.0)
    vehicle = np.array([9.0, 0.0, -2.0])
    add_scans(m, box(GOAL[0], GOAL[1], 0.5, -1.0), vehicle)
    choice = m.choose(GOAL[2])
    assert choice.spot_ned is None and choice.blocking_voxels > 0
    assert "no clear, seen spot" in choice.reason


def test_a_wall_at_the_flying_altitude_rules_out_spots_behind_it():
    # Boxes under the goal and all around it but on one side, and a wall at the vehicle's altitude
    # south of the goal: the only spots left are north.
    m = LandingMap(GOAL, ground_z_m=0.0)
    vehicle = np.array([7.0, 0.0, -2.0])
    wall = np.vstack([grid(GOAL[0] - 0.9, GOAL[0] - 0.8, -3.0, 3.0, z) for z in np.arange(-2.5, 0.0, 0.1)])
    world = np.vstack([ground_around(exclude_box=(GOAL[0], GOAL[1], 0.5)), box(GOAL[0], GOAL[1], 0.5, -1.0), wall])
    add_scans(m, world, vehicle)
    spot = m.choose(GOAL[2]).spot_ned
    assert spot is not None and spot[0] > GOAL[0]


def test_one_scan_with_a_tilted_ground_does_not_refuse_a_clear_goal():
    # A scan placed with an attitude 8 deg off (seen in a loaded CI run over Ouster packets): its ground,
    # 3 m out, stands 0.3-0.5 m high in the goal's column. Alone it blocks nothing; a second such scan,
    # like any obstacle seen twice, does.
    m = LandingMap(GOAL, ground_z_m=0.0)
    vehicle = np.array([7.0, 0.0, -2.0])
    add_scans(m, ground_around(), vehicle, scans=5)
    ground = ground_around()
    tilted = ground.copy()
    tilted[:, 2] -= np.tan(np.radians(8.0)) * (ground[:, 0] - vehicle[0]).clip(0.0)  # rises away from the vehicle
    assert np.any((np.abs(tilted[:, 0] - GOAL[0]) < 0.3) & (tilted[:, 2] < -LandingConfig().ground_band_m))
    m.add(seen_from(tilted, vehicle), vehicle)
    choice = m.choose(GOAL[2])
    assert choice.blocking_voxels == 0 and np.array_equal(choice.spot_ned, GOAL)
    m.add(seen_from(tilted, vehicle), vehicle)
    assert m.choose(GOAL[2]).blocking_voxels > 0


def test_the_pose_history_interpolates_between_samples_and_refuses_outside_them():
    history = PoseHistory(keep_s=1.0)
    yaw = np.radians(40.0)
    q0, q1 = np.array([1.0, 0.0, 0.0, 0.0]), np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    history.add(10.0, q0, np.array([0.0, 0.0, -2.0]))
    history.add(10.04, -q1, np.array([0.04, 0.0, -2.0]))  # the same attitude as q1, the other hemisphere
    history.add(10.02, q0, np.array([9.0, 9.0, 9.0]))  # out of order: ignored
    history.add(10.05, np.array([np.nan, 0.0, 0.0, 1.0]), np.zeros(3))  # not finite: ignored
    q, p = history.at(10.01)
    assert np.allclose(p, [0.01, 0.0, -2.0])
    angle = 2.0 * np.degrees(np.arctan2(abs(q[3]), abs(q[0])))
    assert abs(angle - 10.0) < 0.1 and q[0] > 0.0  # a quarter of the 40 deg, not through the far side
    assert history.at(9.99) is None and history.at(10.041) is None
    history.add(11.5, q0, np.zeros(3))  # the first two samples fall out of the kept second
    assert history.at(10.02) is None and np.allclose(history.at(11.5)[1], 0.0)


def test_points_far_from_the_goal_and_nan_rows_are_not_kept():
    m = LandingMap(GOAL, ground_z_m=0.0)
    vehicle = np.array([0.0, 0.0, -2.0])
    points = np.array([[1.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [10.0, 0.2, 1.5]])  # the last: 0.2 m from the goal
    m.add(points, vehicle)
    assert m.voxels == 1 and m.clouds_added == 1
    assert m.near_enough(np.array([3.0, 0.0, -2.0])) and not m.near_enough(np.array([1.0, 0.0, -2.0]))


# ---- end to end: `dualtrack fly` (the SITL and the flight process, over loopback) ------------------------


@pytest.fixture(scope="module")
def standins(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("standins")
    standin_policies(folder, ObservationConfig())
    return folder


def fly(mission: Path, standins: Path, out: Path) -> subprocess.CompletedProcess:
    cmd = [str(DUALTRACK)] if DUALTRACK.exists() else [sys.executable, "-m", "flight.cli.main"]
    args = ["fly", str(mission), "--fdm", "simple", "--models", str(standins), "--out", str(out)]
    return subprocess.run([*cmd, *args], cwd=REPO, capture_output=True, text=True, timeout=150.0)


def events(out: Path, name: str) -> list[dict]:
    return [e for e in read_events(out / "flight.mcap") if e["event"] == name]


def test_fly_lands_beside_a_box_that_stands_under_the_goal(standins, tmp_path):
    result = fly(LANDING_DIR / "box_under_goal.yaml", standins, tmp_path / "run")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "m beside it" in result.stdout + result.stderr
    check = events(tmp_path / "run", "landing_check")
    assert len(check) == 1 and check[0]["blocking_voxels"] > 0
    # The spot: clear of the box (0.4 m half-width) by the column's radius (less a 0.1 m voxel of the map),
    # at the goal's altitude.
    spot = np.array(check[0]["spot_ned"])
    outside = np.maximum(np.abs(spot[:2] - [6.0, 0.0]) - 0.4, 0.0)
    assert np.hypot(*outside) >= LandingConfig().clear_radius_m - 0.1 and spot[2] == -2.0
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["success"] is True and metrics["collided"] is False


def test_fly_holds_rather_than_land_when_nothing_under_or_near_the_goal_is_clear(standins, tmp_path):
    result = fly(LANDING_DIR / "platform_under_goal.yaml", standins, tmp_path / "run")
    output = result.stdout + result.stderr
    assert result.returncode == 1, output
    assert "not landing" in output and "flight process exit status 1" in output
    check = events(tmp_path / "run", "landing_check")
    assert len(check) == 1 and check[0]["spot_ned"] is None
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["collided"] is False  # it never descended onto the platform
