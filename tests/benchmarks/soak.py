"""Missions flown back to back over MAVLink (`dualtrack fly`: the SITL and the flight process as two
processes) across a matrix of faults, on both vehicles; a table of success, collisions, failsafes,
stalls and crashes. Not a test: a benchmark whose tables go in docs/BENCHMARKS.md.

    .venv/bin/python tests/benchmarks/soak.py --matrix faults|loss [--missions M,...] [--fdm jsbsim,simple]
        [--seeds 0,1,2] [--out runs/soak/NAME] [--table FILE]

Matrices (each cell is a set of `dualtrack fly` fault options, flown for every mission, vehicle and seed):
- `loss`: cloud datagram loss 0, 5, 10, 20 and 30 % (issue 16: partial scans).
- `faults` (the wind blows east, across the paper's northward references): one fault at a time, then all
  the moderate ones together: MAVLink loss 5 and 10 %, MAVLink delay 50 and 150 ms, cloud loss 10 and 20
  %, cloud delay 50 ms, a steady wind of 3 and 5 m/s, gusts over a 3 m/s wind, and MAVLink loss 5 % +
  delay 50 ms + cloud loss 10 % + delay 50 ms + 3 m/s wind.

A mission is a file in missions/ by name (five_obstacles) or a generator spec (forest:seed=3000: written
to OUT/missions/). Per flight: success (DESIGN's metric: the goal, no collision, from the SITL's ground
truth), collided, a PX4 failsafe (the SITL's events), a stall (the flight process's stall watchdog cut
the stream), a crash of a process (an exit status other than 0 and 1, or a Python traceback in either
process's output), the exit status, and the cloud stream's line. The results are written to
OUT/results.jsonl as each flight ends; a run that is started again with the same OUT skips the flights
already there (resumable). The table is printed, and written to --table FILE when given.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from flight.log.reader import read_events  # noqa: E402

MATRICES: dict[str, list[tuple[str, list[str]]]] = {
    "loss": [(f"cloud loss {p:g} %", ["--cloud-loss", str(p / 100)]) for p in (0, 5, 10, 20, 30)],
    "faults": [
        ("none", []),
        ("MAVLink loss 5 %", ["--mavlink-loss", "0.05"]),
        ("MAVLink loss 10 %", ["--mavlink-loss", "0.10"]),
        ("MAVLink delay 50 ms", ["--mavlink-delay-ms", "50"]),
        ("MAVLink delay 150 ms", ["--mavlink-delay-ms", "150"]),
        ("cloud loss 10 %", ["--cloud-loss", "0.10"]),
        ("cloud loss 20 %", ["--cloud-loss", "0.20"]),
        ("cloud delay 50 ms", ["--cloud-delay-ms", "50"]),
        ("wind 3 m/s", ["--wind-mps", "0,3,0"]),
        ("wind 5 m/s", ["--wind-mps", "0,5,0"]),
        ("gusts, wind 3 m/s", ["--wind-mps", "0,3,0", "--gusts"]),
        (
            "MAVLink 5 % + 50 ms, cloud 10 % + 50 ms, wind 3 m/s",
            [
                "--mavlink-loss",
                "0.05",
                "--mavlink-delay-ms",
                "50",
                "--cloud-loss",
                "0.10",
                "--cloud-delay-ms",
                "50",
                "--wind-mps",
                "0,3,0",
            ],
        ),
    ],
}
DUALTRACK = Path(sys.executable).parent / "dualtrack"


def mission_file(name: str, out: Path) -> Path:
    """missions/NAME.yaml, or a generator spec written to OUT/missions/."""
    if ":" not in name:
        path = REPO / "missions" / f"{name}.yaml"
        if not path.exists():
            raise SystemExit(f"soak: no mission {path}")
        return path
    from sitl.harness.generate import generate_mission, mission_to_yaml

    path = out / "missions" / (name.replace(":", "_").replace("=", "").replace(",", "_") + ".yaml")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(mission_to_yaml(generate_mission(name)), encoding="utf-8")
    return path


def fly_once(mission: Path, fdm: str, seed: int, options: list[str], out: Path) -> dict:
    if out.exists():
        shutil.rmtree(out)
    cmd = [str(DUALTRACK), "fly", str(mission), "--fdm", fdm, "--seed", str(seed), "--out", str(out), *options]
    begin = time.monotonic()
    done = subprocess.run(cmd, capture_output=True, text=True)
    wall_s = time.monotonic() - begin
    text = done.stdout + done.stderr
    for name in ("flight_output.txt", "sitl_output.txt"):
        if (out / name).exists():
            text += (out / name).read_text(encoding="utf-8", errors="replace")
    metrics = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else {}
    events = read_events(out / "flight.mcap") if (out / "flight.mcap").exists() else []
    stall = any(e["event"] == "watchdog" and e.get("check") == "stall" for e in events)
    compiled = any(e["event"] == "compiled_in_flight" for e in events)
    cloud = next((line for line in text.splitlines() if "flight: cloud stream:" in line), "")
    return {
        "exit": done.returncode,
        "success": bool(metrics.get("success")),
        "collided": bool(metrics.get("collided")),
        "failsafe": "PX4 failsafe" in text,
        "stall": stall,
        "compiled_in_flight": compiled,
        "process_crash": done.returncode not in (0, 1) or "Traceback (most recent call last)" in text,
        "min_clearance_m": metrics.get("min_clearance_m"),
        "M_dev_m": metrics.get("M_dev_m"),
        "T_exec_s": metrics.get("T_exec_s"),
        "cloud": cloud.replace("flight: ", ""),
        "wall_s": round(wall_s, 1),
    }


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{line.split(':', 1)[1].strip()}, {os.cpu_count()} cores"
    except OSError:
        pass
    return f"{platform.machine()}, {os.cpu_count()} cores"


def table(rows: list[dict], cells: list[str]) -> str:
    lines = [
        "| cell | vehicle | flights | success | collisions | failsafes | stalls | process crashes |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for cell in cells:
        for fdm in sorted({r["fdm"] for r in rows}):
            group = [r for r in rows if r["cell"] == cell and r["fdm"] == fdm]
            if not group:
                continue
            n = len(group)
            count = {k: sum(r[k] for r in group) for k in ("success", "collided", "failsafe", "stall", "process_crash")}
            lines.append(
                f"| {cell} | {fdm} | {n} | {count['success']}/{n} ({100 * count['success'] / n:.0f} %) | "
                f"{count['collided']} | {count['failsafe']} | {count['stall']} | {count['process_crash']} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--matrix", choices=sorted(MATRICES), required=True)
    p.add_argument("--missions", default="five_obstacles,forest:seed=3000")
    p.add_argument("--fdm", default="jsbsim,simple")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--out", default=None)
    p.add_argument("--table", default=None, help="also write the table (markdown) to this file")
    p.add_argument("--cells", default=None, help="only the cells whose name contains this text")
    args = p.parse_args(argv)
    out = Path(args.out or f"runs/soak/{args.matrix}")
    out.mkdir(parents=True, exist_ok=True)
    results = out / "results.jsonl"
    done = [json.loads(line) for line in results.read_text().splitlines()] if results.exists() else []
    have = {(r["cell"], r["mission"], r["fdm"], r["seed"]) for r in done}
    cells = [c for c in MATRICES[args.matrix] if args.cells is None or args.cells in c[0]]
    missions = [m.strip() for m in args.missions.split(",") if m.strip()]
    # A generator spec holds commas itself: "forest:seed=3000" is one name; keys after it join it.
    joined: list[str] = []
    for m in missions:
        if joined and ":" in joined[-1] and "=" in m and ":" not in m:
            joined[-1] += "," + m
        else:
            joined.append(m)
    files = {m: mission_file(m, out) for m in joined}
    seeds = [int(s) for s in args.seeds.split(",")]
    fdms = [f.strip() for f in args.fdm.split(",")]
    wanted = {(c, m, f, s) for c, _ in cells for f in fdms for m in joined for s in seeds}
    total, flown = len(wanted), len(wanted & have)
    print(f"soak: {total} flights ({flown} done) on {cpu_model()}", flush=True)
    for cell, options in cells:
        for fdm in fdms:
            for mission in joined:
                for seed in seeds:
                    key = (cell, mission, fdm, seed)
                    if key in have:
                        continue
                    slug = f"{len(done):03d}"
                    row = {"cell": cell, "mission": mission, "fdm": fdm, "seed": seed, "options": options}
                    row.update(fly_once(files[mission], fdm, seed, options, out / "flights" / slug))
                    row["folder"] = str(out / "flights" / slug)
                    done.append(row)
                    have.add(key)
                    flown += 1
                    with results.open("a", encoding="utf-8") as f:
                        f.write(json.dumps(row) + "\n")
                    flags = [k for k in ("collided", "failsafe", "stall", "process_crash") if row[k]]
                    print(
                        f"soak: [{flown}/{total}] {cell} | {fdm} | {mission} | seed {seed}: "
                        f"{'success' if row['success'] else 'FAILED'} {' '.join(flags)} ({row['wall_s']} s)",
                        flush=True,
                    )
    text = table(done, [c for c, _ in cells])
    print(text)
    if args.table:
        Path(args.table).write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())
