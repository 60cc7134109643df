"""Test harness for the SITL: a simulator on free loopback ports, and a small raw MAVLink 2 client."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from flight.mission import load_mission
from sitl.runner import Simulator, SitlConfig
from tests.conftest import MISSIONS_DIR


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class RunningSitl:
    sim: Simulator
    thread: threading.Thread
    mavlink_port: int
    cloud_port: int

    def stop(self) -> None:
        self.sim.stop()
        self.thread.join(10)


# The cloud stream's key of the tests' simulators (docs/cloud-stream.md: every datagram is signed); a flight
# process under test is given it in a key file (`write_cloud_key`).
CLOUD_KEY = bytes.fromhex("5d1c0a7e9b3f4c2d8e6a1b0f7c3d9e2a4b6c8d0e1f2a3b4c5d6e7f8091a2b3c4")


def write_cloud_key(folder) -> str:
    """The tests' cloud key in a key file (mode 600) in `folder` (made once; the path as a string)."""
    from pathlib import Path

    from flight.keys import write_key_file

    path = Path(folder) / "cloud.key"
    if not path.exists():
        write_key_file(path, CLOUD_KEY)
    return str(path)


def start_sitl(
    mission: str = "curriculum_trt_lines", fdm: str = "simple", mavlink_port: int | None = None, **config
) -> RunningSitl:
    """A simulator in a thread, sending MAVLink to 127.0.0.1:<free port> (or `mavlink_port`) and the cloud
    to another, signed with CLOUD_KEY unless `cloud_key` says otherwise."""
    config.setdefault("cloud_key", CLOUD_KEY)
    mavlink_port, cloud_port = mavlink_port or free_udp_port(), free_udp_port()
    sim = Simulator(
        load_mission(MISSIONS_DIR / f"{mission}.yaml"),
        SitlConfig(
            mavlink_url=f"udpout://127.0.0.1:{mavlink_port}",
            cloud_url=f"udpout://127.0.0.1:{cloud_port}",
            fdm=fdm,
            **config,
        ),
    )
    thread = threading.Thread(target=sim.run, name="sitl", daemon=True)
    thread.start()
    return RunningSitl(sim, thread, mavlink_port, cloud_port)


class MavClient:
    """A ground station in a few lines: listens on a port, answers whoever sends (the vehicle)."""

    def __init__(self, port: int, system_id: int = 245, component_id: int = 190):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.vehicle: tuple[str, int] | None = None
        self.received: list[tuple[float, mavlink.MAVLink_message]] = []

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._recv_once()

    def _recv_once(self) -> None:
        try:
            data, addr = self.sock.recvfrom(65535)
        except TimeoutError:
            return
        self.vehicle = addr
        for msg in self.mav.parse_buffer(data) or []:
            self.received.append((time.monotonic(), msg))

    def wait_for(
        self, predicate: Callable[[mavlink.MAVLink_message], bool], timeout_s: float = 5.0, since: float | None = None
    ):
        """The first message (received after `since`) that satisfies the predicate, or None."""
        since = time.monotonic() if since is None else since
        end = time.monotonic() + timeout_s
        while True:
            for t, msg in self.received:
                if t >= since and predicate(msg):
                    return msg
            if time.monotonic() > end:
                return None
            self._recv_once()

    def send(self, msg: mavlink.MAVLink_message) -> None:
        assert self.vehicle is not None, "no vehicle heard yet"
        self.sock.sendto(msg.pack(self.mav), self.vehicle)

    def send_raw(self, data: bytes) -> None:
        assert self.vehicle is not None
        self.sock.sendto(data, self.vehicle)

    def command(self, command: int, *params: float, timeout_s: float = 2.0):
        """Send COMMAND_LONG; return (COMMAND_ACK or None, seconds until it came)."""
        p = list(params) + [0.0] * (7 - len(params))
        sent = time.monotonic()
        self.send(self.mav.command_long_encode(1, 1, command, 0, *p))
        ack = self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s, since=sent)
        return ack, (time.monotonic() - sent)

    def setpoint_velocity(
        self, vn: float, ve: float, vd: float, frame: int = mavlink.MAV_FRAME_LOCAL_NED, yaw_rad: float | None = None
    ) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED with a velocity (and a yaw, if given); position, acceleration
        and yaw rate masked out."""
        mask = 0b0000_1001_1100_0111 if yaw_rad is not None else 0b0000_1101_1100_0111
        self.send(
            self.mav.set_position_target_local_ned_encode(
                0, 1, 1, frame, mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, yaw_rad or 0.0, 0
            )
        )

    def stream_velocity(
        self,
        seconds: float,
        vn: float,
        ve: float,
        vd: float,
        frame: int = mavlink.MAV_FRAME_LOCAL_NED,
        yaw_rad: float | None = None,
    ) -> None:
        """Send the setpoint at 20 Hz (as MAVSDK does) for `seconds`, receiving meanwhile."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.setpoint_velocity(vn, ve, vd, frame, yaw_rad)
            self.pump(0.05)

    def close(self) -> None:
        self.sock.close()


# A flight loop's gap between two ticks' starts beyond this is a stall of the flight process (its period is
# 40 ms; the stall watchdog cuts the setpoints at 200 ms).
STALL_GAP_S = 0.15


def machine_pause(sim, log_dir) -> str | None:
    """Whether the flight process's stalls were the machine's: when every gap of over STALL_GAP_S between
    two of the flight loop's ticks (their actual starts, from the flight log) overlaps a pause of the
    simulator's loop (Simulator.pauses_monotonic_s: another process, here the test's own), both were held
    up together (a starved or descheduled virtual machine), and a line saying so is returned. None when the
    flight had no such gap, or one of them had no simulator pause beside it (then the flight stalled alone)."""
    from flight.log.reader import read_ticks

    starts = []
    for tick in read_ticks(log_dir):
        timing = tick["timing"]
        lateness = timing.get("lateness_ms")
        starts.append(timing["deadline_s"] + (lateness if isinstance(lateness, float) else 0.0) / 1e3)
    gaps = [(a, b) for a, b in zip(starts, starts[1:], strict=False) if b - a > STALL_GAP_S]
    pauses = list(sim.pauses_monotonic_s)
    if not gaps:
        return None
    described = []
    for a, b in gaps:
        beside = [(p, q) for p, q in pauses if p < b and q > a]
        if not beside:
            return None
        longest = max(q - p for p, q in beside)
        described.append(
            f"the flight loop's {(b - a) * 1e3:.0f} ms gap beside a {longest * 1e3:.0f} ms pause of the simulator"
        )
    return "; ".join(described)


def flown_again_if_the_machine_paused(attempt, tmp_path) -> None:
    """Run `attempt(folder, started)` (a test's flight and its assertions; it puts the RunningSitl and the
    FlightProcess it starts in `started` as "sitl" and "flight") once; when it fails and `machine_pause`
    finds the failed flight's stalls were the machine's, print why and fly it once more, in a new folder,
    with the first simulator stopped. A second failure fails the test, as does a first one that the
    machine does not explain."""
    first = tmp_path / "first"
    first.mkdir()
    started: dict = {}
    try:
        attempt(first, started)
        return
    except AssertionError as failure:
        if "sitl" not in started or "flight" not in started:
            raise
        pause = machine_pause(started["sitl"].sim, started["flight"].log_dir)
        if pause is None:
            raise
        print(
            f"\nfirst flight failed ({str(failure).splitlines()[0][:200]}) while the machine paused: {pause}; "
            "flown again"
        )
    started["sitl"].stop()
    second = tmp_path / "second"
    second.mkdir()
    attempt(second, {})


def process_alive(pid: int) -> bool:
    """Whether process `pid` exists and is not a zombie (from /proc)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
