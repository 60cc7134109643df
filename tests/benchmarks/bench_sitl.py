"""Benchmark of `dualtrack sitl` as a client sees it: command-ACK latency, telemetry rates and the
real-time factor, for each vehicle model. Not a test: run it and copy the table into docs/BENCHMARKS.md.

    .venv/bin/python tests/benchmarks/bench_sitl.py [--seconds 10] [--commands 200]
"""

from __future__ import annotations

import argparse
import os
import platform
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from sitl.px4 import DEFAULT_STREAMS_HZ  # noqa: E402
from tests.sitl_support.harness import MavClient, free_udp_port  # noqa: E402


def measure(fdm: str, seconds: float, commands: int) -> dict:
    port, cloud = free_udp_port(), free_udp_port()
    client = MavClient(port)
    proc = subprocess.Popen(
        [
            str(Path(sys.executable).parent / "dualtrack"),
            "sitl",
            str(REPO / "missions" / "random_obstacles.yaml"),
            "--fdm",
            fdm,
            "--mavlink",
            f"udpout://127.0.0.1:{port}",
            "--cloud",
            f"udpout://127.0.0.1:{cloud}",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 30.0), "no heartbeat"
        client.pump(1.0)
        latencies = []
        for _ in range(commands):
            ack, dt = client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
            if ack is not None:
                latencies.append(dt * 1000.0)
        client.received.clear()
        start = time.monotonic()
        client.pump(seconds)
        wall = time.monotonic() - start
        counts: dict[str, int] = {}
        boot = []
        for t, msg in client.received:
            counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
            if msg.get_type() == "LOCAL_POSITION_NED":
                boot.append((t, msg.time_boot_ms / 1000.0))
        (t0, b0), (t1, b1) = boot[0], boot[-1]
        return {
            "fdm": fdm,
            "acks": len(latencies),
            "ack_ms": np.percentile(latencies, [50, 99]).tolist() + [max(latencies)],
            "rates": {
                mavlink.mavlink_map[i].msgname: (counts.get(mavlink.mavlink_map[i].msgname, 0) / wall, hz)
                for i, hz in DEFAULT_STREAMS_HZ.items()
            },
            "realtime_factor": (b1 - b0) / (t1 - t0),
        }
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        client.close()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--commands", type=int, default=200)
    parser.add_argument("--fdm", nargs="+", default=["simple", "jsbsim"])
    args = parser.parse_args()
    print(
        f"Machine: {platform.platform()}, {platform.machine()}, os.cpu_count() = {os.cpu_count()}, "
        f"Python {platform.python_version()}; world: missions/random_obstacles.yaml, vehicle on the ground\n"
    )
    results = [measure(fdm, args.seconds, args.commands) for fdm in args.fdm]
    print("| model | command ACK p50 ms | p99 ms | max ms | ACKed | real-time factor |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for r in results:
        p50, p99, worst = r["ack_ms"]
        print(
            f"| {r['fdm']} | {p50:.2f} | {p99:.2f} | {worst:.2f} | {r['acks']}/{args.commands} | "
            f"{r['realtime_factor']:.3f} |"
        )
    print("\n| stream | PX4 onboard Hz | " + " | ".join(f"{r['fdm']} Hz" for r in results) + " |")
    print("| --- | ---: | " + " | ".join("---:" for _ in results) + " |")
    for name, (_, hz) in results[0]["rates"].items():
        print(f"| {name} | {hz:g} | " + " | ".join(f"{r['rates'][name][0]:.2f}" for r in results) + " |")


if __name__ == "__main__":
    main()
