"""Benchmark (not a test): how much faster than real time `sitl.harness.episode.fly` flies a mission in one process.

    .venv/bin/python tests/benchmarks/bench_episode.py [--mission missions/five_obstacles.yaml] [--repeats 3]
        [--fdm simple|jsbsim]

Flies the mission with the `simple` vehicle model (0.01 s steps; `--fdm jsbsim`: 0.004 s), 25 Hz control
and the paper's 21,600-ray LiDAR at the mission's rate, with two agents:
- `brain`: the real decision core (`policies.brain.Brain`: perception, heuristic, switch with look-ahead)
  on real ONNX policies, analytic stand-ins exported through `policies.training.export.export_actor` (a pi_trt
  that accelerates towards q(t + 0.2 s); a pi_cva that heads for the rejoin point, pushed away from and
  slid around near obstacles), until trained models are ready;
- `oracle`: `sitl.harness.episode.ReferenceFollower`, a pure-python velocity controller (the runner's own cost).

Each is flown `--repeats` times (seeds 0, 1, ...); the table gives the simulated seconds (spawn to end,
climb included) per wall-clock second, the control steps per wall second, and the decision time per
step. One process; onnxruntime runs single-threaded (policies.runtime); for a one-core number run it
under `taskset -c 0`. Prints the machine and a markdown table (docs/BENCHMARKS.md holds the results).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))  # runnable as a plain script from anywhere
os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before numpy / Open3D load

import numpy as np  # noqa: E402
import torch  # noqa: E402

from flight.mission import load_mission  # noqa: E402
from policies.brain import Brain, BrainConfig  # noqa: E402
from policies.observations import ObservationConfig  # noqa: E402
from policies.reference import Reference  # noqa: E402
from policies.runtime import PolicyModel  # noqa: E402
from policies.training.export import export_actor  # noqa: E402
from sitl.harness.episode import EpisodeResult, ReferenceFollower, fly  # noqa: E402
from sitl.world import World  # noqa: E402


class TrackAhead(torch.nn.Module):
    """Stand-in pi_trt: accelerate towards q(t + 0.2 s), damped by the velocity."""

    def forward(self, obs):
        return torch.tanh(-6.0 * obs[:, 3:6] - 2.0 * obs[:, 18:21])


class Avoid(torch.nn.Module):
    """Stand-in pi_cva: head for the rejoin point, pushed away from and slid around the near cells of
    the range image's middle row (the vehicle's altitude), damped by the velocity."""

    def __init__(self):
        super().__init__()
        n = 36
        azimuth = -math.pi + (torch.arange(n, dtype=torch.float32) + 0.5) * (2.0 * math.pi / n)
        self.register_buffer("away", -torch.stack([azimuth.cos(), azimuth.sin(), torch.zeros(n)], dim=1))

    def forward(self, obs):
        closeness = (1.0 - obs[:, 2 * 36 : 3 * 36]).clamp(min=0.0)  # 1 - range / 4 m
        push = (closeness**2) @ self.away
        slide = torch.stack([-push[:, 1], push[:, 0], push[:, 2] * 0.0], dim=1)  # push turned 90 deg
        wanted = 0.3 * (-3.0 * obs[:, 180:183]) + 2.0 * push + 2.0 * slide  # m/s
        return torch.tanh(2.0 * (wanted - 1.5 * obs[:, 183:186]))


def stand_in_policies(folder: Path, config: ObservationConfig) -> tuple[PolicyModel, PolicyModel]:
    trt = export_actor(TrackAhead(), folder / "trt.onnx", "trt", config, {"bench": "analytic stand-in"})
    cva = export_actor(Avoid(), folder / "cva.onnx", "cva", config, {"bench": "analytic stand-in"})
    return PolicyModel.load(trt, "trt", config), PolicyModel.load(cva, "cva", config)


def summary(name: str, results: list[EpisodeResult]) -> str:
    sim_s = sum(r.flight_time_s for r in results)
    wall_s = sum(r.wall_s for r in results)
    steps = sum(len(r.step_times_s) for r in results)
    step_ms = np.concatenate([r.step_ms for r in results])
    ends = ", ".join(sorted({r.end_reason for r in results}))
    m = results[0].metrics
    return (
        f"| {name} | {len(results)} | {sim_s / len(results):.1f} | {wall_s / len(results):.2f} | "
        f"{sim_s / wall_s:.1f} | {steps / wall_s:.0f} | {np.percentile(step_ms, 50):.2f} | "
        f"{np.percentile(step_ms, 99):.2f} | {ends} | {m.T_exec_s:.1f} | {m.switches} |"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mission", default=str(REPO / "missions" / "five_obstacles.yaml"))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--fdm", choices=("simple", "jsbsim"), default="simple")
    args = parser.parse_args(argv)

    import open3d as o3d

    mission = load_mission(args.mission)
    reference = Reference.from_mission(mission)
    world = World.from_mission(mission)
    config = ObservationConfig()
    with tempfile.TemporaryDirectory() as tmp:
        trt, cva = stand_in_policies(Path(tmp), config)
        brain = Brain(reference, trt, cva, BrainConfig(max_speed_mps=mission.vehicle.max_speed_mps))
        oracle = ReferenceFollower(reference)
        fly(mission, oracle, seed=0, world=world)  # warm-up: imports, first calls
        rows = []
        for name, agent in (("brain (stand-in ONNX)", brain), ("oracle", oracle)):
            results = [fly(mission, agent, args.fdm, seed=s, world=world) for s in range(args.repeats)]
            rows.append(summary(name, results))

    print(f"machine: {platform.platform()}, {platform.machine()}, os.cpu_count() = {os.cpu_count()}")
    print(f"python {platform.python_version()}, numpy {np.__version__}, open3d {o3d.__version__}")
    print(
        f"mission: {mission.name} ({reference.length_m:.1f} m reference, {len(mission.obstacles)} obstacles), "
        f"fdm {args.fdm}, control 25 Hz, LiDAR {mission.sensor.rate_hz:g} Hz x 21,600 rays"
    )
    print()
    print(
        "| agent | runs | sim s / run | wall s / run | sim s per wall s | control steps per wall s | "
        "step ms p50 | step ms p99 | end | T_exec s (seed 0) | switches (seed 0) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for row in rows:
        print(row)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
