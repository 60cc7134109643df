"""The baseline local planners (policies/baselines.py): the potential field ("apf") and the sampling MPC
("optim"), flown in-process on the `simple` model through real missions, LiDAR scans and perception,
and stepped directly on hand-built observations for the refusals and the limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flight.mission import parse_mission
from perception.cloud import Cloud
from policies.baselines import (
    BASELINES,
    ApfConfig,
    MpcConfig,
    PotentialFieldAgent,
    SamplingMpcAgent,
    make_baseline,
)
from policies.brain import BrainConfig, Observation
from policies.reference import Reference
from sitl.harness.episode import Agent, fly
from sitl.harness.generate import generate

LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
MAX_CHANGE_MPS = 0.08  # max_accel_mps2 * period_s = 2.0 * 0.04
CYLINDER_ON_LINE = "[{kind: cylinder, center: [6, 0, -2.5], radius_m: 0.4, height_m: 5.0}]"


def line_mission(length_m: float = 12.0, obstacles: str = "[]", sensor: str = "") -> tuple:
    """A straight line north at 2 m altitude from (0, 0), flown at 1 m/s; and its reference."""
    mission = parse_mission(
        "name: line\nframe: NED\nstart: [0, 0, -2]\n"
        f"reference: {{kind: polyline, points: [[0, 0, -2], [{length_m}, 0, -2]], speed_mps: 1.0}}\n"
        f"goal_radius_m: 0.3\ntimeout_s: 40\nobstacles: {obstacles}\n{sensor}"
    )
    return mission, Reference.from_mission(mission)


def wall(north_m: float, half_width_m: float = 1.5) -> np.ndarray:
    """Points of a wall across the path, north_m ahead, in the sensor frame of a level vehicle."""
    e, d = np.meshgrid(np.arange(-half_width_m, half_width_m, 0.04), np.arange(-0.4, 0.4, 0.05))
    return np.stack([np.full(e.size, north_m), e.ravel(), d.ravel()], axis=1).astype(np.float32)


def obs(t=1.0, position=(0.0, 0.0, -2.0), velocity=(0.0, 0.0, 0.0), points=None, captured=None, q=LEVEL):
    cloud = None if points is None else Cloud(points, t if captured is None else captured, 0)
    return Observation(t, t, np.array(position, float), np.array(velocity, float), np.asarray(q, float), cloud)


def assert_within_limits(commands: np.ndarray, max_speed_mps: float = 1.5) -> None:
    commands = np.asarray(commands, dtype=float)
    assert np.all(np.isfinite(commands))
    assert np.linalg.norm(commands, axis=1).max() <= max_speed_mps + 1e-9
    steps = np.diff(np.vstack([np.zeros(3), commands]), axis=0)  # the first from rest
    assert np.linalg.norm(steps, axis=1).max() <= MAX_CHANGE_MPS + 1e-9


@pytest.fixture(scope="module")
def cylinder_flights():
    """Each baseline flown once on the line with a cylinder in the middle (shared by several tests)."""
    mission, reference = line_mission(12.0, CYLINDER_ON_LINE)
    return {name: fly(mission, make_baseline(name, reference), seed=3) for name in BASELINES}


# ---- construction ----------------------------------------------------------------------------------


def test_make_baseline_builds_both_and_refuses_others():
    _, reference = line_mission()
    apf, optim = make_baseline("apf", reference), make_baseline("optim", reference)
    assert isinstance(apf, PotentialFieldAgent) and apf.name == "apf"
    assert isinstance(optim, SamplingMpcAgent) and optim.name == "optim"
    assert isinstance(apf, Agent) and isinstance(optim, Agent)
    assert 48 <= optim.n_candidates <= 96
    with pytest.raises(ValueError, match="unknown baseline 'dual'"):
        make_baseline("dual", reference)
    with pytest.raises(ValueError, match="unknown baseline 'dual-guarded'"):
        make_baseline("dual-guarded", reference)
    guarded = make_baseline("apf-guarded", reference)
    assert isinstance(guarded, PotentialFieldAgent) and guarded.name == "apf-guarded" and guarded.envelope
    assert make_baseline("optim-guarded", reference).name == "optim-guarded" and apf.name == "apf"
    with pytest.raises(ValueError, match="ApfConfig"):
        ApfConfig(carrot_blend=1.5)
    with pytest.raises(ValueError, match="MpcConfig"):
        MpcConfig(hard_m=1.2, soft_m=1.0)


# ---- flights ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", BASELINES)
def test_baseline_flies_around_a_cylinder_on_the_line(cylinder_flights, name):
    result = cylinder_flights[name]
    m = result.metrics
    assert result.end_reason == "goal" and m.success and not m.collided, (result.end_reason, m)
    assert m.min_clearance_m is not None and m.min_clearance_m > 0.25
    assert m.agent == name and set(result.policy) == {name}  # every step acted; none held
    assert m.M_dev_m > 0.3  # it did leave the line to get round
    assert np.all(result.step_ms > 0.0) and m.step_ms_p50 is not None
    print(
        f"\n{name} cylinder: clearance {m.min_clearance_m:.2f} m, M_dev {m.M_dev_m:.2f} m, T_exec {m.T_exec_s:.1f} s,"
        f" step p50 {m.step_ms_p50:.2f} ms p99 {m.step_ms_p99:.2f} ms"
    )


@pytest.mark.parametrize("name", BASELINES)
def test_commands_respect_the_speed_and_change_limits(cylinder_flights, name):
    assert_within_limits(cylinder_flights[name].commands_ned)


@pytest.mark.parametrize("name", BASELINES)
def test_baseline_tracks_a_line_in_an_empty_world(name):
    mission, reference = line_mission(10.0)
    result = fly(mission, make_baseline(name, reference))
    m = result.metrics
    assert result.end_reason == "goal" and m.success
    assert m.M_dev_m < 0.3
    assert 8.5 <= m.T_exec_s <= 11.5  # a 10 s reference
    assert_within_limits(result.commands_ned)


@pytest.mark.parametrize("name", BASELINES)
def test_same_seed_same_flight(cylinder_flights, name):
    """Deterministic: the same mission, seed and (reset) agent give the same trajectory, bit for bit,
    here with the LiDAR's noise and dropout on."""
    noisy = "sensor: {range_noise_m: 0.02, dropout: 0.1}"
    mission, reference = line_mission(8.0, CYLINDER_ON_LINE.replace("[6, 0", "[4, 0.1"), noisy)
    agent = make_baseline(name, reference)
    a = fly(mission, agent, seed=7)
    b = fly(mission, agent, seed=7)
    for field in ("times_s", "positions_ned", "step_positions_ned", "commands_ned", "heuristic"):
        assert np.array_equal(getattr(a, field), getattr(b, field), equal_nan=True), field
    assert a.policy == b.policy and a.end_reason == b.end_reason == "goal"
    # And a fresh agent flies the module's cylinder flight again to the same bits.
    mission, reference = line_mission(12.0, CYLINDER_ON_LINE)
    again = fly(mission, make_baseline(name, reference), seed=3)
    assert np.array_equal(again.positions_ned, cylinder_flights[name].positions_ned)
    assert np.array_equal(again.commands_ned, cylinder_flights[name].commands_ned)


@pytest.mark.parametrize("name", BASELINES)
def test_generated_forest(name):
    """A generated forest (seed 1000): reported, not asserted beyond the flight's sanity."""
    mission = generate("forest", {"seed": 1000})
    result = fly(mission, make_baseline(name, Reference.from_mission(mission)))
    m = result.metrics
    assert result.end_reason in ("goal", "collision", "timeout") and m.agent == name
    assert_within_limits(result.commands_ned)
    p50, p99 = np.percentile(result.step_ms, [50, 99])
    print(
        f"\n{name} forest seed 1000: {result.end_reason}, success {m.success}, clearance {m.min_clearance_m:.2f} m,"
        f" M_dev {m.M_dev_m:.2f} m, T_exec {m.T_exec_s:.1f} s, step p50 {p50:.2f} ms p99 {p99:.2f} ms"
    )


# ---- one step at a time ----------------------------------------------------------------------------


@pytest.mark.parametrize("name", BASELINES)
def test_no_cloud_stale_cloud_bad_state_and_bad_cloud_hold(name):
    _, reference = line_mission(20.0)
    agent = make_baseline(name, reference)
    d = agent.step(obs(points=None))
    assert d.acting == "hold" and "no cloud" in d.reason and not d.velocity_ned.any() and math.isnan(d.heuristic)
    d = agent.step(obs(t=2.0, points=wall(3.0), captured=1.6))
    assert d.acting == "hold" and "stale" in d.reason and d.cloud_age_s == pytest.approx(0.4)
    d = agent.step(obs(velocity=(np.nan, 0, 0), points=wall(3.0)))
    assert d.acting == "hold" and "non-finite" in d.reason
    d = agent.step(obs(points=np.zeros((5, 2), np.float32)))
    assert d.acting == "hold" and "bad cloud" in d.reason
    d = agent.step(obs(points=wall(3.0), captured=0.75))  # 0.25 s old: still fresh
    assert d.acting == name and d.reason == "" and d.cloud_age_s == pytest.approx(0.25)
    assert 0.0 < np.linalg.norm(d.velocity_ned) <= MAX_CHANGE_MPS + 1e-9  # from the hold's zero
    assert d.heuristic == pytest.approx(math.pi)  # at rest the heading is undefined: pi
    # A hold mid-flight zeroes the command, as the Brain's does.
    d = agent.step(obs(t=1.04, points=wall(3.0), captured=0.5))
    assert d.acting == "hold" and not d.velocity_ned.any()


@pytest.mark.parametrize("name", BASELINES)
def test_nan_points_are_dropped_and_counted(name):
    _, reference = line_mission(20.0)
    points = wall(3.0)
    points[::7] = np.nan
    d = make_baseline(name, reference).step(obs(points=points))
    assert d.dropped_points == int((~np.isfinite(points)).any(axis=1).sum()) > 100
    assert d.acting == name and np.all(np.isfinite(d.velocity_ned))


@pytest.mark.parametrize("name", ["apf", "optim"])  # the guarded ones brake at once (the next test)
def test_a_wall_ahead_stops_the_approach(name):
    """A vehicle on its reference, flying north at 1 m/s, with a wall 0.6 m ahead (0.35 m of margin
    beyond the collision distance) at every step: the command stops closing on it, within the limits.
    The same agent with the wall 3.9 m ahead (at the LiDAR's edge) speeds up along the reference."""
    _, reference = line_mission(20.0)
    near, far = make_baseline(name, reference), make_baseline(name, reference)
    previous_near = previous_far = np.zeros(3)
    for k in range(30):
        t = 1.0 + 0.04 * k
        position = reference.position(t)
        d_near = near.step(obs(t=t, position=position, velocity=(1.0, 0, 0), points=wall(0.6)))
        d_far = far.step(obs(t=t, position=position, velocity=(1.0, 0, 0), points=wall(3.9)))
        for d, prev in ((d_near, previous_near), (d_far, previous_far)):
            assert np.linalg.norm(d.velocity_ned - prev) <= MAX_CHANGE_MPS + 1e-9
            assert np.linalg.norm(d.velocity_ned) <= 1.5 + 1e-9
        previous_near, previous_far = d_near.velocity_ned, d_far.velocity_ned
        assert d_near.heuristic < 0.0  # heading into the wall: in S_col, and reported
    assert previous_near[0] <= 0.05  # no longer closing on the wall
    assert previous_far[0] > 0.8


class StepClock:
    """A clock that advances by step_s at every call."""

    def __init__(self, step_s: float):
        self.step_s, self.calls = step_s, 0

    def __call__(self) -> float:
        self.calls += 1
        return self.calls * self.step_s


def test_timings_come_from_the_callers_timer():
    """The timer only reports: a clock that advances 1 ms per call gives 1 ms of perception and 1 ms of
    planning, and the same command as the default clock."""
    _, reference = line_mission(20.0)
    for cls in (PotentialFieldAgent, SamplingMpcAgent):
        agent = cls(reference, BrainConfig(), None, timer=StepClock(1e-3))
        d = agent.step(obs(points=wall(2.0)))
        assert d.timings.perception_ms == pytest.approx(1.0) and d.timings.policy_ms == pytest.approx(1.0)
        assert d.timings.total_ms == pytest.approx(2.0)
        assert np.array_equal(d.velocity_ned, cls(reference).step(obs(points=wall(2.0))).velocity_ned)


def test_max_speed_of_the_config_is_respected():
    mission, reference = line_mission(10.0)
    for name in BASELINES:
        result = fly(mission, make_baseline(name, reference, BrainConfig(max_speed_mps=0.9)))
        assert result.metrics.success
        assert_within_limits(result.commands_ned, 0.9)


@pytest.mark.parametrize("name", ["apf", "optim"])
def test_a_guarded_baseline_flies_inside_the_brake_guard(name):
    """NAME-guarded is the planner inside the dual agent's safety envelope: flying at 1.5 m/s at a wall
    0.9 m ahead, the guard cuts its command towards the wall (the step says guarded), where the planner
    alone leaves more of it; with no guard configured there is no envelope to fly in: refused."""
    _, reference = line_mission()
    plain, guarded = make_baseline(name, reference), make_baseline(f"{name}-guarded", reference)
    for agent in (plain, guarded):
        agent._command = np.array([1.5, 0.0, 0.0])
    o = obs(velocity=(1.5, 0.0, 0.0), points=wall(0.9))
    d_plain, d_guarded = plain.step(o), guarded.step(o)
    assert d_guarded.guarded and not d_plain.guarded
    assert d_guarded.velocity_ned[0] < d_plain.velocity_ned[0] - 0.05
    assert d_guarded.acting == f"{name}-guarded"
    with pytest.raises(ValueError, match="needs BrainConfig.guard"):
        make_baseline(f"{name}-guarded", reference, BrainConfig(guard=None))
