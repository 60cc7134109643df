"""The flight process's control loop: a fixed-rate 25 Hz tick from offboard start to the goal, and the
watchdogs that decide when the loop must stop commanding.

The tick (`FixedRateTicker`). Deadlines are t0 + k x 0.04 s on the monotonic clock, computed from t0 and
k (never by adding periods, so the schedule does not drift), and the loop sleeps until the next one. A
tick that overruns into later deadlines does not make the loop run them back to back: the deadlines
already passed are skipped (and counted), and the loop runs once, at the latest one, late by less than
a period. A bunch of catch-up ticks would only send a burst of setpoints from stale inputs.

One tick, in order:
1. a signal (SIGINT, SIGTERM) ends the loop: the flight process then holds and lands;
2. link lost: MAVSDK says the system is disconnected, or no telemetry of any kind for `link_lost_s`
   (3 s, MAVSDK's own heartbeat timeout): the loop ends at once (nothing can be commanded any more);
3. after a stall cut (below) nothing is sent any more; the loop waits for PX4 to leave OFFBOARD (its
   offboard-loss failsafe), or commands HOLD itself if PX4 has not done so within `offboard_loss_wait_s`;
4. the vehicle left OFFBOARD (the pilot or PX4 took over; seen in the flight mode of the heartbeat,
   1 Hz from PX4): the setpoint stream is cut, the loop ends, and the flight process exits without
   fighting for control (and without landing: the vehicle is the pilot's);
5. telemetry stale (no position for `telemetry_stale_s`, 0.5 s): a zero velocity is commanded (PX4
   brakes and hovers) instead of stepping the Brain on an old state; the Brain is reset before its next
   step (it would otherwise continue from a command that was never sent);
6. the phase (flight.phases, the one phase machine of the flight loop and the bench's episodes) is
   decided on this tick's state before anything is commanded, then its command is sent (one method per
   phase). Climb (`Brain.transit`: a velocity towards the mission's start, at most 1 m/s, bounded by the
   same brake guard as every policy command, straight up first when the start is more than 0.3 m aside;
   until within 0.15 m of the start and slower than 0.2 m/s: that instant starts the reference clock, and
   the tick that arrives is the first tracking step, at reference time 0, as in the bench. A stale cloud
   makes the Brain hold here too), track (`Brain.step` on the latest telemetry and the latest complete
   cloud; a cloud older than 0.3 s makes the Brain itself hold, and its zero velocity is what is sent;
   once within the goal radius, the hold begins on that tick; past the mission's timeout the loop ends),
   hold at the goal (a position setpoint at the last reference point for `goal_hold_s`), then the landing
   check (flight.landing: the LiDAR never sees straight down, so what stands under the goal is known
   only from the clouds seen on the way in, which the loop keeps from the time the goal is in reach):
   land on the goal when its column is clear, else move to the nearest clear spot seen beside it
   (phase "relocate") and land there, else end with "landing_blocked" (the flight process holds and
   does not land);
7. the tick is logged, and the stall watchdog is told that it completed.

The Observation's time is the vehicle's boot clock now (flight.link.VehicleClock, from the stamps of
ATTITUDE_QUATERNION): the clock of MAVLink's time_boot_ms and of the cloud's capture times (the SITL
stamps both from its simulation clock, sitl/runner.py), so that the Brain's cloud age is the true age.
The reference clock is the same clock, from the instant the climb arrived.

The stall watchdog (`StallWatchdog`) is a thread, not an asyncio task: a stalled event loop would stall a
task with it. When no tick has completed for `stall_s` (0.2 s), it cuts the setpoint stream
(`Link.cut_setpoint_stream`: MAVSDK's 20 Hz re-send included, without a mode change), so that PX4's
offboard-loss failsafe takes over COM_OF_LOSS_T later instead of the vehicle flying its last velocity.
It watches from offboard start to the loop's end; before (the wait for OFFBOARD) and after (the landing)
the last setpoint is a position or a zero velocity, which PX4 holds.
"""

from __future__ import annotations

import asyncio
import gc
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import numpy as np
from mavsdk.plugins.telemetry import FlightMode

from flight.landing import LandingMap, PoseHistory
from flight.mission import Mission
from flight.phases import VERTICAL_FIRST_M, MissionPhases
from perception import jit as kernels
from perception.level import preprocess
from policies.brain import Brain, Decision, Observation

CONTROL_PERIOD_S = 0.04  # DESIGN.md: 25 Hz
CATCH_UP_PASSES = 3  # event-loop passes between the full collection and the first tick


@dataclass(frozen=True)
class LoopLimits:
    """The watchdogs' thresholds (seconds) and the goal hold.

    stall_s: no completed tick for this long cuts the setpoint stream (DESIGN.md: 200 ms).
    telemetry_stale_s: no position for this long commands a zero velocity.
    link_lost_s: no telemetry at all for this long (or MAVSDK reports the system disconnected) ends the
    flight at once.
    offboard_loss_wait_s: after a cut, PX4 should leave OFFBOARD by its COM_OF_LOSS_T (1 s by default);
    if it has not by this time, the flight process commands HOLD.
    goal_hold_s: how long the vehicle holds at the goal before it lands.
    """

    stall_s: float = 0.2
    telemetry_stale_s: float = 0.5
    link_lost_s: float = 3.0
    offboard_loss_wait_s: float = 3.0
    goal_hold_s: float = 1.0


@dataclass(frozen=True)
class TickTiming:
    """One tick's place in the schedule (monotonic seconds).

    index: k, the tick's deadline is t0 + k x period. lateness_s: start - deadline (>= 0). period_s: the
    time since the previous tick started (nan for the first). skipped: deadlines passed over just before
    this tick; skipped_total: since the loop started. work_s: the tick's own time, start to command sent
    (filled in once known).
    """

    index: int
    deadline_s: float
    start_s: float
    lateness_s: float
    period_s: float
    skipped: int
    skipped_total: int
    work_s: float = math.nan

    def to_dict(self) -> dict:
        d = asdict(self)
        return {
            "index": d["index"],
            "deadline_s": d["deadline_s"],
            "lateness_ms": d["lateness_s"] * 1e3,
            "period_ms": d["period_s"] * 1e3,
            "skipped": d["skipped"],
            "skipped_total": d["skipped_total"],
            "work_ms": d["work_s"] * 1e3,
        }


class FixedRateTicker:
    """Deadlines at t0 + k x period_s (monotonic); `await tick()` returns at the next one.

    The first call starts the schedule (t0 = now, tick 0 at once). After an overrun the deadlines already
    passed are skipped and counted: the tick runs at the latest deadline that has passed."""

    def __init__(self, period_s: float = CONTROL_PERIOD_S, clock: Callable[[], float] = time.monotonic):
        if not period_s > 0:
            raise ValueError(f"period must be positive, got {period_s}")
        self.period_s = period_s
        self._clock = clock
        self._t0: float | None = None
        self._index = -1
        self._last_start = math.nan
        self.skipped_total = 0

    async def tick(self) -> TickTiming:
        now = self._clock()
        if self._t0 is None:
            self._t0 = now
            self._index = 0
            self._last_start = now
            return TickTiming(0, now, now, 0.0, math.nan, 0, 0)
        index = self._index + 1
        deadline = self._t0 + index * self.period_s
        if now < deadline:
            await asyncio.sleep(deadline - now)
            now = self._clock()
        latest = max(index, math.floor((now - self._t0) / self.period_s))
        skipped = latest - index
        if skipped:
            index = latest
            deadline = self._t0 + index * self.period_s
            self.skipped_total += skipped
        self._index = index
        period, self._last_start = now - self._last_start, now
        return TickTiming(index, deadline, now, max(0.0, now - deadline), period, skipped, self.skipped_total)


class StallWatchdog:
    """A thread that calls `on_stall(age_s)` once, from its own thread, when no `beat()` has come for more
    than `limit_s` seconds. It checks every `poll_s` seconds, so it trips within limit_s + poll_s."""

    def __init__(
        self,
        limit_s: float,
        on_stall: Callable[[float], None],
        poll_s: float = 0.01,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.limit_s = limit_s
        self.poll_s = poll_s
        self._on_stall = on_stall
        self._clock = clock
        self._last_beat = clock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="stall-watchdog", daemon=True)
        self.tripped_at_s: float | None = None
        self.trip_age_s: float | None = None

    def start(self) -> None:
        self.beat()
        self._thread.start()

    def beat(self) -> None:
        self._last_beat = self._clock()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)

    def _run(self) -> None:
        while not self._stop.wait(self.poll_s):
            now = self._clock()
            age = now - self._last_beat
            if age > self.limit_s and self.tripped_at_s is None:
                self.tripped_at_s, self.trip_age_s = now, age
                try:
                    self._on_stall(age)
                except Exception as exc:  # the watchdog must outlive whatever its action raises
                    print(f"flight: stall watchdog action failed: {exc!r}", file=sys.stderr, flush=True)


class TickCollector:
    """Python's garbage collector, run between ticks instead of inside them.

    The cyclic collector runs when allocations pass a threshold, wherever that happens: inside a decision
    step, a full collection of the flight process's heap (numba, onnxruntime, MAVSDK, numpy) can take longer
    than a control period. So for the loop's duration the long-lived heap is frozen (`gc.freeze`: what exists
    at offboard start is never scanned again), automatic collection is off, and the loop collects itself
    right after a tick's command has been sent: the youngest generation every tick, the middle one every
    second, everything (the unfrozen part: what the flight allocated) every ten seconds, each only when at
    least half a period is left before the next deadline (the youngest always: it is the smallest).
    Memory stays bounded (reference counting frees almost everything; cycles wait at most ten seconds).
    `summary()` gives the collections and the longest one, logged as the `gc` event."""

    def __init__(self, period_s: float, clock: Callable[[], float] = time.monotonic):
        self.period_s = period_s
        self._clock = clock
        self._was_enabled = True
        self.collections = [0, 0, 0]
        self.longest_ms = 0.0
        self.deferred = 0
        self._pending = 0

    def start(self) -> None:
        self._was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()

    def after_tick(self, timing: TickTiming) -> None:
        k = timing.index
        due = 2 if k % 250 == 249 else 1 if k % 25 == 24 else 0
        generation = max(due, self._pending)
        if generation > 0 and self._clock() > timing.deadline_s + 0.5 * self.period_s:
            self._pending, generation = generation, 0  # a late tick: the older generations wait for slack
            self.deferred += 1
        else:
            self._pending = 0
        begin = self._clock()
        gc.collect(generation)
        self.longest_ms = max(self.longest_ms, (self._clock() - begin) * 1e3)
        self.collections[generation] += 1

    def stop(self) -> None:
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()

    def summary(self) -> dict:
        return {
            "collections": list(self.collections),
            "longest_ms": round(self.longest_ms, 3),
            "deferred": self.deferred,
            "objects_tracked": len(gc.get_objects()),
        }


@dataclass(frozen=True)
class Outcome:
    """How the loop ended. kind: "goal", "timeout", "offboard_left", "disarmed", "stalled",
    "stalled_no_failsafe", "link_lost" or "interrupted"; message: one line for the pilot."""

    kind: str
    message: str


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


class FlightLoop:
    """The loop from offboard start to the end of the flight (the phases and watchdogs of the module
    docstring). `await run()` returns an Outcome; the flight process lands (or not) accordingly.

    link: flight.link.Link (OFFBOARD already confirmed, a setpoint already set); clouds: the
    CloudReceiver; brain: the dual-agent Brain for the mission's reference; log: the FlightLog;
    interrupted(): the name of a signal received, or None; debug_stall_at_s: a test hook, blocks the event
    loop for debug_stall_s once, when the reference clock passes it.
    """

    def __init__(
        self,
        link,
        clouds,
        brain: Brain,
        mission: Mission,
        log,
        limits: LoopLimits | None = None,
        period_s: float = CONTROL_PERIOD_S,
        interrupted: Callable[[], str | None] = lambda: None,
        debug_stall_at_s: float | None = None,
        debug_stall_s: float = 1.0,
    ):
        self.link = link
        self.clouds = clouds
        self.brain = brain
        self.mission = mission
        self.log = log
        self.limits = limits or LoopLimits()
        self.period_s = period_s
        self._interrupted = interrupted
        self._debug_stall_at_s = debug_stall_at_s
        self._debug_stall_s = debug_stall_s
        self.goal_ned = mission.goal_ned
        self.yaw_rad = brain.config.yaw_rad
        self._arm_position = np.asarray(link.telemetry.position_ned, dtype=float).copy()
        # The mission's phases (flight.phases, as the bench's episodes): timers on the monotonic clock, the
        # reference clock on the vehicle's.
        self.phases = MissionPhases(
            mission,
            self._arm_position,
            time.monotonic(),
            goal_hold_s=self.limits.goal_hold_s,
            vertical_first_m=VERTICAL_FIRST_M,
        )
        self._reset_pending = False
        self._telemetry_stale = False
        self._cloud_stale = False
        self._stalled_once = False
        self.watchdog = StallWatchdog(self.limits.stall_s, self._on_stall)
        self.lateness_s: list[float] = []
        self.periods_s: list[float] = []
        self.first_track_setpoint_s: float | None = None
        # What the LiDAR saw around the goal, for the landing check (the ground: the arming point's z).
        self.landing = LandingMap(self.goal_ned, float(self._arm_position[2]))
        self._landing_scan_id: int | None = None
        self._poses = PoseHistory()  # where each remembered scan was taken (its capture time)
        # Kernels compiled after warming (perception.jit): each is a step that waited for numba.
        self._signatures = kernels.signature_count()
        self._signature_names = kernels.signatures()

    @property
    def phase(self) -> str:
        """The mission's phase now: "climb", "track", "hold_goal" or "relocate" (flight.phases)."""
        return self.phases.phase

    @property
    def reference_t0_s(self) -> float | None:
        """The vehicle clock when the start was reached (None before)."""
        return self.phases.reference_t0_s

    # ---- the stall watchdog's action (its own thread) -----------------------------------------------

    def _on_stall(self, age_s: float) -> None:
        cut = self.link.cut_setpoint_stream(f"loop stalled: no tick completed for {age_s * 1e3:.0f} ms")
        self.log.log_event("watchdog", check="stall", age_ms=round(age_s * 1e3, 1), stream_cut=cut)
        print(
            f"flight: WATCHDOG loop stalled ({age_s * 1e3:.0f} ms without a tick): setpoint stream cut, "
            "PX4's offboard-loss failsafe takes over",
            file=sys.stderr,
            flush=True,
        )

    # ---- the loop --------------------------------------------------------------------------------

    async def run(self) -> Outcome:
        ticker = FixedRateTicker(self.period_s)
        collector = TickCollector(self.period_s)
        collector.start()  # a full collection first (it can take tenths of a second): before the watchdog
        # The receivers catch up with what arrived during the collection (the event loop was blocked), so
        # that the first tick does not see a cloud or a position that is old only because it is still queued.
        for _ in range(CATCH_UP_PASSES):
            await asyncio.sleep(0)
        self.watchdog.start()
        self.log.log_event("phase", phase=self.phase, target_ned=self.climb_target())
        try:
            while True:
                timing = await ticker.tick()
                outcome = self._tick(timing)
                self.watchdog.beat()
                self._watch_compiles(timing)
                if outcome is not None:
                    return outcome
                collector.after_tick(timing)
        finally:
            collector.stop()
            self.watchdog.stop()
            self.log.log_event("gc", **collector.summary())
            self.log.log_event(
                "loop_summary",
                ticks=len(self.periods_s) + 1,
                skipped=ticker.skipped_total,
                period_ms_p50=percentile(self.periods_s, 50) * 1e3,
                period_ms_p99=percentile(self.periods_s, 99) * 1e3,
                lateness_ms_p50=percentile(self.lateness_s, 50) * 1e3,
                lateness_ms_p99=percentile(self.lateness_s, 99) * 1e3,
                lateness_ms_max=max(self.lateness_s, default=math.nan) * 1e3,
            )

    def _watch_compiles(self, timing: TickTiming) -> None:
        """Log a kernel compiled (or loaded) during this tick: warming missed its signature."""
        count = kernels.signature_count()
        if count == self._signatures:
            return
        now = kernels.signatures()
        new = [
            f"{name}{sig}"
            for name, sigs in now.items()
            for sig in sigs
            if sig not in self._signature_names.get(name, [])
        ]
        self._signatures, self._signature_names = count, now
        self.log.log_event("compiled_in_flight", tick=timing.index, phase=self.phase, signatures=new)
        print(f"flight: WARNING compiled in flight (warming missed it): {'; '.join(new)}", file=sys.stderr, flush=True)

    def climb_target(self) -> list[float]:
        """Where the climb goes now: straight up first when the start is not above the arming point."""
        return [float(x) for x in self.phases.climb_target()]

    def _tick(self, timing: TickTiming) -> Outcome | None:
        """One tick, in the module docstring's order: the watchdogs, then the tick of the phase."""
        if not math.isnan(timing.period_s):
            self.periods_s.append(timing.period_s)
        self.lateness_s.append(timing.lateness_s)
        now = timing.start_s
        t_s = self.link.clock.now(now)
        outcome = self._check_link(now)
        if outcome is not None:
            return outcome
        if self.link.stream_cut:  # the stall watchdog cut the stream: never command again
            return self._after_cut(timing, now, t_s)
        outcome = self._check_control()
        if outcome is not None:
            return outcome
        stale = self._watch_telemetry(now)
        phase_tick = {
            "climb": self._climb_tick,
            "track": self._track_tick,
            "hold_goal": self._hold_tick,
            "relocate": self._relocate_tick,
        }[self.phase]
        return phase_tick(timing, now, self._observation(t_s), stale)

    # ---- the watchdogs ------------------------------------------------------------------------------

    def _check_link(self, now: float) -> Outcome | None:
        """A signal received, or the link lost: the loop ends at once."""
        signal_name = self._interrupted()
        if signal_name:
            return Outcome("interrupted", f"{signal_name} received: holding and landing")
        tel = self.link.telemetry
        silence = tel.silence_s(now)
        if not tel.connected or silence > self.limits.link_lost_s:
            why = "MAVSDK reports the system disconnected" if not tel.connected else f"no telemetry for {silence:.1f} s"
            return Outcome("link_lost", f"link to the vehicle lost on {self.link.url}: {why}")
        return None

    def _after_cut(self, timing: TickTiming, now: float, t_s: float) -> Outcome | None:
        """After a stall cut: nothing is sent; wait for PX4's failsafe to leave OFFBOARD, or give up."""
        tel = self.link.telemetry
        self._log(timing, self._observation(t_s), None, {"kind": "none"}, brain=None)
        if tel.flight_mode != FlightMode.OFFBOARD:
            mode = tel.flight_mode.name if tel.flight_mode is not None else "unknown"
            return Outcome("stalled", f"the control loop stalled; PX4's offboard-loss failsafe took over ({mode})")
        tripped = self.watchdog.tripped_at_s
        wait_s = self.limits.offboard_loss_wait_s
        if tripped is not None and now - tripped > wait_s:
            return Outcome(
                "stalled_no_failsafe", f"the control loop stalled and PX4 stayed in OFFBOARD {wait_s:g} s later"
            )
        return None

    def _check_control(self) -> Outcome | None:
        """The vehicle disarmed, or left OFFBOARD: the setpoint stream is cut and the loop ends."""
        link, tel = self.link, self.link.telemetry
        if tel.armed is False:  # a crash (PX4 disarms a crashed vehicle) or the pilot's kill switch
            link.cut_setpoint_stream("vehicle disarmed")
            self.log.log_event("watchdog", check="disarmed", phase=self.phase)
            return Outcome("disarmed", "the vehicle disarmed in flight (a crash, or the pilot's kill switch): stopping")
        if tel.flight_mode is not None and tel.flight_mode != FlightMode.OFFBOARD:
            link.cut_setpoint_stream(f"vehicle left OFFBOARD for {tel.flight_mode.name}")
            self.log.log_event("watchdog", check="offboard_left", mode=tel.flight_mode.name, phase=self.phase)
            return Outcome(
                "offboard_left",
                f"the vehicle left OFFBOARD for {tel.flight_mode.name} (the pilot or PX4 took over): "
                "not commanding any more; the vehicle is the pilot's",
            )
        return None

    def _watch_telemetry(self, now: float) -> bool:
        """Whether the position is stale (older than telemetry_stale_s); a change is logged."""
        age = self.link.telemetry.position_age_s(now)
        stale = age > self.limits.telemetry_stale_s
        if stale != self._telemetry_stale:
            self._telemetry_stale = stale
            self.log.log_event(
                "watchdog", check="telemetry_stale" if stale else "telemetry_fresh", position_age_ms=round(age * 1e3, 1)
            )
        return stale

    # ---- one tick per phase (flight.phases decides, before anything is commanded) -------------------

    def _climb_tick(self, timing: TickTiming, now: float, obs: Observation, stale: bool) -> Outcome | None:
        """The climb: arrived, the first tracking step at once; else towards the start, under the brake
        guard (a stale cloud: the Brain holds; stale telemetry: a zero velocity)."""
        update = self.phases.climb(now, obs.t_s, obs.position_ned, obs.velocity_ned, fresh=not stale)
        if update.end is not None:
            limit_s = self.phases.climb_limit_s
            return Outcome("timeout", f"the climb did not reach the mission's start within {limit_s:.0f} s")
        if update.phase == "track":
            self._reset_pending = True  # a fresh Brain for the flight: nothing commanded yet
            self.log.log_event("phase", phase="track", vehicle_time_s=obs.t_s, position_ned=obs.position_ned)
            obs = replace(obs, reference_time_s=self.phases.reference_time(obs.t_s))  # 0: the reference starts
            return self._track_tick(timing, now, obs, stale)
        if update.entered:  # the vertical leg is done: now to the start
            self.log.log_event("phase", phase="climb", target_ned=self.climb_target())
        if stale:
            self._brake_stale(timing, obs)
            return None
        target = self.phases.climb_target()
        tag = self._reset_if_pending("transit")
        ground_z = float(self._arm_position[2])
        decision = self.brain.transit(obs, target, ground_z)
        self.link.set_velocity_ned(decision.velocity_ned, decision.yaw_rad)
        self._watch_cloud(decision)
        command = _velocity_command(decision.velocity_ned, decision.yaw_rad)
        transit = {"target_ned": [float(x) for x in target], "ground_z_ned": ground_z}
        self._log(timing, obs, decision, command, brain=tag, transit=transit)
        return None

    def _track_tick(self, timing: TickTiming, now: float, obs: Observation, stale: bool) -> Outcome | None:
        """Tracking: at the goal, the hold at once; past the mission's timeout, the end; else a Brain step
        (stale telemetry: a zero velocity, and a reset before the next step)."""
        self._remember(obs)
        update = self.phases.track(now, obs.t_s, obs.position_ned, fresh=not stale)
        if update.phase == "hold_goal":
            reference_time_s, position = obs.reference_time_s, obs.position_ned
            self.log.log_event("phase", phase="hold_goal", reference_time_s=reference_time_s, position_ned=position)
            return self._hold_tick(timing, now, obs, stale)
        if update.end is not None:
            return Outcome("timeout", f"the goal was not reached within the mission's {self.mission.timeout_s:g} s")
        if stale:
            self._brake_stale(timing, obs)
        else:
            tag = self._reset_if_pending("step")
            decision = self.brain.step(obs)
            self.link.set_velocity_ned(decision.velocity_ned, decision.yaw_rad)
            if self.first_track_setpoint_s is None:
                self.first_track_setpoint_s = time.monotonic()
            self._watch_cloud(decision)
            self._log(timing, obs, decision, _velocity_command(decision.velocity_ned, decision.yaw_rad), brain=tag)
        self._debug_stall(obs.reference_time_s)
        return None

    def _hold_tick(self, timing: TickTiming, now: float, obs: Observation, stale: bool) -> Outcome | None:
        """The hold at the goal (a position setpoint there); at its end, the landing check."""
        self._remember(obs)
        if self.phases.hold(now).landing_due:
            return self._choose_landing(timing, now, obs, stale)
        self.link.set_position_ned(self.goal_ned, self.yaw_rad)
        self._log(timing, obs, None, _position_command(self.goal_ned, self.yaw_rad), brain=None)
        return None

    def _relocate_tick(self, timing: TickTiming, now: float, obs: Observation, stale: bool) -> Outcome | None:
        """The move to the landing spot beside the goal (a position setpoint there), until arrived or its
        time limit."""
        self._remember(obs)
        spot = self.phases.landing_spot_ned
        update = self.phases.relocate(now, obs.position_ned, obs.velocity_ned, fresh=not stale)
        if update.end == "goal":
            beside_m = float(np.linalg.norm((spot - self.goal_ned)[:2]))
            return Outcome(
                "goal",
                f"reached the goal of {self.mission.name}; landing {beside_m:.2f} m beside it, clear of the "
                "obstacle under it",
            )
        if update.end == "landing_blocked":
            return Outcome("landing_blocked", "the landing spot beside the goal was not reached in time")
        self.link.set_position_ned(spot, self.yaw_rad)
        self._log(timing, obs, None, _position_command(spot, self.yaw_rad), brain=None)
        return None

    def _brake_stale(self, timing: TickTiming, obs: Observation) -> None:
        """No fresh position: brake and hover, and start the Brain afresh after it."""
        self._reset_pending = True
        zero = np.zeros(3)
        self.link.set_velocity_ned(zero, self.yaw_rad)
        self._log(timing, obs, None, _velocity_command(zero, self.yaw_rad, "telemetry stale"), brain=None)

    def _reset_if_pending(self, kind: str) -> str:
        """Reset the Brain before this step if a reset is pending (tracking begins, or the zero sent while
        telemetry was stale was flown, not the Brain's last command); the step's log tag: `kind`, or
        "reset+" `kind` (replay resets where the log says)."""
        if not self._reset_pending:
            return kind
        self.brain.reset()
        self._reset_pending = False
        return f"reset+{kind}"

    def _remember(self, obs: Observation) -> None:
        """Add a new cloud to the landing map once the goal is within the sensor's reach, placed with the
        vehicle's pose at the cloud's capture time (the tick's pose, moved by the velocity over the cloud's
        age, when the history does not reach back that far)."""
        self._poses.add(obs.t_s, obs.quaternion_wxyz, obs.position_ned)
        cloud = obs.cloud
        if cloud is None or cloud.scan_id == self._landing_scan_id or not self.landing.near_enough(obs.position_ned):
            return
        self._landing_scan_id = cloud.scan_id
        taken = self._poses.at(cloud.capture_time_s)
        try:
            if taken is None:
                level = preprocess(cloud, obs.quaternion_wxyz, obs.velocity_ned, obs.t_s, self.brain.config.level)
                position = obs.position_ned
            else:
                quaternion, position = taken
                level = preprocess(cloud, quaternion, np.zeros(3), cloud.capture_time_s, self.brain.config.level)
        except ValueError:  # a malformed cloud or state: the Brain holds on it; nothing to remember
            return
        self.landing.add(level.points, position)

    def _choose_landing(self, timing: TickTiming, now: float, obs: Observation, stale: bool) -> Outcome | None:
        """At the end of the goal hold: land on the goal, move beside it, or refuse to land."""
        choice = self.landing.choose(float(obs.position_ned[2]))
        spot = None if choice.spot_ned is None else [float(x) for x in choice.spot_ned]
        self.log.log_event(
            "landing_check",
            spot_ned=spot,
            reason=choice.reason,
            blocking_voxels=choice.blocking_voxels,
            voxels=self.landing.voxels,
            clouds=self.landing.clouds_added,
        )
        update = self.phases.landing(now, choice.spot_ned, on_goal=choice.blocking_voxels == 0)
        if update.end == "landing_blocked":
            return Outcome("landing_blocked", f"not landing: {choice.reason}; holding, the vehicle is the pilot's")
        if update.end == "goal":
            return Outcome("goal", f"reached the goal of {self.mission.name} and held it {self.limits.goal_hold_s:g} s")
        print(f"flight: {choice.reason}", file=sys.stderr, flush=True)
        self.log.log_event("phase", phase="relocate", target_ned=spot)
        return self._relocate_tick(timing, now, obs, stale)

    def _observation(self, t_s: float) -> Observation:
        tel = self.link.telemetry
        return Observation(
            t_s=t_s,
            reference_time_s=self.phases.reference_time(t_s),
            position_ned=tel.position_ned.copy(),
            velocity_ned=tel.velocity_ned.copy(),
            quaternion_wxyz=tel.quaternion_wxyz.copy(),
            cloud=self.clouds.latest,
            link_round_trip_s=tel.round_trip_s if math.isfinite(tel.round_trip_s) else 0.0,
        )

    def _watch_cloud(self, decision: Decision) -> None:
        stale = decision.reason.startswith("stale cloud") or decision.reason == "no cloud yet"
        if stale != self._cloud_stale:
            self._cloud_stale = stale
            self.log.log_event(
                "watchdog",
                check="cloud_stale" if stale else "cloud_fresh",
                reason=decision.reason,
                cloud_age_s=decision.cloud_age_s,
            )

    def _log(self, timing: TickTiming, obs: Observation, decision, command: dict, brain: str | None, **fields) -> None:
        done = TickTiming(**{**asdict(timing), "work_s": time.monotonic() - timing.start_s})
        tel = self.link.telemetry
        self.log.log_tick(
            obs,
            decision,
            done,
            command=command,
            # when PX4 measured what the tick used, on its boot clock: the attitude by its own stamp, the
            # position (MAVSDK keeps no stamp of it) by its arrival through the vehicle's clock
            px4_time_s={"position": self.link.clock.now(tel.position_at_s), "attitude": tel.attitude_px4_s},
            phase=self.phase,
            brain=brain,
            telemetry_stale=self._telemetry_stale,
            stream_cut=self.link.stream_cut,
            **fields,
        )

    def _debug_stall(self, reference_time_s: float) -> None:
        """The test hook: block the event loop (the whole process's asyncio thread) once."""
        if self._debug_stall_at_s is None or self._stalled_once or not reference_time_s >= self._debug_stall_at_s:
            return
        self._stalled_once = True
        self.log.log_event("debug_stall", seconds=self._debug_stall_s, reference_time_s=reference_time_s)
        time.sleep(self._debug_stall_s)


def _velocity_command(v: np.ndarray, yaw_rad: float, why: str = "") -> dict:
    command = {"kind": "velocity", "ned": [float(x) for x in v], "yaw_rad": float(yaw_rad)}
    if why:
        command["why"] = why
    return command


def _position_command(p: np.ndarray, yaw_rad: float) -> dict:
    return {"kind": "position", "ned": [float(x) for x in p], "yaw_rad": float(yaw_rad)}
