"""Benchmark (not a test): the soak of the brake guard's safety envelope with adversarial commands.

    .venv/bin/python tests/benchmarks/envelope_soak.py [--worlds 200] [--first-seed 9000] [--fdm jsbsim]
        [--agents push,random] [--duration-s 30] [--kind mixed:density=6] [--guard on|off] [--json OUT]

Generated worlds (`sitl.harness.generate`, `KIND,seed=S` for S = first_seed ...; by default boxes and cylinders at
twice the bench's clutter, so that every run meets obstacles; the default 9000- range is
neither the test worlds' 1000- nor the validation worlds' 3000- and 7000-), each flown by each
adversary of `sitl.harness.adversary` (full speed at the nearest point; random commands) for duration_s after
the climb, through `sitl.harness.episode.fly` (the bench's runner), with the shipped guard (`--guard off`: no
guard, the control). Prints a line per world that collided and a markdown summary: runs, collisions,
the smallest clearance, the share of steps the guard changed, wall time. Exit status 0 when no run
collided, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

from sitl.harness.adversary import ADVERSARIES, soak


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--worlds", type=int, default=200)
    parser.add_argument("--first-seed", type=int, default=9000)
    parser.add_argument("--kind", default="mixed:density=6", help="a generator spec without its seed")
    parser.add_argument("--fdm", default="jsbsim", choices=("jsbsim", "simple"))
    parser.add_argument("--agents", default=",".join(ADVERSARIES))
    parser.add_argument("--duration-s", type=float, default=30.0)
    parser.add_argument("--guard", default="on", choices=("on", "off"))
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    agents = [a for a in args.agents.split(",") if a]
    start = time.perf_counter()
    rows = soak(
        args.kind,
        range(args.first_seed, args.first_seed + args.worlds),
        args.fdm,
        agents,
        args.duration_s,
        args.guard == "on",
        log=lambda s: print(s, flush=True),
    )
    wall = time.perf_counter() - start
    print(f"\nMachine: {platform.platform()}, {platform.processor() or platform.machine()}, cpu_count {os.cpu_count()}")
    print(
        f"{args.worlds} worlds {args.kind} seeds {args.first_seed}..{args.first_seed + args.worlds - 1}, {args.fdm}, "
        f"guard {args.guard}, {args.duration_s:.0f} s each, {wall:.0f} s wall\n"
    )
    print("| agent | runs | collisions | smallest clearance m | clearance p5 m | steps guarded |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name in agents:
        mine = [r for r in rows if r[1] == name]
        clear = np.array([r[3] for r in mine])
        print(
            f"| {name} | {len(mine)} | {sum(r[2] for r in mine)} | {clear.min():.3f} | {np.percentile(clear, 5):.3f} | "
            f"{100 * np.mean([r[4] for r in mine]):.1f} % |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "args": vars(args), "wall_s": wall}, f, indent=1)
    return 1 if any(r[2] for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
