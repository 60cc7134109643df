"""The flight process's logger: `FlightLog` writes DIR/flight.mcap (the format: flight/log/__init__.py) as
the flight happens, with its provenance (the mission's text, the policies' bytes, the package versions,
the git revision, the settings).

Crash safety: the chunk in progress is written out (`Writer.flush`, which finishes the chunk and flushes
the stream) at every event and at least every FLUSH_INTERVAL_S of ticks, so a killed process loses at most
that much; its file has no summary section (no footer), which `read_log` (flight/log/reader.py) and
Foxglove read sequentially (or `mcap recover` rewrites with an index).

The interface (open, log_tick, log_event, close) is all the flight process uses. `log_event` may be called
from any thread (the stall watchdog's).
"""

from __future__ import annotations

import base64
import collections
import hashlib
import json
import math
import os
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from flight.log.scene import mission_scene, moving_frame
from flight.log.schemas import (
    BODY_FRAME,
    CHANNELS,
    CLOCKS_METADATA,
    ENU_FRAME,
    FLIGHT_FILE,
    FOXGLOVE_FLOAT32,
    IDENTITY_POSE,
    LIDAR_FRAME,
    LOG_FORMAT,
    METADATA_NAME,
    NED_FRAME,
    POINT_DTYPE,
    T_DECISION,
    T_EVENTS,
    T_INPUT,
    T_LOG,
    T_POINTS,
    T_POSE,
    T_SCENE,
    T_TELEMETRY,
    T_TF,
    T_TIMING,
    dumps,
    foxglove_pose,
    foxglove_schemas,
    foxglove_time,
    foxglove_transform,
    own_schemas,
    vec,
)
from perception.cloud import Cloud
from policies.brain import Decision, Observation

FLUSH_INTERVAL_S = 0.2  # a killed process loses at most this much of ticks (events are flushed at once)
MOVING_PERIOD_S = 0.2  # the moving obstacles' transforms, at 5 Hz of the vehicle's clock
MAX_MOVING_FRAMES = 100  # moving obstacles given a moving frame (the rest stay where they were at t = 0)
CLOCK_OFFSETS_KEPT = 1500  # the last minute of ticks: the "clocks" metadata's median
LOG_LINE_CHARS = 400  # an event's fields in its /log line (the whole event is on /events)
# Events that mean something went wrong: foxglove.Log levels (2 INFO, 3 WARNING, 4 ERROR)
WARNING_EVENTS = frozenset({"watchdog", "failsafe", "statustext", "cloud_sender_pinned", "compiled_in_flight", "hold"})
ERROR_EVENTS = frozenset({"error", "stalled"})


MAX_CLOUD_AGE_S = 10.0  # capture_ns: a cloud's stamp at most this much before the tick that logs it


def capture_ns(cloud: Cloud, obs: Observation, ns: int) -> int:
    """A cloud's capture time on the log's clock (Unix ns): `ns`, the tick's log time, less the cloud's age at
    the tick on the vehicle's clock (obs.t_s - capture_time_s); `ns` itself when either is not finite, and
    never later than `ns` nor more than MAX_CLOUD_AGE_S earlier."""
    return source_ns(cloud.capture_time_s, obs.t_s, ns)


def source_ns(source_s: Any, tick_s: float, ns: int) -> int:
    """A time on the vehicle's clock (a capture, a telemetry sample) on the log's clock (Unix ns): `ns`, the
    tick's log time, less its age at the tick (tick_s - source_s); `ns` itself when either is not a finite
    number, and never later than `ns` nor more than MAX_CLOUD_AGE_S earlier."""
    try:
        age_s = float(tick_s) - float(source_s)
    except (TypeError, ValueError):
        return ns
    if not math.isfinite(age_s):
        return ns
    return ns - int(round(min(max(age_s, 0.0), MAX_CLOUD_AGE_S) * 1e9))


def event_level(name: str, fields: dict) -> int:
    """A /events event's foxglove.Log level: ERROR for failures (an exit with a non-zero code, an outcome that
    is not the goal), WARNING for watchdogs, failsafes and the like, INFO for the rest."""
    if name == "error" and str(fields.get("text", "")).startswith("WARNING"):
        return 3
    if name in ERROR_EVENTS or (name == "exit" and fields.get("code") not in (0, None)):
        return 4
    if name == "outcome" and fields.get("kind") not in ("goal", None):
        return 4
    if name in WARNING_EVENTS or fields.get("insecure") is True or "warning" in name:
        return 3
    return 2


CHUNK_SIZE_BYTES = 1024 * 1024


# ---------------------------------------------------------------------------------------------------
# Provenance


def git_revision() -> str:
    """`git rev-parse HEAD` of the repository this code runs from, or "unknown"."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parents[2],
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


def package_versions() -> dict[str, str | None]:
    import platform
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in ("dualtrack", "numpy", "onnxruntime", "open3d-cpu", "open3d", "mavsdk", "pymavlink", "mcap"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


# ---------------------------------------------------------------------------------------------------
# Writing


LOG_FILE_MODE = 0o640  # owner read-write, group read, others nothing (the umask may take more away)


def _create_log_file(path: Path):
    """A new file at path, opened for writing, created with LOG_FILE_MODE before a byte is written:
    exclusively (FileExistsError if anything is there, a symlink included: it is never followed)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags, LOG_FILE_MODE)
    except FileExistsError:
        raise FileExistsError(f"{path} already exists; give --log a new folder") from None
    return os.fdopen(fd, "wb")


class FlightLog:
    """One flight's log, DIR/flight.mcap. Use `FlightLog.open(folder, meta)`; then `log_tick` once per
    control tick, `log_event` for anything else, and `close()` at the end (which writes the summary
    section; skipping it loses at most FLUSH_INTERVAL_S of ticks)."""

    def __init__(self, path: Path, meta: dict, mission=None, models: dict | None = None):
        self.path = path
        self.folder = path.parent
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self._file = _create_log_file(path)
        # enable_data_crcs: DataEnd's CRC covers the whole data section (the header and the metadata too,
        # which have no CRC of their own); a reader of older logs (CRC 0) skips the check.
        self._writer = Writer(
            self._file, chunk_size=CHUNK_SIZE_BYTES, compression=CompressionType.ZSTD, enable_data_crcs=True
        )
        self._writer.start(profile="", library=f"dualtrack {LOG_FORMAT}")
        self._channels: dict[str, int] = {}
        schemas = {**foxglove_schemas(), **own_schemas()}
        for topic, schema_name in CHANNELS:
            sid = self._writer.register_schema(schema_name, "jsonschema", dumps(schemas[schema_name]))
            self._channels[topic] = self._writer.register_channel(topic, "json", sid)
        self._last_ns = 0
        self._last_flush = time.monotonic()
        self._last_points_cloud: Cloud | None = None  # the last cloud written to /lidar/points
        self._last_input_cloud: Cloud | None = None  # the last cloud written to /brain/input
        self._last_mount = None  # the last base_link -> lidar transform written to /tf
        # log time (Unix s) less the vehicle's boot clock (s), per tick: the "clocks" metadata at close
        self._clock_offsets: collections.deque[float] = collections.deque(maxlen=CLOCK_OFFSETS_KEPT)
        self._clocks_report: dict[str, float] = {}
        self.ticks = 0
        self.closed = False
        self._write_provenance(meta, mission, models)
        ns = self._now_ns()
        enu_from_ned = {
            "timestamp": foxglove_time(ns),
            "parent_frame_id": ENU_FRAME,
            "child_frame_id": NED_FRAME,
            "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
            "rotation": {"x": math.sqrt(0.5), "y": math.sqrt(0.5), "z": 0.0, "w": 0.0},  # x_ned -> y_enu, z -> -z
        }
        # moving obstacles (flight/log/scene.py): index and velocity NED, m/s
        moving = [(i, tuple(o.velocity_mps)) for i, o in enumerate(mission.obstacles) if o.moving] if mission else []
        self._moving = moving[:MAX_MOVING_FRAMES]
        self._moving_at_s = -math.inf  # the vehicle time of their last transforms
        self._add(T_TF, {"transforms": [enu_from_ned]}, ns)
        if mission is not None:
            self._add(T_SCENE, mission_scene(mission, ns), ns)
        self._flush()

    @classmethod
    def open(cls, folder: str | Path, meta: dict, mission=None, brain=None, models: dict | None = None) -> FlightLog:
        """Create the folder (it may exist, but must not already hold a flight log) and the log file (mode
        LOG_FILE_MODE, created exclusively: never an existing file, never through a link).

        mission: the Mission (for /scene, and its `source_text`, the exact text load_mission validated, for
        the metadata's mission_yaml); when not given, the one in meta["mission_file"] is loaded here, once.
        brain: the loaded Brain, whose policies (`brain.trt`, `brain.cva`: PolicyModel) are attached as the
        bytes they were loaded from; or models: {kind: PolicyModel}. No file is read again by its path, so
        that what the log holds is what was validated and flown, whatever the paths point to by now."""
        path = Path(folder)
        path.mkdir(mode=0o750, parents=True, exist_ok=True)
        if (path / FLIGHT_FILE).exists():
            raise FileExistsError(f"{path / FLIGHT_FILE} already exists; give --log a new folder")
        if mission is None and meta.get("mission_file"):
            from flight.mission import load_mission

            mission = load_mission(meta["mission_file"])
        loaded = dict(models or {})
        for kind in ("trt", "cva", "single"):
            model = getattr(brain, kind, None)
            if kind not in loaded and model is not None and hasattr(model, "model_bytes"):
                loaded[kind] = model
        return cls(path / FLIGHT_FILE, meta, mission, loaded)

    # ---- low level (callers hold the lock, or are the constructor) ----------------------------------

    def _now_ns(self) -> int:
        ns = max(time.time_ns(), self._last_ns)  # log times never go backwards
        self._last_ns = ns
        return ns

    def _add(self, topic: str, message: dict, ns: int) -> None:
        self._writer.add_message(self._channels[topic], log_time=ns, data=dumps(message), publish_time=ns)

    def _flush(self) -> None:
        self._writer.flush()
        self._last_flush = time.monotonic()

    def _write_provenance(self, meta: dict, mission, loaded: dict | None) -> None:
        """The "dualtrack" metadata record and the policies' attachments, from what was validated and loaded
        (Mission.source_text, PolicyModel.model_bytes), never from a file read again by its path: a path
        swapped since (a symlink to a key) changes nothing here. A policy meta names that was not given
        loaded is recorded without bytes or hash ("error"); a Mission without its text logs none."""
        models: dict[str, dict] = {}
        loaded = loaded or {}
        for kind in dict.fromkeys([*(meta.get("models") or {}), *loaded]):
            model = loaded.get(kind)
            data = getattr(model, "model_bytes", None)
            if not isinstance(data, bytes) or not data:
                file = (meta.get("models") or {}).get(kind, "")
                error = "the loaded policy was not given to the log"
                models[kind] = {"file": str(file), "sha256": None, "error": error}
                continue
            name = f"models/{kind}.onnx"
            models[kind] = {
                "file": os.path.abspath(model.path),
                "sha256": hashlib.sha256(data).hexdigest(),
                "attachment": name,
            }
            self._writer.add_attachment(time.time_ns(), time.time_ns(), name, "application/octet-stream", data)
        mission_file = meta.get("mission_file")
        mission_text = getattr(mission, "source_text", None) or ""
        record = {
            "format": LOG_FORMAT,
            "mission_name": str(getattr(mission, "name", meta.get("mission", ""))),
            "mission_file": str(mission_file or ""),
            "mission_yaml": mission_text,
            "models_json": json.dumps(models),
            "versions_json": json.dumps(package_versions()),
            "git_revision": git_revision(),
            "meta_json": dumps(meta).decode("utf-8"),
        }
        self._writer.add_metadata(METADATA_NAME, record)

    # ---- the interface ---------------------------------------------------------------------------

    def log_tick(
        self,
        observation: Observation,
        decision: Decision | None,
        timing: Any,
        command: dict | None = None,
        **fields: Any,
    ) -> None:
        """One control tick. `decision` is None when the Brain was not stepped (climb, goal hold, a hold the
        flight process imposed); `timing` is a loop.TickTiming (any dataclass with to_dict() works);
        `command` is what was sent ({"kind": "velocity" | "position" | "none", "ned": [...], "yaw_rad": ...});
        `fields` are added as they are (phase, brain, watchdog states). fields["brain"] "reset+..." (step,
        transit) marks a step that reset the Brain first."""
        obs = observation
        cloud = obs.cloud
        state = {
            "t_s": float(obs.t_s),
            "reference_time_s": float(obs.reference_time_s),
            "position_ned": vec(obs.position_ned),
            "velocity_ned": vec(obs.velocity_ned),
            "quaternion_wxyz": vec(obs.quaternion_wxyz),
            "link_round_trip_s": float(obs.link_round_trip_s),
        }
        summary = None
        if cloud is not None:
            summary = {
                "scan_id": int(cloud.scan_id),
                "capture_time_s": float(cloud.capture_time_s),
                "points": int(len(cloud.points_sensor)),
            }
        timing_dict = timing.to_dict() if hasattr(timing, "to_dict") else timing
        with self._lock:
            if self.closed:
                return
            tick = self.ticks
            ns = self._now_ns()
            pose_ok = np.all(np.isfinite(state["position_ned"])) and np.all(np.isfinite(state["quaternion_wxyz"]))
            if math.isfinite(state["t_s"]):
                self._clock_offsets.append(ns * 1e-9 - state["t_s"])
            if pose_ok:
                # stamped when PX4 measured the position (fields["px4_time_s"], its boot clock), on the log's
                # clock through the tick's offset, as a cloud is at its capture; the tick's time without it
                sample_ns = source_ns((fields.get("px4_time_s") or {}).get("position"), obs.t_s, ns)
                pose = foxglove_pose(state["position_ned"], state["quaternion_wxyz"])
                self._add(T_POSE, {"timestamp": foxglove_time(sample_ns), "frame_id": NED_FRAME, "pose": pose}, ns)
                # the vehicle in the world every tick, so that Foxglove can follow it and place each cloud
                # where the vehicle was when it was captured
                q = np.asarray(state["quaternion_wxyz"], dtype=float)
                body = foxglove_transform(
                    sample_ns, NED_FRAME, BODY_FRAME, state["position_ned"], q / np.linalg.norm(q)
                )
                transforms = [body]
                if cloud is not None and cloud.mount != self._last_mount:
                    m = cloud.mount
                    transforms.append(
                        foxglove_transform(ns, BODY_FRAME, LIDAR_FRAME, m.translation_m, m.quaternion_wxyz)
                    )
                    self._last_mount = m
                self._add(T_TF, {"transforms": transforms}, ns)
            t_s = state["t_s"]
            if self._moving and math.isfinite(t_s) and abs(t_s - self._moving_at_s) >= MOVING_PERIOD_S:
                self._add(T_TF, {"transforms": self._moving_transforms(ns, t_s)}, ns)
                self._moving_at_s = t_s
            self._add(
                T_TELEMETRY,
                {"tick": tick, **state, "cloud": summary, **fields, "command": command},
                ns,
            )
            self._add(T_TIMING, {"tick": tick, **(timing_dict or {})}, ns)
            if cloud is not None and cloud is not self._last_points_cloud:
                self._add(T_POINTS, self._point_cloud(cloud, obs, ns), ns)
                self._last_points_cloud = cloud
            if decision is not None:
                reset_before = str(fields.get("brain") or "").startswith("reset+")
                brain_input = self._brain_input(tick, obs, state, reset_before)
                brain_input["transit"] = fields.get("transit")
                self._add(T_INPUT, brain_input, ns)
                self._add(T_DECISION, {"tick": tick, "t_s": state["t_s"], **_decision_dict(decision)}, ns)
            self.ticks += 1
            if time.monotonic() - self._last_flush >= FLUSH_INTERVAL_S:
                self._flush()

    def note_clocks(self, report: dict[str, float]) -> None:
        """The link's clock report (flight.link.Link.clock_report), written in the `clocks` metadata at
        close."""
        with self._lock:
            self._clocks_report = {k: float(v) for k, v in report.items()}

    def log_event(self, name: str, /, **fields: Any) -> None:
        """One event: `name` and its fields, stamped with seconds since the log was opened (monotonic), on
        /events; and the same as a line of Foxglove's Log panel on /log (foxglove.Log, its level from the
        event: `event_level`). Written out at once (with whatever ticks were pending)."""
        record = {"t_s": round(time.monotonic() - self._t0, 4), "event": name, **fields}
        with self._lock:
            if self.closed:
                return
            ns = self._now_ns()
            self._add(T_EVENTS, record, ns)
            said = fields.get("text") if isinstance(fields.get("text"), str) else None  # a message, as printed
            rest = {k: v for k, v in fields.items() if k != "text"} if said is not None else fields
            text = (said + (" " if rest else "") if said is not None else "") + (
                dumps(rest).decode("utf-8") if rest else ""
            )
            line = {
                "timestamp": foxglove_time(ns),
                "level": event_level(name, fields),
                "message": f"{name}: {text[:LOG_LINE_CHARS]}{'...' if len(text) > LOG_LINE_CHARS else ''}",
                "name": "dualtrack.flight",
                "file": "",
                "line": 0,
            }
            self._add(T_LOG, line, ns)
            self._flush()

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            if self._clock_offsets:
                offsets = np.asarray(self._clock_offsets)
                record = {
                    # Unix time = vehicle boot clock + this (the median over the last ticks): a PX4 ULog's
                    # boot-clock timestamps shifted by it overlay this log's (docs/companion.md)
                    "unix_minus_vehicle_boot_s": repr(float(np.median(offsets))),
                    "spread_s": repr(float(np.percentile(offsets, 95) - np.percentile(offsets, 5))),
                    "ticks": str(len(offsets)),
                }
                # the link's own measures (flight.link.Link.clock_report): TIMESYNC's two-way offset
                # and PX4's SYSTEM_TIME, with this same difference computed from each
                report = self._clocks_report
                if report:
                    # a measure the link could not make (no TIMESYNC answer, no SYSTEM_TIME) is left out
                    record.update({k: repr(float(v)) for k, v in report.items() if math.isfinite(v)})
                    timesync = report.get("unix_minus_monotonic_s", math.nan) - report.get(
                        "vehicle_boot_minus_monotonic_timesync_s", math.nan
                    )
                    if math.isfinite(timesync):
                        record["unix_minus_vehicle_boot_timesync_s"] = repr(float(timesync))
                self._writer.add_metadata(CLOCKS_METADATA, record)
            self._writer.finish()
            self._file.close()

    # ---- messages --------------------------------------------------------------------------------

    @staticmethod
    def _points(cloud: Cloud) -> np.ndarray:
        return np.ascontiguousarray(cloud.points_sensor, dtype=POINT_DTYPE).reshape(-1, 3)

    def _moving_transforms(self, ns: int, t_s: float) -> list[dict]:
        """ned -> obstacle_i for each moving obstacle: moved by its velocity x t_s."""
        identity = (1.0, 0.0, 0.0, 0.0)
        return [
            foxglove_transform(ns, NED_FRAME, moving_frame(i), [v * t_s for v in velocity], identity)
            for i, velocity in self._moving
        ]

    def _point_cloud(self, cloud: Cloud, obs: Observation, ns: int) -> dict:
        """foxglove.PointCloud: the raw points in the "lidar" frame, stamped at the scan's capture (on the
        log's clock: `capture_ns`), so that Foxglove places them with /tf's ned -> base_link -> lidar
        transforms of that instant, where the vehicle was when the sensor took them."""
        return {
            "timestamp": foxglove_time(capture_ns(cloud, obs, ns)),
            "frame_id": LIDAR_FRAME,
            "pose": IDENTITY_POSE,
            "point_stride": 12,
            "fields": [
                {"name": "x", "offset": 0, "type": FOXGLOVE_FLOAT32},
                {"name": "y", "offset": 4, "type": FOXGLOVE_FLOAT32},
                {"name": "z", "offset": 8, "type": FOXGLOVE_FLOAT32},
            ],
            "data": base64.b64encode(self._points(cloud).tobytes()).decode("ascii"),
        }

    def _brain_input(self, tick: int, obs: Observation, state: dict, reset_before: bool) -> dict:
        cloud = obs.cloud
        cloud_in = None
        if cloud is not None:
            same = cloud is self._last_input_cloud
            cloud_in = {
                "scan_id": int(cloud.scan_id),
                "capture_time_s": float(cloud.capture_time_s),
                "mount": {
                    "translation_m": [float(v) for v in cloud.mount.translation_m],
                    "quaternion_wxyz": [float(v) for v in cloud.mount.quaternion_wxyz],
                },
                "points": int(len(cloud.points_sensor)),
                "points_f32le_b64": None if same else base64.b64encode(self._points(cloud).tobytes()).decode("ascii"),
                "same_points": same,
                # Which sectors arrived (perception.cloud.Coverage; null: a whole scan with no sectors).
                "sector_count": None if cloud.coverage is None else int(cloud.coverage.sector_count),
                "sectors_missing": None if cloud.coverage is None else [int(i) for i in cloud.coverage.missing],
            }
            self._last_input_cloud = cloud
        return {"tick": tick, "reset_before": reset_before, **state, "cloud": cloud_in}


def _decision_dict(d: Decision) -> dict:
    t = d.timings
    return {
        "velocity_ned": vec(d.velocity_ned),
        "yaw_rad": float(d.yaw_rad),
        "acting": d.acting,
        "heuristic": float(d.heuristic),
        "reason": d.reason,
        "dropped_points": int(d.dropped_points),
        "cloud_age_s": float(d.cloud_age_s),
        "timings_ms": {
            "perception": t.perception_ms,
            "switch": t.switch_ms,
            "policy": t.policy_ms,
            "total": t.total_ms,
            "cpu": t.cpu_ms,
        },
        "guarded": bool(d.guarded),
        "governed": bool(d.governed),
        "sectors_unknown": int(d.sectors_unknown),
    }
