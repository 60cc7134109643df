"""The deviation governor (policies.governor): its exact clearing move, its bounds on hand-built clouds, and
what it does to a flown detour with the shipped policies."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from flight.mission import load_mission
from policies.brain import BrainConfig, load_agent, with_governor, without_governor
from policies.governor import (
    GovernorConfig,
    GovernorMemory,
    _cross_section,
    govern,
    smallest_clear_move,
    stopping_speed,
)
from policies.reference import Reference
from sitl.harness.bench import config_for, generated_missions
from sitl.harness.episode import fly
from tests.conftest import MISSIONS_DIR

CFG = GovernorConfig()
NORTH = np.array([1.0, 0.0, 0.0])  # the reference runs north, at the vehicle's altitude


def brute_force_move(points, start, direction, radius, step=1e-4, limit=3.0):
    """The first s on a fine grid where every point is at least `radius` away."""
    for s in np.arange(0.0, limit, step):
        if np.min(np.linalg.norm(points - (start + s * direction), axis=1)) >= radius:
            return s
    return math.inf


def box_points(north_m: tuple[float, float], east_m: tuple[float, float], down_m=(-1.0, 1.0), step=0.08):
    """The surface points of an axis-aligned box (level frame, metres), 8 cm apart, as a LiDAR would see them."""
    n = np.arange(north_m[0], north_m[1] + 1e-9, step)
    e = np.arange(east_m[0], east_m[1] + 1e-9, step)
    d = np.arange(down_m[0], down_m[1] + 1e-9, step)
    faces = []
    for fixed_e in east_m:  # the two side faces
        nn, dd = np.meshgrid(n, d)
        faces.append(np.column_stack([nn.ravel(), np.full(nn.size, fixed_e), dd.ravel()]))
    for fixed_n in north_m:  # the front and back faces
        ee, dd = np.meshgrid(e, d)
        faces.append(np.column_stack([np.full(ee.size, fixed_n), ee.ravel(), dd.ravel()]))
    return np.vstack(faces)


def test_the_clearing_move_is_exact():
    rng = np.random.default_rng(7)
    for _ in range(40):
        points = rng.uniform(-1.0, 1.0, size=(rng.integers(1, 30), 3))
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        start = rng.uniform(-0.3, 0.3, size=3)
        exact = smallest_clear_move(points, start, direction, 0.35)
        assert exact == pytest.approx(brute_force_move(points, start, direction, 0.35), abs=2e-4)
        # Where it stops, every point is at least the radius away.
        gaps = np.linalg.norm(points - (start + exact * direction), axis=1)
        assert gaps.min() >= 0.35 - 1e-9


def test_the_cross_section_kernel_is_the_numpy_projection():
    rng = np.random.default_rng(3)
    points = rng.uniform(-3.0, 3.0, size=(500, 3))
    offset = np.array([0.2, 0.5, -0.1])
    tangent = np.array([0.8, 0.6, 0.0])
    out = np.empty_like(points)
    n = _cross_section(points, offset, tangent, 0.5, 1.5, out)
    p = points + offset
    along = p @ tangent
    inside = (along > -0.5) & (along < 1.5)
    np.testing.assert_allclose(out[:n], p[inside] - np.outer(along[inside], tangent), atol=1e-12)
    assert n == inside.sum()


def test_a_clear_start_needs_no_move():
    points = np.array([[0.0, 1.0, 0.0], [0.5, -1.0, 0.0]])
    assert smallest_clear_move(points, np.zeros(3), np.array([0.0, 1.0, 0.0]), 0.35) == 0.0
    assert smallest_clear_move(np.zeros((0, 3)), np.zeros(3), np.array([0.0, 1.0, 0.0]), 0.35) == 0.0


def test_stopping_speed_stops_within_the_room():
    for room in (0.05, 0.3, 1.0):
        v = stopping_speed(room, CFG)
        assert v * CFG.reaction_s + v * v / (2 * CFG.decel_mps2) == pytest.approx(room)
    assert stopping_speed(0.0, CFG) == 0.0 and stopping_speed(-1.0, CFG) == 0.0


def test_beside_an_obstacle_that_is_already_passed_wide_enough_no_more_outward_motion():
    # The vehicle is 0.8 m east of the reference; a box spans east -0.4..0.4 m of the reference,
    # 0..1 m ahead: 0.4 m from the vehicle, more than the pass radius.
    offset = np.array([0.0, 0.8, 0.0])
    box = box_points((0.0, 1.0), (-0.4, 0.4)) - offset  # relative to the vehicle
    command = np.array([1.0, 0.6, -0.3])  # ahead, outwards (east), and climbing
    out, changed = govern(command, offset, NORTH, box, CFG)
    assert changed
    assert out[1] == pytest.approx(0.0)  # no further east
    assert out[0] == pytest.approx(1.0) and out[2] == pytest.approx(-0.3)  # along it, and up: untouched
    # Towards the reference, or along it: untouched.
    inward = np.array([1.0, -0.4, 0.0])
    assert np.array_equal(govern(inward, offset, NORTH, box, CFG)[0], inward)


def test_outward_motion_is_allowed_up_to_where_the_path_clears():
    # 0.2 m east of the reference, a box ahead spans east -0.4..0.4 m: the path clears at 0.75 m east.
    offset = np.array([0.0, 0.2, 0.0])
    box = box_points((0.5, 1.3), (-0.4, 0.4)) - offset
    cross_section = (box + offset) * np.array([0.0, 1.0, 1.0])  # the points projected along the reference
    room = smallest_clear_move(cross_section, offset, np.array([0.0, 1.0, 0.0]), 0.35)
    assert room == pytest.approx(0.55, abs=0.01)
    allowed = stopping_speed(room, CFG)
    slow = np.array([0.5, 0.3, 0.0])
    assert slow[1] < allowed and np.array_equal(govern(slow, offset, NORTH, box, CFG)[0], slow)
    fast = np.array([0.2, 1.4, 0.0])
    out, changed = govern(fast, offset, NORTH, box, CFG)
    assert changed and out[1] == pytest.approx(allowed) and out[0] == pytest.approx(0.2)


def test_no_climb_round_a_box_that_no_climb_clears():
    # 0.3 m east and 0.3 m above the reference, beside a 5 m tall box that a move east clears: the climb
    # is not needed (nothing within 2 m up clears it), the move east is.
    offset = np.array([0.0, 0.3, -0.3])
    box = box_points((0.3, 1.2), (-0.5, 0.2), down_m=(-3.0, 2.0)) - offset
    command = np.array([0.5, 0.3, -0.8])
    out, changed = govern(command, offset, NORTH, box, CFG)
    assert changed
    assert out[2] == pytest.approx(0.0)  # no further up
    assert out[1] == pytest.approx(0.3)  # east is where the path clears (room 0.25 m): allowed


def test_on_the_line_or_in_the_open_the_command_passes():
    box = box_points((0.5, 1.3), (-0.4, 0.4))
    command = np.array([0.5, 1.0, 0.0])
    assert not govern(command, np.zeros(3), NORTH, box, CFG)[1]  # on the line: no side picked
    far = box_points((3.0, 4.0), (-0.4, 0.4)) - np.array([0.0, 0.5, 0.0])  # beyond the window
    assert not govern(command, np.array([0.0, 0.5, 0.0]), NORTH, far, CFG)[1]


def test_a_wall_no_move_clears_leaves_the_command_alone():
    offset = np.array([0.0, 0.3, 0.0])
    wall = box_points((0.6, 0.7), (-3.0, 3.0), down_m=(-3.0, 3.0)) - offset  # across everything
    command = np.array([0.0, 1.2, 0.0])
    out, changed = govern(command, offset, NORTH, wall, CFG)
    assert not changed and np.array_equal(out, command)


def test_the_config_refuses_nonsense():
    with pytest.raises(ValueError, match="pass_radius_m"):
        GovernorConfig(pass_radius_m=0.0)
    with pytest.raises(ValueError, match="reaction_s"):
        GovernorConfig(reaction_s=math.nan)
    with pytest.raises(ValueError, match="stuck_steps"):
        GovernorConfig(stuck_steps=-1)
    with pytest.raises(ValueError, match="release_steps"):
        GovernorConfig(release_steps=2.5)
    with pytest.raises(ValueError, match="stuck_progress_m"):
        GovernorConfig(stuck_progress_m=0.0)


def test_no_progress_releases_the_governor_until_the_detour_ends():
    cfg = GovernorConfig(stuck_progress_m=0.5, stuck_steps=3, release_steps=2)
    memory = GovernorMemory(cfg)
    for arc in (0.0, 0.1, 0.2):  # the first step sets the mark; two steps without 0.5 m more
        memory.note(arc, "cva")
    assert not memory.released
    memory.note(0.4, "cva")  # the third step without progress
    assert memory.released and memory.releases == 1
    memory.note(0.4, "trt")
    assert memory.released  # at least two steps released, whoever acts
    for _ in range(5):  # then while pi_cva keeps control
        memory.note(0.4, "cva")
        assert memory.released
    memory.note(0.4, "trt")  # pi_trt has control again: the detour is over
    assert not memory.released
    # progress of 0.5 m resets the count; going back and forth does not; a NaN arc length is no progress
    for arc in (0.6, 1.2, 0.9, 1.5, 1.8, math.nan, 1.9):
        memory.note(arc, "cva")
    assert not memory.released and memory.releases == 1
    memory.note(1.9, "trt")
    assert memory.released and memory.releases == 2
    # stuck_steps = 0 never releases
    never = GovernorMemory(dataclasses.replace(cfg, stuck_steps=0))
    for _ in range(10):
        never.note(0.0, "cva")
    assert not never.released and never.releases == 0


def test_the_governor_tightens_the_detour_round_the_moving_box():
    """The paper's dynamic obstacle, flown with the shipped policies: the governor ends the detour where the
    path clears, so the vehicle passes closer to the reference (under the paper's 0.79 m, against 1.04 m
    without it), still without a collision."""
    mission = load_mission(MISSIONS_DIR / "dynamic_obstacle.yaml")
    reference = Reference.from_mission(mission)
    flown = {}
    for name, config in (("on", config_for(mission)), ("off", without_governor(config_for(mission)))):
        result = fly(mission, load_agent("dual", reference, None, config), "simple", seed=0)
        assert result.end_reason == "goal" and not result.metrics.collided
        flown[name] = result.metrics
    assert flown["on"].M_dev_m < flown["off"].M_dev_m - 0.1
    assert flown["on"].min_clearance_m >= CFG.pass_radius_m - 0.1
    assert flown["on"].M_dev_m < 0.79  # under the paper's dual agent
    assert BrainConfig() == with_governor(BrainConfig())  # on by default, with the capped rejoin point
    assert without_governor(BrainConfig()).observation.rejoin_lead_m is None


def test_the_release_frees_a_vehicle_the_governor_holds_in_a_standstill():
    """Seed 6013 of the paper's clutter (`simple` vehicle): pi_cva keeps control beside a box whose way
    back the switch sees as blocked, and backs away from it, outwards; the path straight ahead is clear, so
    the governor removes that motion and leaves nothing. Never released, the vehicle hovers there until
    the time limit. With the release it stands aside once and the vehicle reaches the goal."""
    (item,) = generated_missions("mixed:seed=6013,count=1,density=5.4,size_min=1.0,size_max=1.6")
    mission = item.mission
    reference = Reference.from_mission(mission)
    governed = config_for(mission)
    outcomes = {}
    for stuck_steps in (governed.governor.stuck_steps, 0):
        config = dataclasses.replace(governed, governor=dataclasses.replace(governed.governor, stuck_steps=stuck_steps))
        agent = load_agent("dual", reference, None, config)
        result = fly(mission, agent, "simple", seed=0)
        assert not result.metrics.collided
        outcomes[stuck_steps] = (result.end_reason, agent.governor_releases)
    assert outcomes[0] == ("timeout", 0)
    end, releases = outcomes[governed.governor.stuck_steps]
    assert end == "goal" and releases >= 1
