"""Evaluate agents on generated worlds, the decision core's acceptance figures (issue "decision core"):

    python -m sitl.harness.evaluate_worlds --worlds 200 --agents dual,single --json runs/eval/worlds.json

World i (0-based) is `forest:seed=S` for even i and `mixed:seed=S` for odd i, S = first_seed + i // 2,
with the generators' default densities (sitl.harness.generate): cylinders around a straight 20 m reference, and
boxes and cylinders around a curved one. Training never sees these worlds (it draws its own curriculum
worlds in policies.training.envs, and generate.py is not used there). The default first seed, 20000, with the
default 200 worlds, is the validation set (sitl/harness/sets.py: `dualtrack bench --set validation` flies the
same worlds); --first-seed 30000 is the test set, to be flown once per release. Seeds 1000-1049, the
default before the sets, are retired. Each world is flown once per agent by `sitl.harness.episode.fly`, the
bench's in-process flight, on the `simple` vehicle model (or --fdm jsbsim) at the reference's 1 m/s,
with the LiDAR seeded by the world index.

Ablations of the switch: `--switch naive` (the paper's a_simple, no look-ahead) and `--lookahead-w W`.
Stuck = the episode timed out (neither goal nor collision). Prints a Markdown table (success and
collision rates with 95 % Wilson intervals, stuck, mean M_dev and T_exec of the successful runs, mean
switches, and the medians over runs of each run's step-time p50 and p99) and
writes every run's metrics to --json. Exit status 2 on bad input (an unknown agent, a bad model file).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from flight.exit_codes import EXIT_BAD_INPUT, EXIT_OK
from perception.heuristic import FORMS
from policies.brain import BrainConfig, learned_only, with_governor, with_heuristic_form, without_governor
from policies.governor import GovernorConfig
from policies.guard import GuardConfig
from policies.reference import Reference
from policies.runtime import PolicyLoadError
from sitl.harness.bench import AgentMaker
from sitl.harness.episode import fly
from sitl.harness.generate import generate
from sitl.harness.stats import summarize
from sitl.world import World

AGENTS = ("dual", "single")


def world_spec(index: int, first_seed: int) -> tuple[str, dict]:
    """The generator kind and parameters of world `index`."""
    return ("forest" if index % 2 == 0 else "mixed"), {"seed": first_seed + index // 2}


def table(summaries: dict[str, dict]) -> str:
    """A Markdown table of summaries keyed by row label."""
    lines = [
        "| agent | runs | success (95 % CI) | collisions (95 % CI) | stuck | M_dev m | T_exec s | switches "
        "| step ms p50 / p99 |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for label, s in summaries.items():
        lines.append(
            f"| {label} | {s['runs']} | {s['success']:.1%} ({s['success_ci95'][0]:.1%}-{s['success_ci95'][1]:.1%}) "
            f"| {s['collided']:.1%} ({s['collided_ci95'][0]:.1%}-{s['collided_ci95'][1]:.1%}) | {s['stuck']:.1%} "
            f"| {s['M_dev_m']:.3f} | {s['T_exec_s']:.1f} | {s['switches']:.1f} "
            f"| {s['step_ms_p50']:.2f} / {s['step_ms_p99']:.2f} |"
        )
    return "\n".join(lines)


def evaluate_worlds(
    agents: list[str],
    worlds: int,
    first_seed: int = 20000,
    models_dir: str | None = None,
    fdm: str = "simple",
    config: BrainConfig | None = None,
    progress: bool = True,
) -> tuple[dict[str, dict], list[dict]]:
    """Fly every world with every agent; returns (summary per agent, run records)."""
    config = config or BrainConfig()
    records: list[dict] = []
    t0 = time.perf_counter()
    maker = None  # the policy files are loaded once, with the first world
    for i in range(worlds):
        kind, params = world_spec(i, first_seed)
        mission = generate(kind, params)
        world = World.from_mission(mission)
        reference = Reference.from_mission(mission)
        maker = maker or AgentMaker(agents, models_dir, mission, config)
        for name in agents:
            agent = maker.make(name, mission, reference)
            result = fly(mission, agent, fdm=fdm, seed=i, agent_name=name, world=world)
            records.append({**result.metrics.to_dict(), "end_reason": result.end_reason, "world": i, "kind": kind})
        if progress:
            done = [r for r in records if r["world"] <= i]
            rates = ", ".join(f"{a} {np.mean([r['success'] for r in done if r['agent'] == a]):.0%}" for a in agents)
            elapsed_s = time.perf_counter() - t0
            print(f"\rworld {i + 1}/{worlds} ({elapsed_s:.0f} s): success {rates}", end="", file=sys.stderr)
    if progress:
        print(file=sys.stderr)
    return {a: summarize([r for r in records if r["agent"] == a]) for a in agents}, records


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--worlds", type=int, default=200, help="worlds to fly, forest and mixed in turn (default %(default)s)"
    )
    parser.add_argument("--agents", default="dual,single", help="comma-separated: dual, single")
    parser.add_argument(
        "--first-seed", type=int, default=20000, help="default: the validation set (sitl/harness/sets.py)"
    )
    parser.add_argument("--models", default=None, help="folder of trt.onnx, cva.onnx, single.onnx")
    parser.add_argument(
        "--fdm", choices=("simple", "jsbsim"), default="simple", help="vehicle model (default %(default)s)"
    )
    parser.add_argument(
        "--switch",
        choices=("lookahead", "naive"),
        default="lookahead",
        help="the switch: the paper's look-ahead over w steps, or naive (S_col now only); default %(default)s",
    )
    parser.add_argument(
        "--lookahead-w",
        type=int,
        default=BrainConfig().lookahead_w,
        help="the switch's look-ahead w, 0.04 s steps (default %(default)s, BrainConfig.lookahead_w)",
    )
    parser.add_argument(
        "--switch-radius",
        type=float,
        default=None,
        help="the switch's collision cone, metres (default policies.brain.SWITCH_RADIUS_M)",
    )
    parser.add_argument(
        "--guard", choices=("on", "off"), default="on", help="the brake guard (policies.guard) on every command"
    )
    parser.add_argument(
        "--learned-only",
        action="store_true",
        help="the policies as trained: no guard, no slide, no governor (policies.brain.learned_only; overrides "
        "--guard and --governor)",
    )
    parser.add_argument(
        "--governor",
        choices=("on", "off"),
        default="on",
        help="the deviation governor (policies.governor) on the dual agent's commands and pi_cva's rejoin lead "
        "capped (the default), or neither (the decision core as shipped before the governor)",
    )
    parser.add_argument(
        "--pass-radius",
        type=float,
        default=GovernorConfig().pass_radius_m,
        help="the governor's pass radius, metres (GovernorConfig.pass_radius_m)",
    )
    parser.add_argument(
        "--heuristic",
        choices=FORMS,
        help="the switch's collision heuristic: azimuth (Algorithm 1) or 3d (perception.heuristic); default the "
        "decision core's",
    )
    parser.add_argument("--json", default=None, help="write every run's metrics and the summaries here")
    parser.add_argument("--no-progress", action="store_true", help="no progress line on stderr")
    args = parser.parse_args(argv)
    agents = [a.strip() for a in args.agents.split(",") if a.strip()]
    bad = [a for a in agents if a not in AGENTS]
    radii_ok = (args.switch_radius is None or 0.0 < args.switch_radius < 5.0) and 0.0 < args.pass_radius < 5.0
    if bad or not agents or args.worlds < 1 or args.lookahead_w < 0 or not radii_ok:
        print(
            f"error: agents must be among {', '.join(AGENTS)}, --worlds >= 1, --lookahead-w >= 0, "
            "0 < --switch-radius < 5, 0 < --pass-radius < 5",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    config = BrainConfig(
        lookahead_w=args.lookahead_w,
        naive_switch=args.switch == "naive",
        guard=GuardConfig() if args.guard == "on" else None,
    )
    if args.governor == "on":
        config = with_governor(config, GovernorConfig(pass_radius_m=args.pass_radius))
    else:
        config = without_governor(config)
    if args.learned_only:
        config = learned_only(config)
    if args.switch_radius is not None:
        config = dataclasses.replace(
            config, heuristic=dataclasses.replace(config.heuristic, vehicle_radius_m=args.switch_radius)
        )
    if args.heuristic is not None:
        config = with_heuristic_form(config, args.heuristic)
    args.heuristic = config.heuristic.form  # the form flown, in the JSON's args
    args.switch_radius = config.heuristic.vehicle_radius_m  # the cone flown, in the JSON's args
    try:
        summaries, records = evaluate_worlds(
            agents, args.worlds, args.first_seed, args.models, args.fdm, config, not args.no_progress
        )
    except PolicyLoadError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    label = {"dual": f"dual ({'naive switch' if config.naive_switch else f'look-ahead w = {config.lookahead_w}'})"}
    print(table({label.get(a, a): s for a, s in summaries.items()}))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        out = {"args": vars(args), "summaries": summaries, "runs": records}
        Path(args.json).write_text(json.dumps(out, indent=1, allow_nan=True))
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
