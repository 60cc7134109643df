"""The brake guard (policies.guard): bounds on hand-built clouds, and the guard inside the decision core."""

from __future__ import annotations

import math

import numpy as np
import pytest

from policies.guard import GuardConfig, free_distance, guard_command, speed_bound

CFG = GuardConfig()


def wall_ahead(distance_m: float, half_width_m: float = 1.0) -> np.ndarray:
    """A wall of points across the north axis at `distance_m`, 5 cm apart, at the vehicle's altitude."""
    east = np.arange(-half_width_m, half_width_m + 1e-9, 0.05)
    return np.column_stack([np.full_like(east, distance_m), east, np.zeros_like(east)])


def test_free_distance_of_a_point_dead_ahead_is_its_range_minus_the_radius():
    points = np.array([[2.0, 0.0, 0.0]])
    assert free_distance(points, np.array([1.0, 0.0, 0.0]), 0.3) == pytest.approx(1.7)


def test_points_beside_or_behind_are_not_on_the_path():
    points = np.array([[0.0, 0.28, 0.0], [-1.0, 0.0, 0.0], [2.0, 0.5, 0.0]])
    assert free_distance(points, np.array([1.0, 0.0, 0.0]), 0.3) == math.inf


def test_a_point_off_the_axis_is_touched_earlier_than_its_along_track_distance():
    # Lateral offset 0.18 m: the sphere of 0.3 m touches it 0.24 m before the point's along-track distance.
    d = free_distance(np.array([[1.0, 0.18, 0.0]]), np.array([1.0, 0.0, 0.0]), 0.3)
    assert d == pytest.approx(1.0 - math.sqrt(0.3**2 - 0.18**2))


def test_speed_bound_stops_within_the_free_distance():
    for free_m in (0.2, 0.5, 1.0, 2.0):
        v = speed_bound(free_m, CFG)
        stop_m = v * CFG.reaction_s + v * v / (2 * CFG.brake_mps2)
        assert stop_m == pytest.approx(max(free_m - CFG.margin_m, 0.0))
    assert speed_bound(CFG.margin_m / 2, CFG) == 0.0
    assert speed_bound(math.inf, CFG) == math.inf


def test_fast_towards_a_wall_the_command_comes_down_to_the_bound():
    command = np.array([1.5, 0.0, 0.0])
    out, changed = guard_command(command, command, wall_ahead(1.0), CFG)
    assert changed
    bound = speed_bound(1.0 - CFG.radius_m, CFG)
    assert out[0] < bound  # the vehicle flies the full 1.5 m/s: commanded below the bound, to brake harder
    assert out[0] == pytest.approx(bound - (1.5 - bound))
    assert out[1] == pytest.approx(0.0) and out[2] == pytest.approx(0.0)


def test_slow_enough_or_nothing_ahead_passes_untouched():
    slow = np.array([0.3, 0.0, 0.0])
    out, changed = guard_command(slow, slow, wall_ahead(2.0), CFG)
    assert not changed and np.array_equal(out, slow)
    fast = np.array([1.5, 0.0, 0.0])
    out, changed = guard_command(fast, fast, np.zeros((0, 3)), CFG)
    assert not changed and np.array_equal(out, fast)
    behind = -wall_ahead(0.6)
    out, changed = guard_command(fast, fast, behind, CFG)
    assert not changed and np.array_equal(out, fast)


def test_sliding_along_a_wall_is_allowed_and_only_the_component_into_it_is_cut():
    # A wall along the north axis, 0.4 m to the east: flying north along it is free.
    north = np.arange(-2.0, 2.0, 0.05)
    wall = np.column_stack([north, np.full_like(north, 0.4), np.zeros_like(north)])
    along = np.array([1.5, 0.0, 0.0])
    out, changed = guard_command(along, along, wall, CFG)
    assert not changed and np.array_equal(out, along)
    # A command into the wall's direction keeps its component along the wall.
    into = np.array([1.0, 1.0, 0.0])
    out, changed = guard_command(into, along, np.array([[0.8, 0.8, 0.0]]), CFG)
    assert changed
    e = into / np.linalg.norm(into)
    assert np.linalg.norm(out) < np.linalg.norm(into)
    assert out @ e == pytest.approx(speed_bound(free_distance(np.array([[0.8, 0.8, 0.0]]), e, CFG.radius_m), CFG))


def test_a_lagging_vehicle_is_braked_even_when_the_command_turns_away():
    # The vehicle still flies 1.4 m/s at a wall 0.8 m ahead; the policy already commands a turn to the east.
    velocity = np.array([1.4, 0.0, 0.0])
    command = np.array([0.6, 1.0, 0.0])
    out, changed = guard_command(command, velocity, wall_ahead(0.8, half_width_m=0.3), CFG)
    assert changed
    assert out[0] < 0.6  # its northward component is lowered
    assert out[1] == pytest.approx(1.0)  # the turn is kept


def test_guard_config_refuses_nonsense():
    with pytest.raises(ValueError, match="radius_m"):
        GuardConfig(radius_m=0.0)
    with pytest.raises(ValueError, match="reaction_s"):
        GuardConfig(reaction_s=-0.1)
    with pytest.raises(ValueError, match="brake_mps2"):
        GuardConfig(brake_mps2=float("nan"))


def test_the_memory_keeps_a_box_top_that_fell_out_of_view_below_and_the_guard_stops_the_descent():
    from policies.guard import GuardMemory

    config = GuardConfig()
    memory = GuardMemory(config)
    # Scan 1, from 1.5 m before the box: its top, 0.4 m below the vehicle's altitude, is in view.
    x, y = np.meshgrid(np.arange(-0.4, 0.4, 0.08), np.arange(-0.4, 0.4, 0.08))
    top_world = np.column_stack([x.ravel() + 1.5, y.ravel(), np.full(x.size, -1.6)])
    first = np.array([0.0, 0.0, -2.0])
    assert memory.hidden(1, top_world - first, first).shape == (0, 3)  # in view then: nothing hidden
    # Scan 2, from above the box: the LiDAR sees nothing below -30 deg, the memory does.
    above = np.array([1.5, 0.0, -2.0])
    hidden = memory.hidden(2, np.zeros((0, 3)), above)
    assert hidden.shape[0] == x.size and np.all(hidden[:, 2] == pytest.approx(0.4))
    down = np.array([0.0, 0.0, 1.0])  # descending at 1 m/s onto it
    out, changed = guard_command(down, down, np.zeros((0, 3)), config, hidden)
    assert changed and out[2] < 0.0  # commanded up: it cannot stop within the 0.4 m it has
    alone, changed_alone = guard_command(down, down, np.zeros((0, 3)), config)
    assert not changed_alone and np.array_equal(alone, down)  # without the memory it would descend on


def test_the_reach_cut_changes_no_result():
    # The guard on a random cloud, against the same computation over every point (reach_m's cap only).
    rng = np.random.default_rng(3)
    for _ in range(300):
        points = rng.uniform(-3.5, 3.5, (400, 3)).astype(np.float32)
        command, velocity = rng.uniform(-1.0, 1.0, 3), rng.uniform(-1.5, 1.5, 3)
        fast = guard_command(command, velocity, points, CFG)
        reference = _guard_over_all_points(command, velocity, points.astype(float))
        assert fast[1] == reference[1] and np.array_equal(fast[0], reference[0])


def _guard_over_all_points(command, velocity, points):
    out, changed = command.copy(), False
    near = points[np.einsum("ij,ij->i", points, points) <= CFG.reach_m**2]
    for vector in (command, velocity):
        speed = float(np.linalg.norm(vector))
        if speed <= 0.05:
            continue
        e = vector / speed
        excess = max(float(out @ e), float(velocity @ e)) - speed_bound(free_distance(near, e, CFG.radius_m), CFG)
        if excess > 0.0:
            out, changed = out - excess * e, True
    return out, changed


def _push_into_a_post(config: GuardConfig, steps: int):
    """A vehicle 0.9 m south of a post (radius 0.2 m, at its altitude), whose policy commands due north at
    0.8 m/s, towards a target 3 m behind the post, for `steps` control steps of 0.04 s through the
    `simple` velocity response. Returns the positions (steps + 1, 3) and whether the guard acted."""
    from policies.brain import VelocityResponse
    from policies.guard import GuardMemory

    angles = np.linspace(0.0, 2.0 * math.pi, 60, endpoint=False)
    post = np.column_stack([0.9 + 0.2 * np.cos(angles), 0.2 * np.sin(angles), np.zeros_like(angles)])
    post = np.vstack([post + [0.0, 0.0, dz] for dz in (-0.3, 0.0, 0.3)])  # a column of rings
    memory, response = GuardMemory(config), VelocityResponse()
    position, velocity = np.zeros(3), np.zeros(3)
    positions, acted = [position.copy()], []
    for k in range(steps):
        points = post - position  # the level frame: the obstacle seen from the vehicle
        policy = np.array([0.8, 0.0, 0.0])  # always straight at the post
        hidden = memory.hidden(k, points, position)
        guarded, changed = guard_command(policy, velocity, points, config, hidden)
        command, changed = memory.slide(policy, guarded, changed, velocity, points, hidden)
        velocity = response.step(velocity, command, 0.04)
        position = position + velocity * 0.04
        positions.append(position.copy())
        acted.append(changed)
    return np.array(positions), np.array(acted), post


def test_without_the_slide_a_policy_pushing_into_a_post_stands_still_in_front_of_it():
    positions, acted, _ = _push_into_a_post(GuardConfig(stuck_steps=0), 250)
    assert acted[-50:].all()  # the guard holds it, every step
    assert positions[-1][0] < 0.9 - 0.2 - CFG.radius_m + 0.05  # short of the post, for 10 s
    assert np.linalg.norm(positions[-1] - positions[-50]) < 0.02  # and standing still


def test_held_still_the_guard_slides_round_the_post_without_touching_it():
    positions, acted, post = _push_into_a_post(CFG, 250)
    gaps = [np.min(np.linalg.norm(post - p, axis=1)) for p in positions]
    assert min(gaps) > 0.25  # never within the collision distance of the post
    assert positions[-1][0] > 1.6  # past the post (its far side is at 1.1 m), within 10 s
    # It first stood for stuck_steps, then slid: the guard acted in those steps, not all the way.
    first_stand = int(np.argmax(acted))
    assert acted[first_stand : first_stand + CFG.stuck_steps].all()
    assert not acted[-25:].all()


def test_the_slide_needs_a_free_heading_and_a_horizontal_command():
    from policies.guard import GuardMemory

    config = GuardConfig(stuck_steps=2)
    angles = np.linspace(0.0, 2.0 * math.pi, 180, endpoint=False)
    ring = np.column_stack([0.5 * np.cos(angles), 0.5 * np.sin(angles), np.zeros_like(angles)])  # boxed in
    memory = GuardMemory(config)
    command, velocity = np.array([0.8, 0.0, 0.0]), np.zeros(3)
    for _ in range(5):
        guarded, changed = guard_command(command, velocity, ring, config)
        out, out_changed = memory.slide(command, guarded, changed, velocity, ring, np.zeros((0, 3)))
        assert out_changed and np.array_equal(out, guarded)  # nowhere to go: the guarded command
    up = np.array([0.0, 0.0, -0.8])  # a climb into a ceiling: no horizontal command to follow
    ceiling = np.column_stack([np.zeros(5), np.linspace(-0.1, 0.1, 5), np.full(5, -0.5)])
    memory = GuardMemory(config)
    for _ in range(5):
        guarded, changed = guard_command(up, velocity, ceiling, config)
        out, _ = memory.slide(up, guarded, changed, velocity, ceiling, np.zeros((0, 3)))
        assert np.array_equal(out, guarded)


def test_the_memory_keeps_a_bar_above_that_fell_out_of_view_and_the_guard_stops_the_climb():
    from policies.guard import GuardMemory

    config = GuardConfig()
    memory = GuardMemory(config)
    # A gate's top bar, 0.5 m above the vehicle's altitude, east-west across its way: in view from 1.5 m.
    east = np.arange(-0.6, 0.6, 0.08)
    bar_world = np.column_stack([np.full_like(east, 1.5), east, np.full_like(east, -2.5)])
    first = np.array([0.0, 0.0, -2.0])
    assert memory.hidden(1, bar_world - first, first).shape == (0, 3)  # in view: nothing hidden
    under = np.array([1.5, 0.0, -2.0])  # now right under it: the LiDAR sees nothing above +30 deg
    hidden = memory.hidden(2, np.zeros((0, 3)), under)
    assert hidden.shape[0] == east.size and np.all(hidden[:, 2] == pytest.approx(-0.5))
    up = np.array([0.0, 0.0, -1.0])  # climbing at 1 m/s into it
    out, changed = guard_command(up, up, np.zeros((0, 3)), config, hidden)
    assert changed and out[2] > 0.0  # commanded down: it cannot stop within the 0.5 m it has
    # What is below stays remembered as before, and a level point is neither.
    level = np.array([[0.5, 0.0, 0.0], [0.3, 0.0, 0.6]])
    memory = GuardMemory(config)
    memory.hidden(1, level, first)
    np.testing.assert_allclose(memory.hidden(2, np.zeros((0, 3)), first), [[0.3, 0.0, 0.6]], atol=1e-9)
