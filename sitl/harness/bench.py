"""`dualtrack bench`: agents flown on many missions in one process, faster than real time, with the
metrics of DESIGN.md for every run.

    dualtrack bench MISSION_OR_DIR... [--agents dual,single,optim,apf] [--fdm simple|jsbsim] [--seeds N]
                    [--generate SPEC ...] [--json OUT] [--report DIR] [--models DIR] [--no-progress]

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

Bad input is refused with exit status 2 before anything is flown: every mission is loaded and every
generator spec built, and every policy file an agent needs is loaded and checked, first. A bench that
ran exits 0 whatever the agents scored (the scores are its output, not its verdict).

Output: `--json OUT` writes `{"runs": [run, ...], "extra": [info, ...]}`: each run exactly the metric
keys of DESIGN.md plus mission, agent and seed (`sitl.harness.metrics.RUN_KEYS`); `extra` is parallel to
`runs` and holds what the contract does not (end_reason, the source, the vehicle model, wall seconds,
simulated seconds and the realtime factor). The same command gives the same file, byte for byte, but
for the timings: step_ms_p50/p99 in runs and wall_s/realtime_factor in extra. `--report DIR` writes
`DIR/results.md` and a figure per mission (`sitl.harness.report`; with `--report-figures failures`, a generated
world gets one only when the first agent listed failed it). stdout gets a line per mission and agent
and the bench's realtime factor (simulated seconds of all runs, climbs included, over the wall seconds
of the flying, from the first World built to the last run's end).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flight.mission import Mission, MissionError, Problem, load_mission
from policies.baselines import make_baseline
from policies.brain import Brain, BrainConfig, SingleAgent, load_agent
from policies.reference import Reference
from sitl.harness.episode import Agent, EpisodeResult, fly
from sitl.harness.generate import format_spec, generate, parse_generate_spec
from sitl.harness.metrics import AGENTS, RUN_KEYS
from sitl.world import World

START_JITTER_M = 0.1  # the start offset's largest radius when a mission is flown with several seeds, m
TIMING_KEYS = ("step_ms_p50", "step_ms_p99")  # the runs' only keys that differ between identical benches
POLICY_AGENTS = ("dual", "single")  # the agents that need policy files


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
        return {
            "runs": [_finite(r.metrics) for r in self.runs],
            "extra": [_finite(r.extra()) for r in self.runs],
        }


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
    mission's speed limit."""
    return dataclasses.replace(base or BrainConfig(), max_speed_mps=mission.vehicle.max_speed_mps)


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


# ---------------------------------------------------------------------------------------------------
# Flying


def _track(result: EpisodeResult) -> FlownTrack:
    positions = np.vstack([result.step_positions_ned.reshape(-1, 3), result.positions_ned[-1:]])
    policy = tuple(result.policy) + (result.policy[-1] if result.policy else "hold",)
    return FlownTrack(positions, policy)


@contextlib.contextmanager
def _progress(enabled: bool, total: int) -> Iterator:
    """A rich progress bar on stderr, one tick per run; yields advance(description), a no-op when disabled."""
    if not enabled:
        yield lambda description: None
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


def run_bench(
    missions: Sequence[BenchMission],
    agents: Sequence[str],
    maker: AgentMaker,
    *,
    fdm: str = "simple",
    seeds: int = 1,
    progress: bool = False,
) -> BenchResult:
    """Fly every mission with every agent, seeds 0 .. seeds - 1 (see the module docstring)."""
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    jitter_m = START_JITTER_M if seeds > 1 else 0.0
    governor = (maker.base or BrainConfig()).governor is not None
    result = BenchResult(list(missions), list(agents), seeds, fdm, governor=governor)
    start = time.perf_counter()
    with _progress(progress, len(missions) * len(agents) * seeds) as advance:
        for item in missions:
            mission = item.mission
            world = World.from_mission(mission)
            reference = Reference.from_mission(mission)
            for name in agents:
                agent = maker.make(name, mission, reference)
                for seed in range(seeds):
                    flown = fly(mission, agent, fdm, seed, start_jitter_m=jitter_m, agent_name=name, world=world)
                    metrics = flown.metrics.to_dict()
                    if tuple(metrics) != RUN_KEYS:  # the contract, in its order: never write another shape
                        raise RuntimeError(f"run metrics have keys {tuple(metrics)}, the contract is {RUN_KEYS}")
                    result.runs.append(
                        BenchRun(metrics, flown.end_reason, item.source, fdm, flown.wall_s, flown.flight_time_s)
                    )
                    if seed == 0:
                        result.tracks[(mission.name, name)] = _track(flown)
                    advance(f"{mission.name} {name} seed {seed}: {flown.end_reason}")
    result.wall_s = time.perf_counter() - start
    return result


# ---------------------------------------------------------------------------------------------------
# Output


def summary_lines(result: BenchResult) -> list[str]:
    """One line per mission and agent (successes, means over seeds), then the realtime factor."""
    lines = []
    width = max(len(m.name) for m in result.missions)
    for item in result.missions:
        for name in result.agents:
            runs = [r for r in result.runs if r.metrics["mission"] == item.name and r.metrics["agent"] == name]
            ok = sum(r.metrics["success"] for r in runs)
            ends = ", ".join(f"{e} {n}" for e, n in _counts(r.end_reason for r in runs).items())
            mean = {k: _mean(r.metrics[k] for r in runs) for k in ("L_traj_m", "T_exec_s", "M_dev_m")}
            clear = _mean(r.metrics["min_clearance_m"] for r in runs)
            lines.append(
                f"{item.name:<{width}}  {name:<6} success {ok}/{len(runs)} ({ends})  L_traj {mean['L_traj_m']:.2f} m"
                f"  T_exec {mean['T_exec_s']:.1f} s  M_dev {mean['M_dev_m']:.2f} m  min clearance "
                + ("-" if clear is None else f"{clear:.2f} m")
            )
    lines.append(realtime_line(result))
    return lines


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
