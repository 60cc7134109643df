"""Adversarial agents for the soak of the safety envelope (tests/benchmarks/envelope_soak.py).

Each replaces the policies with commands chosen to break the brake guard, and sends them through the
guard exactly as `Brain.step` sends a policy's: the same refusals and perception
(`policies.brain.refuse_or_perceive`), the clamp to the speed limit, then `policies.brain.apply_guard`
with the agent's own GuardMemory (its memory, its tracker of moving clusters, its slide).

- "push": full speed at the nearest point of the cloud (within 4 m), re-aimed at every step; with
  nothing in range, full speed along a random horizontal heading, held for 1 s.
- "random": a new command every 0.2-2 s (uniform): a quarter of them along a random horizontal heading,
  the others aimed at a random point of the cloud within 3 m (a random heading when there is none);
  speed uniform in 0.5-1.5 m/s, a vertical part
  uniform in +-0.3 m/s.

Seeded (`seed`): the same mission, agent and seed fly the same, bit for bit, as a policy agent does.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from policies.brain import (
    BrainConfig,
    Decision,
    Observation,
    StepTimings,
    apply_guard,
    clip_norm,
    new_guard_memory,
    refuse_or_perceive,
    warm_up,
)
from sitl.harness.episode import fly
from sitl.harness.generate import generate_mission
from sitl.world import World

ADVERSARIES = ("push", "random")


class AdversaryAgent:
    """An agent whose commands try to hit the obstacles; the guard (config.guard; None: no guard, the
    soak's control) bounds them as it bounds a policy's."""

    def __init__(self, mode: str, config: BrainConfig | None = None, seed: int = 0):
        if mode not in ADVERSARIES:
            raise ValueError(f"unknown adversary {mode!r}; expected one of {', '.join(ADVERSARIES)}")
        self.mode = mode
        self.name = mode
        self.config = config or BrainConfig()
        self.seed = seed
        warm_up()
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._memory = new_guard_memory(self.config)
        self._wanted = np.zeros(3)
        self._until_s = -math.inf
        self.guarded_steps = 0
        self.steps = 0

    def step(self, obs: Observation) -> Decision:
        cfg = self.config
        reason, age_s, level = refuse_or_perceive(obs, cfg)
        if level is None:
            return Decision.hold(reason, cfg.yaw_rad, 0.0, age_s)
        points = np.asarray(level.points, dtype=float)
        points = points[np.all(np.isfinite(points), axis=1)]
        ranges = np.linalg.norm(points, axis=1) if points.shape[0] else np.zeros(0)
        speed = cfg.max_speed_mps
        if self.mode == "push":
            if points.shape[0] and float(ranges.min()) < 4.0:
                target = points[int(np.argmin(ranges))]
                wanted = speed * target / max(float(np.linalg.norm(target)), 1e-6)
            else:
                if obs.t_s >= self._until_s:
                    self._wanted, self._until_s = self._heading(speed), obs.t_s + 1.0
                wanted = self._wanted
        else:
            if obs.t_s >= self._until_s:
                near = points[ranges < 3.0] if points.shape[0] else points
                speed = float(self._rng.uniform(0.5, cfg.max_speed_mps))
                if near.shape[0] and self._rng.random() < 0.75:
                    target = near[int(self._rng.integers(near.shape[0]))]
                    wanted = speed * target / max(float(np.linalg.norm(target)), 1e-6)
                else:
                    wanted = self._heading(speed)
                wanted[2] += float(self._rng.uniform(-0.3, 0.3))
                self._wanted, self._until_s = wanted, obs.t_s + float(self._rng.uniform(0.2, 2.0))
            wanted = self._wanted
        command = clip_norm(np.asarray(wanted, dtype=float), cfg.max_speed_mps)
        velocity = np.asarray(obs.velocity_ned, dtype=float)
        command, guarded = apply_guard(self._memory, obs, command, velocity, level.points, cfg.max_speed_mps)
        self.steps += 1
        self.guarded_steps += int(guarded)
        return Decision.commanded(
            command.copy(),
            cfg.yaw_rad,
            self.name,
            timings=StepTimings(),
            dropped_points=level.dropped_nonfinite,
            cloud_age_s=age_s,
            guarded=guarded,
        )

    def _heading(self, speed: float) -> np.ndarray:
        angle = float(self._rng.uniform(0.0, 2.0 * math.pi))
        return np.array([speed * math.cos(angle), speed * math.sin(angle), 0.0])


def soak(kind: str, seeds, fdm: str, agents: list[str], duration_s: float, guard: bool, log=print) -> list[tuple]:
    """The soak of tests/benchmarks/envelope_soak.py: each generated world `KIND,seed=S` (S in seeds; kind
    a generator spec without its seed) flown by each adversary for duration_s after the climb on the
    `fdm` vehicle, with the shipped guard (guard False: none). [(world, agent, collided, smallest
    clearance m, share of steps guarded), ...]; log gets a line per collision."""
    config = BrainConfig() if guard else dataclasses.replace(BrainConfig(), guard=None)
    rows = []
    for seed in seeds:
        mission = generate_mission(f"{kind},seed={seed}" if ":" in kind else f"{kind}:seed={seed}")
        mission = mission.model_copy(update={"timeout_s": duration_s})
        world = World.from_mission(mission)
        for name in agents:
            agent = AdversaryAgent(name, config, seed=seed)
            result = fly(mission, agent, fdm=fdm, seed=seed, world=world)
            m = result.metrics
            share = agent.guarded_steps / max(agent.steps, 1)
            rows.append((mission.name, name, bool(m.collided), float(m.min_clearance_m), share))
            if m.collided:
                log(
                    f"COLLISION {mission.name} {name}: min clearance {m.min_clearance_m:.3f} m "
                    f"at t = {result.end_time_s:.1f} s"
                )
    return rows
