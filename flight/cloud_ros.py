"""ROS 2 `sensor_msgs/msg/PointCloud2` in CDR, as a ROS 2 LiDAR driver publishes it and zenoh-bridge-ros2dds
carries it (the payload of a zenoh sample is the message's CDR bytes, with their 4-byte encapsulation
header): decoded into the points dualtrack reads, and encoded for the SITL's zenoh publisher.

The message types are rosbags' (its ROS 2 Humble store: the PointCloud2 of every ROS 2 release since
Foxy), so that no ROS install is needed. The decoder judges what it reads as hostile:

- the payload at most `MAX_PAYLOAD_BYTES`, CDR that rosbags can read (anything else: `undecodable`);
- fields x, y and z, each FLOAT32 or FLOAT64 with count 1, within `point_step`; `width * height` points
  at most `MAX_POINTS`, rows of `row_step >= width * point_step` bytes, `data` holding all of them
  (anything else: `bad_layout`, with the reason);
- NaN and infinite coordinates are passed on (perception drops and counts them, as for every source).

Frames: ROS's sensor frames are FLU (x forward, y left, z up: REP 103); dualtrack's sensor frame is FRD
(x forward, y right, z down: perception/cloud.py). `decode_pointcloud2` returns FRD points: (x, -y, -z).

Clock: `header.stamp` is ROS time, which a driver takes from the companion computer's system clock (Unix
time); `flight.cloud_zenoh` turns it into the vehicle's boot clock. Pure: no I/O.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

PC2_TYPE = "sensor_msgs/msg/PointCloud2"
MAX_PAYLOAD_BYTES = 64 << 20  # an OS0-128 in 2048 x 10 mode with every field is about 25 MB
MAX_POINTS = 1 << 20  # the cloud stream's max_points_per_scan
MAX_FIELDS = 32  # PointFields (an Ouster driver's are 9; rosbags would build millions from a hostile count)
FLOAT32, FLOAT64 = 7, 8  # sensor_msgs/msg/PointField datatypes
FLU_TO_FRD = np.array([1.0, -1.0, -1.0], dtype=np.float32)


class PointCloud2Error(ValueError):
    """A payload that is not a PointCloud2 dualtrack can read. `kind` is "too_big", "undecodable" or
    "bad_layout"; the message says why, in one line."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class DecodedCloud:
    """A PointCloud2's points in dualtrack's sensor frame (FRD), (N, 3) float32; its stamp in seconds of
    ROS time; its frame_id."""

    points_frd: np.ndarray
    stamp_s: float
    frame_id: str


@functools.lru_cache(maxsize=1)
def typestore():
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:  # the [ros] extra is not installed
        raise ImportError("ROS 2 clouds need the rosbags package: pip install 'dualtrack[ros]'") from exc
    return get_typestore(Stores.ROS2_HUMBLE)


def decode_pointcloud2(payload: bytes | bytearray | memoryview) -> DecodedCloud:
    """A CDR PointCloud2 (with its encapsulation header) as FRD points. Raises PointCloud2Error only."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise PointCloud2Error("too_big", f"{len(payload):,} bytes: more than the limit of {MAX_PAYLOAD_BYTES:,}")
    _check_counts(bytes(payload[:4096]))
    try:
        msg = typestore().deserialize_cdr(bytes(payload), PC2_TYPE)
    except ImportError:
        raise
    except Exception as exc:  # rosbags raises what its parser meets: any of it is "not a PointCloud2"
        raise PointCloud2Error("undecodable", f"not a CDR {PC2_TYPE}: {str(exc)[:160]}") from None
    return _points(msg)


def _check_counts(head: bytes) -> None:
    """The counts at the head of the CDR (height, width, the number of fields), checked before rosbags reads
    further: a hostile count would have it build millions of objects. Layout after the 4-byte encapsulation
    header: int32 sec, uint32 nanosec, string frame_id (uint32 length, bytes), then, aligned to 4, uint32
    height, uint32 width, uint32 len(fields)."""
    import struct

    if len(head) < 4 or head[0] != 0 or head[1] not in (0, 1):
        # the encapsulation header: CDR big- or little-endian (0x0000, 0x0001); rosbags 0.9 reads past it
        raise PointCloud2Error("undecodable", f"not a CDR {PC2_TYPE}: encapsulation {bytes(head[:2]).hex() or 'none'}")
    if len(head) < 16:
        return  # too short for the counts: rosbags says so
    order = "<" if head[1] == 1 else ">"
    (length,) = struct.unpack_from(order + "I", head, 12)
    at = 16 + length
    at += -(at - 4) % 4
    if at + 12 > len(head):
        return  # a frame_id longer than the head: rosbags reads (and bounds) the rest
    height, width, fields = struct.unpack_from(order + "III", head, at)
    if fields > MAX_FIELDS:
        raise PointCloud2Error("bad_layout", f"{fields:,} fields: more than the limit of {MAX_FIELDS}")
    _check_points(width, height)


def _check_points(width: int, height: int) -> None:
    if width * height > MAX_POINTS:
        raise PointCloud2Error("bad_layout", f"{width} x {height} points: more than the limit of {MAX_POINTS:,}")


def _points(msg) -> DecodedCloud:
    width, height, step, row_step = int(msg.width), int(msg.height), int(msg.point_step), int(msg.row_step)
    _check_points(width, height)  # again: the head's check is skipped when a long frame_id hides the counts
    n = width * height
    order = ">" if msg.is_bigendian else "<"
    fields = {}
    for f in msg.fields:
        if f.name in ("x", "y", "z"):
            if f.name in fields:
                raise PointCloud2Error("bad_layout", f"field {f.name!r} twice")
            if int(f.datatype) not in (FLOAT32, FLOAT64) or int(f.count) != 1:
                raise PointCloud2Error(
                    "bad_layout",
                    f"field {f.name!r}: datatype {f.datatype}, count {f.count}; expected FLOAT32 or FLOAT64, 1",
                )
            size = 4 if int(f.datatype) == FLOAT32 else 8
            if not 0 <= int(f.offset) <= step - size:
                raise PointCloud2Error(
                    "bad_layout", f"field {f.name!r} at offset {f.offset} is outside point_step {step}"
                )
            fields[f.name] = (int(f.offset), f"{order}f{size}")
    if set(fields) != {"x", "y", "z"}:
        raise PointCloud2Error("bad_layout", f"fields {sorted(fields)}: x, y and z are needed")
    data = np.asarray(msg.data, dtype=np.uint8)
    if n and (row_step < width * step or len(data) < (height - 1) * row_step + width * step):
        raise PointCloud2Error(
            "bad_layout", f"{len(data):,} data bytes for {height} rows of {width} x {step} bytes (row_step {row_step})"
        )
    stamp_s = float(msg.header.stamp.sec) + 1e-9 * float(msg.header.stamp.nanosec)
    frame_id = str(msg.header.frame_id)[:200]
    if n == 0:
        return DecodedCloud(np.zeros((0, 3), np.float32), stamp_s, frame_id)
    dtype = np.dtype({"names": ["x", "y", "z"], "formats": [fields[k][1] for k in "xyz"],
                      "offsets": [fields[k][0] for k in "xyz"], "itemsize": step})  # fmt: skip
    packed = np.ndarray((height, width), dtype=dtype, buffer=data, strides=(row_step, step)).reshape(-1)
    points = np.empty((n, 3), np.float32)
    for k, axis in enumerate("xyz"):
        points[:, k] = packed[axis]
    points *= FLU_TO_FRD
    return DecodedCloud(points, stamp_s, frame_id)


def encode_pointcloud2(points_frd: np.ndarray, stamp_s: float, frame_id: str = "lidar") -> bytes:
    """FRD points (N, 3) as a CDR PointCloud2 in the sensor's ROS frame (FLU), x, y, z FLOAT32, one row,
    stamped `stamp_s` seconds of ROS time: what a ROS 2 driver publishes (the SITL's zenoh publisher)."""
    ts = typestore()
    pc2, field, header, time = (ts.types[t] for t in (PC2_TYPE, "sensor_msgs/msg/PointField", "std_msgs/msg/Header",
                                                       "builtin_interfaces/msg/Time"))  # fmt: skip
    flu = np.ascontiguousarray(np.asarray(points_frd, np.float32) * FLU_TO_FRD)
    sec = int(np.floor(stamp_s))
    msg = pc2(
        header=header(
            stamp=time(sec=sec, nanosec=min(999_999_999, int(round((stamp_s - sec) * 1e9)))), frame_id=frame_id
        ),
        height=1,
        width=len(flu),
        fields=[field(name=a, offset=4 * k, datatype=FLOAT32, count=1) for k, a in enumerate("xyz")],
        is_bigendian=False,
        point_step=12,
        row_step=12 * len(flu),
        data=flu.view(np.uint8).ravel(),
        is_dense=bool(np.isfinite(flu).all()),
    )
    return bytes(ts.serialize_cdr(msg, PC2_TYPE))
