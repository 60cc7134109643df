"""The SITL's cloud stream as a receiver on the flight side sees it: real scans over UDP loopback, on the
same clock as MAVLink, surviving injected loss."""

from __future__ import annotations

import socket
import time

import numpy as np

from flight.cloud_wire import Reassembler
from sitl.link import LinkFaults
from tests.sitl_support.harness import MavClient, start_sitl


def receive_scans(port: int, seconds: float, reassembler: Reassembler) -> list:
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
                continue
            scans += reassembler.feed(data)
    finally:
        sock.close()
    return scans


def test_scans_arrive_at_the_sensor_rate_on_the_mavlink_clock():
    running = start_sitl("curriculum_cva_cuboids", fdm="simple")
    client = MavClient(running.mavlink_port)
    try:
        reassembler = Reassembler()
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
        # Same clock: the newest scan's capture time is close to MAVLink's time_boot_ms.
        lpn = [m for _, m in client.received if m.get_type() == "LOCAL_POSITION_NED"]
        assert lpn and abs(lpn[-1].time_boot_ms / 1000.0 - scans[-1].capture_time_s) < 1.0
    finally:
        client.close()
        running.stop()


def test_cloud_stream_survives_twenty_percent_loss():
    running = start_sitl("curriculum_cva_cuboids", fdm="simple", cloud_faults=LinkFaults(loss=0.2))
    try:
        reassembler = Reassembler()
        scans = receive_scans(running.cloud_port, 3.0, reassembler)
    finally:
        running.stop()
    stats = reassembler.stats
    # A ground-level scan is ~30 datagrams: at 20% loss nearly every scan loses one and is dropped, never
    # delivered broken; the receiver counts what it dropped and keeps going.
    assert stats.datagrams > 300
    assert stats.scans_dropped_incomplete >= 10
    assert stats.malformed == 0
    for scan in scans:  # whatever was delivered is whole
        assert scan.points_sensor.shape[1] == 3 and np.all(np.isfinite(scan.points_sensor))
