"""One mission flown in one process, faster than real time: the core of `dualtrack bench` and of the
decision-core evaluation.

`fly(mission, agent)` builds the mission's world, reference, vehicle model (`sitl.runner.make_model`) and
LiDAR (`sitl.lidar.LidarSimulator`), and flies it on one simulated clock (the world's: seconds since the
vehicle was spawned, the clock of the cloud's capture times and of `Observation.t_s`):

1. Spawn: at rest on the ground (z = 0) below `mission.start`, plus a seeded horizontal jitter of at most
   `start_jitter_m` (for repeats with `--seeds N`), heading north (yaw 0).
2. Take-off: a position setpoint at `mission.start` (the model's position loop, as PX4's take-off flies
   it) until the vehicle is within 0.15 m of the start and slower than 0.2 m/s. That moment is
   `start_time_s`; the reference clock runs from it (t_ref = t - start_time_s).
3. Control: every `control_period_s` the agent gets an `Observation` built from the model's TRUE state
   (an ideal estimator, as the SITL reports it) and the latest complete LiDAR scan, and its Decision's
   `velocity_ned` and `yaw_rad` become the model's `Setpoint` for the next period. The model is
   sub-stepped at its own step (0.01 s simple, 0.004 s jsbsim).

LiDAR scans are taken on a fixed schedule, k / `mission.sensor.rate_hz` seconds of the world clock, from
the true pose of the first model sub-step at or after that time (whose time is the capture time); the
agent is handed the most recent scan whose capture time is <= now. The schedule runs during the take-off
too, so that the first control step already has a fresh cloud; a scan's rays are cast only when it is
handed to an agent (the world answers at the scan's own time, so this is the scan the SITL would send).

The episode ends:
- "goal": a sub-step sample within `mission.goal_radius_m` of the last reference point, after the start;
- "collision": a sub-step sample with `World.clearance` < 0.25 m (a crash, as the SITL reports one),
  climb included;
- "timeout": t - start_time_s > `mission.timeout_s`, or the take-off never reached the start (within
  `TAKEOFF_LIMIT_S` plus 2 s per metre of climb);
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
from perception.cloud import Cloud
from perception.frames import wrap_pi
from policies.brain import Decision, Observation, StepTimings
from policies.reference import Reference
from sitl.harness.metrics import RunMetrics, compute_metrics
from sitl.lidar import LidarConfig, LidarSimulator
from sitl.runner import FDMS, make_model
from sitl.vehicle import Setpoint, VehicleState
from sitl.world import World

EndReason = Literal["goal", "collision", "timeout", "wall_limit"]

MODEL_DT_S = {"simple": 0.01, "jsbsim": 0.004}  # the models' own steps (100 Hz and 250 Hz, as the SITL)
ARRIVAL_DISTANCE_M = 0.15  # take-off done: within this of the start ...
ARRIVAL_SPEED_MPS = 0.2  # ... and slower than this
TAKEOFF_LIMIT_S = 30.0  # the take-off gives up after this plus 2 s per metre from home to the start
_TIME_EPS_S = 1e-9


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
        return Decision(command, self.yaw_rad, "trt", math.nan, timings=StepTimings())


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
    if fdm not in MODEL_DT_S:
        raise ValueError(f"unknown vehicle model {fdm!r}; expected one of {', '.join(FDMS)}")
    dt_s = MODEL_DT_S[fdm]
    substeps = round(control_period_s / dt_s)
    if substeps < 1 or abs(substeps * dt_s - control_period_s) > 1e-9:
        raise ValueError(
            f"control_period_s must be a whole number of {fdm} model steps ({dt_s} s), got {control_period_s}"
        )
    if not (start_jitter_m >= 0.0 and math.isfinite(start_jitter_m)):
        raise ValueError(f"start_jitter_m must be a finite number >= 0, got {start_jitter_m}")
    name = agent_name or getattr(agent, "name", None) or "dual"
    wall_start = time.perf_counter()

    world = world if world is not None else World.from_mission(mission)
    reference = Reference.from_mission(mission)
    lidar_config = LidarConfig.from_mission(mission)
    lidar = LidarSimulator(world, lidar_config, seed=derive_seeds(seed)[1])
    model = make_model(fdm)
    home = spawn_position(mission, seed, start_jitter_m)
    state = model.reset(home, 0.0)
    agent.reset()

    start = mission.start_ned
    goal = mission.goal_ned
    goal_radius = mission.goal_radius_m
    check_collisions = world.has_obstacles
    takeoff_limit_s = TAKEOFF_LIMIT_S + 2.0 * float(np.linalg.norm(start - home))
    scan_period_s = lidar_config.period_s

    # Dense samples (every sub-step) and per-step records.
    times = [0.0]
    positions = [state.position_ned.copy()]
    velocities = [state.velocity_ned.copy()]
    quaternions = [state.quaternion_wxyz.copy()]
    step_times: list[float] = []
    step_positions: list[np.ndarray] = []
    policy: list[str] = []
    commands: list[np.ndarray] = []
    heuristic: list[float] = []
    step_ms: list[float] = []

    n = 0  # sub-steps flown; the world clock is n * dt_s (an integer count: no drift)
    next_scan = 0  # index of the next scheduled scan, at next_scan * scan_period_s
    scans = 0
    cloud: Cloud | None = None
    crashed = False
    start_time: float | None = None
    end_reason: EndReason | None = None
    setpoint = Setpoint(position_ned=start.copy(), yaw_rad=0.0)
    if check_collisions and float(world.clearance(state.position_ned, 0.0)) < COLLISION_CLEARANCE_M:
        crashed, end_reason = True, "collision"

    # A scan is due at each slot of the schedule; its pose and time are kept, and its rays are cast
    # when an agent is next handed the cloud (the world answers for any time, so this is the same scan
    # as casting it at once). Scans that no agent sees, during the take-off, are never cast.
    pending: tuple[np.ndarray, np.ndarray, float, int] | None = None

    def scan_if_due(s: VehicleState, t_s: float) -> None:
        nonlocal next_scan, pending
        if t_s + _TIME_EPS_S >= next_scan * scan_period_s:
            pending = (s.position_ned.copy(), s.quaternion_wxyz.copy(), t_s, next_scan)
            while next_scan * scan_period_s <= t_s + _TIME_EPS_S:  # skip slots a long period passed over
                next_scan += 1

    def latest_cloud() -> Cloud | None:
        nonlocal pending, cloud, scans
        if pending is not None:
            position, quaternion, t_s, scan_id = pending
            cloud = lidar.scan(position, quaternion, t_s, scan_id=scan_id)
            scans += 1
            pending = None
        return cloud

    scan_if_due(state, 0.0)
    while end_reason is None:
        t_now = n * dt_s
        if max_wall_s is not None and time.perf_counter() - wall_start > max_wall_s:
            end_reason = "wall_limit"
            break
        if start_time is None:
            # Take-off: one sub-step at a time until the vehicle has arrived at the start.
            if (
                float(np.linalg.norm(state.position_ned - start)) <= ARRIVAL_DISTANCE_M
                and float(np.linalg.norm(state.velocity_ned)) < ARRIVAL_SPEED_MPS
            ):
                start_time = t_now
                continue
            if t_now > takeoff_limit_s:
                end_reason = "timeout"
                break
            block = 1
        else:
            if t_now - start_time > mission.timeout_s + _TIME_EPS_S:
                end_reason = "timeout"
                break
            observation = Observation(
                t_s=t_now,
                reference_time_s=t_now - start_time,
                position_ned=state.position_ned.copy(),
                velocity_ned=state.velocity_ned.copy(),
                quaternion_wxyz=state.quaternion_wxyz.copy(),
                cloud=latest_cloud(),
            )
            decision = agent.step(observation)
            command = np.asarray(decision.velocity_ned, dtype=float).reshape(3).copy()
            yaw = float(decision.yaw_rad)
            setpoint = Setpoint(velocity_ned=command, yaw_rad=wrap_pi(yaw) if math.isfinite(yaw) else None)
            step_times.append(t_now)
            step_positions.append(observation.position_ned)
            policy.append(str(decision.acting))
            commands.append(command)
            heuristic.append(float(decision.heuristic))
            step_ms.append(float(decision.timings.total_ms))
            block = substeps

        # Fly `block` sub-steps, then check the new samples for a crash and the goal, in order.
        first = len(times)
        for _ in range(block):
            state = model.step(dt_s, setpoint, True)
            n += 1
            t_s = n * dt_s
            times.append(t_s)
            positions.append(state.position_ned.copy())
            velocities.append(state.velocity_ned.copy())
            quaternions.append(state.quaternion_wxyz.copy())
            scan_if_due(state, t_s)
        new_p = np.asarray(positions[first:])
        new_t = np.asarray(times[first:])
        hit = np.zeros(len(new_p), dtype=bool)
        if check_collisions:
            hit = world.clearance(new_p, new_t) < COLLISION_CLEARANCE_M
        at_goal = np.zeros(len(new_p), dtype=bool)
        if start_time is not None:
            at_goal = np.linalg.norm(new_p - goal, axis=1) <= goal_radius
        if hit.any() or at_goal.any():
            i_hit = int(np.argmax(hit)) if hit.any() else len(new_p)
            i_goal = int(np.argmax(at_goal)) if at_goal.any() else len(new_p)
            last = min(i_hit, i_goal)
            cut = first + last + 1
            del times[cut:], positions[cut:], velocities[cut:], quaternions[cut:]
            if i_hit <= i_goal:
                crashed, end_reason = True, "collision"
            else:
                end_reason = "goal"

    wall_s = time.perf_counter() - wall_start
    times_arr = np.asarray(times, dtype=float)
    positions_arr = np.asarray(positions, dtype=float).reshape(-1, 3)
    metrics = compute_metrics(
        mission,
        times_arr,
        positions_arr,
        start_time_s=start_time if start_time is not None else math.inf,
        world=world,
        reference=reference,
        policy=policy,
        step_ms=step_ms,
        crashed=crashed,
        agent=name,
        seed=seed,
    )
    return EpisodeResult(
        mission=mission.name,
        agent=name,
        seed=int(seed),
        fdm=fdm,
        control_period_s=float(control_period_s),
        times_s=times_arr,
        positions_ned=positions_arr,
        velocities_ned=np.asarray(velocities, dtype=float).reshape(-1, 3),
        quaternions_wxyz=np.asarray(quaternions, dtype=float).reshape(-1, 4),
        step_times_s=np.asarray(step_times, dtype=float),
        step_positions_ned=np.asarray(step_positions, dtype=float).reshape(-1, 3),
        policy=tuple(policy),
        commands_ned=np.asarray(commands, dtype=float).reshape(-1, 3),
        heuristic=np.asarray(heuristic, dtype=float),
        step_ms=np.asarray(step_ms, dtype=float),
        start_time_s=start_time,
        end_reason=end_reason,
        end_time_s=float(times_arr[-1]),
        scans=scans,
        wall_s=wall_s,
        metrics=metrics,
    )
