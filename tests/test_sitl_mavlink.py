"""The SITL as PX4 on the wire: a raw MAVLink 2 client (pymavlink) checks streams, commands, modes,
parameters and failsafes, over UDP loopback on free ports."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl.px4 import DEFAULT_STREAMS_HZ, Mode
from sitl.truth_log import read_truth
from tests.conftest import BROKEN_DIR, DUALTRACK, MISSIONS_DIR
from tests.sitl_support.harness import MavClient, free_udp_port, start_sitl

M = mavlink


@pytest.fixture
def vehicle():
    running = start_sitl(fdm="simple")
    client = MavClient(running.mavlink_port)
    assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 5.0) is not None
    yield running, client
    client.close()
    running.stop()


def heartbeat_mode(client, since=None, timeout_s=3.0):
    hb = client.wait_for(lambda m: m.get_type() == "HEARTBEAT", timeout_s, since=since)
    return None if hb is None else (hb.custom_mode, hb.base_mode)


def take_off(client, height_m=2.5):
    ack, _ = client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    ack, _ = client.command(M.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 7)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert (
        client.wait_for(
            lambda m: (
                m.get_type() == "HEARTBEAT"
                and m.custom_mode == Mode.LOITER.custom_mode
                and m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
            ),
            15.0,
        )
        is not None
    )


def test_heartbeat_says_px4_quadrotor(vehicle):
    _, client = vehicle
    hb = client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 3.0)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.type == M.MAV_TYPE_QUADROTOR
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.custom_mode == (4 << 16) | (3 << 24)  # AUTO.LOITER, as PX4 boots without RC
    assert hb.system_status == M.MAV_STATE_STANDBY
    assert hb.get_header().mlen and hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 frames


def test_streams_at_px4_onboard_rates(vehicle):
    _, client = vehicle
    window = 4.0
    start = time.monotonic()
    client.pump(window)
    counts: dict[str, int] = {}
    for t, msg in client.received:
        if t >= start:
            counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
    for msg_id, hz in DEFAULT_STREAMS_HZ.items():
        name = M.mavlink_map[msg_id].msgname
        expected = hz * window
        if expected < 3:  # 0.5 Hz streams: at least one in the window
            assert counts.get(name, 0) >= 1, name
        else:
            assert 0.6 * expected <= counts.get(name, 0) <= 1.3 * expected + 1, (name, counts.get(name), expected)


def test_set_message_interval_and_request_message(vehicle):
    _, client = vehicle
    ack, _ = client.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 100_000)  # 10 Hz
    assert ack.result == M.MAV_RESULT_ACCEPTED
    ack, _ = client.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_BATTERY_STATUS, -1)  # off
    assert ack.result == M.MAV_RESULT_ACCEPTED
    client.pump(0.3)
    start = time.monotonic()
    client.pump(3.0)
    types = [m.get_type() for t, m in client.received if t >= start]
    assert 20 <= types.count("ATTITUDE") <= 40
    assert types.count("BATTERY_STATUS") == 0

    ack, _ = client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    version = client.wait_for(lambda m: m.get_type() == "AUTOPILOT_VERSION", 2.0, since=start)
    assert version.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert version.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert version.flight_sw_version >> 24 == 1
    ack, _ = client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    home = client.wait_for(lambda m: m.get_type() == "HOME_POSITION", 2.0, since=start)
    assert home.latitude == pytest.approx(473977420, abs=2)


def test_every_command_is_acked_quickly_and_retries_are_harmless(vehicle):
    running, client = vehicle
    for _ in range(2):  # MAVSDK re-sends a command whose ACK it missed
        ack, latency = client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result == M.MAV_RESULT_ACCEPTED and latency < 0.5
    assert [e.kind for e in running.sim.px4.events].count("armed") == 1
    ack, latency = client.command(31999)  # a command PX4 does not know
    assert ack.result == M.MAV_RESULT_UNSUPPORTED and latency < 0.5
    ack, _ = client.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 1)  # MANUAL: no RC
    assert ack.result == M.MAV_RESULT_DENIED
    for _ in range(2):
        ack, latency = client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
        assert ack.result == M.MAV_RESULT_ACCEPTED and latency < 0.5
    assert not running.sim.px4.armed


def test_offboard_is_refused_without_setpoints_then_accepted(vehicle):
    _, client = vehicle
    offboard = (M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    ack, _ = client.command(*offboard)
    assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED
    client.stream_velocity(0.25, 0, 0, 0)
    ack, _ = client.command(*offboard)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    since = time.monotonic()
    assert client.wait_for(
        lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == Mode.OFFBOARD.custom_mode, 3.0, since=since
    )


@pytest.mark.parametrize(("action", "expected"), [(0, Mode.POSCTL), (4, Mode.LAND), (5, Mode.LOITER)])
def test_offboard_loss_failsafe(vehicle, action, expected):
    running, client = vehicle
    client.send(
        client.mav.param_set_encode(
            1, 1, b"COM_OBL_RC_ACT", struct.unpack("<f", struct.pack("<i", action))[0], M.MAV_PARAM_TYPE_INT32
        )
    )
    take_off(client)
    client.stream_velocity(0.5, 0.5, 0, 0)
    ack, _ = client.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    stopped = time.monotonic()  # the setpoint stream stops here
    text = client.wait_for(
        lambda m: m.get_type() == "STATUSTEXT" and "offboard signal lost" in m.text, 3.0, since=stopped
    )
    assert text is not None and text.severity == M.MAV_SEVERITY_CRITICAL
    assert 0.8 <= time.monotonic() - stopped <= 2.0  # COM_OF_LOSS_T = 1 s
    assert client.wait_for(
        lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == expected.custom_mode, 3.0, since=stopped
    )
    assert running.sim.px4.mode == expected
    assert any(e.kind == "failsafe" for e in running.sim.px4.events)


def test_setpoints_in_body_frame_turn_with_the_heading_and_other_frames_are_refused(vehicle):
    running, client = vehicle
    take_off(client)
    client.stream_velocity(0.5, 0, 0, 0, yaw_rad=np.pi / 2)  # a setpoint stream, facing east
    client.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    client.stream_velocity(3.0, 0, 0, 0, yaw_rad=np.pi / 2)  # turn to face east
    p0 = running.sim.px4.state.position_ned.copy()
    client.stream_velocity(2.0, 1.0, 0, 0, frame=M.MAV_FRAME_BODY_NED, yaw_rad=np.pi / 2)  # "forward"
    moved = running.sim.px4.state.position_ned - p0
    assert moved[1] > 1.0 and abs(moved[0]) < 0.3  # "forward" is east now
    since = time.monotonic()
    client.setpoint_velocity(1, 0, 0, frame=M.MAV_FRAME_GLOBAL)
    refusal = client.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "unsupported" in m.text, 2.0, since=since)
    assert refusal is not None
    assert running.sim.px4.dropped_setpoints >= 1


def test_params_are_bytewise_and_every_set_is_echoed(vehicle):
    running, client = vehicle
    start = time.monotonic()
    client.send(client.mav.param_request_read_encode(1, 1, b"COM_OBL_RC_ACT", -1))
    value = client.wait_for(
        lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OBL_RC_ACT", 2.0, since=start
    )
    assert value.param_type == M.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", value.param_value))[0] == 0
    client.send(client.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 0.5, M.MAV_PARAM_TYPE_REAL32))
    echo = client.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OF_LOSS_T", 2.0, since=start)
    assert echo.param_value == pytest.approx(0.5)
    client.send(client.mav.param_request_list_encode(1, 1))
    client.pump(1.0)
    listed = {m.param_id for t, m in client.received if t >= start and m.get_type() == "PARAM_VALUE"}
    assert len(listed) == len(running.sim.px4.params)


def test_auto_disarm_when_armed_without_taking_off(vehicle):
    running, client = vehicle
    client.send(client.mav.param_set_encode(1, 1, b"COM_DISARM_PRFLT", 1.0, M.MAV_PARAM_TYPE_REAL32))
    client.pump(0.2)
    ack, _ = client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    armed_at = time.monotonic()
    hb = client.wait_for(
        lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED,
        4.0,
        since=armed_at + 0.5,
    )
    assert hb is not None
    assert 0.9 <= time.monotonic() - armed_at <= 3.5
    assert "auto disarm" in running.sim.px4.events[-1].text


def test_garbage_on_the_socket_changes_nothing(vehicle):
    running, client = vehicle
    rng = np.random.default_rng(1)
    for _ in range(300):
        client.send_raw(rng.bytes(int(rng.integers(1, 300))))
    client.send_raw(b"\xfd" * 40)  # a storm of MAVLink 2 start bytes
    ack, latency = client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == M.MAV_RESULT_ACCEPTED and latency < 0.5
    assert running.thread.is_alive()
    start = time.monotonic()
    client.send(client.mav.ping_encode(123456, 7, 0, 0))
    pong = client.wait_for(lambda m: m.get_type() == "PING", 2.0, since=start)
    assert (pong.time_usec, pong.seq, pong.target_system) == (123456, 7, 245)


def test_collision_ends_the_flight_as_a_crash(tmp_path):
    running = start_sitl("curriculum_cva_cylinders_010", fdm="simple", log_dir=str(tmp_path / "truth"))
    client = MavClient(running.mavlink_port)
    try:
        assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 5.0)
        take_off(client, 2.5)
        client.stream_velocity(0.5, 0.0, 0.0, 0.0)
        client.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
        start = time.monotonic()
        crash = None
        while crash is None and time.monotonic() - start < 6.0:  # towards the cylinder at (0.5, 0.4)
            client.setpoint_velocity(0.5, 0.4, 0.0)
            crash = client.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "Collision" in m.text, 0.05, since=start)
        assert crash is not None and crash.severity == M.MAV_SEVERITY_EMERGENCY
        hb = client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 2.0, since=time.monotonic())
        assert hb.system_status == M.MAV_STATE_EMERGENCY and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        ack, _ = client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result == M.MAV_RESULT_DENIED
    finally:
        client.close()
        running.stop()
    truth = read_truth(tmp_path / "truth")
    assert truth.crashed
    assert truth.clearance_m.min() < 0.25
    assert len(truth.t_s) > 100 and np.all(np.diff(truth.t_s) > 0)
    assert truth.meta["mission"] == "curriculum_cva_cylinders_010"


def test_dualtrack_sitl_command_runs_and_stops_cleanly(tmp_path):
    port, cloud = free_udp_port(), free_udp_port()
    client = MavClient(port)
    proc = subprocess.Popen(
        [
            str(DUALTRACK),
            "sitl",
            str(MISSIONS_DIR / "five_obstacles.yaml"),
            "--fdm",
            "simple",
            "--mavlink",
            f"udpout://127.0.0.1:{port}",
            "--cloud",
            f"udpout://127.0.0.1:{cloud}",
            "--log",
            str(tmp_path / "log"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 20.0) is not None
        assert client.vehicle[1] != port  # sent from a bound port of its own, as PX4 SITL does
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        client.close()
    assert (tmp_path / "log" / "truth.csv").stat().st_size > 100


@pytest.mark.parametrize(
    "args", [["--mavlink", "tcp://1.2.3.4:5"], ["--fdm", "xplane"], ["--mavlink-loss", "1.5"], ["--wind-mps", "1,2"]]
)
def test_dualtrack_sitl_bad_input_exits_2(args):
    out = subprocess.run(
        [str(DUALTRACK), "sitl", str(MISSIONS_DIR / "five_obstacles.yaml"), *args],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2, out.stderr
    assert "error" in out.stderr.lower()


def test_dualtrack_sitl_bad_mission_exits_2():
    out = subprocess.run(
        [str(DUALTRACK), "sitl", str(BROKEN_DIR / "nan_number.yaml")],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ},
    )
    assert out.returncode == 2 and "finite number" in out.stderr


def test_commands_for_other_components_are_not_answered(vehicle):
    """A command for a camera (component 100) is the camera's to answer, not the autopilot's."""
    _, client = vehicle
    sent = time.monotonic()
    client.send(client.mav.command_long_encode(1, 100, M.MAV_CMD_REQUEST_MESSAGE, 0, 259, 0, 0, 0, 0, 0, 0))
    assert client.wait_for(lambda m: m.get_type() == "COMMAND_ACK", 0.7, since=sent) is None
    ack, _ = client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
    assert ack.result == M.MAV_RESULT_ACCEPTED
