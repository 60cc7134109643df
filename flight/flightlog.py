"""The flight process's log: every input the decision core was given, what it decided, what was sent, and
what happened around it, written as it happens so that a process killed mid-flight leaves its log behind.

A log is a folder:

DIR/meta.json      the mission file, the models, the addresses, the settings, the versions
DIR/flight.jsonl   one JSON object per control tick (`log_tick`): the observation's summary (time, reference
                   time, position, velocity, quaternion, the cloud's record number, scan id, capture time
                   and point count), the Decision (velocity, yaw, acting policy, heuristic, reason, dropped
                   points, cloud age, timings) or null when the Brain was not stepped, the command sent, and
                   the loop's timing (deadline, lateness, period, skipped ticks, work time)
DIR/events.jsonl   one JSON object per event (`log_event`): phases, watchdog trips, PX4's STATUSTEXT, counters
DIR/clouds.bin     every cloud handed to the Brain, once each, in the order first used: the raw points
                   (float32, bit for bit), the capture time and the mount (`read_clouds` reads them back)

Replay (`read_flight_log`) rebuilds the exact Observations: JSON writes floats with repr, which
round-trips every double, and clouds.bin holds the points as they were. Non-finite values are written
as NaN / Infinity (Python's JSON extension), so that a NaN the Brain refused can be fed to it again.
A tick whose `brain` is "reset+step" reset the Brain (its last command forgotten, as after a hold that
the flight process imposed) before the step; replay must do the same.

The interface (open, log_tick, log_event, close) is all the flight process uses, so that the format can
move to MCAP without touching it. `log_event` may be called from any thread (the stall watchdog's).
"""

from __future__ import annotations

import json
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from perception.cloud import Cloud, SensorMount
from policies.brain import Decision, Observation

FLIGHT_FILE, EVENTS_FILE, CLOUDS_FILE, META_FILE = "flight.jsonl", "events.jsonl", "clouds.bin", "meta.json"

# One cloud record: magic, record number, scan id, capture time (s, float64), point count, mount
# translation (3 x float64, m) and quaternion w, x, y, z (4 x float64), then count x 3 little-endian float32.
_CLOUD_MAGIC = b"DTCR"
_CLOUD_HEADER = struct.Struct("<4sIIdI7d")
_POINT_DTYPE = np.dtype("<f4")


def _vec(x: Any) -> list[float]:
    return [float(v) for v in np.asarray(x, dtype=float).ravel()]


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return str(value)


class FlightLog:
    """One flight's log folder. Use `FlightLog.open(folder, meta)`; then `log_tick` once per control tick,
    `log_event` for anything else, and `close()` at the end (also safe to skip: every line is flushed)."""

    def __init__(self, folder: Path):
        self.folder = folder
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self._ticks = open(folder / FLIGHT_FILE, "w", encoding="utf-8")  # noqa: SIM115
        self._events = open(folder / EVENTS_FILE, "w", encoding="utf-8")  # noqa: SIM115
        self._clouds = open(folder / CLOUDS_FILE, "wb")  # noqa: SIM115
        self._last_cloud: Cloud | None = None
        self._cloud_records = 0
        self.ticks = 0
        self.closed = False

    @classmethod
    def open(cls, folder: str | Path, meta: dict) -> FlightLog:
        """Create the folder (it may exist, but must not already hold a flight log) and write meta.json."""
        path = Path(folder)
        path.mkdir(parents=True, exist_ok=True)
        if (path / FLIGHT_FILE).exists():
            raise FileExistsError(f"{path / FLIGHT_FILE} already exists; give --log a new folder")
        (path / META_FILE).write_text(json.dumps(meta, indent=2, default=_json_default) + "\n", encoding="utf-8")
        return cls(path)

    def _cloud_record(self, cloud: Cloud) -> int:
        """The record number of `cloud` in clouds.bin, writing it first if it is new (clouds arrive at the
        sensor's rate, ticks at 25 Hz: most ticks reuse the last record)."""
        if cloud is self._last_cloud:
            return self._cloud_records - 1
        points = np.ascontiguousarray(cloud.points_sensor, dtype=_POINT_DTYPE).reshape(-1, 3)
        m = cloud.mount
        header = _CLOUD_HEADER.pack(
            _CLOUD_MAGIC,
            self._cloud_records,
            int(cloud.scan_id) & 0xFFFFFFFF,
            float(cloud.capture_time_s),
            len(points),
            *(float(v) for v in m.translation_m),
            *(float(v) for v in m.quaternion_wxyz),
        )
        self._clouds.write(header)
        self._clouds.write(points.tobytes())
        self._clouds.flush()
        self._last_cloud = cloud
        self._cloud_records += 1
        return self._cloud_records - 1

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
        `fields` are added as they are (phase, brain, watchdog states)."""
        obs = observation
        cloud = None
        if obs.cloud is not None:
            cloud = {
                "record": self._cloud_record(obs.cloud) if decision is not None else None,
                "scan_id": int(obs.cloud.scan_id),
                "capture_time_s": float(obs.cloud.capture_time_s),
                "points": int(len(obs.cloud.points_sensor)),
            }
        record: dict[str, Any] = {
            "tick": self.ticks,
            **fields,
            "obs": {
                "t_s": float(obs.t_s),
                "reference_time_s": float(obs.reference_time_s),
                "position_ned": _vec(obs.position_ned),
                "velocity_ned": _vec(obs.velocity_ned),
                "quaternion_wxyz": _vec(obs.quaternion_wxyz),
                "cloud": cloud,
            },
            "decision": None if decision is None else _decision_dict(decision),
            "command": command,
            "timing": timing.to_dict() if hasattr(timing, "to_dict") else timing,
        }
        line = json.dumps(record, default=_json_default)
        with self._lock:
            if self.closed:
                return
            self._ticks.write(line + "\n")
            self._ticks.flush()
            self.ticks += 1

    def log_event(self, name: str, /, **fields: Any) -> None:
        """One event: `name` and its fields, stamped with seconds since the log was opened (monotonic)."""
        line = json.dumps(
            {"t_s": round(time.monotonic() - self._t0, 4), "event": name, **fields}, default=_json_default
        )
        with self._lock:
            if self.closed:
                return
            self._events.write(line + "\n")
            self._events.flush()

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            for f in (self._ticks, self._events, self._clouds):
                f.close()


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
        },
    }


# ---------------------------------------------------------------------------------------------------
# Reading a log back (replay, tests)


def read_clouds(path: str | Path) -> list[Cloud]:
    """Every cloud record of a clouds.bin, in record order, exactly as it was handed to the Brain."""
    data = Path(path).read_bytes()
    clouds: list[Cloud] = []
    offset = 0
    while offset < len(data):
        if len(data) - offset < _CLOUD_HEADER.size:
            raise ValueError(f"{path}: truncated cloud record header at byte {offset}")
        magic, record, scan_id, capture_time_s, n, *mount = _CLOUD_HEADER.unpack_from(data, offset)
        if magic != _CLOUD_MAGIC or record != len(clouds):
            raise ValueError(f"{path}: bad cloud record at byte {offset}")
        offset += _CLOUD_HEADER.size
        size = n * 3 * _POINT_DTYPE.itemsize
        if len(data) - offset < size:
            raise ValueError(f"{path}: truncated points of cloud record {record}")
        points = np.frombuffer(data, dtype=_POINT_DTYPE, count=n * 3, offset=offset).reshape(n, 3).copy()
        offset += size
        mount_obj = SensorMount(tuple(mount[:3]), tuple(mount[3:]))
        clouds.append(Cloud(points_sensor=points, capture_time_s=capture_time_s, scan_id=scan_id, mount=mount_obj))
    return clouds


@dataclass(frozen=True)
class LoggedStep:
    """One Brain step of a log: the Observation it was given, whether the Brain was reset first, and the
    decision's velocity and acting policy as logged."""

    tick: int
    reset_before: bool
    observation: Observation
    velocity_ned: np.ndarray
    acting: str


def read_events(folder: str | Path) -> list[dict]:
    text = (Path(folder) / EVENTS_FILE).read_text(encoding="utf-8")
    return [json.loads(line) for line in text.splitlines() if line]


def read_ticks(folder: str | Path) -> Iterator[dict]:
    with open(Path(folder) / FLIGHT_FILE, encoding="utf-8") as f:
        for line in f:
            if line.strip():
                yield json.loads(line)


def read_flight_log(folder: str | Path) -> list[LoggedStep]:
    """The Brain steps of a flight log, in order, with their exact Observations (for replay)."""
    clouds = read_clouds(Path(folder) / CLOUDS_FILE)
    steps = []
    for tick in read_ticks(folder):
        if tick["decision"] is None or tick.get("brain") not in ("step", "reset+step"):
            continue
        o = tick["obs"]
        cloud = clouds[o["cloud"]["record"]] if o["cloud"] is not None else None
        observation = Observation(
            t_s=o["t_s"],
            reference_time_s=o["reference_time_s"],
            position_ned=np.array(o["position_ned"]),
            velocity_ned=np.array(o["velocity_ned"]),
            quaternion_wxyz=np.array(o["quaternion_wxyz"]),
            cloud=cloud,
        )
        d = tick["decision"]
        steps.append(
            LoggedStep(
                tick["tick"], tick["brain"] == "reset+step", observation, np.array(d["velocity_ned"]), d["acting"]
            )
        )
    return steps
