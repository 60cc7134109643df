"""The SITL's cloud stream as a receiver on the flight side sees it: real scans over UDP loopback, on the
same clock as MAVLink, one datagram per azimuth sector (docs/cloud-stream.md), surviving injected loss
with the sectors that arrived."""

from __future__ import annotations

import socket
import time

import numpy as np

from flight.cloud_wire import DEFAULT_SECTORS, Reassembler
from perception.cloud import Coverage
from sitl.link import LinkFaults
from tests.sitl_support.harness import CLOUD_KEY, MavClient, start_sitl


def receive_scans(port: int, seconds: float, reassembler: Reassembler, clock: bool = False) -> list:
    """The scans delivered in `seconds`. With `clock`, each datagram is fed with its arrival time and a
    quiet socket settles the held scan, as the flight process's receiver does; without, only a newer scan
    settles one."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 * 1024 * 1024)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(0.05)
    scans, end = [], time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            try:
                data, _ = sock.recvfrom(65535)
            except TimeoutError:
                if clock:
                    scans += reassembler.expire(time.monotonic())
                continue
            scans += reassembler.feed(data, time.monotonic() if clock else None)
    finally:
        sock.close()
    return scans


def test_scans_arrive_at_the_sensor_rate_on_the_mavlink_clock():
    running = start_sitl("curriculum_cva_cuboids", fdm="simple")
    client = MavClient(running.mavlink_port)
    try:
        reassembler = Reassembler(CLOUD_KEY)
        scans = receive_scans(running.cloud_port, 2.0, reassembler)
        client.pump(0.3)
        # 10 Hz for 2 s (the receiver starts a moment after the simulator)
        assert 15 <= len(scans) <= 22
        ids = [s.scan_id for s in scans]
        assert ids == sorted(ids) and len(set(ids)) == len(ids)
        periods = np.diff([s.capture_time_s for s in scans])
        assert np.allclose(periods[np.diff(ids) == 1], 0.1, atol=0.011)
        # On the ground among the cuboids, the sensor sees them all around.
        assert all(len(s.points_sensor) > 1000 for s in scans)
        assert all(np.all(np.linalg.norm(s.points_sensor, axis=1) <= 4.0 + 1e-4) for s in scans)
        # Nothing lost on loopback: every scan whole, in its 72 sectors of 5 degrees.
        assert all(s.coverage == Coverage(DEFAULT_SECTORS, ()) for s in scans)
        stats = reassembler.stats
        assert stats.scans_partial == stats.malformed == stats.wrong_version == stats.late == 0
        # Same clock: the newest scan's capture time is close to MAVLink's time_boot_ms.
        lpn = [m for _, m in client.received if m.get_type() == "LOCAL_POSITION_NED"]
        assert lpn and abs(lpn[-1].time_boot_ms / 1000.0 - scans[-1].capture_time_s) < 1.0
    finally:
        client.close()
        running.stop()


def test_cloud_stream_survives_twenty_percent_loss():
    running = start_sitl("curriculum_cva_cuboids", fdm="simple", cloud_faults=LinkFaults(loss=0.2))
    try:
        reassembler = Reassembler(CLOUD_KEY)
        scans = receive_scans(running.cloud_port, 3.0, reassembler, clock=True)
    finally:
        running.stop()
    stats = reassembler.stats
    # A scan is at least 72 datagrams, one a sector: at 20 % loss nearly every scan loses some, and is
    # delivered anyway with the sectors that arrived (version 1 dropped it whole); the receiver counts what
    # was missing and keeps going at the sensor's rate.
    assert stats.datagrams > 72 * 20 and stats.malformed == stats.wrong_version == 0
    assert len(scans) >= 20 and stats.scans_delivered == len(scans)  # 10 Hz for 3 s, less the start
    assert stats.scans_partial >= 0.8 * len(scans)
    # About a fifth of the sectors is missing: each is one datagram or a few (more when a settle came early).
    assert 0.1 * 72 * len(scans) <= stats.sectors_missing <= 0.5 * 72 * len(scans)
    assert stats.sectors_missing == sum(len(s.coverage.missing) for s in scans)
    for scan in scans:  # what arrived, as it was sent
        assert scan.coverage.sector_count == DEFAULT_SECTORS and len(scan.coverage.missing) < DEFAULT_SECTORS
        assert scan.points_sensor.shape[1] == 3 and np.all(np.isfinite(scan.points_sensor))
        assert len(scan.points_sensor) > 500
