"""Benchmark of `Brain.step`, from a raw 21,600-ray LiDAR scan to a velocity setpoint: p50 and p99 per
step, split into perception, the switch (its look-ahead rollout included) and the policy.

The policies are the shipped ONNX files (policies/models/trt.onnx, cva.onnx), or with --random actors
of the shipped architecture (trt 128 x 128, cva 256 x 256) with random weights; both run on onnxruntime
with one thread, as in flight. A last row times the look-ahead rollout alone (pi_trt w times, the
velocity response, S_col of all w states), the most a step can add to perception and a policy when
pi_cva holds control.

Those steps are a stress test: the scans are taken at fixed points along the reference, and the vehicle's
state does not follow the commands, so pi_cva holds control in about a third of them and the look-ahead
runs in most of those. `--worlds N` measures the steps of real flights instead: the dual agent flies the
first N of the generated worlds of `sitl.harness.evaluate_worlds` (seeds 1000 on, the `simple` model, in
this process), and the timings of all their steps are pooled. `--full` adds clouds in which all 21,600
rays return: the synthetic worst case for perception (every point in its own voxel) and real scans of
a closed room. Not a test:

    .venv/bin/python tests/benchmarks/bench_brain.py [--steps 1000] [--random] [--worlds 0] [--full]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from flight.mission import load_mission  # noqa: E402
from policies.brain import Brain, BrainConfig, Observation  # noqa: E402
from policies.observations import ObservationConfig  # noqa: E402
from policies.reference import Reference  # noqa: E402
from policies.runtime import PolicyModel  # noqa: E402
from policies.training.export import export_actor  # noqa: E402
from policies.training.td3 import Actor  # noqa: E402
from sitl.lidar import LidarConfig, LidarSimulator  # noqa: E402
from sitl.world import World  # noqa: E402


def shipped(config: ObservationConfig):
    folder = REPO / "policies" / "models"
    return [PolicyModel.load(folder / f"{kind}.onnx", kind, config) for kind in ("trt", "cva")]


def policies(folder: Path, config: ObservationConfig):
    torch.manual_seed(0)
    out = []
    for kind, hidden in (("trt", (128, 128)), ("cva", (256, 256))):
        actor = Actor(config.obs_dim(kind), 3, hidden)
        out.append(PolicyModel.load(export_actor(actor, folder / f"{kind}.onnx", kind, config, {}), kind, config))
    return out


def run(brain: Brain, scans, positions, steps: int) -> dict[str, np.ndarray]:
    parts = {"perception": [], "switch": [], "policy": [], "total": []}
    acting = []
    for k in range(steps):
        i, t = k % len(scans), k * 0.04
        cloud = dataclasses.replace(scans[i], capture_time_s=t - 0.05)  # 50 ms old, as in flight
        level = np.array([1.0, 0.0, 0.0, 0.0])
        d = brain.step(Observation(t, t, positions[i], np.array([0.8, 0.2, 0.0]), level, cloud))
        assert d.acting != "hold", d.reason
        acting.append(d.acting)
        for name, value in (
            ("perception", d.timings.perception_ms),
            ("switch", d.timings.switch_ms),
            ("policy", d.timings.policy_ms),
            ("total", d.timings.total_ms),
        ):
            parts[name].append(value)
    out = {k: np.percentile(v[20:], [50, 99]) for k, v in parts.items()}
    out["cva_share"] = np.array([np.mean([a == "cva" for a in acting])] * 2)
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--random", action="store_true", help="random-weight actors instead of the shipped files")
    parser.add_argument("--worlds", type=int, default=0, help="also pool the steps of N flown generated worlds")
    parser.add_argument(
        "--full", action="store_true", help="also time clouds in which all 21,600 rays return (synthetic, closed room)"
    )
    args = parser.parse_args()
    mission = load_mission(REPO / "missions" / "random_obstacles.yaml")
    world = World.from_mission(mission)
    lidar = LidarSimulator(world, LidarConfig())
    reference = Reference.from_mission(mission)
    # Scans along the reference: open stretches (pi_trt) and stretches next to obstacles (pi_cva, look-ahead).
    positions = [reference.position(t) for t in np.linspace(0.0, reference.duration_s, 60)]
    positions = [p for p in positions if world.clearance(p) > 0.3]
    scans = [lidar.scan(p, np.array([1.0, 0.0, 0.0, 0.0]), k * 0.04, k) for k, p in enumerate(positions)]
    config = ObservationConfig()
    with tempfile.TemporaryDirectory() as folder:
        trt, cva = policies(Path(folder), config) if args.random else shipped(config)
        rows = [
            (
                f"look-ahead switch (w = {BrainConfig().lookahead_w})",
                run(Brain(reference, trt, cva, BrainConfig()), scans, positions, args.steps),
            ),
            (
                "naive switch",
                run(Brain(reference, trt, cva, BrainConfig(naive_switch=True)), scans, positions, args.steps),
            ),
        ]
        lookahead_ms = lookahead_alone(Brain(reference, trt, cva, BrainConfig()), scans, positions, args.steps)
    points = int(np.mean([len(s.points_sensor) for s in scans]))
    print(
        f"Machine: {platform.platform()}, {platform.machine()}, os.cpu_count() = {os.cpu_count()}, "
        f"Python {platform.python_version()}; {len(scans)} scans of missions/random_obstacles.yaml along its "
        f"reference, {points} points each on average (21,600 rays), {args.steps} steps\n"
    )
    print(
        "| switch | total p50 ms | total p99 ms | perception p50 / p99 | switch p50 / p99 | policy p50 / p99 "
        "| pi_cva share |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, r in rows:
        print(
            f"| {name} | {r['total'][0]:.2f} | {r['total'][1]:.2f} | {r['perception'][0]:.2f} / "
            f"{r['perception'][1]:.2f} | {r['switch'][0]:.2f} / {r['switch'][1]:.2f} | {r['policy'][0]:.3f} / "
            f"{r['policy'][1]:.3f} | {r['cva_share'][0]:.0%} |"
        )
    w = BrainConfig().lookahead_w
    print(f"\nLook-ahead rollout alone (w = {w}): p50 {lookahead_ms[0]:.2f} ms, p99 {lookahead_ms[1]:.2f} ms")
    if args.full:
        full(reference, lidar, trt, cva, args.steps)
    if args.worlds > 0:
        flown(args.worlds)


def full(reference: Reference, lidar: LidarSimulator, trt, cva, steps: int) -> None:
    """Clouds in which all 21,600 rays return, naive switch: the synthetic worst case for perception
    (every point at a random range in 0.5-3.9 m, so that nearly every point is in a voxel of its own and
    the voxel filter barely thins the cloud), then real scans of a closed room (`room_mission`)."""
    from perception.cloud import Cloud
    from perception.level import preprocess

    rng = np.random.default_rng(0)
    directions = lidar.directions_sensor
    brain = Brain(reference, trt, cva, BrainConfig(naive_switch=True))
    perception, total = [], []
    for k in range(steps):
        t = k * 0.04
        points = (directions * rng.uniform(0.5, 3.9, len(directions))[:, None]).astype(np.float32)
        cloud = Cloud(points_sensor=points, capture_time_s=t - 0.05, scan_id=k, mount=lidar.mount)
        d = brain.step(
            Observation(t, t, reference.position(t), np.array([0.8, 0.2, 0.0]), np.array([1.0, 0, 0, 0]), cloud)
        )
        perception.append(d.timings.perception_ms)
        total.append(d.timings.total_ms)
    (p50, p99), (t50, t99) = np.percentile(perception[20:], [50, 99]), np.percentile(total[20:], [50, 99])
    print(
        f"\nAll {len(directions)} rays returning, synthetic worst case (random ranges, every point in its own "
        f"voxel or nearly), naive switch: perception p50 {p50:.2f} / p99 {p99:.2f} ms, total p50 {t50:.2f} / p99 "
        f"{t99:.2f} ms"
    )

    # Real scans from inside a closed room, the vehicle crossing it near the centre: every ray hits a wall,
    # the floor, the ceiling or a pillar within range, and the voxel filter merges neighbouring returns.
    room = room_mission()
    room_lidar = LidarSimulator(World.from_mission(room), LidarConfig())
    room_reference = Reference.from_mission(room)
    level = np.array([1.0, 0.0, 0.0, 0.0])
    positions = [room_reference.position(t) for t in np.linspace(0.0, room_reference.duration_s, 60)]
    scans = [room_lidar.scan(p, level, k * 0.04, k) for k, p in enumerate(positions)]
    assert all(len(s.points_sensor) == room_lidar.config.n_rays for s in scans), "a ray of the room missed"
    voxels = np.mean([len(preprocess(s, level, np.zeros(3), s.capture_time_s).points) for s in scans])
    r = run(Brain(room_reference, trt, cva, BrainConfig(naive_switch=True)), scans, positions, steps)
    size = " x ".join(f"{x:g}" for x in ROOM_SIZE_M)
    print(
        f"All {room_lidar.config.n_rays} rays returning, real scans of a closed {size} m room ({len(scans)} "
        f"positions near its centre, {voxels:.0f} voxels on average), naive switch: perception p50 "
        f"{r['perception'][0]:.2f} / p99 {r['perception'][1]:.2f} ms, total p50 {r['total'][0]:.2f} / p99 "
        f"{r['total'][1]:.2f} ms, pi_cva in {r['cva_share'][0]:.0%} of the steps"
    )


# The closed room of `room_mission`, metres (north, east, height), and the vehicle's height in it.
ROOM_SIZE_M = (5.0, 5.0, 2.5)
ROOM_ALTITUDE_M = 1.25


def room_mission():
    """A mission inside a closed room centred on the origin (NED), ROOM_SIZE_M: the ground as its floor,
    four walls and a ceiling 0.2 m thick, a 0.7 m square column in each corner (they keep the corners
    within the LiDAR's 4 m from anywhere near the centre) and three pillars. Its reference crosses the
    centre at ROOM_ALTITUDE_M, and from anywhere on it every ray of the paper's LiDAR (360 x [-30, +30]
    deg, up to 4 m) hits a surface."""
    from flight.mission import Mission

    north, east, height = ROOM_SIZE_M
    wall, column = 0.2, 0.7
    middle = -height / 2.0

    def box(center, size, yaw_rad=0.0):
        return {"kind": "box", "center": list(center), "size": list(size), "yaw_rad": yaw_rad}

    obstacles = [
        box((north / 2 + wall / 2, 0.0, middle), (wall, east + 2 * wall, height)),
        box((-north / 2 - wall / 2, 0.0, middle), (wall, east + 2 * wall, height)),
        box((0.0, east / 2 + wall / 2, middle), (north, wall, height)),
        box((0.0, -east / 2 - wall / 2, middle), (north, wall, height)),
        box((0.0, 0.0, -height - wall / 2), (north + 2 * wall, east + 2 * wall, wall)),  # the ceiling
        *[
            box((sn * (north - column) / 2, se * (east - column) / 2, middle), (column, column, height))
            for sn in (-1, 1)
            for se in (-1, 1)
        ],
        {"kind": "cylinder", "center": [1.2, 1.0, middle], "radius_m": 0.2, "height_m": height},
        {"kind": "cylinder", "center": [-1.5, 1.7, middle], "radius_m": 0.15, "height_m": height},
        box((-1.6, -1.5, middle), (0.4, 0.4, height), 0.5),
    ]
    start, end = [-0.45, -0.2, -ROOM_ALTITUDE_M], [0.45, 0.2, -ROOM_ALTITUDE_M]
    return Mission.model_validate(
        {
            "name": "closed_room",
            "frame": "NED",
            "start": start,
            "reference": {"kind": "polyline", "points": [start, end], "speed_mps": 0.1},
            "goal_radius_m": 0.3,
            "timeout_s": 60.0,
            "obstacles": obstacles,
        }
    )


def flown(worlds: int) -> None:
    """Pool the decision timings of every step of the dual agent's flights on `worlds` generated worlds."""
    from sitl.harness.bench import AgentMaker
    from sitl.harness.episode import fly
    from sitl.harness.evaluate_worlds import world_spec
    from sitl.harness.generate import generate

    steps, acting, maker = [], [], None
    for i in range(worlds):
        kind, params = world_spec(i, 1000)
        mission = generate(kind, params)
        maker = maker or AgentMaker(["dual"], None, mission, BrainConfig())
        result = fly(mission, maker.make("dual", mission, Reference.from_mission(mission)), seed=i, agent_name="dual")
        steps.append(result.step_ms)
        acting += list(result.policy)
    ms = np.concatenate(steps)
    p50, p90, p99, worst = np.percentile(ms, [50, 90, 99, 100])
    print(
        f"\nFlown: {worlds} generated worlds (seeds from 1000), {len(ms)} steps, pi_cva in "
        f"{np.mean([a == 'cva' for a in acting]):.0%} of them: total p50 {p50:.2f} ms, p90 {p90:.2f} ms, "
        f"p99 {p99:.2f} ms, worst {worst:.2f} ms"
    )


def lookahead_alone(brain: Brain, scans, positions, steps: int) -> np.ndarray:
    """p50, p99 of one look-ahead rollout (ms) on the perceived clouds of the scans."""
    from perception.level import preprocess

    level_q = np.array([1.0, 0.0, 0.0, 0.0])
    velocity = np.array([0.8, 0.2, 0.0])
    clouds = [preprocess(s, level_q, velocity, s.capture_time_s, brain.config.level).points for s in scans]
    times = []
    for k in range(steps):
        i = k % len(scans)
        obs = Observation(k * 0.04, k * 0.04, positions[i], velocity, level_q, scans[i])
        t = time.perf_counter()
        brain._lookahead_clear(obs, clouds[i])
        times.append((time.perf_counter() - t) * 1e3)
    return np.percentile(times[20:], [50, 99])


if __name__ == "__main__":
    main()
