"""Benchmark of the flight process: each mission flown over MAVLink by `dualtrack fly` (SITL and
flight/main.py as two processes), beside the same mission flown in-process by `dualtrack bench`, with
the loop's timing read back from the flight log. Not a test:

    .venv/bin/python tests/benchmarks/bench_flight.py [MISSION ...] [--fdm simple|jsbsim] [--out DIR]

Default missions: the paper's six scenarios. Per flight: the loop period's deviation from 40 ms (p50,
p99, over tracking ticks; a skipped tick shows as an 80 ms period), the cloud's age when the Brain
decided (p50, p99), the time from process start to the first setpoint (the flight process's own
`first_setpoint` event), and DESIGN's metrics from fly and from bench.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from flight.log.reader import read_log  # noqa: E402

PAPER = ("five_obstacles", "nine_obstacles", "random_obstacles", "warehouse", "drone_race", "dynamic_obstacle")
BIN = Path(sys.executable).parent / "dualtrack"


def fly(mission: Path, out: Path, fdm: str) -> dict:
    if out.exists():  # `dualtrack fly` refuses a folder that holds a flight: never read an old one back
        shutil.rmtree(out)
    command = [str(BIN), "fly", str(mission), "--out", str(out), "--fdm", fdm]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode not in (0, 1):  # 1 is a failed mission, still measured; anything else is an error
        raise SystemExit(f"bench_flight: dualtrack fly {mission} exited {done.returncode}:\n{done.stderr}")
    metrics = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else {}
    log = read_log(out / "flight.mcap", ["/loop/timing", "/brain/decision", "/events", "/telemetry"])
    phases = {m["tick"]: m.get("phase") for m in log.topic("/telemetry")}
    periods = [m["period_ms"] for m in log.topic("/loop/timing") if phases.get(m["tick"]) == "track"]
    ages = [m["cloud_age_s"] * 1e3 for m in log.topic("/brain/decision") if np.isfinite(m["cloud_age_s"])]
    first = [e["since_process_start_s"] for e in log.topic("/events") if e["event"] == "first_setpoint"]
    dev = np.abs(np.asarray(periods) - 40.0) if periods else np.array([np.nan])
    return {
        "metrics": metrics,
        "jitter_ms": np.percentile(dev, [50, 99]).tolist(),
        "cloud_age_ms": np.percentile(ages, [50, 99]).tolist() if ages else [np.nan, np.nan],
        "first_setpoint_s": first[0] if first else np.nan,
        "ticks": len(periods),
    }


def bench(mission: Path, out: Path, fdm: str) -> dict:
    out.unlink(missing_ok=True)
    done = subprocess.run(
        [str(BIN), "bench", str(mission), "--agents", "dual", "--fdm", fdm, "--json", str(out), "--no-progress"],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        raise SystemExit(f"bench_flight: dualtrack bench {mission} exited {done.returncode}:\n{done.stderr}")
    return json.loads(out.read_text())["runs"][0]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("missions", nargs="*")
    parser.add_argument("--fdm", default="simple", choices=("simple", "jsbsim"))
    parser.add_argument("--out", default=str(REPO / "runs" / "bench_flight"))
    args = parser.parse_args()
    names = args.missions or [str(REPO / "missions" / f"{m}.yaml") for m in PAPER]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"Machine: {platform.platform()}, os.cpu_count() = {os.cpu_count()}; fdm {args.fdm}\n")
    print(
        "| mission | fly: success | L_traj m | T_exec s | M_dev m | min clear. m | bench: success | L_traj m "
        "| T_exec s | M_dev m | min clear. m | period dev. p50 / p99 ms | cloud age p50 / p99 ms | first setpoint s |"
    )
    print("| --- | --- | ---: | ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name in names:
        mission = Path(name)
        f = fly(mission, out / mission.stem, args.fdm)
        b = bench(mission, out / f"{mission.stem}_bench.json", args.fdm)
        m = f["metrics"]

        def cols(r: dict) -> str:
            if not r:
                return "- | - | - | - | -"
            clear = r.get("min_clearance_m")
            return (
                f"{'yes' if r['success'] else 'no (collision)' if r['collided'] else 'no'} | {r['L_traj_m']:.2f} "
                f"| {r['T_exec_s']:.1f} | {r['M_dev_m']:.2f} | {'-' if clear is None else f'{clear:.2f}'}"
            )

        print(
            f"| {mission.stem} | {cols(m)} | {cols(b)} | {f['jitter_ms'][0]:.2f} / {f['jitter_ms'][1]:.2f} "
            f"| {f['cloud_age_ms'][0]:.0f} / {f['cloud_age_ms'][1]:.0f} | {f['first_setpoint_s']:.2f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
