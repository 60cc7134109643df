"""The flight log's format (flight/log/__init__.py describes the file): its file and metadata names, its
frames and topics, the JSON Schemas of its channels (Foxglove's published ones for foxglove.*, written
out here; our own for dualtrack.*), the Foxglove stamps and poses, and the small JSON helpers that the
writer and the reader share (exact floats, non-finite numbers as strings)."""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from collections.abc import Iterable
from typing import Any

import numpy as np

FLIGHT_FILE = "flight.mcap"
METADATA_NAME = "dualtrack"
LOG_FORMAT = "dualtrack-flight-log/1"
NED_FRAME, ENU_FRAME, LIDAR_FRAME, BODY_FRAME = "ned", "enu", "lidar", "base_link"

T_TF, T_SCENE, T_POSE, T_POINTS = "/tf", "/scene", "/vehicle/pose", "/lidar/points"
T_TELEMETRY, T_TIMING, T_INPUT, T_DECISION, T_EVENTS = (
    "/telemetry",
    "/loop/timing",
    "/brain/input",
    "/brain/decision",
    "/events",
)
T_LOG = "/log"
TOPICS = (T_TF, T_SCENE, T_POSE, T_POINTS, T_TELEMETRY, T_TIMING, T_INPUT, T_DECISION, T_EVENTS, T_LOG)
CLOCKS_METADATA = "clocks"  # the vehicle's boot clock against the log's (Unix) time, written at close
POINT_DTYPE = np.dtype("<f4")
FOXGLOVE_FLOAT32 = 7  # foxglove.NumericType.FLOAT32


# ---------------------------------------------------------------------------------------------------
# JSON: exact floats, non-finite values as strings


def clean(x: Any) -> Any:
    """A JSON-ready copy of x: floats as they are (repr round-trips them), non-finite ones as "NaN",
    "Infinity" or "-Infinity"; arrays, numpy scalars, paths, enums and dataclasses converted."""
    if isinstance(x, float):
        if math.isfinite(x):
            return x
        return "NaN" if x != x else ("Infinity" if x > 0 else "-Infinity")
    if x is None or isinstance(x, (str, bool, int)):
        return x
    if isinstance(x, dict):
        return {str(k): clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return clean(x.tolist())
    if isinstance(x, np.generic):
        return clean(x.item())
    if isinstance(x, enum.Enum):
        return x.name
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return clean(dataclasses.asdict(x))
    return str(x)


def dumps(x: Any) -> bytes:
    """x as the log writes it: compact strict JSON of clean(x), UTF-8."""
    return json.dumps(clean(x), allow_nan=False, separators=(",", ":")).encode("utf-8")


_NON_FINITE = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}


def num(v: Any) -> float:
    """A logged number back: a JSON number, or one of the strings non-finite values are written as
    (anything else is a TypeError)."""
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return float(v)
    if isinstance(v, str) and v in _NON_FINITE:
        return _NON_FINITE[v]
    raise TypeError(f"{str(v)[:40]!r} is not a logged number")


def nums(values: Iterable[Any], n: int | None = None) -> np.ndarray:
    """A logged list of numbers (of exactly n where given) back as floats."""
    if not isinstance(values, list) or (n is not None and len(values) != n):
        raise TypeError(f"expected a list of {n or 'some'} numbers, got {str(values)[:60]}")
    return np.array([num(v) for v in values], dtype=float)


def vec(x: Any) -> list[float]:
    """An array as a flat list of floats (for the log)."""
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


def _scene_entity() -> dict:
    """foxglove.SceneEntity's schema (of foxglove.SceneUpdate)."""
    line_type = {
        "title": "foxglove.LineType",
        "oneOf": [{"title": n, "const": k} for k, n in enumerate(("LINE_STRIP", "LINE_LOOP", "LINE_LIST"))],
    }
    sized = {"pose": _POSE, "size": _VECTOR3, "color": _COLOR}
    return _obj(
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


def foxglove_schemas() -> dict[str, dict]:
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
    log_level = {
        "title": "foxglove.LogLevel",
        "oneOf": [
            {"title": n, "const": k} for k, n in enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))
        ],
    }
    log = _obj(
        "foxglove.Log", timestamp=_TIME, level=log_level, message=_STRING, name=_STRING, file=_STRING, line=_INTEGER
    )
    deletion_type = {
        "title": "foxglove.SceneEntityDeletionType",
        "oneOf": [{"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}],
    }
    deletion = _obj("foxglove.SceneEntityDeletion", timestamp=_TIME, type=deletion_type, id=_STRING)
    scene = _obj("foxglove.SceneUpdate", deletions=_array(deletion), entities=_array(_scene_entity()))
    return {
        "foxglove.PointCloud": point_cloud,
        "foxglove.PoseInFrame": pose_in_frame,
        "foxglove.FrameTransforms": transforms,
        "foxglove.SceneUpdate": scene,
        "foxglove.Log": log,
    }


# Numbers in dualtrack.* messages may also be the strings "NaN", "Infinity", "-Infinity".
_REAL = {"type": ["number", "string"]}
_VEC = {"type": "array", "items": _REAL}


def own_schemas() -> dict[str, dict]:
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
            px4_time_s={"type": ["object", "null"]},
        ),
        "dualtrack.LoopTiming": _obj("dualtrack.LoopTiming", tick=_INTEGER),
        "dualtrack.Event": _obj("dualtrack.Event", t_s=_REAL, event=_STRING),
    }


# The log's channels: (topic, schema name), in the order the writer registers them.
CHANNELS = (
    (T_TF, "foxglove.FrameTransforms"),
    (T_SCENE, "foxglove.SceneUpdate"),
    (T_POSE, "foxglove.PoseInFrame"),
    (T_POINTS, "foxglove.PointCloud"),
    (T_TELEMETRY, "dualtrack.Telemetry"),
    (T_TIMING, "dualtrack.LoopTiming"),
    (T_INPUT, "dualtrack.BrainInput"),
    (T_DECISION, "dualtrack.BrainDecision"),
    (T_EVENTS, "dualtrack.Event"),
    (T_LOG, "foxglove.Log"),
)


# ---------------------------------------------------------------------------------------------------
# Geometry for Foxglove


def foxglove_time(ns: int) -> dict:
    """A time in nanoseconds as a Foxglove time (sec, nsec)."""
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def foxglove_pose(position, q_wxyz) -> dict:
    """A foxglove.Pose: a position and a quaternion (w, x, y, z; Foxglove orders it x, y, z, w)."""
    p, q = [float(v) for v in position], [float(v) for v in q_wxyz]
    return {
        "position": {"x": p[0], "y": p[1], "z": p[2]},
        "orientation": {"x": q[1], "y": q[2], "z": q[3], "w": q[0]},
    }


IDENTITY_POSE = foxglove_pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))


def foxglove_transform(ns: int, parent: str, child: str, position, q_wxyz) -> dict:
    """A foxglove.FrameTransform: `child`'s pose in `parent` at `ns`."""
    pose = foxglove_pose(position, q_wxyz)
    return {
        "timestamp": foxglove_time(ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": pose["position"],
        "rotation": pose["orientation"],
    }
