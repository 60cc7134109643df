"""`dualtrack bench`: agents flown on many missions in one process, faster than real time, with the
metrics of DESIGN.md for every run.

    dualtrack bench MISSION_OR_DIR... [--agents dual,single,optim,apf] [--fdm simple|jsbsim] [--seeds N]
                    [--generate SPEC ...] [--json OUT] [--report DIR] [--models DIR] [--no-progress]
                    [--jobs N] [--ray local|auto|ADDRESS]

Missions: mission files, folders (every `*.yaml` directly inside, sorted by name; sub-folders such as
`missions/data` are not read), and the generated worlds of each `--generate KIND:key=value,...`
(`sitl.harness.generate`). A spec may hold `count=N` (taken out here, before the generator reads the spec): N
worlds with the generator seeds seed, seed + 1, ..., seed + N - 1 (default 1). Every mission is flown
by every agent `--seeds N` times through `sitl.harness.episode.fly`, the runner of the tests and the evaluation,
in this order: missions as given (files, then folders' files, then generated worlds, in command-line
order), agents as given, seeds 0 .. N-1. Run k's seed is k: it seeds the LiDAR's noise and dropout and a
random horizontal start offset of at most `START_JITTER_M` (0.1 m) when N > 1 (none when N = 1, so that a
one-seed bench flies exactly the mission). Each mission's World is built once and shared by its runs.

Agents: "dual" (Brain: trt.onnx and cva.onnx) and "single" (single.onnx) from `--models` (default the
shipped policies/models) via `policies.brain.load_agent`, "optim" and "apf" via
`policies.baselines.make_baseline`; every agent runs under the mission's speed limit
(`BrainConfig.max_speed_mps` = `vehicle.max_speed_mps`). Policy files are loaded once; each mission gets
fresh agents on them (an ONNX session keeps no state between calls, and `fly` resets the agent).

Where the runs fly: `--jobs N` local worker processes (default one per core, at most one per run; 1: in
this process), or Ray tasks (`--ray`), through sitl.harness.parallel. A worker is warmed once (`BenchWorker`:
the policy files loaded, every agent built, which compiles or loads the decision core's kernels) and flies
any run it is given exactly as the serial bench would: a run depends only on its mission, agent, seed and
vehicle model, so the results are the same, bit for bit, and in the same order, however they were spread
(the timings aside). Missions travel with their mesh files' bytes and the policy files as bytes (nothing
assumes a shared filesystem). Ctrl-C stops every worker; the runs that finished are written, in order, and
the JSON then says so (`"interrupted": {"planned_runs": N, "finished_runs": K}`; exit status 130).

Bad input is refused with exit status 2 before anything is flown: every mission is loaded and every
generator spec built, and every policy file an agent needs is loaded and checked, first. A bench that
ran exits 0 whatever the agents scored (the scores are its output, not its verdict).

Output: `--json OUT` writes `{"runs": [run, ...], "extra": [info, ...]}`: each run exactly the metric keys of
DESIGN.md plus mission, agent and seed (`sitl.harness.metrics.RUN_KEYS`); `extra` is parallel to `runs` and
holds what the contract does not (end_reason, the source, the vehicle model, wall seconds, simulated seconds
and the realtime factor, and the control steps flown with those whose command the brake guard or the deviation
governor changed: `steps`, `guarded_steps`, `governed_steps`; the steps per acting policy, `acting_steps`, and
the one acting at the last step, `acting_at_end`: who was flying when a run collided). The same command gives
the same file, byte for byte, but for the timings: step_ms_p50/p99 in runs and wall_s/realtime_factor in
extra. `--report DIR` writes `DIR/results.md` and a figure per mission (`sitl.harness.report`; with
`--report-figures failures`, a generated world gets one only when the first agent listed failed it). stdout
gets a line per mission and agent and the bench's realtime factor (simulated seconds of all runs, climbs
included, over the wall seconds of the flying, from the first World built to the last run's end)."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import math
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flight.mission import Mission, MissionError, Problem, brain_config, load_mission
from policies.baselines import make_baseline
from policies.brain import MODELS_DIR, Brain, BrainConfig, SingleAgent, is_learned_only, load_agent
from policies.reference import Reference
from sitl.harness.episode import Agent, EpisodeResult, fly
from sitl.harness.generate import format_spec, generate, parse_generate_spec
from sitl.harness.metrics import AGENTS, RUN_KEYS
from sitl.harness.parallel import MissionBundle, make_pool, scratch_folder
from sitl.world import World, use_one_thread

START_JITTER_M = 0.1  # the start offset's largest radius when a mission is flown with several seeds, m
TIMING_KEYS = ("step_ms_p50", "step_ms_p99")  # the runs' only keys that differ between identical benches
POLICY_AGENTS = ("dual", "single")  # the agents that need policy files
POLICY_FILES = {"dual": ("trt.onnx", "cva.onnx"), "single": ("single.onnx",)}  # in the models folder
WORLDS_KEPT = 4  # Worlds a bench worker keeps built (its runs come mostly in mission order)


class BenchInputError(ValueError):
    """Bad input to the bench (not a mission file's content: that is a MissionError). `str()` is the
    user-facing message, one line per problem."""


@dataclass(frozen=True)
class BenchMission:
    """One mission of a bench. source: the file it was read from, or the canonical generator spec (with
    the world's own seed) it was built from; generated: whether it came from `--generate`."""

    mission: Mission
    source: str
    generated: bool

    @property
    def name(self) -> str:
        return self.mission.name


@dataclass(frozen=True)
class FlownTrack:
    """What a report draws of one run: positions (M + 1, 3) NED m, the true state at every control step
    from the start point on, then the last sample of the flight; policy (M + 1,) the acting label of
    each control step (the last one repeated for the final sample)."""

    positions_ned: np.ndarray
    policy: tuple[str, ...]


@dataclass(frozen=True)
class BenchRun:
    """One flown run: metrics (exactly `sitl.harness.metrics.RUN_KEYS`) and what the contract does not hold."""

    metrics: dict
    end_reason: str
    source: str
    fdm: str
    wall_s: float
    flight_time_s: float  # simulated seconds from the spawn to the end, the climb included
    steps: int = 0  # control steps flown
    guarded_steps: int = 0  # of them, those whose command the brake guard lowered
    governed_steps: int = 0  # and those the deviation governor lowered
    acting_steps: tuple[tuple[str, int], ...] = ()  # control steps per acting label, sorted by label
    acting_at_end: str = ""  # the label acting at the last control step ("" when none was flown)

    def extra(self) -> dict:
        """The run's entry of the JSON's `extra` list."""
        return {
            "mission": self.metrics["mission"],
            "agent": self.metrics["agent"],
            "seed": self.metrics["seed"],
            "end_reason": self.end_reason,
            "source": self.source,
            "fdm": self.fdm,
            "flight_time_s": self.flight_time_s,
            "wall_s": self.wall_s,
            "realtime_factor": self.flight_time_s / self.wall_s if self.wall_s > 0.0 else None,
            "steps": self.steps,
            "guarded_steps": self.guarded_steps,
            "governed_steps": self.governed_steps,
            "acting_steps": dict(self.acting_steps),
            "acting_at_end": self.acting_at_end,
        }


@dataclass
class BenchResult:
    """Everything a bench flew. tracks: the first seed's (seed 0) flown track per (mission name, agent),
    for the figures. wall_s: wall-clock seconds of the flying (Worlds built, agents made, runs flown)."""

    missions: list[BenchMission]
    agents: list[str]
    seeds: int
    fdm: str
    runs: list[BenchRun] = field(default_factory=list)
    tracks: dict[tuple[str, str], FlownTrack] = field(default_factory=dict)
    wall_s: float = 0.0
    governor: bool = True  # the dual agent flew with the deviation governor (the default; `--no-governor`)
    learned_only: bool = False  # the policies flew with no guard and no governor (`--learned-only`)
    heuristic_form: str = "azimuth"  # the switch's collision heuristic (`--heuristic`: perception.heuristic)
    planned: int = 0  # runs the bench was to fly: more than len(runs) when it was interrupted
    workers: str = "serial"  # where the runs were flown: "serial", "N processes", "ray ADDRESS (N CPUs)"

    @property
    def interrupted(self) -> bool:
        """Whether the bench was stopped (Ctrl-C) before every run was flown: `runs` are those that finished."""
        return len(self.runs) < self.planned

    @property
    def simulated_s(self) -> float:
        """Simulated seconds of all runs, each from the spawn to its end."""
        return float(sum(r.flight_time_s for r in self.runs))

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall-clock second of the whole bench (inf if no time passed)."""
        return self.simulated_s / self.wall_s if self.wall_s > 0.0 else math.inf

    def to_json(self) -> dict:
        """`{"runs": [...], "extra": [...]}` (see the module docstring); strict JSON: non-finite numbers
        (which the metrics do not produce) would be written as null."""
        out = {
            "runs": [_finite(r.metrics) for r in self.runs],
            "extra": [_finite(r.extra()) for r in self.runs],
        }
        if self.interrupted:  # only then: a complete bench's file is the same whatever flew it
            out["interrupted"] = {"planned_runs": self.planned, "finished_runs": len(self.runs)}
        return out


def _finite(record: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in record.items()}


# ---------------------------------------------------------------------------------------------------
# Input


def parse_agents(text: str) -> list[str]:
    """`dual,single,optim,apf` -> the agents in the order given, repeats dropped. BenchInputError on an
    unknown or empty name."""
    names = [a.strip() for a in text.split(",")]
    if not any(names):
        raise BenchInputError(f"--agents is empty; expected a comma-separated list of {', '.join(AGENTS)}")
    bad = [a for a in names if a not in AGENTS]
    if bad:
        raise BenchInputError(
            f"unknown agent{'s' if len(bad) > 1 else ''} {', '.join(repr(a) for a in bad)} in --agents {text!r}; "
            f"expected a comma-separated list of {', '.join(AGENTS)}"
        )
    return list(dict.fromkeys(names))


def split_count(spec: str) -> tuple[str, int]:
    """A `--generate` spec without its `count=N` item, and N (1 when absent). BenchInputError when N is
    not an integer >= 1 or is given twice; everything else is left to `parse_generate_spec`."""
    kind, colon, rest = spec.strip().partition(":")
    items, counts = [], []
    for item in rest.split(",") if rest.strip() else ():
        key, _, value = item.partition("=")
        if key.strip() == "count":
            counts.append(value.strip())
        else:
            items.append(item)
    if len(counts) > 1:
        raise BenchInputError(f"--generate {spec!r}: key 'count' given twice")
    if not counts:
        return spec, 1
    if not (counts[0].lstrip("+").isdigit() and int(counts[0]) >= 1):
        raise BenchInputError(
            f"--generate {spec!r}: count={counts[0]!r} is not an integer >= 1 (the number of worlds, with "
            "generator seeds seed, seed + 1, ...)"
        )
    return kind + colon + ",".join(items), int(counts[0])


def generated_missions(spec: str) -> list[BenchMission]:
    """The worlds of one `--generate` spec (see the module docstring). BenchInputError with the
    generator's message on a bad spec or a world that cannot be drawn."""
    text, count = split_count(spec)
    try:
        kind, params = parse_generate_spec(text)
        worlds = []
        for i in range(count):
            world_params = {**params, "seed": int(params["seed"]) + i}
            worlds.append(BenchMission(generate(kind, world_params), format_spec(kind, world_params), True))
    except ValueError as exc:  # pydantic's ValidationError among them: one bounded line
        from flight.safe_yaml import one_line

        raise BenchInputError(one_line(f"--generate {spec!r}: {exc}", 500)) from None
    return worlds


def mission_files(path: str | Path) -> list[Path]:
    """The mission files a command-line path stands for: itself, or a folder's `*.yaml` (directly
    inside, sorted). MissionError when it does not exist or a folder holds none."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.glob("*.yaml") if p.is_file())
        if not files:
            raise MissionError(str(path), [Problem("", "no *.yaml mission files directly in this folder")])
        return files
    if not path.exists():
        raise MissionError(str(path), [Problem("", "no such mission file or folder")])
    return [path]


def collect_missions(paths: Sequence[str], specs: Sequence[str]) -> list[BenchMission]:
    """Load every mission of the command line (see the module docstring), all of them before returning.

    The same file (or generator spec) given twice is flown once. Raises BenchInputError with every
    problem found: the messages of the MissionErrors and generator errors, and two missions of one name
    from different sources (names key the results and the figures)."""
    problems: list[str] = []
    missions: list[BenchMission] = []
    seen: dict[str, str] = {}  # name -> source
    files: list[Path] = []
    for raw in paths:
        try:
            files += mission_files(raw)
        except MissionError as exc:
            problems.append(f"invalid mission: {exc}")
    loaded: list[BenchMission] = []
    done_files: set[Path] = set()
    for file in files:
        resolved = file.resolve()
        if resolved in done_files:
            continue
        done_files.add(resolved)
        try:
            loaded.append(BenchMission(load_mission(file), str(file), False))
        except MissionError as exc:
            problems.append(f"invalid mission: {exc}")
    for spec in specs:
        try:
            loaded += generated_missions(spec)
        except BenchInputError as exc:
            problems.append(str(exc))
    for item in loaded:
        other = seen.get(item.name)
        if other == item.source:
            continue
        if other is not None:
            problems.append(
                f"two missions are named {item.name!r} ({other} and {item.source}); a bench keys its results by "
                "mission name, so names must differ"
            )
            continue
        seen[item.name] = item.source
        missions.append(item)
    if problems:
        raise BenchInputError("\n".join(problems))
    if not missions:
        raise BenchInputError("no missions: give mission files or folders, or --generate SPEC")
    return missions


def config_for(mission: Mission, base: BrainConfig | None = None) -> BrainConfig:
    """The decision core's configuration for a mission: `base` (default BrainConfig()) under the
    mission's speed limit, with its sensor's near-field memory (flight.mission.brain_config)."""
    return brain_config(mission, base)


class AgentMaker:
    """Makes each mission's agents from policy files loaded once.

    Construction loads and checks every policy file that `agents` need (PolicyLoadError on a missing,
    corrupt or mismatched one), through `load_agent`, so that a bench refuses a bad model folder before
    it flies anything."""

    def __init__(
        self, agents: Sequence[str], models_dir: str | Path | None, probe: Mission, base: BrainConfig | None = None
    ):
        self.agents = list(agents)
        self.base = base
        self.models_dir = Path(models_dir) if models_dir is not None else MODELS_DIR
        reference = Reference.from_mission(probe)
        self._loaded = {
            name: load_agent(name, reference, models_dir, config_for(probe, base))
            for name in agents
            if name in POLICY_AGENTS
        }

    def make(self, name: str, mission: Mission, reference: Reference) -> Agent:
        """A fresh agent `name` for one mission's reference and speed limit (`base` otherwise)."""
        config = config_for(mission, self.base)
        loaded = self._loaded.get(name)
        if isinstance(loaded, Brain):
            return Brain(reference, loaded.trt, loaded.cva, config)
        if isinstance(loaded, SingleAgent):
            return SingleAgent(reference, loaded.policy, config)
        return make_baseline(name, reference, config)

    def policy_files(self) -> tuple[tuple[str, bytes], ...]:
        """The bytes of the policy files the agents need (file name, bytes), for workers elsewhere: the bytes
        that were loaded and checked here, not the files read again (they may have changed since)."""
        files = []
        for name, loaded in self._loaded.items():
            models = (loaded.trt, loaded.cva) if isinstance(loaded, Brain) else (loaded.policy,)
            files += [(file, model.model_bytes) for file, model in zip(POLICY_FILES[name], models, strict=True)]
        return tuple(files)


# ---------------------------------------------------------------------------------------------------
# Workers: the same runs in other processes, or on other machines


@dataclass(frozen=True)
class BenchPayload:
    """What a bench worker needs, as values and bytes (it may be on another machine): the missions with
    their meshes and where they came from, the agents, the policy files, the decision core's base
    configuration, the vehicle model and the start jitter."""

    missions: tuple[MissionBundle, ...]
    sources: tuple[str, ...]  # each mission's BenchMission.source, for its runs
    agents: tuple[str, ...]
    policy_files: tuple[tuple[str, bytes], ...]
    base: BrainConfig | None
    fdm: str
    jitter_m: float


@dataclass(frozen=True)
class RunItem:
    """One run of a bench: mission (an index into the payload's), agent and seed."""

    mission: int
    agent: str
    seed: int


@dataclass(frozen=True)
class RunOutcome:
    """What a worker sends back of one run: the run, and seed 0's flown track for the figures."""

    run: BenchRun
    track: FlownTrack | None


class BenchWorker:
    """A warmed bench worker (sitl.harness.parallel): built once per process from a BenchPayload, with its
    policy files written to a private folder and loaded, every agent built once on the first mission
    (which compiles or loads the decision core's kernels) and that mission's World built; then `run`
    flies one RunItem, exactly as the serial bench does (each run is seeded on its own)."""

    def __init__(self, payload: BenchPayload):
        use_one_thread()  # one worker per core: Open3D on this worker's one
        self.payload = payload
        folder = scratch_folder("dualtrack-bench-")
        models = folder / "models"
        models.mkdir()
        for name, data in payload.policy_files:
            (models / name).write_bytes(data)
        self._folder = folder
        self._missions: dict[int, Mission] = {}
        self._worlds: dict[int, World] = {}
        first = self.mission(0)
        self.maker = AgentMaker(payload.agents, models, first, payload.base)
        reference = Reference.from_mission(first)
        for name in payload.agents:
            self.maker.make(name, first, reference)
        self.world(0)

    def mission(self, index: int) -> Mission:
        if index not in self._missions:
            self._missions[index] = self.payload.missions[index].unpack(self._folder)
        return self._missions[index]

    def world(self, index: int) -> World:
        if index not in self._worlds:
            while len(self._worlds) >= WORLDS_KEPT:
                self._worlds.pop(next(iter(self._worlds)))
            self._worlds[index] = World.from_mission(self.mission(index))
        return self._worlds[index]

    def run(self, item: RunItem) -> RunOutcome:
        mission = self.mission(item.mission)
        agent = self.maker.make(item.agent, mission, Reference.from_mission(mission))
        flown = fly(
            mission,
            agent,
            self.payload.fdm,
            item.seed,
            start_jitter_m=self.payload.jitter_m,
            agent_name=item.agent,
            world=self.world(item.mission),
        )
        return _outcome(flown, item.seed, self.payload.sources[item.mission], self.payload.fdm)


# ---------------------------------------------------------------------------------------------------
# Flying


def _track(result: EpisodeResult) -> FlownTrack:
    positions = np.vstack([result.step_positions_ned.reshape(-1, 3), result.positions_ned[-1:]])
    policy = tuple(result.policy) + (result.policy[-1] if result.policy else "hold",)
    return FlownTrack(positions, policy)


@contextlib.contextmanager
def _progress(enabled: bool, total: int) -> Iterator:
    """A rich progress bar on stderr, one tick per finished run (whichever worker flew it); yields
    advance(description), a no-op when disabled. When stderr is not a terminal (a CI log, a pipe), a line
    per finished run instead: `bench: K/N DESCRIPTION`."""
    if not enabled:
        yield lambda description: None
        return
    if not sys.stderr.isatty():
        count = itertools.count(1)
        yield lambda description: print(f"bench: {next(count)}/{total} {description}", file=sys.stderr, flush=True)
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=Console(stderr=True),
    ) as bar:
        task = bar.add_task("bench", total=total)
        yield lambda description: bar.update(task, advance=1, description=description)


def _outcome(flown: EpisodeResult, seed: int, source: str, fdm: str) -> RunOutcome:
    metrics = flown.metrics.to_dict()
    if tuple(metrics) != RUN_KEYS:  # the contract, in its order: never write another shape
        raise RuntimeError(f"run metrics have keys {tuple(metrics)}, the contract is {RUN_KEYS}")
    run = BenchRun(
        metrics,
        flown.end_reason,
        source,
        fdm,
        flown.wall_s,
        flown.flight_time_s,
        steps=len(flown.policy),
        guarded_steps=flown.guarded_steps,
        governed_steps=flown.governed_steps,
        acting_steps=tuple(sorted(_counts(flown.policy).items())),
        acting_at_end=flown.policy[-1] if flown.policy else "",
    )
    return RunOutcome(run, _track(flown) if seed == 0 else None)


def bench_items(missions: Sequence[BenchMission], agents: Sequence[str], seeds: int) -> list[RunItem]:
    """Every run of a bench, in the bench's order (missions, then agents, then seeds)."""
    return [RunItem(m, a, s) for m in range(len(missions)) for a in agents for s in range(seeds)]


def run_bench(
    missions: Sequence[BenchMission],
    agents: Sequence[str],
    maker: AgentMaker,
    *,
    fdm: str = "simple",
    seeds: int = 1,
    progress: bool = False,
    jobs: int = 1,
    ray_address: str | None = None,
) -> BenchResult:
    """Fly every mission with every agent, seeds 0 .. seeds - 1 (see the module docstring).

    jobs = 1 and no ray_address: in this process, one run after the other. Otherwise the runs go to `jobs`
    local worker processes, or to Ray (ray_address: "local", "auto" or a cluster's address; jobs is then a
    local instance's CPUs), through sitl.harness.parallel; the result is the same, in the same order.
    Ctrl-C (KeyboardInterrupt) stops the workers and returns the runs that finished, in order
    (`BenchResult.interrupted`)."""
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    jitter_m = START_JITTER_M if seeds > 1 else 0.0
    base = maker.base or BrainConfig()
    result = BenchResult(
        list(missions),
        list(agents),
        seeds,
        fdm,
        governor=base.governor is not None,
        learned_only=is_learned_only(base),
        heuristic_form=base.heuristic.form,
    )
    items = bench_items(missions, agents, seeds)
    result.planned = len(items)
    start = time.perf_counter()
    with _progress(progress, len(items)) as advance:
        try:
            if ray_address is None and min(jobs, len(items)) <= 1:  # one worker: this process is one
                _run_serial(result, maker, jitter_m, advance)
            else:
                _run_workers(result, maker, items, jitter_m, advance, jobs, ray_address)
        except KeyboardInterrupt:  # the runs that finished are the result; the caller says it was cut short
            pass
    result.wall_s = time.perf_counter() - start
    return result


def _add_run(result: BenchResult, item: RunItem, outcome: RunOutcome) -> BenchRun:
    """The outcome's run, its track kept for the figures."""
    if outcome.track is not None:
        result.tracks[(result.missions[item.mission].name, item.agent)] = outcome.track
    return outcome.run


def _run_serial(result: BenchResult, maker: AgentMaker, jitter_m: float, advance) -> None:
    """In this process: each mission's World built once, each agent made once per mission."""
    for m, item in enumerate(result.missions):
        mission = item.mission
        world = World.from_mission(mission)
        reference = Reference.from_mission(mission)
        for name in result.agents:
            agent = maker.make(name, mission, reference)
            for seed in range(result.seeds):
                flown = fly(mission, agent, result.fdm, seed, start_jitter_m=jitter_m, agent_name=name, world=world)
                outcome = _outcome(flown, seed, item.source, result.fdm)
                result.runs.append(_add_run(result, RunItem(m, name, seed), outcome))
                advance(f"{mission.name} {name} seed {seed}: {flown.end_reason}")


def _run_workers(
    result: BenchResult,
    maker: AgentMaker,
    items: list[RunItem],
    jitter_m: float,
    advance,
    jobs: int,
    ray_address: str | None,
) -> None:
    """On worker processes or Ray: the payload built once, the outcomes put back in the bench's order."""
    payload = BenchPayload(
        missions=tuple(MissionBundle.of(m.mission) for m in result.missions),
        sources=tuple(m.source for m in result.missions),
        agents=tuple(result.agents),
        policy_files=maker.policy_files(),
        base=maker.base,
        fdm=result.fdm,
        jitter_m=jitter_m,
    )
    jobs = min(jobs, len(items))
    # The longest runs first (by the reference's duration), so that no worker is left with a long run
    # at the end while the others wait; the results go back into the bench's order.
    duration = [Reference.from_mission(m.mission).duration_s for m in result.missions]
    order = sorted(range(len(items)), key=lambda i: -duration[items[i].mission])
    done: dict[int, RunOutcome] = {}
    try:
        with make_pool(BenchWorker, payload, jobs, ray_address) as pool:
            result.workers = (
                f"{pool.jobs} processes" if ray_address is None else f"ray {ray_address} ({pool.cpus} CPUs)"
            )
            for submitted, outcome in pool.map_unordered([items[i] for i in order]):
                index = order[submitted]
                item = items[index]
                done[index] = outcome
                mission = result.missions[item.mission].name
                advance(f"{mission} {item.agent} seed {item.seed}: {outcome.run.end_reason}")
    finally:  # in the bench's order, whatever finished (all of it, unless interrupted or failed)
        result.runs.extend(_add_run(result, items[i], done[i]) for i in sorted(done))


# ---------------------------------------------------------------------------------------------------
# Output


def summary_lines(result: BenchResult) -> list[str]:
    """One line per mission and agent (successes, means over seeds), then the realtime factor."""
    lines = []
    width = max(len(m.name) for m in result.missions)
    for item in result.missions:
        for name in result.agents:
            runs = [r for r in result.runs if r.metrics["mission"] == item.name and r.metrics["agent"] == name]
            if not runs:  # an interrupted bench: none of these finished
                continue
            ok = sum(r.metrics["success"] for r in runs)
            ends = ", ".join(f"{e} {n}" for e, n in _counts(r.end_reason for r in runs).items())
            mean = {k: _mean(r.metrics[k] for r in runs) for k in ("L_traj_m", "T_exec_s", "M_dev_m")}
            clear = _mean(r.metrics["min_clearance_m"] for r in runs)
            steps = sum(r.steps for r in runs)
            layers = (
                f"  guard {sum(r.guarded_steps for r in runs) / steps:.0%} governor "
                f"{sum(r.governed_steps for r in runs) / steps:.0%} of steps"
                if steps
                else ""
            )
            lines.append(
                f"{item.name:<{width}}  {name:<6} success {ok}/{len(runs)} ({ends})  L_traj {mean['L_traj_m']:.2f} m"
                f"  T_exec {mean['T_exec_s']:.1f} s  M_dev {mean['M_dev_m']:.2f} m  min clearance "
                + ("-" if clear is None else f"{clear:.2f} m")
                + layers
            )
    lines.append(realtime_line(result))
    return lines


def complete_missions(result: BenchResult) -> BenchResult:
    """The result restricted to the missions all of whose runs finished (the whole result when it was not
    interrupted): what a report can compare agent against agent."""
    if not result.interrupted:
        return result
    per_mission = len(result.agents) * result.seeds
    counts = _counts(r.metrics["mission"] for r in result.runs)
    keep = {m.name for m in result.missions if counts.get(m.name, 0) == per_mission}
    return dataclasses.replace(
        result,
        missions=[m for m in result.missions if m.name in keep],
        runs=[r for r in result.runs if r.metrics["mission"] in keep],
        tracks={k: v for k, v in result.tracks.items() if k[0] in keep},
        planned=len(keep) * per_mission,
    )


def realtime_line(result: BenchResult) -> str:
    return (
        f"realtime factor {result.realtime_factor:.1f}x: {len(result.runs)} runs, {result.simulated_s:.1f} simulated s "
        f"in {result.wall_s:.1f} wall s ({result.fdm} model)"
    )


def _counts(values) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        out[v] = out.get(v, 0) + 1
    return out


def _mean(values) -> float | None:
    """The mean of the values that are not None, or None when there are none."""
    kept = [float(v) for v in values if v is not None]
    return float(np.mean(kept)) if kept else None


def write_json(result: BenchResult, out: str | Path) -> Path:
    """Write the bench's JSON (indent 2, keys in the contract's order, a final newline)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result.to_json(), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return out
