"""Experience for TD3, collected beside the learner: the environments and an actor copy in one worker.

Training has two costs of a similar kind on this 2-core machine: stepping the vehicles (and, for cva and
single, casting the LiDAR and running the flight perception) and the gradient updates. Done one after the
other they add up; here they overlap, in lockstep rounds (`td3.train`):

    round r:  the learner sends the actor's weights w_r    -> the collector steps every vehicle `n_steps`
              times with w_r plus exploration noise (batch B_r)
              meanwhile the learner makes the updates owed for B_0 .. B_(r-1)
              the learner receives B_r and adds it to the replay buffer; w_(r+1) is its actor now

The collector acts with weights one round old (off-policy TD3 does not mind), and the run does not depend
on which of the two finishes first: `InlineCollector` (the same work in the learner's process, one after
the other) and `ProcessCollector` (a worker process, the two at once) give bit-identical runs on the same
machine (tests/test_policies.py). Held-out evaluations run in a second worker of the same kind (td3's
evaluator), so that they never hold the rounds up.

The collector's random numbers (uniform actions before learning starts, the exploration noise) are its own,
drawn from (seed, the step of its last reset): the learner's generator samples batches only.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from policies.training.envs import DualtrackVecEnv, EnvConfig, evaluate
from policies.training.networks import Actor

RESET_SEED_STRIDE = 7919  # environments reset at step S are seeded seed + 7919 S (as every run so far)


@dataclass(frozen=True)
class CollectorSpec:
    """What a collector needs to start: the environment, the actor's shape, and the exploration."""

    env: EnvConfig
    seed: int
    hidden_sizes: tuple[int, ...]
    exploration_noise: float
    random_until: int  # uniform random actions while the step count is below this (learning_starts; 0 if fine-tuned)
    eval_episodes: int
    eval_seed: int


@dataclass
class Batch:
    """The transitions of one round, in the order collected (vehicles within a step, then steps), and the
    episodes that ended in it (each with "step": the transition count when it ended)."""

    obs: np.ndarray
    act: np.ndarray
    rew: np.ndarray
    next_obs: np.ndarray
    done: np.ndarray
    episodes: list[dict]

    def __len__(self) -> int:
        return len(self.rew)


class CollectorWorker:
    """The environments and an actor copy (one torch thread); `run(request)` for each of

    ("reset", step, stage): new episodes on every vehicle, and the exploration generator, from the step;
    ("collect", weights, start_step, n_steps, stage): a `Batch` of n_steps steps of every vehicle;
    ("evaluate", weights, stage): the held-out evaluation summary (policies.training.envs.evaluate).
    """

    def __init__(self, spec: CollectorSpec):
        if multiprocessing.parent_process() is not None:  # a worker process: one thread; inline, the learner's
            torch.set_num_threads(1)
            _one_open3d_thread()
        self.spec = spec
        obs_dim = spec.env.observation.obs_dim(spec.env.kind)
        with torch.random.fork_rng(devices=[]):  # its initial weights are never used: leave torch's RNG as it was
            self.actor = Actor(obs_dim, 3, tuple(spec.hidden_sizes))
        self.actor.eval()
        self.env = DualtrackVecEnv(spec.env, seed=spec.seed)
        self.obs: np.ndarray | None = None
        self.rng: np.random.Generator | None = None

    def run(self, request: tuple) -> Any:
        kind, *args = request
        if kind == "reset":
            return self._reset(*args)
        if kind == "collect":
            return self._collect(*args)
        if kind == "evaluate":
            return self._evaluate(*args)
        raise ValueError(f"unknown collector request {kind!r}")

    def _reset(self, step: int, stage: int) -> None:
        spec = self.spec
        self.env.set_stage(stage)
        self.obs, _ = self.env.reset(seed=spec.seed + RESET_SEED_STRIDE * step)
        self.rng = np.random.default_rng([spec.seed, RESET_SEED_STRIDE, step])

    def _act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.actor(torch.from_numpy(np.asarray(obs, np.float32))).numpy()

    def _collect(self, weights: dict | None, start_step: int, n_steps: int, stage: int) -> Batch:
        spec, env = self.spec, self.env
        if weights is not None:
            self.actor.load_state_dict(weights)
        if stage != env.stage:
            env.set_stage(stage)
        n = env.num_envs
        obs = np.empty((n_steps * n, env.obs_dim), np.float32)
        next_obs = np.empty_like(obs)
        act = np.empty((n_steps * n, 3), np.float32)
        rew = np.empty(n_steps * n, np.float32)
        done = np.empty(n_steps * n, np.float32)
        episodes: list[dict] = []
        step = start_step
        for k in range(n_steps):
            if step < spec.random_until:
                actions = self.rng.uniform(-1.0, 1.0, (n, 3)).astype(np.float32)
            else:
                actions = self._act(self.obs)
                actions = np.clip(actions + self.rng.normal(0.0, spec.exploration_noise, actions.shape), -1.0, 1.0)
                actions = actions.astype(np.float32)
            nxt, rewards, terminated, _, info = env.step(actions)
            rows = slice(k * n, (k + 1) * n)
            # the real next observation of an episode that ended is final_obs; only termination cuts the bootstrap
            obs[rows], act[rows], rew[rows], next_obs[rows] = self.obs, actions, rewards, info["final_obs"]
            done[rows] = terminated.astype(np.float32)
            self.obs = nxt
            step += n
            episodes.extend({"step": step, **ep} for ep in info["episodes"])
        return Batch(obs, act, rew, next_obs, done, episodes)

    def _evaluate(self, weights: dict, stage: int) -> dict:
        spec = self.spec
        self.actor.load_state_dict(weights)
        eval_env = dataclasses.replace(spec.env, stage=stage)
        summary, _ = evaluate(self._act, eval_env, spec.eval_episodes, spec.eval_seed, stage)
        return summary


def _one_open3d_thread() -> None:
    """The LiDAR's ray casting on one thread: the learner has a core of its own."""
    from sitl.world import use_one_thread

    use_one_thread()


class InlineCollector:
    """The collector's work in the learner's own process, at once when submitted (the reference for
    `ProcessCollector`, and what a one-core machine or a debugger wants)."""

    def __init__(self, spec: CollectorSpec):
        self._worker = CollectorWorker(spec)
        self._done: list[Any] = []

    def submit(self, request: tuple) -> None:
        self._done.append(self._worker.run(request))

    def take(self) -> Any:
        """The result of the oldest request not yet taken."""
        return self._done.pop(0)

    def close(self) -> None:
        self._done.clear()


class ProcessCollector:
    """The collector in a worker process (sitl.harness.parallel.ProcessPool with one worker: requests run
    in the order submitted, and a worker that dies or raises is a WorkerError here)."""

    def __init__(self, spec: CollectorSpec):
        from sitl.harness.parallel import ProcessPool

        self._pool = ProcessPool(1, CollectorWorker, spec)
        self._pending = 0

    def submit(self, request: tuple) -> None:
        self._pending += self._pool.submit([request])

    def take(self) -> Any:
        if self._pending < 1:
            raise RuntimeError("take(): no request pending")
        self._pending -= 1
        _, value = next(iter(self._pool.results(1)))
        return value

    def close(self) -> None:
        self._pool.close(terminate=True)


def make_collector(kind: str, spec: CollectorSpec):
    """ "inline" or "process" (TD3Config.collector)."""
    if kind == "inline":
        return InlineCollector(spec)
    if kind == "process":
        return ProcessCollector(spec)
    raise ValueError(f"collector must be 'inline' or 'process', got {kind!r}")


def actor_weights(actor: torch.nn.Module) -> dict:
    """A copy of the actor's weights to send to the collector (the learner goes on changing its own)."""
    return {k: v.detach().clone() for k, v in actor.state_dict().items()}


__all__ = ["Batch", "CollectorSpec", "CollectorWorker", "InlineCollector", "ProcessCollector", "make_collector"]
