"""`dualtrack replay LOG [--models DIR] [--tolerance T]`: re-run the decision core on a flight's logged
inputs and fail on any change of behaviour (DESIGN.md, the third job).

LOG is a flight.mcap (flight/log/) or the folder that holds it. Replay reads its /brain/input and
/brain/decision messages (the exact Observations each Brain step got, and what it decided), rebuilds the
Brain from the log alone (the mission file's text in the "dualtrack" metadata record, the policies from
the log's attachments, checked against their SHA-256 hashes), or with `--models DIR` from the trt.onnx
and cva.onnx of DIR instead, and feeds it the logged inputs in order, resetting it where the flight
process did (`reset_before`: the start of tracking, and after a hold the stale-telemetry watchdog
imposed). Each replayed decision is compared with the logged one: the velocity setpoint and the yaw
within the tolerance (default 1e-6: m/s and rad), the acting policy exactly.

Every input is checked before it is used (docs/companion.md, "Log integrity"): the file by
flight.log.reader.read_log (a regular file, CRCs, lengths, caps, the summary against the data), the
"dualtrack" metadata record (bounded JSON of the right shapes), the mission's text by
flight.mission.parse_mission, the policies as `--models` are (PolicyModel.load) after their bytes were
checked against the SHA-256 the log recorded (a named file must be a regular file of bounded size).

Exit status: 0 every step agrees; 1 a step diverged (the first divergence is printed: step, tick, times,
logged against replayed, and a count of the steps that differ), or the log is corrupted or crafted (a
CRC, length, count or cap that does not hold, bad metadata, a policy that is not the one the log
recorded), or truncated; 2 a log that cannot be replayed (not a regular file, not MCAP, not a dualtrack
flight log, no Brain steps, a mission or policy that cannot be loaded: a hostile embedded mission is
refused by the mission loader, status 2). Errors are one line on stderr, at most 300 characters.

A log cut short (a process killed mid-flight: no footer) is replayed up to its last whole record, and
replay says so, and exits 1 even where every step read agrees: a truncated log never passes.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import math
import re
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flight.exit_codes import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK
from flight.log.reader import (
    MAX_MISSION_TEXT_BYTES,
    MAX_MODEL_BYTES,
    LoggedStep,
    LogIntegrityError,
    LogReadError,
    McapLog,
    read_log,
    read_regular_file,
    steps_from_log,
)
from flight.log.schemas import LOG_FORMAT, T_DECISION, T_INPUT, clean

DEFAULT_TOLERANCE = 1e-6


MAX_ERROR_CHARS = 300  # an error is one line of at most this many characters on stderr


class ReplayError(ValueError):
    """The log cannot be replayed (exit status 2)."""

    status = EXIT_BAD_INPUT


class CorruptLogError(ReplayError):
    """The log is corrupted or crafted (exit status 1)."""

    status = EXIT_FAILED


def one_line(text: str, limit: int = MAX_ERROR_CHARS) -> str:
    """text as one printable line of at most `limit` characters (what a log says may be anything)."""
    text = re.sub(r"\s+", " ", "".join(c if c.isprintable() or c.isspace() else "?" for c in str(text))).strip()
    return text if len(text) <= limit else text[: limit - 3] + "..."


def check_record(log: McapLog) -> dict[str, str]:
    """The log's "dualtrack" metadata record, checked: every value a bounded string, `format` this code's,
    the mission's text and file name bounded, meta_json and models_json bounded JSON objects of the shapes
    replay reads. Raises ReplayError (not a dualtrack log) or CorruptLogError."""
    record = log.dualtrack
    if not record:
        raise ReplayError(f"{log.path}: no 'dualtrack' metadata record: not a dualtrack flight log")
    if record.get("format") != LOG_FORMAT:
        raise ReplayError(f"{log.path}: log format {str(record.get('format'))[:40]!r}, this code reads {LOG_FORMAT}")
    text, mission_file = record.get("mission_yaml", ""), record.get("mission_file", "")
    if len(text.encode("utf-8", "replace")) > MAX_MISSION_TEXT_BYTES:
        raise CorruptLogError(f"{log.path}: the logged mission text is over the cap of {MAX_MISSION_TEXT_BYTES} bytes")
    if len(mission_file) > 4096 or "\0" in mission_file:
        raise CorruptLogError(f"{log.path}: the logged mission file name is not a usable path")
    try:
        meta, models = log.meta, log.models
    except LogIntegrityError as exc:
        raise CorruptLogError(f"{log.path}: {exc}") from None
    if not isinstance(meta.get("brain_config", {}), (dict, type(None))):
        raise CorruptLogError(f"{log.path}: the logged brain_config is not an object")
    for kind, entry in models.items():
        if not isinstance(entry, dict) or not all(
            isinstance(entry.get(k), (str, type(None))) for k in ("file", "sha256", "attachment", "error")
        ):
            raise CorruptLogError(f"{log.path}: the logged models_json entry {str(kind)[:20]!r} is malformed")
    return record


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
    from flight.mission import MissionError, brain_config, parse_mission, with_sensor
    from policies.brain import load_agent
    from policies.reference import Reference
    from policies.runtime import PolicyLoadError

    record = check_record(log)
    text = record.get("mission_yaml", "")
    if not text:
        raise ReplayError(f"{log.path}: the log holds no mission file text")
    mission_file = record.get("mission_file") or ""
    base_dir = Path(mission_file).parent if mission_file else Path(".")
    sensor = log.meta.get("sensor")  # the flight process's --sensor, over the mission's section
    try:
        mission = parse_mission(text, source=f"{log.path} (mission {mission_file or '?'})", base_dir=base_dir)
        mission = with_sensor(mission, sensor if isinstance(sensor, str) else None)
    except MissionError as exc:
        raise ReplayError(f"the logged mission cannot be loaded: {exc}") from exc
    config = brain_config(mission)
    logged_config = log.meta.get("brain_config")
    if logged_config is not None and clean(dataclasses.asdict(config)) != logged_config:
        print("replay: warning: the code's BrainConfig differs from the one logged; replaying with the code's")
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
    """Write the log's trt.onnx and cva.onnx to folder: its attachments, else the files it names (regular
    files of at most MAX_MODEL_BYTES: never a FIFO or a device), either checked against the SHA-256 the
    log recorded (a log that records none is refused). Then PolicyModel.load checks them as `--models`."""
    models = log.models
    for kind in ("trt", "cva"):
        entry = models.get(kind) or {}
        sha = entry.get("sha256")
        if not (isinstance(sha, str) and re.fullmatch(r"[0-9a-f]{64}", sha)):
            raise CorruptLogError(f"{log.path}: the log records no SHA-256 of its {kind} policy; give --models DIR")
        data = log.attachments.get(entry.get("attachment") or f"models/{kind}.onnx")
        if data is None and entry.get("file"):
            try:
                data = read_regular_file(entry["file"], MAX_MODEL_BYTES, f"{kind} policy the log names")
            except LogIntegrityError as exc:
                raise CorruptLogError(str(exc)) from None
            except LogReadError as exc:
                cls = ReplayError if "cannot open" in str(exc) else CorruptLogError  # missing: not crafted
                raise cls(f"the log has no {kind} policy attached, and {exc}") from None
        if data is None:
            raise ReplayError(f"the log has no {kind} policy (neither attached nor named); give --models DIR")
        if len(data) > MAX_MODEL_BYTES:
            raise CorruptLogError(
                f"{log.path}: the {kind} policy is {len(data)} bytes, over the cap of {MAX_MODEL_BYTES}"
            )
        digest = hashlib.sha256(data).hexdigest()
        if digest != sha:
            raise CorruptLogError(f"{log.path}: the {kind} policy's SHA-256 {digest} is not the logged {sha}")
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
    except LogIntegrityError as exc:
        raise CorruptLogError(str(exc)) from None
    except LogReadError as exc:
        raise ReplayError(str(exc)) from None
    check_record(log)
    try:
        steps = steps_from_log(log)
    except LogReadError as exc:
        raise CorruptLogError(str(exc)) from None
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
        print(one_line(f"dualtrack replay: error: {exc}"), file=sys.stderr)
        return exc.status
    except Exception as exc:  # noqa: BLE001 - whatever a crafted log provokes: one line, never a traceback
        print(
            one_line(f"dualtrack replay: error: {args.log}: cannot be replayed ({type(exc).__name__}: {exc})"),
            file=sys.stderr,
        )
        return EXIT_FAILED
    head = f"replay: {log.path}: {result.steps} Brain steps, models {source}, tolerance {tolerance:g}"
    if not log.complete:  # truncated: replayed as far as it goes, reported, and never a pass
        print(
            f"replay: note: {log.path} was cut short ({log.problem}): replaying the {result.steps} Brain steps "
            "up to its last whole record"
        )
        if result.agrees:
            print(f"{head}: the {result.steps} steps read agree, but the log is truncated: not a pass")
        else:
            print(f"{head}: DIVERGED")
            print(result.first.describe())
        print(
            one_line(
                f"dualtrack replay: error: {log.path}: truncated, and a truncated log never passes: {result.steps} "
                f"steps replayed ({result.differing} differ); {(log.problem or '').removeprefix('truncated: ')}"
            ),
            file=sys.stderr,
        )
        return EXIT_FAILED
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
