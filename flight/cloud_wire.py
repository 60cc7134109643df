"""The cloud stream's wire format: one LiDAR scan as a few hundred UDP datagrams, and their reassembly.

Pure: no sockets, no clock. The SITL's cloud publisher (or a driver bridge on the companion computer)
calls `encode_scan` and sends each datagram to `udpout://127.0.0.1:15000`; the flight process's cloud
receiver listens on `udpin://0.0.0.0:15000` and feeds every datagram it reads to a `Reassembler`, which
hands back each scan as it completes. The byte layout, the reassembly rules and the counters are
documented in docs/cloud-stream.md; the constants below are the source of truth.

Every datagram carries a copy of the scan's header (id, capture time, point count, mount), so that any
one chunk identifies its scan, and a CRC32, so that a corrupted datagram is dropped instead of moving a
point. The decoder never raises: anything that is not a well-formed datagram of this version is None.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from perception.cloud import Cloud, SensorMount

MAGIC = b"DTLC"  # "dualtrack LiDAR cloud"
VERSION = 1
# Little-endian, no padding: magic, version, header length, flags, scan id, capture time (us), chunk
# index, chunk count, scan point count, first point index, chunk point count, reserved, mount
# translation (3 x f32), mount quaternion w, x, y, z (4 x f32), CRC32.
_HEADER = struct.Struct("<4sBBHIQHHIIHH3f4fI")
HEADER_BYTES = _HEADER.size  # 68
_CRC_OFFSET = HEADER_BYTES - 4  # the CRC covers every byte of the datagram except its own four
POINT_BYTES = 12  # x, y, z as little-endian float32, metres, sensor frame
_POINT_DTYPE = np.dtype("<f4")

MAX_DATAGRAM_BYTES = 1472  # a 1500-byte Ethernet MTU less the IPv4 (20) and UDP (8) headers
MAX_UDP_PAYLOAD_BYTES = 65507  # the largest IPv4 UDP payload
POINTS_PER_DATAGRAM = (MAX_DATAGRAM_BYTES - HEADER_BYTES) // POINT_BYTES  # 117 at the default size
_MAX_CHUNKS = 0xFFFF
_MAX_U32 = 0xFFFFFFFF
_MAX_CAPTURE_US = 2**64 - 1
# The mount's quaternion must be a unit quaternion (to float32 precision, with room for a driver's rounding).
_QUAT_NORM_TOLERANCE = 1e-3


@dataclass(frozen=True)
class Chunk:
    """One decoded datagram: a contiguous run of a scan's points and the scan's header.

    capture_time_us: capture time on the vehicle's boot clock, microseconds (MAVLink time_boot_ms * 1000).
    first_point: index in the scan of this chunk's first point; total_points: the scan's point count.
    payload: the chunk's points as they came, n_points x 12 bytes of little-endian float32 x, y, z (kept
    as bytes, so that reassembly joins them once instead of building an array per datagram).
    """

    scan_id: int
    capture_time_us: int
    chunk_index: int
    chunk_count: int
    total_points: int
    first_point: int
    n_points: int
    payload: bytes
    mount: SensorMount

    @property
    def capture_time_s(self) -> float:
        return self.capture_time_us / 1e6

    @property
    def points_sensor(self) -> np.ndarray:
        """The chunk's points (n_points, 3) float32, metres, sensor frame (read-only)."""
        return np.frombuffer(self.payload, dtype=_POINT_DTYPE).reshape(self.n_points, 3).astype(np.float32, copy=False)


def capture_time_to_us(capture_time_s: float) -> int:
    """A capture time in seconds to the wire's whole microseconds (rounded to the nearest)."""
    return int(round(capture_time_s * 1e6))


def _mount_ok(translation: tuple[float, ...], quaternion: tuple[float, ...]) -> bool:
    """Finite, with a unit quaternion. Runs once per datagram, so it is written for speed: float32 values
    cannot overflow a float64 sum, so the sum is finite exactly when every value is (NaN and inf propagate)."""
    qw, qx, qy, qz = quaternion
    if not math.isfinite(sum(translation) + qw + qx + qy + qz):
        return False
    return abs(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz) - 1.0) <= _QUAT_NORM_TOLERANCE


def encode_scan(cloud: Cloud, max_datagram_bytes: int = MAX_DATAGRAM_BYTES) -> list[bytes]:
    """The datagrams of one scan, in point order: chunk i holds points [i * k, i * k + n_i) where
    k = (max_datagram_bytes - 68) // 12 (117 at the default 1472 bytes). An empty scan is one datagram
    with no points. Points are sent as float32 bit for bit, NaN and infinities included (perception
    drops and counts those; the wire does not judge them).

    Raises ValueError for what cannot be sent: points not of shape (N, 3), a capture time that is not a
    finite, non-negative number of seconds, a scan id outside u32, a mount that is not finite with a
    unit quaternion, more than 65,535 chunks, or a datagram size outside [80, 65507] bytes."""
    if not HEADER_BYTES + POINT_BYTES <= max_datagram_bytes <= MAX_UDP_PAYLOAD_BYTES:
        raise ValueError(
            f"max_datagram_bytes must be in [{HEADER_BYTES + POINT_BYTES}, {MAX_UDP_PAYLOAD_BYTES}], "
            f"got {max_datagram_bytes}"
        )
    points = np.asarray(cloud.points_sensor)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points_sensor must have shape (N, 3), got {points.shape}")
    payload = np.ascontiguousarray(points, dtype=_POINT_DTYPE).tobytes()
    t_s = float(cloud.capture_time_s)
    if not math.isfinite(t_s) or t_s < 0.0 or capture_time_to_us(t_s) > _MAX_CAPTURE_US:
        raise ValueError(f"capture_time_s must be a finite, non-negative time on the boot clock, got {t_s}")
    capture_us = capture_time_to_us(t_s)
    scan_id = int(cloud.scan_id)
    if not 0 <= scan_id <= _MAX_U32:
        raise ValueError(f"scan_id must fit in an unsigned 32-bit integer, got {scan_id}")
    # Sent as float32, so check what the receiver will check: the float32-rounded values.
    translation = tuple(float(v) for v in np.asarray(cloud.mount.translation_m, dtype=np.float32))
    quaternion = tuple(float(v) for v in np.asarray(cloud.mount.quaternion_wxyz, dtype=np.float32))
    if len(translation) != 3 or len(quaternion) != 4 or not _mount_ok(translation, quaternion):
        raise ValueError(f"the mount must be finite with a unit quaternion (w, x, y, z), got {cloud.mount}")

    n_points = len(points)
    per_chunk = (max_datagram_bytes - HEADER_BYTES) // POINT_BYTES
    n_chunks = max(1, -(-n_points // per_chunk))
    if n_chunks > _MAX_CHUNKS or n_points > _MAX_U32:
        raise ValueError(f"{n_points} points need {n_chunks} datagrams; at most {_MAX_CHUNKS} fit the chunk count")

    datagrams = []
    for index in range(n_chunks):
        first = index * per_chunk
        count = min(per_chunk, n_points - first)
        header = _HEADER.pack(
            MAGIC,
            VERSION,
            HEADER_BYTES,
            0,  # flags: none defined in version 1
            scan_id,
            capture_us,
            index,
            n_chunks,
            n_points,
            first,
            count,
            0,  # reserved
            *translation,
            *quaternion,
            0,  # CRC, filled in below
        )
        body = payload[first * POINT_BYTES : (first + count) * POINT_BYTES]
        crc = zlib.crc32(body, zlib.crc32(header[:_CRC_OFFSET]))
        datagrams.append(header[:_CRC_OFFSET] + crc.to_bytes(4, "little") + body)
    return datagrams


def decode_datagram(data: bytes) -> Chunk | None:
    """One datagram to a `Chunk`, or None for anything that is not a well-formed datagram of this version:
    too short, wrong magic, version, header length or flags, a bad CRC, a length that disagrees with the
    point count, a chunk index or point range that does not fit the scan, a non-finite mount or one whose
    quaternion is not unit length. Never raises, whatever it is given."""
    try:
        if not isinstance(data, (bytes, bytearray, memoryview)):
            return None
        data = bytes(data)
        if len(data) < HEADER_BYTES or data[:4] != MAGIC:
            return None
        (
            _magic,
            version,
            header_bytes,
            flags,
            scan_id,
            capture_us,
            chunk_index,
            chunk_count,
            total_points,
            first_point,
            chunk_points,
            reserved,
            tx,
            ty,
            tz,
            qw,
            qx,
            qy,
            qz,
            crc,
        ) = _HEADER.unpack_from(data)
        if version != VERSION or header_bytes != HEADER_BYTES or flags != 0 or reserved != 0:
            return None
        if zlib.crc32(data[HEADER_BYTES:], zlib.crc32(data[:_CRC_OFFSET])) != crc:
            return None
        if len(data) != HEADER_BYTES + POINT_BYTES * chunk_points:
            return None
        if chunk_count == 0 or chunk_index >= chunk_count:
            return None
        if total_points == 0:
            # The empty scan: exactly one datagram, no points.
            if chunk_count != 1 or chunk_points != 0 or first_point != 0:
                return None
        elif chunk_points == 0 or first_point + chunk_points > total_points or chunk_count > total_points:
            # A non-empty scan has no empty chunks, so it cannot have more chunks than points.
            return None
        translation, quaternion = (tx, ty, tz), (qw, qx, qy, qz)
        if not _mount_ok(translation, quaternion):
            return None
        return Chunk(
            scan_id=scan_id,
            capture_time_us=capture_us,
            chunk_index=chunk_index,
            chunk_count=chunk_count,
            total_points=total_points,
            first_point=first_point,
            n_points=chunk_points,
            payload=data[HEADER_BYTES:],
            mount=SensorMount(translation_m=translation, quaternion_wxyz=quaternion),
        )
    except Exception:  # the contract is "never raises"; the checks above should leave nothing
        return None


@dataclass(frozen=True)
class ReassemblerStats:
    """The receiver's counters, since it started (a snapshot; `Reassembler.stats` makes a new one).

    datagrams: every datagram fed, good or bad. malformed: datagrams that did not decode, or that
    contradict the other chunks of their scan (its point count, chunk count, capture time or mount; more
    points than the scan has; chunks that do not tile it), or that announce a scan larger than accepted.
    duplicates: datagrams of a chunk already held or already delivered. late: datagrams of a scan that
    was already dropped, incomplete or out of order. scans_completed: scans delivered.
    scans_dropped_incomplete: scans given up with chunks missing (a newer scan completed, or the buffer of
    partial scans was full). scans_out_of_order: scans that first arrived after a newer scan had already
    been delivered (dropped). resyncs: times the receiver restarted its numbering because the sender's
    scan ids jumped far back (a restarted sender)."""

    datagrams: int = 0
    malformed: int = 0
    duplicates: int = 0
    late: int = 0
    scans_completed: int = 0
    scans_dropped_incomplete: int = 0
    scans_out_of_order: int = 0
    resyncs: int = 0


@dataclass
class _Partial:
    """A scan being put together: its header (from its first chunk) and the chunks so far by index."""

    first: Chunk
    chunks: dict[int, Chunk]
    points_held: int = 0  # never above first.total_points: what bounds the memory of a partial scan


_DELIVERED, _DROPPED = "delivered", "dropped"


class Reassembler:
    """Datagrams in, complete scans out, in the order they complete; tolerant to loss, duplication and
    reordering, and bounded in memory whatever it is fed.

    Rules (docs/cloud-stream.md): a scan is delivered when all its chunks have arrived, its points in
    their original order. Delivering a scan drops every older partial scan (counted incomplete): the
    decision core wants the newest cloud, and an older scan completing later would be stale. At most
    `max_partial_scans` partial scans are held; a new one beyond that evicts the oldest. A scan older than
    the last delivered one is dropped (out of order), unless it is more than `resync_gap` scans older:
    then the sender has restarted, and the receiver starts again from it. Scans announcing more than
    `max_points_per_scan` points are refused (malformed), which bounds memory at about
    max_partial_scans x max_points_per_scan x 12 bytes (48 MiB at the defaults).

    Scan ids are compared as u32 serial numbers (RFC 1982), so the stream survives their wrap-around.
    """

    def __init__(
        self,
        max_partial_scans: int = 4,
        max_points_per_scan: int = 1 << 20,
        resync_gap: int = 64,
        finished_memory: int = 64,
    ):
        if max_partial_scans < 1 or max_points_per_scan < 0 or resync_gap < 1 or finished_memory < 1:
            raise ValueError("need max_partial_scans >= 1, max_points_per_scan >= 0, resync_gap >= 1, memory >= 1")
        self.max_partial_scans = max_partial_scans
        self.max_points_per_scan = max_points_per_scan
        self.resync_gap = resync_gap
        self._finished_memory = finished_memory
        self._partials: dict[int, _Partial] = {}
        # Ids of recently finished scans (delivered or dropped), so that their stragglers are classified
        # without counting a scan twice; bounded, oldest forgotten first.
        self._finished: OrderedDict[int, str] = OrderedDict()
        self._last_delivered: int | None = None
        self._counts = {name: 0 for name in ReassemblerStats.__dataclass_fields__}

    @property
    def stats(self) -> ReassemblerStats:
        return ReassemblerStats(**self._counts)

    @property
    def partial_scans(self) -> int:
        """How many incomplete scans are held now (at most max_partial_scans)."""
        return len(self._partials)

    @property
    def last_delivered_scan_id(self) -> int | None:
        return self._last_delivered

    @staticmethod
    def _age(a: int, b: int) -> int:
        """How many scans a is older than b (negative: newer), u32 serial-number arithmetic."""
        d = (b - a) & _MAX_U32
        return d - (1 << 32) if d >= 1 << 31 else d

    def _finish(self, scan_id: int, how: str) -> None:
        self._finished[scan_id] = how
        self._finished.move_to_end(scan_id)
        while len(self._finished) > self._finished_memory:
            self._finished.popitem(last=False)

    def _drop_partial(self, scan_id: int) -> None:
        del self._partials[scan_id]
        self._counts["scans_dropped_incomplete"] += 1
        self._finish(scan_id, _DROPPED)

    def feed(self, data: bytes) -> list[Cloud]:
        """Take one datagram; return the scans it completed (none or one), as `Cloud`s with the sender's
        points (float32, bit for bit), capture_time_s = capture_time_us / 1e6, scan_id and mount.
        Never raises."""
        self._counts["datagrams"] += 1
        chunk = decode_datagram(data)
        if chunk is None:
            self._counts["malformed"] += 1
            return []
        sid = chunk.scan_id

        finished = self._finished.get(sid)
        if finished is not None:
            self._counts["duplicates" if finished == _DELIVERED else "late"] += 1
            return []
        if self._last_delivered is not None and sid not in self._partials:
            age = self._age(sid, self._last_delivered)
            if age > self.resync_gap:
                self._resync()
            elif age > 0:
                self._counts["scans_out_of_order"] += 1
                self._finish(sid, _DROPPED)
                return []

        partial = self._partials.get(sid)
        if partial is None:
            if chunk.total_points > self.max_points_per_scan:
                self._counts["malformed"] += 1
                return []
            if len(self._partials) >= self.max_partial_scans:
                oldest = max(self._partials, key=lambda s: self._age(s, sid))
                if self._age(oldest, sid) <= 0:
                    # Every held scan is newer than this one: it is the one not worth keeping.
                    self._counts["scans_dropped_incomplete"] += 1
                    self._finish(sid, _DROPPED)
                    return []
                self._drop_partial(oldest)
            partial = self._partials[sid] = _Partial(first=chunk, chunks={})
        elif not _same_scan(partial.first, chunk):
            self._counts["malformed"] += 1
            return []

        if chunk.chunk_index in partial.chunks:
            self._counts["duplicates"] += 1
            return []
        if partial.points_held + chunk.n_points > chunk.total_points:
            # More points than the scan has: chunks that overlap, which could never tile it. Refusing them
            # here keeps a partial scan within its announced size (and so within max_points_per_scan).
            self._counts["malformed"] += 1
            return []
        partial.chunks[chunk.chunk_index] = chunk
        partial.points_held += chunk.n_points
        if len(partial.chunks) < chunk.chunk_count:
            return []
        return self._complete(sid, partial)

    def _complete(self, sid: int, partial: _Partial) -> list[Cloud]:
        del self._partials[sid]
        chunks = [partial.chunks[i] for i in range(partial.first.chunk_count)]
        expected_first = 0
        for c in chunks:
            if c.first_point != expected_first:
                break
            expected_first += c.n_points
        if expected_first != partial.first.total_points:
            # Chunks that each looked fine but do not tile the scan: a broken sender. Drop the scan.
            self._counts["malformed"] += 1
            self._finish(sid, _DROPPED)
            return []
        # One join, one array; a bytearray so that the delivered points are an ordinary writable array.
        payload = bytearray().join(c.payload for c in chunks)
        points = np.frombuffer(payload, dtype=_POINT_DTYPE).reshape(expected_first, 3).astype(np.float32, copy=False)
        for older in [s for s in self._partials if self._age(s, sid) > 0]:
            self._drop_partial(older)
        self._last_delivered = sid
        self._counts["scans_completed"] += 1
        self._finish(sid, _DELIVERED)
        first = partial.first
        return [Cloud(points_sensor=points, capture_time_s=first.capture_time_s, scan_id=sid, mount=first.mount)]

    def _resync(self) -> None:
        """The sender's ids jumped far back: forget the old numbering (its partial scans are dropped)."""
        for sid in list(self._partials):
            self._drop_partial(sid)
        self._finished.clear()
        self._last_delivered = None
        self._counts["resyncs"] += 1


def _same_scan(a: Chunk, b: Chunk) -> bool:
    return (
        a.total_points == b.total_points
        and a.chunk_count == b.chunk_count
        and a.capture_time_us == b.capture_time_us
        and a.mount == b.mount
    )
