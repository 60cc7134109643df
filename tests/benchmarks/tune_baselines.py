"""Tune a baseline's gains on a validation set (issue 20, "fair baselines"): every combination of a grid of
`ApfConfig` or `MpcConfig` values is flown on every world of the set, as `dualtrack bench --set SET
--agents NAME --fdm FDM` flies it (seed 0, no start jitter, the mission's decision-core configuration),
and the combinations are ranked: most goals, then fewest collisions, then the lowest mean M_dev of the
runs that reached the goal. Only a validation set is accepted: the test sets choose nothing.

    OMP_NUM_THREADS=1 .venv/bin/python tests/benchmarks/tune_baselines.py apf \
        --grid slow_margin_m=0.5,1.0,1.5 --grid k_rep=0.03,0.06,0.12 --set validation-clutter --jobs 2

Prints a Markdown table (one row per combination, the defaults marked) and writes it with every run's
outcome to --json. The shipped defaults are changed by hand, from this table, with the table in
docs/RESULTS.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import multiprocessing as mp
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from flight.mission import brain_config  # noqa: E402
from policies.baselines import ApfConfig, MpcConfig, PotentialFieldAgent, SamplingMpcAgent  # noqa: E402
from policies.reference import Reference  # noqa: E402
from sitl.harness.bench import generated_missions  # noqa: E402
from sitl.harness.episode import fly  # noqa: E402
from sitl.harness.sets import world_set  # noqa: E402
from sitl.world import use_one_thread  # noqa: E402

AGENTS = {"apf": (PotentialFieldAgent, ApfConfig, "apf"), "optim": (SamplingMpcAgent, MpcConfig, "mpc")}


def parse_grid(items: list[str], config_type) -> dict[str, list]:
    """`KEY=V1,V2,...` items as {key: [values]} typed as the config's defaults; ValueError on a bad one."""
    defaults = config_type()
    grid: dict[str, list] = {}
    for item in items:
        key, _, values = item.partition("=")
        if not hasattr(defaults, key) or not values:
            raise ValueError(f"--grid {item!r}: expected KEY=V1,V2 with KEY a field of {config_type.__name__}")
        kind = type(getattr(defaults, key))
        grid[key] = [kind(v) for v in values.split(",")]
    return grid


_MISSIONS: list = []


def _init(specs: tuple[str, ...]) -> None:
    use_one_thread()
    _MISSIONS.extend(m.mission for spec in specs for m in generated_missions(spec))


def _fly(job: tuple[str, dict, int, str]) -> dict:
    name, values, index, fdm = job
    agent_type, config_type, keyword = AGENTS[name]
    mission = _MISSIONS[index]
    reference = Reference.from_mission(mission)
    agent = agent_type(reference, brain_config(mission), **{keyword: config_type(**values)})
    flown = fly(mission, agent, fdm, 0, agent_name=name)
    m = flown.metrics
    return {"world": mission.name, "end": flown.end_reason, "M_dev_m": m.M_dev_m, "success": bool(m.success)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("agent", choices=sorted(AGENTS))
    parser.add_argument("--grid", action="append", default=[], help="KEY=V1,V2,...: a field and its values")
    parser.add_argument("--set", default="validation-clutter", help="a validation set (sitl/harness/sets.py)")
    parser.add_argument("--fdm", choices=("simple", "jsbsim"), default="simple", help="the vehicle model flown")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--json", type=Path, help="write every combination's runs here")
    parser.add_argument("--limit", type=int, help="only the set's first N worlds (a smoke run, not a tuning)")
    args = parser.parse_args(argv)
    chosen = world_set(args.set)
    if chosen.role != "validation" or not chosen.specs:
        parser.error(f"--set {args.set!r} is not a validation set of generated worlds: the test sets choose nothing")
    _, config_type, _ = AGENTS[args.agent]
    grid = parse_grid(args.grid, config_type)
    keys = list(grid)
    combos = [dict(zip(keys, values, strict=True)) for values in itertools.product(*grid.values())] or [{}]
    count = sum(int(dict(i.split("=") for i in s.split(":", 1)[1].split(","))["count"]) for s in chosen.specs)
    if args.limit is not None:
        count = min(count, args.limit)
    defaults = config_type()
    rows, record = [], []
    with mp.get_context("spawn").Pool(args.jobs, initializer=_init, initargs=(chosen.specs,)) as pool:
        for values in combos:
            begin = time.perf_counter()
            runs = pool.map(_fly, [(args.agent, values, i, args.fdm) for i in range(count)], chunksize=4)
            ends = [r["end"] for r in runs]
            mdev = [r["M_dev_m"] for r in runs if r["success"] and math.isfinite(r["M_dev_m"])]
            row = {
                "values": values,
                "goals": ends.count("goal"),
                "collisions": ends.count("collision"),
                "timeouts": ends.count("timeout"),
                "mean_M_dev_m": sum(mdev) / len(mdev) if mdev else None,
                "wall_s": round(time.perf_counter() - begin, 1),
                "default": all(getattr(defaults, k) == v for k, v in values.items()),
            }
            rows.append(row)
            record.append({**row, "runs": runs})
            print(json.dumps(row), flush=True)
    rows.sort(key=lambda r: (-r["goals"], r["collisions"], r["mean_M_dev_m"] or math.inf))
    print(f"\n{args.agent} on {args.set} ({count} worlds, the `{args.fdm}` vehicle), best first:\n")
    print("| " + " | ".join(keys) + " | goals | collisions | timeouts | mean M_dev (goal) |")
    print("| " + " | ".join("---:" for _ in keys) + " | ---: | ---: | ---: | ---: |")
    for r in rows:
        cells = [f"{r['values'][k]:g}" for k in keys]
        mark = " (default)" if r["default"] else ""
        mdev = f"{r['mean_M_dev_m']:.2f} m" if r["mean_M_dev_m"] is not None else "-"
        print(f"| {' | '.join(cells)}{mark} | {r['goals']} | {r['collisions']} | {r['timeouts']} | {mdev} |")
    if args.json:
        args.json.write_text(json.dumps({"agent": args.agent, "set": args.set, "fdm": args.fdm,
                                         "defaults": dataclasses.asdict(defaults), "combinations": record},
                                        indent=1))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
