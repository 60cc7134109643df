"""The mission's phase machine (flight/phases.py), the one the flight loop and the bench's episodes share:
its transitions on their boundary values, the timeouts, the goal, the hold and the landing hand-off."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from mavsdk.plugins.telemetry import FlightMode

from flight.loop import FlightLoop, TickTiming
from flight.mission import load_mission
from flight.phases import (
    ARRIVAL_DISTANCE_M,
    ARRIVAL_SPEED_MPS,
    TIME_EPS_S,
    MissionPhases,
    PhaseUpdate,
    arrived,
)
from policies.brain import BrainConfig, Decision, StepTimings
from tests.conftest import MISSIONS_DIR


@dataclass
class FakeMission:
    """What the machine reads of a mission; values chosen so that the boundaries are exact in binary."""

    start: tuple = (0.0, 0.0, -2.0)
    goal: tuple = (8.0, 0.0, -2.0)
    goal_radius_m: float = 0.5
    timeout_s: float = 10.0

    @property
    def start_ned(self) -> np.ndarray:
        return np.array(self.start, dtype=float)

    @property
    def goal_ned(self) -> np.ndarray:
        return np.array(self.goal, dtype=float)


HOME = np.array([0.0, 0.0, 0.0])  # 2 m below the start: the climb's limit is 30 + 2 x 2 = 34 s
STILL = np.zeros(3)
START = np.array([0.0, 0.0, -2.0])
GOAL = np.array([8.0, 0.0, -2.0])


def bench(**kw) -> MissionPhases:
    """As the episode builds it: no hold, straight to the start, its clock from 0."""
    return MissionPhases(FakeMission(**kw), HOME, 0.0)


def flight(**kw) -> MissionPhases:
    """As the flight loop builds it: a 1 s hold at the goal, straight up first when 0.3 m aside."""
    return MissionPhases(FakeMission(**kw), HOME, 100.0, goal_hold_s=1.0, vertical_first_m=0.3)


def tracking(machine: MissionPhases, t_s: float = 1.0) -> MissionPhases:
    """The machine after an arrival at vehicle time t_s (its caller's clock at 100 + t_s)."""
    update = machine.climb(machine.started_s + t_s, t_s, START, STILL)
    assert update == PhaseUpdate("track", entered=True)
    return machine


# ---- arrival ---------------------------------------------------------------------------------------


def test_arrival_is_within_the_distance_inclusive_and_below_the_speed_exclusive():
    at_edge = START + [ARRIVAL_DISTANCE_M, 0.0, 0.0]
    beyond = START + [np.nextafter(ARRIVAL_DISTANCE_M, 1.0), 0.0, 0.0]
    slow = np.array([0.0, np.nextafter(ARRIVAL_SPEED_MPS, 0.0), 0.0])
    assert arrived(at_edge, STILL, START) and arrived(START, slow, START)
    assert not arrived(beyond, STILL, START)
    assert not arrived(START, np.array([0.0, ARRIVAL_SPEED_MPS, 0.0]), START)


def test_the_climb_arrives_on_the_boundary_and_starts_the_reference_clock_there():
    machine = bench()
    assert machine.reference_time(5.0) != machine.reference_time(5.0)  # nan before the start
    assert machine.climb(2.0, 2.0, START + [0.0, 0.0, 0.5], STILL) == PhaseUpdate("climb")
    update = machine.climb(3.5, 3.5, START + [ARRIVAL_DISTANCE_M, 0.0, 0.0], STILL)
    assert update.phase == "track" and update.entered and update.end is None
    assert machine.phase == "track" and machine.reference_t0_s == 3.5
    assert machine.reference_time(3.5) == 0.0 and machine.reference_time(4.0) == 0.5


def test_a_stale_state_does_not_arrive():
    machine = flight()
    assert machine.climb(101.0, 1.0, START, STILL, fresh=False) == PhaseUpdate("climb")
    assert machine.phase == "climb" and machine.reference_t0_s is None


# ---- the climb's timeout ---------------------------------------------------------------------------


def test_the_climb_times_out_after_its_limit_and_not_on_it():
    machine = bench()
    assert machine.climb_limit_s == 34.0
    low = START + [0.0, 0.0, 1.0]
    assert machine.climb(34.0, 34.0, low, STILL) == PhaseUpdate("climb")
    update = machine.climb(34.01, 34.01, low, STILL)
    assert update == PhaseUpdate("climb", end="timeout") and machine.end == "timeout"
    with pytest.raises(RuntimeError, match="already ended"):
        machine.climb(34.02, 34.02, START, STILL)


def test_an_arrival_on_the_climbs_last_instant_wins_over_its_timeout():
    machine = bench()
    update = machine.climb(40.0, 40.0, START, STILL)
    assert update.phase == "track" and update.end is None


def test_the_climb_limit_counts_from_started_s_on_the_callers_clock():
    machine = flight()  # started at 100 on its clock
    low = START + [0.0, 0.0, 1.0]
    assert machine.climb(134.0, 0.0, low, STILL).end is None
    assert machine.climb(134.5, 0.0, low, STILL).end == "timeout"


# ---- the vertical leg (the flight loop's climb) ----------------------------------------------------


def test_a_start_aside_is_climbed_to_straight_up_first():
    home = np.array([1.0, 0.0, 0.0])
    machine = MissionPhases(FakeMission(), home, 0.0, goal_hold_s=1.0, vertical_first_m=0.3)
    assert machine.climb_target().tolist() == [1.0, 0.0, -2.0]
    on_leg = np.array([1.0, 0.0, -1.5])  # 0.5 m below the start's height
    assert machine.climb(1.0, 1.0, on_leg, STILL) == PhaseUpdate("climb")
    at_edge = np.array([1.0, 0.0, -1.75])  # 0.25 m below: within 0.3 m of the height, the leg ends
    assert machine.climb(2.0, 2.0, at_edge, STILL, fresh=False) == PhaseUpdate("climb")  # not on a stale state
    assert machine.climb(3.0, 3.0, at_edge, STILL) == PhaseUpdate("climb", entered=True)
    assert machine.climb_target().tolist() == [0.0, 0.0, -2.0]
    assert machine.climb(4.0, 4.0, START, STILL).phase == "track"


def test_the_vertical_leg_ends_strictly_within_its_height():
    home = np.array([1.0, 0.0, 0.0])
    machine = MissionPhases(FakeMission(), home, 0.0, vertical_first_m=0.25)
    assert machine.climb(1.0, 1.0, np.array([1.0, 0.0, -1.75]), STILL) == PhaseUpdate("climb")  # 0.25 m: not yet
    assert machine.climb(2.0, 2.0, np.array([1.0, 0.0, -1.875]), STILL).entered


def test_without_a_vertical_leg_the_climb_goes_straight_to_the_start():
    machine = MissionPhases(FakeMission(), np.array([1.0, 0.0, 0.0]), 0.0)
    assert machine.climb_target().tolist() == [0.0, 0.0, -2.0]


# ---- tracking: the goal and the timeout -------------------------------------------------------------


def test_the_goal_is_within_its_radius_inclusive():
    machine = tracking(bench())
    edge = GOAL - [0.5, 0.0, 0.0]
    outside = np.array([np.nextafter(7.5, 0.0), 0.0, -2.0])  # the next double further from the goal
    assert machine.within_goal(np.array([edge, outside, GOAL])).tolist() == [True, False, True]
    assert machine.track(2.0, 2.0, outside) == PhaseUpdate("track")
    update = machine.track(2.04, 2.04, edge)
    assert update == PhaseUpdate("track", end="goal") and machine.end == "goal"


def test_the_timeout_is_after_the_missions_timeout_and_not_on_it():
    machine = tracking(bench(), t_s=1.0)
    away = START
    assert machine.track(11.0, 11.0, away) == PhaseUpdate("track")  # reference time 10.0: on the timeout
    assert machine.track(11.0 + TIME_EPS_S / 2, 11.0 + TIME_EPS_S / 2, away).end is None  # the clock's slack
    assert machine.track(11.04, 11.04, away) == PhaseUpdate("track", end="timeout")


def test_the_goal_on_the_last_step_wins_over_the_timeout():
    machine = tracking(bench())
    assert machine.track(20.0, 20.0, GOAL).end == "goal"


def test_a_stale_position_never_reaches_the_goal_but_the_timeout_still_ends_the_flight():
    machine = tracking(flight())
    assert machine.track(105.0, 5.0, GOAL, fresh=False) == PhaseUpdate("track")
    assert machine.track(112.0, 12.0, GOAL, fresh=False).end == "timeout"


def test_without_a_position_only_the_timeout_is_asked():
    machine = tracking(bench())
    assert machine.track(5.0, 5.0, None) == PhaseUpdate("track")
    assert machine.goal_reached(5.01).end == "goal"  # a sample between the steps the caller tested


# ---- the hold at the goal and the landing hand-off (the flight loop) ------------------------------


def test_the_goal_starts_a_hold_that_is_over_on_its_end():
    machine = tracking(flight())
    update = machine.track(110.0, 10.0, GOAL)
    assert update == PhaseUpdate("hold_goal", entered=True) and machine.end is None
    assert machine.hold(110.5) == PhaseUpdate("hold_goal")
    assert not machine.hold(np.nextafter(111.0, 0.0)).landing_due
    assert machine.hold(111.0) == PhaseUpdate("hold_goal", landing_due=True)


@pytest.mark.parametrize(
    ("spot", "on_goal", "end"),
    [(None, False, "landing_blocked"), (GOAL, True, "goal")],
)
def test_the_landing_check_lands_on_the_goal_or_refuses(spot, on_goal, end):
    machine = tracking(flight())
    machine.track(110.0, 10.0, GOAL)
    assert machine.landing(111.0, spot, on_goal) == PhaseUpdate("hold_goal", end=end)


def test_a_spot_beside_the_goal_is_flown_to_within_its_time_limit():
    machine = tracking(flight())
    machine.track(110.0, 10.0, GOAL)
    spot = GOAL + [0.0, 1.5, 0.0]
    update = machine.landing(111.0, spot, on_goal=False)
    assert update == PhaseUpdate("relocate", entered=True)
    assert machine.relocate_until_s == 111.0 + 10.0 + 2.0 * 1.5
    assert machine.relocate(112.0, GOAL, STILL) == PhaseUpdate("relocate")
    assert machine.relocate(113.0, spot, STILL, fresh=False) == PhaseUpdate("relocate")  # stale: not arrived
    assert machine.relocate(114.0, spot + [0.125, 0.0, 0.0], STILL) == PhaseUpdate("relocate", end="goal")


def test_a_spot_not_reached_in_time_blocks_the_landing():
    machine = tracking(flight())
    machine.track(110.0, 10.0, GOAL)
    machine.landing(111.0, GOAL + [0.0, 1.0, 0.0], on_goal=False)
    assert machine.relocate(123.0, GOAL, STILL) == PhaseUpdate("relocate")  # on its limit: 111 + 10 + 2
    assert machine.relocate(123.04, GOAL, STILL) == PhaseUpdate("relocate", end="landing_blocked")


def test_an_update_for_another_phase_is_refused():
    machine = bench()
    with pytest.raises(RuntimeError, match="a track update in phase climb"):
        machine.track(1.0, 1.0, START)
    tracking(machine)
    with pytest.raises(RuntimeError, match="a hold_goal update in phase track"):
        machine.hold(2.0)


# ---- the flight loop on the machine (fakes for the link, the Brain and the log) -------------------


class _Telemetry:
    def __init__(self):
        self.position_ned, self.velocity_ned = np.zeros(3), np.zeros(3)
        self.quaternion_wxyz = np.array([1.0, 0.0, 0.0, 0.0])
        self.connected, self.armed, self.round_trip_s, self.age_s = True, True, float("nan"), 0.0
        self.flight_mode = FlightMode.OFFBOARD
        self.position_at_s, self.attitude_px4_s = 0.0, float("nan")  # when PX4 measured them (flight.link)

    def silence_s(self, now):
        return 0.0

    def position_age_s(self, now):
        return self.age_s


class _Link:
    url, stream_cut = "fake", False

    def __init__(self):
        self.telemetry, self.sent = _Telemetry(), []
        self.clock = type("Clock", (), {"now": staticmethod(lambda m: m + 1000.0)})()

    def set_velocity_ned(self, v, yaw):
        self.sent.append(("velocity", [float(x) for x in v]))

    def set_position_ned(self, p, yaw):
        self.sent.append(("position", [float(x) for x in p]))


class _Brain:
    def __init__(self):
        self.config, self.calls = BrainConfig(), []

    def reset(self):
        self.calls.append(("reset", None))

    def transit(self, obs, target, ground_z):
        return self._decide("transit", obs)

    def step(self, obs):
        return self._decide("step", obs)

    def _decide(self, kind, obs):
        self.calls.append((kind, obs.reference_time_s))
        return Decision(np.array([0.5, 0.0, 0.0]), 0.0, "trt", float("nan"), timings=StepTimings())


class _Log:
    def __init__(self):
        self.events, self.ticks = [], []

    def log_event(self, kind, **fields):
        self.events.append(kind if kind != "phase" else f"phase:{fields['phase']}")

    def log_tick(self, obs, decision, timing, **fields):
        self.ticks.append((fields["phase"], fields["command"]["kind"]))


def _flight_loop():
    mission = load_mission(MISSIONS_DIR / "curriculum_trt_lines.yaml")  # start (0, 0, -2), 30 s
    link, brain, log = _Link(), _Brain(), _Log()
    loop = FlightLoop(link, type("Clouds", (), {"latest": None})(), brain, mission, log)
    return loop, link, brain, log, mission


def _tick(loop, k):
    now = loop.phases.started_s + 0.04 * k
    return loop._tick(TickTiming(k, now, now, 0.0, 0.04, 0, 0))


def test_the_flight_loop_tracks_from_the_tick_that_arrives_and_holds_on_the_tick_at_the_goal():
    loop, link, brain, log, mission = _flight_loop()
    tel = link.telemetry
    tel.position_ned = np.array([0.0, 0.0, -1.0])
    assert _tick(loop, 0) is None and [kind for kind, _ in brain.calls] == ["transit"]
    tel.position_ned = np.array([0.0, 0.0, -1.9])  # within 0.15 m of the start, at rest: arrived
    assert _tick(loop, 1) is None
    assert loop.phase == "track" and brain.calls[1:] == [("reset", None), ("step", 0.0)]  # at reference time 0
    assert log.ticks[-1] == ("track", "velocity") and "phase:track" in log.events
    tel.position_ned = mission.goal_ned
    tel.age_s = 1.0  # a stale position at the goal is not the goal
    assert _tick(loop, 2) is None and loop.phase == "track" and link.sent[-1] == ("velocity", [0.0, 0.0, 0.0])
    tel.age_s = 0.0
    assert _tick(loop, 3) is None and loop.phase == "hold_goal"
    assert link.sent[-1] == ("position", mission.goal_ned.tolist()) and len(brain.calls) == 3  # no step at the goal
    k = 4
    while (outcome := _tick(loop, k)) is None:
        k += 1
    assert outcome.kind == "goal" and 3 + 25 <= k <= 3 + 26  # the 1 s hold, at 25 Hz (the clock's rounding)
    assert "landing_check" in log.events


def test_the_flight_loop_ends_on_the_timeout_without_commanding():
    loop, link, brain, log, mission = _flight_loop()
    link.telemetry.position_ned = np.array([0.0, 0.0, -2.0])
    _tick(loop, 0)
    sent = len(link.sent)
    outcome = _tick(loop, round(mission.timeout_s / 0.04) + 1)
    assert outcome.kind == "timeout" and "30 s" in outcome.message and len(link.sent) == sent
