"""`dualtrack sitl MISSION`: the simulated vehicle in real time, over real UDP.

One loop, one thread: physics at a fixed step, paced by the wall clock; MAVLink in and out (sitl/px4.py
decides what to say); a LiDAR scan at the sensor's rate, sent as the cloud stream; and the ground-truth
log. The simulation clock (seconds since start) is the clock of MAVLink's time_boot_ms and of the cloud's
capture times, so the two streams agree.
"""

from __future__ import annotations

import math
import select
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flight.cloud_wire import encode_scan
from flight.mission import Mission
from flight.udp_url import parse_udp_url
from sitl.link import LinkFaults, UdpEndpoint
from sitl.px4 import Home, Px4
from sitl.truth_log import TruthLog
from sitl.vehicle import VehicleModel
from sitl.world import World

FDMS = ("jsbsim", "simple")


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
        from sitl.lidar import LidarConfig, LidarSimulator

        self.mission = mission
        self.config = config
        self.world = World.from_mission(mission)
        self.model = make_model(config.fdm)
        home_ned = np.array([mission.start[0], mission.start[1], 0.0])  # on the ground below the start
        self.model.reset(home_ned, 0.0)
        self.model.set_wind(np.asarray(config.wind_ned_mps, dtype=float), config.gusts)
        self.px4 = Px4(self.model, self.world, Home(position_ned=home_ned))
        self.lidar = LidarSimulator(self.world, LidarConfig.from_mission(mission), seed=config.seed)
        self.scan_period_s = 1.0 / mission.sensor.rate_hz
        self.dt_s = 1.0 / (config.physics_hz or (250.0 if config.fdm == "jsbsim" else 100.0))
        self.mav_link = UdpEndpoint(parse_udp_url(config.mavlink_url), config.mavlink_faults, seed=config.seed)
        self.cloud_link = UdpEndpoint(parse_udp_url(config.cloud_url), config.cloud_faults, seed=config.seed + 1)
        self.garbage_datagrams = 0
        self.rejected_messages = 0
        self._stop = threading.Event()
        self.t_s = 0.0
        self._scan_id = 0
        self._next_scan_s = 0.0
        self.truth = None
        if config.log_dir:
            meta = {
                "mission": mission.name,
                "mission_file": str(mission.base_dir),
                "config": asdict(config),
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
        self.warm_up_s = self._warm_up()

    def _warm_up(self) -> float:
        """Cast one scan, encode it and query the world's clearance once, unsent and unlogged, before the
        clock starts: the first of each builds a structure (Open3D's ray-casting scene and its distance
        query) or loads a library, which would otherwise silence the vehicle for a moment in its first
        second. Returns the seconds it took."""
        begin = time.monotonic()
        s = self.px4.state
        encode_scan(self.lidar.scan(s.position_ned, s.quaternion_wxyz, 0.0, 0))
        self.world.clearance(s.position_ned, 0.0)
        return time.monotonic() - begin

    def stop(self) -> None:
        self._stop.set()

    @staticmethod
    def _parse(data: bytes) -> list:
        """The messages of one datagram. A UDP datagram holds whole messages, so each gets a fresh parser:
        garbage in one datagram can never swallow the next one's message."""
        parser = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        parser.robust_parsing = True
        return parser.parse_buffer(data) or []

    def _receive(self) -> None:
        for data, addr in self.mav_link.poll():
            try:
                messages = self._parse(data)
            except Exception:  # pymavlink raises on some garbage even when robust: drop it, count it
                self.garbage_datagrams += 1
                continue
            for msg in messages:
                if msg.get_type() == "BAD_DATA":
                    self.garbage_datagrams += 1
                    continue
                try:
                    self.px4.handle(msg, addr, self.t_s)
                except Exception as exc:  # a message we cannot act on never stops the vehicle
                    self.rejected_messages += 1
                    self.px4.statustext(mavlink.MAV_SEVERITY_WARNING, f"Ignored {msg.get_type()}: {exc}"[:50])

    def _transmit(self) -> None:
        for msg, to in self.px4.drain():
            self.mav_link.send(msg.pack(self.px4.mav), to)

    def _scan(self) -> None:
        s = self.px4.state
        cloud = self.lidar.scan(s.position_ned, s.quaternion_wxyz, self.t_s, self._scan_id)
        for datagram in encode_scan(cloud):
            self.cloud_link.send(datagram)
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
                wall = time.monotonic() - start
                if wall - last_wall > self.longest_pause_s:
                    self.longest_pause_s, self.longest_pause_at_s = wall - last_wall, self.t_s
                last_wall = wall
                steps = 0
                while self.t_s + self.dt_s <= wall and steps < 50:  # catch up, but never spiral
                    self._receive()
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
                self._receive()
                self._transmit()
                self.cloud_link.poll()  # flushes delayed cloud datagrams
                wait = max(0.0, self.t_s + self.dt_s - (time.monotonic() - start))
                select.select([self.mav_link], [], [], min(wait, 0.01))
        finally:
            self.close()

    def close(self) -> None:
        if self.truth is not None:
            self._log_events()
            self.truth.close()
            self.truth = None
        self.mav_link.close()
        self.cloud_link.close()


def run_sitl(mission: Mission, config: SitlConfig) -> int:
    """The `dualtrack sitl` command: run until SIGINT or SIGTERM, then stop cleanly."""
    sim = Simulator(mission, config)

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
    parse_udp_url(args.cloud)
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
    )
