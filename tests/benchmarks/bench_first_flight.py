"""Benchmark of the first flight after an install (issue 16): how long warming takes, and what a flight
with an empty kernel cache looks like. Not a test:

    .venv/bin/python tests/benchmarks/bench_first_flight.py [--repeat 3] [--fdm jsbsim]

1. `flight/main.py --warm-up` with an empty NUMBA_CACHE_DIR (compiling every kernel), then with that
   cache full (loading them), `--repeat` times each, in fresh processes: the seconds it reports.
2. `dualtrack fly missions/five_obstacles.yaml` in fresh processes with an empty NUMBA_CACHE_DIR: the
   warming the flight process reported, the largest decision-step time and tick work of the flight, the
   kernels compiled in flight (none expected), the garbage collector's longest collection between
   ticks, and the SITL loop's longest pause.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from flight.log.reader import read_events, read_ticks  # noqa: E402
from tests.benchmarks.soak import cpu_model  # noqa: E402

BIN = Path(sys.executable).parent / "dualtrack"


def warm(cache: Path) -> float:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    done = subprocess.run([sys.executable, "-m", "flight", "--warm-up"], env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(done.stdout + done.stderr)
    return float(re.search(r"warmed up in ([0-9.]+) s", done.stdout).group(1))


def first_flight(folder: Path, fdm: str) -> dict:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(folder / "empty-cache")}
    out = folder / "run"
    cmd = [str(BIN), "fly", str(REPO / "missions" / "five_obstacles.yaml"), "--fdm", fdm, "--out", str(out)]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    warmed = re.search(r"warmed up in ([0-9.]+) s", (out / "flight_output.txt").read_text())
    ticks = read_ticks(out / "flight.mcap")
    events = read_events(out / "flight.mcap")
    steps = [t["decision"]["timings_ms"]["total"] for t in ticks if t["decision"]]
    gc = next((e for e in events if e["event"] == "gc"), {})
    sitl = (out / "sitl_output.txt").read_text()
    pause = re.search(r"longest pause of the loop (\d+) ms", sitl)
    return {
        "exit": done.returncode,
        "warm_s": float(warmed.group(1)) if warmed else None,
        "step_ms_max": max(steps) if steps else None,
        "work_ms_max": max(t["timing"]["work_ms"] for t in ticks),
        "compiled_in_flight": sum(1 for e in events if e["event"] == "compiled_in_flight"),
        "gc_longest_ms": gc.get("longest_ms"),
        "gc_collections": gc.get("collections"),
        "sitl_pause_ms": int(pause.group(1)) if pause else None,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--fdm", default="jsbsim")
    args = p.parse_args()
    print(f"bench_first_flight on {cpu_model()}")
    empty, full = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeat):
            cache = Path(tmp) / f"cache-{k}"
            empty.append(warm(cache))
            full.append(warm(cache))
        for _ in range(args.repeat - 1):
            full.append(warm(Path(tmp) / "cache-0"))
        flights = [first_flight(Path(tmp) / f"flight-{k}", args.fdm) for k in range(args.repeat)]
    print("| warming | runs | seconds (each) |\n| --- | ---: | --- |")
    print(f"| empty cache (compiling) | {len(empty)} | {', '.join(f'{x:.2f}' for x in empty)} |")
    print(f"| full cache (loading) | {len(full)} | {', '.join(f'{x:.2f}' for x in full)} |")
    print()
    print(
        "| first flight | exit | warming s | step max ms | tick work max ms | compiled in flight | gc longest ms "
        "| SITL pause ms |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for k, f in enumerate(flights):
        print(
            f"| {k} | {f['exit']} | {f['warm_s']} | {f['step_ms_max']:.1f} | {f['work_ms_max']:.1f} | "
            f"{f['compiled_in_flight']} | {f['gc_longest_ms']} | {f['sitl_pause_ms']} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
