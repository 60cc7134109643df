"""The flight process's log: every input the decision core was given, what it decided, what was sent, and
what happened around it, in one MCAP file (`DIR/flight.mcap`), written as it happens so that a process
killed mid-flight leaves a readable log behind.

The file (mcap 1.6.0's writer; chunked, zstd; JSON message encoding with JSON Schemas, so that Foxglove
reads it as it is, without protobuf):

- `/tf` (foxglove.FrameTransforms), once at the start: "enu" -> "ned", so that Foxglove shows NED upright;
- `/scene` (foxglove.SceneUpdate), once at the start: the reference as a line strip, the obstacles at t = 0
  (boxes as cubes, cylinders, spheres; hoops as thick line loops, meshes as triangle lists), the start
  and the goal;
- `/vehicle/pose` (foxglove.PoseInFrame), every control tick: the vehicle's estimate, position NED and
  body (FRD) to NED attitude;
- `/lidar/points` (foxglove.PointCloud), each new cloud once: the raw cloud in the sensor frame (float32
  x, y, z, base64 `data`), posed in "ned" at the sensor's pose (the vehicle's estimate at the tick that
  first saw it, composed with the mount);
- `/telemetry` (dualtrack.Telemetry), every tick: the observation's summary, phase, how the Brain was
  used ("step", "reset+step", "transit", "reset+transit" or null), the watchdog flags and the command sent;
- `/loop/timing` (dualtrack.LoopTiming), every tick: deadline, lateness, period, skipped ticks, work time;
- `/brain/input` (dualtrack.BrainInput), every Brain step: exactly what Brain.step got (below), and for
  a step on the way to the mission's start, `transit`: the point and the ground's z that `Brain.transit`
  was given (null for a `Brain.step`);
- `/brain/decision` (dualtrack.BrainDecision), every Brain step: velocity, yaw, acting policy, heuristic,
  reason, dropped points, cloud age, timings, whether the brake guard lowered the command;
- `/events` (dualtrack.Event), each event: phases, watchdog trips, PX4's STATUSTEXT, counters, the exit.

Frames: "ned" is PX4's local NED frame (x north, y east, z down, metres), the frame of every position in
this file; it is a right-handed frame like any other to Foxglove, and /tf places it under "enu" (x east,
y north, z up) so that a 3D panel with display frame "enu" shows the world the right way up.

The metadata record "dualtrack" holds the mission file's text, the model files' SHA-256 hashes, the
package versions, the git revision and the flight process's settings (`meta_json`); the model files
themselves are attachments (`models/trt.onnx`, `models/cva.onnx`), so that replay needs nothing but the log.
Both are what was validated and loaded (Mission.source_text, the text load_mission checked; PolicyModel's
model_bytes, what onnxruntime was given), never a file read again by its path, which may point elsewhere
by then. The file is created exclusively, mode 0640 (LOG_FILE_MODE), before anything is written to it.

/brain/input is exact: floats are written with repr (which round-trips every double), non-finite values as
the strings "NaN", "Infinity" and "-Infinity" (strict JSON has no such numbers), and the cloud's points
as their float32 bytes, little-endian, base64 (`points_f32le_b64`). A cloud is used by several steps
(clouds come at the sensor's rate, steps at 25 Hz): its points are written with the first step that used
it, and the later steps carry `"points_f32le_b64": null, "same_points": true` (same scan id and capture
time). `reset_before` is true when the Brain was reset before the step (the start of tracking, or after a
hold the flight process imposed: the stale-telemetry watchdog); replay must do the same.

Crash safety: the chunk in progress is written out (`Writer.flush`, which finishes the chunk and flushes
the stream) at every event and at least every FLUSH_INTERVAL_S of ticks, so a killed process loses at most
that much; its file has no summary section (no footer), which `read_log` and Foxglove read sequentially
(or `mcap recover` rewrites with an index).

The interface (open, log_tick, log_event, close) is all the flight process uses. `log_event` may be called
from any thread (the stall watchdog's).
"""

from __future__ import annotations

import base64
import dataclasses
import enum
import hashlib
import io
import json
import math
import os
import stat
import struct
import subprocess
import threading
import time
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import CompressionType, Writer

from perception.cloud import Cloud, Coverage, SensorMount
from perception.frames import quat_multiply
from policies.brain import Decision, Observation

FLIGHT_FILE = "flight.mcap"
METADATA_NAME = "dualtrack"
LOG_FORMAT = "dualtrack-flight-log/1"
FLUSH_INTERVAL_S = 0.2  # a killed process loses at most this much of ticks (events are flushed at once)
CHUNK_SIZE_BYTES = 1024 * 1024
NED_FRAME, ENU_FRAME, LIDAR_FRAME = "ned", "enu", "lidar"

T_TF, T_SCENE, T_POSE, T_POINTS = "/tf", "/scene", "/vehicle/pose", "/lidar/points"
T_TELEMETRY, T_TIMING, T_INPUT, T_DECISION, T_EVENTS = (
    "/telemetry",
    "/loop/timing",
    "/brain/input",
    "/brain/decision",
    "/events",
)
TOPICS = (T_TF, T_SCENE, T_POSE, T_POINTS, T_TELEMETRY, T_TIMING, T_INPUT, T_DECISION, T_EVENTS)
_POINT_DTYPE = np.dtype("<f4")
_FLOAT32 = 7  # foxglove.NumericType.FLOAT32


# ---------------------------------------------------------------------------------------------------
# JSON: exact floats, non-finite values as strings


def _clean(x: Any) -> Any:
    """A JSON-ready copy of x: floats as they are (repr round-trips them), non-finite ones as "NaN",
    "Infinity" or "-Infinity"; arrays, numpy scalars, paths, enums and dataclasses converted."""
    if isinstance(x, float):
        if math.isfinite(x):
            return x
        return "NaN" if x != x else ("Infinity" if x > 0 else "-Infinity")
    if x is None or isinstance(x, (str, bool, int)):
        return x
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, np.generic):
        return _clean(x.item())
    if isinstance(x, enum.Enum):
        return x.name
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _clean(dataclasses.asdict(x))
    return str(x)


def _dumps(x: Any) -> bytes:
    return json.dumps(_clean(x), allow_nan=False, separators=(",", ":")).encode("utf-8")


_NON_FINITE = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}


def _num(v: Any) -> float:
    """A logged number back: a JSON number, or one of the strings non-finite values are written as
    (anything else is a TypeError)."""
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return float(v)
    if isinstance(v, str) and v in _NON_FINITE:
        return _NON_FINITE[v]
    raise TypeError(f"{str(v)[:40]!r} is not a logged number")


def _nums(values: Iterable[Any], n: int | None = None) -> np.ndarray:
    """A logged list of numbers (of exactly n where given) back as floats."""
    if not isinstance(values, list) or (n is not None and len(values) != n):
        raise TypeError(f"expected a list of {n or 'some'} numbers, got {str(values)[:60]}")
    return np.array([_num(v) for v in values], dtype=float)


def _vec(x: Any) -> list[float]:
    return [float(v) for v in np.asarray(x, dtype=float).ravel()]


# ---------------------------------------------------------------------------------------------------
# JSON Schemas (Foxglove's published ones for foxglove.*, written out here; our own for dualtrack.*)

_NUMBER, _INTEGER, _STRING, _BOOL = {"type": "number"}, {"type": "integer"}, {"type": "string"}, {"type": "boolean"}
_TIME = {
    "type": "object",
    "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
}


def _obj(title: str, **props: Any) -> dict:
    return {"title": title, "type": "object", "properties": props}


_VECTOR3 = _obj("foxglove.Vector3", x=_NUMBER, y=_NUMBER, z=_NUMBER)
_POINT3 = _obj("foxglove.Point3", x=_NUMBER, y=_NUMBER, z=_NUMBER)
_QUATERNION = _obj("foxglove.Quaternion", x=_NUMBER, y=_NUMBER, z=_NUMBER, w=_NUMBER)
_POSE = _obj("foxglove.Pose", position=_VECTOR3, orientation=_QUATERNION)
_COLOR = _obj("foxglove.Color", r=_NUMBER, g=_NUMBER, b=_NUMBER, a=_NUMBER)
_KEY_VALUE = _obj("foxglove.KeyValuePair", key=_STRING, value=_STRING)


def _array(items: dict) -> dict:
    return {"type": "array", "items": items}


def _foxglove_schemas() -> dict[str, dict]:
    numeric_type = {
        "title": "foxglove.NumericType",
        "oneOf": [
            {"title": name, "const": k}
            for k, name in enumerate(
                ("UNKNOWN", "UINT8", "INT8", "UINT16", "INT16", "UINT32", "INT32", "FLOAT32", "FLOAT64")
            )
        ],
    }
    field_schema = _obj("foxglove.PackedElementField", name=_STRING, offset=_INTEGER, type=numeric_type)
    point_cloud = _obj(
        "foxglove.PointCloud",
        timestamp=_TIME,
        frame_id=_STRING,
        pose=_POSE,
        point_stride=_INTEGER,
        fields=_array(field_schema),
        data={"type": "string", "contentEncoding": "base64"},
    )
    pose_in_frame = _obj("foxglove.PoseInFrame", timestamp=_TIME, frame_id=_STRING, pose=_POSE)
    transform = _obj(
        "foxglove.FrameTransform",
        timestamp=_TIME,
        parent_frame_id=_STRING,
        child_frame_id=_STRING,
        translation=_VECTOR3,
        rotation=_QUATERNION,
    )
    transforms = _obj("foxglove.FrameTransforms", transforms=_array(transform))
    line_type = {
        "title": "foxglove.LineType",
        "oneOf": [{"title": n, "const": k} for k, n in enumerate(("LINE_STRIP", "LINE_LOOP", "LINE_LIST"))],
    }
    sized = {"pose": _POSE, "size": _VECTOR3, "color": _COLOR}
    entity = _obj(
        "foxglove.SceneEntity",
        timestamp=_TIME,
        frame_id=_STRING,
        id=_STRING,
        lifetime={"type": "object", "title": "duration", "properties": {"sec": _INTEGER, "nsec": _INTEGER}},
        frame_locked=_BOOL,
        metadata=_array(_KEY_VALUE),
        arrows=_array(_obj("foxglove.ArrowPrimitive")),
        cubes=_array(_obj("foxglove.CubePrimitive", **sized)),
        spheres=_array(_obj("foxglove.SpherePrimitive", **sized)),
        cylinders=_array(_obj("foxglove.CylinderPrimitive", **sized, bottom_scale=_NUMBER, top_scale=_NUMBER)),
        lines=_array(
            _obj(
                "foxglove.LinePrimitive",
                type=line_type,
                pose=_POSE,
                thickness=_NUMBER,
                scale_invariant=_BOOL,
                points=_array(_POINT3),
                color=_COLOR,
                colors=_array(_COLOR),
                indices=_array(_INTEGER),
            )
        ),
        triangles=_array(
            _obj(
                "foxglove.TriangleListPrimitive",
                pose=_POSE,
                points=_array(_POINT3),
                color=_COLOR,
                colors=_array(_COLOR),
                indices=_array(_INTEGER),
            )
        ),
        texts=_array(_obj("foxglove.TextPrimitive")),
        models=_array(_obj("foxglove.ModelPrimitive")),
    )
    deletion = _obj("foxglove.SceneEntityDeletion", timestamp=_TIME, type=_INTEGER, id=_STRING)
    scene = _obj("foxglove.SceneUpdate", deletions=_array(deletion), entities=_array(entity))
    return {
        "foxglove.PointCloud": point_cloud,
        "foxglove.PoseInFrame": pose_in_frame,
        "foxglove.FrameTransforms": transforms,
        "foxglove.SceneUpdate": scene,
    }


# Numbers in dualtrack.* messages may also be the strings "NaN", "Infinity", "-Infinity".
_REAL = {"type": ["number", "string"]}
_VEC = {"type": "array", "items": _REAL}


def _own_schemas() -> dict[str, dict]:
    mount = _obj("dualtrack.SensorMount", translation_m=_VEC, quaternion_wxyz=_VEC)
    cloud_in = _obj(
        "dualtrack.CloudInput",
        scan_id=_INTEGER,
        capture_time_s=_REAL,
        mount=mount,
        points=_INTEGER,
        points_f32le_b64={"type": ["string", "null"], "contentEncoding": "base64"},
        same_points=_BOOL,
        sector_count={"type": ["integer", "null"]},
        sectors_missing={"type": ["array", "null"], "items": _INTEGER},
    )
    obs = {
        "t_s": _REAL,
        "reference_time_s": _REAL,
        "position_ned": _VEC,
        "velocity_ned": _VEC,
        "quaternion_wxyz": _VEC,
        "link_round_trip_s": _REAL,
    }
    return {
        "dualtrack.BrainInput": _obj(
            "dualtrack.BrainInput",
            tick=_INTEGER,
            reset_before=_BOOL,
            **obs,
            cloud={"oneOf": [cloud_in, {"type": "null"}]},
            transit={"oneOf": [_obj("dualtrack.Transit", target_ned=_VEC, ground_z_ned=_REAL), {"type": "null"}]},
        ),
        "dualtrack.BrainDecision": _obj(
            "dualtrack.BrainDecision",
            tick=_INTEGER,
            t_s=_REAL,
            velocity_ned=_VEC,
            yaw_rad=_REAL,
            acting=_STRING,
            heuristic=_REAL,
            reason=_STRING,
            dropped_points=_INTEGER,
            cloud_age_s=_REAL,
            timings_ms=_obj(
                "dualtrack.StepTimings", perception=_REAL, switch=_REAL, policy=_REAL, total=_REAL, cpu=_REAL
            ),
            guarded=_BOOL,
            governed=_BOOL,
            sectors_unknown=_INTEGER,
        ),
        "dualtrack.Telemetry": _obj(
            "dualtrack.Telemetry",
            tick=_INTEGER,
            **obs,
            cloud={"type": ["object", "null"]},
            phase=_STRING,
            brain={"type": ["string", "null"]},
            telemetry_stale=_BOOL,
            stream_cut=_BOOL,
            command={"type": ["object", "null"]},
        ),
        "dualtrack.LoopTiming": _obj("dualtrack.LoopTiming", tick=_INTEGER),
        "dualtrack.Event": _obj("dualtrack.Event", t_s=_REAL, event=_STRING),
    }


_CHANNELS = (
    (T_TF, "foxglove.FrameTransforms"),
    (T_SCENE, "foxglove.SceneUpdate"),
    (T_POSE, "foxglove.PoseInFrame"),
    (T_POINTS, "foxglove.PointCloud"),
    (T_TELEMETRY, "dualtrack.Telemetry"),
    (T_TIMING, "dualtrack.LoopTiming"),
    (T_INPUT, "dualtrack.BrainInput"),
    (T_DECISION, "dualtrack.BrainDecision"),
    (T_EVENTS, "dualtrack.Event"),
)


# ---------------------------------------------------------------------------------------------------
# Geometry for Foxglove


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _fox_pose(position, q_wxyz) -> dict:
    p, q = [float(v) for v in position], [float(v) for v in q_wxyz]
    return {
        "position": {"x": p[0], "y": p[1], "z": p[2]},
        "orientation": {"x": q[1], "y": q[2], "z": q[3], "w": q[0]},
    }


_IDENTITY_POSE = _fox_pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))


def _yaw_quat(yaw_rad: float) -> tuple[float, float, float, float]:
    """About NED z (down): a positive yaw turns north towards east."""
    return (math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2))


def _colour(r: float, g: float, b: float, a: float = 1.0) -> dict:
    return {"r": r, "g": g, "b": b, "a": a}


def _scene(mission, ns: int) -> dict:
    """The SceneUpdate of a mission: the reference as a line strip, each obstacle (where it is at t = 0;
    moving ones say their velocity in the entity's metadata), the start and the goal."""
    from policies.reference import Reference

    stamp = _stamp(ns)
    reference = Reference.from_mission(mission)
    line = [{"x": float(p[0]), "y": float(p[1]), "z": float(p[2])} for p in reference.sample(step_m=0.1)]

    def entity(eid: str, **prims: Any) -> dict:
        meta = prims.pop("metadata", [])
        return {
            "timestamp": stamp,
            "frame_id": NED_FRAME,
            "id": eid,
            "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False,
            "metadata": meta,
            **prims,
        }

    goal_d = 2 * mission.goal_radius_m
    entities = [
        entity(
            "reference",
            lines=[
                {
                    "type": 0,
                    "pose": _IDENTITY_POSE,
                    "thickness": 0.04,
                    "scale_invariant": False,
                    "points": line,
                    "color": _colour(0.1, 0.15, 0.2),
                    "colors": [],
                    "indices": [],
                }
            ],
            metadata=[{"key": "kind", "value": mission.reference.kind}],
        ),
        entity(
            "start",
            spheres=[
                {
                    "pose": _fox_pose(mission.start_ned, (1, 0, 0, 0)),
                    "size": {"x": 0.2, "y": 0.2, "z": 0.2},
                    "color": _colour(0.15, 0.68, 0.38),
                }
            ],
        ),
        entity(
            "goal",
            spheres=[
                {
                    "pose": _fox_pose(mission.goal_ned, (1, 0, 0, 0)),
                    "size": {"x": goal_d, "y": goal_d, "z": goal_d},
                    "color": _colour(0.56, 0.27, 0.68, 0.4),
                }
            ],
        ),
    ]
    grey, orange = _colour(0.5, 0.55, 0.55, 0.85), _colour(0.9, 0.49, 0.13, 0.85)
    world = None
    for i, spec in enumerate(mission.obstacles):
        colour = orange if spec.moving else grey
        meta = [{"key": "kind", "value": spec.kind}]
        if spec.moving:
            meta.append({"key": "velocity_mps", "value": json.dumps(list(spec.velocity_mps))})
        c = spec.center
        if spec.kind == "box":
            prim = {
                "pose": _fox_pose(c, _yaw_quat(spec.yaw_rad)),
                "size": {"x": spec.size[0], "y": spec.size[1], "z": spec.size[2]},
                "color": colour,
            }
            entities.append(entity(f"obstacle_{i}", cubes=[prim], metadata=meta))
        elif spec.kind == "cylinder":  # upright: its axis is NED z, as Foxglove's is the frame's z
            d = 2 * spec.radius_m
            prim = {
                "pose": _fox_pose(c, (1, 0, 0, 0)),
                "size": {"x": d, "y": d, "z": spec.height_m},
                "bottom_scale": 1.0,
                "top_scale": 1.0,
                "color": colour,
            }
            entities.append(entity(f"obstacle_{i}", cylinders=[prim], metadata=meta))
        elif spec.kind == "sphere":
            d = 2 * spec.radius_m
            prim = {"pose": _fox_pose(c, (1, 0, 0, 0)), "size": {"x": d, "y": d, "z": d}, "color": colour}
            entities.append(entity(f"obstacle_{i}", spheres=[prim], metadata=meta))
        elif spec.kind == "hoop":  # a ring in the vertical plane across its axis, as thick as the tube
            theta = np.linspace(0.0, 2 * math.pi, 64, endpoint=False)
            ring = np.stack([np.zeros_like(theta), np.cos(theta), np.sin(theta)], axis=1) * spec.radius_m
            cy, sy = math.cos(spec.yaw_rad), math.sin(spec.yaw_rad)
            ring = ring @ np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]]).T + np.asarray(c, dtype=float)
            prim = {
                "type": 1,  # LINE_LOOP
                "pose": _IDENTITY_POSE,
                "thickness": 2 * spec.tube_m,
                "scale_invariant": False,
                "points": [{"x": float(a), "y": float(b), "z": float(z)} for a, b, z in ring],
                "color": colour,
                "colors": [],
                "indices": [],
            }
            entities.append(entity(f"obstacle_{i}", lines=[prim], metadata=meta))
        else:  # mesh: the world's own triangles (Open3D reads them; without it, the entity says so)
            if world is None:
                try:
                    from sitl.world import World

                    world = World.from_mission(mission)
                except ImportError:
                    world = False
            if world is False:
                meta.append({"key": "geometry", "value": "not drawn: open3d is not installed"})
                entities.append(entity(f"obstacle_{i}", metadata=meta))
                continue
            placed = world.obstacles[i]
            v = placed.vertices_at(0.0)[placed.triangles].reshape(-1, 3)
            prim = {
                "pose": _IDENTITY_POSE,
                "points": [{"x": float(a), "y": float(b), "z": float(z)} for a, b, z in v],
                "color": colour,
                "colors": [],
                "indices": [],
            }
            entities.append(entity(f"obstacle_{i}", triangles=[prim], metadata=meta))
    return {"deletions": [], "entities": entities}


# ---------------------------------------------------------------------------------------------------
# Provenance


def git_revision() -> str:
    """`git rev-parse HEAD` of the repository this code runs from, or "unknown"."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parents[1],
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
        schemas = {**_foxglove_schemas(), **_own_schemas()}
        for topic, schema_name in _CHANNELS:
            sid = self._writer.register_schema(schema_name, "jsonschema", _dumps(schemas[schema_name]))
            self._channels[topic] = self._writer.register_channel(topic, "json", sid)
        self._last_ns = 0
        self._last_flush = time.monotonic()
        self._last_points_cloud: Cloud | None = None  # the last cloud written to /lidar/points
        self._last_input_cloud: Cloud | None = None  # the last cloud written to /brain/input
        self.ticks = 0
        self.closed = False
        self._write_provenance(meta, mission, models)
        ns = self._now_ns()
        enu_from_ned = {
            "timestamp": _stamp(ns),
            "parent_frame_id": ENU_FRAME,
            "child_frame_id": NED_FRAME,
            "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
            "rotation": {"x": math.sqrt(0.5), "y": math.sqrt(0.5), "z": 0.0, "w": 0.0},  # x_ned -> y_enu, z -> -z
        }
        self._add(T_TF, {"transforms": [enu_from_ned]}, ns)
        if mission is not None:
            self._add(T_SCENE, _scene(mission, ns), ns)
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
        self._writer.add_message(self._channels[topic], log_time=ns, data=_dumps(message), publish_time=ns)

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
            "meta_json": _dumps(meta).decode("utf-8"),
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
            "position_ned": _vec(obs.position_ned),
            "velocity_ned": _vec(obs.velocity_ned),
            "quaternion_wxyz": _vec(obs.quaternion_wxyz),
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
            if pose_ok:
                pose = _fox_pose(state["position_ned"], state["quaternion_wxyz"])
                self._add(T_POSE, {"timestamp": _stamp(ns), "frame_id": NED_FRAME, "pose": pose}, ns)
            self._add(
                T_TELEMETRY,
                {"tick": tick, **state, "cloud": summary, **fields, "command": command},
                ns,
            )
            self._add(T_TIMING, {"tick": tick, **(timing_dict or {})}, ns)
            if cloud is not None and cloud is not self._last_points_cloud:
                self._add(T_POINTS, self._point_cloud(cloud, obs, bool(pose_ok), ns), ns)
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

    def log_event(self, name: str, /, **fields: Any) -> None:
        """One event: `name` and its fields, stamped with seconds since the log was opened (monotonic).
        Written out at once (with whatever ticks were pending)."""
        record = {"t_s": round(time.monotonic() - self._t0, 4), "event": name, **fields}
        with self._lock:
            if self.closed:
                return
            self._add(T_EVENTS, record, self._now_ns())
            self._flush()

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._writer.finish()
            self._file.close()

    # ---- messages --------------------------------------------------------------------------------

    @staticmethod
    def _points(cloud: Cloud) -> np.ndarray:
        return np.ascontiguousarray(cloud.points_sensor, dtype=_POINT_DTYPE).reshape(-1, 3)

    def _point_cloud(self, cloud: Cloud, obs: Observation, pose_ok: bool, ns: int) -> dict:
        """foxglove.PointCloud: the raw points in the sensor frame; its pose is the sensor's in NED at this
        tick (the vehicle's estimate composed with the mount), or the "lidar" frame itself without one."""
        m = cloud.mount
        if pose_ok:
            r = _quat_to_matrix(obs.quaternion_wxyz)
            position = np.asarray(obs.position_ned, dtype=float) + r @ np.asarray(m.translation_m, dtype=float)
            q = quat_multiply(np.asarray(obs.quaternion_wxyz, dtype=float), np.asarray(m.quaternion_wxyz, dtype=float))
            frame, pose = NED_FRAME, _fox_pose(position, q / np.linalg.norm(q))
        else:
            frame, pose = LIDAR_FRAME, _IDENTITY_POSE
        return {
            "timestamp": _stamp(ns),
            "frame_id": frame,
            "pose": pose,
            "point_stride": 12,
            "fields": [
                {"name": "x", "offset": 0, "type": _FLOAT32},
                {"name": "y", "offset": 4, "type": _FLOAT32},
                {"name": "z", "offset": 8, "type": _FLOAT32},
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


def _quat_to_matrix(q) -> np.ndarray:
    from perception.frames import quat_wxyz_to_matrix

    return quat_wxyz_to_matrix(q)


def _decision_dict(d: Decision) -> dict:
    t = d.timings
    return {
        "velocity_ned": _vec(d.velocity_ned),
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


# ---------------------------------------------------------------------------------------------------
# Reading a log back (replay, `dualtrack fly`, tests)
#
# The reader trusts nothing the file says (docs/companion.md, "Log integrity"): it reads regular files only,
# of at most MAX_LOG_BYTES, one record at a time (never more than the file holds, never more than the caps
# below), verifies every CRC the file carries (chunks, attachments, the data section, the summary), every
# length against its container, and, for a file with its footer, the summary (statistics, chunk, attachment
# and metadata indexes, summary offsets) against what the data section really held. What fails is a
# LogIntegrityError; a file without its footer (the flight process died) is read up to its last whole
# record and flagged `truncated`, or refused (LogTruncatedError) where the caller wants whole logs only.

MCAP_MAGIC = b"\x89MCAP0\r\n"
MAX_LOG_BYTES = 8 << 30  # the file
MAX_RECORD_BYTES = 512 << 20  # one record outside a chunk (a chunk's compressed bytes, an attachment, ...)
MAX_MESSAGE_BYTES = 128 << 20  # one message record's data, any topic (decoded or not): MAX_SCENE_JSON_BYTES
# One chunk's uncompressed size, checked before anything is decompressed: the writer closes a chunk once it
# holds CHUNK_SIZE_BYTES (1 MiB), so a chunk is at most that, its last message and the schemas (20 kB).
MAX_CHUNK_BYTES = MAX_MESSAGE_BYTES + (32 << 20)
MAX_UNCOMPRESSED_BYTES = 32 << 30  # all chunks together
MAX_SUMMARY_BYTES = 256 << 20  # the summary section
# JSON a message may decode to. Bytes count little: JSON decodes to up to ~25 times its size in Python
# objects (`[{},{},...]`: 3 bytes a dict of 64), so the caps count, on the bytes and before json.loads,
# the containers ('{' and '[') and the values (',' + containers + 1: every value but a container's first
# follows a comma; a bracket or a comma inside a string counts too, which only overestimates).
# Measured on a real flight (five_obstacles, --fdm simple, 16.5 s, 18.5k-point scans at 10 Hz): the largest
# message is a cloud, 222,331 bytes (/brain/input; /lidar/points 222,128), with 11 containers; of the other
# topics /scene 11,840 bytes and 251 containers (it grows with the mission), /events 723 and 5, /telemetry
# 618 and 9. The cloud receiver takes scans of up to 2^20 points (flight/cloud_wire.py), 16.8 MB of base64.
MAX_MESSAGE_JSON_BYTES = 32 << 20  # a decoded message (/scene: MAX_SCENE_JSON_BYTES): 2x the largest scan
MAX_SCENE_JSON_BYTES = MAX_MESSAGE_BYTES  # /scene: the reference every 0.1 m, the obstacles, mesh triangles
MAX_JSON_CONTAINERS = 4096  # dicts and lists in a decoded message, or a metadata JSON (real: 11 at most)
MAX_SCENE_JSON_CONTAINERS = 1 << 21  # in /scene: a point is a dict (a 2000 m reference: 20k; meshes: 3/triangle)
# The decoded messages of one read_log together, as estimated before each is decoded: its bytes plus
# DECODED_BYTES_PER_VALUE for each value it may hold (measured: at most 105 bytes a value beyond its text, in
# CPython 3.11, for the worst shapes: unique keys with floats, nested empty containers, short strings). The
# real flight above charges 1.3 MB/s for replay's topics (/brain/input, /brain/decision: 21.8 MB estimated,
# 20.9 MB held) and 2.8 MB/s for all: about 54 and 25 minutes of such a flight fit; a crafted file is
# refused at 4 GiB (and, far sooner, by the caps on one message), never at MemoryError.
MAX_DECODED_JSON_BYTES = 4 << 30
DECODED_BYTES_PER_VALUE = 128
MAX_RECORDS = 50_000_000  # records in the file, those inside chunks included
MAX_ATTACHMENTS, MAX_METADATA = 64, 64
MAX_JSON_DEPTH = 64  # nesting of any JSON the reader decodes
MAX_METADATA_JSON_BYTES = 4 << 20  # meta_json, models_json, versions_json
MAX_MISSION_TEXT_BYTES = 4 << 20  # the mission file's text in the metadata
MAX_MODEL_BYTES = 256 << 20  # a policy file, attached or named by the log
_ZSTD_MAX_WINDOW = 1 << 27  # zstd's own default limit for decompression
_PIECE = 1 << 20  # decompression proceeds in pieces of this size


class LogReadError(ValueError):
    """Not a flight log that can be read: cannot be opened, not a regular file, not MCAP (exit 2 in replay)."""


class LogIntegrityError(LogReadError):
    """An MCAP file whose content is damaged or crafted: a CRC, length, count or cap that does not hold, a
    record or message that cannot be decoded (exit 1 in replay)."""


class LogTruncatedError(LogIntegrityError):
    """A file without its footer (the writer died), where the caller asked for a whole log."""


@dataclass
class LoggedMessage:
    log_time_ns: int
    data: dict


@dataclass
class McapLog:
    """What `read_log` found. complete: the file ends with its footer and every check passed; truncated: it
    has no footer (a process killed mid-write) and was read up to its last whole record; problem: what
    ended the reading of a truncated file, or None."""

    path: Path
    messages: dict[str, list[LoggedMessage]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    complete: bool = False
    problem: str | None = None
    truncated: bool = False

    def topic(self, name: str) -> list[dict]:
        return [m.data for m in self.messages.get(name, [])]

    @property
    def dualtrack(self) -> dict[str, str]:
        return self.metadata.get(METADATA_NAME, {})

    @property
    def meta(self) -> dict:
        """meta_json as an object ({} when absent); LogIntegrityError if it is not a bounded JSON object."""
        return _metadata_object(self.dualtrack, "meta_json")

    @property
    def models(self) -> dict[str, dict]:
        return _metadata_object(self.dualtrack, "models_json")


def _metadata_object(record: dict[str, str], key: str) -> dict:
    text = record.get(key)
    if not text:
        return {}
    value = bounded_json(text, f"the dualtrack metadata's {key}", MAX_METADATA_JSON_BYTES)
    if not isinstance(value, dict):
        raise LogIntegrityError(f"the dualtrack metadata's {key} is a JSON {type(value).__name__}, not an object")
    return value


def _no_constant(name: str):
    raise ValueError(f"the bare constant {name} (the log writes non-finite numbers as strings)")


def json_shape(data: bytes | bytearray | str, start: int = 0, end: int | None = None) -> tuple[int, int]:
    """(containers, values) of the JSON in data[start:end], upper bounds counted on its text without decoding
    or copying it: every '{' and '[', and every ',' plus the containers plus one."""
    end = len(data) if end is None else end
    brace, bracket, comma = ("{", "[", ",") if isinstance(data, str) else (b"{", b"[", b",")
    containers = data.count(brace, start, end) + data.count(bracket, start, end)
    return containers, data.count(comma, start, end) + containers + 1


def bounded_json(
    data: bytes | str,
    what: str,
    max_bytes: int,
    max_depth: int = MAX_JSON_DEPTH,
    max_containers: int | None = MAX_JSON_CONTAINERS,
) -> Any:
    """json.loads of at most max_bytes holding at most max_containers dicts and lists (counted on the text,
    before decoding; None: not counted here, the caller did), nested at most max_depth deep, strict JSON (no
    NaN tokens); anything else raises LogIntegrityError naming `what`."""
    if len(data) > max_bytes:
        raise LogIntegrityError(f"{what}: {len(data)} bytes of JSON, over the cap of {max_bytes}")
    if max_containers is not None:
        containers, _ = json_shape(data)
        if containers > max_containers:
            raise LogIntegrityError(
                f"{what}: JSON of up to {containers} objects and arrays, over the cap of {max_containers}"
            )
    try:
        value = json.loads(data, parse_constant=_no_constant)
    except RecursionError:
        raise LogIntegrityError(f"{what}: JSON nested too deeply") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise LogIntegrityError(f"{what}: not valid JSON ({str(exc)[:80]})") from None
    if isinstance(value, (dict, list)):
        level, depth = [value], 1
        while level:
            if depth > max_depth:
                raise LogIntegrityError(f"{what}: JSON nested deeper than {max_depth}")
            nxt = []
            for v in level:
                for c in v.values() if isinstance(v, dict) else v:
                    if isinstance(c, (dict, list)):
                        nxt.append(c)
            level, depth = nxt, depth + 1
    return value


def open_regular_file(path: str | Path, max_bytes: int, what: str = "file"):
    """(binary file object, size) of a regular file of at most max_bytes. Opened without blocking (a FIFO
    or a device is refused, never waited on or read) and checked on the opened descriptor, so that the
    path cannot be swapped in between. Raises LogReadError (missing, unreadable, not a regular file) or
    LogIntegrityError (larger than max_bytes)."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except (OSError, ValueError) as exc:
        raise LogReadError(f"{path}: cannot open the {what}: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = next(
                (
                    n
                    for test, n in (
                        (stat.S_ISDIR, "a folder"),
                        (stat.S_ISFIFO, "a FIFO"),
                        (stat.S_ISCHR, "a device"),
                        (stat.S_ISBLK, "a device"),
                        (stat.S_ISSOCK, "a socket"),
                    )
                    if test(st.st_mode)
                ),
                "not a regular file",
            )
            raise LogReadError(f"{path}: the {what} is {kind}, not a regular file: refused")
        if st.st_size > max_bytes:
            raise LogIntegrityError(f"{path}: the {what} is {st.st_size} bytes, over the cap of {max_bytes}")
        f = os.fdopen(fd, "rb", buffering=0)
    except BaseException:
        os.close(fd)
        raise
    return f, st.st_size


def read_regular_file(path: str | Path, max_bytes: int, what: str = "file") -> bytes:
    """The bytes of a regular file of at most max_bytes (open_regular_file's checks)."""
    f, size = open_regular_file(path, max_bytes, what)
    with f:
        data = _read_exactly(f, size)
        if data is None or f.read(1):
            raise LogIntegrityError(f"{path}: the {what} changed size while it was read")
    return data


def _read_exactly(f, n: int) -> bytes | None:
    parts, got = [], 0
    while got < n:
        piece = f.read(min(n - got, 64 << 20))
        if not piece:
            return None
        parts.append(piece)
        got += len(piece)
    return b"".join(parts)


class _Short(Exception):
    """A record's fields run past the record's end."""


class _Fields(ReadDataStream):
    """mcap's field reader over one record's bytes, where a short read is an error (mcap's returns less)."""

    def __init__(self, data: bytes):
        super().__init__(io.BytesIO(data))
        self._size = len(data)

    def read(self, length: int) -> bytes:
        if length < 0 or length > self._size - self.count:
            raise _Short()
        return super().read(length) if length else b""

    def read_prefixed_string(self) -> str:
        return str(self.read(self.read4()), "utf-8")

    @property
    def left(self) -> int:
        return self._size - self.count


_RECORDS = {
    Opcode.HEADER: Header,
    Opcode.SCHEMA: Schema,
    Opcode.CHANNEL: Channel,
    Opcode.CHUNK: Chunk,
    Opcode.MESSAGE_INDEX: MessageIndex,
    Opcode.METADATA: Metadata,
    Opcode.DATA_END: DataEnd,
    Opcode.STATISTICS: Statistics,
    Opcode.CHUNK_INDEX: ChunkIndex,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex,
    Opcode.METADATA_INDEX: MetadataIndex,
    Opcode.SUMMARY_OFFSET: SummaryOffset,
    Opcode.FOOTER: Footer,
}


def _name(opcode: int) -> str:
    try:
        return Opcode(opcode).name
    except ValueError:
        return f"unknown (opcode 0x{opcode:02x})"


def _parse(opcode: int, body: bytes, where: str):
    """The record of `opcode` from its body; every field inside the body, and the body used to its end."""
    fields = _Fields(body)
    try:
        if opcode == Opcode.MESSAGE:
            if len(body) < 22:
                raise _Short()
            record = Message.read(fields, len(body))
        elif opcode == Opcode.ATTACHMENT:
            record = Attachment.read(fields)  # its CRC is checked by the caller
        else:
            record = _RECORDS[opcode].read(fields)
    except (_Short, struct.error):
        raise LogIntegrityError(f"{where}: a {_name(opcode)} record whose fields run past its length") from None
    except UnicodeDecodeError:
        raise LogIntegrityError(f"{where}: a {_name(opcode)} record with a string that is not UTF-8") from None
    if fields.left:
        raise LogIntegrityError(f"{where}: a {_name(opcode)} record with {fields.left} bytes after its fields")
    return record


def _decompress(compression: str, data: bytes, size: int, where: str) -> bytes | bytearray:
    """A chunk's records, decompressed in pieces (zstd: into one buffer of `size`) and never beyond `size`
    (its declared uncompressed size, already checked against the caps): a chunk that expands further is
    refused, not expanded."""
    if compression == "":
        out = data
    else:
        parts, got = [], 0
        try:
            if compression == "zstd":
                import zstandard

                # Into one buffer of the declared size (no pieces joined: the chunk is held once, not twice),
                # then one byte more is asked for: a chunk that has it expands past what it declared.
                reader = zstandard.ZstdDecompressor(max_window_size=_ZSTD_MAX_WINDOW).stream_reader(data)
                buffer = bytearray(size)
                view = memoryview(buffer)
                while got < size:
                    n = reader.readinto(view[got : min(size, got + _PIECE)])
                    if not n:
                        break
                    got += n
                view.release()
                if got == size and reader.read(1):
                    raise LogIntegrityError(f"{where}: a chunk that declares {size} uncompressed bytes but holds more")
                if got < size:
                    raise LogIntegrityError(f"{where}: a chunk that declares {size} uncompressed bytes but holds {got}")
                parts = [buffer]
            elif compression == "lz4":
                import lz4.frame

                d, feed = lz4.frame.LZ4FrameDecompressor(), data
                while got <= size and not d.eof:
                    piece = d.decompress(feed, max_length=min(_PIECE, size + 1 - got))
                    feed = b""
                    if not piece and d.needs_input:
                        break
                    parts.append(piece)
                    got += len(piece)
            else:
                raise LogIntegrityError(f"{where}: a chunk compressed with {compression[:20]!r}, not zstd or lz4")
        except LogIntegrityError:
            raise
        except Exception as exc:  # zstandard.ZstdError, lz4's RuntimeError: damaged compressed data
            raise LogIntegrityError(
                f"{where}: a chunk whose {compression} data is damaged ({type(exc).__name__})"
            ) from None
        out = parts[0] if len(parts) == 1 else b"".join(parts)
    if len(out) != size:
        more = "more" if len(out) > size else f"{len(out)}"
        raise LogIntegrityError(f"{where}: a chunk that declares {size} uncompressed bytes but holds {more}")
    return out


@dataclass
class _ChunkSeen:
    offset: int
    length: int  # the whole record, opcode and length included (as a ChunkIndex says)
    chunk: Chunk
    compressed_size: int
    messages: dict[int, tuple[int, int]]  # offset in the chunk -> (channel id, log time)
    indexed: set[int] = field(default_factory=set)  # channel ids whose MessageIndex followed it


class _LogReader:
    """One pass over one file: the data section record by record, then the summary against it."""

    def __init__(self, f, size: int, path: Path, wanted: set[str] | None, out: McapLog):
        self.f, self.size, self.path, self.wanted, self.out = f, size, path, wanted, out
        self.records = 0
        self.uncompressed = 0
        self.decoded = 0  # the estimated memory of the messages decoded so far (MAX_DECODED_JSON_BYTES)
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.counts: dict[int, int] = {}
        self.message_count = 0
        self.times: tuple[int, int] | None = None
        self.chunks: list[_ChunkSeen] = []
        self.attachment_records: list[tuple[int, int, Attachment]] = []
        self.metadata_records: list[tuple[int, int, str]] = []
        self.index_records: dict[int, int] = {}  # MessageIndex offset -> channel id
        self.after_chunk: _ChunkSeen | None = None  # MessageIndex records may follow this chunk

    # ---- bytes --------------------------------------------------------------------------------------

    def at(self, offset: int, n: int) -> bytes:
        self.f.seek(offset)
        data = _read_exactly(self.f, n)
        if data is None:
            raise LogIntegrityError(f"{self.path}: the file shrank while it was read")
        return data

    def fail(self, offset: int, what: str) -> LogIntegrityError:
        return LogIntegrityError(f"{self.path}: corrupt at byte {offset}: {what}")

    def count(self, offset: int, n: int = 1) -> None:
        self.records += n
        if self.records > MAX_RECORDS:
            raise self.fail(offset, f"more than {MAX_RECORDS} records")

    # ---- the whole file -----------------------------------------------------------------------------

    def read(self) -> None:
        size = self.size
        head = self.at(0, min(size, 8))
        tail_magic = size >= 16 and self.at(size - 8, 8) == MCAP_MAGIC
        if head != MCAP_MAGIC:
            if tail_magic:
                raise LogIntegrityError(f"{self.path}: corrupt: the MCAP magic at its start is damaged")
            raise LogReadError(f"{self.path}: not an MCAP file ({size} bytes, no MCAP magic at its start)")
        footer, footer_at = None, size - 8 - 29
        if tail_magic and size >= 8 + 9 + 29 + 8:
            rec = self.at(footer_at, 29)
            opcode, length = struct.unpack_from("<BQ", rec)
            if opcode != Opcode.FOOTER or length != 20:
                raise self.fail(footer_at, "the file ends with the MCAP magic, but not after a Footer record")
            footer = _parse(Opcode.FOOTER, rec[9:], f"{self.path}: byte {footer_at}")
        elif tail_magic:
            raise LogIntegrityError(f"{self.path}: corrupt: {size} bytes, too short for an MCAP file with a footer")
        if footer is None:
            self.read_data(8, size, whole=False)
            return
        start, offsets_start = footer.summary_start, footer.summary_offset_start
        if start == 0 and offsets_start != 0:
            raise self.fail(footer_at, "the footer has summary offsets but no summary")
        if start != 0 and not 8 < start <= footer_at:
            raise self.fail(footer_at, f"the footer's summary start {start} is outside the file")
        if offsets_start != 0 and not start <= offsets_start <= footer_at:
            raise self.fail(footer_at, f"the footer's summary offset start {offsets_start} is outside the summary")
        data_end = start if start else footer_at
        self.read_data(8, data_end, whole=True)
        self.read_summary(footer, footer_at)
        self.out.complete = True

    # ---- the data section ---------------------------------------------------------------------------

    def read_data(self, offset: int, limit: int, whole: bool) -> None:
        """Records from `offset` up to `limit` (the summary's start, or the file's end for a file without
        its footer: then a record cut short ends the reading, and the log is truncated)."""
        crc = zlib.crc32(MCAP_MAGIC)
        first = True
        while True:
            if offset == limit:
                if whole:
                    raise self.fail(offset, "the data section has no DataEnd record")
                return self.truncated(offset, f"the file ends after its record at byte {offset}")
            if limit - offset < 9:
                if whole:
                    raise self.fail(offset, "a record header that runs past the data section")
                return self.truncated(offset, f"the file ends inside a record header at byte {offset}")
            header = self.at(offset, 9)
            opcode, length = struct.unpack("<BQ", header)
            if opcode not in _DATA_OPCODES:
                raise self.fail(offset, f"a {_name(opcode)} record in the data section")
            cap = MAX_RECORD_BYTES if opcode in (Opcode.CHUNK, Opcode.ATTACHMENT) else MAX_MESSAGE_BYTES + 22
            if length > cap:
                raise self.fail(offset, f"a {_name(opcode)} record of {length} bytes, over the cap of {cap}")
            if length > limit - offset - 9:
                if whole:
                    raise self.fail(offset, f"a {_name(opcode)} record of {length} bytes runs past the data section")
                return self.truncated(offset, f"the file ends inside a {_name(opcode)} record at byte {offset}")
            if first != (opcode == Opcode.HEADER):
                raise self.fail(offset, "the Header record is not the first" if first else "a second Header record")
            first = False
            self.count(offset)
            body = self.at(offset + 9, length)
            where = f"{self.path}: corrupt at byte {offset}"
            if opcode == Opcode.DATA_END:
                end = _parse(opcode, body, where)
                if end.data_section_crc and end.data_section_crc != crc:
                    raise self.fail(offset, "the data section's CRC does not match its bytes (the file is damaged)")
                offset += 9 + length
                if whole:
                    if offset != limit:
                        raise self.fail(offset, f"{limit - offset} bytes between the DataEnd record and the summary")
                    return None
                return self.truncated_after_data(offset)
            crc = zlib.crc32(body, zlib.crc32(header, crc))
            self.data_record(opcode, body, offset, length, where)
            offset += 9 + length

    def truncated(self, offset: int, what: str) -> None:
        self.out.truncated = True
        self.out.problem = f"truncated: {what}, of {self.size} bytes (no footer: did the flight process die?)"

    def truncated_after_data(self, offset: int) -> None:
        """A file without its footer whose data section is whole: the summary was cut short, unless the
        footer and the magic are there with bytes after them (then the file is damaged)."""
        while offset + 9 <= self.size:
            opcode, length = struct.unpack("<BQ", self.at(offset, 9))
            if opcode not in _SUMMARY_OPCODES and opcode != Opcode.FOOTER:
                raise self.fail(offset, f"a {_name(opcode)} record in the summary section")
            if opcode == Opcode.FOOTER and length == 20 and offset + 9 + 20 + 8 <= self.size:
                if self.at(offset + 29, 8) == MCAP_MAGIC:
                    raise self.fail(offset + 37, f"{self.size - offset - 37} bytes after the MCAP magic at its end")
            if length > self.size - offset - 9:
                break
            offset += 9 + length
        self.truncated(offset, "the data section is whole, but the summary or the footer is cut short")

    def data_record(self, opcode: int, body: bytes, offset: int, length: int, where: str) -> None:
        if opcode != Opcode.MESSAGE_INDEX:
            self.after_chunk = None
        if opcode == Opcode.CHUNK:
            self.chunk(body, offset, length, where)
        elif opcode == Opcode.MESSAGE_INDEX:
            self.message_index(_parse(opcode, body, where), offset)
        elif opcode == Opcode.ATTACHMENT:
            self.attachment(body, offset, length, where)
        elif opcode == Opcode.METADATA:
            record = _parse(opcode, body, where)
            if len(self.metadata_records) >= MAX_METADATA:
                raise self.fail(offset, f"more than {MAX_METADATA} metadata records")
            if record.name in self.out.metadata:
                raise self.fail(offset, f"a second metadata record {record.name[:40]!r}")
            self.out.metadata[record.name] = dict(record.metadata)
            self.metadata_records.append((offset, 9 + length, record.name))
        elif opcode != Opcode.HEADER:
            self.inner(opcode, _parse(opcode, body, where), offset, None)
        else:
            _parse(opcode, body, where)

    def inner(
        self, opcode: int, record, offset: int, chunk: _ChunkSeen | None, at: int = 0, admitted: bool = False
    ) -> None:
        """A Schema, Channel or Message record (in a chunk, or not; admitted: a message whose JSON the chunk
        already checked)."""
        if opcode == Opcode.SCHEMA:
            if record.id == 0:
                raise self.fail(offset, "a Schema record with id 0")
            if self.schemas.setdefault(record.id, record) != record:
                raise self.fail(offset, f"two different Schema records with id {record.id}")
        elif opcode == Opcode.CHANNEL:
            if record.schema_id != 0 and record.schema_id not in self.schemas:
                raise self.fail(offset, f"channel {record.id} names schema {record.schema_id}, which is not defined")
            if self.channels.setdefault(record.id, record) != record:
                raise self.fail(offset, f"two different Channel records with id {record.id}")
        else:
            self.message(record, offset, admitted)
            if chunk is not None:
                chunk.messages[at] = (record.channel_id, record.log_time)

    def decodes(self, channel: Channel | None) -> bool:
        return channel is not None and (self.wanted is None or channel.topic in self.wanted)

    def admit(self, channel: Channel, data: bytes | bytearray, start: int, end: int, offset: int) -> None:
        """Refuse, before it is copied or decoded, a message of `channel` (data[start:end]) over the caps on
        its JSON (MAX_MESSAGE_JSON_BYTES, MAX_JSON_CONTAINERS; /scene's own), or one whose decoding would
        take the read past MAX_DECODED_JSON_BYTES; count what it will cost."""
        if channel.message_encoding != "json":
            raise self.fail(offset, f"channel {channel.topic[:40]!r} is not JSON ({channel.message_encoding[:20]!r})")
        scene = channel.topic == T_SCENE
        max_bytes = MAX_SCENE_JSON_BYTES if scene else MAX_MESSAGE_JSON_BYTES
        max_containers = MAX_SCENE_JSON_CONTAINERS if scene else MAX_JSON_CONTAINERS
        what = f"a {channel.topic[:40]} message"
        if end - start > max_bytes:
            raise self.fail(offset, f"{what} of {end - start} bytes of JSON, over the cap of {max_bytes}")
        containers, values = json_shape(data, start, end)
        if containers > max_containers:
            raise self.fail(
                offset, f"{what} of up to {containers} objects and arrays, over the cap of {max_containers}"
            )
        self.decoded += end - start + DECODED_BYTES_PER_VALUE * values
        if self.decoded > MAX_DECODED_JSON_BYTES:
            raise self.fail(
                offset, f"messages that would decode to more than {MAX_DECODED_JSON_BYTES} bytes together (at {what})"
            )

    def message(self, record: Message, offset: int, admitted: bool = False) -> None:
        channel = self.channels.get(record.channel_id)
        if channel is None:
            raise self.fail(offset, f"a message on channel {record.channel_id}, which no Channel record defines")
        self.message_count += 1
        self.counts[record.channel_id] = self.counts.get(record.channel_id, 0) + 1
        t = record.log_time
        self.times = (t, t) if self.times is None else (min(self.times[0], t), max(self.times[1], t))
        if not self.decodes(channel):
            return
        if not admitted:
            self.admit(channel, record.data, 0, len(record.data), offset)
        data = bounded_json(
            record.data,
            f"{self.path}: corrupt at byte {offset}: a {channel.topic[:40]} message",
            MAX_SCENE_JSON_BYTES,
            max_containers=None,  # admit counted them
        )
        self.out.messages.setdefault(channel.topic, []).append(LoggedMessage(record.log_time, data))

    def chunk(self, body: bytes, offset: int, length: int, where: str) -> None:
        fields = _Fields(body)
        try:  # the declared sizes first, before the data is copied, let alone decompressed
            fields.read(8 + 8)
            size, crc = fields.read8(), fields.read4()
        except _Short:
            raise self.fail(offset, "a Chunk record whose fields run past its length") from None
        if size > MAX_CHUNK_BYTES:
            raise self.fail(
                offset, f"a chunk that declares {size} uncompressed bytes, over the cap of {MAX_CHUNK_BYTES}"
            )
        self.uncompressed += size
        if self.uncompressed > MAX_UNCOMPRESSED_BYTES:
            raise self.fail(offset, f"chunks that expand to more than {MAX_UNCOMPRESSED_BYTES} bytes together")
        chunk = _parse(Opcode.CHUNK, body, where)
        data = _decompress(chunk.compression, chunk.data, size, where)
        if crc != 0 and zlib.crc32(data) != crc:
            raise self.fail(offset, "a chunk whose CRC does not match its content (the chunk is damaged)")
        seen = _ChunkSeen(offset, 9 + length, dataclasses.replace(chunk, data=b""), len(chunk.data), {})
        at = 0
        while at < len(data):
            if len(data) - at < 9:
                raise self.fail(offset, f"a record header inside the chunk at {at} runs past the chunk")
            opcode, n = struct.unpack_from("<BQ", data, at)
            if opcode not in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
                raise self.fail(offset, f"a {_name(opcode)} record inside a chunk")
            if n > len(data) - at - 9:
                raise self.fail(offset, f"a {_name(opcode)} record inside the chunk at {at} runs past the chunk")
            admitted = False
            if opcode == Opcode.MESSAGE:
                if n - 22 > MAX_MESSAGE_BYTES:
                    raise self.fail(offset, f"a message of {n - 22} bytes, over the cap of {MAX_MESSAGE_BYTES}")
                # Its JSON checked where it lies in the chunk, before the record is copied out, let alone decoded.
                channel = self.channels.get(struct.unpack_from("<H", data, at + 9)[0]) if n >= 22 else None
                if self.decodes(channel):
                    self.admit(channel, data, at + 9 + 22, at + 9 + n, offset)
                    admitted = True
            self.count(offset)
            record = _parse(opcode, data[at + 9 : at + 9 + n], f"{where}, in the chunk at {at}")
            self.inner(opcode, record, offset, seen, at, admitted)
            at += 9 + n
        if seen.messages:
            times = [t for _, t in seen.messages.values()]
            if (chunk.message_start_time, chunk.message_end_time) != (min(times), max(times)):
                raise self.fail(offset, "a chunk whose message times are not those of its messages")
        self.chunks.append(seen)
        self.after_chunk = seen

    def message_index(self, index: MessageIndex, offset: int) -> None:
        chunk = self.after_chunk
        if chunk is None:
            raise self.fail(offset, "a MessageIndex record that does not follow a chunk")
        if index.channel_id in chunk.indexed:
            raise self.fail(offset, f"a second MessageIndex of channel {index.channel_id} for one chunk")
        chunk.indexed.add(index.channel_id)
        entries = sorted(index.records, key=lambda e: e[1])
        mine = sorted(((t, at) for at, (c, t) in chunk.messages.items() if c == index.channel_id), key=lambda e: e[1])
        if entries != mine:
            raise self.fail(offset, f"a MessageIndex of channel {index.channel_id} that does not match its chunk")
        self.index_records[offset] = index.channel_id

    def attachment(self, body: bytes, offset: int, length: int, where: str) -> None:
        record = _parse(Opcode.ATTACHMENT, body, where)
        (crc,) = struct.unpack_from("<I", body, len(body) - 4)
        if crc != 0 and zlib.crc32(memoryview(body)[:-4]) != crc:
            raise self.fail(offset, f"attachment {record.name[:60]!r}: its CRC does not match its content")
        if len(self.attachment_records) >= MAX_ATTACHMENTS:
            raise self.fail(offset, f"more than {MAX_ATTACHMENTS} attachments")
        if record.name in self.out.attachments:
            raise self.fail(offset, f"a second attachment {record.name[:60]!r}")
        self.out.attachments[record.name] = bytes(record.data)
        self.attachment_records.append((offset, 9 + length, dataclasses.replace(record, data=b"")))

    # ---- the summary --------------------------------------------------------------------------------

    def read_summary(self, footer: Footer, footer_at: int) -> None:
        """The summary section against the data section: for a dualtrack log it must be there, with its
        statistics and chunk index (the writer always writes them), and every record in it must agree with
        what was read."""
        start = footer.summary_start
        if start == 0:
            raise self.fail(footer_at, "the file has a footer but no summary (statistics, chunk index)")
        if footer_at - start > MAX_SUMMARY_BYTES:
            raise self.fail(start, f"a summary of {footer_at - start} bytes, over the cap of {MAX_SUMMARY_BYTES}")
        summary = self.at(start, footer_at - start)
        if footer.summary_crc:
            crc = zlib.crc32(
                struct.pack("<BQQQ", Opcode.FOOTER, 20, start, footer.summary_offset_start), zlib.crc32(summary)
            )
            if crc != footer.summary_crc:
                raise self.fail(start, "the summary's CRC does not match its bytes (the summary is damaged)")
        offsets_start = footer.summary_offset_start or footer_at
        records: list[tuple[int, int, int, Any]] = []  # (offset, opcode, whole length, record)
        at = 0
        while at < len(summary):
            offset = start + at
            if len(summary) - at < 9:
                raise self.fail(offset, "a record header that runs past the summary")
            opcode, n = struct.unpack_from("<BQ", summary, at)
            if opcode not in _SUMMARY_OPCODES:
                raise self.fail(offset, f"a {_name(opcode)} record in the summary")
            if n > len(summary) - at - 9:
                raise self.fail(offset, f"a {_name(opcode)} record that runs past the summary")
            if (opcode == Opcode.SUMMARY_OFFSET) != (offset >= offsets_start):
                raise self.fail(offset, "summary offsets and other summary records out of place")
            self.count(offset)
            where = f"{self.path}: corrupt at byte {offset}"
            records.append((offset, opcode, 9 + n, _parse(opcode, summary[at + 9 : at + 9 + n], where)))
            at += 9 + n
        if (
            footer.summary_offset_start
            and offsets_start != start + at
            and not any(o == offsets_start for o, *_ in records)
        ):
            raise self.fail(offsets_start, "the footer's summary offset start is not at a record")
        by_kind: dict[int, list] = {}
        for offset, opcode, _, record in records:
            by_kind.setdefault(opcode, []).append((offset, record))
        self.check_summary(by_kind, records, start)

    def check_summary(self, by_kind: dict[int, list], records: list, start: int) -> None:
        for offset, schema in by_kind.get(Opcode.SCHEMA, []):
            if self.schemas.get(schema.id) != schema:
                raise self.fail(offset, f"the summary's schema {schema.id} is not the data section's")
        for offset, channel in by_kind.get(Opcode.CHANNEL, []):
            if self.channels.get(channel.id) != channel:
                raise self.fail(offset, f"the summary's channel {channel.id} is not the data section's")
        stats = by_kind.get(Opcode.STATISTICS, [])
        if len(stats) != 1:
            raise self.fail(start, f"{len(stats)} Statistics records in the summary, not 1")
        offset, s = stats[0]
        said = {k: v for k, v in s.channel_message_counts.items() if v}
        problems = [
            f"{what}: the statistics say {a}, the file holds {b}"
            for what, a, b in (
                ("messages", s.message_count, self.message_count),
                ("chunks", s.chunk_count, len(self.chunks)),
                ("schemas", s.schema_count, len(self.schemas)),
                ("channels", s.channel_count, len(self.channels)),
                ("attachments", s.attachment_count, len(self.attachment_records)),
                ("metadata records", s.metadata_count, len(self.metadata_records)),
            )
            if a != b
        ]
        if not problems and said != self.counts:
            problems.append("the statistics' message counts per channel are not the file's")
        if not problems and self.times is not None and (s.message_start_time, s.message_end_time) != self.times:
            problems.append("the statistics' message times are not the file's")
        if problems:
            raise self.fail(offset, "; ".join(problems))
        indexes = by_kind.get(Opcode.CHUNK_INDEX, [])
        if len(indexes) != len(self.chunks):
            raise self.fail(start, f"the summary indexes {len(indexes)} chunks, the file holds {len(self.chunks)}")
        for (offset, index), seen in zip(indexes, self.chunks, strict=True):
            c = seen.chunk
            if (
                index.chunk_start_offset,
                index.chunk_length,
                index.compression,
                index.compressed_size,
                index.uncompressed_size,
                index.message_start_time,
                index.message_end_time,
            ) != (
                seen.offset,
                seen.length,
                c.compression,
                seen.compressed_size,
                c.uncompressed_size,
                c.message_start_time,
                c.message_end_time,
            ):
                raise self.fail(offset, f"the chunk index does not match the chunk at byte {seen.offset}")
            ends = seen.offset + seen.length
            for channel_id, at in index.message_index_offsets.items():
                if self.index_records.get(at) != channel_id or not ends <= at < ends + index.message_index_length:
                    raise self.fail(offset, f"the chunk index points to no MessageIndex of channel {channel_id}")
        attachments = by_kind.get(Opcode.ATTACHMENT_INDEX, [])
        if len(attachments) != len(self.attachment_records) or any(
            (i.offset, i.length, i.name, i.media_type, i.log_time, i.create_time)
            != (o, n, a.name, a.media_type, a.log_time, a.create_time)
            or i.data_size != len(self.out.attachments[a.name])
            for (_, i), (o, n, a) in zip(attachments, self.attachment_records, strict=False)
        ):
            raise self.fail(start, "the attachment index does not match the attachments")
        metadata = by_kind.get(Opcode.METADATA_INDEX, [])
        if [(i.offset, i.length, i.name) for _, i in metadata] != self.metadata_records:
            raise self.fail(start, "the metadata index does not match the metadata records")
        starts = {o: (op, n) for o, op, n, _ in records}
        for offset, group in by_kind.get(Opcode.SUMMARY_OFFSET, []):
            at, end = group.group_start, group.group_start + group.group_length
            while at < end:
                if at not in starts or starts[at][0] != group.group_opcode:
                    raise self.fail(offset, f"a summary offset for {_name(group.group_opcode)} records that are not")
                at += starts[at][1]
            if at != end:
                raise self.fail(offset, "a summary offset that ends inside a record")


_DATA_OPCODES = frozenset(
    {
        Opcode.HEADER,
        Opcode.SCHEMA,
        Opcode.CHANNEL,
        Opcode.MESSAGE,
        Opcode.CHUNK,
        Opcode.MESSAGE_INDEX,
        Opcode.ATTACHMENT,
        Opcode.METADATA,
        Opcode.DATA_END,
    }
)
_SUMMARY_OPCODES = frozenset(
    {
        Opcode.SCHEMA,
        Opcode.CHANNEL,
        Opcode.STATISTICS,
        Opcode.CHUNK_INDEX,
        Opcode.ATTACHMENT_INDEX,
        Opcode.METADATA_INDEX,
        Opcode.SUMMARY_OFFSET,
    }
)


def log_path(path: str | Path) -> Path:
    """The flight.mcap of a log: `path` itself, or `path/flight.mcap` for a folder."""
    p = Path(path)
    return p / FLIGHT_FILE if p.is_dir() else p


def read_log(path: str | Path, topics: Iterable[str] | None = None, *, allow_truncated: bool = True) -> McapLog:
    """Read and verify a flight.mcap (or its folder): the messages of `topics` (default all) decoded from
    JSON, the metadata and the attachments. A file with its footer is checked whole (CRCs, lengths, caps,
    the summary against the data): any failure raises LogIntegrityError, and `complete` is True. A file
    without its footer (a process killed mid-write) is read up to its last whole record and comes back
    `truncated` with `problem` saying so; allow_truncated=False refuses it (LogTruncatedError). A path that
    is not a regular MCAP file raises LogReadError."""
    p = log_path(path)
    wanted = None if topics is None else set(topics)
    out = McapLog(path=p)
    f, size = open_regular_file(p, MAX_LOG_BYTES, "log")
    with f:
        _LogReader(f, size, p, wanted, out).read()
    if out.truncated and not allow_truncated:
        raise LogTruncatedError(f"{p}: {out.problem}")
    return out


def read_events(path: str | Path, allow_truncated: bool = True) -> list[dict]:
    """The /events of a log (a flight.mcap or its folder), in order; of a log still being written (or cut
    short), those up to its last whole record, unless allow_truncated=False. Damage is never allowed."""
    return read_log(path, [T_EVENTS], allow_truncated=allow_truncated).topic(T_EVENTS)


def read_ticks(path: str | Path) -> list[dict]:
    """One dict per control tick, as the log had them: tick, phase, brain, telemetry_stale, stream_cut,
    obs {t_s, reference_time_s, position_ned, velocity_ned, quaternion_wxyz, cloud}, decision (or None),
    command, timing."""
    log = read_log(path, [T_TELEMETRY, T_TIMING, T_DECISION])
    timing = {m["tick"]: m for m in log.topic(T_TIMING)}
    decisions = {m["tick"]: m for m in log.topic(T_DECISION)}
    ticks = []
    obs_keys = ("t_s", "reference_time_s", "position_ned", "velocity_ned", "quaternion_wxyz", "cloud")
    for m in log.topic(T_TELEMETRY):
        tick = m["tick"]
        obs = {k: m.get(k) for k in obs_keys}
        for k in ("t_s", "reference_time_s"):
            obs[k] = _num(obs[k])
        for k in ("position_ned", "velocity_ned", "quaternion_wxyz"):
            obs[k] = [_num(v) for v in obs[k]]
        rest = {k: v for k, v in m.items() if k not in obs_keys and k not in ("tick", "command")}
        t = dict(timing.get(tick, {}))
        t.pop("tick", None)
        d = decisions.get(tick)
        if d is not None:
            d = {k: v for k, v in d.items() if k not in ("tick", "t_s")}
        ticks.append({"tick": tick, **rest, "obs": obs, "decision": d, "command": m.get("command"), "timing": t})
    return ticks


@dataclass(frozen=True)
class LoggedStep:
    """One Brain step of a log: the Observation it was given, whether the Brain was reset first, and the
    decision as logged (velocity, acting policy, yaw; `decision` the whole record)."""

    tick: int
    reset_before: bool
    observation: Observation
    velocity_ned: np.ndarray
    acting: str
    yaw_rad: float = 0.0
    decision: dict = field(default_factory=dict)
    transit_target_ned: np.ndarray | None = None  # set: a `Brain.transit` step to this point, not `Brain.step`
    transit_ground_z_ned: float | None = None  # that step's ground under the arming point


def _int(v: Any, what: str, low: int = 0, high: int = 2**63 - 1) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or not low <= v <= high:
        raise TypeError(f"{what} {str(v)[:40]!r} is not an integer in [{low}, {high}]")
    return v


def _cloud_from_input(c: dict, previous: Cloud | None) -> Cloud:
    mount = SensorMount(
        tuple(_nums(c["mount"]["translation_m"], 3).tolist()), tuple(_nums(c["mount"]["quaternion_wxyz"], 4).tolist())
    )
    capture, scan_id = _num(c["capture_time_s"]), _int(c["scan_id"], "scan_id", -(2**63))
    n = _int(c["points"], "points", 0, MAX_MESSAGE_BYTES // 12)
    if c.get("points_f32le_b64") is None:
        if previous is None or previous.scan_id != scan_id or previous.capture_time_s != capture:
            raise LogIntegrityError(
                f"a step reuses the points of scan {scan_id}, but the previous step had another cloud"
            )
        return previous
    encoded = c["points_f32le_b64"]
    if not isinstance(encoded, str) or len(encoded) != 4 * ((n * 12 + 2) // 3):
        raise LogIntegrityError(f"scan {scan_id}: the points' base64 is not that of {n} points")
    raw = base64.b64decode(encoded, validate=True)
    if len(raw) != n * 3 * _POINT_DTYPE.itemsize:
        raise LogIntegrityError(f"scan {scan_id}: {len(raw)} bytes of points for {n} points")
    points = np.frombuffer(raw, dtype=_POINT_DTYPE).reshape(n, 3).astype(np.float32)
    coverage = None
    if c.get("sector_count") is not None:
        try:
            missing = c.get("sectors_missing") or []
            if not isinstance(missing, list):
                raise TypeError("sectors_missing is not a list")
            coverage = Coverage(
                _int(c["sector_count"], "sector_count", 1, 1 << 16),
                tuple(_int(i, "a missing sector", 0, 1 << 16) for i in missing),
            )
        except (TypeError, ValueError) as exc:
            raise LogIntegrityError(f"scan {scan_id}: a bad sector coverage: {exc}") from exc
    return Cloud(points_sensor=points, capture_time_s=capture, scan_id=scan_id, mount=mount, coverage=coverage)


def steps_from_log(log: McapLog) -> list[LoggedStep]:
    """The Brain steps of a read log, in order, with their exact Observations (for replay). Every step's
    input has its decision and every decision its input, one each, in increasing ticks (a truncated log may
    end with an input whose decision was cut off: that step is left out); anything else, or a field of the
    wrong type or size, raises LogIntegrityError."""
    try:
        return _steps(log)
    except LogIntegrityError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        raise LogIntegrityError(
            f"{log.path}: a malformed /brain/input or /brain/decision message: {exc!r}"[:300]
        ) from None


def _steps(log: McapLog) -> list[LoggedStep]:
    decisions: dict[int, dict] = {}
    for d in log.topic(T_DECISION):
        tick = _int(d["tick"], "tick")
        if tick in decisions:
            raise LogIntegrityError(f"{log.path}: two /brain/decision messages for tick {tick}")
        decisions[tick] = d
    inputs = log.topic(T_INPUT)
    steps: list[LoggedStep] = []
    cloud: Cloud | None = None
    last_tick = -1
    for k, m in enumerate(inputs):
        tick = _int(m["tick"], "tick")
        if tick <= last_tick:
            raise LogIntegrityError(f"{log.path}: /brain/input ticks out of order ({tick} after {last_tick})")
        last_tick = tick
        d = decisions.pop(tick, None)
        if d is None:
            if log.truncated and k == len(inputs) - 1:  # the file ends between a step's input and its decision
                break
            raise LogIntegrityError(f"{log.path}: the /brain/input of tick {tick} has no /brain/decision")
        if m["cloud"] is not None and not isinstance(m["cloud"], dict):
            raise TypeError("cloud is not an object")
        cloud = None if m["cloud"] is None else _cloud_from_input(m["cloud"], cloud)
        transit = m.get("transit")
        if transit is not None and not isinstance(transit, dict):
            raise TypeError("transit is not an object")
        if not isinstance(m["reset_before"], bool) or not isinstance(d["acting"], str) or len(d["acting"]) > 64:
            raise TypeError("reset_before is not a boolean, or acting not a short string")
        observation = Observation(
            t_s=_num(m["t_s"]),
            reference_time_s=_num(m["reference_time_s"]),
            position_ned=_nums(m["position_ned"], 3),
            velocity_ned=_nums(m["velocity_ned"], 3),
            quaternion_wxyz=_nums(m["quaternion_wxyz"], 4),
            cloud=cloud,
            link_round_trip_s=_num(m.get("link_round_trip_s", 0.0)),  # 0: a log from before it was measured
        )
        steps.append(
            LoggedStep(
                tick=tick,
                reset_before=m["reset_before"],
                observation=observation,
                velocity_ned=_nums(d["velocity_ned"], 3),
                acting=d["acting"],
                yaw_rad=_num(d["yaw_rad"]),
                decision=d,
                transit_target_ned=None if transit is None else _nums(transit["target_ned"], 3),
                transit_ground_z_ned=None if transit is None else _num(transit["ground_z_ned"]),
            )
        )
    if decisions:
        raise LogIntegrityError(f"{log.path}: a /brain/decision (tick {min(decisions)}) with no /brain/input")
    return steps


def read_flight_log(path: str | Path, *, allow_truncated: bool = True) -> list[LoggedStep]:
    """The Brain steps of a flight log (a flight.mcap or its folder), in order, with their exact
    Observations (for replay). read_log's checks; a truncated log gives the steps up to its last whole
    record, unless allow_truncated=False."""
    return steps_from_log(read_log(path, [T_INPUT, T_DECISION], allow_truncated=allow_truncated))


def read_clouds(path: str | Path) -> list[Cloud]:
    """Every cloud handed to the Brain, once each, in the order first used, exactly as it was given."""
    clouds: list[Cloud] = []
    for step in read_flight_log(path):
        c = step.observation.cloud
        if c is not None and (not clouds or c is not clouds[-1]):
            clouds.append(c)
    return clouds
