"""The tests' own ROS 2 side: a CDR encoder of sensor_msgs/msg/PointCloud2 written from the message definition
(not rosbags', which the flight process decodes with), and a zenoh publisher as zenoh-bridge-ros2dds would
be one. Used by tests/test_cloud_zenoh.py.

    # sensor_msgs/msg/PointCloud2            # sensor_msgs/msg/PointField
    std_msgs/Header header                    string name
    uint32 height                             uint32 offset
    uint32 width                              uint8  datatype   (7 FLOAT32, 8 FLOAT64, ...)
    PointField[] fields                       uint32 count
    bool is_bigendian
    uint32 point_step                         # std_msgs/msg/Header
    uint32 row_step                           builtin_interfaces/Time stamp (int32 sec, uint32 nanosec)
    uint8[] data                              string frame_id
    bool is_dense

CDR (XCDR1, as ROS 2's rmw implementations write it): a 4-byte encapsulation header (0x00 0x01 0x00 0x00:
little-endian; 0x00 0x00 ...: big-endian), then each primitive aligned to its own size from the end of
that header; a string is a uint32 length counting its NUL, the bytes and the NUL; a sequence a uint32 count
and its elements.
"""

from __future__ import annotations

import json
import struct

import numpy as np


class Cdr:
    def __init__(self, big_endian: bool = False):
        self.order = ">" if big_endian else "<"
        self.body = bytearray()
        self.header = b"\x00\x00\x00\x00" if big_endian else b"\x00\x01\x00\x00"

    def _align(self, n: int) -> None:
        self.body += b"\x00" * (-len(self.body) % n)

    def put(self, fmt: str, value) -> None:
        size = struct.calcsize(fmt)
        self._align(size)
        self.body += struct.pack(self.order + fmt, value)

    def string(self, text: str) -> None:
        data = text.encode() + b"\x00"
        self.put("I", len(data))
        self.body += data

    def raw(self, data: bytes) -> None:
        self.put("I", len(data))
        self.body += data

    def bytes(self) -> bytes:
        return self.header + bytes(self.body)


def cdr_pointcloud2(
    points_flu: np.ndarray,
    stamp_s: float,
    frame_id: str = "os_sensor",
    *,
    dtype: str = "f4",
    big_endian: bool = False,
    height: int = 1,
    row_pad: int = 0,
    intensity: bool = True,
    fields: list[tuple[str, int, int, int]] | None = None,
) -> bytes:
    """A PointCloud2 of `points_flu` (N, 3) in the driver's FLU frame: fields x, y, z (and intensity, as an
    Ouster or Velodyne driver adds), `height` rows with `row_pad` bytes after each; `fields` overrides the
    field list (name, offset, datatype, count) to write broken ones."""
    points = np.asarray(points_flu, dtype=float)
    order = ">" if big_endian else "<"
    size = np.dtype(dtype).itemsize
    names = ["x", "y", "z"] + (["intensity"] if intensity else [])
    step = size * len(names)
    n = len(points)
    width = n // height
    record = np.zeros(n, dtype=np.dtype({"names": names, "formats": [order + dtype] * len(names)}))
    for k, axis in enumerate("xyz"):
        record[axis] = points[:, k]
    if intensity:
        record["intensity"] = np.arange(n) % 100
    raw = record.tobytes()
    row_step = width * step + row_pad
    data = b"".join(raw[r * width * step : (r + 1) * width * step] + b"\xab" * row_pad for r in range(height))
    datatype = 7 if size == 4 else 8
    cdr = Cdr(big_endian)
    sec = int(np.floor(stamp_s))
    cdr.put("i", sec)
    cdr.put("I", int(round((stamp_s - sec) * 1e9)) % 1_000_000_000)
    cdr.string(frame_id)
    cdr.put("I", height)
    cdr.put("I", width)
    fields = fields if fields is not None else [(name, k * size, datatype, 1) for k, name in enumerate(names)]
    cdr.put("I", len(fields))
    for name, offset, kind, count in fields:
        cdr.string(name)
        cdr.put("I", offset)
        cdr.put("B", kind)
        cdr.put("I", count)
    cdr.put("?", big_endian)
    cdr.put("I", step)
    cdr.put("I", row_step)
    cdr.raw(data)
    cdr.put("?", bool(np.isfinite(points).all()))
    return cdr.bytes()


def zenoh_session(listen: list[str] | None = None, connect: list[str] | None = None):
    """A zenoh peer of the test's own (the zenoh package directly, not flight.cloud_zenoh), on loopback."""
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("listen/endpoints", json.dumps(listen or []))
    config.insert_json5("connect/endpoints", json.dumps(connect or []))
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)
