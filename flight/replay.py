"""`dualtrack replay LOG [--models DIR] [--tolerance T]`: re-run the decision core on a flight's logged
inputs and fail on any change of behaviour (DESIGN.md, the third job).

LOG is a flight.mcap (flight/flightlog.py) or the folder that holds it. Replay reads its /brain/input and
/brain/decision messages (the exact Observations each Brain step got, and what it decided), rebuilds the
Brain from the log alone (the mission file's text in the "dualtrack" metadata record, the policies from
the log's attachments, checked against their SHA-256 hashes), or with `--models DIR` from the trt.onnx
and cva.onnx of DIR instead, and feeds it the logged inputs in order, resetting it where the flight
process did (`reset_before`: the start of tracking, and after a hold the stale-telemetry watchdog
imposed). Each replayed decision is compared with the logged one: the velocity setpoint and the yaw
within the tolerance (default 1e-6: m/s and rad), the acting policy exactly.

Exit status: 0 every step agrees; 1 a step diverged (the first divergence is printed: step, tick, times,
logged against replayed, and a count of the steps that differ); 2 a log that cannot be replayed (not
MCAP, not a dualtrack flight log, no Brain steps, a mission or policy that cannot be loaded).

A log cut short (a process killed mid-flight: no footer) is replayed up to its last complete chunk, and
replay says so.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import math
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flight.flightlog import (
    T_DECISION,
    T_INPUT,
    LoggedStep,
    LogReadError,
    McapLog,
    _clean,
    read_log,
    steps_from_log,
)

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
DEFAULT_TOLERANCE = 1e-6


class ReplayError(ValueError):
    """The log cannot be replayed (exit status 2)."""


@dataclass(frozen=True)
class Divergence:
    index: int  # the step's place among the log's Brain steps
    step: LoggedStep
    acting: str  # replayed
    velocity_ned: np.ndarray  # replayed
    yaw_rad: float  # replayed
    setpoint_error: float  # the largest absolute difference of the velocity's components and the yaw

    def describe(self) -> str:
        s, o = self.step, self.step.observation
        return (
            f"first divergence at Brain step {self.index} (tick {s.tick}, vehicle time {o.t_s:.3f} s, reference "
            f"time {o.reference_time_s:.3f} s):\n"
            f"  logged:   acting {s.acting:<5} velocity {_fmt(s.velocity_ned)} m/s, yaw {s.yaw_rad!r} rad\n"
            f"  replayed: acting {self.acting:<5} velocity {_fmt(self.velocity_ned)} m/s, yaw {self.yaw_rad!r} rad\n"
            f"  largest setpoint difference {self.setpoint_error:.3g}"
        )


@dataclass(frozen=True)
class ReplayResult:
    steps: int
    differing: int
    acting_differs: int
    setpoint_differs: int
    max_setpoint_error: float
    first: Divergence | None

    @property
    def agrees(self) -> bool:
        return self.differing == 0


def _fmt(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{float(x):+.9f}" for x in v) + "]"


def brain_from_log(log: McapLog, models_dir: str | Path | None = None):
    """(Brain, mission, where the models came from) rebuilt from the log's metadata: the mission's text and
    the policies (the log's attachments, or `models_dir`). Raises ReplayError."""
    from flight.mission import MissionError, parse_mission
    from flight.reference import Reference
    from policies.brain import BrainConfig, load_agent
    from policies.runtime import PolicyLoadError

    record = log.dualtrack
    if not record:
        raise ReplayError(f"{log.path}: no 'dualtrack' metadata record: not a dualtrack flight log")
    text = record.get("mission_yaml", "")
    if not text:
        raise ReplayError(f"{log.path}: the log holds no mission file text")
    mission_file = record.get("mission_file") or ""
    base_dir = Path(mission_file).parent if mission_file else Path(".")
    try:
        mission = parse_mission(text, source=f"{log.path} (mission {mission_file or '?'})", base_dir=base_dir)
    except MissionError as exc:
        raise ReplayError(f"the logged mission cannot be loaded:\n{exc}") from exc
    config = dataclasses.replace(BrainConfig(), max_speed_mps=mission.vehicle.max_speed_mps)
    logged_config = log.meta.get("brain_config")
    if logged_config is not None and _clean(dataclasses.asdict(config)) != logged_config:
        print(
            "replay: warning: the code's BrainConfig differs from the one logged; replaying with the code's",
            file=sys.stderr,
        )
    reference = Reference.from_mission(mission)
    try:
        if models_dir is not None:
            return load_agent("dual", reference, models_dir, config), mission, str(models_dir)
        with tempfile.TemporaryDirectory(prefix="dualtrack-replay-") as tmp:
            _logged_models(log, Path(tmp))
            return load_agent("dual", reference, tmp, config), mission, "the log's own (attachments)"
    except PolicyLoadError as exc:
        raise ReplayError(f"the policies cannot be loaded: {exc}") from exc


def _logged_models(log: McapLog, folder: Path) -> None:
    """Write the log's trt.onnx and cva.onnx to folder: its attachments, else the files it names, either
    checked against the logged SHA-256."""
    models = log.models
    for kind in ("trt", "cva"):
        entry = models.get(kind) or {}
        data = log.attachments.get(entry.get("attachment") or f"models/{kind}.onnx")
        if data is None and entry.get("file"):
            try:
                data = Path(entry["file"]).read_bytes()
            except OSError as exc:
                raise ReplayError(f"the log has no {kind} policy attached, and {entry['file']}: {exc}") from exc
        if data is None:
            raise ReplayError(f"the log has no {kind} policy (neither attached nor named); give --models DIR")
        digest = hashlib.sha256(data).hexdigest()
        if entry.get("sha256") and digest != entry["sha256"]:
            raise ReplayError(f"the {kind} policy's SHA-256 {digest} is not the logged {entry['sha256']}")
        (folder / f"{kind}.onnx").write_bytes(data)


def replay_steps(brain, steps: list[LoggedStep], tolerance: float) -> ReplayResult:
    """Feed the logged Observations to `brain` in order (resetting it where the log says) and compare."""
    differing = acting_differs = setpoint_differs = 0
    worst = 0.0
    first: Divergence | None = None
    for i, step in enumerate(steps):
        if step.reset_before:
            brain.reset()
        if step.transit_target_ned is not None:
            d = brain.transit(step.observation, step.transit_target_ned, step.transit_ground_z_ned)
        else:
            d = brain.step(step.observation)
        velocity = np.asarray(d.velocity_ned, dtype=float)
        error = max(
            float(np.max(np.abs(velocity - step.velocity_ned)))
            if velocity.shape == step.velocity_ned.shape
            else math.inf,
            abs(float(d.yaw_rad) - step.yaw_rad),
        )
        if math.isnan(error):
            error = math.inf
        worst = max(worst, error)
        acting_bad = d.acting != step.acting
        setpoint_bad = not error <= tolerance
        if acting_bad or setpoint_bad:
            differing += 1
            acting_differs += acting_bad
            setpoint_differs += setpoint_bad
            if first is None:
                first = Divergence(i, step, d.acting, velocity, float(d.yaw_rad), error)
    return ReplayResult(len(steps), differing, acting_differs, setpoint_differs, worst, first)


def replay(log_path: str | Path, models_dir: str | Path | None = None, tolerance: float = DEFAULT_TOLERANCE):
    """(ReplayResult, McapLog, where the models came from); raises ReplayError for a log that cannot be
    replayed."""
    try:
        log = read_log(log_path, [T_INPUT, T_DECISION])
    except LogReadError as exc:
        raise ReplayError(str(exc)) from exc
    if not log.dualtrack:
        raise ReplayError(f"{log.path}: no 'dualtrack' metadata record: not a dualtrack flight log")
    try:
        steps = steps_from_log(log)
    except (LogReadError, KeyError, TypeError, ValueError) as exc:
        raise ReplayError(f"{log.path}: a malformed /brain/input or /brain/decision message: {exc!r}") from exc
    if not steps:
        raise ReplayError(f"{log.path}: no Brain steps logged (the flight never tracked): nothing to replay")
    brain, _mission, source = brain_from_log(log, models_dir)
    return replay_steps(brain, steps, tolerance), log, source


def replay_command(args: argparse.Namespace) -> int:
    tolerance = args.tolerance
    if not (math.isfinite(tolerance) and tolerance >= 0.0):
        print(f"dualtrack replay: --tolerance must be a finite number >= 0, got {tolerance}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        result, log, source = replay(args.log, args.models, tolerance)
    except ReplayError as exc:
        print(f"dualtrack replay: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not log.complete:
        print(
            f"replay: note: {log.path} was cut short ({log.problem}; the process was killed?): replaying the "
            f"{result.steps} Brain steps up to its last complete chunk"
        )
    head = f"replay: {log.path}: {result.steps} Brain steps, models {source}, tolerance {tolerance:g}"
    if result.agrees:
        print(
            f"{head}: every step agrees (acting policy identical, largest setpoint difference "
            f"{result.max_setpoint_error:.3g})"
        )
        return EXIT_OK
    print(f"{head}: DIVERGED")
    print(result.first.describe())
    print(
        f"replay: {result.differing} of {result.steps} steps differ ({result.acting_differs} in the acting policy, "
        f"{result.setpoint_differs} with a setpoint beyond the tolerance)"
    )
    return EXIT_FAILED
