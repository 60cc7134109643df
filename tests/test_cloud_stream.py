"""The cloud stream's wire format, version 3 (docs/cloud-stream.md): a scan travels as one datagram per
azimuth sector (or part of one), round-trips bit for bit grouped by sector, with the documented byte
layout; the reassembler delivers a scan whole, or with what arrived (its coverage naming the sectors
missing) when a newer scan begins or the scan has been quiet for settle_s; it survives loss, duplication
and reordering, counts what it drops, refuses version 1, and no input whatsoever makes the decoder or
the reassembler raise, grow, or deliver a point that was not sent. Authentication: tests/test_cloud_auth.py."""

from __future__ import annotations

import hashlib
import hmac
import math
import random
import struct
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flight.cloud_wire import (
    DEFAULT_SECTORS,
    HEADER_BYTES,
    MAX_DATAGRAM_BYTES,
    MAX_SECTORS,
    POINTS_PER_DATAGRAM,
    VERSION,
    Reassembler,
    ReassemblerStats,
    decode_datagram,
    encode_scan,
    sector_of,
    sector_span,
    stream_version,
    verify_datagram,
)
from flight.mission import parse_mission
from perception.cloud import Cloud, Coverage, SensorMount
from perception.frames import euler_to_quat_wxyz
from sitl.lidar import LidarSimulator
from sitl.world import World
from tests.conftest import mission_text

KEY = bytes(range(100, 132))  # the stream's key in these tests (32 bytes)
KEY_ID = hashlib.sha256(KEY).digest()[:4]

MOUNT = SensorMount(translation_m=(0.1, -0.02, -0.05), quaternion_wxyz=(0.0, 1.0, 0.0, 0.0))  # upside down
MOUNT_F32 = SensorMount(
    tuple(float(v) for v in np.float32(MOUNT.translation_m)), tuple(float(v) for v in MOUNT.quaternion_wxyz)
)

# The documented layouts, written out independently of the module: docs/cloud-stream.md, "Header".
LAYOUT = struct.Struct("<4sBBHIQHHHHffHH3f4f4s")
LAYOUT_V2 = struct.Struct("<4sBBHIQHHHHffHH3f4fI")  # "Versions": version 2, a CRC-32 where the key id is, no MAC
LAYOUT_V1 = struct.Struct("<4sBBHIQHHIIHH3f4fI")  # "Versions": the old point-order chunking, 68 bytes


def decoded(datagrams):
    """Each datagram decoded under KEY."""
    return [decode_datagram(d, KEY) for d in datagrams]


def span(index: int, count: int) -> tuple[float, float]:
    """The documented azimuth span of a sector: width = 2 pi / count in float64, start = -pi + width x index,
    end = -pi + width x (index + 1), each rounded to float32."""
    width = 2.0 * math.pi / count
    return float(np.float32(-math.pi + width * index)), float(np.float32(-math.pi + width * (index + 1)))


def craft(
    *,
    points=None,
    magic: bytes = b"DTLC",
    version: int = 3,
    header_len: int = 72,
    flags: int = 0,
    scan_id: int = 1,
    time_us: int = 1_000_000,
    sector: int = 0,
    sectors: int = 1,
    part: int = 0,
    parts: int = 1,
    azimuth: tuple[float, float] | None = None,
    n_points: int | None = None,
    reserved: int = 0,
    translation=(0.0, 0.0, 0.0),
    quaternion=(1.0, 0.0, 0.0, 0.0),
    kid: bytes = KEY_ID,
    mac: bytes | None = None,
    key: bytes = KEY,
) -> bytes:
    """A version-3 datagram built field by field from the documented layout, with the sector's own span
    and a correct MAC (HMAC-SHA256 of the rest, its first 16 bytes) unless others are given."""
    pts = np.zeros((0, 3), np.float32) if points is None else np.asarray(points, dtype="<f4").reshape(-1, 3)
    n = len(pts) if n_points is None else n_points
    start, end = span(sector, sectors) if azimuth is None else azimuth
    fields = [magic, version, header_len, flags, scan_id, time_us, sector, sectors, part, parts, start, end, n]
    signed = LAYOUT.pack(*fields, reserved, *translation, *quaternion, kid) + pts.tobytes()
    if mac is None:
        mac = hmac.new(key, signed, hashlib.sha256).digest()[:16]
    return signed + mac


def craft_v2(points: np.ndarray, scan_id: int = 1) -> bytes:
    """A well-formed version-2 datagram (unsigned, CRC-32), as a bridge not updated sends it."""
    pts = np.asarray(points, dtype="<f4")
    start, end = span(0, 1)
    header = LAYOUT_V2.pack(b"DTLC", 2, 72, 0, scan_id, 1_000_000, 0, 1, 0, 1, start, end, len(pts), 0,
                            0, 0, 0, 1, 0, 0, 0, 0)  # fmt: skip
    body = pts.tobytes()
    return header[:68] + struct.pack("<I", zlib.crc32(header[:68] + body)) + body


def craft_v1(points: np.ndarray, scan_id: int = 1) -> bytes:
    """A well-formed version-1 datagram (one chunk holding the whole scan), as an old bridge sends it."""
    pts = np.asarray(points, dtype="<f4")
    n = len(pts)
    header = LAYOUT_V1.pack(b"DTLC", 1, 68, 0, scan_id, 1_000_000, 0, 1, n, 0, n, 0, 0, 0, 0, 1, 0, 0, 0, 0)
    body = pts.tobytes()
    return header[:64] + struct.pack("<I", zlib.crc32(header[:64] + body)) + body


def sector_index(points: np.ndarray, count: int) -> list[int]:
    """The documented sector of each point, point by point: floor((atan2(y, x) + pi) / (2 pi / count)),
    clipped to [0, count); a point whose x or y is not finite goes in sector 0."""
    out = []
    for x, y, _z in np.asarray(points, dtype=np.float64):
        if not (math.isfinite(x) and math.isfinite(y)):
            out.append(0)
            continue
        i = math.floor((math.atan2(y, x) + math.pi) / (2.0 * math.pi / count))
        out.append(min(max(i, 0), count - 1))
    return out


def by_sector(points: np.ndarray, count: int) -> list[np.ndarray]:
    """The points of each sector (float32), each in scan order."""
    pts = np.asarray(points, dtype=np.float32)
    index = np.asarray(sector_index(pts, count), dtype=np.int64)
    return [pts[index == s] for s in range(count)]


def expected_parts(points: np.ndarray, count: int, max_bytes: int = MAX_DATAGRAM_BYTES):
    """[(sector, part, part_count, points)] in sending order: each sector's points in parts of
    k = (max_bytes - 88) // 12, every part full but the last; an empty sector is one part of none."""
    k = (max_bytes - 88) // 12
    out = []
    for s, pts in enumerate(by_sector(points, count)):
        n_parts = max(1, math.ceil(len(pts) / k))
        out += [(s, p, n_parts, pts[p * k : (p + 1) * k]) for p in range(n_parts)]
    return out


def random_cloud(rng: np.random.Generator, n_points: int, scan_id: int, t_s: float = 1.5) -> Cloud:
    points = rng.uniform(-4.0, 4.0, size=(n_points, 3)).astype(np.float32)
    return Cloud(points_sensor=points, capture_time_s=t_s, scan_id=scan_id, mount=MOUNT)


def feed_all(reassembler: Reassembler, datagrams, now_s: float | None = None) -> list[Cloud]:
    out: list[Cloud] = []
    for d in datagrams:
        out.extend(reassembler.feed(d, now_s))
    return out


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def grouped(points: np.ndarray, count: int, sectors=None) -> np.ndarray:
    """The sender's points grouped by sector, each sector in scan order: what a whole delivery holds (or,
    with `sectors`, only those sectors)."""
    parts = by_sector(points, count)
    keep = range(count) if sectors is None else sectors
    return np.concatenate([parts[s] for s in keep]).reshape(-1, 3).astype(np.float32)


# ---- round trip and layout -----------------------------------------------------------------------


def test_a_full_scan_round_trips_bit_for_bit_grouped_by_sector():
    rng = np.random.default_rng(0)
    cloud = random_cloud(rng, 21_600, scan_id=123_456, t_s=3723.456789)
    cloud.points_sensor[5] = [np.nan, 1.0, 2.0]  # a real driver's garbage travels as it is: perception judges it
    cloud.points_sensor[6] = [np.inf, -np.inf, 0.0]
    cloud.points_sensor[7] = [1.0, 1.0, np.nan]  # z does not decide the sector
    datagrams = encode_scan(cloud, key=KEY)
    assert POINTS_PER_DATAGRAM == 115 and HEADER_BYTES == 72 and DEFAULT_SECTORS == 72 and VERSION == 3
    parts = expected_parts(cloud.points_sensor, 72)
    assert len(datagrams) == len(parts) and 216 <= len(parts) <= 240  # ~300 points a sector: 3 parts each
    assert max(len(d) for d in datagrams) <= MAX_DATAGRAM_BYTES == 1472
    r = Reassembler(KEY)
    [out] = feed_all(r, datagrams)
    expected = grouped(cloud.points_sensor, 72)
    assert same_bits(out.points_sensor, expected)  # every point, none twice: a permutation of the scan
    assert np.isnan(expected[:, 0]).sum() == 1 and np.isinf(expected).sum() == 2
    assert out.scan_id == 123_456 and out.capture_time_s == 3723.456789
    assert out.mount == MOUNT_F32
    assert out.coverage == Coverage(72, ()) and out.coverage.complete
    assert r.stats == ReassemblerStats(datagrams=len(datagrams), scans_completed=1)
    assert r.partial_scans == 0 and r.next_deadline_s() is None


def test_the_byte_layout_is_the_documented_one():
    # Four points in sector 2 of 4 (azimuth [0, pi/2): ahead and to the right), none elsewhere.
    points = np.array([[1.0, 0.5, 0.1], [2.0, 0.1, -0.2], [0.5, 3.0, 0.0], [1.0, 1.0, 1.0]], np.float32)
    cloud = Cloud(points, capture_time_s=12.345678, scan_id=0x01020304, mount=MOUNT)
    datagrams = encode_scan(cloud, sectors=4, key=KEY)
    assert [len(d) for d in datagrams] == [88, 88, 88 + 4 * 12, 88]
    d = datagrams[2]
    assert LAYOUT.size == 72
    assert d[0:4] == b"DTLC" and d[4] == 3 and d[5] == 72 and d[6:8] == b"\0\0"  # magic, version, header, flags
    assert struct.unpack_from("<I", d, 8)[0] == 0x01020304
    assert struct.unpack_from("<Q", d, 12)[0] == 12_345_678  # microseconds on the boot clock
    assert struct.unpack_from("<HHHH", d, 20) == (2, 4, 0, 1)  # sector 2 of 4, part 0 of 1
    assert struct.unpack_from("<ff", d, 28) == (0.0, np.float32(math.pi / 2))
    assert struct.unpack_from("<HH", d, 36) == (4, 0)  # points, reserved
    assert struct.unpack_from("<3f", d, 40) == tuple(np.float32(MOUNT.translation_m))
    assert struct.unpack_from("<4f", d, 52) == MOUNT.quaternion_wxyz
    assert d[68:72] == hashlib.sha256(KEY).digest()[:4]  # the key id
    assert np.array_equal(np.frombuffer(d, "<f4", offset=72, count=12).reshape(4, 3), points)
    assert d[-16:] == hmac.new(KEY, d[:-16], hashlib.sha256).digest()[:16] and len(d) == 72 + 48 + 16  # the MAC
    common = dict(scan_id=0x01020304, time_us=12_345_678, sectors=4, translation=np.float32(MOUNT.translation_m),
                  quaternion=MOUNT.quaternion_wxyz)  # fmt: skip
    assert d == craft(points=points, sector=2, **common)
    for s in (0, 1, 3):  # the empty sectors: a header of their own, no points
        assert datagrams[s] == craft(sector=s, **common)
        assert struct.unpack_from("<ff", datagrams[s], 28) == span(s, 4)


def test_sector_spans_tile_the_azimuth_and_points_fall_in_their_sector():
    assert sector_span(0, 1) == (float(np.float32(-math.pi)), float(np.float32(math.pi)))
    for n in (1, 3, 4, 60, 72, 120, 4096):
        spans = [sector_span(i, n) for i in range(n)]
        assert spans == [span(i, n) for i in range(n)]
        assert all(a[1] == b[0] for a, b in zip(spans, spans[1:], strict=False))  # no gap, no overlap
    # Azimuth atan2(y, x): x forward, y right. Boundaries go to the sector that starts there; +pi (behind,
    # y = +0) is the end of the last sector, -pi (y = -0) the start of the first.
    p = np.array([[1, 0, 0], [0, 1, 0], [-1, 0.0, 0], [-1, -0.0, 0], [0, -1, 0], [1, -1e-9, 0]], np.float32)
    assert sector_of(p, 4).tolist() == [2, 3, 3, 0, 1, 1]
    assert sector_of(p, 4).tolist() == sector_index(p, 4)
    rng = np.random.default_rng(7)
    q = rng.normal(size=(5000, 3)).astype(np.float32)
    for n in (1, 7, 72, 4096):
        assert sector_of(q, n).tolist() == sector_index(q, n)


def test_points_without_an_azimuth_go_in_sector_0():
    nan, inf = math.nan, math.inf
    points = np.array(
        [[nan, 1, 0], [1, nan, 0], [inf, 1, 0], [1, inf, 0], [inf, -inf, 0], [-inf, 0, 0], [0, 1, nan], [0, 1, inf]],
        np.float32,
    )
    assert sector_of(points, 8).tolist() == [0, 0, 0, 0, 0, 0, 6, 6]
    datagrams = encode_scan(Cloud(points, 1.0, 1), sectors=8, key=KEY)
    chunks = [decode_datagram(d, KEY) for d in datagrams]
    assert [c.n_points for c in chunks] == [6, 0, 0, 0, 0, 0, 2, 0]
    assert same_bits(chunks[0].points_sensor, points[:6]) and same_bits(chunks[6].points_sensor, points[6:])
    [out] = feed_all(Reassembler(KEY), datagrams)
    assert same_bits(out.points_sensor, points)


@pytest.mark.parametrize("max_bytes", [100, 200, 1472, 9000, 65507])
def test_sectors_are_sent_in_parts_at_any_datagram_size(max_bytes):
    cloud = random_cloud(np.random.default_rng(max_bytes), 3000, scan_id=2)
    cloud.points_sensor[:1200, :2] = np.abs(cloud.points_sensor[:1200, :2])  # a crowded sector: many parts
    datagrams = encode_scan(cloud, max_datagram_bytes=max_bytes, sectors=8, key=KEY)
    assert max(len(d) for d in datagrams) <= max_bytes
    chunks = [decode_datagram(d, KEY) for d in datagrams]
    want = expected_parts(cloud.points_sensor, 8, max_bytes)
    got = [(c.sector_index, c.part_index, c.part_count, c.points_sensor) for c in chunks]
    assert [g[:3] for g in got] == [w[:3] for w in want]
    assert all(same_bits(g[3], w[3]) for g, w in zip(got, want, strict=True))
    assert all(c.sector_count == 8 and c.scan_id == 2 and c.capture_time_us == 1_500_000 for c in chunks)
    assert all((c.azimuth_start_rad, c.azimuth_end_rad) == span(c.sector_index, 8) for c in chunks)
    assert all(len(d) == 88 + 12 * c.n_points for d, c in zip(datagrams, chunks, strict=True))
    [out] = feed_all(Reassembler(KEY), datagrams)
    assert same_bits(out.points_sensor, grouped(cloud.points_sensor, 8)) and out.coverage == Coverage(8, ())
    # Parts of a sector may arrive in any order: the sector is still put back in scan order.
    [again] = feed_all(Reassembler(KEY), datagrams[::-1])
    assert same_bits(again.points_sensor, out.points_sensor)


def test_an_empty_sector_is_a_datagram_without_points_and_its_loss_is_not_an_empty_sector():
    # Points ahead only (azimuth near 0: sectors 35 and 36 of 72); the 70 others are empty.
    rng = np.random.default_rng(5)
    points = np.column_stack([rng.uniform(1, 3, 200), rng.uniform(-0.05, 0.05, 200), rng.uniform(-1, 1, 200)])
    cloud = Cloud(points.astype(np.float32), 2.0, 9)
    datagrams = encode_scan(cloud, key=KEY)
    chunks = [decode_datagram(d, KEY) for d in datagrams]
    assert len(datagrams) == 72 and [c.sector_index for c in chunks] == list(range(72))
    assert {c.sector_index for c in chunks if c.n_points} == {35, 36}
    assert all(len(d) == HEADER_BYTES + 16 for d, c in zip(datagrams, chunks, strict=True) if c.n_points == 0)
    [whole] = feed_all(Reassembler(KEY), datagrams)
    assert whole.coverage == Coverage(72, ()) and same_bits(whole.points_sensor, grouped(cloud.points_sensor, 72))
    # The empty datagram of sector 10 lost: the points are the same, but sector 10 is not known to be empty.
    r = Reassembler(KEY)
    assert feed_all(r, datagrams[:10] + datagrams[11:]) == []
    [partial] = feed_all(r, encode_scan(Cloud(points[:0].astype(np.float32), 2.1, 10), key=KEY)[:1])
    assert partial.scan_id == 9 and partial.coverage == Coverage(72, (10,))
    assert same_bits(partial.points_sensor, whole.points_sensor)


def test_an_empty_scan_is_one_empty_datagram_per_sector():
    empty = Cloud(np.zeros((0, 3), np.float32), capture_time_s=0.0, scan_id=4)
    datagrams = encode_scan(empty, key=KEY)
    assert len(datagrams) == 72 and all(len(d) == HEADER_BYTES + 16 for d in datagrams)
    [out] = feed_all(Reassembler(KEY), datagrams)
    assert out.points_sensor.shape == (0, 3) and out.points_sensor.dtype == np.float32 and out.scan_id == 4
    assert out.coverage == Coverage(72, ())
    [d] = encode_scan(empty, sectors=1, key=KEY)
    assert d == craft(scan_id=4, time_us=0)
    [one] = Reassembler(KEY).feed(d)
    assert one.points_sensor.shape == (0, 3) and one.coverage == Coverage(1, ())


@pytest.mark.parametrize("sectors", [1, 2, 4096])
def test_any_sector_count_round_trips(sectors):
    cloud = random_cloud(np.random.default_rng(sectors), 2000, scan_id=3)
    datagrams = encode_scan(cloud, sectors=sectors, key=KEY)
    assert len(datagrams) == len(expected_parts(cloud.points_sensor, sectors))
    [out] = feed_all(Reassembler(KEY), datagrams)
    assert same_bits(out.points_sensor, grouped(cloud.points_sensor, sectors))
    assert out.coverage == Coverage(sectors, ())


def test_float64_points_are_sent_as_float32_and_delivered_writable():
    points = np.array([[0.1, 0.2, 0.3]])
    [out] = feed_all(Reassembler(KEY), encode_scan(Cloud(points, 1.0, 1), sectors=1, key=KEY))
    assert out.points_sensor.dtype == np.float32 and np.array_equal(out.points_sensor, points.astype(np.float32))
    out.points_sensor[0, 0] = 5.0  # an ordinary array, not a view of a datagram's bytes
    assert out.points_sensor[0, 0] == 5.0


def test_the_capture_time_travels_in_whole_microseconds():
    for t_s, us in [(0.0, 0), (1.0000004, 1_000_000), (1.0000006, 1_000_001), (12.5, 12_500_000)]:
        [d] = encode_scan(Cloud(np.zeros((0, 3), np.float32), t_s, 1), sectors=1, key=KEY)
        assert struct.unpack_from("<Q", d, 12)[0] == us
        assert Reassembler(KEY).feed(d)[0].capture_time_s == us / 1e6


Z = np.zeros((3, 3), np.float32)


@pytest.mark.parametrize(
    "cloud, max_bytes, sectors",
    [
        (Cloud(np.zeros((3, 2), np.float32), 1.0, 1), MAX_DATAGRAM_BYTES, 72),  # not (N, 3)
        (Cloud(np.zeros((3,), np.float32), 1.0, 1), MAX_DATAGRAM_BYTES, 72),
        (Cloud(Z, -0.5, 1), MAX_DATAGRAM_BYTES, 72),  # before boot
        (Cloud(Z, math.nan, 1), MAX_DATAGRAM_BYTES, 72),
        (Cloud(Z, math.inf, 1), MAX_DATAGRAM_BYTES, 72),
        (Cloud(Z, 2e13, 1), MAX_DATAGRAM_BYTES, 72),  # more microseconds than a u64 holds
        (Cloud(Z, 1.0, 2**32), MAX_DATAGRAM_BYTES, 72),  # not a u32
        (Cloud(Z, 1.0, -1), MAX_DATAGRAM_BYTES, 72),
        (Cloud(Z, 1.0, 1, SensorMount(quaternion_wxyz=(2, 0, 0, 0))), MAX_DATAGRAM_BYTES, 72),
        (Cloud(Z, 1.0, 1, SensorMount(quaternion_wxyz=(0, 0, 0, 0))), MAX_DATAGRAM_BYTES, 72),
        (Cloud(Z, 1.0, 1, SensorMount(translation_m=(math.nan, 0, 0))), MAX_DATAGRAM_BYTES, 72),
        (Cloud(Z, 1.0, 1, SensorMount(translation_m=(math.inf, 0, 0))), MAX_DATAGRAM_BYTES, 72),
        (Cloud(Z, 1.0, 1), 99, 72),  # no room for one point
        (Cloud(Z, 1.0, 1), 65508, 72),  # larger than UDP allows
        (Cloud(Z, 1.0, 1), MAX_DATAGRAM_BYTES, 0),
        (Cloud(Z, 1.0, 1), MAX_DATAGRAM_BYTES, MAX_SECTORS + 1),
        (Cloud(np.ones((65_536, 3), np.float32), 1.0, 1), 100, 72),  # one sector of more than 65,535 parts
    ],
)
def test_encode_refuses_what_cannot_be_sent(cloud, max_bytes, sectors):
    with pytest.raises(ValueError):
        encode_scan(cloud, max_datagram_bytes=max_bytes, sectors=sectors, key=KEY)


def test_encode_accepts_the_limits():
    assert len(encode_scan(Cloud(Z, 0.0, 2**32 - 1), max_datagram_bytes=100, sectors=1, key=KEY)) == 3
    assert max(len(d) for d in encode_scan(Cloud(np.ones((6000, 3), np.float32), 1.0, 0), 65507, key=KEY)) == 65507 - 7
    # 65,535 parts of one point: the most a sector may have.
    assert len(encode_scan(Cloud(np.ones((65_535, 3), np.float32), 1.0, 1), 100, sectors=1, key=KEY)) == 65_535


# ---- the decoder refuses garbage -----------------------------------------------------------------


def test_a_crafted_datagram_decodes_field_by_field():
    pts = np.array([[1.0, -1.0, 0.5], [2.0, -2.0, 0.25]], np.float32)
    c = decode_datagram(craft(points=pts, scan_id=77, time_us=5, sector=3, sectors=4, part=1, parts=2,
                              translation=(0.5, 0.0, -0.25), quaternion=(0.0, 0.0, 0.0, 1.0)), KEY)  # fmt: skip
    assert c is not None
    assert (c.scan_id, c.capture_time_us, c.sector_index, c.sector_count) == (77, 5, 3, 4)
    assert (c.part_index, c.part_count) == (1, 2)
    assert (c.azimuth_start_rad, c.azimuth_end_rad) == span(3, 4) and c.n_points == 2 and c.capture_time_s == 5e-6
    assert same_bits(c.points_sensor, pts)
    assert c.mount == SensorMount((0.5, 0.0, -0.25), (0.0, 0.0, 0.0, 1.0))
    assert decode_datagram(craft(sector=4095, sectors=4096), KEY) is not None  # the largest sector count


ONE = np.ones((2, 3))


@pytest.mark.parametrize(
    "bad",
    [
        pytest.param(craft(magic=b"DTLD"), id="magic"),
        pytest.param(craft(header_len=68), id="header_len-68"),
        pytest.param(craft(header_len=73), id="header_len-73"),
        pytest.param(craft(flags=1), id="flags"),
        pytest.param(craft(reserved=5), id="reserved"),
        pytest.param(craft(points=ONE, n_points=3), id="length-short-of-count"),
        pytest.param(craft(points=ONE, n_points=1), id="length-past-count"),
        pytest.param(craft(points=ONE, mac=bytes(16)), id="mac-zeros"),
        pytest.param(craft(points=ONE, key=bytes(range(1, 33))), id="another-key"),
        pytest.param(craft(points=ONE)[:-1], id="truncated"),
        pytest.param(craft(points=ONE) + b"\0", id="trailing-byte"),
        pytest.param(craft(sector=4, sectors=4), id="sector-index-at-count"),
        pytest.param(craft(sector=9, sectors=4, azimuth=span(9, 4)), id="sector-index-past-count"),
        pytest.param(craft(sectors=0, azimuth=(0.0, 0.0)), id="sector-count-0"),
        pytest.param(craft(sectors=4097), id="sector-count-4097"),
        pytest.param(craft(sectors=65535), id="sector-count-65535"),
        pytest.param(craft(parts=0), id="part-count-0"),
        pytest.param(craft(part=2, parts=2), id="part-index-at-count"),
        pytest.param(craft(part=7, parts=2), id="part-index-past-count"),
        pytest.param(craft(sector=1, sectors=4, azimuth=span(2, 4)), id="span-of-another-sector"),
        pytest.param(craft(sector=1, sectors=4, azimuth=span(1, 8)), id="span-of-another-count"),
        pytest.param(craft(sector=1, sectors=4, azimuth=span(1, 4)[::-1]), id="span-reversed"),
        pytest.param(craft(sector=1, sectors=4, azimuth=(span(1, 4)[0] + 1e-5, 0.0)), id="span-1e-5-off"),
        pytest.param(craft(azimuth=(math.nan, math.nan)), id="span-nan"),
        pytest.param(craft(points=ONE, translation=(math.nan, 0.0, 0.0)), id="mount-nan"),
        pytest.param(craft(points=ONE, translation=(0.0, math.inf, 0.0)), id="mount-inf"),
        pytest.param(craft(points=ONE, quaternion=(1.0, 0.0, math.inf, 0.0)), id="quaternion-inf"),
        pytest.param(craft(points=ONE, quaternion=(math.nan, 0.0, 0.0, 0.0)), id="quaternion-nan"),
        pytest.param(craft(points=ONE, quaternion=(0.0, 0.0, 0.0, 0.0)), id="quaternion-zero"),
        pytest.param(craft(points=ONE, quaternion=(0.5, 0.0, 0.0, 0.0)), id="quaternion-not-unit"),
        pytest.param(craft(points=ONE, quaternion=(1.0011, 0.0, 0.0, 0.0)), id="quaternion-norm-past-1e-3"),
        pytest.param(b"", id="empty"),
        pytest.param(b"DTLC", id="magic-only"),
        pytest.param(b"DTLC\x02" + bytes(66), id="v2-short"),
        pytest.param(b"DTLC\x02" + bytes(67), id="v2-zeros"),
        pytest.param(bytes(71), id="zeros-71"),
        pytest.param(bytes(72), id="zeros-72"),
    ],
)
def test_malformed_datagrams_decode_to_none_and_are_counted(bad):
    """Signed nonsense is malformed; anything whose MAC fails is unauthenticated (or another version)."""
    assert decode_datagram(bad, KEY) is None
    r = Reassembler(KEY)
    assert r.feed(bad, 0.0) == [] and r.expire(10.0) == []
    counted = "malformed" if verify_datagram(bad, KEY) else garbage_counter(bad)
    wrong_key = int(counted == "unauthenticated" and len(bad) >= 88 and bad[68:72] != KEY_ID)
    assert r.stats == ReassemblerStats(datagrams=1, wrong_key=wrong_key, **{counted: 1}) and r.partial_scans == 0


def test_a_quaternion_within_1e_3_of_unit_length_is_accepted():
    assert decode_datagram(craft(quaternion=(1.0009, 0.0, 0.0, 0.0)), KEY) is not None
    assert decode_datagram(craft(quaternion=(0.0, 0.0, 0.9991, 0.0)), KEY) is not None


@pytest.mark.parametrize(
    "old",
    [
        pytest.param(craft_v1(np.ones((5, 3))), id="version-1-datagram"),
        pytest.param(craft_v1(np.zeros((0, 3))), id="version-1-empty-scan"),
        pytest.param(craft(version=1), id="version-1-byte"),
        pytest.param(craft(version=0), id="version-0"),
        pytest.param(craft(version=2), id="version-2-byte"),
        pytest.param(craft_v2(np.ones((5, 3))), id="version-2-datagram"),
        pytest.param(craft(version=4), id="version-4"),
        pytest.param(b"DTLC\xff", id="version-255-bare"),
    ],
)
def test_another_version_of_the_stream_is_refused_and_counted_as_wrong_version(old):
    assert decode_datagram(old, KEY) is None
    assert stream_version(old) == old[4] != VERSION
    r = Reassembler(KEY)
    assert r.feed(old, 0.0) == [] and r.expire(10.0) == []
    assert r.stats == ReassemblerStats(datagrams=1, wrong_version=1) and r.partial_scans == 0


def test_a_version_1_sender_delivers_nothing_however_long_it_sends():
    r = Reassembler(KEY)
    rng = np.random.default_rng(11)
    for sid in range(50):
        assert r.feed(craft_v1(rng.normal(size=(100, 3)), scan_id=sid), sid * 0.1) == []
    assert r.expire(100.0) == []
    assert r.stats == ReassemblerStats(datagrams=50, wrong_version=50)


def test_stream_version_reads_only_this_streams_magic():
    assert stream_version(craft()) == 3 and stream_version(craft_v1(np.ones((1, 3)))) == 1
    for data in [b"", b"DTLC", b"DTLD\x01", b"XXXX\x02" + bytes(70), None, "DTLC\x01", 7, bytearray(b"DTLC")]:
        assert stream_version(data) is None
    assert stream_version(bytearray(b"DTLC\x01")) == 1 and stream_version(memoryview(b"DTLC\x02")) == 2


@pytest.mark.parametrize("not_bytes", [None, "DTLC", 12, 3.5, [1, 2, 3], object()])
def test_things_that_are_not_bytes_are_unauthenticated(not_bytes):
    assert decode_datagram(not_bytes, KEY) is None
    r = Reassembler(KEY)
    assert r.feed(not_bytes) == [] and r.stats == ReassemblerStats(datagrams=1, unauthenticated=1)


def test_bytearray_and_memoryview_are_accepted():
    d = craft(points=np.ones((3, 3)))
    a, b, c = (decode_datagram(x, KEY) for x in (bytearray(d), memoryview(d), d))
    assert a == b == c is not None


# ---- garbage fuzz --------------------------------------------------------------------------------


def garbage_counter(data: bytes) -> str:
    """The counter a datagram whose MAC fails goes to: another version of this stream, or unauthenticated."""
    return "wrong_version" if len(data) >= 5 and data[:4] == b"DTLC" and data[4] != VERSION else "unauthenticated"


def garbage_stats(data: bytes) -> ReassemblerStats:
    """The stats after feeding one unsigned datagram (wrong_key: it carries another key's id)."""
    counted = garbage_counter(data)
    wrong_key = int(counted == "unauthenticated" and len(data) >= 88 and bytes(data[68:72]) != KEY_ID)
    return ReassemblerStats(datagrams=1, wrong_key=wrong_key, **{counted: 1})


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=2000) | st.binary(max_size=200).map(lambda b: b"DTLC" + b))
def test_random_bytes_never_raise_and_are_refused(data):
    assert decode_datagram(data, KEY) is None
    r = Reassembler(KEY)
    assert r.feed(data, 0.0) == [] and r.expire(1.0) == [] and r.partial_scans == 0
    assert r.stats == garbage_stats(data)


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(min_size=0, max_size=1500))
def test_random_bytes_behind_a_valid_magic_version_and_header_length_are_unauthenticated(tail):
    data = b"DTLC\x03\x48" + tail
    assert decode_datagram(data, KEY) is None
    r = Reassembler(KEY)
    assert r.feed(data) == [] and r.stats == garbage_stats(data)


VALID_CLOUD = random_cloud(np.random.default_rng(3), 250, scan_id=5)
VALID = encode_scan(VALID_CLOUD, sectors=4, key=KEY)  # 4 sectors of ~62 points: one datagram each


@settings(max_examples=400)
@given(
    which=st.integers(0, len(VALID) - 1),
    flips=st.lists(st.tuples(st.integers(0, 1471), st.integers(1, 255)), min_size=1, max_size=8),
)
def test_bit_flipped_datagrams_are_refused(which, flips):
    data = bytearray(VALID[which])
    for position, xor in flips:
        data[position % len(data)] ^= xor
    if bytes(data) == VALID[which]:  # the flips cancelled out
        return
    assert decode_datagram(bytes(data), KEY) is None
    r = Reassembler(KEY)
    assert r.feed(bytes(data)) == []
    assert r.stats == garbage_stats(bytes(data))


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_corrupted_copies_in_a_stream_never_move_a_point(seed):
    """Each datagram of a scan arrives with corrupted copies of it around it (bits flipped, cut, extended):
    the scan is delivered whole with exactly the sender's points, and every copy is counted refused."""
    rng = random.Random(seed)
    stream, bad = [], 0
    for d in VALID:
        for _ in range(rng.randint(0, 3)):
            m = bytearray(d)
            kind = rng.choice(["flip", "cut", "extend"])
            if kind == "flip":
                for _ in range(rng.randint(1, 6)):
                    m[rng.randrange(len(m))] ^= rng.randint(1, 255)
            elif kind == "cut":
                m = m[: rng.randrange(len(m))]
            else:
                m += bytes(rng.randint(0, 255) for _ in range(rng.randint(1, 24)))
            if bytes(m) != d:
                stream.append(bytes(m))
                bad += 1
        stream.append(d)
    rng.shuffle(stream)
    r = Reassembler(KEY)
    [out] = feed_all(r, stream)
    assert same_bits(out.points_sensor, grouped(VALID_CLOUD.points_sensor, 4)) and out.coverage == Coverage(4, ())
    s = r.stats
    assert s.datagrams == len(stream) and s.unauthenticated + s.wrong_version == bad and s.scans_completed == 1


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.fixed_dictionaries(
            {
                "scan_id": st.integers(0, 2**32 - 1) | st.integers(0, 6),
                "time_us": st.integers(0, 2**64 - 1) | st.just(1_000_000),
                "sector": st.integers(0, 4),
                "sectors": st.integers(1, 4) | st.integers(1, 4096),
                "part": st.integers(0, 3),
                "parts": st.integers(1, 3) | st.integers(1, 65535),
                "n_points": st.integers(0, 4),
                "quaternion": st.sampled_from([(1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)]),
                "now_s": st.none() | st.floats(0.0, 1.0),
            }
        ),
        max_size=60,
    )
)
def test_well_checksummed_nonsense_never_raises_and_memory_stays_bounded(headers):
    """Datagrams with a correct CRC but arbitrary (often contradictory) fields: nothing raises, every
    delivered scan is consistent with what its datagrams said, and the reassembler holds at most its
    bounded number of partial scans and points."""
    r = Reassembler(KEY, max_partial_scans=4, max_points_per_scan=10, finished_memory=16)
    counts = {h["sectors"] for h in headers}
    for h in headers:
        points = np.full((h.pop("n_points"), 3), 0.5, np.float32)
        now_s = h.pop("now_s")
        sector = min(h.pop("sector"), h["sectors"] - 1)
        part = min(h.pop("part"), h["parts"] - 1)
        data = craft(points=points, sector=sector, part=part, **h)
        for cloud in r.feed(data, now_s):
            assert cloud.points_sensor.shape[1] == 3 and cloud.points_sensor.dtype == np.float32
            assert len(cloud.points_sensor) <= 10 and np.all(cloud.points_sensor == 0.5)
            assert cloud.coverage is not None and cloud.coverage.sector_count in counts
        assert r.partial_scans <= 4 and len(r._finished) <= 16
    s = r.stats
    assert s.datagrams == len(headers) and s.wrong_version == 0
    assert s.malformed + s.duplicates + s.late + s.scans_out_of_order <= s.datagrams


# ---- reassembly rules ----------------------------------------------------------------------------


SECTORS = 8
PART_BYTES = 88 + 12 * 10  # 10 points a part: a sector of ~50 points is 5 parts


def scan(sid: int, n_points: int = 400, max_bytes: int = MAX_DATAGRAM_BYTES):
    """A scan of random points (every one of its 8 sectors holds some) and its datagrams."""
    cloud = random_cloud(np.random.default_rng(1000 + sid % 1000), n_points, sid, 0.1 * (sid % 1000))
    return cloud, encode_scan(cloud, max_datagram_bytes=max_bytes, sectors=SECTORS, key=KEY)


def keys(datagrams) -> list[tuple[int, int]]:
    return [(c.sector_index, c.part_index) for c in decoded(datagrams)]


def points_of(datagrams, chosen) -> np.ndarray:
    """The points of the chosen (sector, part)s of a scan, grouped by sector, parts in order."""
    chunks = {(c.sector_index, c.part_index): c for c in decoded(datagrams)}
    return np.concatenate([chunks[k].points_sensor for k in sorted(chosen)] + [np.zeros((0, 3), np.float32)])


def test_a_scan_is_delivered_whole_the_moment_its_last_part_arrives():
    cloud, d = scan(1, max_bytes=PART_BYTES)
    assert len(d) > 3 * SECTORS  # several parts a sector
    order = np.random.default_rng(0).permutation(len(d))
    r = Reassembler(KEY)
    for i in order[:-1]:
        assert r.feed(d[i], 0.0) == []
    assert r.partial_scans == 1 and r.next_deadline_s() == pytest.approx(0.05)
    [out] = r.feed(d[order[-1]], 0.0)
    assert out.coverage == Coverage(SECTORS, ()) and same_bits(out.points_sensor, grouped(cloud.points_sensor, SECTORS))
    assert (out.scan_id, out.capture_time_s, out.mount) == (1, 0.1, MOUNT_F32)
    assert r.stats == ReassemblerStats(datagrams=len(d), scans_completed=1)
    assert r.partial_scans == 0 and r.next_deadline_s() is None and r.last_delivered_scan_id == 1


def test_a_newer_scan_delivers_the_older_one_with_what_arrived():
    cloud, d = scan(1, max_bytes=PART_BYTES)
    k = keys(d)
    # Sectors 2 and 5 lost entirely, one part of sector 3 lost.
    lost = {i for i, (s, p) in enumerate(k) if s in (2, 5) or (s, p) == (3, 1)}
    arrived = [x for i, x in enumerate(d) if i not in lost]
    r = Reassembler(KEY)
    assert feed_all(r, arrived) == []
    _, d2 = scan(2, max_bytes=PART_BYTES)
    [out] = r.feed(d2[0])
    assert out.scan_id == 1 and out.coverage == Coverage(SECTORS, (2, 3, 5)) and not out.coverage.complete
    assert same_bits(out.points_sensor, points_of(d, [k[i] for i in range(len(d)) if i not in lost]))
    # What arrived is the sender's points of the whole sectors, plus the parts of sector 3 that came.
    third = by_sector(cloud.points_sensor, SECTORS)[3]
    expected = np.concatenate([grouped(cloud.points_sensor, SECTORS, [0, 1]), third[:10], third[20:],
                               grouped(cloud.points_sensor, SECTORS, [4, 6, 7])])  # fmt: skip
    assert same_bits(out.points_sensor, expected)
    s = r.stats
    assert (s.scans_partial, s.sectors_missing, s.scans_completed, s.scans_dropped) == (1, 3, 0, 0)
    [whole] = feed_all(r, d2[1:])
    assert whole.scan_id == 2 and whole.coverage.complete and r.stats.scans_completed == 1


def test_a_scan_with_no_datagram_for_settle_s_is_delivered_with_what_arrived():
    cloud, d = scan(1)
    r = Reassembler(KEY, settle_s=0.25)  # times in binary fractions: the boundary is exact
    assert r.next_deadline_s() is None
    assert r.feed(d[0], 10.0) == [] and r.feed(d[1], 10.0625) == [] and r.feed(d[2], 10.125) == []
    assert r.next_deadline_s() == 10.375
    assert r.expire(10.3749) == []
    [out] = r.expire(10.375)
    assert out.scan_id == 1 and out.coverage == Coverage(SECTORS, tuple(range(3, SECTORS)))
    assert same_bits(out.points_sensor, grouped(cloud.points_sensor, SECTORS, [0, 1, 2]))
    assert r.partial_scans == 0 and r.next_deadline_s() is None and r.expire(11.0) == []
    assert r.stats == ReassemblerStats(datagrams=3, scans_partial=1, sectors_missing=SECTORS - 3)


def test_the_settle_time_is_a_quiet_time_every_datagram_restarts_it():
    cloud, d = scan(1)
    r = Reassembler(KEY, settle_s=0.25)
    for i in range(7):  # a datagram every 0.1875 s: 1.3 s in all, never 0.25 s quiet
        t = 0.1875 * i
        assert r.feed(d[i], t) == [] and r.expire(t + 0.2499) == []
        assert r.next_deadline_s() == t + 0.25
    [out] = r.feed(d[7], 0.1875 * 7)  # the last one: whole, though its first came 1.3 s ago
    assert out.coverage.complete and r.stats.scans_partial == 0
    # A receiver that was busy reads the whole burst late, all at once: still whole.
    _, d2 = scan(2)
    [late_burst] = feed_all(r, d2, now_s=5.0)
    assert late_burst.scan_id == 2 and late_burst.coverage.complete


def test_a_duplicate_does_not_postpone_the_settle():
    _, d = scan(1)
    r = Reassembler(KEY, settle_s=0.25)
    r.feed(d[0], 0.0)
    assert r.feed(d[0], 0.1875) == [] and r.next_deadline_s() == 0.25
    [out] = r.expire(0.25)
    assert out.coverage.missing == tuple(range(1, SECTORS)) and r.stats.duplicates == 1


def test_feed_takes_its_datagram_before_it_settles_what_went_quiet():
    """A receiver busy for longer than settle_s reads the rest of a burst late, all at once: the scan is
    not cut at the first of those datagrams (it takes it, then settles what stayed quiet)."""
    cloud, d = scan(1)
    r = Reassembler(KEY, settle_s=0.02)
    feed_all(r, d[:4], now_s=0.0)
    assert r.feed(d[4], 0.030) == [] and r.partial_scans == 1  # read 30 ms later: still part of its scan
    assert r.expire(0.049) == []  # quiet for 19 ms only
    [out] = r.expire(0.051)
    assert out.coverage.missing == (5, 6, 7)
    assert same_bits(out.points_sensor, grouped(cloud.points_sensor, SECTORS, [0, 1, 2, 3, 4]))
    assert r.stats.late == 0 and r.partial_scans == 0
    # A datagram of a newer scan, read after the older one settled: both come out of one feed, in order.
    _, d2 = scan(2)
    _, d3 = scan(3)
    feed_all(r, d2[:2], now_s=1.0)
    out = r.feed(d3[0], 1.5)
    assert [c.scan_id for c in out] == [2] and r.partial_scans == 1
    out = feed_all(r, d3[1:], now_s=1.5)
    assert [c.scan_id for c in out] == [3] and out[0].coverage.complete


def test_without_a_clock_only_a_newer_scan_settles_a_scan():
    _, d = scan(1)
    r = Reassembler(KEY, settle_s=0.02)
    feed_all(r, d[:3])
    assert r.next_deadline_s() is None and r.expire(1e9) == [] and r.partial_scans == 1
    [out] = r.feed(scan(2)[1][0])
    assert out.scan_id == 1 and out.coverage.missing == tuple(range(3, SECTORS))


def test_late_datagrams_after_a_partial_delivery_are_counted_and_never_delivered():
    _, d = scan(1)
    _, d2 = scan(2)
    r = Reassembler(KEY)
    feed_all(r, d[:5])
    [partial] = r.feed(d2[0])
    assert partial.coverage.missing == (5, 6, 7)
    assert feed_all(r, d[5:] + d[:2]) == []  # the rest, and copies of what came: all late
    assert r.stats.late == 5 and r.stats.duplicates == 0
    [whole] = feed_all(r, d2[1:])
    assert whole.scan_id == 2 and r.stats.scans_partial == 1 and r.stats.scans_completed == 1


def test_duplicates_are_counted_and_never_delivered_twice():
    _, d = scan(1)
    r = Reassembler(KEY)
    out = feed_all(r, [d[0], d[0], *d[1:], d[2], d[-1]])
    assert [c.scan_id for c in out] == [1]
    assert r.stats.duplicates == 3 and r.stats.late == 0 and r.stats.scans_completed == 1
    assert feed_all(r, d) == [] and r.stats.duplicates == 3 + len(d)  # the whole scan again: copies


def test_parts_out_of_order_are_put_back_in_scan_order():
    cloud, d = scan(8, n_points=1000, max_bytes=PART_BYTES)
    for seed in range(3):
        shuffled = [d[i] for i in np.random.default_rng(seed).permutation(len(d))]
        [out] = feed_all(Reassembler(KEY), shuffled)
        assert same_bits(out.points_sensor, grouped(cloud.points_sensor, SECTORS))


def test_a_scan_older_than_the_last_delivered_is_dropped_once():
    r = Reassembler(KEY)
    assert [c.scan_id for c in feed_all(r, scan(5)[1])] == [5]
    assert feed_all(r, scan(3)[1]) == []
    s = r.stats
    assert s.scans_out_of_order == 1 and s.late == SECTORS - 1 and s.scans_completed == 1  # 8 datagrams, one scan
    assert [c.scan_id for c in feed_all(r, scan(6)[1])] == [6] and r.stats.scans_out_of_order == 1


def test_a_scan_that_began_after_a_newer_one_may_still_complete_first():
    # Reordering across scans: scan 2 began, then scan 1 did. Neither settles the other (1 is older).
    (_, a), (_, b) = scan(1), scan(2)
    r = Reassembler(KEY)
    assert [c.scan_id for c in feed_all(r, [b[0], a[0], *a[1:]])] == [1]
    assert r.partial_scans == 1 and r.stats.scans_completed == 1
    [out] = feed_all(r, b[1:])
    assert out.scan_id == 2 and out.coverage.complete
    # The other way round: the newer one completes first, the older one is given up.
    (_, c), (_, e) = scan(3), scan(4)
    out = feed_all(r, [e[0], c[0], *e[1:]])
    assert [x.scan_id for x in out] == [4] and r.stats.scans_dropped == 1
    assert feed_all(r, c[1:]) == [] and r.stats.late == SECTORS - 1


def test_partial_scans_are_bounded():
    # Only scans older than all held ones pile up (a newer one settles them); the buffer holds 2.
    r = Reassembler(KEY, max_partial_scans=2)
    assert feed_all(r, [scan(10)[1][0], scan(9)[1][0]]) == [] and r.partial_scans == 2
    assert r.feed(scan(8)[1][0]) == []  # full of newer ones: this older one is given up
    assert r.partial_scans == 2 and r.stats.scans_dropped == 1
    assert feed_all(r, scan(8)[1][1:]) == [] and r.stats.late == SECTORS - 1
    [out] = r.feed(scan(11)[1][0])  # newer than all: the newest held (10) is delivered, 9 dropped
    assert out.scan_id == 10 and r.stats.scans_dropped == 2 and r.partial_scans == 1
    # Whatever the order, never more than max_partial_scans held.
    r = Reassembler(KEY, max_partial_scans=4)
    for sid in np.random.default_rng(1).permutation(200):
        r.feed(scan(int(sid) + 1)[1][0])
        assert r.partial_scans <= 4


def test_a_scan_may_not_hold_more_than_max_points_per_scan():
    cloud, d = scan(1, n_points=400)
    r = Reassembler(KEY, max_points_per_scan=200)
    assert feed_all(r, d) == []
    held, refused = 0, []
    for c in decoded(d):  # sectors of ~50 points: those that would take it past 200 are refused
        if held + c.n_points <= 200:
            held += c.n_points
        else:
            refused.append(c.sector_index)
    assert len(refused) >= 3 and r.stats.malformed == len(refused) and r.partial_scans == 1
    [out] = r.feed(scan(2)[1][0])
    assert len(out.points_sensor) == held <= 200 and out.coverage.missing == tuple(refused)
    kept = [s for s in range(SECTORS) if s not in refused]
    assert same_bits(out.points_sensor, grouped(cloud.points_sensor, SECTORS, kept))


def test_a_datagram_with_more_points_than_a_scan_may_hold_holds_nothing():
    r = Reassembler(KEY, max_points_per_scan=10, settle_s=0.25)
    assert r.feed(craft(points=np.ones((2, 3)), scan_id=1, sectors=2), 0.0) == []
    big = craft(points=np.ones((11, 3)), scan_id=2, time_us=3)
    assert r.feed(big, 0.125) == [] and r.stats.malformed == 1
    assert r.partial_scans == 1 and r.next_deadline_s() == 0.25  # it began no scan, settled none
    [out] = r.expire(0.25)
    assert out.scan_id == 1 and out.coverage == Coverage(2, (1,)) and r.expire(10.0) == [] and r.partial_scans == 0
    assert r.stats.scans_partial == 1
    assert Reassembler(KEY, max_points_per_scan=0).feed(craft(), 0.0)[0].coverage.complete  # no points: fine


def test_datagrams_that_contradict_their_scan_are_malformed():
    a = np.ones((2, 3), np.float32)
    first = craft(points=a, scan_id=1, sector=0, sectors=2, parts=2)
    r = Reassembler(KEY)
    assert r.feed(first) == []
    contradicting = [
        craft(points=a, scan_id=1, sector=1, sectors=2, time_us=7),  # another capture time
        craft(points=a, scan_id=1, sector=1, sectors=2, quaternion=(0.0, 1.0, 0.0, 0.0)),  # another mount
        craft(points=a, scan_id=1, sector=1, sectors=2, translation=(0.1, 0.0, 0.0)),
        craft(points=a, scan_id=1, sector=1, sectors=3),  # another sector count
        craft(points=a, scan_id=1, sector=0, sectors=2, part=1, parts=3),  # sector 0 was 2 parts
    ]
    for d in contradicting:
        assert r.feed(d) == []
    assert r.stats.malformed == len(contradicting) and r.stats.scans_completed == 0
    assert r.feed(craft(points=2 * a, scan_id=1, sector=1, sectors=2)) == []
    [out] = r.feed(craft(points=3 * a, scan_id=1, sector=0, sectors=2, part=1, parts=2))
    assert np.array_equal(out.points_sensor, np.vstack([a, 3 * a, 2 * a])) and out.coverage == Coverage(2, ())
    assert r.stats == ReassemblerStats(datagrams=8, malformed=5, scans_completed=1)


def stamped(sid: int, t_s: float) -> list[bytes]:
    """scan(sid)'s datagrams, captured at t_s."""
    cloud = scan(sid)[0]
    return encode_scan(Cloud(cloud.points_sensor, t_s, sid, cloud.mount), sectors=SECTORS, key=KEY)


def test_a_restarted_sender_is_followed():
    r = Reassembler(KEY, resync_gap=64)
    assert [c.scan_id for c in feed_all(r, stamped(5000, 500.0))] == [5000]
    r.feed(stamped(5001, 500.1)[0])  # a partial scan held when the sender restarts
    # 5001 back is no reordering: a restart. The partial 5001, captured before scan 0, is superseded by it.
    assert [c.scan_id for c in feed_all(r, stamped(0, 501.0))] == [0]
    assert [c.scan_id for c in feed_all(r, stamped(1, 501.1))] == [1]
    s = r.stats
    assert s.resyncs == 1 and s.scans_out_of_order == 0 and s.scans_dropped == 1 and s.scans_completed == 3
    assert r.partial_scans == 0


def test_a_backwards_jump_of_resync_gap_is_reordering_and_one_more_is_a_restart():
    r = Reassembler(KEY, resync_gap=64)
    feed_all(r, scan(1000)[1])
    assert feed_all(r, scan(1000 - 64)[1]) == [] and r.stats.scans_out_of_order == 1 and r.stats.resyncs == 0
    assert [c.scan_id for c in feed_all(r, scan(1000 - 65)[1])] == [935] and r.stats.resyncs == 1


def test_scan_ids_wrap_around_at_2_to_the_32():
    r = Reassembler(KEY)
    ids = [2**32 - 2, 2**32 - 1, 0, 1]
    assert [c.scan_id for sid in ids for c in feed_all(r, scan(sid)[1])] == ids
    # 0 is newer than 2^32 - 1: it settles a partial 2^32 - 1, and 2^32 - 1 after 1 is out of order.
    r = Reassembler(KEY)
    feed_all(r, scan(2**32 - 1)[1][:3])
    [out] = r.feed(scan(0)[1][0])
    assert out.scan_id == 2**32 - 1 and out.coverage.missing == tuple(range(3, SECTORS))
    feed_all(r, scan(0)[1][1:] + scan(1)[1])
    assert feed_all(r, scan(2**32 - 3)[1]) == []
    s = r.stats
    assert s.resyncs == 0 and s.scans_out_of_order == 1 and s.scans_completed == 2 and s.scans_partial == 1


@pytest.mark.parametrize(
    "kwargs",
    [
        {"max_partial_scans": 0},
        {"max_points_per_scan": -1},
        {"resync_gap": 0},
        {"finished_memory": 0},
        {"settle_s": 0.0},
        {"settle_s": -0.02},
        {"settle_s": math.nan},
        {"settle_s": math.inf},
    ],
)
def test_the_reassembler_refuses_bad_settings(kwargs):
    with pytest.raises(ValueError):
        Reassembler(KEY, **kwargs)


def test_a_simulated_scan_crosses_the_wire_grouped_by_sector():
    world = World.from_mission(parse_mission(mission_text("[{kind: box, center: [2, 0, -1], size: [1, 1, 2]}]")))
    mount = SensorMount(translation_m=(0.05, 0.0, -0.1), quaternion_wxyz=(1.0, 0.0, 0.0, 0.0))
    cloud = LidarSimulator(world, mount=mount).scan([0, 0, -1.0], euler_to_quat_wxyz(0.1, -0.2, 0.3), 12.5, 77)
    datagrams = encode_scan(cloud, key=KEY)
    [out] = feed_all(Reassembler(KEY), datagrams)
    assert len(cloud.points_sensor) > 1000 and same_bits(out.points_sensor, grouped(cloud.points_sensor, 72))
    assert (out.capture_time_s, out.scan_id, out.coverage) == (12.5, 77, Coverage(72, ()))
    assert np.allclose(out.mount.translation_m, mount.translation_m) and out.mount.quaternion_wxyz == (1, 0, 0, 0)
    # At 10 % loss the scan still comes, without the sectors whose datagrams were lost.
    rng = np.random.default_rng(0)
    kept = [d for d in datagrams if rng.random() >= 0.1]
    r = Reassembler(KEY)
    assert feed_all(r, kept) == []
    [partial] = r.feed(encode_scan(Cloud(cloud.points_sensor[:0], 12.6, 78), key=KEY)[0])
    lost_sectors = sorted({s for s, _p in set(keys(datagrams)) - set(keys(kept))})
    assert partial.coverage.missing == tuple(lost_sectors) and lost_sectors
    assert same_bits(partial.points_sensor, points_of(datagrams, keys(kept)))


# ---- loss, duplication and reordering: properties ------------------------------------------------


def lossy_stream(rng: random.Random, n_scans: int, sectors: int, max_bytes: int, loss: float, dup: float, window: int):
    """Scans (some empty, some crowded) through a link that loses, duplicates and reorders datagrams (each
    moves up to `window` places). Returns the sent datagrams by scan id (decoded) and the arrivals
    [(scan_id, key, datagram)]."""
    sent: dict[int, dict[tuple[int, int], object]] = {}
    stream = []
    for sid in range(1, n_scans + 1):
        n = rng.choice([0, rng.randint(1, 30), rng.randint(30, 600)])
        cloud = random_cloud(np.random.default_rng(rng.getrandbits(32)), n, sid, t_s=0.1 * sid)
        if n and rng.random() < 0.3:
            cloud.points_sensor[rng.randrange(n)] = [math.nan, 1.0, 0.0]
        chunks = {}
        for d in encode_scan(cloud, max_datagram_bytes=max_bytes, sectors=sectors, key=KEY):
            c = decode_datagram(d, KEY)
            chunks[(c.sector_index, c.part_index)] = c
            stream.append((sid, (c.sector_index, c.part_index), d))
        sent[sid] = chunks
    survived = [x for x in stream if rng.random() >= loss]
    copies = [x for x in survived for _ in range(2 if rng.random() < dup else 1)]
    jitter = [i + rng.uniform(0, window) for i in range(len(copies))]
    arriving = [copies[i] for i in sorted(range(len(copies)), key=lambda i: jitter[i])]
    return sent, arriving, len(copies) - len(survived)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    sectors=st.sampled_from([1, 3, 8, 72]),
    max_bytes=st.sampled_from([100 + 12 * 4, 300, MAX_DATAGRAM_BYTES]),
    loss=st.sampled_from([0.0, 0.05, 0.3, 0.9]),
    dup=st.sampled_from([0.0, 0.1, 0.5]),
    window=st.sampled_from([0, 3, 40]),
    clock=st.booleans(),
)
def test_loss_duplication_and_reordering_deliver_exactly_what_arrived(
    seed, sectors, max_bytes, loss, dup, window, clock
):
    """Whatever the link does: nothing raises; scans come out in order, each once; a delivered scan's
    points are exactly the sender's points of the parts that arrived before it was delivered, grouped by
    sector in scan order (the whole sectors and the arrived parts of the others), and its coverage names
    exactly the sectors that did not arrive whole; the counters add up."""
    rng = random.Random(seed)
    sent, arriving, extra_copies = lossy_stream(rng, 10, sectors, max_bytes, loss, dup, window)
    r = Reassembler(KEY, settle_s=0.02)
    fed: dict[int, set] = {}  # the distinct parts of each scan fed so far
    delivered: list[Cloud] = []
    expected_missing = 0

    def check(cloud: Cloud, taken: set) -> None:
        nonlocal expected_missing
        chunks = sent[cloud.scan_id]
        points = [chunks[k].points_sensor for k in sorted(taken)] + [np.zeros((0, 3), np.float32)]
        assert same_bits(cloud.points_sensor, np.concatenate(points))
        whole = {s for s in range(sectors) if all((s, p) in taken for p in range(chunks[(s, 0)].part_count))}
        assert cloud.coverage == Coverage(sectors, tuple(s for s in range(sectors) if s not in whole))
        assert cloud.capture_time_s == chunks[(0, 0)].capture_time_s and cloud.mount == MOUNT_F32
        expected_missing += sectors - len(whole)
        delivered.append(cloud)

    now_s = 0.0
    for sid, key, d in arriving:
        now_s += rng.choice([0.0001, 0.0001, 0.001, 0.03]) if clock else 0.0
        out = r.feed(d, now_s if clock else None)
        before = set(fed.get(sid, set()))
        fed.setdefault(sid, set()).add(key)
        for cloud in out:
            taken = set(fed[cloud.scan_id])
            if cloud.scan_id == sid and not cloud.coverage.complete:
                taken = before  # settled by the clock before this datagram was taken: it came late
            check(cloud, taken)
        if clock and rng.random() < 0.05:
            for cloud in r.expire(now_s):
                check(cloud, set(fed[cloud.scan_id]))
        assert r.partial_scans <= r.max_partial_scans
    ids = [c.scan_id for c in delivered]
    assert ids == sorted(set(ids))  # in order, each once
    s = r.stats
    assert s.datagrams == len(arriving) and s.malformed == s.wrong_version == 0 and s.resyncs == 0
    assert s.scans_completed == sum(c.coverage.complete for c in delivered)
    assert s.scans_partial == sum(not c.coverage.complete for c in delivered)
    assert s.sectors_missing == expected_missing
    # Each scan that had a datagram arrive is accounted for exactly once.
    assert s.scans_delivered + s.scans_dropped + s.scans_out_of_order + r.partial_scans == len(fed)
    assert s.duplicates + s.late >= extra_copies  # every second copy is counted, none is delivered twice
    if loss == 0.0 and window == 0 and not clock:  # a perfect link: every scan whole, the last one too
        assert ids == list(range(1, 11)) and s.scans_partial == 0


@pytest.mark.parametrize("seed", range(3))
def test_in_order_datagrams_lose_only_the_sectors_that_were_lost(seed):
    """Datagrams in order, 20 % lost, no clock: every scan that had a datagram arrive is delivered (the
    next scan settles it), none is dropped, and its missing sectors are exactly those that lost a part."""
    rng = random.Random(seed)
    sent, arriving, _ = lossy_stream(rng, 40, 72, MAX_DATAGRAM_BYTES, 0.2, 0.0, 0)
    r = Reassembler(KEY)
    delivered = feed_all(r, [d for _, _, d in arriving] + encode_scan(Cloud(Z, 100.0, 41), key=KEY))
    arrived_ids = sorted({sid for sid, _, _ in arriving})
    assert [c.scan_id for c in delivered] == [*arrived_ids, 41] and delivered[-1].coverage.complete
    for c in delivered[:-1]:
        got = {k for sid, k, _ in arriving if sid == c.scan_id}
        lost = {s for s, _p in set(sent[c.scan_id]) - got}
        assert c.coverage.missing == tuple(sorted(lost))
    s = r.stats
    assert s.scans_dropped == s.scans_out_of_order == s.late == s.duplicates == 0
    # 72 sectors of a datagram each at 20 % loss: nearly every scan is partial, yet holds most sectors.
    assert s.scans_partial >= 30 and s.sectors_missing < 0.5 * 72 * s.scans_partial


def test_a_span_a_few_float32_steps_off_is_accepted():
    """A sender that computes -pi + 2 pi i / n in another order rounds a sector's edge differently: up to
    2e-6 rad (about eight float32 steps at pi) is the same span."""
    start, end = span(1, 4)
    off = float(np.nextafter(np.float32(start), np.float32(0)))
    chunk = decode_datagram(craft(sector=1, sectors=4, azimuth=(off, end)), KEY)
    assert chunk is not None and chunk.sector_index == 1


def test_empty_parts_cannot_pile_up_in_a_scan():
    """Only a whole empty sector is a datagram without points (part_count 1): a forged stream of empty
    parts of 65,535-part sectors is refused, and a scan takes at most max_datagrams_per_scan datagrams."""
    assert decode_datagram(craft(sector=0, sectors=1, part=0, parts=1), KEY) is not None  # the empty sector
    assert decode_datagram(craft(sector=0, sectors=1, part=3, parts=65535), KEY) is None
    r = Reassembler(KEY, max_datagrams_per_scan=10)
    one = np.ones((1, 3), np.float32)
    for part in range(50):
        r.feed(craft(points=one, sector=0, sectors=1, part=part, parts=65535), 0.0)
    assert r.stats.malformed == 40 and r.partial_scans == 1
    [out] = r.expire(1.0)
    assert len(out.points_sensor) == 10 and out.coverage.missing == (0,)
