"""Only the real sensor is believed (docs/cloud-stream.md, version 3): every datagram carries a MAC under the
stream's key and is verified before anything else of it is read; the first authentic sender's address is
pinned; capture times are checked against the vehicle's clock both ways; a scan-id jump never drops the scan
in progress. The red team's attack (forged single-datagram scans, random ids, capture times in the future,
interleaved with the real stream) delivers nothing, and the real stream is delivered whole. No bytes make the
reassembler raise, grow without bound, or take long."""

from __future__ import annotations

import asyncio
import random
import socket
import time
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flight.cloud_rx import CloudReceiver
from flight.cloud_wire import MAC_BYTES, Reassembler, ReassemblerStats, encode_scan, verify_datagram
from perception.cloud import Cloud
from tests.sitl_support.harness import free_udp_port

KEY = bytes(range(7, 39))
OTHER_KEY = bytes(range(40, 72))
SECTORS = 8


def real_scan(sid: int, t_s: float, n: int = 400) -> list[bytes]:
    rng = np.random.default_rng(sid)
    points = rng.uniform(-4, 4, size=(n, 3)).astype(np.float32)
    return encode_scan(Cloud(points, t_s, sid), sectors=SECTORS, key=KEY)


def forged_scan(rng: random.Random, key: bytes | None) -> bytes:
    """The red team's datagram: one whole single-sector scan, a random id, a capture time far in the future
    (an empty cloud: 'nothing there'), signed with a key that is not the stream's (or unsigned)."""
    cloud = Cloud(np.zeros((0, 3), np.float32), rng.uniform(1e3, 1e6), rng.randrange(2**32))
    [d] = encode_scan(cloud, sectors=1, key=key)
    return d


def test_the_key_is_required_and_an_opt_out_is_explicit():
    with pytest.raises(TypeError):
        Reassembler()  # type: ignore[call-arg]
    with pytest.raises(ValueError, match="insecure=True"):
        Reassembler(None)
    with pytest.raises(ValueError):
        Reassembler(b"short")
    with pytest.raises(ValueError):
        Reassembler(bytes(32))  # all zeros
    with pytest.raises(ValueError):
        Reassembler(KEY, insecure=True)
    with pytest.raises(TypeError):
        encode_scan(Cloud(np.zeros((0, 3), np.float32), 1.0, 1))  # type: ignore[call-arg]
    with pytest.raises(ValueError):
        encode_scan(Cloud(np.zeros((0, 3), np.float32), 1.0, 1), key=b"x" * 31)
    r = Reassembler(None, insecure=True)
    assert r.insecure and len(r.feed(real_scan(1, 1.0)[0])) == 0


def test_the_red_team_attack_delivers_no_forged_scan_and_every_real_one():
    """5,000 forged single-datagram scans (random ids, future capture times, signed with another key or not
    at all) interleaved with 100 real scans of 8 sectors: 0 forged delivered, all 100 real ones whole."""
    rng = random.Random(1)
    reals = [real_scan(k, 10.0 + 0.1 * k) for k in range(100)]
    forged = [forged_scan(rng, rng.choice([OTHER_KEY, None])) for _ in range(5000)]
    merged = [d for scan in reals for d in scan]  # 800 real datagrams, in order
    for d in forged:  # spread among them at random places
        merged.insert(rng.randrange(len(merged) + 1), d)
    assert len(merged) == 5800
    real_set = {d for scan in reals for d in scan}
    clock = [0.0]
    r = Reassembler(KEY, vehicle_clock=lambda: clock[0])
    delivered = []
    real_seen = 0
    for d in merged:
        real_seen += d in real_set
        clock[0] = 10.0 + 0.1 * (real_seen // SECTORS)  # the vehicle's clock runs with the real stream
        delivered += r.feed(d, sender=("10.0.0.2", 7000))
    assert [c.scan_id for c in delivered] == list(range(100))
    assert all(c.coverage.complete and len(c.points_sensor) == 400 for c in delivered)
    s = r.stats
    assert s.unauthenticated == 5000 and s.scans_completed == 100 and s.scans_partial == s.scans_dropped == 0
    assert s.wrong_key == 5000  # another key's id, or the zero id of an unsigned stream


def test_a_forged_sender_that_also_spoofs_the_address_still_fails_the_mac():
    r = Reassembler(KEY)
    rng = random.Random(2)
    for _ in range(200):
        assert r.feed(forged_scan(rng, OTHER_KEY), 0.0, ("127.0.0.1", 5)) == []
    assert r.pinned_sender is None  # nothing unauthenticated pins
    assert [c.scan_id for c in (c for d in real_scan(3, 1.0) for c in r.feed(d, 0.0, ("127.0.0.1", 5)))] == [3]


def test_the_wrong_key_is_refused_and_diagnosed():
    r = Reassembler(OTHER_KEY)
    for d in real_scan(1, 1.0):
        assert r.feed(d) == []
        assert not verify_datagram(d, OTHER_KEY) and verify_datagram(d, KEY)
    assert r.stats == ReassemblerStats(datagrams=SECTORS, unauthenticated=SECTORS, wrong_key=SECTORS)
    flipped = bytearray(real_scan(1, 1.0)[3])
    flipped[-MAC_BYTES - 1] ^= 1  # one bit of a point
    assert not verify_datagram(bytes(flipped), KEY)


def test_the_first_sender_is_pinned_and_another_refused_until_the_first_is_silent():
    r = Reassembler(KEY, repin_after_s=1.0)
    a, b = ("127.0.0.1", 4000), ("127.0.0.1", 4001)
    assert [c.scan_id for d in real_scan(1, 1.0) for c in r.feed(d, 0.0, a)] == [1]
    assert r.pinned_sender == a
    # b has the key (a second process that stole it, or a stale bridge): refused while a is alive.
    assert [c for d in real_scan(2, 1.1) for c in r.feed(d, 0.5, b)] == []
    assert r.stats.wrong_sender == SECTORS and r.pinned_sender == a
    assert [c.scan_id for d in real_scan(3, 1.2) for c in r.feed(d, 0.9, a)] == [3]
    # a silent for 1 s (a restarted bridge gets a new port): b may take over, and its numbering is followed.
    assert [c.scan_id for d in real_scan(0, 2.0) for c in r.feed(d, 1.9 + 0.001, b)] == [0]
    s = r.stats
    assert r.pinned_sender == b and s.repins == 1 and r.pin_history == [(None, a), (a, b)]
    assert [c for d in real_scan(9, 2.1) for c in r.feed(d, 2.0, a)] == [] and r.stats.wrong_sender == 2 * SECTORS
    # Without a clock no re-pin is ever allowed.
    r = Reassembler(KEY)
    r.feed(real_scan(1, 1.0)[0], None, a)
    assert r.feed(real_scan(2, 1.0)[0], None, b) == [] and r.stats.wrong_sender == 1


def test_a_configured_sender_is_the_only_one_pinned():
    r = Reassembler(KEY, sender_host="10.0.0.5", sender_port=7502)
    assert r.feed(real_scan(1, 1.0)[0], 0.0, ("10.0.0.6", 7502)) == [] and r.pinned_sender is None
    assert r.feed(real_scan(1, 1.0)[0], 0.0, ("10.0.0.5", 7502)) == [] and r.pinned_sender == ("10.0.0.5", 7502)
    assert r.stats.wrong_sender == 1


def test_future_and_old_capture_times_are_refused_and_counted():
    clock = [100.0]
    r = Reassembler(KEY, vehicle_clock=lambda: clock[0], future_tolerance_s=0.1, max_age_s=0.3)
    assert [c.scan_id for d in real_scan(1, 100.05) for c in r.feed(d)] == [1]  # 50 ms ahead: clock error
    assert [c for d in real_scan(2, 100.2) for c in r.feed(d)] == []  # 200 ms ahead
    assert [c for d in real_scan(3, 1e6) for c in r.feed(d)] == []  # far in the future
    assert [c for d in real_scan(4, 99.6) for c in r.feed(d)] == []  # 400 ms old
    assert [c.scan_id for d in real_scan(5, 99.8) for c in r.feed(d)] == [5]  # 200 ms old: fresh enough
    s = r.stats
    assert (s.from_future, s.too_old, s.scans_completed) == (2, 1, 2)
    # Before the vehicle's clock is known, nothing is delivered.
    clock[0] = float("nan")
    assert [c for d in real_scan(6, 100.0) for c in r.feed(d)] == [] and r.stats.unsynced == 1
    # A refused scan's stragglers are late, never delivered.
    clock[0] = 100.0
    assert r.feed(real_scan(2, 100.2)[0]) == [] and r.stats.late == 1


def test_an_id_jump_by_the_real_sender_does_not_drop_the_scan_in_progress():
    r = Reassembler(KEY)
    assert [c.scan_id for d in real_scan(10, 1.0) for c in r.feed(d, 0.0)] == [10]
    scan11 = real_scan(11, 1.1)
    out = [c for d in scan11[:4] for c in r.feed(d, 0.01)]
    for jumped in (11 + 100_000, 2**32 - 500, 5_000):  # far ahead, far behind (wrapped), far ahead
        out += r.feed(real_scan(jumped, 1.15)[0], 0.02)
    out += [c for d in scan11[4:] for c in r.feed(d, 0.03)]
    assert [c.scan_id for c in out] == [11] and out[0].coverage.complete  # delivered whole, not cut
    assert r.partial_scans == 3  # the three jumped scans wait, each settles on its own


def test_a_restart_far_back_is_followed_once_its_first_scan_is_in():
    r = Reassembler(KEY, settle_s=0.05)
    for k in range(100, 103):
        assert [c.scan_id for d in real_scan(k, k * 0.1) for c in r.feed(d, k * 0.1)] == [k]
    ids = [c.scan_id for k in range(5) for d in real_scan(k, 20.0 + k * 0.1) for c in r.feed(d, 20.0 + k * 0.1)]
    assert ids == [0, 1, 2, 3, 4] and r.stats.resyncs == 1 and r.stats.scans_out_of_order == 0


def test_memory_is_bounded_by_points_held_and_partial_scans():
    r = Reassembler(KEY, max_partial_scans=4, max_points_per_scan=300, max_points_held=600)
    for sid in range(50):
        for d in real_scan(sid * 1000, 1.0)[:4]:  # far-apart ids, half scans: nothing completes
            r.feed(d)
        assert r.partial_scans <= 4 and r.points_held <= 600


async def test_the_receiver_pins_the_first_sender_on_loopback():
    clock_offset = [0.0]

    def vehicle_clock(m: float) -> float:
        return m - clock_offset[0]

    events = []
    receiver = await CloudReceiver.open(
        f"udpin://127.0.0.1:{free_udp_port()}",
        key=KEY,
        vehicle_clock=vehicle_clock,
        on_event=lambda k, **f: events.append((k, f)),
    )
    real = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    real.bind(("127.0.0.1", 0))
    other.bind(("127.0.0.1", 0))
    to = ("127.0.0.1", receiver.local_port)
    try:
        now = time.monotonic()
        for d in real_scan(1, now):
            real.sendto(d, to)
        await asyncio.wait_for(receiver.first_scan.wait(), 5.0)
        for d in real_scan(2, time.monotonic()):  # validly signed, from another address: refused
            other.sendto(d, to)
        for d in real_scan(3, time.monotonic() + 5.0):  # the real sender, stamped 5 s in the future
            real.sendto(d, to)
        deadline = time.monotonic() + 5.0
        while receiver.stats.datagrams < 3 * SECTORS and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.1)
        s = receiver.stats
        assert s.scans_completed == 1 and s.wrong_sender == SECTORS and s.from_future == 1
        assert receiver.latest.scan_id == 1 and receiver.scans == 1
        assert events == [("cloud_sender_pinned", {"sender": f"127.0.0.1:{real.getsockname()[1]}",
                                                   "previous": None, "repin": False})]  # fmt: skip
        # The vehicle's clock goes back (a reboot): the cloud it holds is now from the future, never fresh.
        clock_offset[0] = 10.0
        assert receiver.latest is None and receiver.withdrawn == 1
    finally:
        real.close()
        other.close()
        receiver.close()


def mutate(rng: random.Random, d: bytes) -> bytes:
    m = bytearray(d)
    kind = rng.choice(["flip", "cut", "extend", "splice"])
    if kind == "flip":
        for _ in range(rng.randint(1, 6)):
            m[rng.randrange(len(m))] ^= rng.randint(1, 255)
    elif kind == "cut":
        m = m[: rng.randrange(len(m))]
    elif kind == "extend":
        m += bytes(rng.randrange(256) for _ in range(rng.randint(1, 40)))
    else:
        i = rng.randrange(len(m))
        m[i:] = bytes(rng.randrange(256) for _ in range(rng.randint(0, 64)))
    return bytes(m)


VALID = [d for k in range(3) for d in real_scan(k, 1.0 + 0.1 * k, n=300)]


@settings(max_examples=200, deadline=500, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.one_of(
            st.binary(max_size=1600),
            st.tuples(st.integers(0, len(VALID) - 1), st.integers(0, 2**32 - 1)),
            st.integers(0, len(VALID) - 1),
        ),
        max_size=80,
    ),
    st.sampled_from([None, ("127.0.0.1", 1), ("127.0.0.1", 2)]),
)
def test_feed_never_raises_and_stays_bounded_on_random_and_mutated_datagrams(items, sender):
    """Random bytes, valid datagrams, and mutations of them (bits flipped, cut, extended, spliced), fed in
    any order from one or two addresses: feed never raises, only genuine points come out, memory and
    time are bounded."""
    r = Reassembler(KEY, max_partial_scans=4, max_points_per_scan=2000, max_points_held=4000)
    tracemalloc.start()
    begin = time.perf_counter()
    try:
        for i, item in enumerate(items):
            if isinstance(item, bytes):
                data = item
            elif isinstance(item, tuple):
                data = mutate(random.Random(item[1]), VALID[item[0]])
            else:
                data = VALID[item]
            clouds = r.feed(data, i * 0.01 if i % 3 else None, sender if i % 2 else None)
            for c in clouds:
                assert c.points_sensor.dtype == np.float32 and c.points_sensor.shape[1] == 3
                assert np.all(np.abs(c.points_sensor) <= 4.0)  # only the sender's points
            assert r.partial_scans <= 4 and r.points_held <= 4000
        r.expire(1e9)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 * 1024 * 1024
    assert time.perf_counter() - begin < 2.0
    s = r.stats
    assert s.datagrams == len(items)
