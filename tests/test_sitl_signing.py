"""MAVLink 2 signing on the SITL (security issue, part 1), as PX4 does it with a key set: every message it
sends is signed, and only validly signed messages are acted on; unsigned, badly signed and replayed ones are
dropped and counted. Clients: pymavlink's mavutil (setup_signing), and a raw socket for what a client
would not do on its own (no key, a wrong key, a replay, a forgery)."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import subprocess
import threading
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from flight.keys import describe, new_key, write_key_file
from flight.mission import load_mission
from sitl.runner import Simulator, SitlConfig, signing_timestamp_now
from tests.conftest import DUALTRACK, MISSIONS_DIR
from tests.sitl_support.harness import MavClient, free_udp_port, start_sitl

M = mavlink


def signature_ok(msg, key: bytes) -> bool:
    """Verify a received frame's signature ourselves, per the spec (not with pymavlink)."""
    frame = bytes(msg.get_msgbuf())
    return frame[2] & 0x01 == 1 and hashlib.sha256(key + frame[:-6]).digest()[:6] == frame[-6:]


def signed_client(port: int, key: bytes | None, link_id: int = 3) -> MavClient:
    """The harness's raw client, signing with `key` (None: unsigned) and verifying what it receives."""
    client = MavClient(port)
    if key is not None:
        client.mav.signing.secret_key = key
        client.mav.signing.sign_outgoing = True
        client.mav.signing.link_id = link_id
        client.mav.signing.timestamp = signing_timestamp_now()
    return client


@pytest.fixture
def key():
    return new_key()


@pytest.fixture
def signed_vehicle(key):
    running = start_sitl(fdm="simple", mavlink_key=key)
    yield running
    running.stop()


def test_a_client_with_the_key_is_answered_and_everything_it_hears_is_signed(signed_vehicle, key, monkeypatch):
    running = signed_vehicle
    # mavutil starts in MAVLink 1 and, at the first MAVLink 2 frame, swaps in a new parser without the
    # signing set up: start it in MAVLink 2 (as it would end up anyway) so that it verifies from the first.
    monkeypatch.setenv("MAVLINK20", "1")
    mavutil.set_dialect(mavutil.current_dialect)
    conn = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{running.mavlink_port}", source_system=245, source_component=190
    )
    conn.setup_signing(key, sign_outgoing=True)  # and it verifies: unsigned or badly signed frames are refused
    try:
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        assert hb is not None and hb.get_signed() and signature_ok(hb, key)
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)

        conn.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
        value = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=3)
        assert value is not None and value.param_id == "MIS_TAKEOFF_ALT" and value.get_signed()

        conn.mav.command_long_send(
            1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0
        )
        version = conn.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=3)
        assert version is not None and signature_ok(version, key)

        conn.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        end = time.monotonic() + 3
        ack = None
        while ack is None and time.monotonic() < end:
            m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
            if m is not None and m.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
                ack = m
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED and ack.get_signed()
        assert running.sim.px4.armed
        # Over two seconds of streams, every frame was signed and verified (pymavlink counts them).
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            conn.recv_match(blocking=True, timeout=0.2)
        received = conn.mav.signing.goodsig_count
        assert received > 50 and conn.mav.signing.badsig_count == 0 and conn.mav.signing.reject_count == 0
        assert running.sim.unsigned_messages == running.sim.bad_signatures == 0
    finally:
        conn.close()


@pytest.mark.parametrize("client_key", [None, "wrong"], ids=["unsigned", "wrong-key"])
def test_a_client_without_the_key_is_ignored_and_counted(signed_vehicle, client_key):
    running = signed_vehicle
    sim = running.sim
    client = MavClient(running.mavlink_port)  # it hears the vehicle (it does not verify), and sends with tx
    tx = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    if client_key is not None:
        tx.signing.secret_key, tx.signing.sign_outgoing = new_key(), True
        tx.signing.timestamp = signing_timestamp_now()
    try:
        assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0) is not None
        for _ in range(3):  # an ARM (forced), a parameter read and a PING: none is acted on, none answered
            for msg in (
                tx.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0, 0, 0),
                tx.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1),
                tx.ping_encode(1, 2, 0, 0),
            ):
                client.send_raw(msg.pack(tx))
        start = time.monotonic()
        client.pump(1.5)
        answers = [m.get_type() for t, m in client.received if t >= start]
        assert "ATTITUDE" in answers  # it hears the vehicle...
        assert not {"COMMAND_ACK", "PARAM_VALUE", "PING"} & set(answers)  # ...which does not hear it
        assert not sim.px4.armed and "armed" not in [e.kind for e in sim.px4.events]
        if client_key is None:
            assert sim.unsigned_messages == 9 and sim.bad_signatures == 0
        else:
            assert sim.bad_signatures == 9 and sim.unsigned_messages == 0
        # A MAVLink 1 frame cannot be signed at all: refused too.
        client.send_raw(tx.ping_encode(1, 2, 0, 0).pack(tx, force_mavlink1=True))
        client.pump(0.5)
        assert sim.unsigned_messages + sim.bad_signatures == 10
    finally:
        client.close()


def test_a_replayed_signed_message_is_refused(signed_vehicle, key):
    running = signed_vehicle
    sim = running.sim
    client = signed_client(running.mavlink_port, key)
    try:
        assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0) is not None
        arm = client.mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(
            client.mav
        )
        client.send_raw(arm)
        assert client.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.result == M.MAV_RESULT_ACCEPTED, 2.0)
        assert sim.px4.armed
        ack, _ = client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)  # disarm, freshly signed
        assert ack.result == M.MAV_RESULT_ACCEPTED and not sim.px4.armed

        start = time.monotonic()
        client.send_raw(arm)  # the same bytes again: same link, same timestamp
        client.pump(1.0)
        assert not any(m.get_type() == "COMMAND_ACK" for t, m in client.received if t >= start)
        assert not sim.px4.armed
        assert sim.bad_signatures == 1 and sim.replayed_messages == 1
        ack, _ = client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)  # the real link lives on
        assert ack.result == M.MAV_RESULT_ACCEPTED
    finally:
        client.close()


def test_a_forged_future_timestamp_does_not_lock_out_the_real_client(signed_vehicle, key):
    """pymavlink alone records a stream's timestamp before it checks the signature: one forged frame dated
    a year ahead would make every genuine one after it look like a replay. The SITL checks the signature
    first."""
    running = signed_vehicle
    sim = running.sim
    client = signed_client(running.mavlink_port, key, link_id=3)
    forger = signed_client(free_udp_port(), new_key(), link_id=3)  # same link id, system and component
    try:
        assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0) is not None
        ack, _ = client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        forger.vehicle = client.vehicle
        forger.mav.signing.timestamp = signing_timestamp_now() + 365 * 86400 * 100_000
        forger.send(forger.mav.ping_encode(1, 2, 0, 0))
        client.pump(0.3)
        assert sim.bad_signatures == 1
        ack, _ = client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        assert sim.replayed_messages == 0
    finally:
        forger.close()
        client.close()


def test_without_a_key_nothing_is_signed_and_unsigned_messages_are_answered():
    running = start_sitl(fdm="simple")
    client = MavClient(running.mavlink_port)
    try:
        hb = client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0)
        assert hb is not None and not hb.get_signed() and hb.get_msgbuf()[2] & 0x01 == 0
        ack, _ = client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        assert running.sim.unsigned_messages == running.sim.bad_signatures == 0
    finally:
        client.close()
        running.stop()


def test_udpin_with_a_key_admits_only_validly_signed_peers(key):
    port = free_udp_port()
    sim = Simulator(
        load_mission(MISSIONS_DIR / "curriculum_trt_lines.yaml"),
        SitlConfig(
            mavlink_url=f"udpin://127.0.0.1:{port}",
            cloud_url=f"udpout://127.0.0.1:{free_udp_port()}",
            fdm="simple",
            mavlink_key=key,
        ),
    )
    thread = threading.Thread(target=sim.run, daemon=True)
    thread.start()
    strangers = [signed_client(free_udp_port(), None), signed_client(free_udp_port(), new_key())]
    client = signed_client(free_udp_port(), key)
    try:
        for stranger in strangers:
            stranger.vehicle = ("127.0.0.1", port)
            stranger.send(stranger.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        client.vehicle = ("127.0.0.1", port)
        client.send(client.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        att = client.wait_for(lambda m: m.get_type() == "ATTITUDE", 5.0)
        assert att is not None and att.get_signed()
        assert sim.mav_link.peers == [client.sock.getsockname()]
        assert sim.unsigned_messages == 1 and sim.bad_signatures == 1
    finally:
        for c in [*strangers, client]:
            c.close()
        sim.stop()
        thread.join(10)


def test_the_key_is_never_in_the_truth_log_or_the_config_repr(tmp_path, key):
    running = start_sitl(fdm="simple", mavlink_key=key, log_dir=str(tmp_path / "truth"))
    try:
        assert key.hex() not in repr(running.sim.config)
        time.sleep(0.3)
    finally:
        running.stop()
    everything = b"".join(p.read_bytes() for p in (tmp_path / "truth").iterdir())
    assert key.hex().encode() not in everything and key not in everything
    meta = json.loads((tmp_path / "truth" / "meta.json").read_text())
    assert meta["config"]["mavlink_key"] == describe(key)


def test_a_bad_key_is_refused_by_the_simulator():
    mission = load_mission(MISSIONS_DIR / "curriculum_trt_lines.yaml")
    for bad in (b"short", bytes(32)):
        with pytest.raises(ValueError, match="32 bytes"):
            Simulator(mission, SitlConfig(mavlink_key=bad, fdm="simple"))


def dualtrack_sitl(*args: str, **kwargs):
    return subprocess.run(
        [str(DUALTRACK), "sitl", str(MISSIONS_DIR / "five_obstacles.yaml"), "--fdm", "simple", *args],
        capture_output=True,
        text=True,
        timeout=60,
        **kwargs,
    )


def test_dualtrack_sitl_refuses_a_key_file_others_can_read(tmp_path, key):
    path = write_key_file(tmp_path / "mavlink.key", key)
    os.chmod(path, 0o644)
    out = dualtrack_sitl("--mavlink-key-file", str(path))
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0] and "chmod 600" in lines[0]
    assert key.hex() not in out.stderr + out.stdout

    os.chmod(path, 0o600)
    path.write_text("not a key\n")
    out = dualtrack_sitl("--mavlink-key-file", str(path))
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1
    out = dualtrack_sitl("--mavlink-key-file", str(tmp_path / "missing.key"))
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1


def test_dualtrack_sitl_signs_with_a_key_file(tmp_path, key):
    path = write_key_file(tmp_path / "mavlink.key", key)
    port = free_udp_port()
    client = signed_client(port, key)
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
            f"udpout://127.0.0.1:{free_udp_port()}",
            "--mavlink-key-file",
            str(path),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        hb = client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 30.0)
        assert hb is not None and signature_ok(hb, key)
        ack, _ = client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=10)
        assert proc.returncode == 0
        assert key.hex() not in stdout + stderr
    finally:
        if proc.poll() is None:
            proc.kill()
        client.close()


def test_signing_costs_the_socket_nothing_it_cannot_bear(signed_vehicle, key):
    """A flood of unsigned-but-well-formed MAVLink is parsed and refused within the receive budget: the
    signed client is still answered right after it."""
    running = signed_vehicle
    client = signed_client(running.mavlink_port, key)
    try:
        assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0) is not None
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
        frame = mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0, 0, 0).pack(mav)
        for _ in range(2000):
            stranger.sendto(frame, client.vehicle)
        stranger.close()
        client.pump(1.0)
        assert not running.sim.px4.armed and running.sim.unsigned_messages > 100
        ack, latency = client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED and latency < 1.0
    finally:
        client.close()
