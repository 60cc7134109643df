"""Two classical local planners behind the decision core's interface, the baselines of the bench:
`PotentialFieldAgent` ("apf", the cheapest reactive planner) and `SamplingMpcAgent` ("optim", an
optimisation-based receding-horizon planner, the paper's "SOTA" optimisation baseline in kind).

Both are what `Brain` and `SingleAgent` are to `sitl.harness.episode.fly` and the flight process: `reset()`,
then `step(observation) -> Decision` once per 0.04 s control period, synchronous and deterministic (no
clock but the caller's timer, which only reports timings; no random numbers). Both share the decision
core's refusals and perception, so that a comparison measures the planners and nothing else:

1. refuse what must not reach a planner: non-finite state, no cloud yet, a cloud older than
   `BrainConfig.stale_cloud_s` (0.3 s), a cloud that `perception.level.preprocess` rejects: hold (a zero
   velocity command; PX4 brakes within its acceleration limit);
2. perception: the raw cloud to the level frame (NED axes, origin at the vehicle now), motion
   compensated, cropped to 0.12-4 m, voxel filtered at 0.08 m; the collision heuristic (Algorithm 1) on
   the measured velocity, reported in the Decision's `heuristic` as the Brain reports it (it steers
   nothing here);
3. the planner's desired velocity command (NED, m/s);
4. the limits every agent flies under: the command changes by at most max_accel_mps2 * period_s
   (2 m/s^2 * 0.04 s = 0.08 m/s, in norm) per step and its norm is at most `BrainConfig.max_speed_mps`.
   The change is clipped in norm first, then the norm of the command; the second is the projection on
   a ball that holds the previous command, so it cannot lengthen the change.

Obstacles are seen ONLY through the cloud, never the world's geometry. Both planners are planar, as
Algorithm 1 is: an obstacle is a level-frame point within `band_m` (0.5 m, the heuristic's vertical
band) of the vehicle's altitude, and its distance is horizontal; the ground 2 m below and anything the
vehicle passes over or under do not count. Altitude is held by tracking the reference's z. A point
stands for the surface it was returned from; a distance to it is a distance from the vehicle's centre
to a surface, and the episode's collision is such a distance below 0.25 m.

**Artificial potential field** (`PotentialFieldAgent`, gains in `ApfConfig`). The command is the
negative gradient of a potential, read as a velocity (Khatib 1986, in velocity form), plus a vortex:

    v = v_ref(t) + clip(k_att (c - p), att_cap_mps) + v_rep + v_vortex, then |v| <= v_cap(margin)

- attraction: the carrot c = (1 - carrot_blend) q(t) + carrot_blend q(t + carrot_lead_s), the reference
  point at the reference time blended with the one 1 s ahead, so that the pull has a component along
  the path; v_ref(t) = dq/dt is the feed-forward that keeps a vehicle on the reference from lagging it.
  In free flight the equilibrium is p = c: the vehicle flies carrot_blend * carrot_lead_s * speed (0.3 m
  at the defaults and 1 m/s) ahead of q(t), on the path. The feedback part is clamped to att_cap_mps
  (1 m/s), so a vehicle far behind its clock after a detour is drawn back at up to the top speed, not
  flung.
- repulsion: for each obstacle point within influence_m (1.5 m, the heuristic's trigger range) of the
  vehicle, horizontally, the surface margin d = max(distance - radius_m, min_margin_m) (radius_m =
  0.25 m, the collision distance) and d0 = influence_m - radius_m; the point pushes straight away from
  itself by k_rep (1/d - 1/d0) / d^2 m/s (zero at d0, growing as 1/d^3 near the surface). Only the
  nearest point of each sector_deg (10 deg) sector of bearing counts: a voxel-filtered surface returns
  more points the closer and the larger it is, and a sum over all of them would make the field a
  function of the sampling, not of the geometry (Khatib's field is per obstacle, from its nearest
  point). The sum is clamped to rep_cap_mps (2 m/s, what the attraction can reach).
- vortex: the repulsion turned by 90 deg, times vortex_gain (0.8), to the side the attraction leans to
  (around the obstacle, towards the goal). Without it a vehicle heading straight at a round obstacle
  stops where attraction and repulsion cancel (the field's symmetric local minimum). It is
  perpendicular to the total push, so it never pushes inwards. The side is chosen when the repulsion
  starts (head-on: to the left of the way of travel, west of a northbound path) and kept while it lasts,
  unless the attraction leans to the other side with |sin| > side_switch (0.5), so the vehicle does not
  dither in front of an obstacle.
- speed: the field brakes no harder than it pushes, which at 1.5 m/s is too late; so the command's
  norm is capped at max_speed * margin / slow_margin_m (full speed from 3 m of margin), and at no less
  than slow_min_mps (0.3 m/s, so that the vortex can still carry it round). Without the cap it crashed
  in generated worlds (forest and mixed, seeds 1000-1004, default densities) and passed another within
  centimetres of a crash (docs/BENCHMARKS.md, "Baselines"). slow_margin_m was 1 m, set on those retired
  seeds on the `simple` vehicle; 3 m was chosen on the validation-clutter set over both vehicles
  (tests/benchmarks/tune_baselines.py; docs/RESULTS.md, "Fair baselines"): on the JSBSim vehicle, whose
  velocity answers with dead time and a 0.5 s lag, it turns 123 collisions in 200 worlds into 54.

Cost: one pass over the near points, a fraction of a millisecond beyond the perception. Known limits,
which make it the floor of the comparison: it sees one instant and predicts nothing; a concave
obstacle (a U) traps it, the vortex circling inside; in a gap the two sides' pushes cancel sideways
and add up against the attraction, so it slows there and may oscillate.

**Sampling MPC** (`SamplingMpcAgent`, parameters in `MpcConfig`). Every step, a fixed set of K candidate
command sequences over a horizon of horizon_steps control steps (40 x 0.04 s = 1.6 s: braking from the
top speed takes about 0.9 s) is rolled out through the vehicle's velocity response
(`policies.brain.VelocityResponse`: first order, tau 0.15 s, at most 2 m/s^2, as the `simple` model),
and the first command of the cheapest is flown. The candidates (K = 58 at the defaults):

- constant velocity targets: the command ramps from the current one towards a target at the largest
  change a step allows (0.08 m/s) and stays there; the targets are at every heading of headings_deg (18,
  from 0 to 180 deg either way), relative to the tracking direction, times every speed of speeds_mps
  (0.5, 1.0, 1.5 m/s): 54 of them, their vertical component that of the tracking target;
- the tracking target itself, v_des = v_ref(t) + k_track_per_s (q(t) - p), its norm clamped to the top
  speed (the direction the headings turn from); braking (a zero horizontal target); the current command;
- the previous step's best sequence shifted by one step, its last command repeated: the receding
  horizon's warm start, which keeps a manoeuvre going once chosen (before there is one, the current
  command again, so that K is fixed).

The cost of a rollout with positions p_1..p_H (k dt after now), commands c_0..c_{H-1} (c_{-1} the
current command), e_k = |p_k - q(t + k dt)| and the Huber function h(e) = e^2 below track_huber_m (2 m),
track_huber_m (2 e - track_huber_m) above it:

    J = w_track dt sum_k h(e_k) + w_terminal h(e_H)                               (tracking)
      + w_effort dt sum_k |c_k - c_{k-1}|^2 / 0.08^2                             (effort)
      + w_obstacle sum_j max(0, (soft_m - d_j) / (soft_m - hard_m))^2             (soft barrier)
      + w_infeasible sum_j [d_j < hard_m] (1 + (hard_m - d_j) / hard_m)          (infeasible)

d_j is the horizontal distance from a checked position to the nearest obstacle point; the checked
positions are every obstacle_stride-th (4th) of the horizon, the last included, and the stopping point
p_H + v_H stop_lookahead_s (a rollout that ends fast and pointed at a wall just beyond the horizon is as
bad as one that hits it). Below hard_m (0.35 m: the 0.25 m collision distance and 0.1 m for the voxels
and the model's mismatch) a check is infeasible: each costs w_infeasible (1000), more than any tracking
error can, and more the deeper it is, so that when every candidate is infeasible (a vehicle already
too close) the one that leaves soonest wins. The soft barrier, up to soft_m (1 m), keeps a margin that
tracking buys back only where it must (a gap). The tracking error is Huber, not squared, beyond 2 m: a
vehicle far behind its clock after a detour is drawn on, steadily, rather than flung at the nearest
obstacle; it is not clipped either, or a vehicle that lags enough would have no reason to move.

The obstacle set is the cloud's points within the vertical band and the horizon's reach (horizon time x
top speed, plus the stopping look-ahead, plus soft_m), flattened to the horizontal plane and voxel
filtered again at obstacle_voxel_m (0.12 m; on integers, `perception.level.voxel_downsample`, so the set
does not depend on the points' order): some tens to a few hundred points. The distances are brute force
with numpy, K x (H / stride + 1) x N at once, as one matrix product (no KD-tree: scipy is not a
dependency, and none is needed at this size). The Decision's timings report a step's cost (policy_ms: the
solve, total_ms: the step, perception included); docs/BENCHMARKS.md, "Baselines", has them measured.

Known limits: the candidates are straight-line velocity targets, so a way that needs two turns within
the horizon is found only step by step, by the receding horizon; it plans against one instant of the
cloud (no memory of what the LiDAR no longer sees, and moving obstacles are taken to stand still); it
is planar, like the potential field and Algorithm 1.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from perception.heuristic import collision_heuristic
from perception.level import voxel_downsample
from perception.near_field import NearFieldMemory
from perception.sectors import SectorMemory
from policies.brain import BrainConfig, Decision, Observation, StepTimings, apply_guard, refuse_or_perceive
from policies.guard import GuardMemory
from policies.observations import clip_norm
from policies.reference import Reference

BASELINES: tuple[str, ...] = ("apf", "optim", "apf-guarded", "optim-guarded")
# A baseline named NAME-guarded flies inside the dual agent's safety envelope: the brake guard with its
# slide (policies.guard, BrainConfig.guard) bounds each of its commands, as it bounds the policies' (the
# fair comparison of issue 20: the planner against the learned policies, each with the same envelope).
GUARDED_SUFFIX = "-guarded"


@dataclass(frozen=True)
class ApfConfig:
    """The potential field's gains (see the module docstring for the field).

    carrot_lead_s: the carrot is blended from q(t) and q(t + carrot_lead_s), seconds ahead.
    carrot_blend: weight of the point ahead in the carrot, in [0, 1].
    k_att_per_s: attraction gain, 1/s: the velocity asked for per metre from the carrot.
    att_cap_mps: the attraction's feedback part is clamped to this norm, m/s.
    influence_m: obstacle points within this horizontal distance of the vehicle's centre repel, metres.
    radius_m: the vehicle's collision radius; the repulsion's distance d is from it (surface margin), m.
    min_margin_m: d is floored at this, metres (a point inside the radius still repels, finitely).
    k_rep: repulsion gain, m^4/s: a point pushes with k_rep (1/d - 1/d0) / d^2 m/s. 0.06: 0.07 m/s at
    0.7 m of margin, 0.4 m/s at 0.45 m, 1.7 m/s at 0.3 m, the cap below 0.285 m (one point's push).
    rep_cap_mps: the summed repulsion is clamped to this norm, m/s.
    sector_deg: width of the bearing sectors whose nearest point counts, degrees.
    vortex_gain: the vortex is the (clamped) repulsion turned by 90 deg, times this.
    side_switch: while repelled, the vortex changes side only when the attraction leans to the other side
    of the push with |sin(angle)| above this.
    slow_margin_m: the command's norm is capped at max_speed_mps * margin / slow_margin_m, the margin
    being the nearest obstacle point's horizontal distance minus radius_m, metres (0: no cap).
    slow_min_mps: the cap is never below this, m/s.
    band_m: points within this of the vehicle's altitude are obstacles, metres (the ground is not).
    """

    carrot_lead_s: float = 1.0
    carrot_blend: float = 0.3
    k_att_per_s: float = 1.0
    att_cap_mps: float = 1.0
    influence_m: float = 1.5
    radius_m: float = 0.25
    min_margin_m: float = 0.05
    k_rep: float = 0.06
    rep_cap_mps: float = 2.0
    sector_deg: float = 10.0
    vortex_gain: float = 0.8
    side_switch: float = 0.5
    slow_margin_m: float = 3.0  # chosen on validation-clutter, both vehicles (the module docstring)
    slow_min_mps: float = 0.3
    band_m: float = 0.5

    def __post_init__(self) -> None:
        _check_positive(self, ("k_att_per_s", "att_cap_mps", "min_margin_m", "k_rep", "rep_cap_mps", "band_m"))
        _check_positive(self, ("sector_deg",))
        if not 0.0 <= self.carrot_blend <= 1.0 or not self.carrot_lead_s >= 0.0:
            raise ValueError("ApfConfig: carrot_blend must be in [0, 1] and carrot_lead_s >= 0")
        if not 0.0 <= self.radius_m < self.influence_m - self.min_margin_m:
            raise ValueError("ApfConfig: need 0 <= radius_m < influence_m - min_margin_m")
        if not (self.vortex_gain >= 0.0 and 0.0 <= self.side_switch <= 1.0):
            raise ValueError("ApfConfig: vortex_gain must be >= 0 and side_switch in [0, 1]")
        if not (self.slow_margin_m >= 0.0 and self.slow_min_mps > 0.0):
            raise ValueError("ApfConfig: slow_margin_m must be >= 0 and slow_min_mps > 0")


@dataclass(frozen=True)
class MpcConfig:
    """The sampling MPC's horizon, candidates and cost (see the module docstring for the cost).

    horizon_steps: H, control steps of the horizon (each BrainConfig.observation.period_s, 0.04 s).
    headings_deg: candidate target headings relative to the tracking direction, degrees.
    speeds_mps: candidate target speeds, m/s (clamped to the top speed).
    k_track_per_s: the tracking target's gain, 1/s: v_des = v_ref(t) + k_track (q(t) - p).
    w_track: weight of the (Huber) tracking error along the horizon, per m^2 s.
    w_terminal: weight of the (Huber) tracking error at the horizon's end, per m^2.
    track_huber_m: the tracking error is squared up to this, metres, and grows linearly beyond (Huber).
    w_effort: weight of the squared command changes, per (largest change)^2 s.
    w_obstacle: weight of the soft barrier, per check.
    w_infeasible: the cost of one check nearer than hard_m (plus its depth as a fraction of hard_m).
    hard_m: rollout positions nearer than this to an obstacle point are infeasible, metres.
    soft_m: the soft barrier's reach, metres.
    obstacle_stride: every this many rollout steps a position is checked against the obstacles.
    stop_lookahead_s: the stopping point checked is p_H + v_H * this, seconds.
    obstacle_voxel_m: the obstacle set's horizontal voxel, metres.
    band_m: points within this of the vehicle's altitude are obstacles, metres.
    """

    horizon_steps: int = 40
    headings_deg: tuple[float, ...] = (
        0.0, 10.0, -10.0, 20.0, -20.0, 35.0, -35.0, 50.0, -50.0, 70.0, -70.0, 90.0, -90.0,
        120.0, -120.0, 150.0, -150.0, 180.0,
    )  # fmt: skip
    speeds_mps: tuple[float, ...] = (0.5, 1.0, 1.5)
    k_track_per_s: float = 1.0
    w_track: float = 1.0
    w_terminal: float = 1.0
    track_huber_m: float = 2.0
    w_effort: float = 0.02
    w_obstacle: float = 2.0
    w_infeasible: float = 1000.0
    hard_m: float = 0.35
    soft_m: float = 1.0
    obstacle_stride: int = 4
    stop_lookahead_s: float = 0.4
    obstacle_voxel_m: float = 0.12
    band_m: float = 0.5

    def __post_init__(self) -> None:
        if self.horizon_steps < 1 or self.obstacle_stride < 1:
            raise ValueError("MpcConfig: horizon_steps and obstacle_stride must be >= 1")
        if not self.headings_deg or not self.speeds_mps or min(self.speeds_mps) <= 0.0:
            raise ValueError("MpcConfig: need at least one heading and one positive speed")
        _check_positive(self, ("k_track_per_s", "track_huber_m", "band_m", "obstacle_voxel_m", "hard_m"))
        if not 0.0 < self.hard_m < self.soft_m:
            raise ValueError("MpcConfig: need 0 < hard_m < soft_m")
        for name in ("w_track", "w_terminal", "w_effort", "w_obstacle", "w_infeasible", "stop_lookahead_s"):
            if not (getattr(self, name) >= 0.0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"MpcConfig: {name} must be non-negative and finite")


def _check_positive(config: Any, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(config, name)
        if not (value > 0.0 and math.isfinite(value)):
            raise ValueError(f"{type(config).__name__}: {name} must be positive and finite, got {value}")


def _band_points(points_level: np.ndarray, band_m: float, reach_m: float) -> np.ndarray:
    """The obstacle points of a level cloud: those within band_m of the vehicle's altitude and reach_m
    of it horizontally, as horizontal offsets (N, 2) float64, metres (north, east)."""
    p = np.asarray(points_level, dtype=np.float64)
    keep = (np.abs(p[:, 2]) <= band_m) & (p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1] <= reach_m * reach_m)
    return p[keep, :2]


class _Baseline:
    """What both planners share with `SingleAgent`: the refusals, the perception, the limits, the
    Decision. A subclass's `_plan` returns the desired command; the base limits and reports it."""

    name = "baseline"

    def __init__(
        self, reference: Reference, config: BrainConfig | None, timer: Callable[[], float], envelope: bool = False
    ):
        self.reference = reference
        self.config = config or BrainConfig()
        self._timer = timer
        if envelope and self.config.guard is None:
            raise ValueError(f"{type(self).name}{GUARDED_SUFFIX}: the safety envelope needs BrainConfig.guard")
        self.envelope = bool(envelope)
        if self.envelope:
            self.name = f"{type(self).name}{GUARDED_SUFFIX}"
        self.reset()

    def reset(self) -> None:
        """Forget the last command, the scan's sectors and the guard's memory (a new flight)."""
        self._command = np.zeros(3)
        self._sectors = SectorMemory(self.config.sectors)
        self._near = NearFieldMemory(self.config.near_field)
        self._guard_memory = GuardMemory(self.config.guard) if self.envelope else None

    @property
    def command_ned(self) -> np.ndarray:
        return self._command.copy()

    def step(self, obs: Observation) -> Decision:
        start = self._timer()
        cfg = self.config
        reason, age_s, level = refuse_or_perceive(obs, cfg)
        if level is None:
            return self._hold(reason, start, age_s, float(obs.t_s))
        position = np.asarray(obs.position_ned, dtype=float).reshape(3)
        velocity = np.asarray(obs.velocity_ned, dtype=float).reshape(3)
        # the sectors of a stream's scan that did not arrive, from memory, as the dual agent sees them
        filled = self._sectors.fill(obs.cloud, level, obs.position_ned)
        # and the near field a sensor's minimum range hides (perception.near_field), as the dual agent's
        points, _ = self._near.fill(obs.cloud, level, filled.points, obs.position_ned)
        heuristic = collision_heuristic(points, velocity, cfg.heuristic)
        perceived = self._timer()
        desired = self._plan(float(obs.reference_time_s), position, velocity, points)
        change = clip_norm(np.asarray(desired, dtype=float).reshape(3) - self._command, self._max_change_mps)
        command = clip_norm(self._command + change, cfg.max_speed_mps)
        command, guarded = apply_guard(
            self._guard_memory, obs, command, velocity, points, cfg.max_speed_mps, filled.unknown_points
        )
        self._command = command
        end = self._timer()
        timings = StepTimings(
            perception_ms=(perceived - start) * 1e3, policy_ms=(end - perceived) * 1e3, total_ms=(end - start) * 1e3
        )
        # Decision.acting is typed with the learned agents' labels; a baseline reports its own name.
        acting = self.name
        return Decision.commanded(
            command.copy(),
            cfg.yaw_rad,
            acting,
            timings=timings,
            heuristic=float(heuristic.value),
            dropped_points=level.dropped_nonfinite,
            cloud_age_s=age_s,
            guarded=guarded,
            sectors_unknown=len(filled.unknown),
        )

    @property
    def _max_change_mps(self) -> float:
        return self.config.observation.action_scale_mps

    def _plan(self, t_ref: float, position: np.ndarray, velocity: np.ndarray, points: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _on_hold(self) -> None:
        """A subclass forgets here what a hold invalidates."""

    def _hold(self, reason: str, start: float, age_s: float = math.nan, t_s: float = math.nan) -> Decision:
        """Brake to a hover: a zero velocity command (PX4 brakes within its acceleration limit); inside the
        envelope the guard's model of the commands in the pipeline notes the zero, as the dual agent's does."""
        self._command = np.zeros(3)
        if self._guard_memory is not None and math.isfinite(t_s):
            self._guard_memory.sent(t_s, self._command)
        self._on_hold()
        return Decision.hold(reason, self.config.yaw_rad, (self._timer() - start) * 1e3, age_s)


class PotentialFieldAgent(_Baseline):
    """The artificial potential field baseline (module docstring): attraction to a carrot on the
    reference plus its velocity, Khatib repulsion from the nearest cloud point of each bearing sector,
    and a vortex term around obstacles. Its decisions report acting "apf"."""

    name = "apf"

    def __init__(
        self,
        reference: Reference,
        config: BrainConfig | None = None,
        apf: ApfConfig | None = None,
        timer: Callable[[], float] = time.perf_counter,
        envelope: bool = False,
    ):
        self.apf = apf or ApfConfig()
        super().__init__(reference, config, timer, envelope)

    def reset(self) -> None:
        """Forget the last command and the vortex's side (a new flight)."""
        super().reset()
        self._margin = math.inf
        # The vortex's side: +1 turns the push clockwise seen from above (an obstacle ahead is passed on
        # the vehicle's left, keeping it on the right), -1 anticlockwise; 0 while nothing repels.
        self._side = 0.0

    def _on_hold(self) -> None:
        self._side = 0.0

    def _plan(self, t_ref: float, position: np.ndarray, velocity: np.ndarray, points: np.ndarray) -> np.ndarray:
        a = self.apf
        ref = self.reference
        carrot = (1.0 - a.carrot_blend) * ref.position(t_ref) + a.carrot_blend * ref.position(t_ref + a.carrot_lead_s)
        attract = ref.velocity(t_ref) + clip_norm(a.k_att_per_s * (carrot - position), a.att_cap_mps)
        repulse, vortex = self.field(points, attract)
        command = attract + repulse + vortex
        if math.isfinite(self._margin) and a.slow_margin_m > 0.0:
            # Slower near obstacles: the field brakes no harder than it pushes, so the speed is capped
            # by the nearest surface margin (a linear ramp from slow_min_mps at 0 to the top speed).
            cap = self.config.max_speed_mps * min(1.0, self._margin / a.slow_margin_m)
            command = clip_norm(command, max(a.slow_min_mps, cap))
        return command

    def field(self, points_level: np.ndarray, attract: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The repulsive and the vortex velocities (3,) m/s (horizontal, z = 0) of a level cloud (M, 3),
        for the attraction `attract` (3,) m/s: Khatib's term of the nearest point of each bearing sector
        within the influence radius, summed and clamped; and the vortex, that repulsion turned by 90 deg
        to the side the attraction leans to, times vortex_gain. Also sets the margin the speed cap reads."""
        a = self.apf
        repulse, vortex = np.zeros(3), np.zeros(3)
        near = _band_points(points_level, a.band_m, a.influence_m)
        dist = np.sqrt(np.einsum("ij,ij->i", near, near))
        ok = dist > 1e-6
        near, dist = near[ok], dist[ok]
        self._margin = math.inf
        if len(near) == 0:
            self._side = 0.0
            return repulse, vortex
        self._margin = max(float(dist.min()) - a.radius_m, 0.0)
        n_sectors = max(1, round(360.0 / a.sector_deg))
        sector = np.floor((np.arctan2(near[:, 1], near[:, 0]) + math.pi) / (2.0 * math.pi) * n_sectors)
        sector = np.clip(sector.astype(np.int64), 0, n_sectors - 1)
        order = np.lexsort((dist, sector))  # by sector, nearest first
        first = order[np.concatenate(([True], sector[order][1:] != sector[order][:-1]))]
        d = np.maximum(dist[first] - a.radius_m, a.min_margin_m)
        d0 = a.influence_m - a.radius_m
        magnitude = a.k_rep * np.maximum(1.0 / d - 1.0 / d0, 0.0) / (d * d)
        away = -near[first] / dist[first, None]
        total = (magnitude[:, None] * away).sum(axis=0)
        strength = math.hypot(total[0], total[1])
        if strength <= 1e-12:
            self._side = 0.0
            return repulse, vortex
        scale = min(1.0, a.rep_cap_mps / strength)
        repulse[:2] = total * scale
        # The vortex: the push turned by 90 deg, to the side the attraction leans to (kept while it leans
        # less than side_switch either way); perpendicular to the push, so it never pushes inwards.
        push = total / strength
        speed = math.hypot(attract[0], attract[1])
        lean = (push[0] * attract[1] - push[1] * attract[0]) / max(speed, 1e-9)  # sin(push to attract)
        if self._side == 0.0:  # a new encounter: the side it leans to; head-on, clockwise (+1)
            self._side = -1.0 if lean < -1e-6 else 1.0
        elif abs(lean) > a.side_switch:
            self._side = math.copysign(1.0, lean)
        vortex[:2] = a.vortex_gain * self._side * np.array([-repulse[1], repulse[0]])
        return repulse, vortex


class SamplingMpcAgent(_Baseline):
    """The sampling-based receding-horizon planner (module docstring): a fixed set of candidate command
    sequences rolled out through the velocity response, scored on tracking, effort and the distance of
    every rollout position to the cloud; the cheapest one's first command is flown. Its decisions report
    acting "optim"."""

    name = "optim"

    def __init__(
        self,
        reference: Reference,
        config: BrainConfig | None = None,
        mpc: MpcConfig | None = None,
        timer: Callable[[], float] = time.perf_counter,
        envelope: bool = False,
    ):
        self.mpc = mpc or MpcConfig()
        m = self.mpc
        self._dt = (config or BrainConfig()).observation.period_s
        self._steps = np.arange(1, m.horizon_steps + 1)
        # Headings (cos, sin) and speeds of the constant-target candidates, fixed at construction.
        angles = np.radians(np.asarray(m.headings_deg, dtype=float))
        self._turn = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        self._speeds = np.asarray(m.speeds_mps, dtype=float)
        checks = np.arange(m.obstacle_stride - 1, m.horizon_steps, m.obstacle_stride)
        if checks[-1] != m.horizon_steps - 1:
            checks = np.append(checks, m.horizon_steps - 1)
        self._checks = checks
        super().__init__(reference, config, timer, envelope)

    def reset(self) -> None:
        """Forget the last command and the warm start (a new flight)."""
        super().reset()
        self._best: np.ndarray | None = None  # (H, 3) the last plan's commands
        self._position = np.zeros(3)
        self.last_cost = math.nan

    def _on_hold(self) -> None:
        self._best = None

    @property
    def n_candidates(self) -> int:
        return len(self._turn) * len(self._speeds) + 4

    def _targets(self, v_des: np.ndarray) -> np.ndarray:
        """The constant-velocity targets (K', 3) of a step: headings about the tracking direction,
        times speeds, then the tracking target, braking and the current command."""
        vmax = self.config.max_speed_mps
        horizontal = v_des[:2]
        norm = math.hypot(horizontal[0], horizontal[1])
        if norm > 1e-3:
            u = horizontal / norm
        else:  # hovering: headings about the direction to the goal, or north
            to_goal = (self.reference.goal - self._position)[:2]
            g = math.hypot(to_goal[0], to_goal[1])
            u = to_goal / g if g > 1e-3 else np.array([1.0, 0.0])
        # Rotate u by each heading (NED: positive angles turn from north towards east).
        c, s = self._turn[:, 0], self._turn[:, 1]
        dirs = np.stack([u[0] * c - u[1] * s, u[0] * s + u[1] * c], axis=1)
        speeds = np.minimum(self._speeds, vmax)
        grid = (dirs[None, :, :] * speeds[:, None, None]).reshape(-1, 2)
        targets = np.empty((len(grid) + 3, 3))
        targets[: len(grid), :2] = grid
        targets[: len(grid), 2] = v_des[2]
        targets[len(grid)] = v_des
        targets[len(grid) + 1] = (0.0, 0.0, v_des[2])
        targets[len(grid) + 2] = self._command
        return clip_norm(targets, vmax)

    def _plan(self, t_ref: float, position: np.ndarray, velocity: np.ndarray, points: np.ndarray) -> np.ndarray:
        m = self.mpc
        cfg = self.config
        dt = self._dt
        h = m.horizon_steps
        vmax = cfg.max_speed_mps
        self._position = position
        ref = self.reference
        times = t_ref + dt * self._steps
        q = ref.position(times) - position  # (H, 3), relative to the vehicle (the level frame's origin)
        v_des = clip_norm(ref.velocity(t_ref) + m.k_track_per_s * (ref.position(t_ref) - position), vmax)

        # Candidate command sequences (K, H, 3): ramps to constant targets, then the shifted warm start.
        targets = self._targets(v_des)
        step_max = self._max_change_mps
        gap = targets - self._command  # (K', 3)
        gap_norm = np.linalg.norm(gap, axis=1)
        frac = np.minimum(1.0, step_max * self._steps[None, :] / np.maximum(gap_norm[:, None], 1e-12))
        commands = self._command + frac[:, :, None] * gap[:, None, :]
        if self._best is not None:
            shifted = np.concatenate([self._best[1:], self._best[-1:]], axis=0)
            commands = np.concatenate([commands, shifted[None]], axis=0)
        else:
            commands = np.concatenate([commands, commands[-1:]], axis=0)  # keep K fixed: the current command

        # Rollout through the velocity response (K, H, 3): velocities and positions relative to now.
        response = cfg.response
        alpha = min(1.0, dt / response.time_constant_s)
        dv_max = response.max_accel_mps2 * dt
        k = len(commands)
        v = np.broadcast_to(velocity, (k, 3)).copy()
        p = np.zeros((k, 3))
        positions = np.empty((k, h, 3))
        for i in range(h):
            v += clip_norm((commands[:, i] - v) * alpha, dv_max)
            p += v * dt
            positions[:, i] = p

        # Tracking and effort.
        err = np.linalg.norm(positions - q[None], axis=2)
        c = m.track_huber_m
        huber = np.where(err <= c, err * err, c * (2.0 * err - c))
        cost = m.w_track * dt * huber.sum(axis=1) + m.w_terminal * huber[:, -1]
        changes = np.diff(commands, axis=1, prepend=np.broadcast_to(self._command, (k, 1, 3)))
        cost += m.w_effort * dt * np.einsum("khc,khc->k", changes, changes) / (step_max * step_max)

        # Obstacles: horizontal distance of the checked positions and the stopping point to the nearest point.
        reach = h * dt * vmax + vmax * m.stop_lookahead_s + m.soft_m
        near = _band_points(points, m.band_m, reach)
        if len(near):
            flat = np.zeros((len(near), 3))
            flat[:, :2] = near
            obstacles = voxel_downsample(flat, m.obstacle_voxel_m)[:, :2].astype(np.float64)
            check = np.concatenate(
                [positions[:, self._checks, :2], (positions[:, -1, :2] + v[:, :2] * m.stop_lookahead_s)[:, None]],
                axis=1,
            )
            flat_check = check.reshape(-1, 2)
            d2 = (
                np.einsum("ij,ij->i", flat_check, flat_check)[:, None]
                + np.einsum("ij,ij->i", obstacles, obstacles)[None, :]
                - 2.0 * flat_check @ obstacles.T
            )
            d = np.sqrt(np.maximum(d2.min(axis=1), 0.0)).reshape(k, -1)
            soft = np.clip((m.soft_m - d) / (m.soft_m - m.hard_m), 0.0, None)
            cost += m.w_obstacle * np.einsum("kj,kj->k", soft, soft)
            inside = d < m.hard_m
            cost += m.w_infeasible * np.where(inside, 1.0 + (m.hard_m - d) / m.hard_m, 0.0).sum(axis=1)

        best = int(np.argmin(cost))  # ties: the first, so the fixed order decides
        self._best = commands[best].copy()
        self.last_cost = float(cost[best])
        return commands[best, 0]


def make_baseline(
    name: str, reference: Reference, config: BrainConfig | None = None
) -> PotentialFieldAgent | SamplingMpcAgent:
    """The baseline `name` ("apf": PotentialFieldAgent, "optim": SamplingMpcAgent, each NAME-guarded inside
    the brake guard of `config`) with default gains, for one mission's reference. Another name is a
    ValueError."""
    envelope = name.endswith(GUARDED_SUFFIX)
    base = name[: -len(GUARDED_SUFFIX)] if envelope else name
    if name in BASELINES and base == "apf":
        return PotentialFieldAgent(reference, config, envelope=envelope)
    if name in BASELINES and base == "optim":
        return SamplingMpcAgent(reference, config, envelope=envelope)
    raise ValueError(f"unknown baseline {name!r}; expected one of {', '.join(BASELINES)}")
