"""Clouds from an Ouster (issue 22, part 1): the flight process's `ouster:HOST` source reading real Ouster
lidar packets through the real Ouster SDK over UDP loopback. The packets come from the SITL's emulated
sensor (sitl/ouster_link.py, the SDK's own encoder) live, and from a pcap recorded with the SDK's pcap
writer and replayed at its recorded pace; lost packets, garbage datagrams and a sensor's clock reset; the
command line's refusals; and `dualtrack fly --cloud-transport ouster` to the goal, replayed step for step."""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import time

import numpy as np
import pytest

from flight.cli.fly import _free_udp_ports
from flight.cloud_ouster import (
    OusterCloudSource,
    OusterMetadataError,
    load_metadata,
    ouster_client,
    packet_sectors,
    parse_ouster_url,
)
from flight.mission import load_mission, with_sensor
from perception.cloud import SensorMount
from sitl.lidar import LidarConfig, LidarSimulator, mount_from_mission
from sitl.ouster_link import SENSOR_CLOCK_AHEAD_S, OusterCloudLink, emulated_metadata, parse_ouster_destination
from sitl.world import World
from tests.conftest import DUALTRACK, MISSIONS_DIR, REPO

OFFSET_S = 250.0  # the vehicle's clock is the monotonic clock less this, in these tests
POSE = (np.array([0.0, -6.0, -2.0]), np.array([1.0, 0.0, 0.0, 0.0]))


def vehicle_clock(monotonic_s: float) -> float:
    return monotonic_s - OFFSET_S


def vehicle_now() -> float:
    return vehicle_clock(time.monotonic())


@pytest.fixture(scope="module")
def mission():
    return with_sensor(load_mission(MISSIONS_DIR / "five_obstacles.yaml"), "ouster-os0-32")


class Rig:
    """The emulated sensor sending to free loopback ports, and a simulator casting along its beams."""

    def __init__(self, mission, folder, loss: float = 0.0):
        self.lidar_port, self.imu_port = _free_udp_ports(2)
        self.metadata = folder / "os0-32.json"
        config = LidarConfig.from_mission(mission)
        self.link = OusterCloudLink(f"ouster:127.0.0.1:{self.lidar_port}", config, str(self.metadata), loss=loss)
        self.lidar = LidarSimulator(
            World.from_mission(mission),
            config,
            mount_from_mission(mission),
            directions_sensor=self.link.directions_sensor,
        )

    def scan(self):
        """One scan's ranges (sent) and the points the sensor saw (FRD), captured now."""
        ranges = self.lidar.measure_ranges(*POSE, 0.0)
        t_s = vehicle_now()
        self.link.send_ranges(ranges, t_s)
        hit = np.isfinite(ranges)
        return t_s, (self.link.directions_sensor[hit] * ranges[hit, None]), ranges

    async def open(self, **kw):
        return await OusterCloudSource.open(
            "127.0.0.1",
            vehicle_clock=vehicle_clock,
            metadata=self.metadata,
            lidar_port=self.lidar_port,
            imu_port=self.imu_port,
            **kw,
        )

    async def pump(self, source, until, timeout_s: float = 2.0):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not until():
            self.link.poll()
            await asyncio.sleep(0.002)
        self.link.poll()


def close(got, want, tol_m: float = 1e-3) -> bool:
    """The same points in the same order (the source keeps the frame's pixel order, the sensor's ray order),
    to the range field's millimetre."""
    return got.shape == want.shape and bool(np.abs(got - want).max(initial=0.0) < tol_m)


@pytest.mark.parametrize("text", ["ouster:os-122246000293.local", "ouster:192.168.1.20", "ouster:sensor_1"])
def test_an_ouster_url_names_the_sensor(text):
    assert parse_ouster_url(text) == text.split(":", 1)[1]


@pytest.mark.parametrize(
    "text", ["ouster:", "ouster:-rf", "ouster:a b", "ouster:h/../x", "udpin://h:1", "ouster:" + "a" * 300]
)
def test_a_bad_ouster_url_is_one_line(text):
    with pytest.raises(ValueError) as err:
        parse_ouster_url(text)
    assert "\n" not in str(err.value) and len(str(err.value)) < 200


def test_the_emulated_sensor_is_an_ouster_the_sdk_reads(mission, tmp_path):
    path = tmp_path / "m.json"
    path.write_text(emulated_metadata(LidarConfig.from_mission(mission), seed=3))
    info = load_metadata(path, lidar_port=12345)
    assert info.prod_line == "OS-0-32" and info.format.pixels_per_column == 32
    assert (info.format.columns_per_frame, info.format.fps, info.config.udp_port_lidar) == (1024, 10, 12345)
    angles = np.asarray(info.beam_altitude_angles)
    assert angles[0] == pytest.approx(45.0) and angles[-1] == pytest.approx(-45.0) and np.all(np.diff(angles) < 0)
    # every packet of a frame is one azimuth sector of a Coverage
    client = ouster_client()
    lut = client.XYZLut(info, use_extrinsics=False)
    frame = client.LidarFrame(info)
    frame.field("RANGE")[:] = 1000
    d = np.asarray(lut(frame)) * np.array([1.0, -1.0, -1.0])
    sectors = packet_sectors(info, d.reshape(32, 1024, 3))
    assert len(sectors) == 64 and set().union(*sectors) == set(range(64))
    assert all(2 <= len(s) <= 3 for s in sectors)  # one sector's width, and the edge columns on both sides


def test_a_sensor_no_ouster_has_is_refused(mission):
    paper = load_mission(MISSIONS_DIR / "five_obstacles.yaml")
    with pytest.raises(ValueError, match="is not an Ouster's"):
        emulated_metadata(LidarConfig.from_mission(paper))
    for bad in ("ouster:localhost", "ouster:1.2.3.4:0", "ouster:1.2.3:7502", "udpout://1.2.3.4:5"):
        with pytest.raises(ValueError, match="ouster:"):
            parse_ouster_destination(bad)


@pytest.mark.parametrize(
    "content, words",
    [
        (b"", "not an Ouster sensor's metadata"),
        (b"{not json", "not an Ouster sensor's metadata"),
        (b"\xff\xfe" * 100, "not an Ouster sensor's metadata"),
        (b"[]", "not an Ouster sensor's metadata"),
        (b"{}", "columns_per_frame: Missing field"),
        (b" " * ((1 << 20) + 10), "not a sensor's metadata"),
    ],
    ids=["empty", "broken-json", "binary", "a-list", "empty-object", "too-big"],
)
def test_a_bad_metadata_file_is_one_line(tmp_path, content, words):
    path = tmp_path / "bad.json"
    path.write_bytes(content)
    with pytest.raises(OusterMetadataError) as err:
        load_metadata(path)
    assert words in str(err.value) and "\n" not in str(err.value)


def test_metadata_without_a_packet_profile_is_refused(tmp_path, mission):
    """A sensor's metadata that names no profile the SDK can read (no firmware version) would decode to
    frames without a RANGE field: refused at start, not flown blind."""
    client = ouster_client()
    path = tmp_path / "old.json"
    path.write_text(client.SensorInfo.from_default(client.LidarMode("1024x10")).to_json_string())
    with pytest.raises(OusterMetadataError, match="no lidar packet profile"):
        load_metadata(path)
    with pytest.raises(OusterMetadataError, match="cannot read"):
        load_metadata(tmp_path / "absent.json")


async def test_packets_from_the_emulated_sensor_become_its_scan(mission, tmp_path):
    rig = Rig(mission, tmp_path)
    source = await rig.open(mount=SensorMount(translation_m=(0.1, 0.0, -0.05)))
    try:
        t_s, expected, _ = rig.scan()
        await rig.pump(source, lambda: source.scans >= 1)
        cloud = source.latest
        assert cloud is not None and cloud.coverage is None and source.stats.packets == 64
        assert cloud.mount.translation_m == (0.1, 0.0, -0.05)
        assert cloud.points_sensor.shape == expected.shape and cloud.points_sensor.dtype == np.float32
        # the SDK's lookup table gives back what was cast, to the range field's millimetre
        assert close(cloud.points_sensor, expected)
        # stamped on the sensor's own clock (7.25 s ahead), converted: the first column's capture time
        assert abs(cloud.capture_time_s - t_s) < 0.05
    finally:
        source.close()


async def test_lost_packets_leave_their_sectors_missing(mission, tmp_path):
    from perception.cloud import sector_of

    rig = Rig(mission, tmp_path, loss=0.1)
    source = await rig.open()
    try:
        sent, seen = [], []
        for _ in range(10):  # a sensor's stream: a scan every 0.1 s
            t_s, _, ranges = rig.scan()
            sent.append((t_s, ranges, list(rig.link.last_dropped)))
            end = time.monotonic() + 0.1
            while time.monotonic() < end:
                rig.link.poll()
                await asyncio.sleep(0.002)
                if source.scans > len(seen):
                    seen.append(source.latest)
        partial = None
        for cloud in seen[1:]:  # the first frame sets the sensor clock's offset
            if cloud is not None and cloud.coverage is not None:
                # the scan it is (a frame whose last packet was lost completes with the next one's first)
                partial = next(((cloud, r, lost) for t, r, lost in sent if abs(cloud.capture_time_s - t) < 0.045), None)
                break
        assert partial is not None, (source.stats, [c.capture_time_s for c in seen if c], [t for t, _, _ in sent])
        cloud, ranges, lost = partial
        assert cloud.coverage is not None and cloud.coverage.sector_count == 64 and 0 < len(cloud.coverage.missing) < 64
        # what arrived is the scan less the lost packets' columns, in the sensor's order
        pixels = np.isfinite(ranges).reshape(32, 1024)
        arrived = pixels.copy()
        for k in lost:
            arrived[:, k * 16 : (k + 1) * 16] = False
        d = rig.link.directions_sensor.reshape(32, 1024, 3)
        r = ranges.reshape(32, 1024)
        assert close(cloud.points_sensor, d[arrived] * r[arrived, None])
        # and every lost point's sector is named missing (perception.sectors remembers it, not this scan's)
        gone = pixels & ~arrived
        lost_points = (d[gone] * r[gone, None]).astype(np.float32)
        assert np.isin(sector_of(lost_points, 64), cloud.coverage.missing).all()
    finally:
        source.close()


@pytest.mark.parametrize("seed", [5, 6, 7])
async def test_garbage_datagrams_neither_crash_nor_steer(mission, tmp_path, seed):
    """Datagrams of every size, and many of exactly a packet's size (LEGACY packets carry no serial and no
    checksum: those parse as packets), from the sensor's own address: no scan comes of them, the flood does
    not starve the sensor's next scan, and that scan is exact."""
    rig = Rig(mission, tmp_path)
    source = await rig.open()
    rng = np.random.default_rng(seed)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        packet_size = len(rig.link._packets(np.full(32 * 1024, 2.0), 0.0)[0])
        sizes = [0, 1, 17, 100, 1500, packet_size - 1, packet_size + 1, 9000, 60000] * 5 + [packet_size] * 300
        for k, size in enumerate(sizes):
            sock.sendto(rng.integers(0, 256, size, dtype=np.uint8).tobytes(), ("127.0.0.1", rig.lidar_port))
            if k % 50 == 0:
                await asyncio.sleep(0.005)
        await asyncio.sleep(0.3)
        assert source.scans == 0 and source.latest is None and source.stats.bad_packets >= 290, source.stats
        _, expected, _ = rig.scan()
        await rig.pump(source, lambda: source.scans >= 1)
        rig.scan()  # the next one completes the first should a garbage packet have joined it
        await rig.pump(source, lambda: source.scans >= 1 and source.latest.coverage is None)
        cloud = source.latest
        assert cloud is not None and cloud.coverage is None, source.stats
        assert close(cloud.points_sensor, expected) and source._thread.is_alive()
    finally:
        sock.close()
        source.close()


def test_the_lookup_table_is_ouster_s_frames():
    """From Ouster's published conventions, not from this code: column 0 looks backwards (the lidar frame's +x
    faces the connector, the sensor frame's +x the front) and the columns sweep clockwise seen from above,
    so a quarter of the way round the beam looks to the left; row 0 is the top beam."""
    from flight.cloud_ouster import lut_frd

    client = ouster_client()
    info = client.SensorInfo(emulated_metadata(LidarConfig.from_mission(
        with_sensor(load_mission(MISSIONS_DIR / "five_obstacles.yaml"), "ouster-os1-64"))))  # fmt: skip
    d, o = lut_frd(info)
    assert d[32, 0, 0] < -0.99  # backwards (FRD x)
    assert d[32, 256, 1] < -0.99  # left (FRD y < 0)
    assert d[32, 768, 1] > 0.99  # right
    assert d[0, 0, 2] < 0.0 and d[63, 0, 2] > 0.0  # row 0 up (FRD z < 0), the last row down
    assert np.abs(o).max() < 1e-9


@pytest.mark.parametrize(
    "change, words",
    [
        (
            lambda d: d["lidar_intrinsics"].update(
                lidar_to_sensor_transform=[-100.0, 0, 0, 0, 0, -100.0, 0, 0, 0, 0, 100.0, 0, 0, 0, 0, 1]
            ),
            "do not keep distances",
        ),
        (lambda d: d["beam_intrinsics"].update(beam_azimuth_angles=[1e300] * 32), "azimuth angles"),
        (lambda d: d["beam_intrinsics"].update(beam_azimuth_angles=[0.0] * 31), "beam_azimuth_angles"),
        (
            lambda d: d["beam_intrinsics"].update(
                beam_to_lidar_transform=[1, 0, 0, 5000.0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
            ),
            "more than 0.2 m",
        ),
        (
            lambda d: d["lidar_intrinsics"].update(
                lidar_to_sensor_transform=[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 900.0, 0, 0, 0, 1]
            ),
            "more than 0.2 m",
        ),
    ],
    ids=["scaled", "azimuth-huge", "azimuth-count", "beam-origin-far", "sensor-origin-far"],
)
def test_a_metadata_file_that_would_misplace_every_point_is_refused(mission, tmp_path, change, words):
    data = json.loads(emulated_metadata(LidarConfig.from_mission(mission)))
    change(data)
    path = tmp_path / "hostile.json"
    path.write_text(json.dumps(data))
    with pytest.raises(OusterMetadataError, match=words):
        load_metadata(path)


async def test_a_sensor_that_restarts_its_clock_is_followed(mission, tmp_path, monkeypatch):
    rig = Rig(mission, tmp_path)
    source = await rig.open()
    try:
        rig.scan()
        await rig.pump(source, lambda: source.scans >= 1)
        monkeypatch.setattr("sitl.ouster_link.SENSOR_CLOCK_AHEAD_S", SENSOR_CLOCK_AHEAD_S - 5.0)  # rebooted
        await asyncio.sleep(0.05)
        t_s, _, _ = rig.scan()
        await rig.pump(source, lambda: source.scans >= 2)
        assert source.stats.clock_resets == 1
        assert abs(source.latest.capture_time_s - t_s) < 0.05
    finally:
        source.close()


async def test_a_recorded_pcap_replayed_is_flown_on(mission, tmp_path):
    """The emulated sensor's packets recorded with the SDK's pcap writer, read back with its pcap reader and
    replayed over UDP at their recorded pace, as a recorded flight's pcap is: the same scans come out."""
    from ouster.sdk import pcap

    client = ouster_client()
    rig = Rig(mission, tmp_path)
    info = load_metadata(rig.metadata)
    scans, packets = [], []
    for k in range(3):
        ranges = rig.lidar.measure_ranges(POSE[0] + np.array([0.3 * k, 0.0, 0.0]), POSE[1], 0.0)
        for j, buf in enumerate(rig.link._packets(ranges, 100.0 + 0.1 * k)):
            p = client.LidarPacket(client.PacketFormat(info))
            p.buf[:] = np.frombuffer(buf, dtype=np.uint8)
            p.host_timestamp = int((1000.0 + 0.1 * k + 0.1 * (j + 1) / 64) * 1e9)
            packets.append(p)
        hit = np.isfinite(ranges)
        scans.append(rig.link.directions_sensor[hit] * ranges[hit, None])
    path = tmp_path / "flight.pcap"
    assert pcap.record(packets, str(path), lidar_port=7502) == 3 * 64
    source = await rig.open()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    seen = []
    try:
        replay = client_packets(path, info)
        start, first = time.monotonic(), None
        for ts_ns, buf in replay:
            first = ts_ns if first is None else first
            while time.monotonic() - start < (ts_ns - first) * 1e-9:
                await asyncio.sleep(0.001)
            sock.sendto(buf, ("127.0.0.1", rig.lidar_port))
            if source.scans > len(seen):
                seen.append(source.latest.points_sensor.copy())
            await asyncio.sleep(0)
        end = time.monotonic() + 1.0
        while len(seen) < 3 and time.monotonic() < end:
            await asyncio.sleep(0.01)
            if source.scans > len(seen):
                seen.append(source.latest.points_sensor.copy())
        assert len(seen) == 3, source.stats
        for got, want in zip(seen, scans, strict=True):
            assert close(got, want)
    finally:
        sock.close()
        source.close()


def client_packets(path, info):
    """(host timestamp ns, bytes) of each lidar packet of a pcap, through the SDK's pcap reader."""
    from ouster.sdk._bindings.pcap import PcapPacketSource

    source = PcapPacketSource(str(path), sensor_info=[info])
    try:
        out = []
        for _, packet in source:
            out.append((int(packet.host_timestamp), packet.buf.tobytes()))
        return out
    finally:
        source.close()


def flight_cli(*args, timeout=60):
    return subprocess.run(
        [str(DUALTRACK.parent / "python"), "-m", "flight", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.parametrize(
    "args, words",
    [
        (["--cloud", "ouster:127.0.0.1"], "an Ouster's lidar packets carry no MAC"),
        (
            [
                "--cloud",
                "ouster:127.0.0.1",
                "--insecure-cloud",
                "--ouster-lidar-port",
                "7502",
                "--ouster-imu-port",
                "7502",
            ],
            "two ports",
        ),
        (["--cloud", "ouster:-x", "--insecure-cloud"], "expected ouster:HOST"),
        (["--insecure-cloud", "--ouster-metadata", "m.json"], "only with --cloud ouster:HOST"),
        (
            ["--cloud", "ouster:127.0.0.1", "--insecure-cloud", "--zenoh-listen", "tcp/127.0.0.1:7447"],
            "only with --cloud zenoh:KEY",
        ),
    ],
    ids=["no-insecure", "one-port", "bad-host", "metadata-without-ouster", "zenoh-options"],
)
def test_the_flight_process_refuses_a_bad_ouster_setup(args, words):
    result = flight_cli("--mission", str(MISSIONS_DIR / "five_obstacles.yaml"), *args)
    assert result.returncode == 2 and words in result.stderr, result.stderr[-2000:]


def test_a_missing_metadata_file_is_said_before_the_vehicle_is_touched(tmp_path):
    result = flight_cli(
        "--mission", str(MISSIONS_DIR / "five_obstacles.yaml"), "--cloud", "ouster:127.0.0.1", "--insecure-cloud",
        "--ouster-metadata", str(tmp_path / "absent.json"), "--log", str(tmp_path / "log"),
    )  # fmt: skip
    assert result.returncode != 0 and "cannot read the sensor's metadata" in result.stdout + result.stderr


def test_the_sitl_and_fly_refuse_a_sensor_no_ouster_has(tmp_path):
    sitl = subprocess.run(
        [str(DUALTRACK), "sitl", str(MISSIONS_DIR / "five_obstacles.yaml"), "--cloud", "ouster:127.0.0.1:7502"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert sitl.returncode == 2 and "needs --ouster-metadata" in sitl.stderr
    fly = subprocess.run(
        [str(DUALTRACK), "fly", str(MISSIONS_DIR / "five_obstacles.yaml"), "--cloud-transport", "ouster",
         "--out", str(tmp_path / "run")],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert fly.returncode == 2 and "is not an Ouster's" in fly.stderr and not (tmp_path / "run").exists()


def test_dualtrack_fly_reaches_the_goal_over_ouster_packets(tmp_path):
    out = tmp_path / "run"
    cmd = [str(DUALTRACK), "fly", str(MISSIONS_DIR / "five_obstacles.yaml"), "--fdm", "simple"]
    cmd += ["--cloud-transport", "ouster", "--sensor", "ouster-os0-64", "--out", str(out)]
    result = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "fly: five_obstacles: SUCCESS" in result.stdout and "ouster clouds:" in result.stdout
    flight_out = (out / "flight_output.txt").read_text()
    assert "an Ouster's lidar packets on port" in flight_out
    assert json.loads((out / "ouster-metadata.json").read_text())["sensor_info"]["prod_line"] == "OS-0-64"
    replay = subprocess.run(
        [str(DUALTRACK), "replay", str(out / "flight.mcap")], cwd=REPO, capture_output=True, text=True, timeout=240
    )
    assert replay.returncode == 0 and "every step agrees" in replay.stdout, replay.stdout[-2000:]
