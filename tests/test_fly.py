"""`dualtrack fly` and `dualtrack replay` as real processes over loopback, no mocks: a short mission flown end
to end (the SITL and the flight process as two children) gives the metrics, the MCAP log and the plot;
its log replays exactly, a perturbed model diverges, and bad input is refused with status 2 before
anything starts.

The policies are the analytic stand-ins of tests/policy_standins.py (the shipped files may change); the
mission is curriculum_trt_lines (a 6.7 m line at 1 m/s from a 2 m start, empty world), on the fast
`simple` vehicle model.
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flight.log.reader import read_log
from policies.observations import ObservationConfig
from policies.training.export import export_actor
from sitl.harness.metrics import RUN_KEYS
from tests.conftest import BROKEN_DIR, DUALTRACK, MISSIONS_DIR, REPO
from tests.policy_standins import Sidestep, TrackAhead, standin_policies

MISSION_FILE = MISSIONS_DIR / "curriculum_trt_lines.yaml"


def dualtrack(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    cmd = [str(DUALTRACK)] if DUALTRACK.exists() else [sys.executable, "-m", "flight.cli.main"]
    return subprocess.run([*cmd, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout_s)


def processes_mentioning(text: str) -> list[str]:
    """Command lines of the live processes (other than this one) that mention `text`."""
    found = []
    try:
        import psutil
    except ImportError:
        psutil = None
    if psutil is not None:
        for p in psutil.process_iter(["pid", "cmdline", "status"]):
            cmd = " ".join(p.info["cmdline"] or [])
            if p.info["pid"] != os.getpid() and text in cmd and p.info["status"] != psutil.STATUS_ZOMBIE:
                found.append(f"{p.info['pid']}: {cmd}")
        return found
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit() and int(proc.name) != os.getpid():
            try:
                cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if text in cmd:
                found.append(f"{proc.name}: {cmd}")
    return found


class ScaledTrackAhead(TrackAhead):
    """The trt stand-in with its action scaled by 0.9: a slightly different policy."""

    def forward(self, obs):
        return 0.9 * super().forward(obs)


@pytest.fixture(scope="module")
def standins(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("standins")
    standin_policies(folder, ObservationConfig())
    return folder


@pytest.fixture(scope="module")
def perturbed(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("perturbed")
    config = ObservationConfig()
    export_actor(ScaledTrackAhead(), folder / "trt.onnx", "trt", config, {"test": "analytic x 0.9"})
    export_actor(Sidestep(), folder / "cva.onnx", "cva", config, {"test": "analytic"})
    return folder


@pytest.fixture(scope="module")
def flown(tmp_path_factory, standins):
    """One `dualtrack fly` of the mission: (the finished process, its output folder)."""
    out = tmp_path_factory.mktemp("fly") / "run"
    result = dualtrack(
        "fly", str(MISSION_FILE), "--fdm", "simple", "--models", str(standins), "--out", str(out), timeout_s=150.0
    )
    return result, out


def test_fly_flies_the_mission_and_writes_log_plot_and_metrics(flown):
    result, out = flown
    assert result.returncode == 0, result.stdout + result.stderr
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert set(metrics) == set(RUN_KEYS)  # DESIGN.md's metrics plus mission, agent and seed: exactly
    assert metrics["success"] is True and metrics["collided"] is False
    assert metrics["mission"] == "curriculum_trt_lines" and metrics["agent"] == "dual" and metrics["seed"] == 0
    assert 6.0 < metrics["L_traj_m"] < 8.0 and 5.0 < metrics["T_exec_s"] < 30.0 and metrics["M_dev_m"] < 0.5
    assert metrics["min_clearance_m"] is None  # an empty world
    assert metrics["step_ms_p50"] > 0.0 and metrics["step_ms_p99"] >= metrics["step_ms_p50"]
    assert (out / "trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "sitl" / "truth.csv").exists()
    log = read_log(out / "flight.mcap")
    assert log.complete and log.messages["/brain/decision"] and log.dualtrack["git_revision"]
    for name in ("flight.mcap", "trajectory.png", "timeseries.png", "metrics.json"):
        assert str(out / name) in result.stdout  # the summary says where everything is
    assert (out / "timeseries.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "SUCCESS" in result.stdout and "L_traj" in result.stdout and "min clearance" in result.stdout
    assert processes_mentioning(str(out)) == []  # both children ended


def test_its_log_records_the_vehicles_clock_three_ways_and_they_agree(flown):
    """Unix time less PX4's boot clock, for laying a ULog beside the log: from the ticks (the stamps' least
    latency), from TIMESYNC's two-way offset, and from PX4's own SYSTEM_TIME: within a few milliseconds; and
    the vehicle's pose stamped when PX4 measured it, a little before the tick that logged it."""
    _, out = flown
    log = read_log(out / "flight.mcap")
    clocks = {k: float(v) for k, v in log.metadata["clocks"].items()}
    ticks = clocks["unix_minus_vehicle_boot_s"]
    # (a loaded machine stretches each: the SITL drops a backlog of steps, the stamps' latency grows)
    assert abs(clocks["unix_minus_vehicle_boot_timesync_s"] - ticks) < 0.05
    assert abs(clocks["px4_unix_minus_boot_s"] - ticks) < 0.05  # SYSTEM_TIME's boot clock is in whole ms
    assert 0.0 < clocks["timesync_best_round_trip_s"] < 0.05
    poses = log.messages["/vehicle/pose"]
    ages = [(m.log_time_ns - (m.data["timestamp"]["sec"] * 10**9 + m.data["timestamp"]["nsec"])) * 1e-9 for m in poses]
    assert min(ages) >= 0.0 and float(np.median(ages)) < 0.05 and max(ages) > 0.0


def test_the_shipped_foxglove_layout_shows_what_the_log_holds(flown):
    """Every topic and message path of docs/foxglove/dualtrack-flight.json is in a flight's log (a path
    /topic.field[i] resolves to a number, a string or a bool in its messages)."""
    import re

    _, out = flown
    log = read_log(out / "flight.mcap")
    layout = json.loads((REPO / "docs" / "foxglove" / "dualtrack-flight.json").read_text())
    topics, paths = set(), []

    def walk(node):
        if isinstance(node, dict):
            for key, value in node.items():
                if key == "topics" and isinstance(value, dict):
                    topics.update(value)
                elif key == "topicToRender":
                    topics.add(value)
                elif key == "value" and isinstance(value, str) and value.startswith("/"):
                    paths.append(value)
                walk(value)
        elif isinstance(node, list):
            for item in node:
                walk(item)

    walk(layout)
    assert {"/scene", "/lidar/points", "/vehicle/pose", "/log"} <= topics and len(paths) >= 10
    for topic in topics:
        assert log.messages.get(topic), f"{topic}: not in the log"
    for path in paths:
        topic, _, rest = path.partition(".")
        values = []
        for message in log.messages[topic]:
            value = message.data
            for name, index in re.findall(r"([A-Za-z_]\w*)(?:\[(\d+)\])?", rest):
                value = value[name] if isinstance(value, dict) and name in value else None
                if index and value is not None:
                    value = value[int(index)]
            values.append(value)
        assert all(isinstance(v, (int, float, str, bool)) for v in values), f"{path}: {values[:3]}"


def test_its_log_replays_exactly(flown):
    _, out = flown
    result = dualtrack("replay", str(out / "flight.mcap"))
    assert result.returncode == 0, result.stdout + result.stderr
    assert "every step agrees" in result.stdout


def test_a_log_cut_short_replays_up_to_its_last_chunk(flown, tmp_path):
    """What a process killed mid-flight leaves: the file without its end (no footer, a torn record)."""
    _, out = flown
    data = (out / "flight.mcap").read_bytes()
    cut = tmp_path / "flight.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    result = dualtrack("replay", str(cut))
    assert result.returncode == 1, result.stdout + result.stderr  # a log cut short never passes
    assert "cut short" in result.stdout and "truncated" in result.stderr and "every step agrees" not in result.stdout


def test_a_perturbed_model_diverges(flown, perturbed):
    _, out = flown
    result = dualtrack("replay", str(out), "--models", str(perturbed))
    assert result.returncode == 1, result.stdout + result.stderr
    text = result.stdout
    # The climb's Brain.transit steps fly no policy and agree; the first tracking step is the first to differ.
    from flight.log.reader import read_flight_log

    first_tracking = next(i for i, s in enumerate(read_flight_log(out)) if s.transit_target_ned is None)
    assert first_tracking > 0
    assert f"first divergence at Brain step {first_tracking}" in text and "logged:" in text and "replayed:" in text
    assert "steps differ" in text  # the summary of how many


def test_replay_tolerance_admits_small_differences(flown, perturbed):
    _, out = flown
    result = dualtrack("replay", str(out), "--models", str(perturbed), "--tolerance", "10")
    assert result.returncode == 0, result.stdout + result.stderr  # same acting policy, setpoints within 10 m/s


def test_a_bad_mission_exits_2_before_anything_starts(tmp_path, standins):
    out = tmp_path / "never"
    for args, expected in (
        ([str(BROKEN_DIR / "frame_not_ned.yaml")], "invalid mission"),
        ([str(MISSION_FILE), "--mavlink-loss", "1.5"], "loss must be in [0, 1)"),
        ([str(MISSION_FILE), "--models", str(tmp_path)], "invalid policy"),
    ):
        result = dualtrack("fly", *args, "--fdm", "simple", "--out", str(out), timeout_s=60.0)
        assert result.returncode == 2, result.stdout + result.stderr
        assert expected in result.stderr
        assert not out.exists()  # nothing was started, not even the output folder
        assert processes_mentioning(str(out)) == []
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "flight.mcap").write_bytes(b"")
    result = dualtrack("fly", str(MISSION_FILE), "--models", str(standins), "--out", str(busy))
    assert result.returncode == 2 and "already holds a flight" in result.stderr
    assert processes_mentioning(str(busy)) == []


def test_replay_of_garbage_exits_2(tmp_path):
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(os.urandom(4096))
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for path in (garbage, empty, tmp_path / "missing.mcap", tmp_path):
        result = dualtrack("replay", str(path))
        assert result.returncode == 2, (path, result.stdout, result.stderr)
        assert "dualtrack replay: error" in result.stderr


def test_replay_refuses_an_mcap_that_is_not_a_flight_log(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel("/x", "json", w.register_schema("x", "jsonschema", b"{}"))
        w.add_message(cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    result = dualtrack("replay", str(path))
    assert result.returncode == 2 and "not a dualtrack flight log" in result.stderr


def test_the_example_companion_config_is_accepted_by_the_flight_process(tmp_path):
    from flight.keys import KeyFileError, load_key_file, new_key, write_key_file
    from flight.main import build_parser, resolve_settings

    config = str(REPO / "deploy" / "companion.yaml")
    if not Path("/etc/dualtrack/cloud.key").exists():  # the config names the cloud key's file on the companion
        with pytest.raises(KeyFileError, match="/etc/dualtrack/cloud.key"):
            resolve_settings(build_parser().parse_args(["--config", config]))
    key_file = write_key_file(tmp_path / "cloud.key", new_key())
    settings = resolve_settings(build_parser().parse_args(["--config", config, "--cloud-key-file", str(key_file)]))
    assert settings.cloud_key == load_key_file(key_file) and settings.mavlink_key is None
    assert (settings.autopilot_system_id, settings.autopilot_component_id) == (1, 1)
    assert settings.mavlink == "serial:///dev/ttyAMA0:921600" and settings.cloud == "udpin://127.0.0.1:15000"
    assert settings.mission.resolve() == (MISSIONS_DIR / "five_obstacles.yaml").resolve()
    assert settings.log_dir.parent == Path("/var/lib/dualtrack/flights") and "{" not in settings.log_dir.name
    assert settings.limits.stall_s == 0.2 and settings.land_timeout_s == 90.0


@pytest.mark.parametrize("sectors", [None, 36])
def test_the_example_cloud_sender_speaks_the_cloud_stream(tmp_path, sectors):
    from flight.cloud_wire import DEFAULT_SECTORS, VERSION, Reassembler, decode_datagram
    from perception.cloud import Coverage
    from tests.sitl_support.harness import CLOUD_KEY, write_cloud_key

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(10.0)
        port = sock.getsockname()[1]
        cmd = [sys.executable, str(REPO / "deploy" / "cloud_sender_example.py"), "--source", "stub", "--count", "3"]
        cmd += ["--rate", "20", "--boot-offset-s", "0", "--mount-translation", "0.1,0,-0.05"]
        cmd += ["--key-file", write_cloud_key(tmp_path)]
        cmd += [] if sectors is None else ["--sectors", str(sectors)]
        proc = subprocess.Popen([*cmd, "--to", f"udpout://127.0.0.1:{port}"], stdout=subprocess.DEVNULL)
        try:
            reassembler, clouds, first = Reassembler(CLOUD_KEY), [], None
            while len(clouds) < 3:  # no clock: each scan is delivered whole, or by the next one
                data = sock.recv(65535)
                first = first or data
                clouds += reassembler.feed(data)
        finally:
            assert proc.wait(20) == 0
    n = DEFAULT_SECTORS if sectors is None else sectors
    assert first[4] == VERSION == 3 and decode_datagram(first, CLOUD_KEY).sector_count == n  # signed, the sectors
    assert [c.scan_id for c in clouds] == [0, 1, 2] and all(len(c.points_sensor) > 1000 for c in clouds)
    assert all(c.coverage == Coverage(n, ()) for c in clouds)  # loopback loses nothing: every sector whole
    assert clouds[0].mount.translation_m == pytest.approx((0.1, 0.0, -0.05))
    stats = reassembler.stats
    assert stats.malformed == stats.wrong_version == stats.scans_partial == 0 and stats.scans_completed == 3


def test_fly_flies_another_sensor_and_its_mount_reaches_the_flight_log(tmp_path, standins):
    """`--sensor` goes to the SITL, which scans with it; the mount travels with every cloud to the flight process."""
    from flight.log.reader import read_clouds

    out = tmp_path / "run"
    sensor = "velodyne-vlp16,mount_rpy_deg=0:0:90,mount_translation_m=0.1:0:-0.05"
    result = dualtrack(
        "fly", str(MISSION_FILE), "--fdm", "simple", "--models", str(standins), "--out", str(out), "--sensor", sensor,
        timeout_s=150.0,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    clouds = read_clouds(out / "flight.mcap")
    assert len(clouds) > 50
    half = math.sqrt(0.5)
    for cloud in clouds:
        assert np.allclose(cloud.mount.translation_m, (0.1, 0.0, -0.05), atol=1e-6)  # float32 on the wire
        assert np.allclose(cloud.mount.quaternion_wxyz, (half, 0.0, 0.0, half), atol=1e-6)
    points = np.vstack([c.points_sensor for c in clouds[-10:]]).astype(float)
    elevation_deg = np.degrees(np.arcsin(-points[:, 2] / np.linalg.norm(points, axis=1)))
    assert (
        len(points) > 1000
    )  # an empty world: the ground only, seen by the beams below (and, tilted, just above) 0 deg
    # every return is on one of the VLP-16's beams, 2 deg apart at odd degrees, and no nearer than 0.5 m
    assert np.allclose(elevation_deg, 2.0 * np.round((elevation_deg - 1.0) / 2.0) + 1.0, atol=0.01)
    assert np.linalg.norm(points, axis=1).min() >= 0.5 - 1e-3
    # and to the flight process, whose decision core keeps the near field the VLP-16's 0.5 m hides; the log
    # records the option, and replay (which rebuilds the decision core from the log) decides as it flew
    log = read_log(out / "flight.mcap")
    assert log.meta["sensor"] == sensor and log.meta["brain_config"]["near_field"]["blind_m"] == 0.5
    # its +-15 deg leave the policy's outer rows blind: said before the flight, and kept in the log
    assert log.meta["sensor_blind_deg"] == [[-30.0, -18.0], [18.0, 30.0]]
    assert (
        "flight: warning: the sensor (-15 to 15 deg) leaves the policy blind from -30 to -18 deg and from +18"
        in (out / "flight_output.txt").read_text()
    )
    replay = dualtrack("replay", str(out / "flight.mcap"), "--models", str(standins), timeout_s=150.0)
    assert replay.returncode == 0 and "every step agrees" in replay.stdout and "differs" not in replay.stdout


def test_a_bad_sensor_option_exits_2_before_anything_starts(tmp_path, standins):
    for command in (
        ["fly", str(MISSION_FILE), "--models", str(standins), "--out", str(tmp_path / "r")],
        ["sitl", str(MISSION_FILE)],
    ):
        result = dualtrack(*command, "--sensor", "ouster-os9-64")
        assert result.returncode == 2 and result.stderr.startswith("error: invalid mission: --sensor: sensor.preset:")
        assert not (tmp_path / "r").exists()
    result = dualtrack("bench", str(MISSION_FILE), "--agents", "apf", "--sensor", "channels=0")
    assert result.returncode == 2
    assert "dualtrack bench: error: invalid sensor: --sensor: sensor.channels: expected a number >= 1" in result.stderr


def test_the_flights_time_series_come_from_its_log_and_truth(flown):
    """What timeseries.png draws: one sample per tracked decision, the command and the telemetry's velocity,
    the deviation from the reference at the logged reference time, and the true clearance."""
    from flight.cli.fly import evaluate, flight_timeseries
    from flight.mission import load_mission

    _, out = flown
    mission = load_mission(MISSION_FILE)
    series = flight_timeseries(mission, out, evaluate(mission, out, 0), None)
    decisions = [d for d in read_log(out / "flight.mcap").topic("/brain/decision") if d["acting"] != "transit"]
    assert 0.0 <= series.t_s[0] < 0.1 and np.all(np.diff(series.t_s) > 0.0)
    assert 0.8 * len(decisions) <= len(series.t_s) <= len(decisions)
    assert set(series.acting) <= {"trt", "cva", "hold"} and series.acting.count("trt") > 0.9 * len(series.acting)
    assert series.deviation_m[0] < 0.3 and series.deviation_m.max() < 1.0 and np.all(np.isinf(series.clearance_m))
    assert np.all(series.path_distance_m <= series.deviation_m + 1e-9)  # the path's nearest point, or q(t)
    assert series.path_distance_m.max() == pytest.approx(evaluate(mission, out, 0).metrics.M_dev_m, abs=0.1)
    along = series.command_ned[:, 0]
    assert 0.5 < np.median(along) < 1.5  # the 6.7 m line north at 1 m/s
    assert np.abs(series.velocity_ned[-20:, 0] - series.command_ned[-20:, 0]).max() < 0.5
    assert series.failure is None and not series.guarded.any() and not series.governed.any()


def test_the_sitls_tlog_reads_back_as_mavlink_with_times(flown):
    """DIR/vehicle.tlog, the SITL's MAVLink both ways, reads with pymavlink's tlog reader (what MAVExplorer and
    MAVProxy use; QGroundControl reads the same format): heartbeats, positions, the setpoints, in time order."""
    from pymavlink import mavutil

    result, out = flown
    assert str(out / "vehicle.tlog") in result.stdout
    log = mavutil.mavlink_connection(str(out / "vehicle.tlog"))
    kinds, stamps = {}, []
    while (msg := log.recv_match()) is not None:
        kinds[msg.get_type()] = kinds.get(msg.get_type(), 0) + 1
        stamps.append(msg._timestamp)
    assert kinds.get("HEARTBEAT", 0) > 20 and kinds.get("LOCAL_POSITION_NED", 0) > 100
    assert kinds.get("SET_POSITION_TARGET_LOCAL_NED", 0) > 100  # the flight process's setpoints, accepted
    assert kinds.get("BAD_DATA", 0) == 0
    assert np.all(np.diff(stamps) >= 0.0) and 5.0 < stamps[-1] - stamps[0] < 120.0
    assert abs(stamps[0] - (out / "vehicle.tlog").stat().st_mtime) < 300.0  # Unix time, not time since boot
