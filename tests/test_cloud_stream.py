"""The cloud stream's wire format: scans round-trip bit for bit, the byte layout is the documented one
(docs/cloud-stream.md), the reassembler survives loss, duplication and reordering and counts what it drops,
and no input whatsoever makes the decoder or the reassembler raise or grow."""

from __future__ import annotations

import math
import struct
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flight.cloud_wire import (
    HEADER_BYTES,
    MAX_DATAGRAM_BYTES,
    POINTS_PER_DATAGRAM,
    Reassembler,
    ReassemblerStats,
    decode_datagram,
    encode_scan,
)
from flight.frames import euler_to_quat_wxyz
from flight.mission import parse_mission
from perception.cloud import Cloud, SensorMount
from sitl.lidar import LidarSimulator
from sitl.world import World
from tests.conftest import mission_text

MOUNT = SensorMount(translation_m=(0.1, -0.02, -0.05), quaternion_wxyz=(0.0, 1.0, 0.0, 0.0))  # upside down

# The documented layout, written out independently of the module: docs/cloud-stream.md, "Header".
LAYOUT = struct.Struct("<4sBBHIQHHIIHH3f4fI")


def craft(
    *,
    points: np.ndarray | None = None,
    magic: bytes = b"DTLC",
    version: int = 1,
    header_len: int = 68,
    flags: int = 0,
    scan_id: int = 1,
    time_us: int = 1_000_000,
    chunk_index: int = 0,
    chunk_count: int = 1,
    total_points: int | None = None,
    first_point: int = 0,
    chunk_points: int | None = None,
    reserved: int = 0,
    translation=(0.0, 0.0, 0.0),
    quaternion=(1.0, 0.0, 0.0, 0.0),
    crc: int | None = None,
) -> bytes:
    """A datagram built field by field from the documented layout, with a correct CRC unless one is given."""
    pts = np.zeros((0, 3), np.float32) if points is None else np.asarray(points, dtype="<f4")
    n = len(pts) if chunk_points is None else chunk_points
    total = len(pts) if total_points is None else total_points
    fields = [magic, version, header_len, flags, scan_id, time_us, chunk_index, chunk_count, total, first_point, n]
    header = LAYOUT.pack(*fields, reserved, *translation, *quaternion, 0)
    body = pts.tobytes()
    if crc is None:
        crc = zlib.crc32(header[:64] + body)
    return header[:64] + struct.pack("<I", crc) + body


def random_cloud(rng: np.random.Generator, n_points: int, scan_id: int, t_s: float = 1.5) -> Cloud:
    points = rng.uniform(-4.0, 4.0, size=(n_points, 3)).astype(np.float32)
    return Cloud(points_sensor=points, capture_time_s=t_s, scan_id=scan_id, mount=MOUNT)


def feed_all(reassembler: Reassembler, datagrams) -> list[Cloud]:
    out: list[Cloud] = []
    for d in datagrams:
        out.extend(reassembler.feed(d))
    return out


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


# ---- round trip and layout -----------------------------------------------------------------------


def test_a_full_scan_round_trips_bit_for_bit():
    rng = np.random.default_rng(0)
    cloud = random_cloud(rng, 21_600, scan_id=123_456, t_s=3723.456789)
    cloud.points_sensor[5] = [np.nan, 1.0, 2.0]  # a real driver's garbage travels as it is: perception judges it
    cloud.points_sensor[6] = [np.inf, -np.inf, 0.0]
    datagrams = encode_scan(cloud)
    assert len(datagrams) == math.ceil(21_600 / POINTS_PER_DATAGRAM) == 185
    assert POINTS_PER_DATAGRAM == 117 and HEADER_BYTES == 68
    assert max(len(d) for d in datagrams) <= MAX_DATAGRAM_BYTES == 1472
    r = Reassembler()
    [out] = feed_all(r, datagrams)
    assert same_bits(out.points_sensor, cloud.points_sensor)
    assert out.scan_id == 123_456 and out.capture_time_s == 3723.456789
    assert out.mount == SensorMount(
        tuple(float(v) for v in np.float32(MOUNT.translation_m)), tuple(float(v) for v in MOUNT.quaternion_wxyz)
    )
    assert r.stats == ReassemblerStats(datagrams=185, scans_completed=1)
    assert r.partial_scans == 0


def test_the_byte_layout_is_the_documented_one():
    points = np.arange(12, dtype=np.float32).reshape(4, 3)
    cloud = Cloud(points, capture_time_s=12.345678, scan_id=0x01020304, mount=MOUNT)
    [d] = encode_scan(cloud)
    assert len(d) == 68 + 4 * 12
    assert d[0:4] == b"DTLC" and d[4] == 1 and d[5] == 68 and d[6:8] == b"\0\0"
    assert struct.unpack_from("<I", d, 8)[0] == 0x01020304
    assert struct.unpack_from("<Q", d, 12)[0] == 12_345_678  # microseconds on the boot clock
    assert struct.unpack_from("<HHIIHH", d, 20) == (0, 1, 4, 0, 4, 0)
    assert struct.unpack_from("<3f", d, 36) == tuple(np.float32(MOUNT.translation_m))
    assert struct.unpack_from("<4f", d, 48) == MOUNT.quaternion_wxyz
    assert struct.unpack_from("<I", d, 64)[0] == zlib.crc32(d[:64] + d[68:])
    assert np.array_equal(np.frombuffer(d, "<f4", offset=68).reshape(4, 3), points)
    assert d == craft(
        points=points, scan_id=0x01020304, time_us=12_345_678, translation=np.float32(MOUNT.translation_m),
        quaternion=MOUNT.quaternion_wxyz,
    )  # fmt: skip


def test_chunks_split_the_points_in_order():
    rng = np.random.default_rng(1)
    cloud = random_cloud(rng, 300, scan_id=9)
    chunks = [decode_datagram(d) for d in encode_scan(cloud)]
    assert [(c.chunk_index, c.chunk_count, c.first_point, len(c.points_sensor)) for c in chunks] == [
        (0, 3, 0, 117),
        (1, 3, 117, 117),
        (2, 3, 234, 66),
    ]
    assert all(c.total_points == 300 and c.scan_id == 9 and c.capture_time_us == 1_500_000 for c in chunks)
    assert same_bits(np.concatenate([c.points_sensor for c in chunks]), cloud.points_sensor)


def test_an_empty_scan_is_one_datagram_without_points():
    [d] = encode_scan(Cloud(np.zeros((0, 3), np.float32), capture_time_s=0.0, scan_id=4))
    assert len(d) == HEADER_BYTES
    [out] = Reassembler().feed(d)
    assert out.points_sensor.shape == (0, 3) and out.points_sensor.dtype == np.float32 and out.scan_id == 4


@pytest.mark.parametrize("max_bytes", [80, 200, 9000, 65507])
def test_other_datagram_sizes_round_trip(max_bytes):
    cloud = random_cloud(np.random.default_rng(max_bytes), 5000, scan_id=2)
    datagrams = encode_scan(cloud, max_datagram_bytes=max_bytes)
    assert max(len(d) for d in datagrams) <= max_bytes
    assert len(datagrams) == math.ceil(5000 / ((max_bytes - 68) // 12))
    [out] = feed_all(Reassembler(), datagrams)
    assert same_bits(out.points_sensor, cloud.points_sensor)


def test_float64_points_are_sent_as_float32():
    points = np.array([[0.1, 0.2, 0.3]])
    [out] = Reassembler().feed(encode_scan(Cloud(points, 1.0, 1))[0])
    assert out.points_sensor.dtype == np.float32 and np.array_equal(out.points_sensor, points.astype(np.float32))


@pytest.mark.parametrize(
    "cloud, max_bytes",
    [
        (Cloud(np.zeros((3, 2), np.float32), 1.0, 1), MAX_DATAGRAM_BYTES),  # not (N, 3)
        (Cloud(np.zeros((3, 3), np.float32), -0.5, 1), MAX_DATAGRAM_BYTES),  # before boot
        (Cloud(np.zeros((3, 3), np.float32), math.nan, 1), MAX_DATAGRAM_BYTES),
        (Cloud(np.zeros((3, 3), np.float32), 1.0, 2**32), MAX_DATAGRAM_BYTES),  # not a u32
        (Cloud(np.zeros((3, 3), np.float32), 1.0, -1), MAX_DATAGRAM_BYTES),
        (Cloud(np.zeros((3, 3), np.float32), 1.0, 1, SensorMount(quaternion_wxyz=(2, 0, 0, 0))), MAX_DATAGRAM_BYTES),
        (Cloud(np.zeros((3, 3), np.float32), 1.0, 1, SensorMount(translation_m=(math.nan, 0, 0))), MAX_DATAGRAM_BYTES),
        (Cloud(np.zeros((3, 3), np.float32), 1.0, 1), 79),  # no room for one point
        (Cloud(np.zeros((3, 3), np.float32), 1.0, 1), 65508),  # larger than UDP allows
        (Cloud(np.zeros((65_536, 3), np.float32), 1.0, 1), 80),  # more than 65,535 chunks
    ],
)
def test_encode_refuses_what_cannot_be_sent(cloud, max_bytes):
    with pytest.raises(ValueError):
        encode_scan(cloud, max_datagram_bytes=max_bytes)


# ---- the decoder refuses garbage -----------------------------------------------------------------


def test_crafted_datagram_decodes():
    chunk = decode_datagram(craft(points=np.ones((2, 3)), scan_id=77))
    assert chunk is not None and chunk.scan_id == 77 and chunk.total_points == 2


@pytest.mark.parametrize(
    "bad",
    [
        craft(magic=b"DTLD"),
        craft(version=2),
        craft(header_len=72),
        craft(flags=1),
        craft(reserved=5),
        craft(crc=0xDEADBEEF),
        craft(points=np.ones((2, 3)), chunk_points=3),  # the length disagrees with the count
        craft(points=np.ones((2, 3)))[:-1],  # truncated
        craft(points=np.ones((2, 3))) + b"\0",  # trailing byte (CRC recomputed would still mismatch the count)
        craft(chunk_count=0),
        craft(points=np.ones((2, 3)), chunk_index=3, chunk_count=3, total_points=10),  # index past the count
        craft(points=np.ones((2, 3)), first_point=9, total_points=10),  # runs past the scan's end
        craft(points=np.ones((2, 3)), chunk_count=3, total_points=2),  # more chunks than points
        craft(points=np.zeros((0, 3)), total_points=5),  # an empty chunk of a non-empty scan
        craft(total_points=0, chunk_count=2),  # the empty scan has one chunk
        craft(points=np.ones((1, 3)), translation=(math.nan, 0.0, 0.0)),
        craft(points=np.ones((1, 3)), quaternion=(1.0, 0.0, math.inf, 0.0)),
        craft(points=np.ones((1, 3)), quaternion=(0.0, 0.0, 0.0, 0.0)),
        craft(points=np.ones((1, 3)), quaternion=(0.5, 0.0, 0.0, 0.0)),
        b"",
        b"DTLC",
        bytes(67),
        bytes(68),
    ],
)
def test_malformed_datagrams_decode_to_none_and_are_counted(bad):
    assert decode_datagram(bad) is None
    r = Reassembler()
    assert r.feed(bad) == []
    assert r.stats == ReassemblerStats(datagrams=1, malformed=1)


@pytest.mark.parametrize("not_bytes", [None, "DTLC", 12, 3.5, [1, 2, 3], object()])
def test_things_that_are_not_bytes_are_malformed(not_bytes):
    assert decode_datagram(not_bytes) is None
    r = Reassembler()
    assert r.feed(not_bytes) == [] and r.stats.malformed == 1


def test_bytearray_and_memoryview_are_accepted():
    [d] = encode_scan(random_cloud(np.random.default_rng(2), 10, scan_id=3))
    assert decode_datagram(bytearray(d)) is not None and decode_datagram(memoryview(d)) is not None


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=2000))
def test_random_bytes_never_raise_and_are_malformed(data):
    assert decode_datagram(data) is None
    r = Reassembler()
    assert r.feed(data) == [] and r.stats.malformed == 1


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(min_size=0, max_size=1500))
def test_random_bytes_behind_a_valid_magic_and_version_are_malformed(tail):
    data = b"DTLC\x01\x44" + tail
    assert decode_datagram(data) is None
    assert Reassembler().feed(data) == []


VALID = encode_scan(random_cloud(np.random.default_rng(3), 250, scan_id=5))  # 3 datagrams


@settings(max_examples=400)
@given(
    which=st.integers(0, len(VALID) - 1),
    flips=st.lists(st.tuples(st.integers(0, 1471), st.integers(1, 255)), min_size=1, max_size=8),
)
def test_mutated_datagrams_are_malformed(which, flips):
    data = bytearray(VALID[which])
    positions = set()
    for position, xor in flips:
        data[position % len(data)] ^= xor
        positions.add(position % len(data))
    if bytes(data) == VALID[which]:  # the flips cancelled out
        return
    assert decode_datagram(bytes(data)) is None
    r = Reassembler()
    assert r.feed(bytes(data)) == [] and r.stats.malformed == 1


@settings(max_examples=200)
@given(which=st.integers(0, len(VALID) - 1), cut=st.integers(0, 1471), extra=st.binary(max_size=40))
def test_truncated_or_extended_datagrams_are_malformed(which, cut, extra):
    data = VALID[which]
    mutated = data[: cut % len(data)] if not extra else data + extra
    assert decode_datagram(mutated) is None


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.fixed_dictionaries(
            {
                "scan_id": st.integers(0, 2**32 - 1) | st.integers(0, 6),
                "time_us": st.integers(0, 2**64 - 1) | st.just(1_000_000),
                "chunk_index": st.integers(0, 4),
                "chunk_count": st.integers(0, 4),
                "total_points": st.integers(0, 12) | st.integers(0, 2**32 - 1),
                "first_point": st.integers(0, 12),
                "n_points": st.integers(0, 4),
                "quaternion": st.sampled_from([(1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), (math.nan, 0, 0, 0)]),
            }
        ),
        max_size=60,
    )
)
def test_well_checksummed_nonsense_never_raises_and_memory_stays_bounded(headers):
    """Datagrams with a correct CRC but arbitrary (often contradictory) fields: whatever is delivered is
    consistent, nothing raises, and the reassembler holds at most its bounded number of partial scans."""
    r = Reassembler(max_partial_scans=4, finished_memory=16)
    for h in headers:
        points = np.full((h.pop("n_points"), 3), 0.5, np.float32)
        data = craft(points=points, quaternion=h.pop("quaternion"), **h)
        for cloud in r.feed(data):
            assert cloud.points_sensor.shape[1] == 3 and cloud.points_sensor.dtype == np.float32
        assert r.partial_scans <= 4 and len(r._finished) <= 16
    s = r.stats
    assert s.datagrams == len(headers)
    assert s.malformed + s.duplicates + s.late + s.scans_out_of_order <= s.datagrams


# ---- reassembly: loss, duplication, reordering ---------------------------------------------------


def lossy_stream(seed: int, n_scans: int, window: int):
    """Scans of 0 to 5 chunks (and a few full 21,600-point ones) through a link that loses 20% of the
    datagrams, duplicates 10% and reorders them within `window` positions. Returns the scans, the
    datagrams as they arrive, the set of scan ids that lost a chunk, and the number of extra copies."""
    rng = np.random.default_rng(seed)
    scans = []
    for sid in range(1, n_scans + 1):
        n = 21_600 if sid % 17 == 0 else int(rng.integers(0, 5 * POINTS_PER_DATAGRAM + 1))
        scans.append(random_cloud(rng, n, scan_id=sid, t_s=0.1 * sid))
    sent = [(s.scan_id, i, d) for s in scans for i, d in enumerate(encode_scan(s))]
    survived = [x for x in sent if rng.random() >= 0.2]
    survived_chunks = {(sid, i) for sid, i, _ in survived}
    lost_ids = {sid for sid, i, _ in sent if (sid, i) not in survived_chunks}
    copies = [x for x in survived for _ in range(2 if rng.random() < 0.1 else 1)]
    # Reorder: each datagram moves up to `window` places (sort by position plus a random jitter).
    order = np.argsort(np.arange(len(copies)) + rng.uniform(0, window, size=len(copies)), kind="stable")
    arriving = [copies[i] for i in order]
    return scans, arriving, lost_ids, len(copies) - len(survived)


@pytest.mark.parametrize("seed", range(5))
def test_loss_duplication_and_reordering_within_scans(seed):
    # Reordering within a few datagrams: chunks of a scan arrive shuffled, scans in order (almost).
    scans, arriving, lost_ids, extra_copies = lossy_stream(seed, n_scans=120, window=3)
    r = Reassembler()
    delivered = feed_all(r, [d for _, _, d in arriving])
    by_id = {s.scan_id: s for s in scans}
    complete_ids = set(by_id) - lost_ids
    assert [c.scan_id for c in delivered] == sorted(c.scan_id for c in delivered)  # in order, each once
    for c in delivered:  # a delivered scan is exactly the one sent
        sent = by_id[c.scan_id]
        assert same_bits(c.points_sensor, sent.points_sensor)
        assert c.capture_time_s == pytest.approx(sent.capture_time_s, abs=0.5e-6)  # whole microseconds on the wire
    assert not {c.scan_id for c in delivered} & lost_ids  # no scan that lost a chunk is delivered
    # Every full 21,600-point scan (185 datagrams) lost something at 20% loss, and was dropped.
    assert {sid for sid in by_id if sid % 17 == 0} <= lost_ids
    s = r.stats
    assert s.datagrams == len(arriving) and s.malformed == 0
    assert s.scans_completed == len(delivered)
    # With a window of 3 datagrams almost every complete scan comes through; a few are overtaken.
    assert len(delivered) >= 0.9 * len(complete_ids) and len(complete_ids) > 30
    # Each scan that had a datagram arrive is accounted for exactly once.
    arrived_ids = {sid for sid, _, _ in arriving}
    assert s.scans_completed + s.scans_dropped_incomplete + s.scans_out_of_order + r.partial_scans == len(arrived_ids)
    assert s.duplicates + s.late >= extra_copies  # every second copy is counted, none is delivered twice


@pytest.mark.parametrize("seed", range(5))
def test_in_order_scans_with_shuffled_chunks_deliver_every_complete_scan(seed):
    scans, arriving, lost_ids, extra_copies = lossy_stream(seed, n_scans=80, window=0)
    # Shuffle the chunks inside each scan only; scans stay in order.
    rng = np.random.default_rng(100 + seed)
    per_scan: dict[int, list] = {}
    for x in arriving:
        per_scan.setdefault(x[0], []).append(x)
    arriving = [per_scan[sid][i] for sid in sorted(per_scan) for i in rng.permutation(len(per_scan[sid]))]
    # A final clean scan flushes the partial scans still held.
    final = random_cloud(rng, 10, scan_id=10_000)
    r = Reassembler()
    delivered = feed_all(r, [x[2] for x in arriving] + encode_scan(final))
    complete_ids = {s.scan_id for s in scans} - lost_ids
    assert [c.scan_id for c in delivered] == sorted(complete_ids & set(per_scan)) + [10_000]
    s = r.stats
    assert s.scans_dropped_incomplete == len(set(per_scan) & lost_ids)
    assert s.duplicates == extra_copies and s.late == 0 and s.scans_out_of_order == 0
    assert r.partial_scans == 0


# ---- reassembly rules ----------------------------------------------------------------------------


def scan_datagrams(sid: int, n_points: int = 300, seed: int = 0) -> list[bytes]:
    return encode_scan(random_cloud(np.random.default_rng(seed + sid), n_points, scan_id=sid))


def test_a_newer_scan_completing_drops_older_partial_scans():
    old, new = scan_datagrams(1), scan_datagrams(2)
    r = Reassembler()
    assert feed_all(r, old[:2]) == []
    [out] = feed_all(r, new)
    assert out.scan_id == 2
    assert r.stats.scans_dropped_incomplete == 1 and r.partial_scans == 0
    assert r.feed(old[2]) == []  # its last chunk, too late
    assert r.stats.late == 1 and r.stats.scans_out_of_order == 0


def test_a_scan_older_than_the_last_delivered_is_dropped_once():
    r = Reassembler()
    assert [c.scan_id for c in feed_all(r, scan_datagrams(5))] == [5]
    assert feed_all(r, scan_datagrams(3)) == []
    s = r.stats
    assert s.scans_out_of_order == 1 and s.late == 2 and s.scans_completed == 1  # 3 datagrams, one scan
    assert [c.scan_id for c in feed_all(r, scan_datagrams(6))] == [6]


def test_duplicates_are_counted_and_never_delivered_twice():
    r = Reassembler()
    d = scan_datagrams(1)
    out = feed_all(r, [d[0], d[0], d[1], d[2], d[2], d[1]])
    assert [c.scan_id for c in out] == [1]
    assert r.stats.duplicates == 3


def test_reordered_chunks_complete_in_point_order():
    cloud = random_cloud(np.random.default_rng(4), 1000, scan_id=8)
    d = encode_scan(cloud)
    [out] = feed_all(Reassembler(), d[::-1])
    assert same_bits(out.points_sensor, cloud.points_sensor)


def test_interleaved_scans_both_complete():
    a, b = scan_datagrams(1), scan_datagrams(2)
    r = Reassembler()
    out = feed_all(r, [a[0], b[0], a[1], b[1], a[2], b[2]])
    assert [c.scan_id for c in out] == [1, 2]


def test_partial_scans_are_bounded():
    r = Reassembler(max_partial_scans=4)
    for sid in range(1, 101):
        r.feed(scan_datagrams(sid)[0])
        assert r.partial_scans <= 4
    assert r.stats.scans_dropped_incomplete == 96
    # The four newest are the ones kept: completing scan 100 delivers it.
    assert [c.scan_id for c in feed_all(r, scan_datagrams(100)[1:])] == [100]
    # An old scan arriving when the buffer is full of newer ones is the one given up.
    r = Reassembler(max_partial_scans=2)
    r.feed(scan_datagrams(10)[0])
    r.feed(scan_datagrams(11)[0])
    r.feed(scan_datagrams(9)[0])
    assert r.partial_scans == 2 and r.stats.scans_dropped_incomplete == 1
    assert [c.scan_id for c in feed_all(r, scan_datagrams(10)[1:])] == [10]


def test_chunks_that_contradict_their_scan_are_malformed():
    r = Reassembler()
    r.feed(craft(points=np.ones((2, 3)), scan_id=1, chunk_index=0, chunk_count=2, total_points=4))
    # Same scan id, another point count, capture time or mount.
    r.feed(craft(points=np.ones((2, 3)), scan_id=1, chunk_index=1, chunk_count=2, total_points=5, first_point=2))
    r.feed(craft(points=np.ones((2, 3)), scan_id=1, chunk_index=1, chunk_count=2, total_points=4, time_us=7))
    r.feed(craft(points=np.ones((2, 3)), scan_id=1, chunk_index=1, chunk_count=2, total_points=4, first_point=2,
                 quaternion=(0.0, 1.0, 0.0, 0.0)))  # fmt: skip
    assert r.stats.malformed == 3 and r.stats.scans_completed == 0
    [out] = r.feed(craft(points=2 * np.ones((2, 3)), scan_id=1, chunk_index=1, chunk_count=2, total_points=4,
                         first_point=2))  # fmt: skip
    assert np.array_equal(out.points_sensor, np.vstack([np.ones((2, 3)), 2 * np.ones((2, 3))]))


def test_chunks_that_do_not_tile_the_scan_are_malformed():
    # Two chunks of 2 points each claim the same first point: each is fine alone, the scan is not.
    r = Reassembler()
    r.feed(craft(points=np.ones((2, 3)), scan_id=1, chunk_index=0, chunk_count=2, total_points=4, first_point=0))
    out = r.feed(craft(points=np.ones((2, 3)), scan_id=1, chunk_index=1, chunk_count=2, total_points=4, first_point=0))
    assert out == [] and r.stats.malformed == 1 and r.stats.scans_completed == 0 and r.partial_scans == 0


def test_overlapping_chunks_cannot_hold_more_points_than_their_scan():
    # Each chunk claims 2 of the scan's 4 points at the start: the third would exceed the scan's size.
    r = Reassembler()
    for index in range(3):
        r.feed(craft(points=np.ones((2, 3)), scan_id=1, chunk_index=index, chunk_count=4, total_points=4))
    assert r.stats.malformed == 1 and r.partial_scans == 1
    assert sum(c.n_points for c in r._partials[1].chunks.values()) == 4


def test_a_scan_larger_than_accepted_is_refused():
    r = Reassembler(max_points_per_scan=1000)
    assert r.feed(craft(points=np.ones((2, 3)), chunk_count=1000, total_points=2**32 - 1)) == []
    assert r.stats.malformed == 1 and r.partial_scans == 0


def test_a_restarted_sender_is_followed():
    r = Reassembler(resync_gap=64)
    assert [c.scan_id for c in feed_all(r, scan_datagrams(5000))] == [5000]
    assert [c.scan_id for c in feed_all(r, scan_datagrams(0))] == [0]  # ids restart: 5000 back is no reordering
    assert [c.scan_id for c in feed_all(r, scan_datagrams(1))] == [1]
    assert r.stats.resyncs == 1 and r.stats.scans_out_of_order == 0


def test_scan_ids_wrap_around():
    r = Reassembler()
    ids = [2**32 - 2, 2**32 - 1, 0, 1]
    assert [c.scan_id for sid in ids for c in feed_all(r, scan_datagrams(sid))] == ids
    assert r.stats.resyncs == 0


def test_a_simulated_scan_crosses_the_wire_unchanged():
    world = World.from_mission(parse_mission(mission_text("[{kind: box, center: [2, 0, -1], size: [1, 1, 2]}]")))
    mount = SensorMount(translation_m=(0.05, 0.0, -0.1), quaternion_wxyz=(1.0, 0.0, 0.0, 0.0))
    cloud = LidarSimulator(world, mount=mount).scan([0, 0, -1.0], euler_to_quat_wxyz(0.1, -0.2, 0.3), 12.5, 77)
    [out] = feed_all(Reassembler(), encode_scan(cloud))
    assert len(cloud.points_sensor) > 1000 and same_bits(out.points_sensor, cloud.points_sensor)
    assert (out.capture_time_s, out.scan_id) == (12.5, 77)
    assert np.allclose(out.mount.translation_m, mount.translation_m) and out.mount.quaternion_wxyz == (1, 0, 0, 0)
