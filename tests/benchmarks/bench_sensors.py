"""Every LiDAR preset (flight/sensors.py) on the six paper missions, and what each costs (docs/BENCHMARKS.md,
"Sensor presets"):

    OMP_NUM_THREADS=1 .venv/bin/python tests/benchmarks/bench_sensors.py [--fdm simple|jsbsim] [--learned-only]
        [--presets paper,velodyne-vlp16] [--out runs/bench_sensors]

For each preset: `dualtrack bench --set paper --agents dual --sensor PRESET` (the default configuration, or
--learned-only), and the SITL's cost of one scan of five_obstacles (Open3D rays, the median of 50 scans
from a level vehicle at the start). Prints a Markdown table: rays a scan, the scan's cost, goals and
collisions of the six, mean M_dev of the successful, the decision core's step time (p50 and p99, the
medians over runs), and the rows of the policy's range image the sensor reaches.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from flight.mission import load_mission, with_sensor  # noqa: E402
from flight.sensors import PRESETS  # noqa: E402
from perception.encoding import rows_seen  # noqa: E402
from perception.frames import quat_wxyz_to_matrix  # noqa: E402
from policies.training.model_card import cpu_model  # noqa: E402
from sitl.lidar import LidarConfig, LidarSimulator, mount_from_mission  # noqa: E402
from sitl.world import World  # noqa: E402


def scan_cost_ms(preset: str, scans: int = 50) -> float:
    mission = with_sensor(load_mission(REPO / "missions" / "five_obstacles.yaml"), preset)
    lidar = LidarSimulator(World.from_mission(mission), LidarConfig.from_mission(mission), mount_from_mission(mission))
    start, level = np.asarray(mission.start, float), np.array([1.0, 0.0, 0.0, 0.0])
    lidar.scan(start, level, 0.0)
    times = []
    for k in range(scans):
        t0 = time.perf_counter()
        lidar.scan(start, level, 0.1 * k)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def rows(preset: str) -> str:
    mission = with_sensor(load_mission(REPO / "missions" / "five_obstacles.yaml"), preset)
    config = LidarConfig.from_mission(mission)
    d = config.ray_directions_sensor() @ quat_wxyz_to_matrix(mount_from_mission(mission).quaternion_wxyz).T
    seen = rows_seen(np.arcsin(np.clip(-d[:, 2], -1.0, 1.0)))
    return "".join("x" if s else "." for s in seen)


def bench(preset: str, fdm: str, learned_only: bool, out: Path) -> dict:
    json_path = out / f"{preset}_{fdm}{'_learned' if learned_only else ''}.json"
    cmd = [str(REPO / ".venv" / "bin" / "dualtrack"), "bench", "--set", "paper", "--agents", "dual", "--fdm", fdm]
    cmd += ["--sensor", preset, "--json", str(json_path), "--no-progress"] + (
        ["--learned-only"] if learned_only else []
    )
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    wall_s = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    runs = json.loads(json_path.read_text())["runs"]
    ok = [r for r in runs if r["success"]]
    return {
        "goals": len(ok),
        "collisions": sum(r["collided"] for r in runs),
        "n": len(runs),
        "failed": [r["mission"] for r in runs if not r["success"]],
        "M_dev_m": float(np.mean([r["M_dev_m"] for r in ok])) if ok else float("nan"),
        "step_p50_ms": float(np.median([r["step_ms_p50"] for r in runs])),
        "step_p99_ms": float(np.median([r["step_ms_p99"] for r in runs])),
        "wall_s": wall_s,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fdm", choices=("simple", "jsbsim"), default="simple", help="vehicle model")
    parser.add_argument("--learned-only", action="store_true", help="the policies as trained (no guard, governor)")
    parser.add_argument("--presets", default=",".join(PRESETS), help="comma-separated presets (default all)")
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "bench_sensors", help="folder for the JSON")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"Machine: {cpu_model()}, {platform.platform()}; the {args.fdm} vehicle, "
          f"{'learned only' if args.learned_only else 'the default configuration'}")  # fmt: skip
    print()
    print(
        "| preset | rays a scan | scan cost | goals | collisions | mean M_dev | step p50 / p99 | rows seen | failed |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | --- | --- | --- |")
    for preset in args.presets.split(","):
        config = LidarConfig.from_mission(with_sensor(load_mission(REPO / "missions" / "five_obstacles.yaml"), preset))
        cost = scan_cost_ms(preset)
        r = bench(preset, args.fdm, args.learned_only, args.out)
        print(
            f"| `{preset}` | {config.n_rays:,} | {cost:.1f} ms | {r['goals']} of {r['n']} | {r['collisions']} | "
            f"{r['M_dev_m']:.2f} m | {r['step_p50_ms']:.2f} / {r['step_p99_ms']:.2f} ms | `{rows(preset)}` | "
            f"{', '.join(r['failed']) or '-'} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
