"""Clouds from ROS 2 over zenoh (issue 22, part 1): the PointCloud2 decoder against the tests' own CDR encoder
(tests/zenoh_support.py, written from the message definition), hostile payloads, the zenoh source over real
zenoh sessions on loopback with its clock conversion and its bounds, and flights: `dualtrack fly
--cloud-transport zenoh`, and a flight process flying on a PointCloud2 stream the test publishes itself."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from flight.cli.fly import _free_tcp_port as free_tcp_port
from flight.cloud_ros import MAX_PAYLOAD_BYTES, PointCloud2Error, decode_pointcloud2, encode_pointcloud2
from flight.cloud_zenoh import MAX_RATE_HZ, ZenohCloudSource, parse_zenoh_url
from perception.cloud import SensorMount
from tests.conftest import DUALTRACK, MISSIONS_DIR, REPO
from tests.zenoh_support import cdr_pointcloud2, zenoh_session

FLU = np.array([[1.0, 2.0, 3.0], [4.0, -5.0, -6.0], [0.5, 0.25, -0.125], [7.0, 8.0, 9.0]])
FRD = FLU * np.array([1.0, -1.0, -1.0])


@pytest.mark.parametrize(
    "options",
    [{}, {"dtype": "f8"}, {"big_endian": True}, {"height": 2, "row_pad": 5}, {"intensity": False}],
    ids=["float32", "float64", "big-endian", "two-padded-rows", "xyz-only"],
)
def test_a_drivers_pointcloud2_decodes_to_frd_points(options):
    decoded = decode_pointcloud2(cdr_pointcloud2(FLU, 1234.5678, "os_sensor", **options))
    assert decoded.points_frd.dtype == np.float32 and np.array_equal(decoded.points_frd, FRD.astype(np.float32))
    assert decoded.stamp_s == pytest.approx(1234.5678, abs=1e-9) and decoded.frame_id == "os_sensor"


def test_nan_rows_pass_through_and_an_empty_cloud_is_a_cloud():
    points = FLU.copy()
    points[1] = np.nan
    decoded = decode_pointcloud2(cdr_pointcloud2(points, 1.0))
    assert np.isnan(decoded.points_frd[1]).all() and np.isfinite(decoded.points_frd[[0, 2, 3]]).all()
    assert decode_pointcloud2(cdr_pointcloud2(np.zeros((0, 3)), 1.0)).points_frd.shape == (0, 3)


def test_the_sitls_encoder_speaks_the_same_message():
    """encode_pointcloud2 (rosbags') against the tests' decoder's view: the same bytes as the tests' encoder."""
    ours = encode_pointcloud2(FRD, 1234.5678, "lidar")
    assert ours == cdr_pointcloud2(FLU, 1234.5678, "lidar", intensity=False)


XYZ = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)]


@pytest.mark.parametrize(
    "payload, kind, words",
    [
        (b"", "undecodable", "not a CDR"),
        (b"\x00\x01\x00\x00" + b"\xff" * 60, "undecodable", "not a CDR"),
        (cdr_pointcloud2(FLU, 1.0)[:-9], "undecodable", "not a CDR"),
        (b"\x13\x37" + cdr_pointcloud2(FLU, 1.0)[2:], "undecodable", "not a CDR"),
        (cdr_pointcloud2(FLU, 1.0, fields=XYZ[:2]), "bad_layout", "x, y and z are needed"),
        (cdr_pointcloud2(FLU, 1.0, fields=[*XYZ, ("x", 12, 7, 1)]), "bad_layout", "field 'x' twice"),
        (cdr_pointcloud2(FLU, 1.0, fields=[XYZ[0], XYZ[1], ("z", 8, 5, 1)]), "bad_layout", "expected FLOAT32"),
        (cdr_pointcloud2(FLU, 1.0, fields=[XYZ[0], XYZ[1], ("z", 8, 7, 3)]), "bad_layout", "count 3"),
        (cdr_pointcloud2(FLU, 1.0, fields=[XYZ[0], XYZ[1], ("z", 14, 7, 1)]), "bad_layout", "outside point_step"),
    ],
)
def test_a_hostile_payload_is_refused_with_its_kind(payload, kind, words):
    with pytest.raises(PointCloud2Error, match=words) as caught:
        decode_pointcloud2(payload)
    assert caught.value.kind == kind and "\n" not in str(caught.value)


def _patched(payload: bytes, old: bytes, new: bytes) -> bytes:
    assert payload.count(old) >= 1
    return payload.replace(old, new, 1)


def test_layouts_that_would_read_past_the_data_or_the_limits_are_refused():
    good = cdr_pointcloud2(FLU, 1.0, intensity=False)  # width 4, point_step 12, row_step 48
    # width 4 -> 4000 (the header field after height 1): more points than data
    wide = _patched(good, b"\x01\x00\x00\x00\x04\x00\x00\x00", b"\x01\x00\x00\x00\xa0\x0f\x00\x00")
    with pytest.raises(PointCloud2Error, match="data bytes for 1 rows of 4000"):
        decode_pointcloud2(wide)
    huge = _patched(good, b"\x01\x00\x00\x00\x04\x00\x00\x00", b"\x00\x10\x00\x00\x00\x10\x00\x00")
    with pytest.raises(PointCloud2Error, match="more than the limit"):
        decode_pointcloud2(huge)  # 4096 x 4096 points
    with pytest.raises(PointCloud2Error, match="more than the limit") as caught:
        decode_pointcloud2(b"\x00" * (MAX_PAYLOAD_BYTES + 1))
    assert caught.value.kind == "too_big"


def test_the_zenoh_address():
    assert parse_zenoh_url("zenoh:points") == "points"
    assert parse_zenoh_url("zenoh:robot/lidar/points") == "robot/lidar/points"
    for bad in ("zenoh:", "zenoh:/points", "zenoh:a//b", "zenoh:points/*", "zenoh:a b", "udpin://x:1", "zenoh:a?b"):
        with pytest.raises(ValueError):
            parse_zenoh_url(bad)


class _Source:
    """A ZenohCloudSource on a vehicle clock 100 s behind the monotonic one, and a publisher of the test's."""

    def __init__(self):
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.session = zenoh_session(listen=[self.endpoint])
        self.publisher = self.session.declare_publisher("robot/lidar/points")
        self.events: list = []

    async def open(self, **kwargs) -> ZenohCloudSource:
        self.source = await ZenohCloudSource.open(
            "robot/lidar/points",
            vehicle_clock=lambda m: m - 100.0,
            mount=SensorMount((0.1, 0.0, -0.05), (1.0, 0.0, 0.0, 0.0)),
            connect=(self.endpoint,),
            on_event=lambda kind, **f: self.events.append((kind, f)),
            **kwargs,
        )
        for _ in range(50):  # the subscription is ready once a probe gets through
            self.publisher.put(cdr_pointcloud2(FLU, time.time()))
            await asyncio.sleep(0.05)
            if self.source.scans:
                return self.source
        raise AssertionError("the zenoh subscription never became ready")

    def close(self):
        self.source.close()
        self.publisher.undeclare()
        self.session.close()


async def test_the_source_stamps_a_scan_on_the_vehicles_clock_and_counts_what_it_refuses():
    s = _Source()
    source = await s.open()
    try:
        assert s.events[0][0] == "cloud_source_first_scan" and s.events[0][1]["frame_id"] == "os_sensor"
        taken, before = source.stats.scans_delivered, dataclasses.replace(source.stats)  # the probes' counts
        put_vehicle_s = time.monotonic() - 100.0
        s.publisher.put(cdr_pointcloud2(FLU, time.time() - 0.1))  # taken 0.1 s ago by the driver's clock
        await asyncio.sleep(0.2)
        cloud = source.latest
        assert source.stats.scans_delivered == taken + 1 and np.array_equal(cloud.points_sensor, FRD.astype(np.float32))
        # 0.1 s before it was put, on the vehicle's clock: the stamp is absolute, so the link's latency cancels
        assert cloud.capture_time_s == pytest.approx(put_vehicle_s - 0.1, abs=0.005)
        assert cloud.mount.translation_m == (0.1, 0.0, -0.05) and cloud.coverage is None
        for payload in (cdr_pointcloud2(FLU, time.time() + 5.0), cdr_pointcloud2(FLU, time.time() - 5.0), b"junk"):
            s.publisher.put(payload)
            await asyncio.sleep(0.1)
        st = source.stats
        assert (st.from_future - before.from_future, st.too_old - before.too_old, st.undecodable) == (1, 1, 1)
        assert source.latest is cloud  # nothing refused replaced it
    finally:
        s.close()


async def test_a_flood_costs_a_counter_and_never_starves_the_event_loop():
    s = _Source()
    source = await s.open()
    try:
        big = cdr_pointcloud2(np.random.default_rng(0).normal(size=(20000, 3)), time.time())
        ticks = []

        async def ticker():
            for _ in range(40):
                ticks.append(time.monotonic())
                await asyncio.sleep(0.025)

        def flood():
            for _ in range(2000):
                s.publisher.put(big)

        task = asyncio.create_task(ticker())
        await asyncio.to_thread(flood)
        await task
        await asyncio.sleep(0.3)
        st = source.stats
        assert st.rate_limited > 0 and st.samples > 2 * MAX_RATE_HZ
        decoded = st.samples - st.rate_limited
        assert decoded <= MAX_RATE_HZ * (2 + (time.monotonic() - ticks[0]))  # at most the rate, a second's grace
        assert max(np.diff(ticks)) < 0.25  # the loop kept its ticks
    finally:
        s.close()


def _flight_env() -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO)}


def test_dualtrack_fly_reaches_the_goal_over_zenoh(tmp_path):
    out = tmp_path / "run"
    cmd = [str(DUALTRACK), "fly", str(MISSIONS_DIR / "five_obstacles.yaml"), "--fdm", "simple"]
    cmd += ["--cloud-transport", "zenoh", "--out", str(out)]
    result = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "fly: five_obstacles: SUCCESS" in result.stdout and "zenoh clouds:" in result.stdout
    flight_out = (out / "flight_output.txt").read_text()
    assert "--insecure-cloud: clouds from zenoh:dualtrack/lidar/points" in flight_out


def test_a_flight_flies_on_pointcloud2_the_test_publishes(tmp_path):
    """The SITL sends its scans on the UDP cloud stream to the test, which republishes each as its own CDR
    PointCloud2 (FLU, as a driver) over its own zenoh session: the flight process reads only that."""
    from flight.cli.fly import _free_udp_ports
    from flight.cloud_wire import Reassembler, decode_datagram
    from flight.log.reader import read_clouds

    mission = MISSIONS_DIR / "five_obstacles.yaml"
    mavlink_port, cloud_port = _free_udp_ports(2)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = zenoh_session(listen=[endpoint])
    publisher = session.declare_publisher("lidar/points")
    stop = threading.Event()
    published, incomplete = [], []

    first_seen: dict[int, float] = {}  # scan id -> the wall time its first datagram arrived: its capture, as
    # a driver stamps a scan with the time its first packet came (the SITL sends a scan as it casts it)

    def bridge():  # the driver and zenoh-bridge-ros2dds, played by the test
        import socket

        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)  # a scan's burst is more than the default
        sock.bind(("127.0.0.1", cloud_port))
        sock.settimeout(0.05)
        reassembler = Reassembler(key=None, insecure=True)
        while not stop.is_set():
            try:
                data, addr = sock.recvfrom(65535)
            except OSError:
                for cloud in reassembler.expire(time.monotonic()):
                    publish(cloud)
                continue
            chunk = decode_datagram(data, None)
            if chunk is not None:
                first_seen.setdefault(chunk.scan_id, time.time())
            for cloud in reassembler.feed(data, time.monotonic(), addr):
                publish(cloud)
        sock.close()

    def publish(cloud):
        if cloud.coverage is not None and not cloud.coverage.complete:
            incomplete.append(cloud.scan_id)  # a driver publishes whole scans: a PointCloud2 has no coverage
            return
        flu = cloud.points_sensor.astype(float) * np.array([1.0, -1.0, -1.0])
        publisher.put(cdr_pointcloud2(flu, first_seen.pop(cloud.scan_id, time.time()), "lidar_link"))
        published.append(len(flu))

    thread = threading.Thread(target=bridge, daemon=True)
    thread.start()
    sitl = subprocess.Popen(
        [str(DUALTRACK), "sitl", str(mission), "--fdm", "simple", "--mavlink", f"udpout://127.0.0.1:{mavlink_port}",
         "--cloud", f"udpout://127.0.0.1:{cloud_port}"],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        flight = subprocess.run(
            [sys.executable, "-m", "flight", "--mission", str(mission), "--mavlink", f"udpin://127.0.0.1:{mavlink_port}",
             "--cloud", "zenoh:lidar/points", "--zenoh-connect", endpoint, "--insecure-cloud", "--log", str(tmp_path)],
            cwd=REPO, capture_output=True, text=True, timeout=240, env=_flight_env(),
        )  # fmt: skip
    finally:
        sitl.terminate()
        sitl.wait(10)
        stop.set()
        thread.join(5)
        publisher.undeclare()
        session.close()
    assert flight.returncode == 0, flight.stdout[-3000:] + flight.stderr[-3000:]
    assert "reached the goal of five_obstacles" in flight.stdout
    clouds = read_clouds(tmp_path / "flight.mcap")
    assert len(clouds) > 100 and len(published) > 100 and len(incomplete) < 0.05 * len(published)
    sizes = {len(c.points_sensor) for c in clouds}
    assert sizes <= set(published)  # every cloud flown on is one the test published


@pytest.mark.parametrize(
    "args, words",
    [
        (["--cloud", "zenoh:points"], "a ROS 2 PointCloud2 carries no MAC"),
        (
            ["--cloud", "zenoh:points", "--insecure-cloud", "--cloud-key-file", "KEY"],
            "a ROS 2 PointCloud2 carries no MAC",
        ),
        (["--cloud", "zenoh:points/*", "--insecure-cloud"], "no wildcards"),
        (["--cloud", "zenoh:points", "--insecure-cloud", "--cloud-mount", "0,0,0"], "expected X,Y,Z,ROLL,PITCH,YAW"),
        (["--cloud", "zenoh:points", "--insecure-cloud", "--zenoh-connect", "localhost"], "expected PROTOCOL/ADDRESS"),
        (["--insecure-cloud", "--zenoh-connect", "tcp/127.0.0.1:7447"], "only with --cloud zenoh:KEY"),
        (["--insecure-cloud", "--cloud-mount", "0,0,0,0,0,0"], "only with --cloud zenoh:KEY"),
    ],
)
def test_the_flight_process_refuses_a_bad_zenoh_source_before_anything_starts(args, words, tmp_path):
    from flight.keys import new_key, write_key_file

    key = write_key_file(tmp_path / "cloud.key", new_key())
    args = [str(key) if a == "KEY" else a for a in args]
    cmd = [sys.executable, "-m", "flight", "--mission", str(MISSIONS_DIR / "five_obstacles.yaml"), *args]
    result = subprocess.run(
        cmd + ["--log", str(tmp_path)], cwd=tmp_path, capture_output=True, text=True, timeout=60, env=_flight_env()
    )
    assert result.returncode == 2, result.stderr
    assert words in result.stderr and "Traceback" not in result.stderr


def test_a_hostile_field_count_is_refused_before_rosbags_builds_it():
    """rosbags would build one object per declared PointField (a byte each): the count is checked first."""
    many = [(f"f{k}", 0, 7, 1) for k in range(40)]
    with pytest.raises(PointCloud2Error, match="43 fields: more than the limit of 32") as caught:
        decode_pointcloud2(cdr_pointcloud2(FLU, 1.0, fields=[*XYZ, *many]))
    assert caught.value.kind == "bad_layout"


def test_the_sitl_refuses_a_zenoh_port_in_use_with_status_2(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    holder = zenoh_session(listen=[endpoint])
    try:
        result = subprocess.run(
            [str(DUALTRACK), "sitl", str(MISSIONS_DIR / "five_obstacles.yaml"), "--fdm", "simple",
             "--cloud", "zenoh:points", "--zenoh-listen", endpoint],
            cwd=REPO, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    finally:
        holder.close()
    assert result.returncode == 2 and "dualtrack sitl: error: zenoh: cannot publish on zenoh:points" in result.stderr
    assert "Traceback" not in result.stderr
