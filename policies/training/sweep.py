"""Training sweeps: several seeds of one policy (and a grid of configurations) trained side by side.

    dualtrack train trt --seeds 0,1,2 [--grid GRID.yaml] [--jobs N | --ray local|auto|ADDRESS] [--out DIR]
                        [--config FILE] [--steps N] [--resume]

Every grid point is trained with every seed: the run `seed-S` (or `gI-seed-S` with a grid, I the point's
index) in OUT/<run>/ (default OUT runs/train/KIND-sweep), with the files of a single `dualtrack train`
(checkpoint.pt, eval.csv, episodes.csv, progress.json, curves.png, config.json, best.pt) and its output in
train.log. A grid file maps dotted keys of the configuration to lists of values:

    td3.learning_rate: [1.0e-4, 3.0e-4]
    env.reward.alpha_1: [0.5, 1.0]

(every combination: 4 points here, in the order of the keys and values). Each point is validated like
the configuration file itself before anything starts.

The runs go to `--jobs` local processes (default one per core, at most one per run) or to Ray
(sitl.harness.parallel). On Ray no filesystem is shared: a run trains in the worker's own temporary folder
and after every checkpoint sends the folder's files home to OUT/<run>/ (an actor on this machine writes
them), and a resumed run takes its checkpoint with it. Each run is resumable: `--resume` continues every
run from its checkpoint.pt (a run already finished is not trained again; one never started starts).
Without `--resume` a run folder that holds a checkpoint is refused (nothing is overwritten).

When the runs are done, OUT/sweep.md and OUT/sweep.json hold one row per run: the final actor's held-out
evaluation (success, collisions, mean tracking error and M_dev, the largest distance from the reference
path: policies.training.envs.evaluate on td3.eval_seed's episodes, at the last curriculum stage reached),
the transitions and the wall time; and per grid point the mean and spread over the seeds. Ctrl-C (or
SIGTERM) stops the workers (their checkpoints stay: `--resume` continues them) and writes the table of what finished.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import math
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitl.harness.parallel import WorkerError, make_pool, stop_on_signals

FILES = ("checkpoint.pt", "best.pt", "progress.json", "config.json", "eval.csv", "episodes.csv", "curves.png")
LOG_FILE = "train.log"
MAX_GRID_POINTS = 1_000
MAX_SEEDS = 1_000


class SweepError(ValueError):
    """A sweep that cannot start (bad seeds, grid or folder); the message says what to change."""


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: its folder name, grid point (index and overrides), seed and configurations;
    `carry`, on Ray, the files it resumes from (name, bytes) and `home`, the actor its files go to."""

    name: str
    point: int
    overrides: tuple[tuple[str, object], ...]
    seed: int
    td3: object  # TD3Config
    env: object  # EnvConfig
    resume: bool
    carry: tuple[tuple[str, bytes], ...] = ()
    home: object = None


@dataclass(frozen=True)
class SweepPayload:
    """What every sweep worker shares: the output root on this machine (None on Ray: runs train in the
    worker's own folder and send their files home)."""

    out_root: str | None


def parse_seeds(text: str) -> list[int]:
    """`0,1,2` (or `0-4`, a range with both ends) -> the seeds, in order, repeats dropped."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        low, dash, high = part.partition("-")
        try:
            values = range(int(low), int(high) + 1) if dash and low else [int(part)]
        except ValueError:
            raise SweepError(f"--seeds {text!r}: {part!r} is not an integer or a range A-B") from None
        if len(values) + len(seeds) > MAX_SEEDS:  # checked before a huge range is expanded
            raise SweepError(f"--seeds {text!r}: more than {MAX_SEEDS} seeds")
        if not values:
            raise SweepError(f"--seeds {text!r}: the range {part!r} is empty (A-B needs A <= B)")
        seeds += [v for v in values if v not in seeds]
    if not seeds or any(s < 0 for s in seeds):
        raise SweepError(f"--seeds {text!r}: expected integers >= 0, such as 0,1,2")
    return seeds


def read_grid(path: str | Path) -> list[dict]:
    """The grid points of a grid file (see the module docstring): a list of {dotted key: value}."""
    from policies.training.config import read_yaml

    data = read_yaml(path, SweepError, "grid file")
    if not isinstance(data, dict) or not data:
        raise SweepError(f"{path}: expected a mapping of dotted configuration keys to lists of values")
    for key, values in data.items():
        if not isinstance(values, list) or not values:
            raise SweepError(f"{path}: {key}: expected a non-empty list of values")
    count = math.prod(len(v) for v in data.values())
    if count > MAX_GRID_POINTS:
        raise SweepError(f"{path}: {count} grid points; at most {MAX_GRID_POINTS}")
    keys = list(data)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(data[k] for k in keys))]


def plan(
    kind: str,
    config_path: Path,
    seeds: list[int],
    grid: list[dict] | None,
    out: Path,
    steps: int | None,
    resume: bool,
) -> list[SweepRun]:
    """Every run of a sweep, validated (ConfigError from the configuration of any point, SweepError on a
    folder that would be overwritten), before anything trains."""
    from policies.training.config import ConfigError, build_train_config, read_train_data

    data = read_train_data(config_path)
    points = grid if grid is not None else [{}]
    runs: list[SweepRun] = []
    for p, overrides in enumerate(points):
        where = f"{config_path}" + (f" (grid point {p}: {overrides})" if grid is not None else "")
        td3, env = build_train_config(data, kind, where, overrides)
        if steps is not None:
            if steps <= 0:
                raise ConfigError(f"--steps must be positive, got {steps}")
            td3 = dataclasses.replace(td3, total_timesteps=steps)
        if td3.init_from is not None:
            raise SweepError(f"{where}: td3.init_from is not supported in a sweep; train that run on its own")
        for seed in seeds:
            name = f"seed-{seed}" if grid is None else f"g{p}-seed-{seed}"
            folder = out / name
            has_checkpoint = (folder / "checkpoint.pt").exists()
            if has_checkpoint and not resume:
                raise SweepError(f"{folder} holds a checkpoint: --resume to continue it, or choose another --out")
            if has_checkpoint:
                _check_same_run(folder, dataclasses.replace(td3, seed=seed), env)
            runs.append(
                SweepRun(
                    name,
                    p,
                    tuple(overrides.items()),
                    seed,
                    dataclasses.replace(td3, seed=seed),
                    env,
                    resume=resume and has_checkpoint,
                )
            )
    return runs


def _check_same_run(folder: Path, td3, env) -> None:
    """A run resumed is the run planned: its config.json (written when it started) holds the same
    configuration but for the length (td3.total_timesteps, which --steps may extend) and td3.collector (which
    gives the same run in or beside the learner's process). SweepError otherwise:
    a grid or configuration edited since would continue another run's checkpoint under this run's name."""
    from policies.training.td3 import config_differences, config_to_dict

    try:
        saved = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError):
        raise SweepError(f"{folder}: has a checkpoint but no readable config.json; not resumed") from None
    planned = {"td3": config_to_dict(td3), "env": config_to_dict(env)}
    for section in ("td3", "env"):
        # the length, and where the vehicles step (the same run), may differ
        keys = config_differences(saved.get(section), planned[section], ignore=("total_timesteps", "collector"))
        if keys:
            raise SweepError(
                f"{folder} was trained with another configuration ({section}: {', '.join(keys)[:200]}); "
                "resume it with the configuration it started with, or choose another --out"
            )


class TrainWorker:
    """A sweep worker (sitl.harness.parallel): trains one SweepRun per `run` and returns its row."""

    def __init__(self, payload: SweepPayload):
        self.payload = payload

    def run(self, item: SweepRun) -> dict:
        if self.payload.out_root is not None:  # local processes: the run's folder itself
            return self._train(item, Path(self.payload.out_root) / item.name, None)
        # Ray: a folder of this machine's own (removed after the run; the files went home at each checkpoint)
        with tempfile.TemporaryDirectory(prefix="dualtrack-train-") as folder:
            out = Path(folder) / item.name
            out.mkdir()
            for name, data in item.carry:
                (out / name).write_bytes(data)

            def send(run_folder: Path) -> None:
                import ray

                ray.get(item.home.write.remote(item.name, folder_files(run_folder)))

            row = self._train(item, out, send)
            send(out)  # train.log as it ends
            return row

    @staticmethod
    def _train(item: SweepRun, out: Path, send) -> dict:
        from policies.training.td3 import train

        out.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        # A sweep spreads its runs over the cores (or a pool's worker, which may not start processes): each
        # run's vehicles and evaluations step in its own process (the same run, bit for bit).
        td3 = dataclasses.replace(item.td3, collector="inline")
        with (out / LOG_FILE).open("a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            summary = train(td3, item.env, out, resume=item.resume, progress=False, on_checkpoint=send)
        return run_row(item, summary, time.perf_counter() - start)


def folder_files(folder: Path) -> list[tuple[str, bytes]]:
    """The files of a run folder that go home (FILES and train.log that exist)."""
    return [(name, (folder / name).read_bytes()) for name in (*FILES, LOG_FILE) if (folder / name).is_file()]


def run_row(item: SweepRun, summary: dict, session_s: float) -> dict:
    """One run's row of the summary table."""
    last = summary.get("last_eval") or {}
    return {
        "run": item.name,
        "point": item.point,
        "overrides": dict(item.overrides),
        "seed": item.seed,
        "status": "done",
        "steps": summary["step"],
        "wall_s": round(summary["wall_s"], 1),
        "this_session_s": round(session_s, 1),
        "eval_stage": last.get("stage"),
        "eval_episodes": last.get("episodes"),
        "success": last.get("success"),
        "collided": last.get("collided"),
        "mean_error_m": last.get("mean_error_m"),
        "M_dev_m": last.get("M_dev_m"),
        "best_step": (summary.get("best_eval") or {}).get("step"),
    }


def unfinished_row(item: SweepRun, out: Path, status: str) -> dict:
    """The row of a run that did not finish here: what its progress.json says, if anything."""
    progress = out / item.name / "progress.json"
    try:
        state = json.loads(progress.read_text()) if progress.is_file() else {}
    except (OSError, ValueError):  # cut short by the stop itself: the row says what is known
        state = {}
    return {
        "run": item.name,
        "point": item.point,
        "overrides": dict(item.overrides),
        "seed": item.seed,
        "status": status,
        "steps": state.get("step", 0),
        "wall_s": round(state.get("wall_s", 0.0), 1),
    }


def run_sweep(
    runs: list[SweepRun], out: Path, jobs: int, ray_address: str | None, progress=print
) -> tuple[list[dict], str]:
    """Train every run (see the module docstring); (rows in the runs' order, how it ended: "done",
    "interrupted" (Ctrl-C) or "failed: MESSAGE" (a run raised, or a worker died: the others are stopped;
    the unfinished runs' rows say so)."""
    out.mkdir(parents=True, exist_ok=True)
    payload = SweepPayload(out_root=None if ray_address is not None else str(out))
    rows: dict[int, dict] = {}
    ended = "done"
    try:
        with make_pool(TrainWorker, payload, min(jobs, len(runs)), ray_address) as pool:
            items = runs
            if ray_address is not None:
                home = pool.home_actor(FolderSink, str(out))
                items = [
                    dataclasses.replace(r, home=home, carry=_carry(out / r.name) if r.resume else ()) for r in runs
                ]
            for index, row in pool.map_unordered(items):
                rows[index] = row
                progress(
                    f"{row['run']}: {row['steps']} transitions in {row['wall_s']:.0f} s, held-out success "
                    f"{_fmt(row['success'])}, M_dev {_fmt(row['M_dev_m'])} m"
                )
    except KeyboardInterrupt:
        ended = "interrupted"
    except WorkerError as exc:
        ended = f"failed: {exc}"
    status = "interrupted" if ended == "interrupted" else "not finished"
    ordered = [rows.get(i) or unfinished_row(r, out, status) for i, r in enumerate(runs)]
    return ordered, ended


def _carry(folder: Path) -> tuple[tuple[str, bytes], ...]:
    return tuple(folder_files(folder))


class FolderSink:
    """Runs on this machine (an actor of sitl.harness.parallel.RayPool.home_actor): writes the files a
    Ray run sends into OUT/<run>/, each atomically. Names are checked: a run and a file are plain names."""

    def __init__(self, root: str):
        self.root = Path(root)

    def write(self, run: str, files: list[tuple[str, bytes]]) -> int:
        if not _plain(run):
            raise ValueError(f"not a run name: {run!r}")
        folder = self.root / run
        folder.mkdir(parents=True, exist_ok=True)
        for name, data in files:
            if name not in (*FILES, LOG_FILE):
                raise ValueError(f"not a run file: {name!r}")
            tmp = folder / (name + ".part")
            tmp.write_bytes(data)
            tmp.replace(folder / name)
        return len(files)


def _plain(name: str) -> bool:
    return bool(name) and name not in (".", "..") and "/" not in name and "\\" not in name and "\0" not in name


# ---------------------------------------------------------------------------------------------------
# The table


def _fmt(value, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def point_summaries(rows: list[dict]) -> list[dict]:
    """Per grid point: the runs finished, and the mean and standard deviation over them of the held-out
    success, M_dev and wall time."""
    out = []
    for point in sorted({r["point"] for r in rows}):
        done = [r for r in rows if r["point"] == point and r["status"] == "done"]
        entry = {"point": point, "overrides": next(r for r in rows if r["point"] == point)["overrides"]}
        entry["runs_done"] = len(done)
        for key in ("success", "M_dev_m", "wall_s"):
            values = [r[key] for r in done if r.get(key) is not None]
            entry[key] = (
                {"mean": float(np.mean(values)), "std": float(np.std(values)), "n": len(values)} if values else None
            )
        out.append(entry)
    return out


def table_lines(kind: str, rows: list[dict], ended: str) -> list[str]:
    """The sweep's Markdown table: one row per run, then one per grid point (mean +- std over seeds)."""
    lines = [
        f"# Training sweep: {kind}" + ("" if ended == "done" else f" ({ended.splitlines()[0][:200]})"),
        "",
        "Held-out evaluation of each run's final actor (policies.training.envs.evaluate, td3.eval_seed's episodes, "
        "the last curriculum stage reached).",
        "",
        "| run | seed | grid point | status | transitions | wall s | held-out success | collided | mean error m "
        "| M_dev m |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        point = ", ".join(f"{k}={v}" for k, v in r["overrides"].items()) or "-"
        lines.append(
            f"| {r['run']} | {r['seed']} | {point} | {r['status']} | {r['steps']} | {r['wall_s']:.0f} | "
            f"{_fmt(r.get('success'))} | {_fmt(r.get('collided'))} | {_fmt(r.get('mean_error_m'), 3)} | "
            f"{_fmt(r.get('M_dev_m'), 3)} |"
        )
    lines += ["", "| grid point | runs done | held-out success | M_dev m | wall s |", "| --- | --- | --- | --- | --- |"]
    for p in point_summaries(rows):
        point = ", ".join(f"{k}={v}" for k, v in p["overrides"].items()) or "-"

        def ms(entry, digits=2):
            return "-" if entry is None else f"{entry['mean']:.{digits}f} ± {entry['std']:.{digits}f}"

        lines.append(
            f"| {point} | {p['runs_done']} | {ms(p['success'])} | {ms(p['M_dev_m'], 3)} | {ms(p['wall_s'], 0)} |"
        )
    return lines


def write_summary(kind: str, out: Path, rows: list[dict], ended: str) -> Path:
    """OUT/sweep.md and OUT/sweep.json; the path of the Markdown."""
    (out / "sweep.json").write_text(
        json.dumps(
            {"kind": kind, "ended": ended, "runs": rows, "points": point_summaries(rows)},
            indent=2,
            default=str,
        )
        + "\n"
    )
    md = out / "sweep.md"
    md.write_text("\n".join(table_lines(kind, rows, ended)) + "\n")
    return md


def sweep_command(args, config_path: Path) -> int:
    """`dualtrack train KIND --seeds ... | --grid ...` from parsed arguments (policies.training.train_cli)."""
    from flight.exit_codes import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
    from policies.training.config import ConfigError
    from sitl.harness.parallel import default_jobs, import_ray

    try:
        seeds = parse_seeds(args.seeds) if args.seeds is not None else None
        grid = read_grid(args.grid) if args.grid is not None else None
        if args.jobs is not None and args.jobs < 1:
            raise SweepError(f"--jobs must be an integer >= 1, got {args.jobs}")
        if args.ray is not None:
            if args.ray.startswith("ray://"):
                raise SweepError("--ray: Ray Client (ray://) is not supported; run on a node of the cluster (auto)")
            if args.jobs is not None and args.ray != "local":
                raise SweepError("--jobs sets the CPUs of a Ray instance started here (--ray local) only")
            import_ray()
        # absolute: on Ray the actor that writes the files home resolves paths in its own working folder
        out = (Path(args.out) if args.out else Path("runs/train") / f"{args.kind}-sweep").resolve()
        if seeds is None:  # a grid alone: the configuration's seed
            from policies.training.config import load_train_config

            seeds = [load_train_config(config_path, args.kind)[0].seed]
        runs = plan(args.kind, config_path, seeds, grid, out, args.steps, args.resume)
    except (SweepError, ConfigError, WorkerError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    jobs = args.jobs if args.jobs is not None else default_jobs()
    where = f"Ray at {args.ray}" if args.ray is not None else f"{min(jobs, len(runs))} processes"
    print(f"sweep: {len(runs)} runs of {args.kind} on {where}; output in {out}", flush=True)
    with stop_on_signals():
        rows, ended = run_sweep(runs, out, jobs, args.ray, progress=lambda line: print(line, flush=True))
    md = write_summary(args.kind, out, rows, ended)
    print("\n".join(table_lines(args.kind, rows, ended)))
    print(f"wrote {md} and {out / 'sweep.json'}")
    if ended.startswith("failed"):
        print(f"error: {ended[len('failed: ') :]}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_INTERRUPTED if ended == "interrupted" else EXIT_OK
