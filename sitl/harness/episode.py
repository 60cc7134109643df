"""One mission flown in one process, faster than real time: the core of `dualtrack bench` and of the
decision-core evaluation.

`fly(mission, agent)` builds the mission's world, reference, vehicle model (`sitl.runner.make_model`) and
LiDAR (`sitl.lidar.LidarSimulator`), and flies it on one simulated clock (the world's: seconds since the
vehicle was spawned, the clock of the cloud's capture times and of `Observation.t_s`):

1. Spawn: at rest on the ground (z = 0) below `mission.start`, plus a seeded horizontal jitter of at most
   `start_jitter_m` (for repeats with `--seeds N`), heading north (yaw 0).
2. Take-off (the phase "climb"): a position setpoint at `mission.start` (the model's position loop, as
   PX4's take-off flies it) until the vehicle has arrived (flight.phases: within 0.15 m of the start and
   slower than 0.2 m/s, the flight loop's test). That moment is `start_time_s`; the reference clock runs
   from it (t_ref = t - start_time_s), and the first control step comes at that same instant.
3. Control: every `control_period_s` the agent gets an `Observation` built from the model's TRUE state
   (an ideal estimator, as the SITL reports it) and the latest complete LiDAR scan, and its Decision's
   `velocity_ned` and `yaw_rad` become the model's `Setpoint` for the next period. The model is
   sub-stepped at its own step (0.01 s simple, 0.004 s jsbsim).

LiDAR scans are taken on a fixed schedule, k / `mission.sensor.rate_hz` seconds of the world clock, from
the true pose of the first model sub-step at or after that time (whose time is the capture time); the
agent is handed the most recent scan whose capture time is <= now. The schedule runs during the take-off
too, so that the first control step already has a fresh cloud; a scan's rays are cast only when it is
handed to an agent (the world answers at the scan's own time, so this is the scan the SITL would send).

The phases, their order and their tests are flight.phases' (`MissionPhases`, the flight loop's too); the
bench has no hold at the goal: reaching it ends the episode. The episode ends:
- "goal": a sub-step sample within `mission.goal_radius_m` of the last reference point, from the start
  on (the sample that arrived at the start included);
- "collision": a sub-step sample with `World.clearance` < 0.25 m (a crash, as the SITL reports one),
  climb included; at the same sample as the goal, the collision counts;
- "timeout": at a control step, t - start_time_s > `mission.timeout_s`, or the take-off never reached
  the start (within flight.phases.CLIMB_LIMIT_S plus 2 s per metre of climb);
- "wall_limit": the optional `max_wall_s` guard of wall-clock seconds ran out (only then is a result not
  a function of its inputs).

The trajectory is recorded at every model sub-step (dense: the metrics' collision check sees every
sample) and, per control step, the time, true position, acting policy, command and decision time.
Metrics come from `sitl.harness.metrics.compute_metrics`, the one definition.

Deterministic: the same mission, agent (reset at the start) and seed give the same trajectory, bit for
bit; only `wall_s` and the decision timings vary. The vehicle model draws no random numbers here (no
wind), the LiDAR's and the jitter's generators are seeded from `seed`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np

from flight.mission import COLLISION_CLEARANCE_M, Mission
from flight.phases import MissionPhases
from perception.cloud import Cloud
from perception.frames import wrap_pi
from policies.brain import Decision, Observation, StepTimings
from policies.reference import Reference
from sitl.harness.metrics import RunMetrics, compute_metrics
from sitl.lidar import LidarConfig, LidarSimulator, mount_from_mission
from sitl.runner import FDMS, make_model
from sitl.vehicle import Setpoint, VehicleState
from sitl.world import World

EndReason = Literal["goal", "collision", "timeout", "wall_limit"]

MODEL_DT_S = {"simple": 0.01, "jsbsim": 0.004}  # the models' own steps (100 Hz and 250 Hz, as the SITL)
_TIME_EPS_S = 1e-9  # the LiDAR schedule's slack for a clock that is a sum of steps (n x dt)


@runtime_checkable
class Agent(Protocol):
    """What `fly` flies: the Brain is one; baselines are others. `reset()` before each episode; then
    `step(observation) -> Decision` once per control period (synchronous, deterministic)."""

    def reset(self) -> None: ...

    def step(self, observation: Observation) -> Decision: ...


@dataclass(frozen=True)
class EpisodeResult:
    """One flown episode.

    Dense trajectory, one sample per model sub-step from the spawn (t = 0) to the end:
      times_s (K,) s on the world clock; positions_ned (K, 3) m, true vehicle centre; velocities_ned (K, 3) m/s;
      quaternions_wxyz (K, 4) body (FRD) to NED.
    Per control step (M of them, from start_time_s on):
      step_times_s (M,) s; step_positions_ned (M, 3) m (true state handed to the agent); policy (M,) the
      acting policy ("trt" | "cva" | "hold" | an agent's own label); commands_ned (M, 3) m/s the velocity
      setpoint sent; heuristic (M,) the Decision's heuristic value (nan when not computed);
      step_ms (M,) the Decision's timings.total_ms, milliseconds.
    start_time_s: when the vehicle reached the start (None if the take-off never did).
    end_reason: "goal", "collision", "timeout" or "wall_limit"; end_time_s: the last sample's time, s.
    scans: LiDAR scans cast (those handed to the agent; scan_id is the slot of the schedule).
    wall_s: wall-clock seconds the episode took (the only field that is not deterministic, with step_ms).
    metrics: `sitl.harness.metrics.compute_metrics` of this flight.
    guarded_steps, governed_steps: the control steps whose command a hand-written layer changed (the brake
    guard, the deviation governor: Decision.guarded, Decision.governed); 0 for learned-only agents.
    """

    mission: str
    agent: str
    seed: int
    fdm: str
    control_period_s: float
    times_s: np.ndarray
    positions_ned: np.ndarray
    velocities_ned: np.ndarray
    quaternions_wxyz: np.ndarray
    step_times_s: np.ndarray
    step_positions_ned: np.ndarray
    policy: tuple[str, ...]
    commands_ned: np.ndarray
    heuristic: np.ndarray
    step_ms: np.ndarray
    start_time_s: float | None
    end_reason: EndReason
    end_time_s: float
    scans: int
    wall_s: float
    metrics: RunMetrics
    guarded_steps: int = 0  # control steps whose command the brake guard lowered (Decision.guarded)
    governed_steps: int = 0  # and those the deviation governor lowered (Decision.governed)

    @property
    def flight_time_s(self) -> float:
        """Simulated seconds from the spawn to the end (climb included)."""
        return float(self.times_s[-1] - self.times_s[0])

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall-clock second."""
        return self.flight_time_s / self.wall_s if self.wall_s > 0.0 else math.inf


class ReferenceFollower:
    """The "oracle" agent: a velocity controller that follows the reference and ignores obstacles.

    command = dq/dt(t_ref) + gain_per_s * (q(t_ref) - p), its norm clamped to max_speed_mps; yaw held at
    yaw_rad. Reports acting "trt" and a step time of 0 ms (it is not a decision core). Pure python and
    numpy: a floor for the runner's cost and a reference run for the tests and the bench.
    """

    name = "oracle"

    def __init__(self, reference: Reference, gain_per_s: float = 1.5, max_speed_mps: float = 1.5, yaw_rad: float = 0.0):
        self.reference = reference
        self.gain_per_s = float(gain_per_s)
        self.max_speed_mps = float(max_speed_mps)
        self.yaw_rad = float(yaw_rad)

    def reset(self) -> None:
        """Stateless: nothing to forget."""

    def step(self, observation: Observation) -> Decision:
        t_ref = observation.reference_time_s
        error = self.reference.position(t_ref) - np.asarray(observation.position_ned, dtype=float)
        command = self.reference.velocity(t_ref) + self.gain_per_s * error
        speed = float(np.linalg.norm(command))
        if speed > self.max_speed_mps:
            command = command * (self.max_speed_mps / speed)
        return Decision.commanded(command, self.yaw_rad, "trt", timings=StepTimings())


def derive_seeds(seed: int) -> tuple[int, int]:
    """(jitter seed, LiDAR seed): independent streams derived from one episode seed."""
    state = np.random.SeedSequence([int(seed), 0x6475616C]).generate_state(2, dtype=np.uint32)
    return int(state[0]), int(state[1])


def spawn_position(mission: Mission, seed: int, start_jitter_m: float) -> np.ndarray:
    """Home (3,) NED m: on the ground below the start, moved horizontally by a seeded random offset
    drawn uniformly from the disc of radius start_jitter_m (m)."""
    home = np.array([mission.start[0], mission.start[1], 0.0])
    if start_jitter_m > 0.0:
        rng = np.random.default_rng(derive_seeds(seed)[0])
        radius = start_jitter_m * math.sqrt(rng.random())
        angle = 2.0 * math.pi * rng.random()
        home[:2] += radius * np.array([math.cos(angle), math.sin(angle)])
    return home


def fly(
    mission: Mission,
    agent: Agent,
    fdm: str = "simple",
    seed: int = 0,
    control_period_s: float = 0.04,
    start_jitter_m: float = 0.0,
    max_wall_s: float | None = None,
    *,
    agent_name: str | None = None,
    world: World | None = None,
) -> EpisodeResult:
    """Fly `mission` with `agent` on the `fdm` vehicle model ("simple" or "jsbsim"); see the module docstring.

    seed: seeds the LiDAR's noise and dropout and the start jitter. control_period_s: the agent's period,
    seconds (a whole number of model steps). start_jitter_m: the spawn's random horizontal offset, at most
    this many metres. max_wall_s: stop after this many wall-clock seconds (end reason "wall_limit").
    agent_name: the metrics' `agent` (default: the agent's `name` attribute, else "dual", the Brain).
    world: a prebuilt World of this mission (building one costs time; it holds no state between queries).
    """
    dt_s, substeps = _model_steps(fdm, control_period_s)
    if not (start_jitter_m >= 0.0 and math.isfinite(start_jitter_m)):
        raise ValueError(f"start_jitter_m must be a finite number >= 0, got {start_jitter_m}")
    name = agent_name or getattr(agent, "name", None) or "dual"
    wall_start = time.perf_counter()

    world = world if world is not None else World.from_mission(mission)
    reference = Reference.from_mission(mission)
    lidar = LidarSimulator(
        world, LidarConfig.from_mission(mission), mount_from_mission(mission), seed=derive_seeds(seed)[1]
    )
    model = make_model(fdm)
    home = spawn_position(mission, seed, start_jitter_m)
    episode = _Episode(mission, agent, world, lidar, model, home, dt_s, substeps)
    episode.run(wall_start, max_wall_s)
    wall_s = time.perf_counter() - wall_start
    return episode.result(reference, name, seed, fdm, control_period_s, wall_s)


def _model_steps(fdm: str, control_period_s: float) -> tuple[float, int]:
    """(the model's step, s; model steps per control period), or ValueError."""
    if fdm not in MODEL_DT_S:
        raise ValueError(f"unknown vehicle model {fdm!r}; expected one of {', '.join(FDMS)}")
    dt_s = MODEL_DT_S[fdm]
    substeps = round(control_period_s / dt_s)
    if substeps < 1 or abs(substeps * dt_s - control_period_s) > 1e-9:
        raise ValueError(
            f"control_period_s must be a whole number of {fdm} model steps ({dt_s} s), got {control_period_s}"
        )
    return dt_s, substeps


class _Episode:
    """One episode while it flies: the model, the LiDAR's schedule, the samples and the step records, on
    the phases of flight.phases (the flight loop's): the climb a sub-step at a time, then control steps."""

    def __init__(self, mission, agent, world, lidar, model, home, dt_s: float, substeps: int):
        self.mission, self.agent, self.world, self.lidar, self.model = mission, agent, world, lidar, model
        self.dt_s, self.substeps = dt_s, substeps
        self.state: VehicleState = model.reset(home, 0.0)
        agent.reset()
        # The bench's phases: no hold at the goal (reaching it ends the episode), straight to the start.
        self.phases = MissionPhases(mission, home, 0.0)
        self.check_collisions = world.has_obstacles
        self.scan_period_s = lidar.config.period_s

        # Dense samples (every sub-step) and per-step records.
        self.times = [0.0]
        self.positions = [self.state.position_ned.copy()]
        self.velocities = [self.state.velocity_ned.copy()]
        self.quaternions = [self.state.quaternion_wxyz.copy()]
        self.step_times: list[float] = []
        self.step_positions: list[np.ndarray] = []
        self.policy: list[str] = []
        self.commands: list[np.ndarray] = []
        self.heuristic: list[float] = []
        self.step_ms: list[float] = []
        self.guarded_steps = 0  # steps whose command the brake guard lowered (Decision.guarded)
        self.governed_steps = 0  # and the deviation governor (Decision.governed)

        self.n = 0  # sub-steps flown; the world clock is n * dt_s (an integer count: no drift)
        self.next_scan = 0  # index of the next scheduled scan, at next_scan * scan_period_s
        self.scans = 0
        self.cloud: Cloud | None = None
        # A scan is due at each slot of the schedule; its pose and time are kept, and its rays are cast
        # when an agent is next handed the cloud (the world answers for any time, so this is the same scan
        # as casting it at once). Scans that no agent sees, during the climb, are never cast.
        self.pending: tuple[np.ndarray, np.ndarray, float, int] | None = None
        self.crashed = False
        self.end_reason: EndReason | None = None
        self.setpoint = Setpoint(position_ned=self.phases.start_ned.copy(), yaw_rad=0.0)
        if self.check_collisions and float(world.clearance(self.state.position_ned, 0.0)) < COLLISION_CLEARANCE_M:
            self.crashed, self.end_reason = True, "collision"
        self._scan_if_due(self.state, 0.0)

    def run(self, wall_start: float, max_wall_s: float | None) -> None:
        """Fly until the episode ends (end_reason)."""
        while self.end_reason is None:
            t_now = self.n * self.dt_s
            if max_wall_s is not None and time.perf_counter() - wall_start > max_wall_s:
                self.end_reason = "wall_limit"
                break
            block = self._climb(t_now) if self.phases.phase == "climb" else self._control_step(t_now)
            if block:
                self._fly(block)

    def _climb(self, t_now: float) -> int:
        """The climb (a position setpoint at the start, as PX4's take-off): the sub-steps to fly, 0 when the
        vehicle has arrived (the first control step comes at this same instant) or the climb timed out."""
        state = self.state
        update = self.phases.climb(t_now, t_now, state.position_ned, state.velocity_ned)
        if update.end is not None:
            self.end_reason = update.end
            return 0
        if update.phase == "track":
            if self.phases.within_goal(state.position_ned[None, :])[0]:  # arrived within the goal radius
                self.end_reason = self.phases.goal_reached(t_now).end
            return 0
        return 1

    def _control_step(self, t_now: float) -> int:
        """One control step: the timeout, else the agent's decision becomes the setpoint; the sub-steps to
        fly. The goal is not asked here: every sample after the start was tested as it was flown."""
        update = self.phases.track(t_now, t_now, None)
        if update.end is not None:
            self.end_reason = update.end
            return 0
        state = self.state
        observation = Observation(
            t_s=t_now,
            reference_time_s=self.phases.reference_time(t_now),
            position_ned=state.position_ned.copy(),
            velocity_ned=state.velocity_ned.copy(),
            quaternion_wxyz=state.quaternion_wxyz.copy(),
            cloud=self._latest_cloud(),
        )
        decision = self.agent.step(observation)
        command = np.asarray(decision.velocity_ned, dtype=float).reshape(3).copy()
        yaw = float(decision.yaw_rad)
        self.setpoint = Setpoint(velocity_ned=command, yaw_rad=wrap_pi(yaw) if math.isfinite(yaw) else None)
        self.step_times.append(t_now)
        self.step_positions.append(observation.position_ned)
        self.policy.append(str(decision.acting))
        self.commands.append(command)
        self.heuristic.append(float(decision.heuristic))
        self.step_ms.append(float(decision.timings.total_ms))
        self.guarded_steps += bool(getattr(decision, "guarded", False))
        self.governed_steps += bool(getattr(decision, "governed", False))
        return self.substeps

    def _fly(self, block: int) -> None:
        """Fly `block` sub-steps, then check the new samples for a crash and the goal, in order."""
        first = len(self.times)
        for _ in range(block):
            self.state = self.model.step(self.dt_s, self.setpoint, True)
            self.n += 1
            t_s = self.n * self.dt_s
            self.times.append(t_s)
            self.positions.append(self.state.position_ned.copy())
            self.velocities.append(self.state.velocity_ned.copy())
            self.quaternions.append(self.state.quaternion_wxyz.copy())
            self._scan_if_due(self.state, t_s)
        new_p = np.asarray(self.positions[first:])
        new_t = np.asarray(self.times[first:])
        hit = np.zeros(len(new_p), dtype=bool)
        if self.check_collisions:
            hit = self.world.clearance(new_p, new_t) < COLLISION_CLEARANCE_M
        at_goal = np.zeros(len(new_p), dtype=bool)
        if self.phases.phase == "track":
            at_goal = self.phases.within_goal(new_p)
        if hit.any() or at_goal.any():
            i_hit = int(np.argmax(hit)) if hit.any() else len(new_p)
            i_goal = int(np.argmax(at_goal)) if at_goal.any() else len(new_p)
            cut = first + min(i_hit, i_goal) + 1
            del self.times[cut:], self.positions[cut:], self.velocities[cut:], self.quaternions[cut:]
            if i_hit <= i_goal:
                self.crashed, self.end_reason = True, "collision"
            else:
                self.end_reason = self.phases.goal_reached(float(new_t[i_goal])).end

    def _scan_if_due(self, s: VehicleState, t_s: float) -> None:
        if t_s + _TIME_EPS_S >= self.next_scan * self.scan_period_s:
            self.pending = (s.position_ned.copy(), s.quaternion_wxyz.copy(), t_s, self.next_scan)
            while self.next_scan * self.scan_period_s <= t_s + _TIME_EPS_S:  # skip slots a long period passed over
                self.next_scan += 1

    def _latest_cloud(self) -> Cloud | None:
        if self.pending is not None:
            position, quaternion, t_s, scan_id = self.pending
            self.cloud = self.lidar.scan(position, quaternion, t_s, scan_id=scan_id)
            self.scans += 1
            self.pending = None
        return self.cloud

    def result(
        self, reference: Reference, name: str, seed: int, fdm: str, control_period_s: float, wall_s: float
    ) -> EpisodeResult:
        """The flown episode, its metrics computed."""
        times_arr = np.asarray(self.times, dtype=float)
        positions_arr = np.asarray(self.positions, dtype=float).reshape(-1, 3)
        start_time = self.phases.reference_t0_s
        metrics = compute_metrics(
            self.mission,
            times_arr,
            positions_arr,
            start_time_s=start_time if start_time is not None else math.inf,
            world=self.world,
            reference=reference,
            policy=self.policy,
            step_ms=self.step_ms,
            crashed=self.crashed,
            agent=name,
            seed=seed,
        )
        return EpisodeResult(
            mission=self.mission.name,
            agent=name,
            seed=int(seed),
            fdm=fdm,
            control_period_s=float(control_period_s),
            times_s=times_arr,
            positions_ned=positions_arr,
            velocities_ned=np.asarray(self.velocities, dtype=float).reshape(-1, 3),
            quaternions_wxyz=np.asarray(self.quaternions, dtype=float).reshape(-1, 4),
            step_times_s=np.asarray(self.step_times, dtype=float),
            step_positions_ned=np.asarray(self.step_positions, dtype=float).reshape(-1, 3),
            policy=tuple(self.policy),
            commands_ned=np.asarray(self.commands, dtype=float).reshape(-1, 3),
            heuristic=np.asarray(self.heuristic, dtype=float),
            step_ms=np.asarray(self.step_ms, dtype=float),
            start_time_s=start_time,
            end_reason=self.end_reason,
            end_time_s=float(times_arr[-1]),
            scans=self.scans,
            wall_s=wall_s,
            metrics=metrics,
            guarded_steps=self.guarded_steps,
            governed_steps=self.governed_steps,
        )
