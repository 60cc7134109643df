"""`dualtrack bench`: the bench (sitl/harness/bench.py) from the command line, with its JSON and its report
(sitl/harness/report.py). Exit status 0 when the bench ran, 2 on bad input (printed on stderr; nothing
flown), 1 when a worker failed (nothing written), 130 when it was interrupted (Ctrl-C or SIGTERM: the
workers are stopped, and the runs that finished are written, the JSON saying how many were planned)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from flight.exit_codes import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
from flight.mission import MissionError, with_sensor
from policies.brain import BrainConfig, learned_only, with_heuristic_form, without_governor
from policies.runtime import PolicyLoadError
from sitl.harness.bench import (
    AgentMaker,
    BenchInputError,
    collect_missions,
    complete_missions,
    parse_agents,
    run_bench,
    summary_lines,
    write_json,
)
from sitl.harness.paper_worlds import REPO
from sitl.harness.parallel import WorkerError, default_jobs, import_ray, stop_on_signals
from sitl.harness.report import write_report
from sitl.harness.sets import TEST_SET_WARNING, world_set
from sitl.runner import FDMS

MISSIONS_DIR = REPO / "missions"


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
        jobs = _jobs(args)
        paths, specs = _with_sets(args)
        missions = with_sensor_all(collect_missions(paths, specs), getattr(args, "sensor", None))
        base = None if getattr(args, "governor", True) else without_governor(BrainConfig())
        if getattr(args, "learned_only", False):
            base = learned_only(BrainConfig())
            guarded = [a for a in agents if a.endswith("-guarded")]
            if guarded:
                raise BenchInputError(
                    f"--learned-only flies no brake guard, and {', '.join(guarded)} fly inside it: bench them "
                    "without --learned-only"
                )
        if getattr(args, "heuristic", None) is not None:
            base = with_heuristic_form(base or BrainConfig(), args.heuristic)
        maker = AgentMaker(agents, args.models, missions[0].mission, base)
    except BenchInputError as exc:
        print(f"dualtrack bench: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except PolicyLoadError as exc:
        print(f"dualtrack bench: error: cannot load a policy: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT

    try:
        with stop_on_signals():
            result = run_bench(
                missions,
                agents,
                maker,
                fdm=args.fdm,
                seeds=args.seeds,
                progress=not args.no_progress,
                jobs=jobs,
                ray_address=getattr(args, "ray", None),
            )
    except WorkerError as exc:
        print(f"dualtrack bench: error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    if result.interrupted:
        print(
            f"dualtrack bench: interrupted: {len(result.runs)} of {result.planned} runs finished; writing those",
            file=sys.stderr,
        )
    if not result.runs:  # interrupted before any run finished: say so in the JSON, not an older file
        if args.json is not None:
            print(f"wrote {write_json(result, args.json)}")
        return EXIT_INTERRUPTED
    for line in summary_lines(result):
        print(line)
    if args.json is not None:
        print(f"wrote {write_json(result, args.json)}")
    if args.report is not None:
        figures = getattr(args, "report_figures", "all")
        reported = complete_missions(result)
        if not reported.missions:
            print("dualtrack bench: no mission has all its runs finished: no report", file=sys.stderr)
        else:
            if result.interrupted:
                print(f"the report holds the {len(reported.missions)} missions whose runs all finished")
            print(f"wrote {write_report(reported, args.report, generated_figures=figures)}")
    return EXIT_INTERRUPTED if result.interrupted else EXIT_OK


def with_sensor_all(missions: list, option: str | None) -> list:
    """Every mission flown with `--sensor OPTION` (flight.mission.with_sensor); BenchInputError if it is bad."""
    if not option:
        return missions
    try:
        return [dataclasses.replace(m, mission=with_sensor(m.mission, option)) for m in missions]
    except MissionError as exc:
        raise BenchInputError(f"invalid sensor: {exc}") from None


def _with_sets(args: argparse.Namespace) -> tuple[list[str], list[str]]:
    """The command line's missions and generator specs, with those of each `--set` (sitl.harness.sets)
    added; a test set is flown with a warning on stderr."""
    paths, specs = list(args.missions), list(args.generate or [])
    for name in getattr(args, "set", None) or []:
        try:
            chosen = world_set(name)
        except ValueError as exc:
            raise BenchInputError(f"--set: {exc}") from None
        paths += [str(MISSIONS_DIR / m) for m in chosen.missions]
        specs += list(chosen.specs)
        if chosen.role == "test":
            print(f"dualtrack bench: --set {name}: {TEST_SET_WARNING}", file=sys.stderr)
    return paths, specs


def _jobs(args: argparse.Namespace) -> int:
    """The worker processes (or a local Ray instance's CPUs) asked for; BenchInputError when it is not
    usable."""
    address = getattr(args, "ray", None)
    jobs = getattr(args, "jobs", None)
    if jobs is not None and jobs < 1:
        raise BenchInputError(f"--jobs must be an integer >= 1, got {jobs}")
    if address is not None:
        if not address.strip():
            raise BenchInputError("--ray is empty; expected local, auto or a head's HOST:PORT")
        if address.startswith("ray://"):
            raise BenchInputError("--ray: Ray Client (ray://) is not supported; run on a node of the cluster (auto)")
        if jobs is not None and address != "local":
            raise BenchInputError("--jobs sets the CPUs of a Ray instance started here (--ray local) only")
        try:
            import_ray()
        except WorkerError as exc:
            raise BenchInputError(str(exc)) from None
    return jobs if jobs is not None else default_jobs()
