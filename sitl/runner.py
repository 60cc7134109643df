"""`dualtrack sitl MISSION`: the simulated vehicle in real time, over real UDP.

One loop, one thread: physics at a fixed step, paced by the wall clock; MAVLink in and out (sitl/px4/
decides what to say); a LiDAR scan at the sensor's rate, sent as the cloud stream; and the ground-truth
log. The simulation clock (seconds since start) is the clock of MAVLink's time_boot_ms and of the cloud's
capture times, so the two streams agree.
"""

from __future__ import annotations

import collections
import hashlib
import hmac
import math
import select
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flight.cloud_wire import encode_scan
from flight.exit_codes import EXIT_BAD_INPUT
from flight.keys import KEY_BYTES, load_key_file, redacted
from flight.mission import Mission
from flight.udp_url import parse_udp_url
from sitl.link import LinkFaults, UdpEndpoint
from sitl.px4 import Home, Px4
from sitl.truth_log import TruthLog
from sitl.vehicle import VehicleModel
from sitl.world import World

FDMS = ("jsbsim", "simple")

# What the loop reads of MAVLink per physics tick (docs/sitl.md, "Floods"): at most this many datagrams,
# this many bytes, and this much time reading and handling them; the rest waits in the kernel's receive
# buffer, which drops what overflows it. The flight process sends 50-100 messages a second, under one a
# tick (100 Hz simple, 250 Hz JSBSim): the budget is 100 times that, yet a flood can take at most 1 ms of
# each tick (10 % of the loop on simple, 25 % on JSBSim), and physics and telemetry keep real time.
RX_DATAGRAMS_PER_TICK = 128
RX_BYTES_PER_TICK = 64 * 1024
RX_SECONDS_PER_TICK = 0.001
RX_BATCH = 16  # datagrams read from the socket at a time, between looks at the clock
# The MAVLink socket's receive buffer: room for thousands of legitimate messages, yet small enough that a
# flood's backlog drains in well under a second once it stops (4 MiB took seconds: docs/BENCHMARKS.md,
# "Implementation choices").
MAVLINK_RECEIVE_BUFFER_BYTES = 256 * 1024
# udpin: at most this many peers (who get telemetry); a full list takes a newcomer only in place of a peer
# silent for PEER_SILENCE_S; a peer is admitted only by a valid (with a key: validly signed) message.
MAX_PEERS = 8
PEER_SILENCE_S = 5.0
SCAN_TIMES_KEPT = 10_000  # scans whose send time is kept (about 17 min at 10 Hz)
PAUSE_KEPT_S = 0.05  # the loop's pauses longer than this are kept (its passes take about a millisecond)
PAUSES_KEPT = 1_000
MAVLINK_MAGIC = (0xFD, 0xFE)  # MAVLink 2, MAVLink 1: a datagram that starts otherwise is garbage
SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01 00:00 UTC: MAVLink 2 signing timestamps count from it
MAX_SIGNED_STREAMS = 64  # (link id, system, component) streams whose timestamps are kept


def signing_timestamp_now() -> int:
    """Now as a MAVLink 2 signing timestamp: units of 10 us since 2015-01-01 00:00 UTC."""
    return int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)


class _SigningState(mavlink.MAVLinkSigning):
    """pymavlink's signing state, one for the whole link (the streams' last timestamps outlive a datagram's
    parser), with a count of replays."""

    def __init__(self, key: bytes):
        super().__init__()
        self.secret_key = key
        self.sign_outgoing = True
        self.link_id = 0
        self.timestamp = signing_timestamp_now()
        self.replayed = 0


class _Parser(mavlink.MAVLink):
    """pymavlink's parser, whose signature check is made safe: pymavlink records a stream's timestamp before
    it compares the signature, so one forged message with a far-future timestamp would make every later
    genuine one a 'replay'. Here the signature is checked first (in constant time), then the timestamp (it
    must grow on a known stream, and be at most a minute old on a new one, as the spec says)."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        signing = self.signing
        digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            return False
        timestamp = int.from_bytes(msgbuf[-12:-6], "little")
        stream = (msgbuf[-13], srcSystem, srcComponent)
        last = signing.stream_timestamps.get(stream)
        if last is not None:
            if timestamp <= last:
                signing.replayed += 1
                return False
        elif timestamp + 6_000_000 < signing.timestamp or len(signing.stream_timestamps) >= MAX_SIGNED_STREAMS:
            signing.replayed += 1
            return False
        signing.stream_timestamps[stream] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        return True


@dataclass(frozen=True)
class SitlConfig:
    mavlink_url: str = "udpout://127.0.0.1:14540"
    cloud_url: str = "udpout://127.0.0.1:15000"
    fdm: str = "jsbsim"
    log_dir: str | None = None
    mavlink_faults: LinkFaults = field(default_factory=LinkFaults)
    cloud_faults: LinkFaults = field(default_factory=LinkFaults)
    wind_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gusts: bool = False
    seed: int = 0
    physics_hz: float | None = None  # default: 250 Hz for jsbsim, 100 Hz for simple
    # MAVLink 2 signing (32 bytes): every message sent is signed, and only validly signed ones are accepted.
    # None: no signing. Never logged (the truth log has its fingerprint) nor printed.
    mavlink_key: bytes | None = field(default=None, repr=False)
    # The cloud stream's MAC key (32 bytes): every cloud datagram is signed with it (docs/cloud-stream.md).
    # None: sent unsigned, which only a flight process run with --insecure-cloud reads. Never logged.
    cloud_key: bytes | None = field(default=None, repr=False)
    # cloud_url zenoh:KEY (flight/cloud_zenoh.py): each scan a ROS 2 PointCloud2 on KEY, from a zenoh peer
    # listening on / connecting to these endpoints (a LiDAR's ROS 2 driver behind zenoh-bridge-ros2dds)
    zenoh_listen: tuple[str, ...] = ()
    zenoh_connect: tuple[str, ...] = ()
    # cloud_url ouster:HOST:PORT (sitl/ouster_link.py): the scans as an emulated Ouster's lidar packets, its
    # metadata JSON written to this new file (the flight process's --ouster-metadata)
    ouster_metadata_path: str | None = None
    # A MAVLink telemetry log (QGroundControl's and MAVProxy's .tlog): every message sent and every one
    # accepted, each after its 8-byte big-endian time in microseconds since the Unix epoch.
    tlog_path: str | None = None

    def __post_init__(self) -> None:
        """The cloud's transport checked here, once, for the command line and for a config built in code:
        ValueError, one line."""
        from flight.cloud_zenoh import is_zenoh_url, parse_zenoh_url
        from sitl.ouster_link import is_ouster_destination, parse_ouster_destination

        if not is_zenoh_url(self.cloud_url) and (self.zenoh_listen or self.zenoh_connect):
            raise ValueError("--zenoh-listen and --zenoh-connect go with --cloud zenoh:KEY only")
        if is_ouster_destination(self.cloud_url):
            parse_ouster_destination(self.cloud_url)
            if self.cloud_key is not None:
                raise ValueError("--cloud-key-file: an Ouster's lidar packets carry no MAC (docs/companion.md)")
            if self.ouster_metadata_path is None:
                raise ValueError("--cloud ouster:HOST:PORT needs --ouster-metadata FILE (the emulated sensor's, new)")
            return
        if self.ouster_metadata_path is not None:
            raise ValueError("--ouster-metadata goes with --cloud ouster:HOST:PORT only")
        if not is_zenoh_url(self.cloud_url):
            return
        parse_zenoh_url(self.cloud_url)
        if self.cloud_faults.delay_s:
            raise ValueError("--cloud-delay-ms is not simulated over zenoh (only --cloud-loss, of whole scans)")
        if not (self.zenoh_listen or self.zenoh_connect):
            raise ValueError("--cloud zenoh:KEY needs --zenoh-listen or --zenoh-connect (e.g. tcp/127.0.0.1:7447)")
        if self.cloud_key is not None:
            raise ValueError("--cloud-key-file: a PointCloud2 over zenoh carries no MAC (docs/companion.md)")


class TelemetryLog:
    """A .tlog file (the format QGroundControl, MAVProxy and MAVExplorer read): each MAVLink frame after its
    wall-clock time, a big-endian uint64 of microseconds since the Unix epoch. Created new (never over a
    file), mode 0640; written through a buffer, flushed every second and at close."""

    def __init__(self, path: str | Path):
        import os

        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o640)
        self._file = os.fdopen(fd, "wb", buffering=1 << 16)
        self.frames = 0
        self.failed = False
        self._last_flush = time.monotonic()

    def write(self, frame: bytes) -> None:
        """One frame; a write that fails (a full disk) stops the log, said once, and never the vehicle."""
        if self.failed:
            return
        try:
            self._file.write((time.time_ns() // 1000).to_bytes(8, "big") + frame)
            self.frames += 1
            if time.monotonic() - self._last_flush > 1.0:
                self._file.flush()
                self._last_flush = time.monotonic()
        except OSError as exc:
            self.failed = True
            print(f"dualtrack sitl: the tlog stopped: {exc}", file=sys.stderr, flush=True)

    def close(self) -> None:
        try:
            self._file.close()
        except OSError:
            pass


class _UdpCloudLink:
    """The cloud stream (docs/cloud-stream.md): each scan as its datagrams, signed with the stream's key,
    through the link's faults."""

    def __init__(self, config: SitlConfig):
        self.key = config.cloud_key
        self.endpoint = UdpEndpoint(parse_udp_url(config.cloud_url), config.cloud_faults, seed=config.seed + 1)

    directions_sensor = None  # the mission's scan pattern

    def warm_up(self, lidar, position_ned, quaternion_wxyz) -> None:
        encode_scan(lidar.scan(position_ned, quaternion_wxyz, 0.0, 0), key=self.key)

    def send_scan(self, lidar, position_ned, quaternion_wxyz, t_s: float, scan_id: int) -> None:
        for datagram in encode_scan(lidar.scan(position_ned, quaternion_wxyz, t_s, scan_id), key=self.key):
            self.endpoint.send(datagram)

    def poll(self) -> None:
        self.endpoint.poll()  # flushes delayed datagrams

    def close(self) -> None:
        self.endpoint.close()


class _ZenohCloudLink:
    """The cloud over zenoh (SitlConfig.cloud_url zenoh:KEY): each scan published whole, stamped with the
    system clock at its capture, as a ROS 2 driver stamps; `loss` drops whole scans (seeded)."""

    def __init__(self, config: SitlConfig):
        from flight.cloud_zenoh import ZenohCloudPublisher, parse_zenoh_url, zenoh_module

        try:
            self.publisher = ZenohCloudPublisher(
                parse_zenoh_url(config.cloud_url), config.zenoh_listen, config.zenoh_connect
            )
        except zenoh_module().ZError as exc:
            raise OSError(f"zenoh: cannot publish on {config.cloud_url} ({str(exc)[:200]})") from None
        self.loss = config.cloud_faults.loss
        self._rng = np.random.default_rng(config.seed + 1)
        self.dropped = 0

    directions_sensor = None  # the mission's scan pattern

    def warm_up(self, lidar, position_ned, quaternion_wxyz) -> None:
        from flight.cloud_ros import encode_pointcloud2

        encode_pointcloud2(lidar.scan(position_ned, quaternion_wxyz, 0.0, 0).points_sensor, 0.0)

    def send_scan(self, lidar, position_ned, quaternion_wxyz, t_s: float, scan_id: int) -> None:
        """Publish the scan cast just now: stamped with the system clock now."""
        cloud = lidar.scan(position_ned, quaternion_wxyz, t_s, scan_id)
        if self.loss and self._rng.random() < self.loss:
            self.dropped += 1
            return
        self.publisher.publish(cloud, time.time())

    def poll(self) -> None:
        pass

    def close(self) -> None:
        self.publisher.close()


def make_cloud_link(config: SitlConfig, lidar_config):
    """The link the scans leave by, from the cloud URL's scheme: udpout (the cloud stream), zenoh, ouster."""
    from flight.cloud_zenoh import is_zenoh_url
    from sitl.ouster_link import is_ouster_destination

    if is_zenoh_url(config.cloud_url):
        return _ZenohCloudLink(config)
    if is_ouster_destination(config.cloud_url):
        from sitl.ouster_link import OusterCloudLink

        return OusterCloudLink(
            config.cloud_url,
            lidar_config,
            config.ouster_metadata_path,
            loss=config.cloud_faults.loss,
            delay_s=config.cloud_faults.delay_s,
            seed=config.seed,
        )
    return _UdpCloudLink(config)


def make_model(fdm: str) -> VehicleModel:
    """The vehicle model by name: `jsbsim` (a JSBSim quadrotor under a PX4-like cascade) or `simple`."""
    if fdm == "simple":
        from sitl.dynamics_simple import SimpleQuadModel

        return SimpleQuadModel()
    if fdm == "jsbsim":
        from sitl.dynamics_jsbsim import JsbsimQuadModel

        return JsbsimQuadModel()
    raise ValueError(f"unknown vehicle model {fdm!r}; expected one of {', '.join(FDMS)}")


class Simulator:
    """The SITL vehicle of one mission. `run()` until `stop()`; sockets are opened in the constructor,
    so that a bad address fails before anything runs."""

    def __init__(self, mission: Mission, config: SitlConfig):
        from sitl.lidar import LidarConfig, LidarSimulator, mount_from_mission

        if config.mavlink_key is not None and (
            not isinstance(config.mavlink_key, bytes)
            or len(config.mavlink_key) != KEY_BYTES
            or config.mavlink_key == bytes(KEY_BYTES)
        ):
            raise ValueError(f"the MAVLink key must be {KEY_BYTES} bytes, not all zero")
        self.mission = mission
        self.config = config
        self.world = World.from_mission(mission)
        self.model = make_model(config.fdm)
        home_ned = np.array([mission.start[0], mission.start[1], 0.0])  # on the ground below the start
        self.model.reset(home_ned, 0.0)
        self.model.set_wind(np.asarray(config.wind_ned_mps, dtype=float), config.gusts)
        self.px4 = Px4(self.model, self.world, Home(position_ned=home_ned))
        lidar_config = LidarConfig.from_mission(mission)
        self.cloud_link = make_cloud_link(config, lidar_config)
        self.lidar = LidarSimulator(
            self.world,
            lidar_config,
            mount_from_mission(mission),
            seed=config.seed,
            directions_sensor=self.cloud_link.directions_sensor,
        )
        self.scan_period_s = 1.0 / mission.sensor.rate_hz
        self.dt_s = 1.0 / (config.physics_hz or (250.0 if config.fdm == "jsbsim" else 100.0))
        self.mav_link = UdpEndpoint(
            parse_udp_url(config.mavlink_url),
            config.mavlink_faults,
            seed=config.seed,
            receive_buffer_bytes=MAVLINK_RECEIVE_BUFFER_BYTES,
            max_peers=MAX_PEERS,
            peer_silence_s=PEER_SILENCE_S,
            auto_peers=False,  # admitted by _datagram, on a valid (signed) message
        )
        self.garbage_datagrams = 0  # not MAVLink: wrong first byte, or nothing pymavlink could parse
        self.rejected_messages = 0
        self.unsigned_messages = 0  # with a key: messages without a signature, dropped
        self.bad_signatures = 0  # with a key: signature wrong, or a replay (replayed_messages), dropped
        self.saturated_ticks = 0  # ticks whose receive budget ran out with datagrams still waiting
        self._signing = _SigningState(config.mavlink_key) if config.mavlink_key is not None else None
        if self._signing is not None:
            self.px4.mav.signing = self._signing  # _transmit packs with it: every message is signed
        self._pending: collections.deque[tuple[bytes, tuple[str, int]]] = collections.deque()
        self._rx_datagrams_left = RX_DATAGRAMS_PER_TICK
        self._rx_bytes_left = RX_BYTES_PER_TICK
        self._rx_seconds_left = RX_SECONDS_PER_TICK
        self._rx_open = True  # the budget is not spent: the loop may wake for the socket
        self._stop = threading.Event()
        self.t_s = 0.0
        self._scan_id = 0
        self._next_scan_s = 0.0
        # When each of the last scans went out (monotonic s): whether the sensor itself went quiet, when a
        # flight saw a stale cloud (a loaded machine can starve the simulator as well as the flight).
        self.scan_sent_monotonic_s: collections.deque[float] = collections.deque(maxlen=SCAN_TIMES_KEPT)
        self.truth = None
        self.tlog = None  # opened last (below), so that a vehicle that fails to start leaves no file behind
        if config.log_dir:
            meta = {
                "mission": mission.name,
                "mission_file": str(mission.base_dir),
                "config": redacted(config),  # a key only as its fingerprint
                "home": {
                    "lat_deg": self.px4.home.lat_deg,
                    "lon_deg": self.px4.home.lon_deg,
                    "alt_m": self.px4.home.alt_m,
                    "position_ned": home_ned.tolist(),
                },
                "physics_dt_s": self.dt_s,
            }
            self.truth = TruthLog(config.log_dir, meta)
        self._logged_events = 0
        # The longest wall-clock gap between two passes of the loop (s), and the simulation time it ended at:
        # the vehicle is silent (no MAVLink, no cloud) for that long.
        self.longest_pause_s = 0.0
        self.longest_pause_at_s = 0.0
        # The loop's pauses longer than PAUSE_KEPT_S, (begin, end) monotonic s: when a flight beside it stalled
        # too, the machine paused (a starved or descheduled VM), not the flight alone.
        self.pauses_monotonic_s: collections.deque[tuple[float, float]] = collections.deque(maxlen=PAUSES_KEPT)
        self.warm_up_s = self._warm_up()
        self.tlog = TelemetryLog(config.tlog_path) if config.tlog_path else None

    def _warm_up(self) -> float:
        """Cast one scan, encode it and query the world's clearance once, unsent and unlogged, before the
        clock starts: the first of each builds a structure (Open3D's ray-casting scene and its distance
        query) or loads a library, which would otherwise silence the vehicle for a moment in its first
        second. Returns the seconds it took."""
        begin = time.monotonic()
        s = self.px4.state
        self.cloud_link.warm_up(self.lidar, s.position_ned, s.quaternion_wxyz)
        self.world.clearance(s.position_ned, 0.0)
        return time.monotonic() - begin

    def stop(self) -> None:
        self._stop.set()

    @property
    def replayed_messages(self) -> int:
        """With a key: signed messages dropped for an old timestamp (a replay), counted in bad_signatures."""
        return 0 if self._signing is None else self._signing.replayed

    def _parse(self, data: bytes) -> list:
        """The messages of one datagram. A UDP datagram holds whole messages, so each gets a fresh parser:
        garbage in one datagram can never swallow the next one's message. The signing state is the link's
        (one for all datagrams): with a key, pymavlink verifies every message and a stream's timestamps
        must grow from one datagram to the next."""
        parser = _Parser(None, srcSystem=1, srcComponent=1)
        parser.robust_parsing = True
        if self._signing is not None:
            parser.signing = self._signing
        return parser.parse_buffer(data) or []

    def _new_tick(self) -> None:
        """A physics tick is due: a new receive budget."""
        if not self._rx_open:
            self.saturated_ticks += 1
        self._rx_datagrams_left = RX_DATAGRAMS_PER_TICK
        self._rx_bytes_left = RX_BYTES_PER_TICK
        self._rx_seconds_left = RX_SECONDS_PER_TICK
        self._rx_open = True

    def _receive(self) -> None:
        """Read and handle MAVLink with what is left of this tick's budget (RX_*_PER_TICK); what is left
        unread waits in the kernel for the next tick."""
        begin = time.monotonic()
        deadline = begin + self._rx_seconds_left
        link = self.mav_link
        while time.monotonic() < deadline:
            if not self._pending:
                budget_left = self._rx_datagrams_left > 0 and self._rx_bytes_left > 0
                read, read_bytes = link.read, link.read_bytes
                arrived = link.poll(max(0, min(RX_BATCH, self._rx_datagrams_left)), max(0, self._rx_bytes_left))
                self._rx_datagrams_left -= link.read - read
                self._rx_bytes_left -= link.read_bytes - read_bytes
                if not arrived:
                    if budget_left and link.exhausted:
                        continue  # it read some, all lost to faults or delayed: read on
                    break
                self._pending.extend(arrived)
            self._datagram(*self._pending.popleft())
        self._rx_seconds_left -= time.monotonic() - begin
        self._rx_open = (
            self._rx_seconds_left > 0 and self._rx_datagrams_left > 0 and self._rx_bytes_left > 0 and not self._pending
        )

    def _datagram(self, data: bytes, addr) -> None:
        if not data or data[0] not in MAVLINK_MAGIC:  # cheap: no parser for what cannot be MAVLink
            self.garbage_datagrams += 1
            return
        try:
            messages = self._parse(data)
        except Exception:  # pymavlink raises on some garbage even when robust: drop it, count it
            self.garbage_datagrams += 1
            return
        for msg in messages:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                if self._signing is not None and msg.reason == "Invalid signature":
                    self._unverified(msg.data)
                else:
                    self.garbage_datagrams += 1
                continue
            if self._signing is not None and not msg.get_signed():
                self._unverified(msg.get_msgbuf())  # e.g. an id pymavlink does not know, which it never verifies
                continue
            if kind.startswith("UNKNOWN_"):
                continue  # not ours to answer, and no proof it is MAVLink at all (pymavlink checks no CRC)
            self.mav_link.admit(addr)
            if self.tlog is not None:
                self.tlog.write(bytes(msg.get_msgbuf()))
            try:
                self.px4.handle(msg, addr, self.t_s)
            except Exception as exc:  # a message we cannot act on never stops the vehicle
                self.rejected_messages += 1
                self.px4.statustext(mavlink.MAV_SEVERITY_WARNING, f"Ignored {kind}: {exc}"[:50])

    def _unverified(self, frame) -> None:
        """Count a message dropped for want of a valid signature (only with a key)."""
        if len(frame) > 2 and frame[0] == 0xFD and frame[2] & mavlink.MAVLINK_IFLAG_SIGNED:
            self.bad_signatures += 1
        else:
            self.unsigned_messages += 1

    def _transmit(self) -> None:
        if self._signing is not None:  # signing timestamps follow the wall clock (never back)
            self._signing.timestamp = max(self._signing.timestamp, signing_timestamp_now())
        for msg, to in self.px4.drain():
            frame = msg.pack(self.px4.mav)
            self.mav_link.send(frame, to)
            if self.tlog is not None:
                self.tlog.write(frame)

    def _scan(self) -> None:
        s = self.px4.state
        self.cloud_link.send_scan(self.lidar, s.position_ned, s.quaternion_wxyz, self.t_s, self._scan_id)
        self.scan_sent_monotonic_s.append(time.monotonic())
        self._scan_id += 1

    def _log(self) -> None:
        if self.truth is None:
            return
        px4 = self.px4
        # Px4 measured it for its collision check, at this state and time: not cast twice a step.
        self.truth.row(px4.state, px4.last_clearance_m, px4.armed, px4.mode.label, int(px4.landed), px4.crashed)
        self._log_events()

    def _log_events(self) -> None:
        for event in self.px4.events[self._logged_events :]:
            self.truth.event(event.t_s, event.kind, event.text)
        self._logged_events = len(self.px4.events)

    def run(self, duration_s: float | None = None) -> None:
        """Run in real time until stop() (or for duration_s of simulated time)."""
        start = time.monotonic()
        last_wall = 0.0
        try:
            while not self._stop.is_set():
                if duration_s is not None and self.t_s >= duration_s:
                    break
                now = time.monotonic()
                wall = now - start
                if wall - last_wall > self.longest_pause_s:
                    self.longest_pause_s, self.longest_pause_at_s = wall - last_wall, self.t_s
                if wall - last_wall > PAUSE_KEPT_S:
                    self.pauses_monotonic_s.append((now - (wall - last_wall), now))
                last_wall = wall
                if self.t_s + self.dt_s <= wall:
                    self._new_tick()
                self._receive()  # once a pass, within the tick's budget: a flood cannot stall the steps
                steps = 0
                while self.t_s + self.dt_s <= wall and steps < 50:  # catch up, but never spiral
                    self.t_s += self.dt_s
                    self.px4.step(self.t_s, self.dt_s)
                    self.px4.telemetry(self.t_s)
                    self._transmit()
                    self._log()
                    if self.t_s >= self._next_scan_s:
                        self._scan()
                        self._next_scan_s += self.scan_period_s
                    steps += 1
                if steps == 50:  # more than 50 steps behind: drop the backlog rather than run ever later
                    start = time.monotonic() - self.t_s
                self._transmit()
                self.cloud_link.poll()  # flushes delayed cloud datagrams (and an Ouster's paced packets)
                wait = max(0.0, self.t_s + self.dt_s - (time.monotonic() - start))
                # Wake for a datagram only while the tick's budget lasts; once spent, sleep to the next tick.
                select.select([self.mav_link] if self._rx_open else [], [], [], min(wait, 0.01))
        finally:
            self.close()

    def close(self) -> None:
        if self.truth is not None:
            self._log_events()
            self.truth.close()
            self.truth = None
        self.mav_link.close()
        self.cloud_link.close()
        if self.tlog is not None:
            self.tlog.close()
            self.tlog = None


def run_sitl(mission: Mission, config: SitlConfig) -> int:
    """The `dualtrack sitl` command: run until SIGINT or SIGTERM, then stop cleanly. Exit 2 when the vehicle
    cannot start (a zenoh session that cannot open: a port in use, zenoh not installed; an Ouster emulated for a
    sensor no Ouster has, or without the Ouster SDK; a metadata file that cannot be created)."""
    from flight.cloud_ouster import OusterUnavailable
    from flight.cloud_zenoh import ZenohUnavailable

    try:
        sim = Simulator(mission, config)
    except (OSError, ValueError, ZenohUnavailable, OusterUnavailable) as exc:
        print(f"dualtrack sitl: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT

    def on_signal(signum, frame):
        sim.stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    print(
        f"dualtrack sitl: {mission.name} on {config.fdm}; MAVLink {config.mavlink_url} "
        f"(from {sim.mav_link.local_address[0]}:{sim.mav_link.local_address[1]}), cloud {config.cloud_url}; "
        f"warmed up in {sim.warm_up_s:.2f} s",
        flush=True,
    )
    sim.run()
    print(
        f"dualtrack sitl: stopped at t = {sim.t_s:.1f} s; longest pause of the loop {sim.longest_pause_s * 1e3:.0f} ms "
        f"(at t = {sim.longest_pause_at_s:.1f} s)",
        file=sys.stderr,
        flush=True,
    )
    return 0


def config_from_args(args) -> SitlConfig:
    """Build the configuration from `dualtrack sitl` options; raises ValueError on bad values."""
    wind = tuple(float(x) for x in args.wind_mps.split(",")) if args.wind_mps else (0.0, 0.0, 0.0)
    if len(wind) != 3 or not all(math.isfinite(w) for w in wind):
        raise ValueError(f"--wind-mps: expected N,E,D in m/s, got {args.wind_mps!r}")
    parse_udp_url(args.mavlink)
    from flight.cloud_zenoh import is_zenoh_url
    from sitl.ouster_link import is_ouster_destination

    if not (is_zenoh_url(args.cloud) or is_ouster_destination(args.cloud)):
        parse_udp_url(args.cloud)  # zenoh:KEY and ouster:HOST:PORT are checked with their transport (SitlConfig)
    metadata = getattr(args, "ouster_metadata", None)
    if metadata and (Path(metadata).exists() or Path(metadata).is_symlink() or not Path(metadata).parent.is_dir()):
        raise ValueError(f"--ouster-metadata {metadata}: must name a new file in an existing folder")
    tlog = getattr(args, "tlog", None)
    if tlog and (Path(tlog).exists() or Path(tlog).is_symlink() or not Path(tlog).parent.is_dir()):
        raise ValueError(f"--tlog {tlog}: must name a new file in an existing folder")
    key_file = getattr(args, "mavlink_key_file", None)
    mavlink_key = load_key_file(key_file) if key_file else None  # KeyFileError is a ValueError: exit 2
    return SitlConfig(
        mavlink_url=args.mavlink,
        cloud_url=args.cloud,
        fdm=args.fdm,
        log_dir=str(Path(args.log)) if args.log else None,
        mavlink_faults=LinkFaults(args.mavlink_loss, args.mavlink_delay_ms / 1000.0),
        cloud_faults=LinkFaults(args.cloud_loss, args.cloud_delay_ms / 1000.0),
        wind_ned_mps=wind,
        gusts=args.gusts,
        seed=args.seed,
        mavlink_key=mavlink_key,
        zenoh_listen=tuple(getattr(args, "zenoh_listen", None) or ()),
        zenoh_connect=tuple(getattr(args, "zenoh_connect", None) or ()),
        tlog_path=str(Path(args.tlog)) if getattr(args, "tlog", None) else None,
        ouster_metadata_path=str(Path(metadata)) if metadata else None,
    )
