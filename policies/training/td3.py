"""TD3 (Fujimoto et al. 2018, "Addressing Function Approximation Error in Actor-Critic Methods") for the
dualtrack policies, in one file that reads top to bottom, after CleanRL's td3_continuous_action.py.

The paper trains with DDPG; TD3 is DDPG with three fixes, all here: twin critics (the smaller target Q),
target policy smoothing (clipped Gaussian noise on the target action) and delayed actor updates. Done
masks are the env's `terminated` only: at a time limit (`truncated`) the target still bootstraps from
the final observation, since the state was not terminal.

Every hyper-parameter is in `TD3Config`. Checkpoints (actor, critics, targets, optimisers, the most
recent part of the replay buffer, step counters, every RNG) are written every `checkpoint_every` steps
to OUT/checkpoint.pt, so `train(..., resume=True)` continues a run. The environments themselves are not
checkpointed: on resume they start fresh episodes from a seed derived from (seed, step), so a resumed
run is a faithful continuation, not a bit-identical replay of an uninterrupted one.

Logs in OUT: episodes.csv (one row per finished training episode), eval.csv (held-out evaluations),
progress.json (the latest state), curves.png (returns and tracking error against steps).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import random
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from policies.training.collect import Batch, CollectorSpec, actor_weights, make_collector
from policies.training.envs import DualtrackVecEnv, EnvConfig, n_stages, planar_stages
from policies.training.networks import Actor, QNetwork
from policies.training.provenance import git_commit


@dataclass(frozen=True)
class TD3Config:
    """TD3's hyper-parameters (defaults: CleanRL's, except where noted)."""

    seed: int = 1  # seeds python, numpy, torch and the environments
    total_timesteps: int = 1_000_000  # environment transitions (all vehicles together)
    learning_rate: float = 3e-4  # Adam, actor and critics
    buffer_size: int = 1_000_000  # replay buffer capacity, transitions
    gamma: float = 0.98  # discount per 0.04 s step: a horizon of about 50 steps = 2 s (CleanRL 0.99)
    tau: float = 0.005  # Polyak averaging of the target networks
    batch_size: int = 256
    policy_noise: float = 0.2  # std of the target policy smoothing noise (action units, [-1, 1])
    noise_clip: float = 0.5  # the smoothing noise is clipped to +-noise_clip
    exploration_noise: float = 0.1  # std of the Gaussian exploration noise on the actor's action
    learning_starts: int = 5_000  # uniform random actions until this many transitions
    policy_frequency: int = 2  # the actor and the targets are updated every this many critic updates
    updates_per_transition: float = 0.5  # gradient steps per environment transition (UTD ratio)
    hidden_sizes: tuple[int, ...] = (256, 256)  # MLP layers of the actor and of each critic
    torch_threads: int = 1  # the machine is shared: one core
    checkpoint_every: int = 20_000  # transitions between checkpoints
    checkpoint_buffer: int = 200_000  # the most recent transitions saved with a checkpoint
    eval_every: int = 20_000  # transitions between held-out evaluations
    eval_episodes: int = 12
    eval_seed: int = 10_000  # held-out episodes: a seed range training never uses
    log_every: int = 5_000  # a progress line on stdout every this many transitions
    stage_starts: tuple[int, ...] = ()  # transition counts at which curriculum stages 2, 3, ... begin
    # Demonstrations: before learning, this many transitions flown by an expert (the "apf" baseline,
    # policies/baselines.py, on each episode's reference) fill the replay buffer, spread over the
    # curriculum's stages; they stay in the buffer like any other transition (DDPGfD-style prefill).
    demo_transitions: int = 0
    # Fine-tuning: the networks (actor, critics and their targets) of this checkpoint.pt start the run;
    # the replay buffer, the optimisers and the counters start empty, so that no transition scored under
    # another reward stays in the buffer, and the actor (plus exploration noise) acts from the first
    # transition instead of uniform random actions. learning_starts still holds the first update back
    # until the buffer has that many transitions. None: networks from scratch.
    init_from: str | None = None
    # Where the vehicles are stepped (policies/training/collect.py): "process", a worker process beside the
    # learner (the two cores at once), or "inline", the learner's own process (the same run, bit for bit,
    # one after the other). round_steps: steps of every vehicle between two hand-overs of the actor's weights.
    collector: str = "process"
    round_steps: int = 50


# ---- replay buffer ---------------------------------------------------------------------------------------


class ReplayBuffer:
    """A ring buffer of transitions (obs, action, reward, next_obs, terminated), float32 numpy."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.act = np.zeros((capacity, act_dim), np.float32)
        self.rew = np.zeros(capacity, np.float32)
        self.done = np.zeros(capacity, np.float32)
        self.ptr = 0
        self.size = 0

    def add(self, obs, act, rew, next_obs, done) -> None:
        """Add a batch of transitions (B, ...)."""
        for k in range(len(obs)):
            i = self.ptr
            self.obs[i], self.act[i], self.rew[i], self.next_obs[i], self.done[i] = (
                obs[k],
                act[k],
                rew[k],
                next_obs[k],
                done[k],
            )
            self.ptr = (self.ptr + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)

    def add_batch(self, batch: Batch) -> None:
        """Add a collector's Batch (policies.training.collect), in its order."""
        n = len(batch)
        if n == 0:
            return
        if n > self.capacity:
            raise ValueError(f"a batch of {n} transitions is larger than the buffer ({self.capacity})")
        idx = (self.ptr + np.arange(n)) % self.capacity
        self.obs[idx], self.act[idx], self.rew[idx] = batch.obs, batch.act, batch.rew
        self.next_obs[idx], self.done[idx] = batch.next_obs, batch.done
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, rng: np.random.Generator, batch_size: int) -> tuple[torch.Tensor, ...]:
        idx = rng.integers(0, self.size, batch_size)
        return tuple(torch.from_numpy(a[idx]) for a in (self.obs, self.act, self.rew, self.next_obs, self.done))

    def recent(self, n: int) -> dict:
        """The last n transitions in insertion order, as arrays (for checkpoints)."""
        n = min(n, self.size)
        idx = (self.ptr - n + np.arange(n)) % self.capacity
        return {k: getattr(self, k)[idx].copy() for k in ("obs", "act", "rew", "next_obs", "done")}

    def restore(self, data: dict) -> None:
        n = len(data["rew"])
        for k in ("obs", "act", "rew", "next_obs", "done"):
            getattr(self, k)[:n] = data[k]
        self.ptr, self.size = n % self.capacity, n


# ---- training --------------------------------------------------------------------------------------------


def stage_at(step: int, starts: tuple[int, ...], kind: str) -> int:
    """The curriculum stage (1-based) at a transition count."""
    return min(1 + sum(step >= s for s in starts), n_stages(kind))


def config_to_dict(obj) -> dict:
    """A (nested) dataclass as plain JSON-able data."""
    return json.loads(json.dumps(dataclasses.asdict(obj), default=str))


def config_differences(saved: dict | None, wanted: dict, ignore: tuple[str, ...] = ()) -> list[str]:
    """The top-level keys (sorted) whose values differ between a configuration saved with a run (config_to_dict
    of it; None: nothing saved) and the one wanted now, but for `ignore`; [] when they are the same."""
    have, want = dict(saved or {}), dict(wanted)
    return sorted(k for k in (set(have) | set(want)) - set(ignore) if have.get(k) != want.get(k))


def train(
    cfg: TD3Config,
    env_cfg: EnvConfig,
    out_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    init_checkpoint: dict | None = None,
    on_checkpoint: Callable[[Path], None] | None = None,
) -> dict:
    """Train one policy; returns the final progress summary. Writes checkpoints and logs to out_dir.
    The run ends with a held-out evaluation of the final actor (unless one was just made at the last
    step): the summary's `last_eval`. init_checkpoint: cfg.init_from already loaded and checked
    (`check_init_from`), so that a caller that checked it first does not load it twice; None: loaded here.
    on_checkpoint(out_dir): called after each checkpoint is written (a sweep on Ray sends the folder home)."""
    if cfg.round_steps < 1 or cfg.round_steps * env_cfg.num_envs > cfg.buffer_size:
        raise ValueError(
            f"td3.round_steps must be >= 1 and round_steps x num_envs at most buffer_size, got {cfg.round_steps} "
            f"x {env_cfg.num_envs} (buffer {cfg.buffer_size})"
        )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.torch_threads)
    random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)

    obs_dim = env_cfg.observation.obs_dim(env_cfg.kind)
    act_dim = 3
    nets = _Networks.build(cfg, obs_dim, act_dim)
    rb = ReplayBuffer(cfg.buffer_size, obs_dim, act_dim)

    meta = {"td3": config_to_dict(cfg), "env": config_to_dict(env_cfg), "kind": env_cfg.kind, "code": []}
    state = {"step": 0, "updates": 0, "episodes": 0, "wall_s": 0.0, "best_eval": None}
    ckpt_path = out / "checkpoint.pt"
    if cfg.init_from is not None and not resume:
        ck = init_checkpoint if init_checkpoint is not None else check_init_from(cfg.init_from, env_cfg)
        nets.load(ck, _NETWORK_KEYS)
        print(f"networks from {cfg.init_from}; replay buffer, optimisers and counters fresh", flush=True)
    if resume:
        meta["code"] = _resume(ckpt_path, env_cfg, nets, rb, state, rng)
    # The code that trained it: the commit, and whether the tree had changes, at the start and at each resume.
    commit, dirty = git_commit()
    meta["code"].append({"step": state["step"], "git_commit": commit, "git_dirty": dirty})
    if dirty:
        print("warning: the working tree has uncommitted changes; the model will not be reproducible", flush=True)
    (out / "config.json").write_text(json.dumps(meta, indent=2))

    if cfg.demo_transitions > 0 and state["step"] == 0:
        _fill_with_demonstrations(cfg, env_cfg, rb, _CsvLog(out / "episodes.csv"))
    run = _Run(cfg, env_cfg, out, nets, rb, rng, state, meta, act_dim, progress, on_checkpoint)
    try:
        while state["step"] < cfg.total_timesteps:
            run.round()
    except BaseException:
        run.close()
        raise
    return run.finish()


# The networks a checkpoint holds, and with them the optimisers (a fine-tune loads the networks only).
_NETWORK_KEYS = ("actor", "qf1", "qf2", "actor_target", "qf1_target", "qf2_target")
_CHECKPOINT_KEYS = (*_NETWORK_KEYS, "q_optimizer", "actor_optimizer")


@dataclass
class _Networks:
    """The actor, the twin critics, their targets and the two optimisers of one training run."""

    actor: Actor
    qf1: QNetwork
    qf2: QNetwork
    actor_target: Actor
    qf1_target: QNetwork
    qf2_target: QNetwork
    q_optimizer: torch.optim.Optimizer
    actor_optimizer: torch.optim.Optimizer

    @classmethod
    def build(cls, cfg: TD3Config, obs_dim: int, act_dim: int) -> _Networks:
        """Fresh networks (in this order: torch's RNG draws their initial weights), the targets copies of them."""
        actor = Actor(obs_dim, act_dim, cfg.hidden_sizes)
        qf1, qf2 = QNetwork(obs_dim, act_dim, cfg.hidden_sizes), QNetwork(obs_dim, act_dim, cfg.hidden_sizes)
        actor_target = Actor(obs_dim, act_dim, cfg.hidden_sizes)
        qf1_target = QNetwork(obs_dim, act_dim, cfg.hidden_sizes)
        qf2_target = QNetwork(obs_dim, act_dim, cfg.hidden_sizes)
        actor_target.load_state_dict(actor.state_dict())
        qf1_target.load_state_dict(qf1.state_dict())
        qf2_target.load_state_dict(qf2.state_dict())
        # fused: one kernel per step for all of a network's tensors (on this CPU, 15-20 % more updates/s
        # than the per-tensor loop: docs/BENCHMARKS.md, "Training throughput")
        q_optimizer = torch.optim.Adam(
            list(qf1.parameters()) + list(qf2.parameters()), lr=cfg.learning_rate, fused=True
        )
        actor_optimizer = torch.optim.Adam(actor.parameters(), lr=cfg.learning_rate, fused=True)
        return cls(actor, qf1, qf2, actor_target, qf1_target, qf2_target, q_optimizer, actor_optimizer)

    @property
    def online_parameters(self) -> list[torch.Tensor]:
        """The actor's and the critics' parameters, in the order of `target_parameters`."""
        return [p for net in (self.actor, self.qf1, self.qf2) for p in net.parameters()]

    @property
    def target_parameters(self) -> list[torch.Tensor]:
        return [p for net in (self.actor_target, self.qf1_target, self.qf2_target) for p in net.parameters()]

    def load(self, ck: dict, keys: tuple[str, ...]) -> None:
        """Load the state dicts of a checkpoint's `keys` (names of this class's fields)."""
        for key in keys:
            getattr(self, key).load_state_dict(ck[key])

    def state_dicts(self) -> dict:
        """Every network's and optimiser's state dict, under its checkpoint key."""
        return {key: getattr(self, key).state_dict() for key in _CHECKPOINT_KEYS}


def _resume(ckpt_path: Path, env_cfg: EnvConfig, nets: _Networks, rb: ReplayBuffer, state: dict, rng) -> list:
    """Continue the run of ckpt_path: its networks, optimisers, replay buffer, counters and RNGs; returns
    the checkpoint's record of the code that trained it (meta["code"])."""
    if not ckpt_path.exists():
        raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
    ck = torch.load(ckpt_path, weights_only=False)
    # fields added to the observation config since (with their defaults) do not make it another layout
    if ck["meta"]["kind"] != env_cfg.kind or _obs_config_from_meta(ck["meta"]) != env_cfg.observation:
        raise ValueError(f"--resume: {ckpt_path} was trained for another kind or observation layout")
    keys = config_differences(ck["meta"].get("env"), config_to_dict(env_cfg))
    if keys:  # a field added since, or a configuration edited: another environment
        raise ValueError(
            f"--resume: {ckpt_path} was trained in another environment (env: {', '.join(keys)[:200]}); resume it "
            "with the configuration and the code it started with"
        )
    nets.load(ck, _CHECKPOINT_KEYS)
    rb.restore(ck["replay"])
    state.update(ck["state"])
    rng.bit_generator.state = ck["rng"]["numpy_generator"]
    random.setstate(ck["rng"]["python"])
    torch.set_rng_state(ck["rng"]["torch"])
    print(f"resumed from {ckpt_path} at step {state['step']}", flush=True)
    return list(ck["meta"].get("code", []))


def _save_checkpoint(
    path: Path, meta: dict, nets: _Networks, rb: ReplayBuffer, buffer_n: int, state: dict, rng
) -> None:
    """checkpoint.pt: everything `_resume` reads, with the buffer's last buffer_n transitions."""
    ck = {
        "meta": meta,
        **nets.state_dicts(),
        "replay": rb.recent(buffer_n),
        "state": dict(state),
        "rng": {
            "numpy_generator": rng.bit_generator.state,
            "python": random.getstate(),
            "torch": torch.get_rng_state(),
        },
    }
    tmp = path.with_suffix(".tmp")
    torch.save(ck, tmp)
    os.replace(tmp, path)  # atomic: a crash mid-write never leaves a broken checkpoint


class _Run:
    """The training loop of one `train` call in lockstep rounds (policies/training/collect.py): each
    `round` hands the actor's weights to the collector, makes the updates owed while it steps the vehicles,
    then stores its transitions and logs, evaluates and checkpoints when due."""

    def __init__(self, cfg, env_cfg, out, nets, rb, rng, state, meta, act_dim, progress, on_checkpoint=None):
        self.cfg, self.env_cfg, self.out, self.nets, self.rb, self.rng = cfg, env_cfg, out, nets, rb, rng
        self.state, self.meta, self.act_dim = state, meta, act_dim
        self.on_checkpoint = on_checkpoint
        spec = CollectorSpec(
            env=env_cfg,
            seed=cfg.seed,
            hidden_sizes=tuple(cfg.hidden_sizes),
            exploration_noise=cfg.exploration_noise,
            random_until=cfg.learning_starts if cfg.init_from is None else 0,
            eval_episodes=cfg.eval_episodes,
            eval_seed=cfg.eval_seed,
        )
        self.collector = self.evaluator = None
        try:
            self.collector = make_collector(cfg.collector, spec)
            # Held-out evaluations in a worker of their own: an evaluation of 48 episodes takes as long as
            # dozens of rounds, and in the collector it would hold the learner up that long. Each is recorded
            # (logged, best.pt) at the first checkpoint after the one it was submitted at, or at the end,
            # whenever it finished: the run does not depend on when that was. A checkpoint carries those not
            # yet recorded (with their weights), and a resumed run submits them again.
            self.evaluator = make_collector(cfg.collector, spec)
            self.stage = stage_at(state["step"], cfg.stage_starts, env_cfg.kind)
            self.collector.submit(("reset", state["step"], self.stage))
            self.collector.take()
        except BaseException:
            self.close()
            raise
        self.pending_evals: list[dict] = []
        for request in state.pop("pending_evals", []):  # a resumed run's evaluations not yet recorded
            self.evaluator.submit(("evaluate", request["weights"], request["stage"]))
            self.pending_evals.append(request)
        self.last_stage = min(1 + len(cfg.stage_starts), n_stages(env_cfg.kind))  # the run's own last stage
        self.episodes_csv = _CsvLog(out / "episodes.csv")
        self.eval_csv = _CsvLog(out / "eval.csv")
        state.setdefault("update_debt", 0.0)
        state.setdefault("learner_wait_s", 0.0)
        self.t0 = time.perf_counter() - state["wall_s"]
        self.next_ckpt = (state["step"] // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        self.next_eval = (state["step"] // cfg.eval_every + 1) * cfg.eval_every
        self.next_log = (state["step"] // cfg.log_every + 1) * cfg.log_every
        self.recent_returns: list[float] = []
        self.recent_errors: list[float] = []
        self.losses = {"qf_loss": float("nan"), "actor_loss": float("nan")}
        self.bar = _Bar(cfg.total_timesteps, state["step"], enabled=progress)

    def round(self) -> None:
        """One round: the collector steps every vehicle round_steps times (fewer at the end) with the actor
        as it is now, while the learner makes its updates; then store, log, evaluate, checkpoint."""
        cfg, state = self.cfg, self.state
        stage = stage_at(state["step"], cfg.stage_starts, self.env_cfg.kind)
        if stage != self.stage:
            self.stage = stage
            print(f"step {state['step']}: curriculum stage {stage}", flush=True)
        n = self.env_cfg.num_envs
        n_steps = min(cfg.round_steps, -(-(cfg.total_timesteps - state["step"]) // n))
        self.collector.submit(("collect", actor_weights(self.nets.actor), state["step"], n_steps, stage))
        self._learn()
        waited = time.perf_counter()
        self._store(self.collector.take())
        state["learner_wait_s"] += time.perf_counter() - waited
        state["wall_s"] = time.perf_counter() - self.t0
        self.bar.update(state["step"])
        if state["step"] >= self.next_log:
            self.next_log = (state["step"] // cfg.log_every + 1) * cfg.log_every
            self._print_progress(stage)
        if state["step"] >= self.next_eval:
            self.next_eval = (state["step"] // cfg.eval_every + 1) * cfg.eval_every
            self._submit_evaluation()
        if state["step"] >= self.next_ckpt or state["step"] >= cfg.total_timesteps:
            self.next_ckpt = (state["step"] // cfg.checkpoint_every + 1) * cfg.checkpoint_every
            self._checkpoint()

    def finish(self) -> dict:
        """The updates the last round earned, the final actor's held-out evaluation (unless one was made at
        the last step), the last checkpoint, progress.json and curves; the final progress summary."""
        try:
            self.bar.close()
            self._learn()  # what the last round's transitions earned
            submitted = [r["step"] for r in self.pending_evals] + [(self.state.get("last_eval") or {}).get("step")]
            if self.state["step"] not in submitted:
                self._submit_evaluation()
            self._checkpoint(final=True)
        finally:
            self.close()
        return json.loads((self.out / "progress.json").read_text())

    def close(self) -> None:
        for worker in (self.collector, self.evaluator):
            if worker is not None:
                worker.close()

    def _submit_evaluation(self) -> None:
        """Ask the evaluator for a held-out evaluation of the actor now (`_record_evaluations` takes it)."""
        weights = actor_weights(self.nets.actor)
        self.evaluator.submit(("evaluate", weights, self.stage))
        self.pending_evals.append(
            {"step": self.state["step"], "stage": self.stage, "weights": weights, "wall_s": self.state["wall_s"]}
        )

    def _record_evaluations(self, before_step: float = math.inf) -> None:
        """The evaluations submitted before `before_step` and not yet recorded, in order (waiting for those
        still running)."""
        waited = time.perf_counter()
        while self.pending_evals and self.pending_evals[0]["step"] < before_step:
            self._record_evaluation(self.pending_evals.pop(0), self.evaluator.take())
        self.state["learner_wait_s"] += time.perf_counter() - waited

    def _store(self, batch: Batch) -> None:
        """The round's transitions into the replay buffer, its episodes into the log; the updates they earn."""
        cfg, state = self.cfg, self.state
        self.rb.add_batch(batch)
        start = state["step"]
        state["step"] += len(batch)
        # every transition from learning_starts on earns updates_per_transition updates (made next round)
        earning = max(0, state["step"] - max(start, cfg.learning_starts))
        state["update_debt"] += earning * cfg.updates_per_transition
        wall_s = round(time.perf_counter() - self.t0, 2)
        for ep in batch.episodes:
            state["episodes"] += 1
            self.recent_returns.append(ep["return"])
            self.recent_errors.append(ep["mean_error_m"])
            self.episodes_csv.write({**ep, "wall_s": wall_s})

    def _learn(self) -> None:
        """The updates owed (a whole number of them; the fraction carries over)."""
        state = self.state
        while state["update_debt"] >= 1.0:
            state["update_debt"] -= 1.0
            self.losses.update(_update(self.cfg, self.rb, self.rng, self.nets, state))

    def _print_progress(self, stage: int) -> None:
        state, returns, errors = self.state, self.recent_returns, self.recent_errors
        wall = max(state["wall_s"], 1e-9)
        print(
            f"step {state['step']} stage {stage} episodes {state['episodes']} "
            f"return(last 20) {np.mean(returns[-20:]) if returns else float('nan'):.2f} "
            f"|e|(last 20) {np.mean(errors[-20:]) if errors else float('nan'):.3f} m "
            f"qf_loss {self.losses['qf_loss']:.4f} actor_loss {self.losses['actor_loss']:.4f} "
            f"{state['step'] / wall:.0f} transitions/s, {state['updates'] / wall:.0f} updates/s, "
            f"learner waited {state['learner_wait_s'] / wall:.0%}",
            flush=True,
        )

    def _record_evaluation(self, request: dict, summary: dict) -> None:
        """A held-out evaluation's summary, logged; best.pt when it is the best of the last stage."""
        state, step, stage = self.state, request["step"], request["stage"]
        self.eval_csv.write({"step": step, "wall_s": round(request["wall_s"], 1), "stage": stage, **summary})
        print(f"eval step {step} stage {stage}: {json.dumps(summary)}", flush=True)
        state["last_eval"] = {"step": step, "stage": stage, **summary}
        if stage == self.last_stage and _better(summary, state["best_eval"]):
            state["best_eval"] = {"step": step, **summary}
            _save_best(self.out / "best.pt", self.meta, request["weights"], {**state, "step": step})

    def _checkpoint(self, final: bool = False) -> None:
        """The evaluations submitted before this step (all of them at the end), then checkpoint.pt (with the
        evaluations still to record), progress.json and curves.png."""
        out, state = self.out, self.state
        self._record_evaluations(math.inf if final else state["step"])
        saved = {**state, "pending_evals": [dict(r) for r in self.pending_evals]}
        _save_checkpoint(
            out / "checkpoint.pt", self.meta, self.nets, self.rb, self.cfg.checkpoint_buffer, saved, self.rng
        )
        _write_progress(out, state, self.recent_returns, self.recent_errors)
        plot_curves(out)
        if self.on_checkpoint is not None:
            self.on_checkpoint(out)


def _update(cfg: TD3Config, rb: ReplayBuffer, rng, nets: _Networks, state: dict) -> dict:
    """One TD3 gradient step on a sampled batch; the actor and targets every policy_frequency steps."""
    actor, qf1, qf2 = nets.actor, nets.qf1, nets.qf2
    actor_target, qf1_target, qf2_target = nets.actor_target, nets.qf1_target, nets.qf2_target
    q_opt, actor_opt = nets.q_optimizer, nets.actor_optimizer
    obs, act, rew, next_obs, done = rb.sample(rng, cfg.batch_size)
    with torch.no_grad():
        # target policy smoothing: clipped Gaussian noise on the target action
        noise = (torch.randn_like(act) * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
        next_act = (actor_target(next_obs) + noise).clamp(-1.0, 1.0)
        # clipped double Q: the smaller of the twin targets
        q_next = torch.min(qf1_target(next_obs, next_act), qf2_target(next_obs, next_act)).view(-1)
        target = rew + (1.0 - done) * cfg.gamma * q_next
    q1, q2 = qf1(obs, act).view(-1), qf2(obs, act).view(-1)
    qf_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
    q_opt.zero_grad()
    qf_loss.backward()
    q_opt.step()
    state["updates"] += 1
    out = {"qf_loss": qf_loss.item()}
    if state["updates"] % cfg.policy_frequency == 0:  # delayed policy updates
        actor_loss = -qf1(obs, actor(obs)).mean()
        actor_opt.zero_grad()
        actor_loss.backward()
        actor_opt.step()
        out["actor_loss"] = actor_loss.item()
        with torch.no_grad():
            # Polyak averaging, target += tau (online - target), all tensors of the three pairs at once
            torch._foreach_lerp_(nets.target_parameters, nets.online_parameters, cfg.tau)
    return out


def _fill_with_demonstrations(cfg: TD3Config, env_cfg: EnvConfig, rb: ReplayBuffer, log: _CsvLog) -> None:
    """cfg.demo_transitions transitions of the apf expert, an equal share from each planar curriculum stage,
    into the replay buffer (their episodes are logged with stage "demo-S"); they do not count as
    training steps."""
    from policies.baselines import PotentialFieldAgent

    stages = planar_stages(env_cfg.kind)  # the expert steers in the plane: no demonstrations of 3D worlds
    per_stage = cfg.demo_transitions // stages
    for stage in range(1, stages + 1):
        env = DualtrackVecEnv(dataclasses.replace(env_cfg, stage=stage), seed=cfg.seed + 104_729 * stage)
        obs, _ = env.reset(seed=cfg.seed + 104_729 * stage)
        experts = [PotentialFieldAgent(env.episode_reference(i)) for i in range(env.num_envs)]
        added, reached = 0, []
        while added < per_stage:
            actions = env.expert_actions(experts).astype(np.float32)
            next_obs, rewards, terminated, truncated, info = env.step(actions)
            rb.add(obs, actions, rewards, info["final_obs"], terminated.astype(np.float32))
            obs = next_obs
            added += env.num_envs
            for i in np.flatnonzero(terminated | truncated):
                experts[i] = PotentialFieldAgent(env.episode_reference(int(i)))
            for ep in info["episodes"]:
                reached.append(ep["reached"] and not ep["collided"])
                log.write({"step": 0, "wall_s": 0.0, **ep, "stage": f"demo-{stage}"})
        print(
            f"demonstrations: {added} transitions of stage {stage}, the expert reached {np.mean(reached):.0%} "
            f"of {len(reached)} episodes",
            flush=True,
        )


def _better(summary: dict, best: dict | None) -> bool:
    """Whether a held-out evaluation beats the best so far: success first, then fewer collisions, then return."""
    if best is None:
        return True
    key = (summary["success"], -summary["collided"], summary["return"])
    return key > (best["success"], -best["collided"], best["return"])


def _save_best(path: Path, meta: dict, actor_weights: dict, state: dict) -> None:
    """best.pt: the actor's weights of the best held-out evaluation in the run's last curriculum stage, with
    the state at that evaluation's step (load_actor reads it)."""
    tmp = path.with_suffix(".tmp")
    torch.save({"meta": meta, "actor": actor_weights, "state": dict(state)}, tmp)
    os.replace(tmp, path)


def check_init_from(path: str | Path, env_cfg: EnvConfig) -> dict:
    """The checkpoint TD3Config.init_from names, loaded, once it is known to be a training checkpoint.pt
    (with critics) of env_cfg's kind and observation layout; FileNotFoundError or ValueError otherwise."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"init_from: no checkpoint at {path}")
    try:
        ck = torch.load(path, weights_only=False)
    except Exception as exc:  # a truncated or foreign file: torch raises several kinds
        raise ValueError(f"init_from: {path} is not a readable checkpoint ({exc})") from exc
    if not isinstance(ck, dict) or "qf1" not in ck or "meta" not in ck:
        raise ValueError(f"init_from: {path} is not a training checkpoint (checkpoint.pt, with critics)")
    if ck["meta"]["kind"] != env_cfg.kind or _obs_config_from_meta(ck["meta"]) != env_cfg.observation:
        raise ValueError(f"init_from: {path} was trained for another kind or observation layout")
    return ck


def load_actor(checkpoint_path: str | Path) -> tuple[Actor, dict]:
    """The actor of a checkpoint and the checkpoint's meta (td3, env configs, kind)."""
    ck = torch.load(checkpoint_path, weights_only=False)
    meta = ck["meta"]
    obs_dim = _obs_config_from_meta(meta).obs_dim(meta["kind"])
    actor = Actor(obs_dim, 3, tuple(meta["td3"]["hidden_sizes"]))
    actor.load_state_dict(ck["actor"])
    actor.eval()
    return actor, meta


def _obs_config_from_meta(meta: dict):
    from perception.encoding import EncodingConfig
    from policies.observations import ObservationConfig

    o = dict(meta["env"]["observation"])
    o["encoding"] = EncodingConfig(**o["encoding"])
    return ObservationConfig(**o)


# ---- logs ------------------------------------------------------------------------------------------------


class _CsvLog:
    """Appends dict rows to a CSV file, writing the header once (columns of the first row)."""

    def __init__(self, path: Path):
        self.path = path
        self.fields: list[str] | None = None
        if path.exists() and path.stat().st_size > 0:
            with path.open() as f:
                self.fields = next(csv.reader(f))

    def write(self, row: dict) -> None:
        new = self.fields is None
        if new:
            self.fields = list(row)
        with self.path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)


def _write_progress(out: Path, state: dict, returns: list[float], errors: list[float]) -> None:
    summary = {
        **state,
        "transitions_per_s": state["step"] / max(state["wall_s"], 1e-9),
        "mean_return_last_50": float(np.mean(returns[-50:])) if returns else None,
        "mean_error_m_last_50": float(np.mean(errors[-50:])) if errors else None,
    }
    (out / "progress.json").write_text(json.dumps(summary, indent=2))


def plot_curves(out: Path) -> None:
    """curves.png: training returns and mean |e| per episode (smoothed), and held-out evaluations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = _read_csv(out / "episodes.csv")
    evals = _read_csv(out / "eval.csv")
    if not rows:
        return
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    step = np.array([float(r["step"]) for r in rows])
    for ax, key, label in ((axes[0], "return", "episode return"), (axes[1], "mean_error_m", "mean |e(t)| (m)")):
        y = np.array([float(r[key]) for r in rows])
        ax.plot(step, y, ".", ms=2, alpha=0.3, label="episodes")
        k = max(1, len(y) // 50)
        ax.plot(step, np.convolve(y, np.ones(k) / k, mode="same"), label=f"mean of {k}")
        if evals:
            ax.plot([float(r["step"]) for r in evals], [float(r[key]) for r in evals], "o-", label="held-out eval")
        ax.set_xlabel("transitions")
        ax.set_ylabel(label)
        if key == "mean_error_m":
            ax.set_yscale("log")  # from metres while learning to centimetres once it tracks
        ax.legend()
    if evals:
        axes[2].plot([float(r["step"]) for r in evals], [float(r["success"]) for r in evals], "o-", label="success")
        axes[2].plot(
            [float(r["step"]) for r in evals], [float(r["following_fraction"]) for r in evals], "s-", label="following"
        )
        axes[2].set_ylim(-0.05, 1.05)
        axes[2].set_xlabel("transitions")
        axes[2].legend()
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=100)
    plt.close(fig)


def _read_csv(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as f:
        return list(csv.DictReader(f))


class _Bar:
    """A rich progress bar on a terminal; nothing when stdout is not one (nohup logs get progress lines)."""

    def __init__(self, total: int, done: int, enabled: bool):
        self._progress = None
        if enabled and sys.stdout.isatty():
            from rich.progress import Progress

            self._progress = Progress()
            self._progress.start()
            self._task = self._progress.add_task("training", total=total, completed=done)

    def update(self, done: int) -> None:
        if self._progress is not None:
            self._progress.update(self._task, completed=done)

    def close(self) -> None:
        if self._progress is not None:
            self._progress.stop()


__all__ = ["Actor", "QNetwork", "ReplayBuffer", "TD3Config", "load_actor", "plot_curves", "train"]
