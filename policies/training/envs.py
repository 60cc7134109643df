"""Training environments for pi_trt, pi_cva and the single agent: N simulated vehicles stepped together.

The contract is Gymnasium's vector API, implemented without importing gymnasium (it is not a dependency
of dualtrack): `reset(seed=...) -> (obs, info)`, `step(actions) -> (obs, reward, terminated, truncated,
info)`, `observation_space` / `action_space` with `shape`, `low`, `high`, `dtype` and `sample()`.
Arrays are batched over the N vehicles: obs (N, obs_dim) float32, actions (N, 3) in [-1, 1], reward (N,).
An episode that ends is reset in the same step ("same-step autoreset"): the returned obs row is the first
of the next episode, and `info["final_obs"]` (N, obs_dim) holds the last obs of the one that ended (rows
of the other vehicles are copies of obs). `info["episodes"]` lists the statistics of the episodes that
ended. `terminated` is a true end (goal, collision), `truncated` the time limit: learners bootstrap
through truncation.

Each vehicle is the SITL's `simple` model (sitl.dynamics_simple) under a velocity setpoint, stepped at the
0.04 s control period (sub-stepped at model_substep_s). Observations come from policies.observations, the
cloud from the flight LiDAR model (sitl.lidar, all 21,600 rays) through the flight perception code
(perception.level.preprocess, perception.encoding); the LiDAR scans at its 10 Hz and each step sees the
latest scan, motion-compensated to now, as in flight. Per episode the vehicle's response (time constant)
and the sensor noise (range noise, dropout) are drawn at random so that the policies also fly the JSBSim
vehicle.

Curricula (the paper's "Simulation setup"):
- trt stage 1: straight lines in random directions from (0, 0, -2) in an empty world; stage 2: the
  vehicle starts at a random point of a box around the line and must join and follow it (stage-1
  episodes stay mixed in, so the first skill is not forgotten).
- cva stage 1: two 0.1 m cylinders, goal box x, y in [-1, 1] m; stage 2: two 0.25 m cylinders, [-2, 2] m;
  stage 3: four 1.5 x 1 x 5 m cuboids, [-4, 4] m; stage 4 (3D, issue 21): half the worlds hold one
  structure across the line that is passed over, under or through (`_structure`: a beam, a window in a
  wall, a low bridge, a ceiling over cuboids, a hoop), the others are stage-3 worlds. Altitude 1..3 m,
  start (0, 0, -2). The goal is the target. From stage 2 on, some worlds hold an obstacle that crosses
  the line (`_crossing_obstacle`).
- single stage 1: a line from (0, 0, -2) to a goal of the cva stage-2 box with two 0.25 m cylinders near
  it; stage 2: the cuboid world with a line to a stage-3 goal; stage 3: the cva stage-4 worlds.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass, field

import numpy as np

from flight.cloud_wire import DEFAULT_SECTORS
from flight.mission import Box, Cylinder, Hoop
from perception.cloud import Cloud, Coverage, sector_of
from perception.encoding import encode
from perception.heuristic import HeuristicConfig, collision_heuristic
from perception.level import LevelConfig, preprocess
from perception.sectors import SectorMemory
from policies.observations import (
    ACT_DIM,
    KINDS,
    ObservationConfig,
    apply_action,
    clip_norm,
    cva_observation,
    single_observation,
    trt_observation,
)
from policies.reference import Reference
from sitl.dynamics_simple import SimpleQuadModel
from sitl.lidar import LidarConfig, LidarSimulator
from sitl.vehicle import Limits, Setpoint
from sitl.world import PlacedObstacle, World, obstacle_mesh

START_NED = (0.0, 0.0, -2.0)  # the paper's p_start, 2 m altitude


@dataclass(frozen=True)
class RewardConfig:
    """The paper's reward weights and the choices it leaves open.

    alpha_1..alpha_4: pi_trt's r_1 = -a1 |e|^2 - a2 |e_g|^2 - a3 d(t), and +a4 while following.
    alpha_5..alpha_9: pi_cva's r_2 = -a5 |e_g|^2 + a6 l_m + a7 c(t), +a8 at the goal, -a9 on a collision.
    alpha_11..alpha_16: the single agent's r_3 = -a11 |e|^2 - a12 |e_g|^2 - a13 d + a14 l_m, +a15 following,
    -a16 on a collision (the paper gives no values; those of a1..a4, a6, a9 are used).
    following_eps_m2: eps_K, following means |e(t)|^2 <= eps_K (0.04 m^2: within 0.2 m of q(t), what the
    simple model with tau = 0.15 s holds on a 1 m/s line when it uses the look-ahead).
    error_clip_m: |e|, |e_g| and d are clipped to this (metres) inside the reward. The paper's e_g term
    is -a2 |e_g|^2 = -300 per step 10 m from the goal, which swamps every other term and scales the
    critic's targets into the tens of thousands; clipped at the observation's 3 m the terms stay within
    [-57, +10] (trt). None: the paper's unclipped terms. NOT measured against None: a choice.
    scale: every reward is multiplied by this (0.1 keeps Q near unit scale for the critic's learning rate).
    lm_cap_m: l_m is the true clearance to the nearest obstacle surface, capped at the LiDAR's 4 m range.
    cva_form: "paper" is r_2 as printed; "progress" (the default) keeps its terms and weights but makes
    the goal term the progress towards the goal, a5 (|e_g|(t-1) - |e_g|(t)) / (1 m/s x period), and keeps
    only the penalising parts of l_m and c: a6 min(l_m - lm_safe_m, 0) + a7 min(c, 0). With the paper's
    form, per-step rewards of -72..+17 make both ending the episode early (a crash costs a9 = 300, less
    than 50 steps far from the goal) and loitering in open space (l_m and c are positive) worth more than
    reaching the goal, and a policy trained on it did so (docs/BENCHMARKS.md, "Training: the reward's
    forms"). Progress is a potential-based term, so it does not move the optimum.
    lm_safe_m: the clearance from which l_m no longer penalises (progress form).
    goal_bonus: the terminal goal reward is goal_bonus x a8 in the progress form.
    beyond_goal_m: None (the default), or, in the progress form, c(t) sees only the points within
    |e_g| + this of the vehicle: an obstacle behind the goal is not in the way to it. The reason to try
    it: in stage 1 (goal box +-1 m, two obstacles in it) most headings towards the goal are in a region
    whatever lies beyond the goal, and a7 c = -27 |v| there outweighs the progress (8 |v|), and the
    default policy rarely reached the goal (docs/BENCHMARKS.md, "Training: the reward's forms"). NOT yet
    measured to help.
    step_penalty: subtracted from every step's reward in the progress form (0 by default). Progress sums
    to the distance covered whatever the speed, so only the discount rewards arriving soon, and without it
    the default policy crept towards the goal (docs/BENCHMARKS.md, "Training: the reward's forms").
    alpha_dev, deviation_free_m: in the progress form, -alpha_dev * max(0, dev - deviation_free_m) every
    step, dev the distance (m, clipped at error_clip_m) from the vehicle to the episode's reference, the
    line from the start to the goal: the detour costs by its width and its length, so that the policy
    itself keeps M_dev low (the deviation governor of policies/governor.py enforces it by hand on the
    policies trained without). 0.3 m free: about the vehicle's collision distance, the width of a detour
    no obstacle asks for. policies/configs/cva.yaml sets 2.0 a metre per step, against the progress term's
    8 per m/s; 0 (the default) is the reward before it. NOT yet measured against 0 on the validation set.
    single_form: the single agent's reward. "paper" is r_3 as printed (+a14 l_m rewards clearance however
    large). "dual" gives it the dual agent's machinery (the fair baseline of issue 20): pi_trt's r_1 terms
    with their weights (a11..a13, +a15 following), plus pi_cva's obstacle terms in the progress form,
    a6 min(l_m - lm_safe_m, 0) + a7 min(c, 0) with c(t) from EnvConfig.heuristic_form, and -a16 on a
    collision.
    """

    alpha_1: float = 2.0
    alpha_2: float = 3.0
    alpha_3: float = 4.0
    alpha_4: float = 10.0
    alpha_5: float = 8.0
    alpha_6: float = 2.0
    alpha_7: float = 3.0
    alpha_8: float = 10.0
    alpha_9: float = 300.0
    alpha_11: float = 2.0
    alpha_12: float = 3.0
    alpha_13: float = 4.0
    alpha_14: float = 2.0
    alpha_15: float = 10.0
    alpha_16: float = 300.0
    following_eps_m2: float = 0.04
    error_clip_m: float | None = 3.0
    scale: float = 0.1
    lm_cap_m: float = 4.0
    cva_form: str = "progress"
    lm_safe_m: float = 1.0
    goal_bonus: float = 10.0
    beyond_goal_m: float | None = None
    step_penalty: float = 0.0
    alpha_dev: float = 0.0
    deviation_free_m: float = 0.3
    single_form: str = "paper"

    def __post_init__(self) -> None:
        if self.single_form not in ("paper", "dual"):
            raise ValueError(f"RewardConfig.single_form must be 'paper' or 'dual', got {self.single_form!r}")
        if self.cva_form not in ("paper", "progress"):
            raise ValueError(f"RewardConfig.cva_form must be 'paper' or 'progress', got {self.cva_form!r}")


@dataclass(frozen=True)
class EnvConfig:
    """One training environment. Distances metres, times seconds, speeds m/s.

    kind: trt | cva | single. num_envs: vehicles stepped together. stage: the curriculum stage (1-based).
    model_substep_s: the simple model's integration step. line_length_m, ref_speed_mps: ranges the
    reference lines are drawn from (uniform). line_climb_m: largest altitude change along a line.
    altitude_m: altitudes lines, goals and starts are kept within. stage2_box_m: half-sizes (north, east,
    down) of the box of random starts around a point of the line (trt stage 2). stage1_mix: share of
    stage-1 episodes in stage 2. extra_time_s: a trt episode lasts the line's duration plus this.
    time_constant_s: range of the model's velocity time constant tau; command_delay_steps: range
    (inclusive) of the control periods a command waits before the model gets it; accel_limit_mps2: range
    of its horizontal acceleration limit (MPC_ACC_HOR). The ranges hold both vehicles' responses with room
    on each side: the JSBSim vehicle under PX4's cascade answers a horizontal step after 0.18 s of dead
    time with a 0.475 s lag limited to 2.0 m/s^2, the simple model with tau 0.15 s and no dead time
    (docs/BENCHMARKS.md, "The JSBSim vehicle's velocity response"): policies/configs/*.yaml draw tau
    0.08-0.7 s, 0-6 periods (0-0.24 s) and 1.5-3.0 m/s^2. The defaults here (and of every field below) are
    the environment as it was before that randomisation (no wind, whole scans, no crossing obstacle, the
    planar heuristic, no deviation cost), so that an older configuration trains what it trained.
    wind_probability, wind_mps, turbulence_probability: the share of episodes with a steady horizontal
    wind, its speed range (direction uniform), and the share of those with gusts on top (the simple
    model's Gauss-Markov turbulence, 1 m/s per axis).
    velocity_noise_mps: std of the noise on the measured velocity. range_noise_m, dropout: ranges of the
    LiDAR's noise and dropout per episode. sector_loss_probability, sector_loss: the share of episodes
    whose scans arrive with sectors missing, as a lossy cloud stream delivers them, and the range of the
    probability that each of a scan's 72 sectors is missing in those (flight.cloud_wire.DEFAULT_SECTORS;
    the policy sees what the flight's decision core makes of it: perception.sectors fills a missing
    sector from memory for 0.5 s, and leaves it empty after that).
    structure_share: in cva stage 4 and single stage 3, the share of episodes in a 3D world (a beam, a
    window, a bridge, a ceiling or a hoop across the line: `_structure`); the others are stage-3 cuboid
    worlds. heuristic_form: the collision heuristic of the reward's c(t) (perception.heuristic: "3d" or the
    paper's "azimuth"); the switch should fly the form its pi_cva was trained with (BrainConfig.heuristic,
    `--heuristic`).
    moving_probability, moving_speed_mps: the share of cva/single episodes (from cva's second stage, single's
    first: the worlds of cva stage 2 and on) with one more obstacle that crosses the line to the goal, and
    its speed range (m/s); it crosses at a random point of the middle of the line, timed to meet a vehicle
    flying at 0.5-1.5 m/s.
    cva_max_steps: the cva/single time limit in steps (the paper's 20 steps = 0.8 s cannot reach a goal
    4 m away at 1.5 m/s; 250 steps = 10 s can, with room to go around a cuboid). goal_radius_m: r_g.
    collision_m: training's collision distance (the paper's 0.35 m; flight counts 0.25 m); a vehicle
    below min_height_m counts as collided too. spawn_tolerance_m: the vehicle climbs to its start under a
    position setpoint and the episode begins within this of it. vehicle: the model flown, "simple"
    (training) or "jsbsim" (the SITL's JSBSim quadrotor under its PX4-like cascade, for evaluation: the
    randomised time constant then does not apply).
    """

    kind: str = "trt"
    num_envs: int = 4
    stage: int = 1
    model_substep_s: float = 0.01
    line_length_m: tuple[float, float] = (4.0, 10.0)
    ref_speed_mps: tuple[float, float] = (0.5, 1.2)
    line_climb_m: float = 1.0
    altitude_m: tuple[float, float] = (1.0, 3.0)
    stage2_box_m: tuple[float, float, float] = (2.0, 2.0, 0.8)
    stage1_mix: float = 0.3
    extra_time_s: float = 3.0
    time_constant_s: tuple[float, float] = (0.08, 0.6)
    command_delay_steps: tuple[int, int] = (0, 4)
    accel_limit_mps2: tuple[float, float] = (2.0, 2.0)
    wind_probability: float = 0.0
    wind_mps: tuple[float, float] = (0.0, 5.0)
    turbulence_probability: float = 0.5
    velocity_noise_mps: float = 0.02
    range_noise_m: tuple[float, float] = (0.0, 0.02)
    dropout: tuple[float, float] = (0.0, 0.1)
    sector_loss: tuple[float, float] = (0.0, 0.3)
    sector_loss_probability: float = 0.0
    moving_probability: float = 0.0
    moving_speed_mps: tuple[float, float] = (0.1, 0.5)
    structure_share: float = 0.5
    heuristic_form: str = "azimuth"
    cva_max_steps: int = 250
    goal_radius_m: float = 0.2
    collision_m: float = 0.35
    min_height_m: float = 0.35
    spawn_tolerance_m: float = 0.05
    vehicle: str = "simple"
    reward: RewardConfig = field(default_factory=RewardConfig)
    observation: ObservationConfig = field(default_factory=ObservationConfig)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"EnvConfig.kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if self.num_envs < 1:
            raise ValueError(f"EnvConfig.num_envs must be >= 1, got {self.num_envs}")
        if self.vehicle not in ("simple", "jsbsim"):
            raise ValueError(f"EnvConfig.vehicle must be 'simple' or 'jsbsim', got {self.vehicle!r}")
        if self.stage not in range(1, n_stages(self.kind) + 1):
            raise ValueError(f"EnvConfig.stage for {self.kind} must be in 1..{n_stages(self.kind)}, got {self.stage}")


def planar_stages(kind: str) -> int:
    """The curriculum stages before the 3D one (all of trt's): the stages a planar expert can demonstrate."""
    return {"trt": 2, "cva": 3, "single": 2}[kind]


def n_stages(kind: str) -> int:
    """The number of curriculum stages of a kind: trt 2, cva 4, single 3."""
    return {"trt": 2, "cva": 4, "single": 3}[kind]


@dataclass(frozen=True)
class BoxSpace:
    """A Gymnasium-style Box space: shape, bounds (arrays of that shape), dtype, and `sample()`."""

    low: np.ndarray
    high: np.ndarray
    dtype: type = np.float32

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.low.shape)

    def sample(self, rng: np.random.Generator | None = None) -> np.ndarray:
        rng = rng or np.random.default_rng()
        lo = np.where(np.isfinite(self.low), self.low, -1.0)
        hi = np.where(np.isfinite(self.high), self.high, 1.0)
        return rng.uniform(lo, hi).astype(self.dtype)

    def contains(self, x: np.ndarray) -> bool:
        x = np.asarray(x)
        return x.shape == self.shape and bool(np.all(x >= self.low) and np.all(x <= self.high))


@dataclass
class _Episode:
    """The per-vehicle state of one episode (mutable, private to the env)."""

    model: object  # a sitl.vehicle.VehicleModel: SimpleQuadModel, or JsbsimQuadModel for evaluation
    reference: Reference
    goal_ned: np.ndarray
    world: World | None
    lidar: LidarSimulator | None
    cmd_ned: np.ndarray
    pending_cmds: list  # commands issued but not yet given to the model (the command delay), oldest first
    velocity_meas_ned: np.ndarray
    max_steps: int
    steps: int = 0
    t_s: float = 0.0
    next_scan_s: float = 0.0
    cloud: object = None
    ret: float = 0.0
    sum_error_m: float = 0.0
    following_steps: int = 0
    min_clearance_m: float = math.inf
    stage: int = 1
    joined_step: int | None = None
    goal_error_m: float | None = None  # |e_g| after the previous step (the progress reward)
    positions: list = field(default_factory=list)  # every step's position, for M_dev at the end
    index: int = 0  # which vehicle of the env
    scans: int = 0  # scans taken (the scan id of the latest)
    sector_loss: float = 0.0  # the probability that each sector of a scan is missing (0: whole scans)
    sectors: SectorMemory | None = None  # the decision core's memory of the scan's sectors


class DualtrackVecEnv:
    """N vehicles of one kind (see the module docstring). `set_stage` moves along the curriculum."""

    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig, seed: int = 0):
        self.config = config
        self.kind = config.kind
        self.num_envs = config.num_envs
        self.obs_config = config.observation
        self.obs_dim = self.obs_config.obs_dim(self.kind)
        self.single_observation_space = BoxSpace(
            np.full(self.obs_dim, -np.inf, np.float32), np.full(self.obs_dim, np.inf, np.float32)
        )
        self.single_action_space = BoxSpace(-np.ones(ACT_DIM, np.float32), np.ones(ACT_DIM, np.float32))
        self.observation_space = BoxSpace(
            np.full((self.num_envs, self.obs_dim), -np.inf, np.float32),
            np.full((self.num_envs, self.obs_dim), np.inf, np.float32),
        )
        self.action_space = BoxSpace(
            -np.ones((self.num_envs, ACT_DIM), np.float32), np.ones((self.num_envs, ACT_DIM), np.float32)
        )
        self.stage = config.stage
        self._heuristic = HeuristicConfig(form=config.heuristic_form)
        self._level = LevelConfig()
        self._seed(seed)
        self._episodes: list[_Episode | None] = [None] * self.num_envs
        self._jsbsim_models: list = [None] * self.num_envs  # built once per vehicle: loading JSBSim is slow
        self.placement_failures = 0  # episodes whose obstacles could not be placed (flown without)

    def _seed(self, seed: int) -> None:
        self._rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(self.num_envs)]

    def set_stage(self, stage: int) -> None:
        """Use curriculum stage `stage` (1-based) for the episodes that start from now on."""
        if stage not in range(1, n_stages(self.kind) + 1):
            raise ValueError(f"stage for {self.kind} must be in 1..{n_stages(self.kind)}, got {stage}")
        self.stage = int(stage)

    # ---- the Gymnasium contract ------------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """Start a new episode on every vehicle. seed: re-seeds all vehicles' generators (deterministic)."""
        if seed is not None:
            self._seed(seed)
        obs = np.stack([self._reset_one(i) for i in range(self.num_envs)])
        return obs, {"stage": self.stage}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Apply actions (N, 3) in [-1, 1] for one 0.04 s control period on every vehicle."""
        actions = np.asarray(actions, dtype=float).reshape(self.num_envs, ACT_DIM)
        if not np.all(np.isfinite(actions)):
            raise ValueError("step: actions must be finite")
        obs = np.empty((self.num_envs, self.obs_dim), np.float32)
        final_obs = np.empty_like(obs)
        reward = np.zeros(self.num_envs, np.float32)
        terminated = np.zeros(self.num_envs, bool)
        truncated = np.zeros(self.num_envs, bool)
        finished = []
        for i in range(self.num_envs):
            ep = self._episodes[i]
            assert ep is not None, "call reset() before step()"
            o, r, term, trunc, stats = self._step_one(ep, actions[i], self._rngs[i])
            reward[i], terminated[i], truncated[i] = r, term, trunc
            final_obs[i] = o
            if term or trunc:
                finished.append(stats)
                o = self._reset_one(i)
            obs[i] = o
        return obs, reward, terminated, truncated, {"final_obs": final_obs, "episodes": finished}

    def close(self) -> None:
        self._episodes = [None] * self.num_envs

    def expert_actions(self, experts: list) -> np.ndarray:
        """Actions (N, 3) in [-1, 1] of one expert agent per vehicle (an object with `step(Observation)
        -> Decision`, e.g. policies.baselines.PotentialFieldAgent on the episode's reference), from the
        episode's state as the policy sees it (measured velocity, latest scan): the demonstrations of
        `td3.TD3Config.demo_transitions`. The expert's velocity command becomes the change of this
        vehicle's command that reaches it, within the action's bounds. Call `reset_experts` when
        episodes end."""
        from policies.brain import Observation

        out = np.zeros((self.num_envs, ACT_DIM))
        for i, (ep, expert) in enumerate(zip(self._episodes, experts, strict=True)):
            state = ep.model.state
            obs = Observation(ep.t_s, ep.t_s, state.position_ned, ep.velocity_meas_ned, state.quaternion_wxyz, ep.cloud)
            want = expert.step(obs).velocity_ned
            out[i] = np.clip((want - ep.cmd_ned) / self.obs_config.action_scale_mps, -1.0, 1.0)
        return out

    def episode_reference(self, i: int) -> Reference:
        """The reference of vehicle i's current episode (the line to the goal for cva and single)."""
        return self._episodes[i].reference

    # ---- one vehicle -----------------------------------------------------------------------------------

    def _reset_one(self, i: int) -> np.ndarray:
        rng = self._rngs[i]
        cfg = self.config
        tau = float(rng.uniform(*cfg.time_constant_s))
        model_seed = int(rng.integers(2**31))
        accel_mps2 = float(rng.uniform(*cfg.accel_limit_mps2))
        wind_ned = np.zeros(3)
        if rng.random() < cfg.wind_probability:
            heading = rng.uniform(-math.pi, math.pi)
            wind_ned[:2] = rng.uniform(*cfg.wind_mps) * np.array([math.cos(heading), math.sin(heading)])
        turbulence = bool(rng.random() < cfg.turbulence_probability) and bool(np.any(wind_ned))
        if cfg.vehicle == "jsbsim":
            if self._jsbsim_models[i] is None:
                from sitl.dynamics_jsbsim import JsbsimQuadModel

                self._jsbsim_models[i] = JsbsimQuadModel()
            model = self._jsbsim_models[i]
        else:
            model = SimpleQuadModel(
                limits=Limits(acc_hor_mps2=accel_mps2),
                time_constant_s=tau,
                max_substep_s=cfg.model_substep_s,
                seed=model_seed,
            )
        stage = self.stage
        if self.kind == "trt":
            if stage == 2 and rng.random() < cfg.stage1_mix:
                stage = 1
            reference, start, world = self._trt_task(rng, stage)
            goal = reference.goal
            max_steps = int(math.ceil((reference.duration_s + cfg.extra_time_s) / self.obs_config.period_s))
        else:
            reference, start, world = self._obstacle_task(rng, stage)
            goal = reference.goal
            max_steps = cfg.cva_max_steps
        model.set_wind(np.zeros(3), False)  # the climb to the start in still air (a JSBSim model is reused)
        _spawn(model, start, cfg.spawn_tolerance_m)
        model.set_wind(wind_ned, turbulence)  # the wind starts with the episode
        lidar = None
        sector_loss = 0.0
        if self.kind != "trt":
            lidar_config = LidarConfig(
                range_noise_m=float(rng.uniform(*cfg.range_noise_m)), dropout=float(rng.uniform(*cfg.dropout))
            )
            lidar = LidarSimulator(world, lidar_config, seed=int(rng.integers(2**31)))
            if rng.random() < cfg.sector_loss_probability:
                sector_loss = float(rng.uniform(*cfg.sector_loss))
        ep = _Episode(
            index=i,
            model=model,
            reference=reference,
            goal_ned=goal,
            world=world,
            lidar=lidar,
            cmd_ned=np.zeros(3),
            pending_cmds=[np.zeros(3)] * int(rng.integers(cfg.command_delay_steps[0], cfg.command_delay_steps[1] + 1)),
            velocity_meas_ned=self._measure_velocity(model, rng),
            max_steps=max_steps,
            stage=stage,
            goal_error_m=float(np.linalg.norm(model.state.position_ned - goal)),
            sector_loss=sector_loss,
            sectors=SectorMemory(),
        )
        self._episodes[i] = ep
        obs, _ = self._observe(ep)
        return obs

    def _measure_velocity(self, model, rng: np.random.Generator) -> np.ndarray:
        return model.state.velocity_ned + rng.normal(0.0, self.config.velocity_noise_mps, 3)

    def _observe(self, ep: _Episode) -> tuple[np.ndarray, object]:
        """The policy's observation of this episode now, and the level cloud (None for trt)."""
        state = ep.model.state
        p, v = state.position_ned, ep.velocity_meas_ned
        if self.kind == "trt":
            return trt_observation(ep.reference, ep.t_s, p, v, ep.cmd_ned, self.obs_config), None
        if ep.t_s >= ep.next_scan_s - 1e-9:  # the LiDAR's 10 Hz
            ep.scans += 1
            ep.cloud = ep.lidar.scan(p, state.quaternion_wxyz, ep.t_s, scan_id=ep.scans)
            if ep.sector_loss > 0.0:
                ep.cloud = _lose_sectors(ep.cloud, ep.sector_loss, self._rngs[ep.index])
            ep.next_scan_s += ep.lidar.config.period_s
        level = preprocess(ep.cloud, state.quaternion_wxyz, v, ep.t_s, self._level)
        # as the flight's decision core sees it: a missing sector from memory, or empty (perception.sectors)
        level = dataclasses.replace(level, points=ep.sectors.fill(ep.cloud, level, p).points)
        enc = encode(level.points, self.obs_config.encoding)
        if self.kind == "cva":
            return cva_observation(enc, p, v, ep.cmd_ned, ep.goal_ned, self.obs_config), level
        return single_observation(enc, ep.reference, ep.t_s, p, v, ep.cmd_ned, self.obs_config), level

    def _step_one(
        self, ep: _Episode, action: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One control period of one vehicle: the command through its delay, the model, the measured
        velocity and the observation, the kind's reward (`_trt_reward`, `_cva_reward`, `_single_reward`)
        and, when the episode ends, its statistics."""
        rw = self.config.reward
        ep.cmd_ned = apply_action(ep.cmd_ned, action, self.obs_config)
        ep.pending_cmds.append(ep.cmd_ned)
        ep.model.step(self.obs_config.period_s, Setpoint(velocity_ned=ep.pending_cmds.pop(0)), True)
        ep.steps += 1
        ep.t_s = ep.steps * self.obs_config.period_s
        ep.velocity_meas_ned = self._measure_velocity(ep.model, rng)
        p = ep.model.state.position_ned
        obs, level = self._observe(ep)

        e_m = float(np.linalg.norm(p - ep.reference.position(ep.t_s)))
        eg_m = float(np.linalg.norm(p - ep.goal_ned))
        following = e_m**2 <= rw.following_eps_m2
        if self.kind == "trt":
            r, terminated, collided, reached = self._trt_reward(ep, p, e_m, eg_m, following), False, False, False
        elif self.kind == "cva":
            r, terminated, collided, reached = self._cva_reward(ep, p, eg_m, level)
        else:
            r, terminated, collided, reached = self._single_reward(ep, p, e_m, eg_m, following, level)
        r *= rw.scale
        ep.ret += r
        ep.sum_error_m += e_m
        ep.positions.append(p.copy())
        ep.following_steps += int(following)
        if following and ep.joined_step is None:
            ep.joined_step = ep.steps
        truncated = (not terminated) and ep.steps >= ep.max_steps
        stats = self._episode_stats(ep, eg_m, collided, reached) if terminated or truncated else {}
        return obs, float(r), bool(terminated), bool(truncated), stats

    def _clip(self, x: float) -> float:
        """A distance term of the reward, clipped to RewardConfig.error_clip_m (None: not clipped)."""
        clip_m = self.config.reward.error_clip_m
        return min(x, clip_m) if clip_m is not None else x

    def _window_distance(self, ep: _Episode, p: np.ndarray) -> float:
        """d(t): the distance from p to the reference's look-ahead window from now."""
        m = self.obs_config.lookahead_steps * self.obs_config.lookahead_step_s
        return float(ep.reference.distance_to_window(p, ep.t_s, ep.t_s + m))

    def _trt_reward(self, ep: _Episode, p: np.ndarray, e_m: float, eg_m: float, following: bool) -> float:
        """pi_trt's R(t), unscaled: +alpha_4 while following, r_1 otherwise."""
        rw, clip = self.config.reward, self._clip
        d_m = self._window_distance(ep, p)
        if following:
            return rw.alpha_4
        return -rw.alpha_1 * clip(e_m) ** 2 - rw.alpha_2 * clip(eg_m) ** 2 - rw.alpha_3 * clip(d_m)

    def _obstacle_terms(self, ep: _Episode, p: np.ndarray) -> tuple[float, bool]:
        """l_m (the true clearance, capped at lm_cap_m; the episode's smallest clearance updated) and
        whether the vehicle collided (closer than collision_m to an obstacle, or below min_height_m)."""
        cfg = self.config
        clearance_m = float(ep.world.clearance(p, ep.t_s)) if ep.world.has_obstacles else math.inf
        ep.min_clearance_m = min(ep.min_clearance_m, clearance_m)
        l_m = min(clearance_m, cfg.reward.lm_cap_m)
        collided = clearance_m < cfg.collision_m or -p[2] < cfg.min_height_m
        return l_m, collided

    def _cva_reward(self, ep: _Episode, p: np.ndarray, eg_m: float, level) -> tuple[float, bool, bool, bool]:
        """pi_cva's reward, unscaled, in RewardConfig.cva_form; (reward, terminated, collided, reached)."""
        cfg, rw, clip = self.config, self.config.reward, self._clip
        l_m, collided = self._obstacle_terms(ep, p)
        points = level.points
        if rw.cva_form == "progress" and rw.beyond_goal_m is not None:  # beyond the goal: not in the way
            reach_m = eg_m + rw.beyond_goal_m
            points = points[np.einsum("ij,ij->i", points, points) <= reach_m * reach_m]
        c = collision_heuristic(points, ep.velocity_meas_ned, self._heuristic).value
        reached = eg_m <= cfg.goal_radius_m
        prev_eg_m = eg_m if ep.goal_error_m is None else ep.goal_error_m
        ep.goal_error_m = eg_m
        if rw.cva_form == "paper":
            if collided:
                r = -rw.alpha_9
            elif reached:
                r = rw.alpha_8
            else:  # eq. r_2
                r = -rw.alpha_5 * clip(eg_m) ** 2 + rw.alpha_6 * l_m + rw.alpha_7 * c
        elif collided:
            r = -rw.alpha_9
        else:  # r_2 with progress towards the goal (see RewardConfig)
            progress = (prev_eg_m - eg_m) / self.obs_config.period_s  # m/s, 1 m/s -> 1
            r = rw.alpha_5 * progress + rw.alpha_6 * min(l_m - rw.lm_safe_m, 0.0) + rw.alpha_7 * min(c, 0.0)
            r -= rw.step_penalty
            if rw.alpha_dev:
                dev_m = clip(float(ep.reference.distance_to_window(p, 0.0, ep.reference.duration_s)))
                r -= rw.alpha_dev * max(0.0, dev_m - rw.deviation_free_m)
            if reached:
                r += rw.goal_bonus * rw.alpha_8
        return r, collided or reached, collided, reached

    def _single_reward(
        self, ep: _Episode, p: np.ndarray, e_m: float, eg_m: float, following: bool, level
    ) -> tuple[float, bool, bool, bool]:
        """The single agent's reward, unscaled; (reward, terminated, collided, reached)."""
        cfg, rw, clip = self.config, self.config.reward, self._clip
        l_m, collided = self._obstacle_terms(ep, p)
        d_m = self._window_distance(ep, p)
        reached = eg_m <= cfg.goal_radius_m and ep.t_s >= ep.reference.duration_s
        if collided:
            r = -rw.alpha_16
        elif rw.single_form == "dual":  # pi_trt's terms and pi_cva's penalties (see RewardConfig)
            points = level.points
            c = collision_heuristic(points, ep.velocity_meas_ned, self._heuristic).value
            penalties = rw.alpha_6 * min(l_m - rw.lm_safe_m, 0.0) + rw.alpha_7 * min(c, 0.0)
            if following:
                r = rw.alpha_15 + penalties
            else:
                r = -rw.alpha_11 * clip(e_m) ** 2 - rw.alpha_12 * clip(eg_m) ** 2 - rw.alpha_13 * clip(d_m) + penalties
        elif following:
            r = rw.alpha_15
        else:  # eq. r_3
            r = (
                -rw.alpha_11 * clip(e_m) ** 2
                - rw.alpha_12 * clip(eg_m) ** 2
                - rw.alpha_13 * clip(d_m)
                + rw.alpha_14 * l_m
            )
        return r, collided or reached, collided, reached

    def _episode_stats(self, ep: _Episode, eg_m: float, collided: bool, reached: bool) -> dict:
        """The statistics of an episode that ended at this step (info["episodes"])."""
        return {
            "return": ep.ret,
            "length": ep.steps,
            "stage": ep.stage,
            "mean_error_m": ep.sum_error_m / ep.steps,
            "following_fraction": ep.following_steps / ep.steps,
            # following share from the first step it followed on (trt stage 2 must first join)
            "following_after_join": (
                ep.following_steps / (ep.steps - ep.joined_step + 1) if ep.joined_step is not None else 0.0
            ),
            "joined_s": None if ep.joined_step is None else ep.joined_step * self.obs_config.period_s,
            "final_goal_error_m": eg_m,
            "collided": bool(collided),
            "reached": bool(reached or (self.kind == "trt" and eg_m <= 0.3)),
            "min_clearance_m": ep.min_clearance_m,
            # the bench's M_dev (sitl/harness/metrics.py): the largest distance from the whole reference path
            "M_dev_m": float(
                np.max(ep.reference.distance_to_window(np.array(ep.positions), 0.0, ep.reference.duration_s))
            ),
        }

    # ---- tasks -----------------------------------------------------------------------------------------

    def _random_line(self, rng: np.random.Generator, start: np.ndarray) -> np.ndarray:
        """The end of a straight line from start in a random direction (length and climb bounded)."""
        cfg = self.config
        length = rng.uniform(*cfg.line_length_m)
        lo, hi = -cfg.altitude_m[1], -cfg.altitude_m[0]  # NED z bounds
        dz = rng.uniform(max(-cfg.line_climb_m, lo - start[2]), min(cfg.line_climb_m, hi - start[2]))
        heading = rng.uniform(-math.pi, math.pi)
        horizontal = math.sqrt(max(length**2 - dz**2, 1.0))
        return start + np.array([horizontal * math.cos(heading), horizontal * math.sin(heading), dz])

    def _trt_task(self, rng: np.random.Generator, stage: int) -> tuple[Reference, np.ndarray, None]:
        cfg = self.config
        line_start = np.array(START_NED)
        line_end = self._random_line(rng, line_start)
        reference = Reference(np.stack([line_start, line_end]), "polyline", float(rng.uniform(*cfg.ref_speed_mps)))
        if stage == 1:
            return reference, line_start, None
        # stage 2: a random start in a box around a point of the line's first half (C_rdm)
        anchor = reference.position_at_arc_length(rng.uniform(0.0, 0.5) * reference.length_m)
        start = anchor + rng.uniform(-1.0, 1.0, 3) * np.asarray(cfg.stage2_box_m)
        start[2] = np.clip(start[2], -cfg.altitude_m[1], -cfg.altitude_m[0])
        return reference, start, None

    def _obstacle_task(self, rng: np.random.Generator, stage: int) -> tuple[Reference, np.ndarray, World]:
        cfg = self.config
        start = np.array(START_NED)
        world_stage = stage if self.kind == "cva" else stage + 1  # single: cylinders 0.25, cuboids, 3D
        if world_stage == 4 and rng.random() >= cfg.structure_share:
            world_stage = 3  # stage 4 keeps cuboid worlds mixed in
        half = {1: 1.0, 2: 2.0, 3: 4.0, 4: 4.0}[world_stage]
        margin = cfg.collision_m + 0.1
        last = None
        for _ in range(100):
            goal = np.array([rng.uniform(-half, half), rng.uniform(-half, half), -rng.uniform(*cfg.altitude_m)])
            if np.linalg.norm(goal - start) < max(0.6, 0.4 * half, 3.0 if world_stage == 4 else 0.0):
                continue
            specs = (
                _structure(rng, start, goal) if world_stage == 4 else _obstacles(rng, world_stage, start, goal, half)
            )
            if world_stage >= 2 and rng.random() < cfg.moving_probability:
                specs.append(_crossing_obstacle(rng, start, goal, cfg.moving_speed_mps))
            world = World([PlacedObstacle(i, s, obstacle_mesh(s), s.velocity_ned) for i, s in enumerate(specs)])
            clearance = world.clearance(np.stack([start, goal]))
            if np.all(clearance > margin):
                return Reference(np.stack([start, goal]), "polyline", 1.0), start, world
            last = (goal, specs, clearance)
        # Never seen in thousands of seeded draws, but seen once in a training run (Open3D's inside test
        # votes with rays of its own, unseeded): count it, say so, and fly this episode in an empty world
        # rather than end a run of hours.
        self.placement_failures += 1
        print(
            f"warning: could not place the obstacles clear of the start and the goal in 100 draws (last goal "
            f"{last[0] if last else None}, clearances {last[2] if last else None}); this episode has no obstacles",
            file=sys.stderr,
            flush=True,
        )
        goal = np.array([half, 0.0, start[2]])
        return Reference(np.stack([start, goal]), "polyline", 1.0), start, World([])


def _obstacles(rng: np.random.Generator, world_stage: int, start: np.ndarray, goal: np.ndarray, half: float) -> list:
    """The obstacles of a curriculum world: the first near the start-goal segment (so that it matters),
    (80 % of worlds), the others anywhere in the goal box. Vertical, 5 m tall, standing on the ground (z 0 to -5)."""
    out = []
    count = 2 if world_stage < 3 else 4
    for k in range(count):
        if k == 0 and rng.random() < 0.8:
            u = rng.uniform(0.35, 0.65)
            c = start + u * (goal - start)
            c[:2] += rng.uniform(-0.3, 0.3, 2)
        else:
            c = np.array([rng.uniform(-half, half), rng.uniform(-half, half), 0.0])
        center = [float(c[0]), float(c[1]), -2.5]
        if world_stage == 1:
            out.append(Cylinder(kind="cylinder", center=center, radius_m=0.1, height_m=5.0))
        elif world_stage == 2:
            out.append(Cylinder(kind="cylinder", center=center, radius_m=0.25, height_m=5.0))
        else:
            yaw = float(rng.uniform(-math.pi, math.pi))
            out.append(Box(kind="box", center=center, size=[1.5, 1.0, 5.0], yaw_rad=yaw))
    return out


STRUCTURES = ("beam", "window", "bridge", "ceiling", "hoop")
UNDER_GAP_M = 1.4  # the lowest underside of a beam or a bridge: 0.35 + 0.35 m of margins and a 0.7 m band


def _structure(rng: np.random.Generator, start: np.ndarray, goal: np.ndarray) -> list:
    """A world of curriculum stage 4 (3D): one structure across the start-goal line, square to it at a point
    of its middle, that is passed over, under or through rather than round (heights and widths random):

    - beam: a bar 8 m long across the line at about the line's altitude (+-0.3 m), 0.2-0.5 m thick and
      high: over or under;
    - window: a wall 8 m wide and 5 m high with a 1.0-1.6 m square-ish hole near the line: through;
    - bridge: a deck 8 m across, 1-3 m deep along the line, from 0.3-0.6 m below the line's altitude up to
      5 m: under (a low bridge, an overhang);
    - ceiling: a slab 10 x 10 m, 0.5-1.0 m above the line's higher end, with two cuboids under it: round the cuboids,
      and the ceiling, which blocks nothing the vehicle flies towards, is not in the way;
    - hoop: a ring (radius 0.6-0.9 m) standing on the line: through, or round.
    Boxes and the hoop face along the line (yaw); a beam's or a bridge's underside is at least UNDER_GAP_M
    above the ground, so that the way under leaves a band at least 0.35 m high between the lowest a vehicle
    may fly (min_height_m 0.35 m) and the collision distance (0.35 m) below it."""
    line = goal - start
    heading = math.atan2(line[1], line[0])
    u = rng.uniform(0.4, 0.6)
    c = start + u * line
    altitude = -float(c[2])  # metres above the ground at the crossing
    kind = STRUCTURES[int(rng.integers(len(STRUCTURES)))]
    across = np.array([-math.sin(heading), math.cos(heading), 0.0])

    def box(centre_xy, z_low: float, z_high: float, length_along: float, width_across: float) -> Box:
        """A box standing between heights z_low and z_high (metres above the ground)."""
        return Box(
            kind="box",
            center=[float(centre_xy[0]), float(centre_xy[1]), -0.5 * (z_low + z_high)],
            size=[float(length_along), float(width_across), float(z_high - z_low)],
            yaw_rad=float(heading),
        )

    if kind == "beam":
        thick, high = rng.uniform(0.2, 0.5, 2)
        mid = max(altitude + rng.uniform(-0.3, 0.3), UNDER_GAP_M + 0.5 * high)
        return [box(c, mid - 0.5 * high, mid + 0.5 * high, thick, 8.0)]
    if kind == "window":
        w, h = rng.uniform(1.0, 1.6, 2)
        offset = rng.uniform(-0.4, 0.4)
        sill = max(0.45, altitude + rng.uniform(-0.3, 0.3) - 0.5 * h)
        top = sill + h
        thick = 0.2
        left_w = 4.0 + offset - 0.5 * w  # from the wall's left end (-4 m across) to the hole's left edge
        right_w = 4.0 - offset - 0.5 * w
        parts = [
            box(c + across * (-4.0 + 0.5 * left_w), 0.0, 5.0, thick, left_w),
            box(c + across * (4.0 - 0.5 * right_w), 0.0, 5.0, thick, right_w),
            box(c + across * offset, 0.0, sill, thick, w),
            box(c + across * offset, top, 5.0, thick, w),
        ]
        return parts
    if kind == "bridge":
        depth = rng.uniform(1.0, 3.0)
        bottom = max(UNDER_GAP_M, altitude - rng.uniform(0.3, 0.6))
        return [box(c, bottom, 5.0, depth, 8.0)]
    if kind == "ceiling":
        height = max(-float(start[2]), -float(goal[2])) + rng.uniform(0.5, 1.0)
        out = [box(0.5 * (start + goal), height, height + 0.3, 10.0, 10.0)]
        for _ in range(2):
            p = start + rng.uniform(0.35, 0.65) * line + across * rng.uniform(-0.5, 0.5)
            out.append(Box(kind="box", center=[float(p[0]), float(p[1]), -0.5 * height], size=[1.5, 1.0, height],
                           yaw_rad=float(rng.uniform(-math.pi, math.pi))))  # fmt: skip
        return out
    radius = rng.uniform(0.6, 0.9)
    centre = c + across * rng.uniform(-0.3, 0.3)
    centre[2] = -max(altitude + rng.uniform(-0.2, 0.2), radius + 0.2)
    return [Hoop(kind="hoop", center=[float(v) for v in centre], radius_m=float(radius), tube_m=0.08,
                 yaw_rad=float(heading))]  # fmt: skip


def _crossing_obstacle(
    rng: np.random.Generator, start: np.ndarray, goal: np.ndarray, speed_mps: tuple[float, float]
) -> Cylinder:
    """A 5 m tall cylinder (radius 0.2-0.4 m) that crosses the start-goal line square to it, at a point of
    its middle (35-65 % of the way), at speed_mps, timed to be there when a vehicle flying 0.5-1.5 m/s
    along the line would be (within +-1 s); from either side."""
    line = goal - start
    length_m = float(np.linalg.norm(line[:2]))
    across = np.array([-line[1], line[0], 0.0]) / max(length_m, 1e-9)
    across *= 1.0 if rng.random() < 0.5 else -1.0
    u = rng.uniform(0.35, 0.65)
    crossing = start + u * line
    meet_s = max(0.0, u * float(np.linalg.norm(line)) / rng.uniform(0.5, 1.5) + rng.uniform(-1.0, 1.0))
    speed = rng.uniform(*speed_mps)
    centre = crossing - across * speed * meet_s
    return Cylinder(
        kind="cylinder",
        center=[float(centre[0]), float(centre[1]), -2.5],
        radius_m=float(rng.uniform(0.2, 0.4)),
        height_m=5.0,
        velocity_mps=[float(v) for v in across * speed],
    )


def _lose_sectors(cloud: Cloud, probability: float, rng: np.random.Generator) -> Cloud:
    """The scan as a lossy cloud stream delivers it: each of its DEFAULT_SECTORS azimuth sectors missing
    with `probability`, their points gone and the Coverage saying so (flight.cloud_wire, perception.sectors)."""
    missing = np.flatnonzero(rng.random(DEFAULT_SECTORS) < probability)
    if missing.size == 0:
        return dataclasses.replace(cloud, coverage=Coverage(DEFAULT_SECTORS))
    keep = ~np.isin(sector_of(cloud.points_sensor, DEFAULT_SECTORS), missing)
    return dataclasses.replace(
        cloud, points_sensor=cloud.points_sensor[keep], coverage=Coverage(DEFAULT_SECTORS, tuple(missing.tolist()))
    )


def _spawn(model, start_ned: np.ndarray, tolerance_m: float) -> None:
    """Reset the model on the ground below start_ned and climb there under a position setpoint, as the
    flight process does before the reference clock starts; returns once within tolerance and slow."""
    model.reset(np.array([start_ned[0], start_ned[1], 0.0]))
    setpoint = Setpoint(position_ned=np.asarray(start_ned, dtype=float))
    for _ in range(1000):  # 40 s at most; a 3 m climb takes about 4 s
        state = model.step(0.04, setpoint, True)
        if np.linalg.norm(state.position_ned - start_ned) < tolerance_m and np.linalg.norm(state.velocity_ned) < 0.1:
            return
    raise RuntimeError(f"the vehicle did not reach its start {start_ned}")


def evaluate(act_fn, config: EnvConfig, episodes: int, seed: int, stage: int | None = None) -> tuple[dict, list[dict]]:
    """Run a deterministic policy act_fn(obs (N, obs_dim)) -> actions (N, 3) for `episodes` episodes.

    Returns the summary (means over episodes: mean_error_m, following_fraction, success, collided,
    return, M_dev_m: each episode's largest distance from its whole reference path) and the per-episode
    statistics. success: trt, following over at least 80 % of the episode's steps after it first joined
    (|e|^2 <= eps_K) and ending within 0.3 m of the goal; cva/single, the goal reached without a collision."""
    env = DualtrackVecEnv(config, seed=seed)
    if stage is not None:
        env.set_stage(stage)
    obs, _ = env.reset(seed=seed)
    done: list[dict] = []
    while len(done) < episodes:
        obs, _, _, _, info = env.step(act_fn(obs))
        done.extend(info["episodes"])
    done = done[:episodes]
    if config.kind == "trt":
        success = [e["reached"] and e["following_after_join"] >= 0.8 for e in done]
    else:
        success = [e["reached"] and not e["collided"] for e in done]
    summary = {
        "episodes": len(done),
        "mean_error_m": float(np.mean([e["mean_error_m"] for e in done])),
        "following_fraction": float(np.mean([e["following_fraction"] for e in done])),
        "following_after_join": float(np.mean([e["following_after_join"] for e in done])),
        "success": float(np.mean(success)),
        "collided": float(np.mean([e["collided"] for e in done])),
        "return": float(np.mean([e["return"] for e in done])),
        "final_goal_error_m": float(np.mean([e["final_goal_error_m"] for e in done])),
        "M_dev_m": float(np.mean([e["M_dev_m"] for e in done])),
    }
    return summary, done


__all__ = [
    "BoxSpace",
    "DualtrackVecEnv",
    "EnvConfig",
    "RewardConfig",
    "evaluate",
    "n_stages",
    "planar_stages",
    "clip_norm",
]
