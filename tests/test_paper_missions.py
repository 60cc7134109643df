"""The shipped missions are the paper's worlds converted to NED, and each is as hard as the paper says."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flight.mission import Hoop, load_mission
from perception.frames import enu_to_ned, heading_enu_to_ned
from policies.reference import Reference
from sitl.harness import paper_worlds
from sitl.world import World
from tests.conftest import MISSIONS_DIR


def load(name):
    m = load_mission(MISSIONS_DIR / f"{name}.yaml")
    return m, World.from_mission(m), Reference.from_mission(m)


def test_shipped_files_are_the_generators_output():
    for spec in paper_worlds.all_missions():
        assert (MISSIONS_DIR / f"{spec.name}.yaml").read_text() == spec.to_yaml(), spec.name
    assert (MISSIONS_DIR / "worlds" / "rack.obj").read_text() == paper_worlds.rack_obj()


def test_enu_to_ned_conventions():
    np.testing.assert_allclose(enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    assert heading_enu_to_ned(0.0) == pytest.approx(math.pi / 2)  # facing east
    assert heading_enu_to_ned(math.pi / 2) == pytest.approx(0.0)  # facing north


def test_converted_box_occupies_the_same_space_as_in_gazebo():
    """Corners of the Gazebo box, computed in ENU and converted point by point, are the corners of the
    NED box the mission file describes."""
    entry = {"kind": "box", "center_enu": [-2.003, -4.760, 2.5], "size": [1.541, 3.822, 5.0], "yaw_enu_rad": -0.6497}
    c, (sx, sy, sz), yaw = np.array(entry["center_enu"]), entry["size"], entry["yaw_enu_rad"]
    rot_enu = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=float)
    corners_enu = c + (signs * [sx / 2, sy / 2, sz / 2]) @ rot_enu.T
    expected = np.sort(np.round(enu_to_ned(corners_enu), 6), axis=0)

    from flight.mission import Box
    from sitl.world import obstacle_mesh

    spec = Box(**paper_worlds.obstacle_from_gazebo_enu(entry))
    got = np.sort(np.round(np.asarray(obstacle_mesh(spec).vertices), 6), axis=0)
    np.testing.assert_allclose(got, expected, atol=1e-5)


@pytest.mark.parametrize("name", ["five_obstacles", "nine_obstacles", "random_obstacles", "dynamic_obstacle"])
def test_obstacles_are_the_paper_worlds(name):
    data = paper_worlds.load_paper_worlds()
    mission, _, _ = load(name)
    paper = data["worlds"][name]["obstacles"]
    assert len(mission.obstacles) == len(paper)
    for ours, theirs in zip(mission.obstacles, paper, strict=True):
        assert ours.kind == theirs["kind"]
        np.testing.assert_allclose(ours.center, enu_to_ned(theirs["center_enu"]), atol=1e-4)


def blocking(world, reference):
    """Indices of the obstacles that the reference passes within the collision radius of."""
    line = reference.sample(0.05)
    times = np.linspace(0.0, reference.duration_s, len(line))
    return {o.index for o in world.obstacles if World([o]).collides(line, times).any()}


@pytest.mark.parametrize(
    ("name", "at_least"),
    [("five_obstacles", 3), ("nine_obstacles", 3), ("random_obstacles", 4), ("warehouse", 3), ("dynamic_obstacle", 1)],
)
def test_the_reference_runs_into_obstacles(name, at_least):
    mission, world, reference = load(name)
    assert len(blocking(world, reference)) >= at_least
    # Start and goal are themselves free, so that a mission can be flown at all.
    assert world.clearance(mission.start_ned) > 1.0 and world.clearance(mission.goal_ned, 60.0) > 1.0


def test_paper_scale():
    """References of the length the paper's table implies (its L_traj includes its detours)."""
    table = paper_worlds.paper_table()
    for name in ("five_obstacles", "nine_obstacles", "random_obstacles", "warehouse", "drone_race"):
        _, _, reference = load(name)
        assert 0.6 * table[name]["dual"][0] < reference.length_m <= table[name]["dual"][0], name


def test_drone_race_reference_threads_every_hoop():
    mission, world, reference = load("drone_race")
    hoops = [o for o in mission.obstacles if isinstance(o, Hoop)]
    assert len(hoops) == 7
    assert len({o.center[2] for o in hoops}) >= 4  # varying heights
    line = reference.sample(0.02)
    assert np.min(world.clearance(line)) > 0.6  # never near a tube or a pole
    for hoop in hoops:
        # The path crosses the hoop's plane at its centre, along its axis.
        axis = np.array([math.cos(hoop.yaw_rad), math.sin(hoop.yaw_rad), 0.0])
        d, s = reference.nearest(hoop.center_ned)
        assert d < 1e-3
        assert abs(reference.tangent_at_arc_length(s) @ axis) > 0.99


def test_dynamic_obstacle_closes_in():
    mission, world, _ = load("dynamic_obstacle")
    box = mission.obstacles[0]
    assert box.moving and np.allclose(box.velocity_ned, [0.0, -0.1, 0.0])  # west, towards the vehicle
    assert world.clearance(mission.start_ned, 0.0) > world.clearance(mission.start_ned, 10.0)


def test_curriculum_worlds():
    m, _, _ = load("curriculum_cva_cylinders_010")
    assert [o.radius_m for o in m.obstacles] == [0.1, 0.1]
    m, _, _ = load("curriculum_cva_cylinders_025")
    assert [o.radius_m for o in m.obstacles] == [0.25, 0.25]
    m, _, _ = load("curriculum_cva_cuboids")
    assert all(o.size == [1.5, 1.0, 5.0] for o in m.obstacles) and len(m.obstacles) >= 3
    m, world, _ = load("curriculum_trt_lines")
    assert not world.has_obstacles
