"""Benchmark: one decision step's perception, from a raw scan to the heuristic's value.

Times `preprocess` (level frame, NaN drop, crop, voxel filter), `encode_nearest_range`,
`encode_raw_points` and `collision_heuristic` on a synthetic scan of the paper's LiDAR: 360 x 60 rays
at 1 deg (21,600 points), from a vehicle 1 m above the ground among a few posts under a 4 m ceiling,
with range noise and NaN rows (dropped returns). Prints a markdown table with p50 and p99 over the runs.

    .venv/bin/python tests/benchmarks/bench_perception.py [--runs 500] [--seed 0]

Not a test: timings depend on the machine. The numbers go to docs/BENCHMARKS.md by hand.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time

import numpy as np
import open3d as o3d

from perception.cloud import Cloud, SensorMount
from perception.encoding import encode_nearest_range, encode_raw_points
from perception.frames import euler_to_quat_wxyz, quat_wxyz_to_matrix
from perception.heuristic import collision_heuristic
from perception.level import LevelConfig, preprocess

ALTITUDE_M = 1.0  # vehicle 1 m above the ground (NED z = -1)
CEILING_M = 4.0
# Vertical posts around the vehicle, in the level frame: (north, east, radius), metres.
POSTS = [(1.2, 0.3, 0.25), (-0.8, 1.5, 0.4), (2.5, -2.0, 0.66), (-2.2, -1.0, 0.3), (0.2, -1.3, 0.1)]


def synthetic_scan(rng: np.random.Generator, attitude_wxyz: np.ndarray, nan_fraction: float = 0.03) -> np.ndarray:
    """The sensor-frame points (21600, 3) float32 of a 360 x [-30, 30) deg scan at 1 deg, ray-cast
    against the ground, the ceiling and POSTS; 1 cm range noise; nan_fraction of the rows NaN."""
    azimuth = np.radians(np.arange(360.0))
    elevation = np.radians(np.arange(-30.0, 30.0))
    az, el = np.meshgrid(azimuth, elevation)
    # FRD sensor frame: x forward, y right, z down; elevation positive up.
    directions_sensor = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)], axis=-1)
    directions_sensor = directions_sensor.reshape(-1, 3)
    directions = directions_sensor @ quat_wxyz_to_matrix(attitude_wxyz).T  # level frame

    range_m = np.full(directions.shape[0], np.inf)
    down = directions[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        to_ground = np.where(down > 0, ALTITUDE_M / down, np.inf)
        to_ceiling = np.where(down < 0, (CEILING_M - ALTITUDE_M) / -down, np.inf)
    range_m = np.minimum(range_m, np.minimum(to_ground, to_ceiling))
    horizontal = directions[:, :2]
    a = np.sum(horizontal**2, axis=1)
    for north, east, radius in POSTS:
        centre = np.array([north, east])
        b = -2.0 * horizontal @ centre
        c = centre @ centre - radius**2
        disc = b * b - 4 * a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (-b - np.sqrt(disc)) / (2 * a)
        hit = (disc >= 0) & (t > 0)
        range_m = np.where(hit, np.minimum(range_m, t), range_m)

    points = directions_sensor * (range_m + rng.normal(0.0, 0.01, size=range_m.shape))[:, None]
    points[rng.random(points.shape[0]) < nan_fraction] = np.nan
    return points.astype(np.float32)


def percentiles_ms(samples_ns: list[int]) -> tuple[float, float]:
    samples_ms = np.asarray(samples_ns, dtype=float) / 1e6
    return float(np.percentile(samples_ms, 50)), float(np.percentile(samples_ms, 99))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    rng = np.random.default_rng(args.seed)
    attitude = euler_to_quat_wxyz(math.radians(2.0), math.radians(-4.0), math.radians(30.0))
    velocity_ned = np.array([0.9, 0.6, 0.0])
    mount = SensorMount(translation_m=(0.05, 0.0, -0.08))
    scans = [synthetic_scan(rng, attitude) for _ in range(8)]
    config = LevelConfig()

    stages = ["preprocess", "encode_nearest_range", "encode_raw_points", "collision_heuristic", "total"]
    samples: dict[str, list[int]] = {stage: [] for stage in stages}
    samples["open3d_voxel_down_sample"] = []
    warmup = 20
    last = None
    for run in range(warmup + args.runs):
        cloud = Cloud(scans[run % len(scans)], capture_time_s=100.0, scan_id=run, mount=mount)
        t0 = time.perf_counter_ns()
        level = preprocess(cloud, attitude, velocity_ned, now_s=100.05, config=config)
        t1 = time.perf_counter_ns()
        encode_nearest_range(level.points)
        t2 = time.perf_counter_ns()
        encode_raw_points(level.points)
        t3 = time.perf_counter_ns()
        heuristic = collision_heuristic(level.points, velocity_ned)
        t4 = time.perf_counter_ns()
        if run >= warmup:
            for stage, dt in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0), strict=True):
                samples[stage].append(dt)
        last = (level, heuristic)

    # For reference only: Open3D's voxel filter (the paper's) on the same cropped points. Not used by
    # perception (see perception/level.py); timed to show what the integer filter costs against it.
    level = last[0]
    cropped = _cropped_level_points(scans[0], attitude, velocity_ned, 0.05, mount, config)
    for _ in range(args.runs):
        t0 = time.perf_counter_ns()
        np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cropped)).voxel_down_sample(0.08).points)
        samples["open3d_voxel_down_sample"].append(time.perf_counter_ns() - t0)

    print(f"Perception benchmark, {args.runs} runs (after {warmup} warm-up), one raw scan to the heuristic\n")
    print(
        f"- machine: {platform.platform()}, {platform.machine()}, os.cpu_count() = {os.cpu_count()}, "
        f"Python {platform.python_version()}, numpy {np.__version__}, open3d {o3d.__version__}"
    )
    print(
        f"- scan: {level.raw_count} points, {level.dropped_nonfinite} NaN rows dropped, "
        f"{level.in_range_count} within {config.min_range_m}..{config.max_range_m} m, "
        f"{level.points.shape[0]} voxels of {config.voxel_size_m} m; heuristic value {last[1].value:.3f} "
        f"({len(last[1].regions)} regions)\n"
    )
    print("| stage | p50 (ms) | p99 (ms) |")
    print("| --- | ---: | ---: |")
    for stage, values in samples.items():
        p50, p99 = percentiles_ms(values)
        name = f"**{stage}**" if stage == "total" else stage
        if stage == "open3d_voxel_down_sample":
            name = "(reference, not in total) Open3D voxel_down_sample of the cropped points"
        print(f"| {name} | {p50:.3f} | {p99:.3f} |")
    return 0


def _cropped_level_points(scan, attitude, velocity_ned, age_s, mount, config) -> np.ndarray:
    """The scan's finite, in-range points in the level frame, float64 (what the voxel filter receives)."""
    from perception.level import sensor_to_level_transform

    a, b = sensor_to_level_transform(attitude, velocity_ned, age_s, mount.translation_m, mount.quaternion_wxyz)
    points = scan[np.all(np.isfinite(scan), axis=1)].astype(np.float64) @ a.T + b
    range_m = np.linalg.norm(points, axis=1)
    return points[(range_m >= config.min_range_m) & (range_m <= config.max_range_m)]


if __name__ == "__main__":
    sys.exit(main())
