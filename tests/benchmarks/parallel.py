"""The distributed bench, measured side by side in one run (docs/BENCHMARKS.md, "Sweeps on more cores"):

1. one bench command flown serially (`--jobs 1`), on two local worker processes (`--jobs 2`) and as Ray
   tasks on a local instance the bench starts (`--ray local --jobs 2`), wall time of the whole command
   (start-up included), and the check that the three JSONs agree but for the timings;
2. the per-item overhead of the two executors on items that do nothing, and their start-up.

    .venv/bin/python tests/benchmarks/parallel.py [--missions six|six-all-agents] [--repeats 1]

Prints Markdown tables. Run it on a quiet machine: both cores are used.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DUALTRACK = str(Path(sys.executable).parent / "dualtrack")
PAPER = ("drone_race", "dynamic_obstacle", "five_obstacles", "nine_obstacles", "random_obstacles", "warehouse")
WORKLOADS = {
    "six": ["--agents", "dual"],
    "six-all-agents": ["--agents", "dual,single,optim,apf"],
}
TIMINGS = {"step_ms_p50", "step_ms_p99", "wall_s", "realtime_factor"}


class Idle:
    """A worker whose items do nothing: what is left is the executor's own cost."""

    def __init__(self, payload):
        pass

    def run(self, item):
        return item


def bench_wall(options: list[str], workload: str, folder: Path, name: str) -> tuple[float, dict]:
    out = folder / f"{name}.json"
    missions = [str(REPO / "missions" / f"{m}.yaml") for m in PAPER]
    start = time.perf_counter()
    proc = subprocess.run(
        [DUALTRACK, "bench", *missions, *WORKLOADS[workload], "--fdm", "simple", "--json", str(out), "--no-progress"]
        + options,
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"bench {options} failed: {proc.stderr}")
    return wall, json.loads(out.read_text())


def strip(result: dict) -> dict:
    return {k: [{f: v for f, v in r.items() if f not in TIMINGS} for r in result[k]] for k in ("runs", "extra")}


def executor_overhead(items: int) -> list[tuple[str, float, float]]:
    from sitl.harness.parallel import ProcessPool, RayPool

    rows = []
    for name, make in (
        ("2 local processes", lambda: ProcessPool(2, Idle, None)),
        ("Ray, local instance, 2 CPUs", lambda: RayPool("local", Idle, None, jobs=2)),
    ):
        start = time.perf_counter()
        pool = make()
        list(pool.map_unordered(range(2)))  # the workers are up
        up = time.perf_counter() - start
        start = time.perf_counter()
        got = dict(pool.map_unordered(range(items)))
        per_item = (time.perf_counter() - start) / items
        pool.close()
        assert sorted(got) == list(range(items))
        rows.append((name, up, per_item))
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--missions", choices=sorted(WORKLOADS), default="six-all-agents")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--items", type=int, default=2000)
    args = p.parse_args()
    cpu = platform.processor() or platform.machine()
    print(f"machine: {cpu}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        walls: dict[str, list[float]] = {"serial": [], "jobs2": [], "ray2": []}
        results = {}
        for _ in range(args.repeats):
            for name, options in (
                ("serial", ["--jobs", "1"]),
                ("jobs2", ["--jobs", "2"]),
                ("ray2", ["--ray", "local", "--jobs", "2"]),
            ):
                wall, results[name] = bench_wall(options, args.missions, folder, name)
                walls[name].append(wall)
        same = strip(results["serial"]) == strip(results["jobs2"]) == strip(results["ray2"])
        runs = len(results["serial"]["runs"])
        serial = min(walls["serial"])
        print(f"\nbench: six paper missions, {args.missions}, {runs} runs, simple vehicle; results identical: {same}\n")
        print(f"| how | wall s (best of {args.repeats}) | speed-up over serial | per run, s |")
        print("| --- | --- | --- | --- |")
        for name, label in (("serial", "--jobs 1"), ("jobs2", "--jobs 2"), ("ray2", "--ray local --jobs 2")):
            best = min(walls[name])
            print(f"| `{label}` | {best:.1f} | {serial / best:.2f}x | {best / runs:.2f} |")
    print(f"\nexecutors on {args.items} items that do nothing:\n")
    print("| executor | start-up s (workers up) | per item, ms |")
    print("| --- | --- | --- |")
    for name, up, per_item in executor_overhead(args.items):
        print(f"| {name} | {up:.2f} | {per_item * 1e3:.2f} |")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
