"""Benchmark (not a test): what authenticating the cloud stream costs per scan (docs/cloud-stream.md, version 3).

    .venv/bin/python tests/benchmarks/cloud_mac.py [--seconds 2] [--mission missions/five_obstacles.yaml]

The scan: what the LiDAR simulator returns in the mission's world (the paper's 21,600 rays) with the vehicle
level on its reference 3.5 m from the start, facing along it, and a full 21,600-point scan of random
points (the most a scan can hold). For each, per scan:
- encode: `encode_scan` unsigned (key=None) and signed (HMAC-SHA256-128, the stream's MAC), and unsigned plus
  keyed BLAKE2b-128 of every datagram (hashlib.blake2b(key=...), the stdlib alternative);
- verify + decode: `Reassembler.feed` of every datagram, insecure (no MAC) and with the key, and insecure
  plus a keyed BLAKE2b check (hmac.compare_digest) of every datagram;
- the MAC alone: HMAC-SHA256 and BLAKE2b over every datagram's signed bytes.

Prints the CPU, the command and a markdown table (docs/BENCHMARKS.md, "Cloud stream MAC", holds the results).
Timings are wall clock over back-to-back calls after a warm-up: p50 and p99 per scan.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import math
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))  # runnable as a plain script from anywhere

from flight.cloud_wire import MAC_BYTES, Reassembler, encode_scan  # noqa: E402
from flight.mission import load_mission  # noqa: E402
from perception.cloud import Cloud  # noqa: E402
from perception.frames import euler_to_quat_wxyz  # noqa: E402
from policies.training.model_card import cpu_model  # noqa: E402
from sitl.lidar import LidarConfig, LidarSimulator  # noqa: E402
from sitl.world import World  # noqa: E402

KEY = bytes(range(1, 33))


def measure(fn: Callable[[int], object], seconds: float, warmup: int = 20) -> dict[str, float]:
    for i in range(warmup):
        fn(i)
    times_s, start, i = [], time.perf_counter(), 0
    while time.perf_counter() - start < seconds or i < 20:
        t0 = time.perf_counter()
        fn(i)
        times_s.append(time.perf_counter() - t0)
        i += 1
    ms = np.asarray(times_s) * 1e3
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99))}


def blake2b(signed: bytes) -> bytes:
    return hashlib.blake2b(signed, key=KEY, digest_size=MAC_BYTES).digest()


def rows_for(name: str, cloud: Cloud, seconds: float) -> list[tuple[str, str, dict]]:
    unsigned = encode_scan(cloud, key=None)
    signed = encode_scan(cloud, key=KEY)
    bodies = [d[:-MAC_BYTES] for d in unsigned]
    b2_signed = [b + blake2b(b) for b in bodies]
    size = f"{len(cloud.points_sensor)} points, {len(signed)} datagrams"

    def feed_all(r: Reassembler, datagrams: list[bytes]) -> None:
        for d in datagrams:
            r.feed(d)

    def feed_b2(i: int) -> None:
        r = Reassembler(None, insecure=True)
        for d in b2_signed:
            if hmac.compare_digest(blake2b(d[:-MAC_BYTES]), d[-MAC_BYTES:]):
                r.feed(d)

    def encode_b2(i: int) -> None:
        for d in encode_scan(cloud, key=None):
            d[:-MAC_BYTES] + blake2b(d[:-MAC_BYTES])

    return [
        (f"{name}: encode, no MAC", size, measure(lambda i: encode_scan(cloud, key=None), seconds)),
        (f"{name}: encode + HMAC-SHA256-128", size, measure(lambda i: encode_scan(cloud, key=KEY), seconds)),
        (f"{name}: encode + keyed BLAKE2b-128", size, measure(encode_b2, seconds)),
        (
            f"{name}: verify + decode, no MAC (insecure)",
            size,
            measure(lambda i: feed_all(Reassembler(None, insecure=True), unsigned), seconds),
        ),
        (
            f"{name}: verify + decode, HMAC-SHA256-128",
            size,
            measure(lambda i: feed_all(Reassembler(KEY), signed), seconds),
        ),
        (f"{name}: verify + decode, keyed BLAKE2b-128", size, measure(feed_b2, seconds)),
        (
            f"{name}: HMAC-SHA256 alone",
            size,
            measure(lambda i: [hmac.digest(KEY, b, "sha256") for b in bodies], seconds),
        ),
        (f"{name}: BLAKE2b alone", size, measure(lambda i: [blake2b(b) for b in bodies], seconds)),
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="time spent on each measurement")
    parser.add_argument("--mission", type=Path, default=REPO / "missions" / "five_obstacles.yaml")
    args = parser.parse_args(argv)

    mission = load_mission(args.mission)
    world = World.from_mission(mission)
    heading = mission.reference_points_ned[1] - mission.start_ned
    q = euler_to_quat_wxyz(0.0, 0.0, math.atan2(heading[1], heading[0]))
    sim = LidarSimulator(world, LidarConfig.from_mission(mission))
    # 3.5 m along the reference: in five_obstacles, 1.75 m before the first box, the next obstacles in range.
    position = mission.start_ned + heading / np.linalg.norm(heading) * 3.5
    simulated = sim.scan(position, q, 1.0, 1)
    full = Cloud(np.random.default_rng(0).uniform(-4, 4, size=(sim.config.n_rays, 3)).astype(np.float32), 1.0, 1)

    rows = rows_for(f"{mission.name} scan", simulated, args.seconds) + rows_for("full scan", full, args.seconds)
    print(f"cpu: {cpu_model()}; Python {platform.python_version()}, {platform.platform()}")
    cmd = f".venv/bin/python tests/benchmarks/cloud_mac.py --seconds {args.seconds:g} --mission {args.mission}"
    print(f"command: {cmd}")
    print()
    print("| what | size | p50 ms per scan | p99 ms per scan |")
    print("| --- | --- | ---: | ---: |")
    for name, size, m in rows:
        print(f"| {name} | {size} | {m['p50_ms']:.3f} | {m['p99_ms']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
