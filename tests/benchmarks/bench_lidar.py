"""Benchmark (not a test): the LiDAR simulator and the cloud stream, at the paper's 21,600 rays.

    .venv/bin/python tests/benchmarks/bench_lidar.py [--seconds 2] [--mission missions/random_obstacles.yaml]

Measures, on this machine:
- scans per second of `LidarSimulator.scan` in the mission's world, the vehicle level at the mission's start
  and facing along its reference; beside it the same rays through `World.cast_rays` alone, and through one
  bare Open3D RaycastingScene of the same meshes (the floor: what Open3D itself costs);
- the cloud stream, version 3, signed (docs/cloud-stream.md: one datagram or a few per azimuth sector, 72 sectors):
  `encode_scan` and `Reassembler.feed` of a full 21,600-point scan of random points (221 datagrams),
  whole, and with 10 % of its datagrams lost (delivered with the sectors that arrived when the next scan's
  first datagram comes, as the flight process gets it on a lossy link); encode and reassemble together, of
  that scan and of the scan the simulator really returns there.

Prints the machine and a markdown table (docs/BENCHMARKS.md holds the results). Timings are wall clock
over back-to-back calls after a warm-up: throughput is calls / total time; p50 and p99 are per call.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import open3d as o3d

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))  # runnable as a plain script from anywhere

from flight.cloud_wire import DEFAULT_SECTORS, Reassembler, encode_scan  # noqa: E402
from flight.mission import load_mission  # noqa: E402
from perception.cloud import Cloud  # noqa: E402
from perception.frames import euler_to_quat_wxyz  # noqa: E402
from sitl.lidar import LidarConfig, LidarSimulator  # noqa: E402
from sitl.world import World  # noqa: E402

KEY = bytes(range(1, 33))  # the stream's MAC key (any 32 bytes)


def measure(fn: Callable[[int], object], seconds: float, warmup: int = 20) -> dict[str, float]:
    """Call fn(i) back to back for about `seconds` after `warmup` calls: calls/s, p50 and p99 in ms."""
    for i in range(warmup):
        fn(i)
    times_s = []
    start = time.perf_counter()
    i = 0
    while time.perf_counter() - start < seconds or i < 20:
        t0 = time.perf_counter()
        fn(i)
        times_s.append(time.perf_counter() - t0)
        i += 1
    total_s = time.perf_counter() - start
    ms = np.asarray(times_s) * 1e3
    return {
        "per_s": len(times_s) / total_s,
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
    }


def machine() -> str:
    return (
        f"{platform.platform()}, {platform.machine()}, processor {platform.processor() or 'unknown'}, "
        f"os.cpu_count() = {os.cpu_count()}, Python {platform.python_version()}, "
        f"numpy {np.__version__}, open3d {o3d.__version__}"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="time spent on each measurement")
    parser.add_argument("--mission", type=Path, default=REPO / "missions" / "random_obstacles.yaml")
    args = parser.parse_args(argv)

    mission = load_mission(args.mission)
    world = World.from_mission(mission)
    heading = mission.reference_points_ned[1] - mission.start_ned
    q = euler_to_quat_wxyz(0.0, 0.0, math.atan2(heading[1], heading[0]))
    position = mission.start_ned
    sim = LidarSimulator(world, LidarConfig())
    noisy = LidarSimulator(world, LidarConfig(range_noise_m=0.02, dropout=0.05), seed=1)
    n_rays = sim.config.n_rays

    # The floor: one bare Open3D scene of the same meshes, rays prepared once.
    scene = o3d.t.geometry.RaycastingScene()
    for obstacle in world.obstacles:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(obstacle.mesh))
    origin, r_sensor_to_ned = sim.sensor_pose_ned(position, q)
    directions_ned = sim.directions_sensor @ r_sensor_to_ned.T
    rays = o3d.core.Tensor(
        np.hstack([np.broadcast_to(origin, directions_ned.shape), directions_ned]).astype(np.float32)
    )

    cloud = sim.scan(position, q, 0.0)
    full = Cloud(
        np.random.default_rng(0).uniform(-4, 4, size=(n_rays, 3)).astype(np.float32), capture_time_s=1.0, scan_id=1
    )

    def round_trip(c: Cloud) -> Callable[[int], object]:
        def run(i: int) -> object:
            r = Reassembler(KEY)
            for d in encode_scan(Cloud(c.points_sensor, c.capture_time_s, i + 1, c.mount), key=KEY):
                out = r.feed(d)
            return out

        return run

    full_datagrams = encode_scan(full, key=KEY)

    def reassemble_only(i: int) -> object:
        r = Reassembler(KEY)
        for d in full_datagrams:
            out = r.feed(d)
        return out

    # 10 % of the datagrams lost (the same ones every call), then the next scan's first datagram settles it.
    keep = np.random.default_rng(2).random(len(full_datagrams)) >= 0.1
    lossy = [d for d, k in zip(full_datagrams, keep, strict=True) if k]
    next_first = encode_scan(Cloud(full.points_sensor[:0], 1.1, 2), key=KEY)[0]

    def reassemble_lossy(i: int) -> object:
        r = Reassembler(KEY)
        for d in lossy:
            r.feed(d)
        [out] = r.feed(next_first)
        return out

    sec = args.seconds
    n_sim, n_full = len(cloud.points_sensor), len(full_datagrams)
    rows = [
        (
            "LiDAR `scan` (no noise)",
            f"{n_rays} rays -> {n_sim} points",
            measure(lambda i: sim.scan(position, q, 0, i), sec),
        ),
        (
            "LiDAR `scan` (noise 0.02 m, dropout 0.05)",
            f"{n_rays} rays",
            measure(lambda i: noisy.scan(position, q, 0, i), sec),
        ),
        (
            "`World.cast_rays` alone",
            f"{n_rays} rays",
            measure(lambda i: world.cast_rays(origin, directions_ned, 0), sec),
        ),
        ("bare Open3D `RaycastingScene.cast_rays`", f"{n_rays} rays", measure(lambda i: scene.cast_rays(rays), sec)),
        ("`encode_scan`", f"{n_rays} points, {n_full} datagrams", measure(lambda i: encode_scan(full, key=KEY), sec)),
        ("`Reassembler.feed` x datagrams", f"{n_rays} points, {n_full} datagrams", measure(reassemble_only, sec)),
        (
            "`Reassembler.feed`, 10 % lost",
            f"{len(lossy)} of {n_full} datagrams, then the next scan's first",
            measure(reassemble_lossy, sec),
        ),
        ("encode + reassemble", f"{n_rays} points", measure(round_trip(full), sec)),
        (
            "encode + reassemble (the simulated scan)",
            f"{n_sim} points, {len(encode_scan(cloud, key=KEY))} datagrams",
            measure(round_trip(cloud), sec),
        ),
    ]

    print(f"machine: {machine()}")
    print(f"mission: {args.mission.name}, vehicle level at the start {position.tolist()}, facing its reference")
    print(f"command: {Path(sys.executable).name} tests/benchmarks/bench_lidar.py --seconds {args.seconds:g}")
    print()
    print("| what | size | per second | p50 ms | p99 ms |")
    print("| --- | --- | ---: | ---: | ---: |")
    for name, size, m in rows:
        print(f"| {name} | {size} | {m['per_s']:.0f} | {m['p50_ms']:.3f} | {m['p99_ms']:.3f} |")
    scan_bytes = sum(len(d) for d in full_datagrams)
    mb_s = next(m for name, _, m in rows if name == "encode + reassemble")["per_s"] * scan_bytes / 1e6
    print()
    print(
        f"cloud stream (version 2, {DEFAULT_SECTORS} sectors): a full scan is {n_full} datagrams, {scan_bytes} bytes; "
        f"{mb_s:.0f} MB/s of datagrams encoded and reassembled (a 10 Hz stream is {10 * scan_bytes / 1e6:.1f} MB/s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
