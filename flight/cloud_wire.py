"""The cloud stream's wire format, version 2: one LiDAR scan as UDP datagrams, each a self-contained
azimuth sector, and their reassembly into the decision's cloud.

Pure: no sockets, no clock of its own (the receiver passes its time in). The SITL's cloud publisher (or
a driver bridge on the companion computer) calls `encode_scan` and sends each datagram to
`udpout://127.0.0.1:15000`; the flight process's cloud receiver listens on `udpin://0.0.0.0:15000` and
feeds every datagram it reads to a `Reassembler`, which hands back each scan once it is whole, or once
it is clear that the rest of it is not coming (a newer scan began, or `settle_s` passed). The byte
layout, the reassembly rules and the counters are documented in docs/cloud-stream.md; the constants
below are the source of truth.

Why sectors: UDP loses datagrams. In version 1 a scan was split in point order and one lost datagram
of its ~185 cost the whole scan: at 10 % loss 96 % of the scans were dropped and the vehicle held. Real
LiDAR drivers lose columns, not scans. In version 2 the scan's azimuth (sensor frame) is cut into
`sector_count` equal sectors and every datagram carries the points of one sector (a sector with more
points than fit is sent in several parts), with the sector's span, so a lost datagram costs that
sector only; an empty sector is sent as a datagram with no points (the sensor looked there and saw
nothing, which is not the same as not knowing). The delivered `Cloud` says which sectors did not arrive
whole (`perception.cloud.Coverage`); the decision core keeps what it last saw there
(perception/sectors.py).

Every datagram repeats the scan's header (id, capture time, sector count, mount) and a CRC32, so that
any one identifies its scan and a corrupted one is dropped instead of moving a point. The decoder never
raises: anything that is not a well-formed datagram of this version is None, and a datagram of another
version of this stream (a sender not updated) is counted as such, so that the flight process can say so.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from perception.cloud import Cloud, Coverage, SensorMount, sector_of

MAGIC = b"DTLC"  # "dualtrack LiDAR cloud"
VERSION = 2
# Little-endian, no padding: magic, version, header length, flags, scan id, capture time (us), sector
# index, sector count, part index, part count, the sector's azimuth start and end (f32 rad), the
# datagram's point count, reserved, mount translation (3 x f32), mount quaternion w, x, y, z (4 x f32),
# CRC32.
_HEADER = struct.Struct("<4sBBHIQHHHHffHH3f4fI")
HEADER_BYTES = _HEADER.size  # 72
_CRC_OFFSET = HEADER_BYTES - 4  # the CRC covers every byte of the datagram except its own four
POINT_BYTES = 12  # x, y, z as little-endian float32, metres, sensor frame
_POINT_DTYPE = np.dtype("<f4")

MAX_DATAGRAM_BYTES = 1472  # a 1500-byte Ethernet MTU less the IPv4 (20) and UDP (8) headers
MAX_UDP_PAYLOAD_BYTES = 65507  # the largest IPv4 UDP payload
POINTS_PER_DATAGRAM = (MAX_DATAGRAM_BYTES - HEADER_BYTES) // POINT_BYTES  # 116 at the default size
DEFAULT_SECTORS = 72  # 5 degrees each: about a real sensor's packet (an Ouster packet is 16 of 1024 columns)
MAX_SECTORS = 4096
_MAX_U16 = 0xFFFF
_MAX_U32 = 0xFFFFFFFF
_MAX_CAPTURE_US = 2**64 - 1
# A sector's span on the wire must be the sector's, to within a few float32 steps at pi (2.4e-7 rad each):
# a sender that computes -pi + 2 pi i / n in another order of operations rounds differently.
_SPAN_TOLERANCE_RAD = 2e-6
# The mount's quaternion must be a unit quaternion (to float32 precision, with room for a driver's rounding).
_QUAT_NORM_TOLERANCE = 1e-3


def sector_span(index: int, count: int) -> tuple[float, float]:
    """Sector `index` of `count`: its azimuth span [start, end) in radians, sensor frame, as the wire
    carries it (float32): start = -pi + 2 pi index / count, end = -pi + 2 pi (index + 1) / count."""
    width = 2.0 * math.pi / count
    return float(np.float32(-math.pi + width * index)), float(np.float32(-math.pi + width * (index + 1)))


@dataclass(frozen=True)
class Chunk:
    """One decoded datagram: the points of one part of one azimuth sector, and the scan's header.

    capture_time_us: capture time on the vehicle's boot clock, microseconds (MAVLink time_boot_ms * 1000).
    sector_index, sector_count: which sector of how many; part_index, part_count: which part of the
    sector's points. azimuth_start_rad, azimuth_end_rad: the sector's span (sensor frame).
    payload: the points as they came, n_points x 12 bytes of little-endian float32 x, y, z (kept as
    bytes, so that reassembly joins them once instead of building an array per datagram).
    """

    scan_id: int
    capture_time_us: int
    sector_index: int
    sector_count: int
    part_index: int
    part_count: int
    azimuth_start_rad: float
    azimuth_end_rad: float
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


def encode_scan(
    cloud: Cloud, max_datagram_bytes: int = MAX_DATAGRAM_BYTES, sectors: int = DEFAULT_SECTORS
) -> list[bytes]:
    """The datagrams of one scan, sector by sector (0 ... sectors - 1), each sector's points in their
    scan order, split in parts of at most k = (max_datagram_bytes - 72) // 12 points (116 at the default
    1472 bytes); a sector with no points is one datagram with none. Points are sent as float32 bit for
    bit, NaN and infinities included (perception drops and counts those; the wire does not judge them);
    a point with no azimuth (x or y not finite) goes in sector 0.

    Raises ValueError for what cannot be sent: points not of shape (N, 3), a capture time that is not a
    finite, non-negative number of seconds, a scan id outside u32, a mount that is not finite with a
    unit quaternion, a sector count outside [1, 4096], a sector of more than 65,535 parts, or a datagram
    size outside [84, 65507] bytes."""
    if not HEADER_BYTES + POINT_BYTES <= max_datagram_bytes <= MAX_UDP_PAYLOAD_BYTES:
        raise ValueError(
            f"max_datagram_bytes must be in [{HEADER_BYTES + POINT_BYTES}, {MAX_UDP_PAYLOAD_BYTES}], "
            f"got {max_datagram_bytes}"
        )
    if not 1 <= int(sectors) <= MAX_SECTORS:
        raise ValueError(f"sectors must be in [1, {MAX_SECTORS}], got {sectors}")
    sectors = int(sectors)
    points = np.asarray(cloud.points_sensor)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points_sensor must have shape (N, 3), got {points.shape}")
    points = np.ascontiguousarray(points, dtype=_POINT_DTYPE)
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

    per_part = (max_datagram_bytes - HEADER_BYTES) // POINT_BYTES
    index = sector_of(points, sectors)
    order = np.argsort(index, kind="stable")  # by sector, each sector's points in scan order
    bounds = np.searchsorted(index[order], np.arange(sectors + 1))
    ordered = points[order].tobytes()
    datagrams = []
    for sector in range(sectors):
        first, last = int(bounds[sector]), int(bounds[sector + 1])
        n_parts = max(1, -(-(last - first) // per_part))
        if n_parts > _MAX_U16:
            raise ValueError(f"sector {sector} holds {last - first} points: more than {_MAX_U16} datagrams")
        start_rad, end_rad = sector_span(sector, sectors)
        for part in range(n_parts):
            lo = first + part * per_part
            count = min(per_part, last - lo)
            header = _HEADER.pack(
                MAGIC,
                VERSION,
                HEADER_BYTES,
                0,  # flags: none defined in version 2
                scan_id,
                capture_us,
                sector,
                sectors,
                part,
                n_parts,
                start_rad,
                end_rad,
                count,
                0,  # reserved
                *translation,
                *quaternion,
                0,  # CRC, filled in below
            )
            body = ordered[lo * POINT_BYTES : (lo + count) * POINT_BYTES]
            crc = zlib.crc32(body, zlib.crc32(header[:_CRC_OFFSET]))
            datagrams.append(header[:_CRC_OFFSET] + crc.to_bytes(4, "little") + body)
    return datagrams


def stream_version(data: bytes) -> int | None:
    """The version byte of something that starts like a datagram of this stream (its magic), else None:
    how the receiver tells a sender of another version (an old bridge) from garbage. Never raises."""
    try:
        if isinstance(data, (bytes, bytearray, memoryview)) and len(data) >= 5 and bytes(data[:4]) == MAGIC:
            return int(data[4])
    except Exception:
        return None
    return None


def decode_datagram(data: bytes) -> Chunk | None:
    """One datagram to a `Chunk`, or None for anything that is not a well-formed datagram of version 2:
    too short, wrong magic, version, header length or flags, a bad CRC, a length that disagrees with the
    point count, a sector or part index outside its count, a sector count outside [1, 4096], an azimuth
    span other than the sector's (beyond 2e-6 rad), a non-finite mount or one whose quaternion is not unit length. Never
    raises, whatever it is given."""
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
            sector_index,
            sector_count,
            part_index,
            part_count,
            start_rad,
            end_rad,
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
        if not 1 <= sector_count <= MAX_SECTORS or sector_index >= sector_count:
            return None
        if part_count == 0 or part_index >= part_count:
            return None
        if chunk_points == 0 and part_count != 1:  # only a whole empty sector is a datagram without points
            return None
        expected_start, expected_end = sector_span(sector_index, sector_count)
        # `not <=`: a NaN span is refused too.
        if not (
            abs(start_rad - expected_start) <= _SPAN_TOLERANCE_RAD
            and abs(end_rad - expected_end) <= _SPAN_TOLERANCE_RAD
        ):
            return None
        translation, quaternion = (tx, ty, tz), (qw, qx, qy, qz)
        if not _mount_ok(translation, quaternion):
            return None
        return Chunk(
            scan_id=scan_id,
            capture_time_us=capture_us,
            sector_index=sector_index,
            sector_count=sector_count,
            part_index=part_index,
            part_count=part_count,
            azimuth_start_rad=start_rad,
            azimuth_end_rad=end_rad,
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
    contradict the other datagrams of their scan (its sector count, capture time or mount, a sector's
    part count), or that would take a scan past the points accepted. wrong_version: datagrams of this
    stream but of another version (an old sender: refused, never decoded). duplicates: copies of a part
    already held or of a scan delivered whole. late: datagrams of a scan already delivered with parts
    missing or dropped. scans_completed: scans delivered whole. scans_partial: scans delivered with
    sectors missing; sectors_missing: how many sectors those lacked in all (a sector with any part
    missing counts). scans_dropped: scans given up undelivered (a newer partial scan was delivered
    first, or the buffer of partial scans was full). scans_out_of_order: scans that first arrived after
    a newer scan had been delivered (dropped). resyncs: times the receiver restarted its numbering
    because the sender's scan ids jumped far back (a restarted sender)."""

    datagrams: int = 0
    malformed: int = 0
    wrong_version: int = 0
    duplicates: int = 0
    late: int = 0
    scans_completed: int = 0
    scans_partial: int = 0
    sectors_missing: int = 0
    scans_dropped: int = 0
    scans_out_of_order: int = 0
    resyncs: int = 0

    @property
    def scans_delivered(self) -> int:
        return self.scans_completed + self.scans_partial


@dataclass
class _Partial:
    """A scan being put together: its header (from its first datagram), its parts by (sector, part),
    each sector's part count, and when its latest datagram arrived (receiver clock, None: no clock)."""

    first: Chunk
    arrived_s: float | None
    parts: dict[tuple[int, int], Chunk]
    part_counts: dict[int, int]
    points_held: int = 0  # never above max_points_per_scan: what bounds the memory of a partial scan


_WHOLE, _PARTIAL, _DROPPED = "whole", "partial", "dropped"


class Reassembler:
    """Datagrams in, scans out, in the order they are delivered; tolerant to loss, duplication and
    reordering, and bounded in memory whatever it is fed.

    Rules (docs/cloud-stream.md): a scan is delivered whole when every part of every sector has arrived. It is
    delivered with what arrived (its `coverage` naming the sectors missing) when the first datagram of a newer
    scan arrives, or when no datagram of it has arrived for `settle_s` (on the clock the caller passes to
    `feed` and `expire`; without one, only a newer scan settles it). A quiet time, not a time from the first
    datagram: a receiver that was busy reads a whole burst late, all at once. At most `max_partial_scans`
    scans are held (a new scan newer than all of them settles them first; one older than a held scan, when
    that many are held, is dropped). A datagram of a scan older than the last delivered one is dropped (out of
    order, or late), unless it is more than `resync_gap` scans older: then the sender has restarted, and the
    receiver starts again from it. A scan's datagrams may carry at most `max_points_per_scan` points in all,
    and be at most `max_datagrams_per_scan` (only a whole empty sector is a datagram without points), which
    bounds memory at about max_partial_scans x (max_points_per_scan x 12 bytes + max_datagrams_per_scan x a
    few hundred bytes): about 70 MiB at the defaults.

    Scan ids are compared as u32 serial numbers (RFC 1982), so the stream survives their wrap-around.
    """

    def __init__(
        self,
        max_partial_scans: int = 4,
        max_points_per_scan: int = 1 << 20,
        resync_gap: int = 64,
        finished_memory: int = 64,
        settle_s: float = 0.05,
        max_datagrams_per_scan: int = 16384,
    ):
        if max_partial_scans < 1 or max_points_per_scan < 0 or resync_gap < 1 or finished_memory < 1:
            raise ValueError("need max_partial_scans >= 1, max_points_per_scan >= 0, resync_gap >= 1, memory >= 1")
        if not (settle_s > 0.0 and math.isfinite(settle_s)):
            raise ValueError(f"settle_s must be positive and finite, got {settle_s}")
        self.max_partial_scans = max_partial_scans
        self.max_points_per_scan = max_points_per_scan
        self.resync_gap = resync_gap
        self.settle_s = settle_s
        self.max_datagrams_per_scan = max_datagrams_per_scan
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

    def next_deadline_s(self) -> float | None:
        """When the first held scan settles (receiver clock), or None: nothing held, or no clock."""
        times = [p.arrived_s for p in self._partials.values() if p.arrived_s is not None]
        return min(times) + self.settle_s if times else None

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

    def _drop(self, scan_id: int) -> None:
        del self._partials[scan_id]
        self._counts["scans_dropped"] += 1
        self._finish(scan_id, _DROPPED)

    def expire(self, now_s: float) -> list[Cloud]:
        """Deliver the held scans that have settled by now_s (receiver clock): the newest of them with what
        arrived, the older ones dropped (a newer scan supersedes them). Never raises."""
        settled = [
            s for s, p in self._partials.items() if p.arrived_s is not None and now_s - p.arrived_s >= self.settle_s
        ]
        if not settled:
            return []
        newest = max(settled, key=lambda s: -self._age(s, settled[0]))
        return self._deliver_up_to(newest)

    def _deliver_up_to(self, sid: int) -> list[Cloud]:
        """Deliver held scan sid with what arrived, and drop every held scan older than it."""
        for older in [s for s in self._partials if self._age(s, sid) > 0]:
            self._drop(older)
        return self._deliver(sid)

    def feed(self, data: bytes, now_s: float | None = None) -> list[Cloud]:
        """Take one datagram (received at now_s on the receiver's clock, or None); return the scans it
        delivered (none, or a few: an older one it settled, its own, one that went quiet), as `Cloud`s with
        the sender's points (float32, bit for bit, sector by sector), capture_time_s = capture_time_us / 1e6,
        scan_id, mount and coverage (the sector count, and the sectors that did not arrive whole). Never
        raises.

        The datagram is taken first, and only then are the quiet scans settled (`expire`): a receiver that
        was busy for longer than settle_s reads the rest of a burst late, and its scan must not be cut
        at the first of those datagrams."""
        out = self._take(data, now_s)
        if now_s is not None:
            out += self.expire(now_s)
        return out

    def _take(self, data: bytes, now_s: float | None) -> list[Cloud]:
        out: list[Cloud] = []
        self._counts["datagrams"] += 1
        chunk = decode_datagram(data)
        if chunk is None:
            version = stream_version(data)
            self._counts["wrong_version" if version is not None and version != VERSION else "malformed"] += 1
            return out
        sid = chunk.scan_id
        if chunk.n_points > self.max_points_per_scan:
            # Refused before it touches any state: taken further, it would hold (and later deliver) an
            # empty scan for its id, or settle the older scans, though none of it is kept.
            self._counts["malformed"] += 1
            return out

        finished = self._finished.get(sid)
        if finished is not None:
            self._counts["duplicates" if finished == _WHOLE else "late"] += 1
            return out
        if self._last_delivered is not None and sid not in self._partials:
            age = self._age(sid, self._last_delivered)
            if age > self.resync_gap:
                self._resync()
            elif age >= 0:
                self._counts["scans_out_of_order"] += 1
                self._finish(sid, _DROPPED)
                return out

        partial = self._partials.get(sid)
        if partial is None:
            older = [s for s in self._partials if self._age(s, sid) > 0]
            if len(older) == len(self._partials) and older:
                # A newer scan began: the rest of the older ones is not coming (UDP does not reorder
                # by a scan period). Deliver the newest of them as it is.
                out += self._deliver_up_to(max(older, key=lambda s: -self._age(s, sid)))
            elif len(self._partials) >= self.max_partial_scans:
                # Full, and a newer scan is held: this older one is the one not worth keeping.
                self._counts["scans_dropped"] += 1
                self._finish(sid, _DROPPED)
                return out
            partial = self._partials[sid] = _Partial(first=chunk, arrived_s=now_s, parts={}, part_counts={})
        elif not _same_scan(partial.first, chunk):
            self._counts["malformed"] += 1
            return out

        key = (chunk.sector_index, chunk.part_index)
        if key in partial.parts:
            self._counts["duplicates"] += 1
            return out
        known = partial.part_counts.get(chunk.sector_index)
        if (
            (known is not None and known != chunk.part_count)
            or partial.points_held + chunk.n_points > self.max_points_per_scan
            or len(partial.parts) >= self.max_datagrams_per_scan
        ):
            self._counts["malformed"] += 1
            return out
        partial.part_counts[chunk.sector_index] = chunk.part_count
        partial.parts[key] = chunk
        partial.points_held += chunk.n_points
        partial.arrived_s = now_s
        if len(partial.part_counts) == chunk.sector_count and len(partial.parts) == sum(partial.part_counts.values()):
            out += self._deliver_up_to(sid)
        return out

    def _deliver(self, sid: int) -> list[Cloud]:
        partial = self._partials.pop(sid)
        first = partial.first
        n = first.sector_count
        arrived = [0] * n
        for sector, _part in partial.parts:
            arrived[sector] += 1
        missing = tuple(s for s in range(n) if arrived[s] != partial.part_counts.get(s, -1))
        parts = [partial.parts[k] for k in sorted(partial.parts)]
        # One join, one array; a bytearray so that the delivered points are an ordinary writable array.
        payload = bytearray().join(c.payload for c in parts)
        points = np.frombuffer(payload, dtype=_POINT_DTYPE).reshape(-1, 3).astype(np.float32, copy=False)
        self._last_delivered = sid
        if missing:
            self._counts["scans_partial"] += 1
            self._counts["sectors_missing"] += len(missing)
            self._finish(sid, _PARTIAL)
        else:
            self._counts["scans_completed"] += 1
            self._finish(sid, _WHOLE)
        coverage = Coverage(n, missing)
        return [
            Cloud(
                points_sensor=points,
                capture_time_s=first.capture_time_s,
                scan_id=sid,
                mount=first.mount,
                coverage=coverage,
            )
        ]

    def _resync(self) -> None:
        """The sender's ids jumped far back: forget the old numbering (its partial scans are dropped)."""
        for sid in list(self._partials):
            self._drop(sid)
        self._finished.clear()
        self._last_delivered = None
        self._counts["resyncs"] += 1


def _same_scan(a: Chunk, b: Chunk) -> bool:
    return a.sector_count == b.sector_count and a.capture_time_us == b.capture_time_us and a.mount == b.mount
