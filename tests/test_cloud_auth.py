"""Only the real sensor is believed (docs/cloud-stream.md, version 3): every datagram carries a MAC under the
stream's key and is verified before anything else of it is read; the first authentic sender's address is
pinned; capture times are checked against the vehicle's clock both ways; a scan-id jump never drops the scan
in progress. The red team's attack (forged single-datagram scans, random ids, capture times in the future,
interleaved with the real stream) delivers nothing, and the real stream is delivered whole. No bytes make the
reassembler raise, grow without bound, or take long."""

from __future__ import annotations

import asyncio
import math
import random
import socket
import subprocess
import sys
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


# ---- Replayed captures and the sender pin (docs/cloud-stream.md, rule 2) --------------------------------
# The red team's finding: the pin was taken, and kept, by any authentic datagram, before its capture time was
# looked at. Replays of datagrams captured earlier under the real key, sent from another port at 5 a second,
# took the pin in a 1.1 s pause of the sensor (repins=1, 0 scans delivered in the next 3 s, 2160 of the
# sensor's datagrams wrong_sender), or at startup when the attacker spoke first (0 scans ever delivered). Now
# only a fresh datagram pins, re-pins or keeps a pin alive.

SENSOR, ATTACKER = ("127.0.0.1", 40001), ("127.0.0.1", 40002)
WIRE_SECTORS = 72  # the default: 72 datagrams a scan, as in the red team's runs


def sensor_scan(sid: int, t_s: float) -> list[bytes]:
    rng = np.random.default_rng(1000 + sid)
    points = rng.uniform(-4, 4, size=(400, 3)).astype(np.float32)
    return encode_scan(Cloud(points, t_s, sid), sectors=WIRE_SECTORS, key=KEY)


def sensor_events(first_sid: int, start_s: float, scans: int) -> list[tuple[float, tuple, bytes]]:
    """(arrival time, sender, datagram): a scan every 0.1 s, captured at its time, its datagrams arriving over
    the 15 ms after it."""
    out = []
    for k in range(scans):
        t = start_s + 0.1 * k
        out += [(t + 0.001 + 0.0002 * j, SENSOR, d) for j, d in enumerate(sensor_scan(first_sid + k, t))]
    return out


def replays(captured: list[bytes], start_s: float, end_s: float, rate_hz: float = 5.0) -> list[tuple]:
    """The attacker: the captured datagrams again, in order, from another port, `rate_hz` a second."""
    n = int((end_s - start_s) * rate_hz)
    return [(start_s + i / rate_hz, ATTACKER, captured[i % len(captured)]) for i in range(n)]


def run_timeline(r: Reassembler, clock: list[float], events: list[tuple]) -> list[tuple[float, Cloud]]:
    """Feed the events in time order, the vehicle's clock and the receiver's running together."""
    out = []
    for t, sender, d in sorted(events, key=lambda e: e[0]):
        clock[0] = t
        out += [(t, c) for c in r.feed(d, t, sender)]
    return out


def test_stale_replays_in_a_pause_of_the_sensor_do_not_take_the_pin():
    """The red team's 'gap': the sensor streams for 2 s, pauses 1.1 s, streams 3 s more; from the start of
    the pause the attacker replays, from another port at 5 a second, datagrams captured in the first second.
    Before: repins=1, pinned to the attacker, 0 scans in the 3 s after, 2160 sensor datagrams wrong_sender."""
    clock = [0.0]
    r = Reassembler(KEY, vehicle_clock=lambda: clock[0], max_age_s=0.3, future_tolerance_s=0.1, repin_after_s=1.0)
    before = sensor_events(0, 0.0, 20)
    captured = [d for t, _, d in before if t < 1.0]  # the attacker listened in the first second
    after = sensor_events(20, 3.1, 30)  # 1.1 s of silence, then 3 s: 30 scans, 2160 datagrams
    attack = replays(captured, 2.0, 6.1)
    out = run_timeline(r, clock, before + attack + after)
    resumed = [c for t, c in out if t >= 3.1]
    assert [c.scan_id for c in resumed] == list(range(20, 50)) and all(c.coverage.complete for c in resumed)
    s = r.stats
    assert r.pinned_sender == SENSOR and r.pin_history == [(None, SENSOR)] and s.repins == 0
    assert s.wrong_sender == 0 and s.stale_replays == len(attack) == 20
    assert s.scans_completed == 50 and s.too_old == s.scans_dropped == 0


def test_stale_replays_before_the_sensor_speaks_do_not_take_the_pin():
    """The red team's 'startup': the attacker speaks first, replaying captures of this boot (too old) and of
    an earlier one (stamped later than the vehicle's clock now: from the future). Before: 0 scans ever."""
    clock = [0.0]
    r = Reassembler(KEY, vehicle_clock=lambda: clock[0])
    this_boot = [d for _, _, d in sensor_events(0, 1.0, 5)]
    earlier_boot = [d for _, _, d in sensor_events(7000, 400.0, 5)]
    attack = replays([d for pair in zip(this_boot, earlier_boot, strict=True) for d in pair], 5.0, 9.0)
    out = run_timeline(r, clock, attack + sensor_events(100, 5.5, 30))
    assert [c.scan_id for _, c in out] == list(range(100, 130)) and all(c.coverage.complete for _, c in out)
    s = r.stats
    assert r.pinned_sender == SENSOR and r.pin_history == [(None, SENSOR)] and s.repins == 0
    assert s.stale_replays == len(attack) == 20 and s.wrong_sender == 0 and s.scans_completed == 30


def test_nothing_pins_before_the_vehicle_clock_is_known():
    clock = [math.nan]
    r = Reassembler(KEY, vehicle_clock=lambda: clock[0])
    assert [c for d in real_scan(1, 5.0) for c in r.feed(d, 5.0, ATTACKER)] == []
    assert r.pinned_sender is None and r.stats.unpinned_unsynced == SECTORS and r.stats.unsynced == 0
    clock[0] = 5.1
    assert [c.scan_id for d in real_scan(2, 5.1) for c in r.feed(d, 5.1, SENSOR)] == [2]
    assert r.pinned_sender == SENSOR


def test_the_pinned_senders_stale_datagrams_do_not_keep_its_pin():
    """A pinned sender that sends only stale datagrams (or a replayer that took the pin and sends only old
    captures) is not heard: after repin_after_s a fresh sender takes over. Its fresh datagrams do keep it."""
    clock = [10.0]
    r = Reassembler(KEY, vehicle_clock=lambda: clock[0], repin_after_s=1.0)
    assert [c.scan_id for d in real_scan(1, 10.0) for c in r.feed(d, 10.0, ATTACKER)] == [1]
    for k in range(12):  # 1.2 s of stale datagrams from the pinned address: read, refused on delivery
        clock[0] = 10.1 + 0.1 * k
        r.feed(real_scan(2 + k, 5.0)[0], clock[0], ATTACKER)
    clock[0] = 11.25
    assert [c.scan_id for d in real_scan(50, 11.25) for c in r.feed(d, 11.25, SENSOR)] == [50]
    assert r.pinned_sender == SENSOR and r.stats.repins == 1 and r.stats.stale_replays == 0
    # A fresh stream keeps its pin however long another fresh sender (a live replayer) tries.
    for k in range(30):
        clock[0] = 11.35 + 0.1 * k
        scan = real_scan(51 + k, clock[0])
        assert [c.scan_id for d in scan for c in r.feed(d, clock[0], SENSOR)] == [51 + k]
        assert [c for d in scan for c in r.feed(d, clock[0] + 0.05, ATTACKER)] == []  # exact, fresh copies
    assert r.pinned_sender == SENSOR and r.stats.repins == 1 and r.stats.wrong_sender == 30 * SECTORS


def test_the_first_fresh_datagram_pins_and_a_configured_sender_closes_that_race():
    """The window left: an attacker that replays a fresh capture (within max_age_s) from another port before
    the sensor's first datagram reaches the receiver takes the pin, for as long as it keeps replaying fresh
    datagrams. With the sender configured (`cloud_sender`), it never can."""
    clock = [10.0]
    scan = real_scan(1, 10.0)
    r = Reassembler(KEY, vehicle_clock=lambda: clock[0])
    assert [c.scan_id for d in scan for c in r.feed(d, 10.02, ATTACKER)] == [1]
    assert [c for d in scan for c in r.feed(d, 10.03, SENSOR)] == [] and r.pinned_sender == ATTACKER
    r = Reassembler(KEY, vehicle_clock=lambda: clock[0], sender_host=SENSOR[0], sender_port=SENSOR[1])
    assert [c for d in scan for c in r.feed(d, 10.02, ATTACKER)] == [] and r.pinned_sender is None
    assert [c.scan_id for d in scan for c in r.feed(d, 10.03, SENSOR)] == [1] and r.pinned_sender == SENSOR
    assert r.stats.wrong_sender == SECTORS


# ---- cloud_sender in the flight process's config -------------------------------------------------------


def flight_config(tmp_path, extra: str) -> list[str]:
    from flight.keys import write_key_file
    from tests.conftest import REPO

    write_key_file(tmp_path / "cloud.key", KEY)
    config = tmp_path / "companion.yaml"
    config.write_text(f"mission: {REPO / 'missions' / 'five_obstacles.yaml'}\ncloud_key_file: cloud.key\n{extra}")
    return ["--config", str(config)]


@pytest.mark.parametrize(
    ("value", "expected"),
    [(None, None), ("10.41.10.2:7502", ("10.41.10.2", 7502)), ("10.41.10.2", ("10.41.10.2", None))],
)
def test_cloud_sender_is_read_from_the_config(tmp_path, value, expected):
    from flight.main import build_parser, resolve_settings

    args = flight_config(tmp_path, "" if value is None else f"cloud_sender: {value!r}\n")
    assert resolve_settings(build_parser().parse_args(args)).cloud_sender == expected


@pytest.mark.parametrize(
    "value",
    ["10.41.10.2:0", "10.41.10.2:65536", "10.41.10.2:", "10.41.10.2:x", "10.1:7502", "sensor.local:7502",
     "::1", "[::1]:7502", "10.41.10.2:7502:1", "", "10.41.10.2: 7502"],
)  # fmt: skip
def test_a_bad_cloud_sender_is_a_config_error(tmp_path, value):
    from flight.main import ConfigError, build_parser, resolve_settings

    with pytest.raises(ConfigError, match="cloud_sender"):
        resolve_settings(build_parser().parse_args(flight_config(tmp_path, f"cloud_sender: {value!r}\n")))


def test_a_bad_cloud_sender_exits_2(tmp_path):
    import subprocess
    import sys

    args = flight_config(tmp_path, "cloud_sender: '10.41.10.2:99999'\n")
    result = subprocess.run([sys.executable, "-m", "flight", *args], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "cloud_sender" in result.stderr and "Traceback" not in result.stderr


async def test_the_configured_cloud_sender_is_the_only_one_pinned_on_loopback(tmp_path):
    """cloud_sender through resolve_settings to the receiver: an attacker that replays the sensor's own fresh
    datagrams from another port before the sensor (the startup race) is never pinned; the sensor is."""
    from flight.main import build_parser, resolve_settings

    real = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    real.bind(("127.0.0.1", 0))
    other.bind(("127.0.0.1", 0))
    sensor = real.getsockname()
    settings = resolve_settings(
        build_parser().parse_args(flight_config(tmp_path, f"cloud_sender: 127.0.0.1:{sensor[1]}\n"))
    )
    assert settings.cloud_sender == sensor
    receiver = await CloudReceiver.open(
        f"udpin://127.0.0.1:{free_udp_port()}",
        key=settings.cloud_key,
        vehicle_clock=lambda m: m,
        sender_host=settings.cloud_sender[0],
        sender_port=settings.cloud_sender[1],
    )
    to = ("127.0.0.1", receiver.local_port)
    try:
        stale = real_scan(1, time.monotonic() - 5.0)
        fresh = real_scan(2, time.monotonic())
        for d in stale + fresh:  # old captures and fresh copies, from another port, first
            other.sendto(d, to)
        deadline = time.monotonic() + 5.0
        while receiver.stats.datagrams < 2 * SECTORS and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        assert receiver.reassembler.pinned_sender is None and receiver.scans == 0
        for d in real_scan(3, time.monotonic()):
            real.sendto(d, to)
        await asyncio.wait_for(receiver.first_scan.wait(), 5.0)
        assert receiver.latest.scan_id == 3 and receiver.reassembler.pinned_sender == sensor
        assert receiver.stats.wrong_sender == 2 * SECTORS  # the configured host and port only
    finally:
        real.close()
        other.close()
        receiver.close()


async def test_the_receiver_ignores_stale_replays_that_come_first_on_loopback():
    """The red team's startup, on sockets: stale replays first, from another port, pin nothing; the sensor's
    fresh scan pins it and is delivered; the attacker's later replays are counted."""
    receiver = await CloudReceiver.open(f"udpin://127.0.0.1:{free_udp_port()}", key=KEY, vehicle_clock=lambda m: m)
    real = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    real.bind(("127.0.0.1", 0))
    other.bind(("127.0.0.1", 0))
    to = ("127.0.0.1", receiver.local_port)
    try:
        captured = real_scan(1, time.monotonic() - 2.0)
        for d in captured:
            other.sendto(d, to)
        deadline = time.monotonic() + 5.0
        while receiver.stats.stale_replays < SECTORS and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        assert receiver.reassembler.pinned_sender is None
        for d in real_scan(2, time.monotonic()):
            real.sendto(d, to)
        await asyncio.wait_for(receiver.first_scan.wait(), 5.0)
        for d in captured:
            other.sendto(d, to)
        deadline = time.monotonic() + 5.0
        while receiver.stats.stale_replays < 2 * SECTORS and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        s = receiver.stats
        assert receiver.latest.scan_id == 2 and receiver.reassembler.pinned_sender == real.getsockname()
        assert s.stale_replays == 2 * SECTORS and s.wrong_sender == 0 and s.scans_completed == 1
    finally:
        real.close()
        other.close()
        receiver.close()


async def test_a_flood_of_big_datagrams_from_another_address_is_read_within_the_budget():
    """Once a sender is pinned, everyone else's datagrams are read at most OTHERS_READ_BUDGET datagrams and
    OTHERS_READ_BYTES bytes in any OTHERS_PAUSE_S, however big they are (a few 60 kB datagrams fill the
    others' buffer, so a per-readiness count alone would never pause)."""
    from flight.cloud_rx import OTHERS_PAUSE_S, OTHERS_READ_BUDGET, OTHERS_READ_BYTES

    receiver = await CloudReceiver.open(f"udpin://127.0.0.1:{free_udp_port()}", key=KEY, vehicle_clock=lambda m: m)
    real = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    real.bind(("127.0.0.1", 0))
    to = ("127.0.0.1", receiver.local_port)
    for d in real_scan(1, time.monotonic()):
        real.sendto(d, to)
    await asyncio.wait_for(receiver.first_scan.wait(), 5.0)  # pinned before the flood begins
    flood = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import socket, sys, time\n"
            "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
            "d = bytes(60000)\n"
            "end = time.monotonic() + 2\n"
            "while time.monotonic() < end:\n"
            "    try:\n"
            "        s.sendto(d, ('127.0.0.1', int(sys.argv[1])))\n"
            "    except OSError:\n"
            "        pass\n",
            str(receiver.local_port),
        ]
    )
    try:
        began = time.monotonic()
        while flood.poll() is None:  # the event loop reads meanwhile
            await asyncio.sleep(0.05)
        elapsed = time.monotonic() - began + OTHERS_PAUSE_S
        windows = elapsed / OTHERS_PAUSE_S + 1
        per_window = min(OTHERS_READ_BUDGET, OTHERS_READ_BYTES // 60000 + 1)
        assert receiver.others_read > 50, "the flood never reached the others' socket"
        assert receiver.others_read <= per_window * windows, (receiver.others_read, windows)
        for d in real_scan(2, time.monotonic()):  # the sensor is still heard
            real.sendto(d, to)
        deadline = time.monotonic() + 5.0
        while receiver.scans < 2 and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        assert receiver.scans == 2
    finally:
        flood.kill()
        real.close()
        receiver.close()
