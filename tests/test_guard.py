"""The brake guard (policies.guard): bounds on hand-built clouds, and the guard inside the decision core."""

from __future__ import annotations

import math

import numpy as np
import pytest

from policies.guard import (
    GuardConfig,
    GuardMemory,
    bounded_command,
    free_distance,
    guard_command,
    pipeline_state,
    speed_bound,
    stop_extent,
)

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
    t = CFG.dead_time_s + CFG.period_s
    for free_m in (0.2, 0.5, 1.0, 2.0):
        v = speed_bound(free_m, CFG)
        stop_m = v * t + v * v / (2 * CFG.brake_mps2)
        assert stop_m == pytest.approx(max(free_m - CFG.margin_m, 0.0))
        # The same steady speed, commanded and flown through the pipeline, stops there too.
        steady = pipeline_state(v, [(-0.04 * k, v) for k in range(6, 0, -1)], CFG)
        assert stop_extent(steady, v, CFG) == pytest.approx(stop_m)
    assert speed_bound(CFG.margin_m / 2, CFG) == 0.0
    assert speed_bound(math.inf, CFG) == math.inf


def _integrate(v, commands, dt=1e-4, lag_s=CFG.lag_s):
    """The stopping model by Euler steps: commands [(duration s, command m/s), ...] then the brake."""
    x, x_max = 0.0, 0.0
    for duration, c in commands:
        for _ in range(round(duration / dt)):
            v += dt * min(max((c - v) / lag_s, -CFG.accel_mps2), CFG.accel_mps2)
            x += v * dt
            x_max = max(x_max, x)
    while v > 0.0:
        v -= CFG.brake_mps2 * dt
        x += max(v, 0.0) * dt
        x_max = max(x_max, x)
    return x_max


@pytest.mark.parametrize(
    ("v", "pipeline", "u"),
    [(1.5, 1.5, 1.5), (0.0, 1.5, 1.5), (1.2, -1.5, 1.5), (1.0, 0.3, -1.5), (0.2, 1.5, -0.5), (-0.5, 1.0, 1.5)],
)
def test_the_stopping_model_in_closed_form_matches_its_integration(v, pipeline, u):
    # Sent 0.2 s and 0.08 s ago: the first acts from the start, the second from 0.1 s on (dead time 0.18 s).
    issued = [(-0.2, pipeline), (-0.08, pipeline)]
    state = pipeline_state(v, issued, CFG)
    slow = _integrate(v, [(CFG.dead_time_s, pipeline), (CFG.period_s, u)])
    quick = _integrate(v, [(CFG.period_s, u)], lag_s=CFG.quick_lag_s)  # a vehicle without the dead time
    assert stop_extent(state, u, CFG) == pytest.approx(max(slow, quick), abs=2e-3)


def test_the_bound_is_the_largest_command_that_still_stops_in_the_room():
    rng = np.random.default_rng(5)
    for _ in range(200):
        v, room = rng.uniform(-1.5, 1.5), rng.uniform(0.0, 1.5)
        issued = [(-0.04 * k, rng.uniform(-1.5, 1.5)) for k in range(5, 0, -1)]
        state = pipeline_state(v, issued, CFG)
        u = bounded_command(state, 1.5, room, CFG)
        assert -CFG.max_speed_mps <= u <= 1.5
        if u > -CFG.max_speed_mps:
            assert stop_extent(state, u, CFG) <= room + 1e-9
        if u < 1.5:
            assert stop_extent(state, min(u + 1e-3, 1.5), CFG) > room or u == -CFG.max_speed_mps


def test_fast_towards_a_wall_too_near_to_stop_the_guard_brakes_as_hard_as_it_can():
    command = np.array([1.5, 0.0, 0.0])
    # 0.7 m of free distance: a steady 1.5 m/s needs 1.03 m (and the margin) to stop: the brake.
    out, changed = guard_command(command, command, wall_ahead(1.0), CFG)
    assert changed
    np.testing.assert_allclose(out, [-CFG.max_speed_mps, 0.0, 0.0], atol=1e-12)
    # 1.1 m: it may fly on for a period, at a speed that keeps the stop within the room.
    out, changed = guard_command(command, command, wall_ahead(1.4), CFG)
    assert changed and -CFG.max_speed_mps < out[0] < 1.5
    state = pipeline_state(1.5, [], CFG)
    assert stop_extent(state, out[0], CFG) == pytest.approx(1.4 - CFG.radius_m - CFG.margin_m, abs=1e-6)
    # 1.2 m: a steady 1.5 m/s stops in time; the command passes.
    assert not guard_command(command, command, wall_ahead(1.5), CFG)[1]
    assert out[1] == pytest.approx(0.0) and out[2] == pytest.approx(0.0)


def test_the_commands_already_sent_count_the_vehicle_keeps_flying_them_for_the_dead_time():
    # At rest 0.45 m before a wall (5 cm of room): one period of full speed from rest stops in time, so
    # it passes; but once full speed has been sent for the dead time (not flown yet: the vehicle is
    # still at rest), the vehicle will fly it, and the guard brakes as hard as it can.
    command, rest = np.array([1.5, 0.0, 0.0]), np.zeros(3)
    fresh, changed = guard_command(command, rest, wall_ahead(0.45), CFG, issued=[(-0.04, np.zeros(3))])
    assert not changed and np.array_equal(fresh, command)
    sent = [(-0.16, command), (-0.12, command), (-0.08, command), (-0.04, command)]
    pushed, changed = guard_command(command, rest, wall_ahead(0.45), CFG, issued=sent)
    assert changed
    np.testing.assert_allclose(pushed, [-CFG.max_speed_mps, 0.0, 0.0], atol=1e-12)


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
    point = np.array([[0.7, 0.7, 0.0]])
    out, changed = guard_command(into, along, point, CFG)
    assert changed
    e = into / np.linalg.norm(into)
    assert np.linalg.norm(out) < np.linalg.norm(into)
    room = free_distance(point, e, CFG.radius_m) - CFG.margin_m
    assert out @ e == pytest.approx(bounded_command(pipeline_state(along @ e, [], CFG), into @ e, room, CFG))
    assert out @ np.array([1.0, -1.0, 0.0]) == pytest.approx(0.0)  # across it: untouched


def test_a_lagging_vehicle_is_braked_even_when_the_command_turns_away():
    # The vehicle still flies 1.4 m/s at a wall 1.255 m ahead; the policy already commands a turn east.
    velocity = np.array([1.4, 0.0, 0.0])
    command = np.array([0.6, 1.0, 0.0])
    out, changed = guard_command(command, velocity, wall_ahead(1.255, half_width_m=0.3), CFG)
    assert changed
    assert out[0] < 0.6  # its northward component is lowered
    assert out[1] == pytest.approx(1.0)  # the turn is kept
    assert np.linalg.norm(out) <= CFG.max_speed_mps + 1e-12
    # 0.8 m ahead: too near for anything but the hardest brake, which the speed limit leaves no turn.
    # (The bound is steep: the command acts only for a period after the dead time the vehicle flies on.)
    out, changed = guard_command(command, velocity, wall_ahead(0.8, half_width_m=0.3), CFG)
    assert changed
    np.testing.assert_allclose(out, [-CFG.max_speed_mps, 0.0, 0.0], atol=1e-12)


def test_guard_config_refuses_nonsense():
    with pytest.raises(ValueError, match="radius_m"):
        GuardConfig(radius_m=0.0)
    with pytest.raises(ValueError, match="dead_time_s"):
        GuardConfig(dead_time_s=-0.1)
    with pytest.raises(ValueError, match="lag_s"):
        GuardConfig(lag_s=0.0)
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
        free = free_distance(near, e, CFG.radius_m)
        if math.isinf(free):
            continue
        allowed = bounded_command(
            pipeline_state(float(velocity @ e), [], CFG), float(out @ e), max(free - CFG.margin_m, 0.0), CFG
        )
        if allowed < float(out @ e):
            out, changed, binding = out - (float(out @ e) - allowed) * e, True, e
    if changed and np.linalg.norm(out) > CFG.max_speed_mps:  # the brake kept, the rest within the limit
        along = float(out @ binding)
        across = out - along * binding
        room = math.sqrt(max(CFG.max_speed_mps**2 - along**2, 0.0))
        if np.linalg.norm(across) > room:
            out = along * binding + across * room / np.linalg.norm(across)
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
        issued = memory.issued(0.04 * k)
        guarded, changed = guard_command(policy, velocity, points, config, hidden, issued)
        command, changed = memory.slide(policy, guarded, changed, velocity, points, hidden, issued)
        memory.sent(0.04 * k, command)
        velocity = response.step(velocity, command, 0.04)
        position = position + velocity * 0.04
        positions.append(position.copy())
        acted.append(changed)
    return np.array(positions), np.array(acted), post


def test_without_the_slide_a_policy_pushing_into_a_post_stands_still_in_front_of_it():
    positions, acted, _ = _push_into_a_post(GuardConfig(stuck_steps=0), 250)
    # The guard holds it: at a standstill it lets one period of the command through every other step
    # (that much still stops in time), and cuts the next.
    assert acted[-50:].mean() >= 0.5
    assert positions[-1][0] < 0.9 - 0.2 - CFG.radius_m + 0.05  # short of the post, for 10 s
    assert np.linalg.norm(positions[-1] - positions[-50]) < 0.02  # and standing still


def test_held_still_the_guard_slides_round_the_post_without_touching_it():
    positions, acted, post = _push_into_a_post(CFG, 250)
    gaps = [np.min(np.linalg.norm(post - p, axis=1)) for p in positions]
    assert min(gaps) > 0.25  # never within the collision distance of the post
    assert positions[-1][0] > 1.6  # past the post (its far side is at 1.1 m), within 10 s
    # It first stood for stuck_steps, then slid: the guard acted in most of those steps, not all the way.
    first_stand = int(np.argmax(acted))
    assert acted[first_stand : first_stand + CFG.stuck_steps].mean() >= 0.5
    assert not acted[-25:].all()


def test_the_slide_needs_a_free_heading_and_a_horizontal_command():
    from policies.guard import GuardMemory

    config = GuardConfig(stuck_steps=2)
    angles = np.linspace(0.0, 2.0 * math.pi, 180, endpoint=False)
    ring = np.column_stack([0.42 * np.cos(angles), 0.42 * np.sin(angles), np.zeros_like(angles)])  # boxed in
    memory = GuardMemory(config)
    command, velocity = np.array([0.8, 0.0, 0.0]), np.zeros(3)
    cut = 0
    for k in range(12):
        issued = memory.issued(0.04 * k)
        guarded, changed = guard_command(command, velocity, ring, config, issued=issued)
        out, out_changed = memory.slide(command, guarded, changed, velocity, ring, np.zeros((0, 3)), issued)
        memory.sent(0.04 * k, out)
        cut += changed
        assert out_changed == changed and np.array_equal(out, guarded)  # nowhere to go: the guarded command
    assert cut >= 4  # the envelope passes a period of the command every few steps, and cuts the next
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


def test_the_links_round_trip_is_dead_time_of_the_loop():
    """A state that arrives late and a command that arrives late (the MAVLink round trip the flight
    process measures) are time the vehicle flies on: the guard adds it to its dead time, and brakes
    earlier towards a wall ahead."""
    import math

    from flight.mission import load_mission
    from perception.cloud import Cloud
    from policies.brain import Observation, guard_with_round_trip, load_agent
    from policies.reference import Reference
    from tests.conftest import MISSIONS_DIR

    base = GuardConfig()
    assert guard_with_round_trip(base, 0.0) is base and guard_with_round_trip(base, math.nan) is base
    assert guard_with_round_trip(base, 0.3).dead_time_s == pytest.approx(base.dead_time_s + 0.3)
    assert guard_with_round_trip(base, 0.3) is guard_with_round_trip(base, 0.2999)  # ms steps, cached
    brain = load_agent("dual", Reference.from_mission(load_mission(MISSIONS_DIR / "curriculum_trt_lines.yaml")))
    ys, zs = np.meshgrid(np.arange(-0.6, 0.61, 0.05), np.arange(-0.3, 0.31, 0.1))
    wall = np.column_stack([np.full(ys.size, 1.0), ys.ravel(), zs.ravel()]).astype(np.float32)
    speeds = []
    for round_trip_s in (0.0, 0.3):  # at 1 m/s, 1 m from a wall: room to stop, unless 0.3 s is added
        brain.reset()
        for k in range(20):
            cloud = Cloud(wall, 10.0 + 0.04 * k, k)
            obs = Observation(
                10.02 + 0.04 * k,
                math.nan,
                np.zeros(3),
                np.array([1.0, 0.0, 0.0]),
                np.array([1.0, 0, 0, 0]),
                cloud,
                link_round_trip_s=round_trip_s,
            )
            decision = brain.transit(obs, np.array([5.0, 0.0, 0.0]))
        speeds.append(float(decision.velocity_ned[0]))
    assert speeds[0] == pytest.approx(1.0) and speeds[1] < 0.0, speeds


def test_the_pipeline_forgets_a_command_sent_before_a_gap():
    """After the flight process held (or did not step the Brain) the last command noted is no longer what
    the vehicle flies: `issued` keeps only what was sent within the dead time and two periods."""
    memory = GuardMemory(GuardConfig())
    memory.sent(10.0, np.array([-1.5, 0.0, 0.0]))  # a full brake away, then nothing for a second
    assert memory.issued(10.04) and memory.issued(11.0) == []
    memory.sent(11.0, np.zeros(3))
    [(dt, command)] = memory.issued(11.0)
    assert dt == 0.0 and np.array_equal(command, np.zeros(3))
