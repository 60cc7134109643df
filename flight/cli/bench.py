"""`dualtrack bench`: the bench (sitl/harness/bench.py) from the command line, with its JSON and its report
(sitl/harness/report.py). Exit status 0 when the bench ran, 2 on bad input (printed on stderr; nothing
flown)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from flight.exit_codes import EXIT_BAD_INPUT, EXIT_OK
from policies.brain import BrainConfig, without_governor
from policies.runtime import PolicyLoadError
from sitl.harness.bench import (
    AgentMaker,
    BenchInputError,
    collect_missions,
    parse_agents,
    run_bench,
    summary_lines,
    write_json,
)
from sitl.harness.report import write_report
from sitl.runner import FDMS


def _check_outputs(args: argparse.Namespace) -> None:
    if args.json is not None and Path(args.json).is_dir():
        raise BenchInputError(f"--json {args.json!r} is a folder; it must name the JSON file to write")
    if args.report is not None and Path(args.report).exists() and not Path(args.report).is_dir():
        raise BenchInputError(f"--report {args.report!r} is a file; it must name a folder")


def bench_command(args: argparse.Namespace) -> int:
    """`dualtrack bench` from its parsed arguments (flight/cli/main.py). Exit status 0 when the bench ran,
    2 on bad input (printed on stderr; nothing flown)."""
    try:
        agents = parse_agents(args.agents)
        if args.seeds < 1:
            raise BenchInputError(f"--seeds must be an integer >= 1, got {args.seeds}")
        if args.fdm not in FDMS:
            raise BenchInputError(f"--fdm must be one of {', '.join(FDMS)}, got {args.fdm!r}")
        _check_outputs(args)
        missions = collect_missions(args.missions, args.generate or [])
        base = None if getattr(args, "governor", True) else without_governor(BrainConfig())
        maker = AgentMaker(agents, args.models, missions[0].mission, base)
    except BenchInputError as exc:
        print(f"dualtrack bench: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except PolicyLoadError as exc:
        print(f"dualtrack bench: error: cannot load a policy: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT

    result = run_bench(missions, agents, maker, fdm=args.fdm, seeds=args.seeds, progress=not args.no_progress)
    for line in summary_lines(result):
        print(line)
    if args.json is not None:
        print(f"wrote {write_json(result, args.json)}")
    if args.report is not None:
        figures = getattr(args, "report_figures", "all")
        print(f"wrote {write_report(result, args.report, generated_figures=figures)}")
    return EXIT_OK
