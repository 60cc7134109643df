"""Flying a mission in one process (sitl/harness/episode.py) and generated worlds (sitl/harness/generate.py).

The runner is flown by a pure-python oracle (follows the reference, ignores obstacles) and by the real
decision core (`Brain`) on real ONNX policies: analytic torch actors exported through the same path as
trained ones (a pi_trt that accelerates towards q(t + 0.2 s), a pi_cva that pushes east)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from flight.mission import load_mission, parse_mission
from policies.brain import Brain, BrainConfig, Decision, Observation, StepTimings
from policies.observations import ObservationConfig
from policies.reference import Reference
from sitl.harness.episode import Agent, ReferenceFollower, fly, spawn_position
from sitl.harness.generate import (
    KINDS,
    generate,
    generate_mission,
    mission_to_yaml,
    parse_generate_spec,
    passage_exists,
)
from sitl.harness.metrics import METRIC_KEYS
from sitl.lidar import LidarConfig, LidarSimulator
from sitl.world import World
from tests.policy_standins import standin_policies

CONFIG = ObservationConfig()


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    return standin_policies(tmp_path_factory.mktemp("models"), CONFIG)


def line_mission(length_m=5.0, obstacles="[]", timeout_s=30, sensor="", name="line"):
    """A straight line north at 2 m altitude from (0, 0)."""
    return parse_mission(
        f"name: {name}\nframe: NED\nstart: [0, 0, -2]\n"
        f"reference: {{kind: polyline, points: [[0, 0, -2], [{length_m}, 0, -2]], speed_mps: 1.0}}\n"
        f"goal_radius_m: 0.3\ntimeout_s: {timeout_s}\nobstacles: {obstacles}\n{sensor}"
    )


def brain_for(mission, policies) -> Brain:
    return Brain(Reference.from_mission(mission), *policies, BrainConfig(max_speed_mps=mission.vehicle.max_speed_mps))


def oracle_for(mission) -> ReferenceFollower:
    return ReferenceFollower(Reference.from_mission(mission))


class Recorder:
    """Wraps an agent and keeps every observation it was handed."""

    def __init__(self, agent):
        self.agent = agent
        self.observations: list[Observation] = []
        self.resets = 0

    def reset(self):
        self.resets += 1
        self.observations.clear()
        self.agent.reset()

    def step(self, observation):
        self.observations.append(observation)
        return self.agent.step(observation)


class Hover:
    """An agent that commands zero velocity."""

    name = "hover"

    def reset(self):
        pass

    def step(self, observation):
        return Decision(np.zeros(3), 0.0, "hold", math.nan, "test", timings=StepTimings())


BOX_ON_LINE = "[{kind: box, center: [4, 0, -2.5], size: [0.8, 2.0, 5.0]}]"


# ---- the runner ------------------------------------------------------------------------------------


def test_agents_satisfy_the_protocol(policies):
    mission = line_mission()
    assert isinstance(oracle_for(mission), Agent)
    assert isinstance(brain_for(mission, policies), Agent)


def test_oracle_flies_an_empty_world_to_the_goal():
    mission = line_mission(5.0)
    result = fly(mission, oracle_for(mission))
    m = result.metrics
    assert result.end_reason == "goal" and m.success and not m.collided
    assert m.min_clearance_m is None and m.switches == 0 and m.agent == "oracle"
    # The reference takes 5 s; the goal radius (0.3 m) is reached a little before its end.
    assert 4.4 <= m.T_exec_s <= 5.5
    assert m.M_dev_m < 0.2  # the take-off hands over within 0.15 m of the start
    assert 4.4 <= m.L_traj_m <= 5.2
    # Spawned on the ground below the start, climbed there first; the clock ran from the arrival.
    assert np.allclose(result.positions_ned[0], [0.0, 0.0, 0.0])
    assert result.start_time_s > 1.5 and result.step_times_s[0] == pytest.approx(result.start_time_s)
    assert np.linalg.norm(result.positions_ned[-1] - mission.goal_ned) <= mission.goal_radius_m
    assert np.linalg.norm(result.positions_ned[-2] - mission.goal_ned) > mission.goal_radius_m  # ends at the first
    # Dense samples: one per 0.01 s model step; one control step per 0.04 s.
    assert np.allclose(np.diff(result.times_s), 0.01)
    assert np.allclose(np.diff(result.step_times_s), 0.04)
    assert len(result.policy) == len(result.step_ms) == len(result.step_times_s) == len(result.commands_ned)
    assert result.realtime_factor > 5.0


def test_brain_flies_an_empty_world_with_onnx_policies(policies):
    mission = line_mission(6.0)
    result = fly(mission, brain_for(mission, policies))
    m = result.metrics
    assert result.end_reason == "goal" and m.success and m.agent == "dual"
    assert 5.0 <= m.T_exec_s <= 7.5  # a 6 s reference
    assert m.M_dev_m < 0.3
    assert set(result.policy) == {"trt"} and m.switches == 0
    assert m.step_ms_p50 > 0.0 and np.all(result.step_ms > 0.0)
    speeds = np.linalg.norm(result.commands_ned, axis=1)
    assert speeds.max() <= 1.5 + 1e-9 and np.all(
        np.linalg.norm(np.diff(result.commands_ned, axis=0), axis=1) <= 0.08 + 1e-9
    )


def test_oracle_crashes_into_an_obstacle_on_the_line():
    mission = line_mission(8.0, BOX_ON_LINE)
    result = fly(mission, oracle_for(mission))
    m = result.metrics
    assert result.end_reason == "collision" and m.collided and not m.success
    world = World.from_mission(mission)
    clearance = world.clearance(result.positions_ned, result.times_s)
    assert clearance[-1] < 0.25 and np.all(clearance[:-1] >= 0.25)  # ends at the first sample that hits
    assert result.positions_ned[-1][0] == pytest.approx(4.0 - 0.4 - 0.25, abs=0.03)  # the box's south face
    assert m.min_clearance_m == pytest.approx(clearance.min())


def test_brain_hands_over_to_cva_in_front_of_an_obstacle(policies):
    mission = line_mission(8.0, BOX_ON_LINE, timeout_s=12)
    result = fly(mission, brain_for(mission, policies))
    assert "cva" in result.policy and result.metrics.switches >= 1
    first_cva = result.policy.index("cva")
    # It hands over in front of the box, within the heuristic's 1.5 m trigger range of its face.
    north = result.step_positions_ned[first_cva, 0]
    assert 3.6 - 1.5 - 0.5 < north < 3.6
    assert result.heuristic[first_cva] < 0.0
    assert result.end_reason in ("goal", "collision", "timeout")


def test_timeout_ends_the_flight_after_the_missions_timeout():
    mission = line_mission(4.0, timeout_s=3)  # the reference takes 4 s at 1 m/s; the vehicle could fly 4.5 m
    result = fly(mission, oracle_for(mission))
    assert result.end_reason == "timeout" and not result.metrics.success and not result.metrics.collided
    assert result.end_time_s - result.start_time_s == pytest.approx(3.0, abs=0.05)
    assert result.metrics.T_exec_s == pytest.approx(3.0, abs=0.05)
    hover = fly(mission, Hover())
    assert hover.end_reason == "timeout" and hover.metrics.agent == "hover"
    assert hover.metrics.L_traj_m < 0.2 and set(hover.policy) == {"hold"}


def test_observations_are_the_true_state_and_the_latest_complete_scan():
    mission = line_mission(4.0, BOX_ON_LINE.replace("[4, 0", "[3, 2.5"), sensor="sensor: {rate_hz: 10}")
    recorder = Recorder(oracle_for(mission))
    result = fly(mission, recorder)
    observations = recorder.observations
    assert recorder.resets == 1 and len(observations) == len(result.step_times_s)
    first = observations[0]
    assert first.reference_time_s == 0.0 and first.t_s == pytest.approx(result.start_time_s)
    assert np.linalg.norm(first.position_ned - mission.start_ned) <= 0.15
    assert np.linalg.norm(first.velocity_ned) < 0.2
    for o, t, p in zip(observations, result.step_times_s, result.step_positions_ned, strict=True):
        assert o.t_s == t and o.reference_time_s == pytest.approx(t - result.start_time_s)
        assert np.array_equal(o.position_ned, p)
        i = int(np.argmin(np.abs(result.times_s - t)))
        assert np.array_equal(result.positions_ned[i], o.position_ned)  # the true state at that instant
        assert o.cloud is not None and o.cloud.capture_time_s <= o.t_s + 1e-12
        assert o.t_s - o.cloud.capture_time_s < 0.1 + 1e-9  # the latest of the 10 Hz scans
        assert abs(np.linalg.norm(o.quaternion_wxyz) - 1.0) < 1e-9
    capture = np.array([o.cloud.capture_time_s for o in observations])
    assert np.all(np.diff(capture) >= 0.0) and len(np.unique(capture)) >= 0.9 * (capture[-1] - capture[0]) * 10
    assert any(len(o.cloud.points_sensor) > 100 for o in observations)  # the box is seen
    # Each cloud is the scan of the true pose at its capture time, as a LiDAR there would take it.
    lidar = LidarSimulator(World.from_mission(mission), LidarConfig.from_mission(mission))
    for o in observations[::10]:
        i = int(np.argmin(np.abs(result.times_s - o.cloud.capture_time_s)))
        assert result.times_s[i] == o.cloud.capture_time_s
        again = lidar.scan(result.positions_ned[i], result.quaternions_wxyz[i], result.times_s[i])
        assert np.array_equal(again.points_sensor, o.cloud.points_sensor)


def test_same_seed_same_flight_and_other_seeds_differ(policies):
    mission = line_mission(
        6.0, BOX_ON_LINE, timeout_s=8, sensor="sensor: {rate_hz: 10, range_noise_m: 0.02, dropout: 0.1}"
    )
    brain = brain_for(mission, policies)
    a = fly(mission, brain, seed=3, start_jitter_m=0.3)
    b = fly(mission, brain, seed=3, start_jitter_m=0.3)
    for field in ("times_s", "positions_ned", "velocities_ned", "step_times_s", "commands_ned", "heuristic"):
        assert np.array_equal(getattr(a, field), getattr(b, field), equal_nan=True), field
    assert a.policy == b.policy and a.end_reason == b.end_reason and a.start_time_s == b.start_time_s
    da, db = a.metrics.to_dict(), b.metrics.to_dict()
    for key in ("step_ms_p50", "step_ms_p99"):
        da.pop(key), db.pop(key)
    assert da == db
    c = fly(mission, brain, seed=4, start_jitter_m=0.3)
    n = min(len(a.positions_ned), len(c.positions_ned))
    assert not np.array_equal(a.positions_ned[:n], c.positions_ned[:n])
    # Without jitter the seed still reaches the flight, through the LiDAR's noise and dropout.
    rd, re_ = Recorder(brain), Recorder(brain)
    d, e = fly(mission, rd, seed=3), fly(mission, re_, seed=4)
    assert np.array_equal(d.positions_ned[0], e.positions_ned[0]) and d.start_time_s == e.start_time_s
    cloud_d, cloud_e = rd.observations[0].cloud.points_sensor, re_.observations[0].cloud.points_sensor
    assert cloud_d.shape != cloud_e.shape or not np.array_equal(cloud_d, cloud_e)
    # The jitter moves the spawn by at most start_jitter_m, horizontally, and is seeded.
    homes = np.array([spawn_position(mission, s, 0.3) for s in range(50)])
    assert np.all(homes[:, 2] == 0.0) and np.all(np.linalg.norm(homes[:, :2], axis=1) <= 0.3 + 1e-12)
    assert len(np.unique(homes[:, 0])) == 50 and np.array_equal(homes[7], spawn_position(mission, 7, 0.3))
    assert np.array_equal(a.positions_ned[0], spawn_position(mission, 3, 0.3))


def test_metrics_json_has_exactly_the_design_keys():
    mission = line_mission(3.0, BOX_ON_LINE.replace("[4, 0", "[1.5, 3"))
    result = fly(mission, oracle_for(mission), seed=5)
    run = json.loads(result.metrics.to_json())
    assert set(run) == set(METRIC_KEYS) | {"mission", "agent", "seed"}
    assert len(METRIC_KEYS) == 9 and run["mission"] == "line" and run["seed"] == 5 and run["success"] is True


def test_jsbsim_model_flies_the_same_mission():
    mission = line_mission(3.0)
    result = fly(mission, oracle_for(mission), fdm="jsbsim")
    assert result.end_reason == "goal" and result.metrics.success and result.fdm == "jsbsim"
    assert np.allclose(np.diff(result.times_s), 0.004)
    assert np.allclose(np.diff(result.step_times_s), 0.04)


def test_bad_arguments_and_the_wall_limit():
    mission = line_mission()
    with pytest.raises(ValueError, match="unknown vehicle model 'gazebo'"):
        fly(mission, oracle_for(mission), fdm="gazebo")
    with pytest.raises(ValueError, match="whole number of simple model steps"):
        fly(mission, oracle_for(mission), control_period_s=0.025)
    with pytest.raises(ValueError, match="start_jitter_m"):
        fly(mission, oracle_for(mission), start_jitter_m=-1.0)
    result = fly(mission, oracle_for(mission), max_wall_s=0.0)
    assert result.end_reason == "wall_limit" and not result.metrics.success and result.start_time_s is None


# ---- generated worlds ------------------------------------------------------------------------------


def horizontal_surface_distance(obstacle, xy):
    c = np.array(obstacle.center[:2])
    if obstacle.kind == "cylinder":
        return float(np.linalg.norm(np.asarray(xy) - c) - obstacle.radius_m)
    world = World.from_mission(line_mission(3.0, f"[{json.dumps(obstacle.model_dump(exclude={'velocity_mps'}))}]"))
    return float(world.clearance(np.array([xy[0], xy[1], -2.0])))


def test_generators_are_deterministic_for_a_seed():
    for spec in ("forest:density=4,length=20,radius=0.3,seed=7", "mixed:density=4,seed=2"):
        a, b = generate_mission(spec), generate_mission(spec)
        assert a == b and mission_to_yaml(a) == mission_to_yaml(b)
        other = generate_mission(spec.replace("seed=", "seed=1"))
        assert other.obstacles != a.obstacles and other.name != a.name
    assert generate("forest", {"seed": 7, "density": 4}) == generate_mission("forest:density=4,seed=7")


def test_forest_has_the_requested_density_length_and_clearances():
    mission = generate_mission("forest:density=6,length=20,radius=0.25,seed=11")
    assert mission.reference.kind == "polyline" and mission.reference.points == [[0.0, 0.0, -2.0], [20.0, 0.0, -2.0]]
    assert Reference.from_mission(mission).length_m == pytest.approx(20.0)
    assert len(mission.obstacles) == round(6 * 20 * 8 / 100)  # density per 100 m^2 of the 8 m band
    assert mission.reference.speed_mps == 1.0 and mission.goal_radius_m == 0.3
    assert mission.timeout_s == pytest.approx(3 * 20.0 + 20.0) and mission.start == [0.0, 0.0, -2.0]
    for o in mission.obstacles:
        assert o.kind == "cylinder" and o.radius_m == 0.25 and o.height_m == 5.0 and o.center[2] == -2.5
        assert 0.0 <= o.center[0] <= 20.0 and abs(o.center[1]) <= 4.0
        for end in ([0.0, 0.0], [20.0, 0.0]):
            assert horizontal_surface_distance(o, end) >= 1.0
    world = World.from_mission(mission)
    assert world.clearance(mission.start_ned) >= 0.8 and world.clearance(mission.goal_ned) >= 0.8
    assert world.clearance(np.array([0.0, 0.0, -0.1])) >= 0.8  # the climb column too
    assert passage_exists(mission, 8.0)
    density = [len(generate_mission(f"forest:density={d},seed=1").obstacles) for d in (0, 2, 10)]
    assert density == [0, round(2 * 1.6), round(10 * 1.6)]


def test_mixed_has_boxes_and_cylinders_along_a_spline():
    mission = generate_mission("mixed:density=5,length=25,waypoints=3,seed=4")
    reference = Reference.from_mission(mission)
    assert mission.reference.kind == "spline" and len(mission.reference.points) == 5
    assert mission.reference.points[0] == [0.0, 0.0, -2.0] and mission.reference.points[-1] == [25.0, 0.0, -2.0]
    assert all(p[2] == -2.0 and abs(p[1]) <= 3.0 for p in mission.reference.points)
    assert len(mission.obstacles) == round(5 * reference.length_m * 8 / 100)
    assert {o.kind for o in mission.obstacles} == {"box", "cylinder"}
    assert mission.timeout_s == pytest.approx(3 * reference.duration_s + 20.0, abs=1e-4)
    for o in mission.obstacles:
        assert o.center[2] == -2.5 and (o.size[2] if o.kind == "box" else o.height_m) == 5.0
        if o.kind == "box":
            assert all(0.3 <= s <= 1.5 for s in o.size[:2])
        else:
            assert 0.15 <= o.radius_m <= 0.75
        assert reference.distance_to_path(np.array(o.center[:2] + [-2.0])) <= 4.0 + 1e-6
        for end in ([0.0, 0.0], [25.0, 0.0]):
            assert horizontal_surface_distance(o, end) >= 1.0 - 1e-4  # float32 in Open3D
    world = World.from_mission(mission)
    assert world.clearance(mission.start_ned) >= 0.8 and world.clearance(mission.goal_ned) >= 0.8
    assert passage_exists(mission, 8.0)


def test_generated_missions_round_trip_through_yaml(tmp_path):
    for spec in ("forest:density=5,seed=3", "mixed:seed=8"):
        mission = generate_mission(spec)
        text = mission_to_yaml(mission)
        assert parse_mission(text) == mission
        path = tmp_path / f"{mission.name}.yaml"
        path.write_text(text, encoding="utf-8")
        loaded = load_mission(path)
        assert loaded.obstacles == mission.obstacles and loaded.reference == mission.reference
        assert "Regenerate" in text and spec.split(":")[0] in mission.description


def test_the_command_line_writes_a_mission_that_loads_back(tmp_path, capsys):
    from sitl.harness.generate import main

    out = tmp_path / "gen" / "forest.yaml"
    assert main(["forest:density=3,length=10,seed=2", "--out", str(out)]) == 0
    assert load_mission(out).obstacles == generate_mission("forest:density=3,length=10,seed=2").obstacles
    assert "python -m sitl.harness.generate 'forest:density=3.0,length=10.0" in out.read_text()
    assert main(["forest:colour=red"]) == 2
    assert "unknown key 'colour'" in capsys.readouterr().err


def test_the_gap_rule():
    """Two cylinders across the line: accepted with a 1.2 m gap between them, refused with 0.8 m."""

    def across(gap_m):
        r = 1.0
        y = gap_m / 2.0 + r
        walls = (
            f"[{{kind: cylinder, center: [5, {y}, -2.5], radius_m: {r}, height_m: 5}}, "
            f"{{kind: cylinder, center: [5, {-y}, -2.5], radius_m: {r}, height_m: 5}}]"
        )
        return line_mission(10.0, walls)

    # In a band 4.8 m wide the 0.8 m gap's cylinders reach its edges (2.4 m each side of the line).
    assert passage_exists(across(1.2), 4.8)
    assert not passage_exists(across(0.8), 4.8)
    assert passage_exists(across(0.8), 8.0)  # a band wide enough to go round the outside
    # A forest too dense to leave a gap is refused after its redraws.
    with pytest.raises(ValueError, match="lower the density"):
        generate_mission("forest:density=200,length=4,width=2.5,radius=0.2,seed=0")


def test_a_generated_forest_flies():
    mission = generate_mission("forest:density=3,length=6,seed=5")
    result = fly(mission, oracle_for(mission))
    assert result.end_reason in ("goal", "collision") and result.metrics.mission == mission.name


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("maze:density=1", "unknown generator 'maze'.*expected one of: forest, mixed"),
        ("forest:densty=4", r"unknown key 'densty'; accepted keys \(with defaults\): density=4.0, length=20.0"),
        ("forest:density=four", r"density='four' is not a number; expected a number >= 0"),
        ("forest:radius=0", r"radius='0' is out of range; expected a number > 0"),
        ("forest:seed=1.5", r"seed='1.5' is not an integer"),
        ("forest:density", r"bad item 'density'.*expected key=value; accepted keys: density=4.0"),
        ("forest:density=4,density=5", "given twice"),
        ("mixed:size_min=2,size_max=1", "size_min"),
        ("forest:length=nan", "out of range"),
        ("", "empty generator spec"),
    ],
)
def test_bad_specs_raise_a_clear_error(spec, message):
    with pytest.raises(ValueError, match=message):
        parse_generate_spec(spec)


def test_spec_parsing_fills_in_defaults():
    kind, params = parse_generate_spec("forest:density=4,length=20,radius=0.3,seed=7")
    assert kind == "forest" and params == {"density": 4.0, "length": 20.0, "radius": 0.3, "width": 8.0, "seed": 7}
    assert isinstance(params["seed"], int)
    kind, params = parse_generate_spec("mixed")
    assert params == {k: p.default for k, p in KINDS["mixed"].items()}
