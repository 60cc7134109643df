"""The mission's phases, one definition for the flight loop (flight/loop.py, 25 Hz on the vehicle) and for
the bench's episode (sitl/harness/episode.py, in one process): so that what the bench measures is what the
vehicle flies.

Pure: no I/O, no clock, no asyncio. The caller reads its clocks and its vehicle state, hands them to the
machine before it commands anything, and commands what the phase it gets back says:

- "climb": to the mission's start (the flight loop: `Brain.transit` towards `climb_target()`, straight up
  first when the start is more than `vertical_first_m` aside from home; the bench: a position setpoint at
  the start, as PX4's take-off flies it). It ends when the vehicle has arrived (`arrived`: within
  ARRIVAL_DISTANCE_M of the start, inclusive, and slower than ARRIVAL_SPEED_MPS, on a fresh state, after the
  vertical leg): that instant, on the caller's vehicle clock, starts the reference clock, and tracking
  begins at once, on the same state. It gives up ("timeout") when more than CLIMB_LIMIT_S plus
  CLIMB_S_PER_M seconds per metre from home to the start have passed since `started_s`. Arrival is
  checked first: a vehicle that arrives on the last instant has arrived.
- "track": the decision core flies the reference. At each control step the goal is checked first (a fresh
  position within `goal_radius_m` of the goal, inclusive), then the timeout (reference time more than
  `timeout_s`, with TIME_EPS_S for the rounding of a clock that is a sum of steps): a vehicle that
  reaches the goal on the last step has reached it. Between control steps a caller with more samples
  (the bench's model sub-steps) tests them with `within_goal` and reports the first with `goal_reached`.
- "hold_goal" (only with a `goal_hold_s`: the flight loop): a position setpoint at the goal for
  goal_hold_s; when it is over (`landing_due`), the caller's landing check answers with `landing(...)`:
  land on the goal ("goal"), move to a spot beside it ("relocate"), or refuse ("landing_blocked").
  Without a goal_hold_s (the bench) reaching the goal ends the mission with "goal".
- "relocate": a position setpoint at the spot until the vehicle has arrived there (`arrived`, on a fresh
  state: "goal"), or RELOCATE_LIMIT_S plus RELOCATE_S_PER_M seconds per metre beside the goal have passed
  ("landing_blocked").

What ends a flight outside the mission (a collision in the bench, the flight loop's watchdogs) is the
caller's. Times: `now_s` is the caller's clock for the climb, hold and relocation limits (the flight loop:
the monotonic clock; the bench: the simulated one), `t_s` the vehicle's clock, the reference clock's base.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

Phase = Literal["climb", "track", "hold_goal", "relocate"]
EndReason = Literal["goal", "timeout", "landing_blocked"]

ARRIVAL_DISTANCE_M = 0.15  # arrived (at the start, at a landing spot): within this, inclusive ...
ARRIVAL_SPEED_MPS = 0.2  # ... and slower than this
CLIMB_LIMIT_S = 30.0  # the climb gives up after this ...
CLIMB_S_PER_M = 2.0  # ... plus this per metre from home to the start
VERTICAL_FIRST_M = 0.3  # the flight loop's climb: a start further than this aside, straight up first
RELOCATE_LIMIT_S = 10.0  # the move to a landing spot beside the goal gives up after this ...
RELOCATE_S_PER_M = 2.0  # ... plus this per metre from the goal
TIME_EPS_S = 1e-9  # the timeout's slack for a clock that is a sum of steps (n x dt)


class MissionLike(Protocol):
    """What the machine reads of a mission (flight.mission.Mission is one)."""

    @property
    def start_ned(self) -> np.ndarray: ...

    @property
    def goal_ned(self) -> np.ndarray: ...

    goal_radius_m: float
    timeout_s: float


@dataclass(frozen=True)
class PhaseUpdate:
    """The machine's answer. phase: what to command now; entered: this update entered `phase` (or, in the
    climb, turned from the vertical leg to the start: `climb_target()` changed); end: the mission is over
    ("goal", "timeout", "landing_blocked"); landing_due: the goal hold is over, the caller's landing check
    must answer with `MissionPhases.landing`."""

    phase: Phase
    entered: bool = False
    end: EndReason | None = None
    landing_due: bool = False


def arrived(position_ned: np.ndarray, velocity_ned: np.ndarray, target_ned: np.ndarray) -> bool:
    """Within ARRIVAL_DISTANCE_M of target_ned (inclusive) and slower than ARRIVAL_SPEED_MPS."""
    return (
        float(np.linalg.norm(position_ned - target_ned)) <= ARRIVAL_DISTANCE_M
        and float(np.linalg.norm(velocity_ned)) < ARRIVAL_SPEED_MPS
    )


class MissionPhases:
    """The phase machine of one flight of `mission` from `home_ned` (where the climb starts), the climb
    started at `started_s` on the caller's clock. goal_hold_s: hold at the goal this long, then the landing
    check (None: the goal ends the mission). vertical_first_m: climb straight up first when the start is
    more than this aside from home (None: straight to the start)."""

    def __init__(
        self,
        mission: MissionLike,
        home_ned: np.ndarray,
        started_s: float,
        *,
        goal_hold_s: float | None = None,
        vertical_first_m: float | None = None,
    ):
        self.start_ned = np.asarray(mission.start_ned, dtype=float)
        self.goal_ned = np.asarray(mission.goal_ned, dtype=float)
        self.goal_radius_m = mission.goal_radius_m
        self.timeout_s = mission.timeout_s
        self.home_ned = np.asarray(home_ned, dtype=float).copy()
        self.started_s = started_s
        self.goal_hold_s = goal_hold_s
        self.climb_limit_s = CLIMB_LIMIT_S + CLIMB_S_PER_M * float(np.linalg.norm(self.start_ned - self.home_ned))
        aside_m = float(np.linalg.norm((self.start_ned - self.home_ned)[:2]))
        self.vertical_first = vertical_first_m is not None and aside_m > vertical_first_m
        self.vertical_first_m = 0.0 if vertical_first_m is None else vertical_first_m
        self.phase: Phase = "climb"
        self.end: EndReason | None = None
        self.reference_t0_s: float | None = None  # the vehicle clock when the start was reached
        self.hold_until_s: float | None = None
        self.landing_spot_ned: np.ndarray | None = None
        self.relocate_until_s: float | None = None

    # ---- what the caller reads ----------------------------------------------------------------------

    def climb_target(self) -> np.ndarray:
        """Where the climb goes now: above home at the start's height on the vertical leg, else the start."""
        if self.vertical_first:
            return np.array([self.home_ned[0], self.home_ned[1], self.start_ned[2]])
        return self.start_ned.copy()

    def reference_time(self, t_s: float) -> float:
        """The reference clock at vehicle time t_s (nan before the start was reached)."""
        return float("nan") if self.reference_t0_s is None else t_s - self.reference_t0_s

    def within_goal(self, positions_ned: np.ndarray) -> np.ndarray:
        """(K,) bool: which of the positions (K, 3) are within goal_radius_m of the goal (inclusive)."""
        return np.linalg.norm(np.asarray(positions_ned) - self.goal_ned, axis=1) <= self.goal_radius_m

    # ---- one update per phase -----------------------------------------------------------------------

    def climb(
        self, now_s: float, t_s: float, position_ned: np.ndarray, velocity_ned: np.ndarray, fresh: bool = True
    ) -> PhaseUpdate:
        """The climb: the vertical leg's end, the arrival (then "track", the reference clock from t_s), or
        the climb's timeout. A stale state (fresh False) neither ends the leg nor arrives."""
        self._expect("climb")
        entered = False
        if fresh and self.vertical_first and abs(position_ned[2] - self.start_ned[2]) < self.vertical_first_m:
            self.vertical_first, entered = False, True
        if fresh and not self.vertical_first and arrived(position_ned, velocity_ned, self.start_ned):
            self.phase, self.reference_t0_s = "track", t_s
            return PhaseUpdate("track", entered=True)
        if now_s - self.started_s > self.climb_limit_s:
            return self._finish("timeout")
        return PhaseUpdate("climb", entered=entered)

    def track(self, now_s: float, t_s: float, position_ned: np.ndarray | None, fresh: bool = True) -> PhaseUpdate:
        """A control step of the tracking: the goal (on a fresh position) first, then the timeout.
        position_ned None: the caller tested this state with `within_goal` already (the bench tests every
        sample as it is flown), only the timeout is left."""
        self._expect("track")
        if fresh and position_ned is not None and bool(self.within_goal(np.asarray(position_ned)[None, :])[0]):
            return self.goal_reached(now_s)
        if self.reference_time(t_s) > self.timeout_s + TIME_EPS_S:
            return self._finish("timeout")
        return PhaseUpdate("track")

    def goal_reached(self, now_s: float) -> PhaseUpdate:
        """The vehicle is within the goal radius (a sample `within_goal` found): the hold, or the end."""
        self._expect("track")
        if self.goal_hold_s is None:
            return self._finish("goal")
        self.phase, self.hold_until_s = "hold_goal", now_s + self.goal_hold_s
        return PhaseUpdate("hold_goal", entered=True)

    def hold(self, now_s: float) -> PhaseUpdate:
        """The hold at the goal: over (landing_due) once now_s reaches its end."""
        self._expect("hold_goal")
        return PhaseUpdate("hold_goal", landing_due=now_s >= self.hold_until_s)

    def landing(self, now_s: float, spot_ned: np.ndarray | None, on_goal: bool) -> PhaseUpdate:
        """The landing check's answer at the hold's end: no spot (refused), the goal itself, or a spot
        beside it (then "relocate", with its time limit from now_s)."""
        self._expect("hold_goal")
        if spot_ned is None:
            return self._finish("landing_blocked")
        if on_goal:
            return self._finish("goal")
        self.landing_spot_ned = np.asarray(spot_ned, dtype=float).copy()
        distance_m = float(np.linalg.norm((self.landing_spot_ned - self.goal_ned)[:2]))
        self.phase, self.relocate_until_s = "relocate", now_s + RELOCATE_LIMIT_S + RELOCATE_S_PER_M * distance_m
        return PhaseUpdate("relocate", entered=True)

    def relocate(
        self, now_s: float, position_ned: np.ndarray, velocity_ned: np.ndarray, fresh: bool = True
    ) -> PhaseUpdate:
        """The move beside the goal: arrived at the spot (on a fresh state) is the goal; its time limit,
        "landing_blocked"."""
        self._expect("relocate")
        if fresh and arrived(position_ned, velocity_ned, self.landing_spot_ned):
            return self._finish("goal")
        if now_s > self.relocate_until_s:
            return self._finish("landing_blocked")
        return PhaseUpdate("relocate")

    # ---- internals --------------------------------------------------------------------------------

    def _finish(self, reason: EndReason) -> PhaseUpdate:
        """The mission is over; `phase` stays the one it ended in."""
        self.end = reason
        return PhaseUpdate(self.phase, end=reason)

    def _expect(self, phase: Phase) -> None:
        if self.end is not None:
            raise RuntimeError(f"the mission already ended ({self.end})")
        if self.phase != phase:
            raise RuntimeError(f"a {phase} update in phase {self.phase}")
