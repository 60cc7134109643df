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
import json
import math
import subprocess
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from flight.frames import quat_multiply
from perception.cloud import Cloud, Coverage, SensorMount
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


def _num(v: Any) -> float:
    """A logged number back: a JSON number, or one of the strings non-finite values are written as."""
    return float(v)


def _nums(values: Iterable[Any]) -> np.ndarray:
    return np.array([float(v) for v in values], dtype=float)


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
    from flight.reference import Reference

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


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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


class FlightLog:
    """One flight's log, DIR/flight.mcap. Use `FlightLog.open(folder, meta)`; then `log_tick` once per
    control tick, `log_event` for anything else, and `close()` at the end (which writes the summary
    section; skipping it loses at most FLUSH_INTERVAL_S of ticks)."""

    def __init__(self, path: Path, meta: dict, mission=None):
        self.path = path
        self.folder = path.parent
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self._file = open(path, "wb")  # noqa: SIM115
        self._writer = Writer(self._file, chunk_size=CHUNK_SIZE_BYTES, compression=CompressionType.ZSTD)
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
        self._write_provenance(meta, mission)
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
    def open(cls, folder: str | Path, meta: dict, mission=None) -> FlightLog:
        """Create the folder (it may exist, but must not already hold a flight log) and the log file.
        mission: the Mission (for /scene); when not given, the one in meta["mission_file"] is loaded."""
        path = Path(folder)
        path.mkdir(parents=True, exist_ok=True)
        if (path / FLIGHT_FILE).exists():
            raise FileExistsError(f"{path / FLIGHT_FILE} already exists; give --log a new folder")
        if mission is None and meta.get("mission_file"):
            from flight.mission import load_mission

            mission = load_mission(meta["mission_file"])
        return cls(path / FLIGHT_FILE, meta, mission)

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

    def _write_provenance(self, meta: dict, mission) -> None:
        models: dict[str, dict] = {}
        for kind, file in (meta.get("models") or {}).items():
            p = Path(file)
            try:
                data = p.read_bytes()
            except OSError as exc:
                models[kind] = {"file": str(p), "sha256": None, "error": str(exc)}
                continue
            name = f"models/{kind}.onnx"
            models[kind] = {"file": str(p.resolve()), "sha256": hashlib.sha256(data).hexdigest(), "attachment": name}
            self._writer.add_attachment(time.time_ns(), time.time_ns(), name, "application/octet-stream", data)
        mission_text, mission_file = "", meta.get("mission_file")
        if mission_file:
            try:
                mission_text = Path(mission_file).read_text(encoding="utf-8")
            except OSError:
                mission_text = ""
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
    from flight.frames import quat_wxyz_to_matrix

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


class LogReadError(ValueError):
    """Not a flight log that can be read (not MCAP, no dualtrack metadata, ...)."""


@dataclass
class LoggedMessage:
    log_time_ns: int
    data: dict


@dataclass
class McapLog:
    """What `read_log` found. complete: the file ends with its footer (closed cleanly); problem: why the
    reading stopped before the end (a truncated file: a process killed mid-write), or None."""

    path: Path
    messages: dict[str, list[LoggedMessage]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    complete: bool = False
    problem: str | None = None

    def topic(self, name: str) -> list[dict]:
        return [m.data for m in self.messages.get(name, [])]

    @property
    def dualtrack(self) -> dict[str, str]:
        return self.metadata.get(METADATA_NAME, {})

    @property
    def meta(self) -> dict:
        text = self.dualtrack.get("meta_json")
        return json.loads(text) if text else {}

    @property
    def models(self) -> dict[str, dict]:
        text = self.dualtrack.get("models_json")
        return json.loads(text) if text else {}


def log_path(path: str | Path) -> Path:
    """The flight.mcap of a log: `path` itself, or `path/flight.mcap` for a folder."""
    p = Path(path)
    return p / FLIGHT_FILE if p.is_dir() else p


def read_log(path: str | Path, topics: Iterable[str] | None = None) -> McapLog:
    """Read a flight.mcap (or its folder) sequentially, as far as it is intact: the messages of `topics`
    (default all) decoded from JSON, the metadata and the attachments. A file cut short (no footer) is
    read up to its last complete record; a file that is not MCAP raises LogReadError."""
    p = log_path(path)
    wanted = None if topics is None else set(topics)
    out = McapLog(path=p)
    try:
        f = open(p, "rb")  # noqa: SIM115
    except OSError as exc:
        raise LogReadError(f"{p}: cannot open: {exc}") from exc
    with f:
        reader = StreamReader(f, record_size_limit=1 << 31)
        channels: dict[int, Channel] = {}
        started = False
        try:
            for record in reader.records:
                started = True
                if isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    if channel is None or (wanted is not None and channel.topic not in wanted):
                        continue
                    out.messages.setdefault(channel.topic, []).append(
                        LoggedMessage(record.log_time, json.loads(record.data))
                    )
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Metadata):
                    out.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Attachment):
                    out.attachments[record.name] = bytes(record.data)
                elif isinstance(record, Footer):
                    out.complete = True
                elif isinstance(record, Schema):
                    pass
        except Exception as exc:  # EndOfFile (cut short), McapError, zstd or JSON errors: the readable part ends
            if not started:
                raise LogReadError(f"{p}: not an MCAP file ({exc})") from exc
            out.problem = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return out


def read_events(path: str | Path) -> list[dict]:
    """The /events of a log (a flight.mcap or its folder), in order."""
    return read_log(path, [T_EVENTS]).topic(T_EVENTS)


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


def _cloud_from_input(c: dict, previous: Cloud | None) -> Cloud:
    mount = SensorMount(
        tuple(_num(v) for v in c["mount"]["translation_m"]), tuple(_num(v) for v in c["mount"]["quaternion_wxyz"])
    )
    capture, scan_id, n = _num(c["capture_time_s"]), int(c["scan_id"]), int(c["points"])
    if c.get("points_f32le_b64") is None:
        if previous is None or previous.scan_id != scan_id or previous.capture_time_s != capture:
            raise LogReadError(f"a step reuses the points of scan {scan_id}, but the previous step had another cloud")
        return previous
    raw = base64.b64decode(c["points_f32le_b64"], validate=True)
    if len(raw) != n * 3 * _POINT_DTYPE.itemsize:
        raise LogReadError(f"scan {scan_id}: {len(raw)} bytes of points for {n} points")
    points = np.frombuffer(raw, dtype=_POINT_DTYPE).reshape(n, 3).astype(np.float32)
    coverage = None
    if c.get("sector_count") is not None:
        try:
            coverage = Coverage(int(c["sector_count"]), tuple(int(i) for i in c.get("sectors_missing") or ()))
        except (TypeError, ValueError) as exc:
            raise LogReadError(f"scan {scan_id}: a bad sector coverage: {exc}") from exc
    return Cloud(points_sensor=points, capture_time_s=capture, scan_id=scan_id, mount=mount, coverage=coverage)


def steps_from_log(log: McapLog) -> list[LoggedStep]:
    """The Brain steps of a read log, in order, with their exact Observations (for replay)."""
    decisions = {m["tick"]: m for m in log.topic(T_DECISION)}
    steps: list[LoggedStep] = []
    cloud: Cloud | None = None
    for m in log.topic(T_INPUT):
        d = decisions.get(m["tick"])
        if d is None:  # the file ends between a step's input and its decision
            break
        cloud = None if m["cloud"] is None else _cloud_from_input(m["cloud"], cloud)
        observation = Observation(
            t_s=_num(m["t_s"]),
            reference_time_s=_num(m["reference_time_s"]),
            position_ned=_nums(m["position_ned"]),
            velocity_ned=_nums(m["velocity_ned"]),
            quaternion_wxyz=_nums(m["quaternion_wxyz"]),
            cloud=cloud,
            link_round_trip_s=_num(m.get("link_round_trip_s", 0.0)),  # 0: a log from before it was measured
        )
        steps.append(
            LoggedStep(
                tick=int(m["tick"]),
                reset_before=bool(m["reset_before"]),
                observation=observation,
                velocity_ned=_nums(d["velocity_ned"]),
                acting=d["acting"],
                yaw_rad=_num(d["yaw_rad"]),
                decision=d,
                transit_target_ned=None if m.get("transit") is None else _nums(m["transit"]["target_ned"]),
                transit_ground_z_ned=None if m.get("transit") is None else _num(m["transit"]["ground_z_ned"]),
            )
        )
    return steps


def read_flight_log(path: str | Path) -> list[LoggedStep]:
    """The Brain steps of a flight log (a flight.mcap or its folder), in order, with their exact
    Observations (for replay)."""
    return steps_from_log(read_log(path, [T_INPUT, T_DECISION]))


def read_clouds(path: str | Path) -> list[Cloud]:
    """Every cloud handed to the Brain, once each, in the order first used, exactly as it was given."""
    clouds: list[Cloud] = []
    for step in read_flight_log(path):
        c = step.observation.cloud
        if c is not None and (not clouds or c is not clouds[-1]):
            clouds.append(c)
    return clouds
