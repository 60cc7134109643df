"""The MAVLink gate (flight/mavlink_gate.py): MAVSDK hears one autopilot, the one it was configured for,
from the one endpoint it was first heard on; with a key, every frame is signed both ways as MAVLink 2
specifies (checked against pymavlink's own signing). Real MAVSDK, real SITL, real UDP on loopback."""

from __future__ import annotations

import asyncio
import os
import select
import socket
import subprocess
import sys
import threading
import time
import tty

import pytest
from pymavlink.dialects.v20 import common as mavlink

from flight.link import Link, LinkError
from flight.mavlink_gate import MavlinkGate, Signer, split_frames
from flight.udp_url import parse_udp_url
from tests.sitl_support.harness import free_udp_port, start_sitl

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))

POSCTL = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3 << 16)  # PX4 main mode 3: POSCTL


def _heartbeat(system: int, component: int, mav_key: bytes | None = None, custom_mode: int = POSCTL[1]) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    if mav_key is not None:
        mav.signing.secret_key = mav_key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 3
        mav.signing.timestamp = Signer.now_timestamp()
    msg = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR,
        mavlink.MAV_AUTOPILOT_PX4,
        POSCTL[0] | mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
        custom_mode,
        mavlink.MAV_STATE_ACTIVE,
        3,
    )
    return msg.pack(mav)


def _pymavlink_parser(key: bytes | None) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.allow_unsigned_callback = lambda _mav, _msgid: False
    return mav


# ---------------------------------------------------------------------------------------------------
# Signing, against pymavlink


def test_frames_signed_by_the_gate_verify_in_pymavlink_and_not_with_another_key():
    frame = _heartbeat(245, 190)
    signed = Signer(KEY).sign(frame)
    assert signed is not None and len(signed) == len(frame) + 13 and signed[2] & 0x01
    [msg] = _pymavlink_parser(KEY).parse_buffer(signed)
    assert msg.get_type() == "HEARTBEAT" and msg.get_signed() and msg.autopilot == mavlink.MAV_AUTOPILOT_PX4
    with pytest.raises(mavlink.MAVError, match="Invalid signature"):
        _pymavlink_parser(OTHER_KEY).parse_buffer(signed)


def test_frames_signed_by_pymavlink_verify_once_and_nothing_else_does():
    signer = Signer(KEY)
    first, second = _heartbeat(1, 1, KEY), _heartbeat(1, 1, KEY)
    assert signer.verify(first) is None
    assert signer.verify(first) == "replayed"  # the same frame again: its timestamp is not newer
    assert Signer(KEY).verify(second) is None
    assert Signer(OTHER_KEY).verify(second) == "bad_signature"
    assert signer.verify(_heartbeat(1, 1)) == "unsigned"
    tampered = bytearray(_heartbeat(1, 1, KEY))
    tampered[14] ^= 0x01  # one payload bit
    assert Signer(KEY).verify(bytes(tampered)) == "bad_signature"
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.signing.secret_key, mav.signing.sign_outgoing = KEY, True
    mav.signing.timestamp = Signer.now_timestamp() - 2 * 60 * 100_000  # two minutes old: a recording
    old = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3).pack(mav)
    assert Signer(KEY).verify(old) == "replayed"


def test_a_datagram_splits_into_its_frames_and_its_garbage_is_counted():
    a, b = _heartbeat(1, 1), _heartbeat(1, 1, KEY)
    frames, garbage = split_frames(a + b + b"\x00junk")
    assert frames == [a, b] and garbage == 5
    assert split_frames(b"\xfd\x09") == ([], 2)  # a header cut short
    assert split_frames(a[:-1]) == ([], len(a) - 1)  # a frame cut short


# ---------------------------------------------------------------------------------------------------
# Against the SITL, through real MAVSDK


class Forger:
    """Another local process's socket: sends `datagrams` to `port` every `period_s` until stopped."""

    def __init__(self, port: int, datagrams: list[bytes], period_s: float = 0.05):
        self.sent = 0
        self._stop = threading.Event()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))

        def run():
            while not self._stop.wait(period_s):
                for d in datagrams:
                    try:
                        self._sock.sendto(d, ("127.0.0.1", port))
                        self.sent += 1
                    except OSError:  # ECONNREFUSED: nobody listening yet; a forger keeps trying
                        pass

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self._sock.close()


async def _link_to(port: int, **kwargs) -> Link:
    events = []
    link = Link(lambda name, **fields: events.append((name, fields)), **kwargs)
    link.events = events
    await link.connect(f"udpin://127.0.0.1:{port}", timeout_s=10.0)
    return link


async def test_forged_heartbeats_from_other_ports_and_systems_never_reach_mavsdk(cleanup):
    sitl = start_sitl()
    cleanup.append(sitl)
    # Before the vehicle is heard: a system 42 shouts (a fake system 1 heard first would be pinned: below).
    early = Forger(sitl.mavlink_port, [_heartbeat(42, 1)], period_s=0.01)
    cleanup.append(early)
    link = await _link_to(sitl.mavlink_port)
    try:
        gate = link.gate
        assert gate.stats.pinned == "{}:{}".format(*sitl.sim.mav_link.local_address)  # the SITL, not a forger
        await asyncio.sleep(1.0)
        assert link.telemetry.flight_mode is not None
        modes = {link.telemetry.flight_mode.name}
        # Mid-session: forged POSCTL heartbeats claiming system 1, from another port, at 100 Hz for 2 s.
        forger = Forger(sitl.mavlink_port, [_heartbeat(1, 1)], period_s=0.01)
        cleanup.append(forger)
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            modes.add(link.telemetry.flight_mode.name)
            await asyncio.sleep(0.01)
        forger.stop()
        early.stop()
        assert modes == {"HOLD"}  # the SITL's AUTO.LOITER throughout; never the forged POSCTL
        assert await link._mavsdk.system_count() == 1
        s = gate.stats
        assert forger.sent > 100 and early.sent > 100
        assert s.foreign_heartbeats >= forger.sent and s.foreign_endpoints  # every one after the pin counted
        assert s.foreign_datagrams == s.foreign_heartbeats  # one heartbeat per forged datagram
        assert s.to_mavsdk > 50 and s.to_autopilot > 5
        assert any(name == "mavlink_foreign" for name, _ in link.events)
        assert any(name == "mavlink_pinned" for name, _ in link.events)
    finally:
        await link.close()


async def test_udpout_gate_pins_its_target_and_drops_other_systems_from_it(cleanup):
    """The configured endpoint may still carry other systems (a radio, a router): only the configured
    system and component reach MAVSDK."""
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    cleanup.append(vehicle)
    gate = MavlinkGate(parse_udp_url(f"udpout://127.0.0.1:{vehicle.getsockname()[1]}"))
    gate.open()
    gate.start()
    cleanup.append(gate)
    received = bytearray()
    mavsdk_side = FakeMavsdk(gate)
    cleanup.append(mavsdk_side)
    mavsdk_side.sendall(_heartbeat(245, 190))  # from "MAVSDK": goes to the vehicle
    vehicle.settimeout(2)
    data, gate_addr = vehicle.recvfrom(1000)
    assert split_frames(data)[0][0][5:7] == bytes([245, 190])
    for system in (42, 1, 7):
        vehicle.sendto(_heartbeat(system, 1), gate_addr)
    deadline = time.monotonic() + 2
    while time.monotonic() < deadline and len(received) < len(_heartbeat(1, 1)):
        received += mavsdk_side.recv(0.2)
    frames, _ = split_frames(bytes(received))
    assert [f[5] for f in frames] == [1]
    while time.monotonic() < deadline and gate.stats.wrong_system < 2:
        time.sleep(0.01)  # the last datagram may still be in the gate's hands
    assert gate.stats.wrong_system == 2 and dict(gate.stats.foreign_ids) == {"42/1": 1, "7/1": 1}


async def test_a_signed_gate_hears_only_signed_frames(cleanup):
    """Signing on, the SITL not signing (as a PX4 without the key): nothing it says reaches MAVSDK, so
    no autopilot is found, and the unsigned frames are counted."""
    sitl = start_sitl()
    cleanup.append(sitl)
    with pytest.raises(LinkError, match="no autopilot"):
        events = []
        link = Link(lambda name, **f: events.append(name), signing_key=KEY)
        try:
            await link.connect(f"udpin://127.0.0.1:{sitl.mavlink_port}", timeout_s=2.0)
        finally:
            stats = link.gate.stats
            await link.close()
    assert stats.pinned is None and stats.to_mavsdk == 0 and stats.before_pin > 0


def test_the_gate_refuses_an_address_it_cannot_bind():
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    try:
        gate = MavlinkGate(parse_udp_url(f"udpin://127.0.0.1:{taken.getsockname()[1]}"))
        with pytest.raises(Exception, match="cannot open MAVLink address"):
            gate.open()
    finally:
        taken.close()
    assert free_udp_port() > 0


async def test_signed_end_to_end_with_the_sitl_verifying_in_pymavlink(cleanup):
    """The gate signs what MAVSDK says, the SITL (pymavlink's signing, as a PX4 with the key) verifies
    it and signs its own, the gate verifies that: an arm command goes through, nothing is refused."""
    sitl = start_sitl(mavlink_key=KEY)
    cleanup.append(sitl)
    link = await _link_to(sitl.mavlink_port, signing_key=KEY)
    try:
        deadline = time.monotonic() + 10
        while not (link.telemetry.health and link.telemetry.health.is_armable) and time.monotonic() < deadline:
            await asyncio.sleep(0.1)
        await link.arm()
        assert sitl.sim.px4.armed
        await link.disarm()
        s = link.gate.stats
        assert s.to_mavsdk > 50 and s.to_autopilot > 5 and s.unsigned == s.bad_signature == s.replayed == 0
        assert s.unsignable == 0  # MAVSDK speaks MAVLink 2 with messages the gate knows
        assert sitl.sim.unsigned_messages == sitl.sim.bad_signatures == 0
    finally:
        await link.close()


async def test_a_gate_with_the_wrong_key_is_refused_by_the_sitl_and_refuses_it(cleanup):
    sitl = start_sitl(mavlink_key=KEY)
    cleanup.append(sitl)
    link = Link(lambda *a, **k: None, signing_key=OTHER_KEY)
    try:
        with pytest.raises(LinkError, match="no autopilot"):
            await link.connect(f"udpin://127.0.0.1:{sitl.mavlink_port}", timeout_s=2.0)
        assert link.gate.stats.to_mavsdk == 0 and link.gate.stats.pinned is None
    finally:
        await link.close()


class FakeMavsdk:
    """What MAVSDK does with the gate's channel, in a few lines: opens its pseudo-terminal as a serial port."""

    def __init__(self, gate: MavlinkGate):
        name = gate.mavsdk_url.removeprefix("serial://").rsplit(":", 1)[0]
        self.fd = os.open(name, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)

    def sendall(self, data: bytes) -> None:
        os.write(self.fd, data)

    def recv(self, timeout_s: float) -> bytes:
        ready, _, _ = select.select([self.fd], [], [], timeout_s)
        return os.read(self.fd, 65536) if ready else b""

    def close(self) -> None:
        os.close(self.fd)


def _gate_with_fake_mavsdk(cleanup, url: str, **kwargs) -> tuple[MavlinkGate, FakeMavsdk]:
    gate = MavlinkGate(parse_udp_url(url), **kwargs)
    gate.open()
    gate.start()
    cleanup.append(gate)
    client = FakeMavsdk(gate)
    cleanup.append(client)
    return gate, client


def _sender(cleanup) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    cleanup.append(sock)
    return sock


@pytest.mark.parametrize("defence", ["none", "endpoint"])
def test_who_is_pinned_when_a_forger_speaks_first(cleanup, defence):
    """udpin, a forger's fake autopilot HEARTBEAT before the real one's: with neither a key nor a configured
    endpoint the forger is pinned (the documented limit: loopback by default, a firewall, or one of the
    defences); with the autopilot's endpoint configured, the real autopilot is (signing: the next test)."""
    port = free_udp_port()
    forger, real = _sender(cleanup), _sender(cleanup)
    kwargs = {"autopilot_endpoint": real.getsockname()} if defence == "endpoint" else {}
    gate, _ = _gate_with_fake_mavsdk(cleanup, f"udpin://127.0.0.1:{port}", **kwargs)
    forger.sendto(_heartbeat(1, 1), ("127.0.0.1", port))
    time.sleep(0.2)
    real.sendto(_heartbeat(1, 1), ("127.0.0.1", port))
    assert gate.pinned_event.wait(2.0)
    time.sleep(0.2)
    pinned = "{}:{}".format(*(forger if defence == "none" else real).getsockname())
    assert gate.stats.pinned == pinned


async def test_a_replayed_signed_heartbeat_never_wins_the_pin(cleanup):
    """Signed, udpin, no endpoint configured: a forger replays the autopilot's signed HEARTBEAT (captured
    seconds before) from its own port, first and then ten times a second. It is challenged and cannot answer;
    the real autopilot (the SITL, signing with the key) answers its challenge and is pinned, and MAVSDK
    hears it."""
    port = free_udp_port()
    captured = _heartbeat(1, 1, KEY)
    replayer = Forger(port, [captured], period_s=0.1)
    cleanup.append(replayer)
    events = []
    link = Link(lambda name, **f: events.append((name, f)), signing_key=KEY)
    connecting = asyncio.ensure_future(link.connect(f"udpin://127.0.0.1:{port}", timeout_s=10.0))
    deadline = time.monotonic() + 5.0  # the replayer is heard and challenged first
    while (link.gate is None or link.gate.stats.challenges < 1) and time.monotonic() < deadline:
        await asyncio.sleep(0.05)
    assert link.gate.stats.challenges >= 1 and link.gate.stats.pinned is None
    sitl = start_sitl(mavlink_port=port, mavlink_key=KEY)
    cleanup.append(sitl)
    try:
        await connecting
        assert link.gate.stats.pinned == "{}:{}".format(*sitl.sim.mav_link.local_address)
        assert link.gate.stats.challenges_unanswered >= 1 or link.gate.stats.challenges >= 2
        deadline = time.monotonic() + 5.0  # MAVSDK hears the SITL; the replayer goes on, now a foreign endpoint
        while time.monotonic() < deadline and (
            link.telemetry.flight_mode is None or link.gate.stats.foreign_datagrams < 5
        ):
            await asyncio.sleep(0.05)
        assert link.telemetry.flight_mode is not None and link.gate.stats.foreign_datagrams >= 5
    finally:
        await link.close()


def test_a_flood_of_tiny_frames_from_another_process_does_not_delay_the_autopilot(cleanup):
    """The red team's flood: 64 kB datagrams packed with 8,000 empty MAVLink 1 frames each, as fast as another
    process can send them, at the pinned gate's port. The autopilot's frames still reach MAVSDK within
    milliseconds (the others' datagrams are only counted, at a bounded rate)."""
    vehicle = _sender(cleanup)
    gate, mavsdk = _gate_with_fake_mavsdk(cleanup, f"udpout://127.0.0.1:{vehicle.getsockname()[1]}")
    port = gate.local_address[1]
    flood = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import socket, sys, time\n"
            "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
            "d = bytes([0xFE, 0, 0, 1, 1, 0, 0, 0]) * 8000\n"
            "end = time.monotonic() + 3\n"
            "n = 0\n"
            "while time.monotonic() < end:\n"
            "    try:\n"
            "        s.sendto(d, ('127.0.0.1', int(sys.argv[1]))); n += 1\n"
            "    except OSError:\n"
            "        pass\n"
            "print(n)\n",
            str(port),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    time.sleep(0.5)
    delays = []
    buffered = bytearray()
    for _ in range(40):  # 40 heartbeats at 20 Hz during the flood, each timed to MAVSDK's side
        sent = time.monotonic()
        vehicle.sendto(_heartbeat(1, 1), ("127.0.0.1", port))
        while time.monotonic() - sent < 1.0:
            buffered += mavsdk.recv(0.05)
            frames, _ = split_frames(bytes(buffered))
            if frames:
                delays.append(time.monotonic() - sent)
                buffered.clear()
                break
        time.sleep(0.05)
    sent_datagrams = int(flood.communicate(timeout=10)[0])
    assert sent_datagrams > 1000 and gate.stats.foreign_datagrams > 100
    assert len(delays) == 40, f"{40 - len(delays)} heartbeats never reached MAVSDK"
    assert sorted(delays)[-2] < 0.1, sorted(delays)  # all but the worst within 100 ms on this slow machine
    assert gate.stats.foreign_datagrams <= 64 * (3.5 / 0.01) + 64  # the counting budget held


def _thread_cpu_s() -> dict[str, float]:
    ticks = os.sysconf("SC_CLK_TCK")
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[tid] = (int(fields[11]) + int(fields[12])) / ticks
    return out


async def test_mavsdk_waits_on_its_channel_instead_of_spinning(cleanup):
    """MAVSDK 4.1 opens a serial port with VMIN = 0, and on the gate's pseudo-terminal its reader then spun
    on empty reads, a whole core; the gate sets VMIN = 1 once MAVSDK has opened it. Over 2 s of a connected
    link, no thread of MAVSDK's (native threads: not Python's) takes more than a fraction of a core."""
    sitl = start_sitl(mavlink_key=KEY)
    cleanup.append(sitl)
    link = await _link_to(sitl.mavlink_port, signing_key=KEY)
    try:
        await asyncio.sleep(0.5)
        python_threads = {str(t.native_id) for t in threading.enumerate()}
        before = _thread_cpu_s()
        await asyncio.sleep(2.0)
        after = _thread_cpu_s()
        native = {t: (after[t] - before.get(t, 0.0)) / 2.0 for t in after if t not in python_threads}
        assert max(native.values()) < 0.3, native
        assert link.telemetry.flight_mode is not None and link.gate.stats.to_mavsdk > 50
    finally:
        await link.close()
