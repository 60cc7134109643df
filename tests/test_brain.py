"""The decision core: Brain.step on hand-built clouds with real ONNX policies (analytic actors exported
through the same path as trained ones), checking the safety rules and the switch with look-ahead."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.cloud import Cloud
from policies.brain import Brain, BrainConfig, Observation, VelocityResponse
from policies.guard import GuardConfig, free_distance, speed_bound
from policies.observations import ObservationConfig
from policies.reference import Reference
from tests.policy_standins import standin_policies

CONFIG = ObservationConfig()
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    return standin_policies(tmp_path_factory.mktemp("models"), CONFIG)


def make_brain(policies, **config) -> Brain:
    reference = Reference(np.array([[0.0, 0.0, -2.0], [20.0, 0.0, -2.0]]), "polyline", 1.0)
    return Brain(reference, *policies, BrainConfig(**config))


def wall(north_m: float, half_width_m: float = 1.0) -> np.ndarray:
    """Points of a wall across the path, north_m ahead, in the sensor frame of a level vehicle."""
    e, d = np.meshgrid(np.arange(-half_width_m, half_width_m, 0.04), np.arange(-0.4, 0.4, 0.05))
    return np.stack([np.full(e.size, north_m), e.ravel(), d.ravel()], axis=1).astype(np.float32)


def obs(t=1.0, position=(0.0, 0.0, -2.0), velocity=(0.0, 0.0, 0.0), points=None, captured=None, q=LEVEL):
    cloud = None if points is None else Cloud(points, t if captured is None else captured, 0)
    return Observation(t, t, np.array(position, float), np.array(velocity, float), np.asarray(q, float), cloud)


def test_no_cloud_stale_cloud_and_bad_state_hold(policies):
    brain = make_brain(policies)
    d = brain.step(obs(points=None))
    assert d.acting == "hold" and "no cloud" in d.reason and not d.velocity_ned.any()
    d = brain.step(obs(t=2.0, points=wall(3.0), captured=1.6))
    assert d.acting == "hold" and "stale" in d.reason and d.cloud_age_s == pytest.approx(0.4)
    d = brain.step(obs(velocity=(np.nan, 0, 0), points=wall(3.0)))
    assert d.acting == "hold" and "non-finite" in d.reason
    d = brain.step(obs(points=wall(3.0), captured=0.75))  # 0.25 s old: still fresh
    assert d.acting == "trt"


def test_a_cloud_from_the_future_is_never_fresh(policies):
    """A capture time ahead of the observation's clock (a forged stamp, clocks that disagree) is refused
    like a stale one; within the tolerance (0.1 s) it is taken."""
    brain = make_brain(policies)
    d = brain.step(obs(t=1.0, points=wall(3.0), captured=1e6))
    assert d.acting == "hold" and "future" in d.reason and not d.velocity_ned.any()
    d = brain.step(obs(t=1.0, points=wall(3.0), captured=1.2))
    assert d.acting == "hold" and "future" in d.reason
    d = brain.step(obs(t=1.0, points=wall(3.0), captured=float("nan")))
    assert d.acting == "hold"
    d = brain.step(obs(t=1.0, points=wall(3.0), captured=1.05))
    assert d.acting == "trt"


def test_nan_points_are_dropped_and_counted(policies):
    brain = make_brain(policies)
    points = wall(3.0)
    points[::7] = np.nan
    points[1::11, 2] = np.inf
    d = brain.step(obs(points=points))
    assert d.dropped_points == int((~np.isfinite(points)).any(axis=1).sum()) > 100
    assert np.all(np.isfinite(d.velocity_ned)) and d.acting == "trt"


def test_commands_change_by_at_most_accel_times_period_and_respect_the_speed_limit(policies):
    brain = make_brain(policies, max_speed_mps=1.2)
    previous = np.zeros(3)
    for k in range(100):
        d = brain.step(obs(t=k * 0.04, position=(k * 0.04, 0, -2), velocity=tuple(previous), points=wall(10.0)))
        assert np.linalg.norm(d.velocity_ned - previous) <= 0.08 + 1e-9
        assert np.linalg.norm(d.velocity_ned) <= 1.2 + 1e-9
        previous = d.velocity_ned
    assert previous[0] > 0.2 and abs(previous[1]) < 1e-6  # it flew along the reference


def test_obstacle_ahead_hands_over_to_cva_which_keeps_control_until_the_lookahead_is_clear(policies):
    brain = make_brain(policies)
    # Flying north at 1 m/s towards a wall 1.2 m ahead: in S_col, pi_cva acts.
    d = brain.step(obs(velocity=(1.0, 0.0, 0.0), points=wall(1.2)))
    assert d.acting == "cva" and d.heuristic == pytest.approx(-9.0)
    # Now sliding east, the heading is clear, but pi_trt would turn back north into the wall: cva keeps it.
    d = brain.step(obs(t=1.04, velocity=(0.0, 0.8, 0.0), points=wall(1.2), captured=1.0))
    assert d.heuristic > 0.0 and d.acting == "cva"
    # The naive switch of the paper's eq. (a_simple) hands back at once.
    naive = make_brain(policies, naive_switch=True)
    naive.step(obs(velocity=(1.0, 0.0, 0.0), points=wall(1.2)))
    assert naive.step(obs(t=1.04, velocity=(0.0, 0.8, 0.0), points=wall(1.2), captured=1.0)).acting == "trt"
    # Past the end of the wall (it spans east -1..1 m; the vehicle is 2.5 m east of its middle): clear.
    d = brain.step(
        obs(
            t=1.08,
            position=(0.0, 2.5, -2.0),
            velocity=(0.0, 0.8, 0.0),
            points=wall(1.2, 1.0) - [0, 2.5, 0],
            captured=1.0,
        )
    )
    assert d.acting == "trt"


def test_the_brake_guard_brakes_a_vehicle_too_fast_for_the_wall_ahead(policies):
    # 1.4 m/s north with a wall 0.9 m ahead: more than the vehicle can stop from (policies.guard).
    fast = obs(velocity=(1.4, 0.0, 0.0), points=wall(0.9))
    guarded = make_brain(policies).step(fast)
    free = make_brain(policies, guard=None).step(fast)
    assert guarded.acting == free.acting == "cva"
    assert guarded.guarded and not free.guarded
    # Steady at 1.4 m/s the vehicle needs about 0.92 m to stop (policies.guard's stopping model), more
    # than the 0.6 m it has: the hardest brake, full speed away; the speed limit leaves no sidestep.
    g = GuardConfig()
    free_m = free_distance(wall(0.9).astype(float), np.array([1.0, 0, 0]), g.radius_m)
    assert 1.4 > speed_bound(free_m, g)
    np.testing.assert_allclose(guarded.velocity_ned, [-g.max_speed_mps, 0.0, 0.0], atol=1e-9)
    # Slow, the same wall changes nothing.
    slow = obs(velocity=(0.3, 0.0, 0.0), points=wall(0.9))
    assert not make_brain(policies).step(slow).guarded


def test_the_brakes_push_back_never_exceeds_the_speed_limit(policies):
    # 1.5 m/s north with a wall 0.4 m ahead: the bound is about 0, so the guard pushes the command back by
    # the whole 1.5 m/s excess, past the 1.2 m/s limit of this mission; the command sent stays within it.
    fast = obs(velocity=(1.5, 0.0, 0.0), points=wall(0.4))
    d = make_brain(policies, max_speed_mps=1.2).step(fast)
    free = make_brain(policies, guard=None, max_speed_mps=1.2).step(fast)
    assert d.guarded
    assert np.linalg.norm(d.velocity_ned) == pytest.approx(1.2, abs=1e-9)  # pushed to the limit, not past it
    assert d.velocity_ned[0] < -0.5  # braking: commanded away from the wall
    assert np.linalg.norm(free.velocity_ned) <= 1.2 + 1e-12


def test_same_inputs_same_decisions(policies):
    rng = np.random.default_rng(3)
    steps = [
        obs(
            t=k * 0.04,
            position=(k * 0.03, 0.1, -2),
            velocity=(0.8, 0.1, 0),
            points=(wall(1.0 + 0.1 * (k % 20)) + rng.normal(0, 0.01, (1, 3))).astype(np.float32),
        )
        for k in range(40)
    ]
    runs = []
    for _ in range(2):
        brain = make_brain(policies)
        runs.append([brain.step(o) for o in steps])
    for a, b in zip(*runs, strict=True):
        assert a.acting == b.acting and np.array_equal(a.velocity_ned, b.velocity_ned)
        assert a.heuristic == b.heuristic or (math.isnan(a.heuristic) and math.isnan(b.heuristic))
    assert {d.acting for d in runs[0]} == {"trt", "cva"}


def test_the_cloud_is_turned_by_the_attitude(policies):
    """A wall seen straight ahead by a vehicle yawed 90 deg is east of it: flying north is not blocked."""
    from perception.frames import euler_to_quat_wxyz

    brain = make_brain(policies)
    d = brain.step(obs(velocity=(1.0, 0.0, 0.0), points=wall(1.2), q=euler_to_quat_wxyz(0, 0, math.pi / 2)))
    assert d.acting == "trt" and d.heuristic > 0
    d = brain.step(obs(velocity=(0.0, 1.0, 0.0), points=wall(1.2), q=euler_to_quat_wxyz(0, 0, math.pi / 2)))
    assert d.acting == "cva"


def test_velocity_response_matches_the_simple_sitl_model():
    """The look-ahead's vehicle is the simple SITL model's velocity response."""
    from sitl.dynamics_simple import SimpleQuadModel
    from sitl.vehicle import Setpoint

    model = SimpleQuadModel()
    model.reset(np.array([0.0, 0.0, 0.0]))
    for _ in range(300):  # climb to 2 m and settle
        model.step(0.01, Setpoint(position_ned=np.array([0.0, 0.0, -2.0])), True)
    response = VelocityResponse()
    v = np.zeros(3)
    for _ in range(25):  # 1 s of a 1 m/s north command
        state = model.step(0.04, Setpoint(velocity_ned=np.array([1.0, 0.0, 0.0])), True)
        v = response.step(v, np.array([1.0, 0.0, 0.0]), 0.04)
        assert abs(state.velocity_ned[0] - v[0]) < 0.12


def test_single_agent_shares_the_refusals_and_tracks(tmp_path):
    from policies.brain import SingleAgent
    from tests.policy_standins import standin_single

    reference = Reference(np.array([[0.0, 0.0, -2.0], [20.0, 0.0, -2.0]]), "polyline", 1.0)
    agent = SingleAgent(reference, standin_single(tmp_path, CONFIG))
    assert agent.step(obs(points=None)).acting == "hold"
    assert agent.step(obs(t=2.0, points=wall(3.0), captured=1.6)).acting == "hold"
    points = wall(3.0)
    points[::5] = np.nan
    d = agent.step(obs(t=1.0, position=(0.0, 0.0, -2.0), points=points))
    # 1 s into a 1 m/s line q(t + 0.2 s) is 1.2 m north: tanh(6 x 1.2 / 3) of the 0.08 m/s step, northwards
    assert d.acting == "single" and d.dropped_points > 0
    np.testing.assert_allclose(d.velocity_ned, [CONFIG.action_scale_mps * math.tanh(2.4), 0.0, 0.0], atol=1e-6)
    with pytest.raises(ValueError, match="single policy"):
        SingleAgent(reference, standin_policies(tmp_path, CONFIG)[0])


def test_load_agent_refuses_missing_files_and_unknown_agents(tmp_path):
    from policies.brain import load_agent
    from policies.runtime import PolicyLoadError

    reference = Reference(np.array([[0.0, 0.0, -2.0], [20.0, 0.0, -2.0]]), "polyline", 1.0)
    with pytest.raises(PolicyLoadError):
        load_agent("dual", reference, tmp_path)
    with pytest.raises(ValueError, match="unknown agent"):
        load_agent("optimus", reference, tmp_path)
    standin_policies(tmp_path, CONFIG)
    assert load_agent("dual", reference, tmp_path).name == "dual"
