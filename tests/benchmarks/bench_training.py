"""Benchmark of training throughput: environment transitions per second of each kind and stage (random
actions, 4 vehicles, the flight LiDAR and perception for cva and single), and one TD3 update per
second for each shipped network size, on one core, with the update's FLOP rate (counted from the layer
shapes) beside the rate torch's matrix products reach alone on the same shapes. Not a test:

    OMP_NUM_THREADS=1 .venv/bin/python tests/benchmarks/bench_training.py [--loop]

--loop: the training loop itself, from the shipped configurations (policies/configs/trt.yaml, cva.yaml: their
networks, batch, updates per transition and randomisation; cva in its last stage, the 3D one), with the
collector in the learner's process (inline: one after the other) and in its own (process: both cores),
LOOP_TRANSITIONS transitions after LOOP_WARMUP of random actions: transitions/s, updates/s, the share of
the learner's time spent waiting for the collector, and what the configuration's total_timesteps would take
at that rate.

A training run's own throughput (environment steps, updates, evaluations and checkpoints together) is
in its progress.json and its model card.
"""

from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from policies.training.envs import DualtrackVecEnv, EnvConfig  # noqa: E402
from policies.training.td3 import Actor, QNetwork  # noqa: E402


def env_rate(kind: str, stage: int, steps: int) -> float:
    env = DualtrackVecEnv(EnvConfig(kind=kind, num_envs=4, stage=stage), seed=1)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    for _ in range(steps):
        env.step(np.clip(rng.normal(0, 0.3, (4, 3)), -1, 1))
    return 4 * steps / (time.perf_counter() - t)


def update_rate(obs_dim: int, hidden: tuple[int, ...], updates: int = 200, batch: int = 256) -> float:
    """Critic + (every other step) actor updates per second, as policies/training/td3.py makes them."""
    actor, q1, q2 = Actor(obs_dim, 3, hidden), QNetwork(obs_dim, 3, hidden), QNetwork(obs_dim, 3, hidden)
    q_opt = torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=3e-4)
    a_opt = torch.optim.Adam(actor.parameters(), lr=3e-4)
    obs, act = torch.randn(batch, obs_dim), torch.rand(batch, 3) * 2 - 1
    reward = torch.randn(batch, 1)
    t = time.perf_counter()
    for k in range(updates):
        with torch.no_grad():
            nxt = actor(obs)
            target_q = torch.min(q1(obs, nxt), q2(obs, nxt))
            y = reward + 0.98 * target_q
        loss = ((q1(obs, act) - y) ** 2).mean() + ((q2(obs, act) - y) ** 2).mean()
        q_opt.zero_grad()
        loss.backward()
        q_opt.step()
        if k % 2 == 0:
            a_loss = -q1(obs, actor(obs)).mean()
            a_opt.zero_grad()
            a_loss.backward()
            a_opt.step()
    return updates / (time.perf_counter() - t)


def mlp_flops(sizes: list[int]) -> int:
    """Multiply-adds x 2 of one forward pass of an MLP with these layer sizes, per sample."""
    return sum(2 * a * b for a, b in zip(sizes, sizes[1:], strict=False))


def update_flops(obs_dim: int, hidden: tuple[int, ...], batch: int = 256) -> float:
    """FLOPs of one update as update_rate makes it, counted from the shapes (a backward pass is twice its
    forward): the critic step (the target's actor and two critics forward, then the two critics forward
    and backward: A + 8Q per sample) and, every other update, the actor step (actor and critic forward,
    both backward: 3A + 3Q), so batch x (2.5 A + 9.5 Q) on average."""
    a = mlp_flops([obs_dim, *hidden, 3])
    q = mlp_flops([obs_dim + 3, *hidden, 1])
    return batch * (2.5 * a + 9.5 * q)


def matmul_rate(obs_dim: int, hidden: tuple[int, ...], batch: int = 256, repeats: int = 300) -> float:
    """GFLOP/s of torch's matrix products alone, for the critic's layer shapes at this batch (one thread)."""
    sizes = [obs_dim + 3, *hidden, 1]
    mats = [(torch.randn(batch, a), torch.randn(a, b)) for a, b in zip(sizes, sizes[1:], strict=False)]
    flops = sum(2 * batch * x.shape[1] * w.shape[1] for x, w in mats)
    for x, w in mats:
        x @ w
    t = time.perf_counter()
    for _ in range(repeats):
        for x, w in mats:
            x @ w
    return flops * repeats / (time.perf_counter() - t) / 1e9


LOOP_WARMUP = 2000
LOOP_TRANSITIONS = {"trt": 40_000, "cva": 12_000}


def loop_rate(kind: str, collector: str) -> dict:
    """One short training run of the shipped configuration (see the module docstring): its progress.json."""
    import dataclasses
    import tempfile

    from policies.training.config import load_train_config
    from policies.training.td3 import train

    td3, env = load_train_config(REPO / "policies" / "configs" / f"{kind}.yaml", kind)
    planned_total = td3.total_timesteps
    total = LOOP_WARMUP + LOOP_TRANSITIONS[kind]
    td3 = dataclasses.replace(
        td3, total_timesteps=total, learning_starts=LOOP_WARMUP, demo_transitions=0, collector=collector,
        eval_every=10 * total, checkpoint_every=10 * total, log_every=10 * total, eval_episodes=4,
        stage_starts=(0,) * len(td3.stage_starts),
    )  # fmt: skip
    with tempfile.TemporaryDirectory() as out:
        summary = train(td3, env, out, progress=False)
    return {**summary, "planned_total": planned_total}


def loop_table() -> None:
    print(
        "\n| configuration | collector | transitions/s | updates/s | learner waiting | its total_timesteps at this rate"
        " |"
        "\n| --- | --- | ---: | ---: | ---: | ---: |"
    )
    for kind in ("trt", "cva"):
        for collector in ("inline", "process"):
            s = loop_rate(kind, collector)
            rate = s["step"] / s["wall_s"]
            print(
                f"| {kind}.yaml | {collector} | {rate:.0f} | {s['updates'] / s['wall_s']:.0f} | "
                f"{s.get('learner_wait_s', 0.0) / s['wall_s']:.0%} | {s['planned_total'] / rate / 60:.0f} min |",
                flush=True,
            )


def main() -> None:
    torch.set_num_threads(1)
    if "--loop" in sys.argv[1:]:
        print(f"Machine: {platform.platform()}, {platform.machine()}, os.cpu_count() = {os.cpu_count()}")
        loop_table()
        return
    print(f"Machine: {platform.platform()}, {platform.machine()}, os.cpu_count() = {os.cpu_count()}, one thread\n")
    print("| environment | transitions/s (4 vehicles, random actions) |\n| --- | ---: |")
    for kind, stage, steps in [("trt", 1, 600), ("trt", 2, 600), ("cva", 1, 150), ("cva", 3, 150), ("single", 2, 150)]:
        print(f"| {kind} stage {stage} | {env_rate(kind, stage, steps):.0f} |")
    print(
        "\n| network | TD3 updates/s (batch 256) | MFLOP per update | the update's GFLOP/s | the same shapes' "
        "matrix products alone, GFLOP/s |\n| --- | ---: | ---: | ---: | ---: |"
    )
    for name, obs_dim, hidden in [
        ("trt 24 -> 128 x 128", 24, (128, 128)),
        ("cva 189 -> 128 x 128", 189, (128, 128)),
        ("cva 189 -> 256 x 256", 189, (256, 256)),
        ("single 204 -> 256 x 256", 204, (256, 256)),
    ]:
        rate, flops = update_rate(obs_dim, hidden), update_flops(obs_dim, hidden)
        print(
            f"| {name} | {rate:.0f} | {flops / 1e6:.0f} | {rate * flops / 1e9:.1f} | "
            f"{matmul_rate(obs_dim, hidden):.1f} |"
        )


if __name__ == "__main__":
    main()
