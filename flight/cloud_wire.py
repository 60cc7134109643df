"""The cloud stream's wire format, version 3: one LiDAR scan as UDP datagrams, each a self-contained
azimuth sector authenticated by a MAC, and their reassembly into the decision's cloud.

Pure: no sockets, no clock of its own (the receiver passes its time in). The SITL's cloud publisher (or
a driver bridge on the companion computer) calls `encode_scan` and sends each datagram to
`udpout://127.0.0.1:15000`; the flight process's cloud receiver listens on `udpin://127.0.0.1:15000` and
feeds every datagram it reads to a `Reassembler`, which hands back each scan once it is whole, or once
it is clear that the rest of it is not coming (a newer scan began, or `settle_s` passed). The byte
layout, the reassembly rules and the counters are documented in docs/cloud-stream.md; the constants
below are the source of truth.

Why sectors: UDP loses datagrams. In version 1 a scan was split in point order and one lost datagram
of its ~185 cost the whole scan, and at 10 % loss almost every scan was dropped and the vehicle held
(docs/BENCHMARKS.md, "Partial scans"). Real
LiDAR drivers lose columns, not scans. In version 2 the scan's azimuth (sensor frame) is cut into
`sector_count` equal sectors and every datagram carries the points of one sector (a sector with more
points than fit is sent in several parts), with the sector's span, so a lost datagram costs that
sector only; an empty sector is sent as a datagram with no points (the sensor looked there and saw
nothing, which is not the same as not knowing). The delivered `Cloud` says which sectors did not arrive
whole (`perception.cloud.Coverage`); the decision core keeps what it last saw there
(perception/sectors.py).

Every datagram repeats the scan's header (id, capture time, sector count, mount) so that any one
identifies its scan. Version 3 ends every datagram with a MAC (HMAC-SHA256 of the whole datagram before it,
truncated to 16 bytes: RFC 4868's HMAC-SHA-256-128) under a 32-byte key shared by the sensor bridge and the
flight process (flight/keys.py). Why: a red team sent forged single-datagram scans (random ids, capture
times in the future) to the flight process's cloud port, and the version 2 receiver, whose CRC only
detects accidents, used them in every decision step and flew the vehicle blind into a box. The receiver
verifies the MAC (hmac.compare_digest) before it reads anything else of a datagram but its length; a
datagram that fails is counted (`unauthenticated`) and changes nothing. Then it pins the sender's address
(only a fresh datagram pins or keeps a pin: a replayed old capture takes nothing), checks each scan's capture
time against the vehicle's clock in both directions, and keeps a few scans in progress by id so that an id
jump cannot drop the scan in progress (docs/cloud-stream.md).

The decoder never raises: anything that is not a well-formed datagram of this version is None, and a
datagram of another version of this stream (a sender not updated) is counted as such, so that the flight
process can say so.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from perception.cloud import Cloud, Coverage, SensorMount, sector_of

MAGIC = b"DTLC"  # "dualtrack LiDAR cloud"
VERSION = 3
# Little-endian, no padding: magic, version, header length, flags, scan id, capture time (us), sector
# index, sector count, part index, part count, the sector's azimuth start and end (f32 rad), the
# datagram's point count, reserved, mount translation (3 x f32), mount quaternion w, x, y, z (4 x f32),
# key id (the first 4 bytes of SHA-256 of the key: which key signed it; not a secret, not trusted).
_HEADER = struct.Struct("<4sBBHIQHHHHffHH3f4f4s")
HEADER_BYTES = _HEADER.size  # 72
_KEY_ID_OFFSET = HEADER_BYTES - 4
POINT_BYTES = 12  # x, y, z as little-endian float32, metres, sensor frame
_POINT_DTYPE = np.dtype("<f4")
# The MAC: HMAC-SHA256 of every byte before it (header and points), its first 16 bytes (RFC 4868's
# HMAC-SHA-256-128). Chosen by measurement (docs/BENCHMARKS.md, "Cloud stream MAC"): a few microseconds a
# datagram, and keyed BLAKE2b, the faster stdlib alternative, saved too little to give up the standard.
MAC_BYTES = 16
KEY_BYTES = 32
_UNSIGNED_KEY_ID = bytes(4)  # the key id of a stream sent without a key (only an insecure receiver reads it)

MAX_DATAGRAM_BYTES = 1472  # a 1500-byte Ethernet MTU less the IPv4 (20) and UDP (8) headers
MAX_UDP_PAYLOAD_BYTES = 65507  # the largest IPv4 UDP payload
_OVERHEAD_BYTES = HEADER_BYTES + MAC_BYTES  # 88: a datagram without points
POINTS_PER_DATAGRAM = (MAX_DATAGRAM_BYTES - _OVERHEAD_BYTES) // POINT_BYTES  # 115 at the default size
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


def check_key(key: object, what: str = "key") -> bytes:
    """A MAC key as this stream takes it: 32 bytes (flight.keys reads them from 64 hex characters).
    Raises ValueError (the message never holds the key)."""
    if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_BYTES:
        got = f"{len(key)} bytes" if isinstance(key, (bytes, bytearray)) else type(key).__name__
        raise ValueError(f"the cloud stream's {what} must be {KEY_BYTES} bytes, got {got}")
    if not any(key):
        raise ValueError(f"the cloud stream's {what} must not be all zeros")
    return bytes(key)


def key_id(key: bytes | None) -> bytes:
    """The 4 bytes a datagram carries to say which key signed it: the first 4 bytes of SHA-256 of the key
    (flight.keys.describe shows the same as 8 hex characters); 4 zero bytes for an unsigned stream."""
    return _UNSIGNED_KEY_ID if key is None else hashlib.sha256(key).digest()[:4]


def datagram_mac(key: bytes, signed: bytes) -> bytes:
    """The MAC of a datagram's bytes before its MAC: HMAC-SHA256 truncated to MAC_BYTES."""
    return hmac.digest(key, signed, "sha256")[:MAC_BYTES]


def verify_datagram(data: object, key: bytes) -> bool:
    """Whether `data` is at least a header and a MAC long and ends with the MAC of the rest under `key`
    (compared in constant time). Reads nothing else of it. Never raises."""
    try:
        if not isinstance(data, (bytes, bytearray, memoryview)):
            return False
        data = bytes(data)
        if len(data) < _OVERHEAD_BYTES:
            return False
        return hmac.compare_digest(hmac.digest(key, data[:-MAC_BYTES], "sha256")[:MAC_BYTES], data[-MAC_BYTES:])
    except Exception:
        return False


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
    cloud: Cloud,
    max_datagram_bytes: int = MAX_DATAGRAM_BYTES,
    sectors: int = DEFAULT_SECTORS,
    *,
    key: bytes | None,
) -> list[bytes]:
    """The datagrams of one scan, sector by sector (0 ... sectors - 1), each sector's points in their
    scan order, split in parts of at most k = (max_datagram_bytes - 88) // 12 points (115 at the default
    1472 bytes); a sector with no points is one datagram with none. Each datagram ends with its MAC under
    `key` (32 bytes; required, by keyword). key=None sends the stream unsigned (a MAC of zeros), which
    only a receiver that explicitly opted out of authentication (`Reassembler(None, insecure=True)`)
    reads. Points are sent as float32 bit for
    bit, NaN and infinities included (perception drops and counts those; the wire does not judge them);
    a point with no azimuth (x or y not finite) goes in sector 0.

    Raises ValueError for what cannot be sent: points not of shape (N, 3), a capture time that is not a
    finite, non-negative number of seconds, a scan id outside u32, a mount that is not finite with a
    unit quaternion, a sector count outside [1, 4096], a sector of more than 65,535 parts, a datagram
    size outside [100, 65507] bytes, or a key that is not 32 bytes."""
    if key is not None:
        key = check_key(key)
    if not _OVERHEAD_BYTES + POINT_BYTES <= max_datagram_bytes <= MAX_UDP_PAYLOAD_BYTES:
        raise ValueError(
            f"max_datagram_bytes must be in [{_OVERHEAD_BYTES + POINT_BYTES}, {MAX_UDP_PAYLOAD_BYTES}], "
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

    per_part = (max_datagram_bytes - _OVERHEAD_BYTES) // POINT_BYTES
    kid = key_id(key)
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
                kid,
            )
            signed = header + ordered[lo * POINT_BYTES : (lo + count) * POINT_BYTES]
            datagrams.append(signed + (bytes(MAC_BYTES) if key is None else hmac.digest(key, signed, "sha256")[:16]))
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


def decode_datagram(data: bytes, key: bytes | None) -> Chunk | None:
    """One datagram to a `Chunk`, or None for anything that is not a well-formed, authentic datagram of
    version 3: a MAC that does not verify under `key` (checked first, before anything but the length is
    read), too short, wrong magic, version, header length or flags, a length that disagrees with the point
    count, a sector or part index outside its count, a sector count outside [1, 4096], an azimuth span
    other than the sector's (beyond 2e-6 rad), a non-finite mount or one whose quaternion is not unit
    length. key=None skips the MAC (an explicit opt-out: `Reassembler(None, insecure=True)`). Never
    raises, whatever it is given."""
    if key is not None and not verify_datagram(data, key):
        return None
    return _parse(data)


def _parse(data: bytes) -> Chunk | None:
    """decode_datagram after the MAC: the fields. Never raises."""
    try:
        if not isinstance(data, (bytes, bytearray, memoryview)):
            return None
        data = bytes(data)
        if len(data) < _OVERHEAD_BYTES or data[:4] != MAGIC:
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
            _key_id,
        ) = _HEADER.unpack_from(data)
        if version != VERSION or header_bytes != HEADER_BYTES or flags != 0 or reserved != 0:
            return None
        if len(data) != _OVERHEAD_BYTES + POINT_BYTES * chunk_points:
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
            payload=data[HEADER_BYTES:-MAC_BYTES],
            mount=SensorMount(translation_m=translation, quaternion_wxyz=quaternion),
        )
    except Exception:  # the contract is "never raises"; the checks above should leave nothing
        return None


@dataclass(frozen=True)
class ReassemblerStats:
    """The receiver's counters, since it started (a snapshot; `Reassembler.stats` makes a new one).

    datagrams: every datagram fed, good or bad. unauthenticated: datagrams whose MAC did not verify
    (forged, another key, corrupted, garbage, too short to hold a MAC): dropped before anything else of
    them was read. wrong_key: of those, the ones whose key id names another key (a bridge with another key
    file: a diagnosis, not trusted). wrong_version: datagrams of this stream but of another version (an old
    sender: refused, never decoded). wrong_sender: authentic, fresh datagrams from an address other than
    the pinned sender's (or not allowed by `sender_host` / `sender_port`). stale_replays: authentic
    datagrams from an address other than the pinned sender's whose capture time is not fresh on the
    vehicle's clock (outside [now - max_age_s, now + future_tolerance_s]): a replay of an old capture (or a
    sender stamping with another clock); they never pin and are dropped. unpinned_unsynced: authentic
    datagrams from an address other than the pinned sender's before the vehicle's clock is known (the sensor
    talking before the link syncs, at every start): freshness cannot be judged, so they never pin and are
    dropped. repins: times the pinned sender changed (the pinned one sent nothing fresh for
    `repin_after_s`).
    malformed: authentic datagrams that did not decode, or that contradict the other datagrams of their
    scan (its sector count, capture time or mount, a sector's part count), or that would take a scan (or
    all held scans) past the points accepted. duplicates: copies of a part already held or of a scan
    delivered whole. late: datagrams of a scan already delivered with parts missing or dropped.
    scans_completed: scans delivered whole. scans_partial: scans delivered with sectors missing;
    sectors_missing: how many sectors those lacked in all (a sector with any part missing counts).
    scans_dropped: scans given up undelivered (superseded by a newer one, the buffer of partial scans
    full). scans_out_of_order: scans that first arrived after a newer scan had been delivered (dropped).
    resyncs: times the receiver restarted its numbering because the sender's scan ids jumped (a restarted
    sender). from_future, too_old, unsynced: scans refused by the time check when they were due (a
    capture time more than `future_tolerance_s` ahead of the vehicle's clock, more than `max_age_s`
    behind it, or no vehicle clock yet)."""

    datagrams: int = 0
    unauthenticated: int = 0
    wrong_key: int = 0
    wrong_version: int = 0
    wrong_sender: int = 0
    stale_replays: int = 0
    unpinned_unsynced: int = 0
    repins: int = 0
    malformed: int = 0
    duplicates: int = 0
    late: int = 0
    scans_completed: int = 0
    scans_partial: int = 0
    sectors_missing: int = 0
    scans_dropped: int = 0
    scans_out_of_order: int = 0
    resyncs: int = 0
    from_future: int = 0
    too_old: int = 0
    unsynced: int = 0

    @property
    def scans_delivered(self) -> int:
        return self.scans_completed + self.scans_partial


@dataclass
class _Partial:
    """A scan being put together: its header (from its first datagram), its parts by (sector, part),
    each sector's part count, when its latest datagram arrived (receiver clock, None: no clock) and the
    feed count then (a clock-free recency, for evicting the quietest held scan)."""

    first: Chunk
    arrived_s: float | None
    parts: dict[tuple[int, int], Chunk]
    part_counts: dict[int, int]
    points_held: int = 0  # never above max_points_per_scan: what bounds the memory of a partial scan
    touched: int = 0


_WHOLE, _PARTIAL, _DROPPED = "whole", "partial", "dropped"
Address = tuple  # (host, port), as a socket gives it


class Reassembler:
    """Authentic datagrams in, scans out, in the order they are delivered; tolerant to loss, duplication
    and reordering, deaf to anything not signed with `key`, and bounded in memory whatever it is fed.

    `key` (32 bytes) is required: every datagram's MAC is verified before anything else of it is read, and
    one that fails is counted (`unauthenticated`) and changes nothing. `Reassembler(None, insecure=True)`
    is the only way to read a stream without authentication, and it is meant to be seen.

    The sender (`feed(..., sender=(host, port))`, the address the datagram came from) is pinned on the
    first authentic, fresh datagram (with a `vehicle_clock`: the clock known and the capture time within
    [now - max_age_s, now + future_tolerance_s], the delivery's rule; without one every authentic
    datagram is fresh). An authentic datagram from another address that is not fresh pins nothing and is
    dropped (`stale_replays`; `unpinned_unsynced` before the clock is known): a replayed capture of any
    age cannot take the pin. A fresh one is counted (`wrong_sender`) and dropped, unless the pinned sender
    has sent nothing fresh for `repin_after_s` (a bridge that restarted, with a new port): then the new
    address is pinned (`repins`) and its numbering followed from scratch. The pinned sender's stale
    datagrams are read on (and refused on delivery) but do not count as hearing from it. `sender_host` /
    `sender_port` restrict which addresses may be pinned at all (the flight process's `cloud_sender`).

    With a `vehicle_clock` (a callable giving the vehicle's clock now, seconds, the clock of the capture
    times; NaN before it is known), a scan is checked when it is due for delivery: a capture time more
    than `future_tolerance_s` ahead of the vehicle's clock (`from_future`), more than `max_age_s` behind
    it (`too_old`), or no clock yet (`unsynced`): counted and dropped, never delivered.

    Rules (docs/cloud-stream.md): a scan is delivered whole when every part of every sector has arrived. It is
    delivered with what arrived (its `coverage` naming the sectors missing) when the first datagram of a newer
    scan arrives, or when no datagram of it has arrived for `settle_s` (on the clock the caller passes to
    `feed` and `expire`; without one, only a newer scan settles it). At most `max_partial_scans` scans are held,
    by id: a datagram of a scan id far (more than `resync_gap`) from the last one delivered, either way, is a
    scan of its own that settles and drops nothing; when it is delivered, the receiver follows the new
    numbering (a restarted sender, `resyncs`). A datagram of a scan older than the last delivered one, within
    `resync_gap`, is dropped (out of order, or late). A scan's datagrams may carry at most
    `max_points_per_scan` points, all held scans together `max_points_held`, and a scan be at most
    `max_datagrams_per_scan` datagrams.

    Scan ids are compared as u32 serial numbers (RFC 1982), so the stream survives their wrap-around.
    """

    def __init__(
        self,
        key: bytes | None,
        *,
        insecure: bool = False,
        max_partial_scans: int = 4,
        max_points_per_scan: int = 1 << 20,
        max_points_held: int = 1 << 21,
        resync_gap: int = 64,
        finished_memory: int = 64,
        settle_s: float = 0.05,
        max_datagrams_per_scan: int = 16384,
        vehicle_clock: Callable[[], float] | None = None,
        future_tolerance_s: float = 0.1,
        max_age_s: float = 0.3,
        repin_after_s: float = 1.0,
        sender_host: str | None = None,
        sender_port: int | None = None,
    ):
        if key is None:
            if not insecure:
                raise ValueError(
                    "the cloud stream needs its key (32 bytes); Reassembler(None, insecure=True) reads it "
                    "unauthenticated"
                )
        else:
            key = check_key(key)
            if insecure:
                raise ValueError("insecure=True is for a receiver without a key; this one was given a key")
        if max_partial_scans < 1 or max_points_per_scan < 0 or resync_gap < 1 or finished_memory < 1:
            raise ValueError("need max_partial_scans >= 1, max_points_per_scan >= 0, resync_gap >= 1, memory >= 1")
        if max_points_held < max_points_per_scan:
            raise ValueError("max_points_held must be at least max_points_per_scan")
        for name, value in (
            ("settle_s", settle_s),
            ("future_tolerance_s", future_tolerance_s),
            ("max_age_s", max_age_s),
            ("repin_after_s", repin_after_s),
        ):
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        self._key = key
        self.insecure = key is None
        self.key_id = key_id(key)
        self.max_partial_scans = max_partial_scans
        self.max_points_per_scan = max_points_per_scan
        self.max_points_held = max_points_held
        self.resync_gap = resync_gap
        self.settle_s = settle_s
        self.max_datagrams_per_scan = max_datagrams_per_scan
        self.vehicle_clock = vehicle_clock
        self.future_tolerance_s = future_tolerance_s
        self.max_age_s = max_age_s
        self.repin_after_s = repin_after_s
        self.sender_host = sender_host
        self.sender_port = sender_port
        self._finished_memory = finished_memory
        self._partials: dict[int, _Partial] = {}
        # Ids of recently finished scans (delivered or dropped), so that their stragglers are classified
        # without counting a scan twice; bounded, oldest forgotten first.
        self._finished: OrderedDict[int, str] = OrderedDict()
        self._last_delivered: int | None = None
        self._points_held = 0
        self._feeds = 0
        self._pinned: Address | None = None
        self._pinned_heard_s: float | None = None
        self.pin_history: list[tuple[Address | None, Address]] = []  # (from, to), the last 16
        self._counts = {name: 0 for name in ReassemblerStats.__dataclass_fields__}

    @property
    def stats(self) -> ReassemblerStats:
        return ReassemblerStats(**self._counts)

    @property
    def partial_scans(self) -> int:
        """How many incomplete scans are held now (at most max_partial_scans)."""
        return len(self._partials)

    @property
    def points_held(self) -> int:
        """The points of all held scans (at most max_points_held)."""
        return self._points_held

    @property
    def last_delivered_scan_id(self) -> int | None:
        return self._last_delivered

    @property
    def pinned_sender(self) -> Address | None:
        """The (host, port) whose datagrams are read, or None before the first authentic, fresh one with an
        address."""
        return self._pinned

    def next_deadline_s(self) -> float | None:
        """When the first held scan settles (receiver clock), or None: nothing held, or no clock."""
        times = [p.arrived_s for p in self._partials.values() if p.arrived_s is not None]
        return min(times) + self.settle_s if times else None

    @staticmethod
    def _age(a: int, b: int) -> int:
        """How many scans a is older than b (negative: newer), u32 serial-number arithmetic."""
        d = (b - a) & _MAX_U32
        return d - (1 << 32) if d >= 1 << 31 else d

    def _far(self, sid: int) -> bool:
        """Whether scan id sid is a jump: more than resync_gap from the last delivered, either way."""
        return self._last_delivered is not None and abs(self._age(sid, self._last_delivered)) > self.resync_gap

    def _finish(self, scan_id: int, how: str) -> None:
        self._finished[scan_id] = how
        self._finished.move_to_end(scan_id)
        while len(self._finished) > self._finished_memory:
            self._finished.popitem(last=False)

    def _release(self, scan_id: int) -> _Partial:
        partial = self._partials.pop(scan_id)
        self._points_held -= partial.points_held
        return partial

    def _drop(self, scan_id: int, counter: str = "scans_dropped") -> None:
        self._release(scan_id)
        self._counts[counter] += 1
        self._finish(scan_id, _DROPPED)

    def expire(self, now_s: float) -> list[Cloud]:
        """Deliver the held scans that have settled by now_s (receiver clock): the newest of them with what
        arrived, the older ones of its numbering dropped (a newer scan supersedes them). Never raises."""
        out: list[Cloud] = []
        while True:
            settled = [
                s for s, p in self._partials.items() if p.arrived_s is not None and now_s - p.arrived_s >= self.settle_s
            ]
            if not settled:
                return out
            # The stream in progress first; a scan of another numbering (an id jump) after it.
            settled = [s for s in settled if not self._far(s)] or settled
            newest = max(settled, key=lambda s: -self._age(s, settled[0]))
            out += self._deliver_up_to(newest)

    def _deliver_up_to(self, sid: int) -> list[Cloud]:
        """Deliver held scan sid with what arrived (if its capture time passes), and drop every held scan
        of its numbering (within resync_gap) older than it."""
        refused = self._time_refusal(self._partials[sid].first)
        for older in [s for s in self._partials if 0 < self._age(s, sid) <= self.resync_gap]:
            self._drop(older)
        if refused:
            self._drop(sid, refused)
            return []
        return self._deliver(sid)

    def _time_refusal(self, first: Chunk) -> str:
        """The counter of a scan that the vehicle's clock refuses ("" when it passes, or with no clock)."""
        if self.vehicle_clock is None:
            return ""
        try:
            now = float(self.vehicle_clock())
        except Exception:
            now = math.nan
        if not math.isfinite(now):
            return "unsynced"
        t = first.capture_time_s
        if t > now + self.future_tolerance_s:
            return "from_future"
        if now - t > self.max_age_s:
            return "too_old"
        return ""

    def feed(self, data: bytes, now_s: float | None = None, sender: Address | None = None) -> list[Cloud]:
        """Take one datagram (received at now_s on the receiver's clock, or None; from `sender`, a
        (host, port), or None: no address check); return the scans it delivered (none, or a few: an older
        one it settled, its own, one that went quiet), as `Cloud`s with the sender's points (float32, bit
        for bit, sector by sector), capture_time_s = capture_time_us / 1e6, scan_id, mount and coverage (the
        sector count, and the sectors that did not arrive whole). Never raises.

        The datagram is taken first, and only then are the quiet scans settled (`expire`): a receiver that
        was busy for longer than settle_s reads the rest of a burst late, and its scan must not be cut
        at the first of those datagrams."""
        out = self._take(data, now_s, sender)
        if now_s is not None:
            out += self.expire(now_s)
        return out

    def _authentic(self, data: object) -> bool:
        """The MAC, before anything else; a datagram that fails is counted by what it claims to be."""
        if self._key is not None and verify_datagram(data, self._key):
            return True
        version = stream_version(data)
        if version is not None and version != VERSION:
            self._counts["wrong_version"] += 1
            return False
        if self._key is None:  # insecure: every datagram of this version is taken as it is
            return True
        self._counts["unauthenticated"] += 1
        try:
            if len(data) >= _OVERHEAD_BYTES and bytes(data[_KEY_ID_OFFSET:HEADER_BYTES]) != self.key_id:
                self._counts["wrong_key"] += 1
        except Exception:
            pass
        return False

    def _sender_ok(self, sender: Address, now_s: float | None, chunk: Chunk | None) -> bool:
        """Whether an authentic datagram (`chunk`, None when it did not decode) from `sender` is read on.

        Only a fresh datagram (its capture time passes the vehicle's clock, `_time_refusal`: the rule a
        scan's delivery uses) may pin a sender, re-pin, or refresh the pinned sender's last-heard time: a
        replay of an old capture, however authentic, takes nothing. The pinned sender's datagrams are read
        on whatever their time (its scans are judged on delivery). Another address: not fresh, counted
        (`stale_replays`, or `unpinned_unsynced` before the vehicle's clock is known) and dropped; fresh,
        refused (`wrong_sender`) unless nothing is pinned or the pinned one has sent nothing fresh for
        repin_after_s (then it is pinned: the first fresh datagram wins)."""
        try:
            host, port = sender[0], sender[1]
        except Exception:
            self._counts["wrong_sender"] += 1
            return False
        if (self.sender_host is not None and host != self.sender_host) or (
            self.sender_port is not None and port != self.sender_port
        ):
            self._counts["wrong_sender"] += 1
            return False
        address = (host, port)
        refusal = self._time_refusal(chunk) if chunk is not None else ""
        if address == self._pinned:
            if chunk is not None and not refusal and now_s is not None:
                self._pinned_heard_s = now_s
            return True
        if chunk is None:  # it cannot be judged fresh, so it pins nothing; with no pin, _take counts it
            if self._pinned is None:
                return True
            self._counts["wrong_sender"] += 1
            return False
        if refusal:  # authentic but not fresh: an old capture replayed, or no vehicle clock yet
            self._counts["unpinned_unsynced" if refusal == "unsynced" else "stale_replays"] += 1
            return False
        if self._pinned is not None:
            heard = self._pinned_heard_s
            if now_s is None or heard is None or not now_s - heard >= self.repin_after_s:
                self._counts["wrong_sender"] += 1
                return False
            self._counts["repins"] += 1
            for held in list(self._partials):  # the old sender's, silent for repin_after_s: not coming
                self._drop(held)
            self._forget_numbering()
        self.pin_history = (self.pin_history + [(self._pinned, address)])[-16:]
        self._pinned, self._pinned_heard_s = address, now_s
        return True

    def _take(self, data: bytes, now_s: float | None, sender: Address | None) -> list[Cloud]:
        out: list[Cloud] = []
        self._counts["datagrams"] += 1
        self._feeds += 1
        if not self._authentic(data):
            return out
        chunk = _parse(data)  # the sender check needs its capture time
        if sender is not None and not self._sender_ok(sender, now_s, chunk):
            return out
        if chunk is None:
            version = stream_version(data)  # signed, but by a sender of another version: say so
            self._counts["wrong_version" if version is not None and version != VERSION else "malformed"] += 1
            return out
        sid = chunk.scan_id
        if chunk.n_points > self.max_points_per_scan:
            # Refused before it touches any state: taken further, it would hold (and later deliver) an
            # empty scan for its id, or settle the older scans, though none of it is kept.
            self._counts["malformed"] += 1
            return out

        partial = self._partials.get(sid)
        if partial is None:
            finished = self._finished.get(sid)
            if finished is not None:
                self._counts["duplicates" if finished == _WHOLE else "late"] += 1
                return out
            far = self._far(sid)
            if self._last_delivered is not None and not far and self._age(sid, self._last_delivered) >= 0:
                self._counts["scans_out_of_order"] += 1
                self._finish(sid, _DROPPED)
                return out
            if not far:
                # Held scans of this numbering: a newer scan began, so the rest of the older ones is not
                # coming (UDP does not reorder by a scan period): deliver the newest of them as it is.
                # Scans of another numbering (far ids) are not touched: an id jump settles nothing.
                ours = [s for s in self._partials if not self._far(s) and abs(self._age(s, sid)) <= self.resync_gap]
                older = [s for s in ours if self._age(s, sid) > 0]
                if older and len(older) == len(ours):
                    out += self._deliver_up_to(max(older, key=lambda s: -self._age(s, sid)))
            if len(self._partials) >= self.max_partial_scans:
                # Full. A held scan of another numbering (a jump) that is the quietest gives way; a scan of
                # the stream in progress never does: this new one is the one not worth keeping.
                jumps = [s for s in self._partials if self._far(s)]
                if jumps and not far:
                    self._drop(min(jumps, key=lambda s: self._partials[s].touched))
                else:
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
            or self._points_held + chunk.n_points > self.max_points_held
            or len(partial.parts) >= self.max_datagrams_per_scan
        ):
            self._counts["malformed"] += 1
            if not partial.parts:  # it began a scan it cannot hold any of
                del self._partials[sid]
            return out
        partial.part_counts[chunk.sector_index] = chunk.part_count
        partial.parts[key] = chunk
        partial.points_held += chunk.n_points
        self._points_held += chunk.n_points
        partial.arrived_s = now_s
        partial.touched = self._feeds
        if len(partial.part_counts) == chunk.sector_count and len(partial.parts) == sum(partial.part_counts.values()):
            out += self._deliver_up_to(sid)
        return out

    def _deliver(self, sid: int) -> list[Cloud]:
        if self._far(sid):
            # The sender's ids jumped (a restart): follow its new numbering. The held scans captured no
            # later than this one are superseded by it.
            t_us = self._partials[sid].first.capture_time_us
            for other in [s for s, p in self._partials.items() if s != sid and p.first.capture_time_us <= t_us]:
                self._drop(other)
            self._forget_numbering()
        partial = self._release(sid)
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

    def _forget_numbering(self) -> None:
        """A restarted sender: forget the old numbering (its finished ids and last delivered id); counted
        as a resync."""
        self._finished.clear()
        self._last_delivered = None
        self._counts["resyncs"] += 1


def _same_scan(a: Chunk, b: Chunk) -> bool:
    return a.sector_count == b.sector_count and a.capture_time_us == b.capture_time_us and a.mount == b.mount
