"""The decision core: `Brain.step(observation) -> Decision`, the one function that the flight process,
the bench, replay and the tests call.

Synchronous and deterministic: it reads no clock, socket or file. Given the same sequence of
observations it returns the same decisions, bit for bit (its timings aside, which a caller-supplied
timer measures and which never feed back into a decision). Its state is what the paper's method needs
between steps: the last velocity command (actions are changes of it) and which policy acted last (the
switch's criteria).

One step (the paper's Fig. 1 and "Mechanism"):
1. refuse what must not reach a policy: non-finite state (hold), no cloud yet or a stale one (brake
   to a hover and wait: DESIGN.md's safety behaviour);
2. perception: the raw cloud to the level frame, motion compensated, cropped, voxel filtered, encoded;
3. the collision heuristic (Algorithm 1) on the measured velocity: S_col when negative;
4. the switch (the paper's collision criteria): pi_cva in S_col; once pi_cva has control it keeps it
   until a w-step look-ahead rollout of pi_trt stays out of S_col at every step;
5. the acting policy's action, a change of the velocity command, clamped to the vehicle's limits;
6. the brake guard (policies.guard): the command's speed towards what lies on its path, or on the
   measured velocity's, is bounded so that the vehicle can stop short of it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Protocol

import numpy as np

from perception.cloud import Cloud, Coverage
from perception.encoding import encode
from perception.frames import euler_to_quat_wxyz
from perception.heuristic import FORMS, HeuristicConfig, blocked_along, collision_heuristic
from perception.jit import jit
from perception.level import LevelCloud, LevelConfig, preprocess
from perception.near_field import NearFieldConfig, NearFieldMemory
from perception.sectors import SectorConfig, SectorMemory
from policies.governor import GovernorConfig, GovernorMemory, govern
from policies.guard import GuardConfig, GuardMemory, guard_command
from policies.observations import (
    REJOIN_LEAD_M,
    ObservationConfig,
    _clipped,
    apply_action,
    clip_norm,
    cva_observation,
    rejoin_point,
    single_observation,
    trt_observation,
    trt_observation_from_points,
)
from policies.reference import Reference

Acting = Literal["trt", "cva", "single", "apf", "optim", "apf-guarded", "optim-guarded", "transit", "hold"]

# The way to the mission's start (`Brain.transit`): a proportional approach at this gain (1/s), at most
# this speed, under the brake guard.
TRANSIT_GAIN_PER_S = 1.0
TRANSIT_SPEED_MPS = 1.0
TRANSIT_GROUND_BAND_M = 0.3  # points this close above the ground under the arming point are that ground


class Policy(Protocol):
    """What the Brain needs of a policy: policies.runtime.PolicyModel is one."""

    @property
    def kind(self) -> str: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class Observation:
    """Everything one step decides on.

    t_s: the vehicle's clock (MAVLink time_boot_ms / 1000, the clock of the cloud's capture time).
    reference_time_s: the reference clock (0 when the vehicle reached the mission's start).
    position_ned (3,) m, velocity_ned (3,) m/s, quaternion_wxyz (4,) body-to-NED: the vehicle's estimate.
    cloud: the latest scan (whole, or with the sectors that arrived), or None before the first one.
    link_round_trip_s: the MAVLink round trip the flight process measured (TIMESYNC), seconds: the state
    arrived about half of it late and the command will arrive the other half late, so the brake guard
    adds it to the vehicle's dead time. 0 in the bench (no link) and before it is measured.
    """

    t_s: float
    reference_time_s: float
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    quaternion_wxyz: np.ndarray
    cloud: Cloud | None
    link_round_trip_s: float = 0.0


@dataclass(frozen=True)
class StepTimings:
    """Milliseconds spent in each part of a step (measured by the Brain's timer; not part of a decision).

    cpu_ms: the processor time the step's thread used (its cpu_timer, time.thread_time): what the step's
    own work cost, without the time the thread waited (another process on its core, the virtual
    machine's steal time, the GIL held by another thread). A compile shows in both; a preemption only
    in total_ms. nan when not measured."""

    perception_ms: float = 0.0
    policy_ms: float = 0.0
    switch_ms: float = 0.0
    total_ms: float = 0.0
    cpu_ms: float = math.nan


def with_cpu_ms(decision: Decision, cpu_ms: float) -> Decision:
    return dataclasses.replace(decision, timings=dataclasses.replace(decision.timings, cpu_ms=cpu_ms))


@dataclass(frozen=True)
class Decision:
    """What to command: velocity_ned (3,) m/s and yaw_rad, and why.

    acting: the policy that produced the command ("hold" when no policy may act, "transit" on the way to
    the mission's start: `Brain.transit`).
    heuristic: the collision heuristic's value for the measured velocity (nan when not computed).
    reason: why the vehicle holds, or "" when a policy acted.
    dropped_points: non-finite points removed from this step's cloud.
    guarded: the brake guard lowered the policy's command (policies.guard).
    governed: the deviation governor lowered the command's speed away from the reference
    (policies.governor). sectors_unknown: sectors of the scan that neither arrived nor were seen
    lately (perception.sectors): the guard braked towards them.

    The decision core, the baselines and the harness build their decisions with the two constructors,
    `commanded` and `hold`, which name every field: a new field gets a parameter in both.
    """

    velocity_ned: np.ndarray
    yaw_rad: float
    acting: Acting
    heuristic: float
    reason: str = ""
    dropped_points: int = 0
    cloud_age_s: float = math.nan
    timings: StepTimings = field(default_factory=StepTimings)
    guarded: bool = False
    governed: bool = False
    sectors_unknown: int = 0

    @classmethod
    def commanded(
        cls,
        velocity_ned: np.ndarray,
        yaw_rad: float,
        acting: Acting,
        *,
        timings: StepTimings,
        heuristic: float = math.nan,
        dropped_points: int = 0,
        cloud_age_s: float = math.nan,
        guarded: bool = False,
        governed: bool = False,
        sectors_unknown: int = 0,
    ) -> Decision:
        """A command that `acting` produced (not a hold: no reason). The defaults: not computed (the
        heuristic), nothing dropped, no cloud age, neither guarded nor governed, no sector unknown."""
        return cls(
            velocity_ned=velocity_ned,
            yaw_rad=yaw_rad,
            acting=acting,
            heuristic=heuristic,
            reason="",
            dropped_points=dropped_points,
            cloud_age_s=cloud_age_s,
            timings=timings,
            guarded=guarded,
            governed=governed,
            sectors_unknown=sectors_unknown,
        )

    @classmethod
    def hold(cls, reason: str, yaw_rad: float, elapsed_ms: float, cloud_age_s: float = math.nan) -> Decision:
        """Brake to a hover: a zero velocity command (PX4 brakes within its acceleration limit), and why;
        elapsed_ms: the step's time (its timings' total_ms)."""
        return cls(
            velocity_ned=np.zeros(3),
            yaw_rad=yaw_rad,
            acting="hold",
            heuristic=math.nan,
            reason=reason,
            dropped_points=0,
            cloud_age_s=cloud_age_s,
            timings=StepTimings(total_ms=elapsed_ms),
            guarded=False,
            governed=False,
            sectors_unknown=0,
        )


@dataclass(frozen=True)
class VelocityResponse:
    """How the vehicle follows a velocity command, for the look-ahead: first order with time constant
    tau, the acceleration limited, as the `simple` SITL model (sitl/dynamics_simple.py) responds."""

    time_constant_s: float = 0.15
    max_accel_mps2: float = 2.0

    def step(self, velocity_ned: np.ndarray, command_ned: np.ndarray, dt_s: float) -> np.ndarray:
        """The velocity (3,) m/s after dt_s: v + clip_norm((c - v) * min(1, dt / tau), max_accel * dt)."""
        out = np.empty(3)
        _response_step(
            np.asarray(velocity_ned, dtype=np.float64).reshape(3),
            np.asarray(command_ned, dtype=np.float64).reshape(3),
            min(1.0, dt_s / self.time_constant_s),
            self.max_accel_mps2 * dt_s,
            out,
        )
        return out


@jit
def _response_step(velocity, command, gain, max_change_mps, out):
    """VelocityResponse.step's arithmetic into out (3,), compiled for the look-ahead's rollout."""
    x = (command[0] - velocity[0]) * gain
    y = (command[1] - velocity[1]) * gain
    z = (command[2] - velocity[2]) * gain
    x, y, z = _clipped(x, y, z, max_change_mps)
    out[0], out[1], out[2] = velocity[0] + x, velocity[1] + y, velocity[2] + z


# The switch's collision cone, metres: a heading is in S_col when it brings the vehicle's centre within
# this of a point. The bare collision distance (0.25 m) puts the trigger too late: after pi_cva hands
# back, pi_trt grazes past the edge of a cone on a path that curves into it, and by the time the heading
# enters the cone the 2 m/s^2 a policy may command cannot pull the vehicle out (most of the collisions at
# 0.25 m were so). Chosen on 200 validation worlds (seeds 3000-3099, used neither in training nor for the
# figures), the cones' success rates in docs/BENCHMARKS.md, "The switch's collision cone".
SWITCH_RADIUS_M = 0.45
SWITCH_HEURISTIC = HeuristicConfig(vehicle_radius_m=SWITCH_RADIUS_M)
# After how many rollout states the look-ahead tests the new ones for S_col (and the last, w).
LOOKAHEAD_CHECKS = (5, 12)


@dataclass(frozen=True)
class BrainConfig:
    """The decision core's parameters.

    lookahead_w: the switch's horizon w, in control steps (0 with `naive`: the paper's eq. a_simple).
    15 (0.6 s), chosen on the 200 validation worlds (seeds 3000-3099) with the 0.45 m switch cone: the
    horizon changes the hand-overs per run far more than the success rate there, and w = 15 is the longest
    horizon whose steps stay under the 3 ms p99 budget in flown worlds (the figures: docs/BENCHMARKS.md,
    "The switch: look-ahead horizon w, and naive switching").
    naive_switch: switch on the current state only (the ablation baseline).
    stale_cloud_s: a cloud older than this makes the vehicle brake to a hover (DESIGN.md: 0.3 s).
    future_cloud_s: a cloud stamped more than this after the observation's time is refused as well (the
    clocks disagree, or the stamp is forged: a cloud from the future is never fresh), and so is a cloud
    whose age is not a number.
    max_speed_mps: the mission's vehicle limit; every command is clamped to it.
    yaw_rad: the heading held throughout (the LiDAR sees all around; turning would only smear it).
    guard: the brake guard applied to every policy command (policies.guard), or None to fly the
    policies' commands as they are (the ablation). The look-ahead rollout flies pi_trt without it.
    governor: the deviation governor (policies.governor) on the dual agent's commands (GovernorConfig(),
    the default: it ends each detour where the path clears, and puts the dual agent's M_dev under the
    paper's in all six scenarios on `simple`; docs/RESULTS.md), or None: `without_governor` gives the
    configuration shipped before it, the ablation.
    sectors: the memory of the scan's sectors that did not arrive (perception.sectors): how old a
    remembered sector may be, and the guard's virtual wall across one that is older.
    near_field: the memory of what a sensor with a minimum range can no longer see (perception.near_field):
    off by default; `brain_config` in flight/mission.py turns it on for a mission whose sensor is blinder near
    than the level frame's crop (an Ouster OS0/OS1, a VLP-16).
    heuristic: the switch's collision heuristic, SWITCH_HEURISTIC: Algorithm 1 with a collision cone of
    SWITCH_RADIUS_M, the 0.25 m collision distance plus a margin (see there). pi_cva's reward keeps the
    plain 0.25 m cone (policies.training.envs).
    """

    observation: ObservationConfig = field(default_factory=ObservationConfig)
    level: LevelConfig = field(default_factory=LevelConfig)
    heuristic: HeuristicConfig = field(default_factory=lambda: SWITCH_HEURISTIC)
    response: VelocityResponse = field(default_factory=VelocityResponse)
    lookahead_w: int = 15
    naive_switch: bool = False
    stale_cloud_s: float = 0.3
    future_cloud_s: float = 0.1
    max_speed_mps: float = 1.5
    yaw_rad: float = 0.0
    guard: GuardConfig | None = field(default_factory=GuardConfig)
    governor: GovernorConfig | None = field(default_factory=GovernorConfig)
    sectors: SectorConfig = field(default_factory=SectorConfig)
    near_field: NearFieldConfig = field(default_factory=NearFieldConfig)


def with_governor(config: BrainConfig, governor: GovernorConfig | None = None) -> BrainConfig:
    """`config` with the deviation governor on (GovernorConfig() unless given) and pi_cva's rejoin point
    held within the shipped lead (ObservationConfig.rejoin_lead_m), as the default is."""
    return dataclasses.replace(
        config,
        governor=governor or GovernorConfig(),
        observation=dataclasses.replace(config.observation, rejoin_lead_m=REJOIN_LEAD_M),
    )


def without_governor(config: BrainConfig) -> BrainConfig:
    """`config` without the deviation governor and with pi_cva's rejoin point uncapped: the decision core
    as shipped before the governor (the ablation; `dualtrack bench --no-governor`)."""
    return dataclasses.replace(
        config, governor=None, observation=dataclasses.replace(config.observation, rejoin_lead_m=None)
    )


def learned_only(config: BrainConfig) -> BrainConfig:
    """`config` as the paper's method was trained, with nothing hand-written changing a policy's command:
    no brake guard (and so no slide), no deviation governor, pi_cva's rejoin point uncapped. What stays is
    the method itself (the switch with its look-ahead, the perception) and the refusals that hold the
    vehicle instead of acting (no cloud, a stale cloud, a non-finite state), and the mission's speed limit.
    `dualtrack bench --learned-only`, `python -m sitl.harness.evaluate_worlds --learned-only`."""
    return dataclasses.replace(without_governor(config), guard=None)


def with_heuristic_form(config: BrainConfig, form: str) -> BrainConfig:
    """`config` with the switch's collision heuristic in `form`: "azimuth" (Algorithm 1's planar form) or
    "3d" (cones on the sphere: a beam, a ceiling or a window is judged by the velocity's 3D direction;
    perception.heuristic). The cone's radius and every other parameter stay. `--heuristic` of the bench
    and of `python -m sitl.harness.evaluate_worlds`."""
    return dataclasses.replace(config, heuristic=dataclasses.replace(config.heuristic, form=form))


def is_learned_only(config: BrainConfig) -> bool:
    """Whether `config` lets no hand-written layer change a policy's command (see learned_only)."""
    return config.guard is None and config.governor is None


def refuse_or_perceive(
    obs: Observation, config: BrainConfig, needs_reference_time: bool = True
) -> tuple[str, float, LevelCloud | None]:
    """The refusals and the perception every agent shares (DESIGN.md's safety behaviour):
    (reason, cloud age s, level cloud). A non-empty reason means hold, and then the level cloud is None:
    a non-finite state, no cloud yet, a cloud older than `config.stale_cloud_s` or stamped more than
    `config.future_cloud_s` in the future, or a cloud that
    `preprocess` refuses. Otherwise the reason is "" and the level cloud is the scan in the level frame,
    motion compensated, cropped and voxel filtered (its non-finite points dropped and counted).
    needs_reference_time=False: the reference clock may be NaN (the way to the start, before it runs)."""
    state = (obs.position_ned, obs.velocity_ned, obs.quaternion_wxyz)
    if not all(np.all(np.isfinite(np.asarray(x, dtype=float))) for x in state) or not (
        math.isfinite(obs.t_s) and (math.isfinite(obs.reference_time_s) or not needs_reference_time)
    ):
        return "non-finite state", math.nan, None
    if obs.cloud is None:
        return "no cloud yet", math.nan, None
    age_s = obs.t_s - obs.cloud.capture_time_s
    if age_s > config.stale_cloud_s:
        return f"stale cloud ({age_s:.2f} s old)", age_s, None
    if not age_s >= -config.future_cloud_s:  # NaN included
        return f"cloud from the future ({-age_s:.2f} s ahead)", age_s, None
    try:
        level = preprocess(obs.cloud, obs.quaternion_wxyz, obs.velocity_ned, obs.t_s, config.level)
    except ValueError as exc:  # a malformed cloud: nothing to decide on
        return f"bad cloud: {exc}", age_s, None
    return "", age_s, level


def new_guard_memory(config: BrainConfig) -> GuardMemory | None:
    """A fresh memory for the brake guard of a new flight, or None when config.guard is None (no guard)."""
    return None if config.guard is None else GuardMemory(config.guard)


def apply_guard(
    memory: GuardMemory | None,
    obs: Observation,
    command: np.ndarray,
    velocity: np.ndarray,
    points_level: np.ndarray,
    max_speed_mps: float,
    unknown_points: np.ndarray | None = None,
) -> tuple[np.ndarray, bool]:
    """The brake guard on a policy's clamped command (policies.guard), with its slide out of a standoff:
    the command to send and whether the guard changed it. memory: the agent's GuardMemory (it holds the
    guard's config and state: the commands it sent, the stopping model's pipeline; the tracker of moving
    clusters, whose predicted points are bounded against too); None: no guard. The guard keeps its
    brake within max_speed_mps (its component along the bound, less speed across it); the result is
    clamped to max_speed_mps again, keeping its direction, so that no command exceeds the mission's
    limit (DESIGN.md: the output is clamped to the vehicle's limits before it is sent).
    unknown_points: the virtual wall across the scan's unknown sectors (perception.sectors), bounded
    against like the points out of view. The observation's link_round_trip_s is added to the stopping
    model's dead time (`guard_with_round_trip`)."""
    if memory is None:
        return command, False
    base = memory.config
    if obs.link_round_trip_s > 0.0:  # a late state and a late command: both are dead time of the loop
        memory.config = guard_with_round_trip(base, obs.link_round_trip_s)
    try:
        return _apply_guard(memory, obs, command, velocity, points_level, max_speed_mps, unknown_points)
    finally:
        memory.config = base


@functools.lru_cache(maxsize=64)
def _guard_with_round_trip(config: GuardConfig, round_trip_ms: int) -> GuardConfig:
    return dataclasses.replace(config, dead_time_s=config.dead_time_s + round_trip_ms / 1e3)


def guard_with_round_trip(config: GuardConfig, round_trip_s: float) -> GuardConfig:
    """The guard's config with the link's round trip (rounded up to the millisecond) added to the vehicle's
    dead time: the state arrived half of it late, and the command arrives the other half late."""
    if not (round_trip_s > 0.0 and math.isfinite(round_trip_s)):
        return config
    return _guard_with_round_trip(config, math.ceil(min(round_trip_s, 2.0) * 1e3))


def _apply_guard(memory, obs, command, velocity, points_level, max_speed_mps, unknown_points):
    hidden = memory.hidden(obs.cloud.scan_id, points_level, obs.position_ned, obs.cloud.capture_time_s, velocity)
    moving = memory.moving_points(obs.t_s, obs.position_ned, velocity)
    if moving.shape[0]:
        hidden = np.concatenate([hidden, moving])
    if unknown_points is not None and unknown_points.shape[0]:  # sectors not seen lately (perception.sectors)
        hidden = np.concatenate([hidden, unknown_points])
    issued = memory.issued(obs.t_s)
    memory.max_speed_mps = max_speed_mps
    guarded, changed = guard_command(command, velocity, points_level, memory.config, hidden, issued, max_speed_mps)
    out, changed = memory.slide(command, guarded, changed, velocity, points_level, hidden, issued)
    out = clip_norm(out, max_speed_mps)
    memory.sent(obs.t_s, out)
    return out, changed


_warm = False


def warm_up() -> None:
    """Run every compiled kernel once (perception's, the guard's and the governor's on a tiny scan in
    float32 and in float64, the layouts they see; the observation's, the action's, the velocity
    response's and the reference's nearest point), so that no step waits for numba to compile or load
    them (perception.jit). Once per process; the agents call it when they are built, before any flight."""
    global _warm
    if _warm:
        return
    observation = ObservationConfig()
    line = Reference(np.array([[0.0, 0.0, -2.0], [1.0, 0.0, -2.0]]))
    line.nearest(np.zeros(3))
    x = trt_observation(line, 0.0, np.zeros(3), np.zeros(3), np.zeros(3), observation)
    apply_action(np.zeros(3), x[:3], observation)
    VelocityResponse().step(np.zeros(3), np.ones(3), 0.04)
    level_config = LevelConfig()
    guard = GuardConfig()
    governor = GovernorConfig()
    north = np.array([1.0, 0.0, 0.0])
    for dtype in (np.float32, np.float64):
        points = np.array([[1.0, 0.1, 0.2], [0.5, -0.3, 0.4], [1.2, 0.0, 0.05], [np.nan, 0.0, 0.0]], dtype=dtype)
        level = preprocess(Cloud(points, 0.0), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), 0.0, level_config)
        for cloud in (level.points, points[:3]):
            encode(cloud)
            for form in FORMS:  # the planar kernels and the 3D one
                heuristic = HeuristicConfig(form=form)
                collision_heuristic(cloud, np.array([1.0, 0.0, 0.0]), heuristic)
                blocked_along(cloud, np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]]), heuristic)
            hidden = GuardMemory(guard).hidden(0, cloud, np.array([0.0, 0.0, -2.0]), 0.0)  # and the tracker's
            guard_command(np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), cloud, guard, hidden)
            govern(north, np.array([0.0, 0.3, 0.0]), north, cloud, governor, np.array([1.0, -0.3, 0.0]))
    _warm = True


@dataclass(frozen=True)
class WarmUpReport:
    """What `Brain.rehearse` did: seconds it took, the compiled (kernel, signature) pairs in the process
    after it, and how many of them it added (0 when everything was compiled or loaded already)."""

    seconds: float
    signatures: int
    added: int


def rehearsal_clouds(dtype) -> list[Cloud]:
    """The synthetic scans of a rehearsal (sensor frame, identity mount; `dtype` float32 as the wire gives
    them, float64 as a test may): a wall 1.2 m ahead with a NaN row, the wall moved out of reach (the
    look-ahead's hand-back), a box top below the vehicle (the guard's memory of what drops out of view),
    an empty scan, and the wall as a stream's scan with sectors missing."""
    ys, zs = np.meshgrid(np.arange(-1.0, 1.01, 0.06), np.arange(-0.6, 0.61, 0.06))
    wall = np.column_stack([np.full(ys.size, 1.2), ys.ravel(), zs.ravel()])
    far = np.array([[3.5, 2.0, 0.0], [-3.0, -2.5, 0.3], [0.0, 3.8, -0.5]])
    gx, gy = np.meshgrid(np.arange(-0.6, 0.61, 0.08), np.arange(-0.6, 0.61, 0.08))
    below = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, 0.45)])
    clouds = [
        np.vstack([wall, far, [[np.nan, 0.0, 0.0]]]),
        np.vstack([wall + [0.5, 0.0, 0.0], far]),
        np.vstack([wall + [2.5, 1.5, 0.0], far]),
        np.vstack([below, far]),
        np.zeros((0, 3)),
    ]
    out = [Cloud(c.astype(dtype), 0.0, i) for i, c in enumerate(clouds)]
    # The wall again, as a scan of the cloud stream with sectors missing (perception.sectors): remembered
    # and unknown sectors, and the guard's virtual wall.
    out.append(Cloud(out[0].points_sensor, 0.0, len(out), coverage=Coverage(72, tuple(range(20, 50)))))
    return out


class Brain:
    """The dual-agent decision core for one mission's reference.

    trt, cva: the two policies (kind "trt" and "cva"). timer: a monotonic clock in seconds used only to
    report timings (default time.perf_counter); it never changes a decision.
    """

    name = "dual"

    def __init__(
        self,
        reference: Reference,
        trt: Policy,
        cva: Policy,
        config: BrainConfig | None = None,
        timer: Callable[[], float] = time.perf_counter,
        cpu_timer: Callable[[], float] = time.thread_time,
    ):
        if trt.kind != "trt" or cva.kind != "cva":
            raise ValueError(f"Brain needs a trt and a cva policy, got {trt.kind!r} and {cva.kind!r}")
        self.reference = reference
        self.trt = trt
        self.cva = cva
        self.config = config or BrainConfig()
        self._timer = timer
        self._cpu_timer = cpu_timer
        self.reset()
        warm_up()

    def rehearse(self) -> WarmUpReport:
        """Step this Brain through synthetic scenes (`rehearsal_clouds`, in float32 and float64), then
        reset it: every compiled kernel gets the signatures it meets at its real call sites in flight
        (dtypes, layouts, contiguity; `warm_up`'s direct calls cover the branches a rehearsal may not
        reach), and both ONNX sessions have run. The flight process calls it before it arms, so that no
        control step waits for a compiler or a first inference; a test flies whole missions afterwards
        with compiling turned off (perception.jit.sealed). Deterministic, and it leaves no trace: the
        Brain is reset at the end."""
        from perception import jit as kernels

        begin, count = time.perf_counter(), kernels.signature_count()
        warm_up()  # already done when the Brain was built, unless compiling was turned off since
        start = np.asarray(self.reference.position(0.0), dtype=float)
        tangent = np.asarray(self.reference.position(0.5), dtype=float) - start
        heading = tangent / max(float(np.linalg.norm(tangent)), 1e-9)
        quaternion = euler_to_quat_wxyz(0.0, 0.0, math.atan2(heading[1], heading[0]))
        for dtype in (np.float32, np.float64):
            self.reset()
            t_s = 10.0
            for k, cloud in enumerate([c for c in rehearsal_clouds(dtype) for _ in range(4)]):
                t_s += self.config.observation.period_s
                scan = dataclasses.replace(cloud, capture_time_s=t_s - 0.02, scan_id=k)
                for speed, at in ((1.0, 0.0), (0.1, 0.3)):  # moving, then nearly at a standstill
                    obs = Observation(t_s, at + 0.04 * k, start, heading * speed, quaternion, scan)
                    self.step(obs)
                self.transit(obs, start + heading, float(start[2]) + 0.45)  # the way to the start, its ground
            self.step(Observation(t_s, 0.0, start, heading, quaternion, None))  # no cloud yet: hold
        self.reset()
        return WarmUpReport(time.perf_counter() - begin, kernels.signature_count(), kernels.signature_count() - count)

    def reset(self) -> None:
        """Forget the last command, the last acting policy and the guard's memory (a new flight)."""
        self._command = np.zeros(3)
        self._last: Acting = "hold"
        self._guard_memory = new_guard_memory(self.config)
        self._sectors = SectorMemory(self.config.sectors)
        self._near = NearFieldMemory(self.config.near_field)
        self._governor_memory = GovernorMemory(self.config.governor) if self.config.governor is not None else None

    @property
    def command_ned(self) -> np.ndarray:
        return self._command.copy()

    @property
    def governor_releases(self) -> int:
        """How many times this flight the governor stood aside from a standstill (policies.governor)."""
        return self._governor_memory.releases if self._governor_memory is not None else 0

    def step(self, obs: Observation) -> Decision:
        cpu = self._cpu_timer()
        decision = self._step(obs)
        return with_cpu_ms(decision, (self._cpu_timer() - cpu) * 1e3)

    def _step(self, obs: Observation) -> Decision:
        start = self._timer()
        cfg = self.config
        # Refusals, then perception: the cloud in the level frame, and what the policies see of it.
        reason, age_s, level = refuse_or_perceive(obs, cfg)
        if level is None:
            return self._hold(reason, start, age_s, obs.t_s)
        filled = self._sectors.fill(obs.cloud, level, obs.position_ned)
        points, _ = self._near.fill(obs.cloud, level, filled.points, obs.position_ned)
        position = np.asarray(obs.position_ned, dtype=float)
        velocity = np.asarray(obs.velocity_ned, dtype=float)
        heuristic = collision_heuristic(points, velocity, cfg.heuristic)
        perceived = self._timer()

        # The switch (the paper's collision criteria).
        if heuristic.blocked:
            acting: Acting = "cva"
        elif self._last == "cva" and not cfg.naive_switch and not self._lookahead_clear(obs, points):
            acting = "cva"
        else:
            acting = "trt"
        switched = self._timer()

        if acting == "trt":
            x = trt_observation(
                self.reference, obs.reference_time_s, position, velocity, self._command, cfg.observation
            )
            action = self.trt.act(x)
            target = None  # pi_trt's is q(t): the governor's alone, computed only when it is on
        else:
            encoding = encode(points, cfg.observation.encoding)
            target = rejoin_point(self.reference, obs.reference_time_s, position, cfg.observation)
            x = cva_observation(encoding, position, velocity, self._command, target, cfg.observation)
            action = self.cva.act(x)
        command = clip_norm(apply_action(self._command, action, cfg.observation), cfg.max_speed_mps)
        governed = False
        memory = self._governor_memory
        if memory is not None:
            _, arc_m = self.reference.nearest(position)
            if not memory.released:
                offset = position - self.reference.position_at_arc_length(arc_m)
                tangent = self.reference.tangent_at_arc_length(arc_m)
                if target is None:
                    target = self.reference.position(obs.reference_time_s)
                command, governed = govern(command, offset, tangent, points, cfg.governor, target - position)
            memory.note(float(arc_m), acting)
        command, guarded = apply_guard(
            self._guard_memory, obs, command, velocity, points, cfg.max_speed_mps, filled.unknown_points
        )
        self._command = command
        self._last = acting
        end = self._timer()
        timings = StepTimings(
            perception_ms=(perceived - start) * 1e3,
            switch_ms=(switched - perceived) * 1e3,
            policy_ms=(end - switched) * 1e3,
            total_ms=(end - start) * 1e3,
        )
        return Decision.commanded(
            command.copy(),
            cfg.yaw_rad,
            acting,
            timings=timings,
            heuristic=float(heuristic.value),
            dropped_points=level.dropped_nonfinite,
            cloud_age_s=age_s,
            guarded=guarded,
            governed=governed,
            sectors_unknown=len(filled.unknown),
        )

    def transit(self, obs: Observation, target_ned: np.ndarray, ground_z_ned: float | None = None) -> Decision:
        """The way to a point (the mission's start: the climb from the arming point and the move beside
        it), with no policy: a velocity towards target_ned (3,) NED m, proportional to the distance
        (TRANSIT_GAIN_PER_S) and at most TRANSIT_SPEED_MPS, changed by at most the acceleration limit per
        step as a policy's command is, then bounded by the brake guard against the cloud exactly as a
        policy's command is. The same refusals as `step` (no cloud, a stale one, a non-finite state:
        hold). ground_z_ned: the ground's z under the arming point (NED, m), or None: points within
        TRANSIT_GROUND_BAND_M above it are the ground the vehicle takes off from, not an obstacle, and
        the guard does not see them (on the ground, wind slides the vehicle over its own ground points:
        the guard would brake it back and forth instead of letting it climb). Pure and deterministic like
        `step`; the flight log records the target and the ground, so that replay re-runs it. The state
        it leaves (the last command, the guard's memory) is the flight's: the flight process resets the
        Brain when tracking begins."""
        cpu = self._cpu_timer()
        decision = self._transit(obs, target_ned, ground_z_ned)
        return with_cpu_ms(decision, (self._cpu_timer() - cpu) * 1e3)

    def _transit(self, obs: Observation, target_ned: np.ndarray, ground_z_ned: float | None = None) -> Decision:
        start = self._timer()
        cfg = self.config
        reason, age_s, level = refuse_or_perceive(obs, cfg, needs_reference_time=False)  # no clock yet
        target = np.asarray(target_ned, dtype=np.float64).reshape(3)
        if level is None or not np.all(np.isfinite(target)):
            return self._hold(reason or "non-finite transit target", start, age_s, obs.t_s)
        position = np.asarray(obs.position_ned, dtype=float)
        velocity = np.asarray(obs.velocity_ned, dtype=float)
        wanted = clip_norm(TRANSIT_GAIN_PER_S * (target - position), min(TRANSIT_SPEED_MPS, cfg.max_speed_mps))
        oc = cfg.observation
        command = self._command + clip_norm(wanted - self._command, oc.max_accel_mps2 * oc.period_s)
        filled = self._sectors.fill(obs.cloud, level, obs.position_ned)
        points, _ = self._near.fill(obs.cloud, level, filled.points, obs.position_ned)
        if ground_z_ned is not None and math.isfinite(ground_z_ned):
            # Level frame z = the point's z - the vehicle's (NED: down is positive).
            points = points[points[:, 2] < float(ground_z_ned) - position[2] - TRANSIT_GROUND_BAND_M]
        command, guarded = apply_guard(
            self._guard_memory, obs, command, velocity, points, cfg.max_speed_mps, filled.unknown_points
        )
        self._command = command
        self._last = "hold"  # the switch starts afresh: no policy has acted
        elapsed_ms = (self._timer() - start) * 1e3
        return Decision.commanded(
            command.copy(),
            cfg.yaw_rad,
            "transit",
            timings=StepTimings(perception_ms=elapsed_ms, total_ms=elapsed_ms),
            dropped_points=level.dropped_nonfinite,
            cloud_age_s=age_s,
            guarded=guarded,
            sectors_unknown=len(filled.unknown),
        )

    def _lookahead_clear(self, obs: Observation, points_level: np.ndarray) -> bool:
        """Whether w steps of pi_trt, rolled out through the velocity response against the current cloud,
        stay out of S_col at every step (the paper's "no further switches for a specified horizon").

        The obstacles stay where the cloud saw them while the vehicle moves. The reference points of all
        w observations are evaluated at once (their times do not depend on the rollout), and S_col is
        tested a chunk of states at a time in one pass (perception.heuristic.blocked_along): after
        states 1-5, 6-12 and 13-w, so that a rollout that runs into S_col early (most of those made while
        pi_cva holds control) stops there. The answer is the same as testing all w at the end."""
        cfg = self.config
        oc = cfg.observation
        dt = oc.period_s
        w = cfg.lookahead_w
        if w <= 0:
            return True
        reach_m = cfg.heuristic.trigger_range_m + w * dt * cfg.max_speed_mps
        near = points_level[np.einsum("ij,ij->i", points_level, points_level) <= reach_m**2]
        times = (
            obs.reference_time_s
            + dt * np.arange(w)[:, None]
            + oc.lookahead_step_s * np.arange(oc.lookahead_steps + 1)[None, :]
        )
        reference_points = self.reference.position(times.ravel()).reshape(w, oc.lookahead_steps + 1, 3)
        p0 = np.asarray(obs.position_ned, dtype=float)
        p = p0.copy()
        v = np.asarray(obs.velocity_ned, dtype=float).copy()
        command = self._command.copy()
        offsets = np.empty((w, 3))
        velocities = np.empty((w, 3))
        tested = 0
        for k in range(w):
            x = trt_observation_from_points(reference_points[k], p, v, command, oc)
            command = clip_norm(apply_action(command, self.trt.act(x), oc), cfg.max_speed_mps)
            v = cfg.response.step(v, command, dt)
            p = p + v * dt
            offsets[k], velocities[k] = p - p0, v
            if k + 1 in LOOKAHEAD_CHECKS or k + 1 == w:
                if blocked_along(near, offsets[tested : k + 1], velocities[tested : k + 1], cfg.heuristic).any():
                    return False
                tested = k + 1
        return True

    def _hold(self, reason: str, start: float, age_s: float = math.nan, t_s: float = math.nan) -> Decision:
        """Brake to a hover: a zero velocity command (PX4 brakes within its acceleration limit). The guard's
        model of the commands in the pipeline notes the zero, so that it does not count on the brake it
        sent last (policies.guard.GuardMemory.issued)."""
        self._command = np.zeros(3)
        self._last = "hold"
        if self._guard_memory is not None and math.isfinite(t_s):
            self._guard_memory.sent(t_s, self._command)
        return Decision.hold(reason, self.config.yaw_rad, (self._timer() - start) * 1e3, age_s)


class SingleAgent:
    """The single-agent baseline of the paper's appendix behind the decision core's interface: one
    policy (kind "single") on the cloud encoding and the tracking errors acts at every step. It shares
    everything else with `Brain`: the refusals (non-finite state, no or stale cloud: hold), the perception,
    the action's meaning, the limits and the brake guard. Its decisions report acting "single"."""

    name = "single"

    def __init__(
        self,
        reference: Reference,
        policy: Policy,
        config: BrainConfig | None = None,
        timer: Callable[[], float] = time.perf_counter,
    ):
        if policy.kind != "single":
            raise ValueError(f"SingleAgent needs a single policy, got {policy.kind!r}")
        self.reference = reference
        self.policy = policy
        self.config = config or BrainConfig()
        self._timer = timer
        self.reset()
        warm_up()

    def reset(self) -> None:
        """Forget the last command and the guard's memory (a new flight)."""
        self._command = np.zeros(3)
        self._guard_memory = new_guard_memory(self.config)
        self._sectors = SectorMemory(self.config.sectors)
        self._near = NearFieldMemory(self.config.near_field)

    def step(self, obs: Observation) -> Decision:
        start = self._timer()
        cfg = self.config
        reason, age_s, level = refuse_or_perceive(obs, cfg)
        if level is None:
            return self._hold(reason, start, age_s)
        position = np.asarray(obs.position_ned, dtype=float)
        velocity = np.asarray(obs.velocity_ned, dtype=float)
        filled = self._sectors.fill(obs.cloud, level, obs.position_ned)
        points, _ = self._near.fill(obs.cloud, level, filled.points, obs.position_ned)
        heuristic = collision_heuristic(points, velocity, cfg.heuristic)
        encoding = encode(points, cfg.observation.encoding)
        perceived = self._timer()
        x = single_observation(
            encoding, self.reference, obs.reference_time_s, position, velocity, self._command, cfg.observation
        )
        action = self.policy.act(x)
        command = clip_norm(apply_action(self._command, action, cfg.observation), cfg.max_speed_mps)
        command, guarded = apply_guard(
            self._guard_memory, obs, command, velocity, points, cfg.max_speed_mps, filled.unknown_points
        )
        self._command = command
        end = self._timer()
        timings = StepTimings(
            perception_ms=(perceived - start) * 1e3, policy_ms=(end - perceived) * 1e3, total_ms=(end - start) * 1e3
        )
        return Decision.commanded(
            command.copy(),
            cfg.yaw_rad,
            "single",
            timings=timings,
            heuristic=float(heuristic.value),
            dropped_points=level.dropped_nonfinite,
            cloud_age_s=age_s,
            guarded=guarded,
            sectors_unknown=len(filled.unknown),
        )

    def _hold(self, reason: str, start: float, age_s: float = math.nan) -> Decision:
        self._command = np.zeros(3)
        return Decision.hold(reason, self.config.yaw_rad, (self._timer() - start) * 1e3, age_s)


MODELS_DIR = Path(__file__).resolve().parent / "models"


def load_agent(
    name: str, reference: Reference, models_dir: str | Path | None = None, config: BrainConfig | None = None
) -> Brain | SingleAgent:
    """The shipped agent `name` ("dual": Brain with trt.onnx and cva.onnx; "single": SingleAgent with
    single.onnx) from models_dir (default policies/models), for one mission's reference. A policy file
    that is missing or does not match the code's observation layout raises PolicyLoadError."""
    from policies.runtime import PolicyModel

    folder = Path(models_dir) if models_dir is not None else MODELS_DIR
    config = config or BrainConfig()
    if name == "dual":
        trt = PolicyModel.load(folder / "trt.onnx", "trt", config.observation)
        cva = PolicyModel.load(folder / "cva.onnx", "cva", config.observation)
        return Brain(reference, trt, cva, config)
    if name == "single":
        return SingleAgent(reference, PolicyModel.load(folder / "single.onnx", "single", config.observation), config)
    raise ValueError(f"unknown agent {name!r}; expected dual or single")
