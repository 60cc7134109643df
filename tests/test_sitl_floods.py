"""The SITL under a flood of datagrams on its MAVLink port (security issue, part 4): physics and telemetry
keep real time whatever arrives, garbage is dropped before pymavlink sees it, and a udpin SITL keeps a
bounded list of peers. The flood comes from another process, as an attacker's would. The bounds are
behaviour bounds with wide margins for a slow, shared machine, not benchmarks."""

from __future__ import annotations

import gc
import socket
import subprocess
import sys
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from flight.mission import load_mission
from sitl.runner import MAX_PEERS, RX_DATAGRAMS_PER_TICK, Simulator, SitlConfig
from tests.conftest import MISSIONS_DIR
from tests.sitl_support.harness import MavClient, free_udp_port, start_sitl

M = mavlink
FLOOD_S = 2.0

# The attacker: as many datagrams as one Python process can send for SECONDS. `junk`: random bytes, a
# quarter of them behind a MAVLink 2 start byte (which pymavlink must parse to refuse); `mavlink`: valid
# MAVLink 2 from a stranger (HEARTBEAT, and PING, which the vehicle answers), the dearest to handle.
FLOODER = r"""
import os, socket, sys, time
from pymavlink.dialects.v20 import common as mavlink
host, port, seconds, kind = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
if kind == "junk":
    payloads = [b"\x00" + os.urandom(n) for n in (7, 40, 120, 279, 20, 60)]
    payloads += [b"\xfd" + os.urandom(40), b"\xfd\x09\x00\x00\x00" + os.urandom(30)]
else:
    mav = mavlink.MAVLink(None, srcSystem=77, srcComponent=1)
    payloads = [mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav), mav.ping_encode(1, 2, 0, 0).pack(mav)]
addr = (host, port)
print("ready", flush=True)
end = time.monotonic() + seconds
sent = 0
while time.monotonic() < end:
    for _ in range(32):
        for p in payloads:
            try:
                sock.sendto(p, addr)
                sent += 1
            except OSError:  # ENOBUFS: the loopback queue is full
                pass
print(sent, flush=True)
"""


def flood(port: int, seconds: float, kind: str) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", FLOODER, "127.0.0.1", str(port), str(seconds), kind],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout.readline().strip() == "ready"
    return proc


def gaps(times: list[float]) -> float:
    return max((b - a for a, b in zip(times, times[1:], strict=False)), default=float("inf"))


@pytest.fixture(autouse=True)
def _no_garbage_of_earlier_tests():
    """The SITL runs as a thread of the pytest process here (as its own process in a flight): a full garbage
    collection of the hundreds of tests before these, falling inside a timed window, would pause that
    thread for reasons that are not the SITL's. One suspected cause of a 1 s pause seen once in a full run."""
    gc.collect()


@pytest.mark.parametrize(("kind", "fdm"), [("junk", "simple"), ("mavlink", "simple"), ("junk", "jsbsim")])
def test_a_flood_neither_stalls_physics_nor_silences_telemetry(kind, fdm):
    running = start_sitl(fdm=fdm)
    sim = running.sim
    client = MavClient(running.mavlink_port)
    try:
        assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0) is not None
        client.pump(1.0)
        quiet_pause_s = sim.longest_pause_s
        sim.longest_pause_s = 0.0
        wall0, sim0 = time.monotonic(), sim.t_s
        proc = flood(sim.mav_link.local_address[1], FLOOD_S, kind)
        flood_start = time.monotonic()
        while proc.poll() is None:
            client.pump(0.1)
        flood_end = time.monotonic()
        sent = int(proc.stdout.read().split()[-1])
        client.pump(0.5)
        wall1, sim1 = time.monotonic(), sim.t_s
        flood_pause_s = sim.longest_pause_s

        during = [(t, m.get_type()) for t, m in client.received if flood_start <= t <= flood_end]
        heartbeats = [t for t, kind_ in during if kind_ == "HEARTBEAT"]
        print(
            f"\n{kind} flood on {fdm}: {sent} datagrams in {flood_end - flood_start:.2f} s "
            f"({sent / (flood_end - flood_start):.0f}/s); read {sim.mav_link.read}, garbage "
            f"{sim.garbage_datagrams}, kernel drops {sim.mav_link.kernel_drops}, saturated ticks "
            f"{sim.saturated_ticks}; sim {sim1 - sim0:.2f} s in {wall1 - wall0:.2f} s of wall clock; longest "
            f"pause {flood_pause_s * 1e3:.0f} ms (quiet: {quiet_pause_s * 1e3:.0f} ms); telemetry gap "
            f"{gaps([t for t, _ in during]) * 1e3:.0f} ms, heartbeat gap {gaps(heartbeats):.2f} s"
        )
        assert sent > 20_000, "not a flood: the test proves nothing"
        assert sim.saturated_ticks > 0  # the budget, not the socket running dry, bounded the reading
        if kind == "junk":
            assert sim.garbage_datagrams > 1_000
        if sys.platform.startswith("linux"):  # the kernel dropped the overflow, and said how much (SO_RXQ_OVFL)
            assert sim.mav_link.kernel_drops > 0
        # Real time: the simulation clock kept pace with the wall clock, and the loop never stalled.
        assert sim1 - sim0 >= 0.9 * (wall1 - wall0) - 0.1
        assert flood_pause_s < 0.5
        # Telemetry went on throughout: no gap in the streams, heartbeats at 1 Hz (MAVSDK gives up at 3 s).
        assert gaps([t for t, _ in during]) < 0.5
        assert len(heartbeats) >= int(FLOOD_S) - 1 and gaps(heartbeats) < 1.6
        # And once it is over, the backlog is gone within a second: a command is answered at once.
        ack, latency = client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout_s=3.0)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED and latency < 1.0
        assert running.thread.is_alive()
    finally:
        client.close()
        running.stop()


def test_garbage_is_refused_before_pymavlink_parses_it(monkeypatch):
    """A datagram that does not start with a MAVLink start byte never reaches the parser."""
    running = start_sitl(fdm="simple")
    client = MavClient(running.mavlink_port)
    parsed: list[bytes] = []
    real_parse = running.sim._parse
    monkeypatch.setattr(running.sim, "_parse", lambda data: parsed.append(bytes(data)) or real_parse(data))
    try:
        assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0) is not None
        before = running.sim.garbage_datagrams
        for first in (0x00, 0x55, 0xFC, 0xFF):
            client.send_raw(bytes([first]) + bytes(range(60)))
        client.send_raw(b"")
        ack, _ = client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        assert running.sim.garbage_datagrams - before == 5
        assert all(d[0] in (0xFD, 0xFE) for d in parsed) and parsed  # the command was parsed, the junk not
    finally:
        client.close()
        running.stop()


def start_udpin_sitl() -> tuple[Simulator, threading.Thread, int]:
    port = free_udp_port()
    sim = Simulator(
        load_mission(MISSIONS_DIR / "curriculum_trt_lines.yaml"),
        SitlConfig(
            mavlink_url=f"udpin://127.0.0.1:{port}", cloud_url=f"udpout://127.0.0.1:{free_udp_port()}", fdm="simple"
        ),
    )
    thread = threading.Thread(target=sim.run, name="sitl", daemon=True)
    thread.start()
    return sim, thread, port


def wait_until(predicate, timeout_s: float, client: MavClient) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        client.pump(0.05)
    return predicate()


def test_udpin_peers_stay_bounded_and_the_real_peer_keeps_its_telemetry():
    sim, thread, port = start_udpin_sitl()
    client = MavClient(free_udp_port())
    client.vehicle = ("127.0.0.1", port)
    gcs_heartbeat = client.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    senders: list[socket.socket] = []
    try:
        client.send(gcs_heartbeat)
        assert client.wait_for(lambda m: m.get_type() == "ATTITUDE", 5.0) is not None
        me = client.sock.getsockname()
        assert sim.mav_link.peers == [me]

        # Junk, or MAVLink that fails its CRC, makes nobody a peer.
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        senders.append(stranger)
        stranger.sendto(b"\x00junk" * 10, ("127.0.0.1", port))
        bad_crc = bytearray(gcs_heartbeat.pack(client.mav))
        bad_crc[-1] ^= 0xFF
        stranger.sendto(bytes(bad_crc), ("127.0.0.1", port))
        assert wait_until(lambda: sim.garbage_datagrams >= 2, 2.0, client)
        assert sim.mav_link.peers == [me]

        # 1000 senders, each with one valid MAVLink message; the real peer keeps talking, as MAVSDK does.
        for i in range(1000):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            senders.append(s)
            mav = mavlink.MAVLink(None, srcSystem=1 + i % 250, srcComponent=190)
            s.sendto(
                mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav), ("127.0.0.1", port)
            )
            if i % 50 == 49:
                client.send(gcs_heartbeat)
                client.pump(0.02)
                assert len(sim.mav_link.peers) <= MAX_PEERS
        assert wait_until(lambda: sim.mav_link.peers_refused >= 1000 - (MAX_PEERS - 1) - 50, 5.0, client)
        link = sim.mav_link
        print(f"\npeers {len(link.peers)}, refused {link.peers_refused}, evicted {link.peers_evicted}")
        assert len(link.peers) == MAX_PEERS and me in link.peers and link.peers_evicted == 0

        # Telemetry still flows to the real peer, at its rate; a refused sender gets none.
        since = time.monotonic()
        client.send(gcs_heartbeat)
        client.pump(1.0)
        attitudes = sum(1 for t, m in client.received if t >= since and m.get_type() == "ATTITUDE")
        assert attitudes >= 50
        refused = senders[-1]
        refused.settimeout(0.3)
        with pytest.raises(TimeoutError):
            refused.recvfrom(65535)

        # A peer silent for peer_silence_s makes room for a newcomer; the real peer, which talks, stays.
        link.peer_silence_s = 0.5
        for _ in range(8):
            client.send(gcs_heartbeat)
            client.pump(0.1)
        newcomer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        newcomer.bind(("127.0.0.1", 0))
        senders.append(newcomer)
        mav = mavlink.MAVLink(None, srcSystem=42, srcComponent=190)
        newcomer.sendto(
            mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav), ("127.0.0.1", port)
        )
        assert wait_until(lambda: newcomer.getsockname() in link.peers, 2.0, client)
        assert link.peers_evicted == 1 and me in link.peers and len(link.peers) == MAX_PEERS
    finally:
        for s in senders:
            s.close()
        client.close()
        sim.stop()
        thread.join(10)


def test_the_receive_budget_bounds_one_tick():
    """A burst far larger than a tick's budget is read over several ticks, never in one pass."""
    running = start_sitl(fdm="simple")
    client = MavClient(running.mavlink_port)
    try:
        assert client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0) is not None
        sim = running.sim
        reads: list[int] = []
        real_receive = sim._receive

        def counting_receive():
            before = sim.mav_link.read
            real_receive()
            reads.append(sim.mav_link.read - before)

        sim._receive = counting_receive
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for _ in range(10 * RX_DATAGRAMS_PER_TICK):
            sock.sendto(b"\x00" * 30, ("127.0.0.1", sim.mav_link.local_address[1]))
        sock.close()
        client.pump(1.0)
        # The kernel's receive buffer (256 KiB asked) drops part of the burst, more so on a loaded machine,
        # so what arrives varies: it must still be more than three ticks' budget, and no tick reads more
        # than its budget, so the burst was read over at least four ticks, three of them full.
        assert max(reads) <= RX_DATAGRAMS_PER_TICK
        assert sum(reads) > 3 * RX_DATAGRAMS_PER_TICK
        assert sum(1 for n in reads if n == RX_DATAGRAMS_PER_TICK) >= 3
        assert sim.saturated_ticks > 0
    finally:
        client.close()
        running.stop()
