"""`python -m flight --mission M`: the flight process. It connects to PX4 through MAVSDK (native asyncio
API), listens for the LiDAR cloud stream, and flies the mission's reference with the dual-agent Brain in
offboard velocity mode at 25 Hz.

    python -m flight --mission missions/five_obstacles.yaml
        [--mavlink udpin://127.0.0.1:14540] [--cloud udpin://127.0.0.1:15000]
        [--log runs/flights/<timestamp>] [--config FILE] [--models DIR]

The sequence:
1. Everything given is validated before anything is opened: the mission (`load_mission`), the policies
   (`load_agent("dual", ...)`: missing or mismatched files are refused), the addresses, the config file.
   Any of them wrong: a clear message and exit status 2, before connecting, let alone arming. Then the
   decision core is warmed (every compiled kernel compiled or loaded for every signature a flight gives
   it, both policies run: `Brain.rehearse`), and the process says how long that took.
2. Listen for the cloud and connect to the autopilot; wait for the telemetry, the vehicle's health (local
   position, home, armable; on the ground, disarmed) and a first fresh cloud. No cloud: no arming; each
   wait has a timeout with its own message, and exit status 1.
   A mission's start farther than `max_start_distance_m` (5 m) from the vehicle: not arming, exit 2.
3. Arm; set a zero velocity setpoint (offboard needs a setpoint before it starts, as PX4 requires);
   start OFFBOARD and wait until the vehicle reports it.
4. The loop (flight/loop.py): climb to the start under the brake guard (`Brain.transit`), track with
   the Brain until within the goal radius, hold the goal 1 s, check what stands under it
   (flight/landing.py) and, if something does, move to a clear spot beside it. The watchdogs are there.
5. Land and wait until the vehicle is on the ground and disarmed: exit status 0. No clear spot to land
   on: hold (HOLD mode, no landing) and exit 1, leaving the vehicle to the pilot. A mission timeout also
   lands, with status 1. The vehicle leaving OFFBOARD (the pilot, a failsafe) and a lost link end with
   status 1 and no further command. SIGINT or SIGTERM: hold, land, exit 1 (a second signal exits at
   once, leaving the vehicle in LAND).

The log (flight/log/writer.py) goes to --log DIR/flight.mcap (default runs/flights/<timestamp>).

--config FILE is a YAML mapping of any of: mission, mavlink (udpin://, udpout:// or serial://DEVICE:BAUD, e.g.
serial:///dev/ttyAMA0:921600), cloud, log (`{timestamp}` in it is replaced by the start time), models (paths
relative to the file's folder), connect_timeout_s, ready_timeout_s, cloud_timeout_s, land_timeout_s,
max_start_distance_m (the farthest the mission's start may be from the vehicle when it arms: 5 m by default),
`limits` (flight.loop.LoopLimits' fields: stall_s, telemetry_stale_s, link_lost_s, offboard_loss_wait_s,
goal_hold_s), and who is believed (docs/companion.md, "Security"): autopilot_system_id and
autopilot_component_id (1, 1), autopilot_endpoint (IPV4:PORT, for udpin: the only endpoint the MAVLink gate
believes), cloud_sender (IPV4:PORT, or IPV4 for any port: the only sender the cloud receiver pins),
mavlink_key_file or mavlink_key (MAVLink 2 signing; UDP only), cloud_key_file or cloud_key (the
cloud stream's MAC key: one is required unless --insecure-cloud). A config file that holds a key inline must
be readable by its owner only, as must a key file. Options on the command line win over the file.
deploy/companion.yaml is an example.

The process ends with os._exit once its log is closed and MAVSDK released, so that a MAVSDK call still
blocked in a worker thread on a dead link can never keep it alive.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

PROCESS_START_S = time.monotonic()


import argparse  # noqa: E402
import asyncio  # noqa: E402
import dataclasses  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import signal  # noqa: E402
from collections.abc import Callable  # noqa: E402
from datetime import datetime  # noqa: E402
from typing import Annotated, Any  # noqa: E402

import numpy as np  # noqa: E402
from pydantic import BaseModel, ConfigDict, Field, ValidationError  # noqa: E402

from flight import safe_yaml  # noqa: E402
from flight.cloud_wire import VERSION as CLOUD_STREAM_VERSION  # noqa: E402
from flight.exit_codes import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK, StrictParser  # noqa: E402
from flight.keys import KeyFileError  # noqa: E402
from flight.loop import LoopLimits  # noqa: E402
from flight.udp_url import UrlError, parse_udp_url  # noqa: E402

# Loopback unless configured otherwise: on a companion computer PX4 arrives over a UART (serial://) or from
# a local router; listening on every interface is a choice the config file makes (docs/companion.md).
DEFAULT_MAVLINK = "udpin://127.0.0.1:14540"
DEFAULT_CLOUD = "udpin://127.0.0.1:15000"
POLL_S = 0.02
# A scan stamped more than this ahead of the vehicle's clock is refused (docs/cloud-stream.md): clock
# estimation and a bridge's stamping err by milliseconds, a forged or broken stamp by more.
CLOUD_FUTURE_TOLERANCE_S = 0.1


class ConfigError(ValueError):
    """A config file or option that cannot be used (exit status 2)."""


PositiveReal = Annotated[float, Field(strict=False, gt=0.0, allow_inf_nan=False)]


class _LimitsFile(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    stall_s: PositiveReal = LoopLimits.stall_s
    telemetry_stale_s: PositiveReal = LoopLimits.telemetry_stale_s
    link_lost_s: PositiveReal = LoopLimits.link_lost_s
    offboard_loss_wait_s: PositiveReal = LoopLimits.offboard_loss_wait_s
    goal_hold_s: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = LoopLimits.goal_hold_s


class _ConfigFile(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    mission: str | None = None
    mavlink: str | None = None
    cloud: str | None = None
    log: str | None = None
    models: str | None = None
    connect_timeout_s: PositiveReal = 10.0
    ready_timeout_s: PositiveReal = 20.0
    cloud_timeout_s: PositiveReal = 10.0
    land_timeout_s: PositiveReal = 60.0
    max_start_distance_m: PositiveReal = 5.0
    mavlink_key: str | None = None  # 64 hex characters: MAVLink 2 signing (flight/mavlink_gate.py)
    mavlink_key_file: str | None = None  # or the key in a file of its own (mode 600)
    cloud_key: str | None = None  # 64 hex characters: the cloud stream's MAC key (docs/cloud-stream.md)
    cloud_key_file: str | None = None
    autopilot_system_id: Annotated[int, Field(ge=1, le=255)] = 1
    autopilot_component_id: Annotated[int, Field(ge=1, le=255)] = 1
    autopilot_endpoint: str | None = None  # udpin: "HOST:PORT", the only endpoint the gate believes
    cloud_sender: str | None = None  # "HOST:PORT" or "HOST": the only cloud sender pinned (docs/cloud-stream.md)
    zenoh_connect: list[str] | None = None  # with cloud: zenoh:KEY, the endpoints to connect to
    zenoh_listen: list[str] | None = None
    cloud_mount: str | None = None  # "X,Y,Z,ROLL,PITCH,YAW" (m, deg), for sources that do not carry it
    ouster_metadata: str | None = None  # with cloud: ouster:HOST, the sensor's metadata JSON
    ouster_lidar_port: Annotated[int, Field(ge=1, le=65535)] | None = None
    ouster_imu_port: Annotated[int, Field(ge=1, le=65535)] | None = None
    limits: _LimitsFile = Field(default_factory=_LimitsFile)


@dataclasses.dataclass(frozen=True)
class FlightSettings:
    """Everything the flight process was told, resolved: paths, addresses, timeouts (s), loop limits."""

    mission: Path
    mavlink: str
    cloud: str
    log_dir: Path
    models_dir: Path | None
    connect_timeout_s: float
    ready_timeout_s: float
    cloud_timeout_s: float
    land_timeout_s: float
    limits: LoopLimits
    debug_stall_at_s: float | None = None
    max_start_distance_m: float = 5.0
    mavlink_key: bytes | None = dataclasses.field(default=None, repr=False)  # a secret: never logged
    cloud_key: bytes | None = dataclasses.field(default=None, repr=False)  # a secret: never logged
    insecure_cloud: bool = False  # --insecure-cloud: the cloud stream read unauthenticated (warned, logged)
    autopilot_system_id: int = 1
    autopilot_component_id: int = 1
    autopilot_endpoint: tuple[str, int] | None = None
    cloud_sender: tuple[str, int | None] | None = None  # (host, port or None: any port)
    # --cloud zenoh:KEY (flight/cloud_zenoh.py): the zenoh endpoints, and the sensor's mounting (None: the
    # mission's sensor.mount), which a PointCloud2 does not carry
    zenoh_connect: tuple[str, ...] = ()
    zenoh_listen: tuple[str, ...] = ()
    cloud_mount: tuple[float, ...] | None = None
    # --cloud ouster:HOST (flight/cloud_ouster.py): the sensor's metadata file (None: fetched from HOST) and
    # the ports its packets come to
    ouster_metadata: Path | None = None
    ouster_lidar_port: int = 7502
    ouster_imu_port: int = 7503

    @property
    def ouster_host(self) -> str | None:
        """The sensor of an `ouster:HOST` cloud source, else None."""
        from flight.cloud_ouster import is_ouster_url, parse_ouster_url

        return parse_ouster_url(self.cloud) if is_ouster_url(self.cloud) else None

    @property
    def zenoh_key(self) -> str | None:
        """The zenoh key of a `zenoh:KEY` cloud source, else None (the UDP cloud stream)."""
        from flight.cloud_zenoh import is_zenoh_url, parse_zenoh_url

        return parse_zenoh_url(self.cloud) if is_zenoh_url(self.cloud) else None


def build_parser() -> argparse.ArgumentParser:
    p = StrictParser(
        prog="python -m flight", description="The dualtrack flight process: fly a mission over PX4 offboard."
    )
    p.add_argument("--mission", metavar="M", help="mission file (YAML)")
    p.add_argument(
        "--sensor",
        metavar="SENSOR",
        help="the LiDAR, over the mission's sensor: section, as `dualtrack sitl --sensor` takes it (a preset such "
        "as ouster-os1-64, key=value items, or both); the decision core's near-field memory follows its minimum "
        "range, and the log records it for replay",
    )
    p.add_argument("--mavlink", metavar="URL", help=f"MAVLink address (default {DEFAULT_MAVLINK})")
    p.add_argument(
        "--cloud",
        metavar="URL",
        help=f"where the LiDAR's clouds come from: udpin://HOST:PORT, the cloud stream (default {DEFAULT_CLOUD}), "
        "zenoh:KEY, a ROS 2 PointCloud2 topic over zenoh (zenoh-bridge-ros2dds; flight/cloud_zenoh.py), or "
        "ouster:HOST, an Ouster sensor's lidar packets (the Ouster SDK; flight/cloud_ouster.py)",
    )
    p.add_argument(
        "--ouster-metadata",
        metavar="FILE",
        help="with --cloud ouster:HOST: the sensor's metadata JSON (ouster-cli source HOST metadata > FILE.json); "
        "default: fetched from HOST's HTTP API at start",
    )
    p.add_argument(
        "--ouster-lidar-port",
        type=int,
        metavar="PORT",
        help="with --cloud ouster:HOST: the UDP port the sensor sends its lidar packets to (default 7502)",
    )
    p.add_argument(
        "--ouster-imu-port",
        type=int,
        metavar="PORT",
        help="with --cloud ouster:HOST: the UDP port of its IMU packets, listened on and not read (default 7503)",
    )
    p.add_argument(
        "--zenoh-connect",
        action="append",
        metavar="ENDPOINT",
        help="with --cloud zenoh:KEY: a zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (the default, "
        "zenoh-bridge-ros2dds's); repeatable",
    )
    p.add_argument(
        "--zenoh-listen",
        action="append",
        metavar="ENDPOINT",
        help="with --cloud zenoh:KEY: a zenoh endpoint to listen on for publishers (default none); repeatable",
    )
    p.add_argument(
        "--cloud-mount",
        metavar="X,Y,Z,R,P,Y",
        help="with --cloud zenoh:KEY or ouster:HOST: the LiDAR's origin on the body (FRD, m) and its sensor-to-body "
        "roll, pitch, yaw (deg), which neither carries (default the mission's sensor.mount); write "
        "--cloud-mount=-0.05,0,0,0,0,0 when the first number is negative",
    )
    p.add_argument(
        "--mavlink-key-file",
        metavar="FILE",
        help="MAVLink 2 signing key (64 hex characters, a file only its owner can read): every message to the "
        "autopilot is signed and only validly signed ones from it are believed (default: `mavlink_key` of "
        "--config, else unsigned)",
    )
    p.add_argument(
        "--cloud-key-file",
        metavar="FILE",
        help="the cloud stream's MAC key (64 hex characters, a file only its owner can read): only scans signed "
        "with it are believed (default: `cloud_key` of --config; one of them, or --insecure-cloud, is required)",
    )
    p.add_argument(
        "--insecure-cloud",
        action="store_true",
        help="read the cloud stream without authentication: anyone who can reach its port can feed the vehicle "
        "obstacles, or none (a warning at start and in the log)",
    )
    p.add_argument("--log", metavar="DIR", help="log folder (default runs/flights/<timestamp>)")
    p.add_argument("--config", metavar="FILE", help="YAML settings (see the module docstring)")
    p.add_argument("--models", metavar="DIR", help="folder of trt.onnx and cva.onnx (default the shipped ones)")
    p.add_argument(
        "--max-start-distance",
        type=float,
        metavar="M",
        help="refuse to arm when the mission's start is farther than this from the vehicle (default 5 m)",
    )
    p.add_argument(
        "--warm-up",
        action="store_true",
        help="only compile (or load) the decision core's kernels into the cache and run the policies once, then "
        "exit: run it after an install or an upgrade, as the service's user (docs/companion.md)",
    )
    p.add_argument("--debug-stall-at", type=float, metavar="S", help=argparse.SUPPRESS)  # test hook
    return p


def resolve_settings(args: argparse.Namespace) -> FlightSettings:
    """The settings from the options and the config file; raises ConfigError or UrlError."""
    base = Path.cwd()
    cfg = _ConfigFile()
    if args.config:
        path = Path(args.config)
        from flight.keys import check_not_writable

        check_not_writable(path, "config file")  # KeyFileError: exit 2, "chmod go-w"
        try:
            data = safe_yaml.load_file(path, what="config file")  # bounded, like a mission file
        except safe_yaml.SafeYamlError as exc:
            where = safe_yaml.bounded_path(path) + ("" if exc.line is None else f":{exc.line}")
            raise ConfigError(f"{where}: cannot read the config file: {exc.message}") from None
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of settings, got {type(data).__name__}")
        try:
            cfg = _ConfigFile.model_validate(data)
        except ValidationError as exc:
            problems = "; ".join(
                f"{'.'.join(safe_yaml.one_line(str(x), 60) for x in e['loc'])}: {e['msg']}" for e in exc.errors()
            )
            raise ConfigError(safe_yaml.one_line(f"{safe_yaml.bounded_path(path)}: {problems}", 500)) from exc
        base = path.resolve().parent

    def from_file(value: str | None) -> Path | None:
        return None if value is None else (base / value)

    mission = Path(args.mission) if args.mission else from_file(cfg.mission)
    if mission is None:
        raise ConfigError("no mission: give --mission M (or `mission:` in --config)")
    mavlink = args.mavlink or cfg.mavlink or DEFAULT_MAVLINK
    cloud = args.cloud or cfg.cloud or DEFAULT_CLOUD
    check_mavlink_url(mavlink)
    source = _source_settings(args, cfg, cloud, from_file)
    if source is None and not parse_udp_url(cloud).listens:
        raise UrlError(
            f"--cloud {cloud!r}: the flight process listens for the cloud; expected udpin://HOST:PORT, zenoh:KEY "
            "or ouster:HOST"
        )
    log_dir = expand_log_dir(Path(args.log) if args.log else from_file(cfg.log) or default_log_dir())
    models = Path(args.models) if args.models else from_file(cfg.models)
    if args.max_start_distance is not None and not (
        math.isfinite(args.max_start_distance) and args.max_start_distance > 0
    ):
        raise ConfigError("--max-start-distance: expected a positive distance in metres")
    if args.debug_stall_at is not None and not math.isfinite(args.debug_stall_at):
        raise ConfigError("--debug-stall-at: expected a finite time in seconds")
    return FlightSettings(
        mission=mission,
        mavlink=mavlink,
        cloud=cloud,
        log_dir=log_dir,
        models_dir=models,
        connect_timeout_s=cfg.connect_timeout_s,
        ready_timeout_s=cfg.ready_timeout_s,
        cloud_timeout_s=cfg.cloud_timeout_s,
        land_timeout_s=cfg.land_timeout_s,
        limits=LoopLimits(**cfg.limits.model_dump()),
        debug_stall_at_s=args.debug_stall_at,
        max_start_distance_m=args.max_start_distance
        if args.max_start_distance is not None
        else cfg.max_start_distance_m,
        mavlink_key=_mavlink_key(args, cfg, mavlink, from_file),
        cloud_key=_cloud_key(args, cfg, from_file, unsigned_source=source is not None and cloud),
        insecure_cloud=bool(args.insecure_cloud),
        autopilot_system_id=cfg.autopilot_system_id,
        autopilot_component_id=cfg.autopilot_component_id,
        autopilot_endpoint=_endpoint(cfg.autopilot_endpoint, mavlink),
        cloud_sender=_cloud_sender(cfg.cloud_sender),
        **(source or {}),
    )


def _source_settings(args: argparse.Namespace, cfg: _ConfigFile, cloud: str, from_file) -> dict | None:
    """The settings of a zenoh:KEY or ouster:HOST source (FlightSettings' zenoh_*, ouster_* and cloud_mount);
    None for the UDP stream, where their options are refused. Raises ConfigError."""
    from flight.cloud_ouster import DEFAULT_IMU_PORT, DEFAULT_LIDAR_PORT, is_ouster_url, parse_ouster_url
    from flight.cloud_zenoh import is_zenoh_url

    ouster = {
        "--ouster-metadata": args.ouster_metadata or cfg.ouster_metadata,
        "--ouster-lidar-port": args.ouster_lidar_port if args.ouster_lidar_port is not None else cfg.ouster_lidar_port,
        "--ouster-imu-port": args.ouster_imu_port if args.ouster_imu_port is not None else cfg.ouster_imu_port,
    }
    if not is_ouster_url(cloud):
        given = [name for name, v in ouster.items() if v is not None]
        if given:
            raise ConfigError(f"{', '.join(given)}: only with --cloud ouster:HOST")
    if not (is_ouster_url(cloud) or is_zenoh_url(cloud)):
        given = [
            name
            for name, v in (
                ("--zenoh-connect", args.zenoh_connect or cfg.zenoh_connect),
                ("--zenoh-listen", args.zenoh_listen or cfg.zenoh_listen),
                ("--cloud-mount", args.cloud_mount or cfg.cloud_mount),
            )
            if v
        ]
        if given:
            raise ConfigError(f"{', '.join(given)}: only with --cloud zenoh:KEY (the cloud stream carries its mount)")
        return None
    if is_zenoh_url(cloud):
        return _zenoh_settings(args, cfg, cloud)
    try:
        parse_ouster_url(cloud)
    except ValueError as exc:
        raise ConfigError(f"--cloud {exc}") from None
    if args.zenoh_connect or cfg.zenoh_connect or args.zenoh_listen or cfg.zenoh_listen:
        raise ConfigError("--zenoh-connect, --zenoh-listen: only with --cloud zenoh:KEY")
    ports = {}
    for name, v, default in (
        ("--ouster-lidar-port", ouster["--ouster-lidar-port"], DEFAULT_LIDAR_PORT),
        ("--ouster-imu-port", ouster["--ouster-imu-port"], DEFAULT_IMU_PORT),
    ):
        if v is not None and not 1 <= int(v) <= 65535:
            raise ConfigError(f"{name} {v}: expected a UDP port, 1-65535")
        ports[name] = int(v) if v is not None else default
    if ports["--ouster-lidar-port"] == ports["--ouster-imu-port"]:
        raise ConfigError("--ouster-lidar-port and --ouster-imu-port: two ports, not one")
    metadata = Path(args.ouster_metadata) if args.ouster_metadata else from_file(cfg.ouster_metadata)
    return {
        "ouster_metadata": metadata,
        "ouster_lidar_port": ports["--ouster-lidar-port"],
        "ouster_imu_port": ports["--ouster-imu-port"],
        "cloud_mount": _cloud_mount(args.cloud_mount or cfg.cloud_mount),
    }


def _cloud_mount(mount: str | None) -> tuple[float, ...] | None:
    """--cloud-mount X,Y,Z,ROLL,PITCH,YAW, checked (None when not given). Raises ConfigError."""
    numbers = None
    if mount:
        try:
            numbers = tuple(float(v) for v in mount.split(","))
        except ValueError:
            numbers = ()
        if len(numbers) != 6 or not all(math.isfinite(v) for v in numbers) or max(map(abs, numbers[:3])) > 10.0:
            raise ConfigError(f"--cloud-mount {mount[:80]!r}: expected X,Y,Z,ROLL,PITCH,YAW (m within +-10, degrees)")
    return numbers


def _zenoh_settings(args: argparse.Namespace, cfg: _ConfigFile, cloud: str) -> dict:
    """The zenoh source's settings (FlightSettings' zenoh_* and cloud_mount) for --cloud zenoh:KEY. Raises
    ConfigError."""
    from flight.cloud_zenoh import DEFAULT_CONNECT, parse_zenoh_url

    connect = args.zenoh_connect or cfg.zenoh_connect
    listen = args.zenoh_listen or cfg.zenoh_listen
    try:
        parse_zenoh_url(cloud)
    except ValueError as exc:
        raise ConfigError(f"--cloud {exc}") from None
    for endpoint in [*(connect or []), *(listen or [])]:
        if not isinstance(endpoint, str) or "/" not in endpoint or len(endpoint) > 200:
            raise ConfigError(
                f"zenoh endpoint {str(endpoint)[:80]!r}: expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447"
            )
    return {
        "zenoh_connect": tuple(connect) if connect else (() if listen else DEFAULT_CONNECT),
        "zenoh_listen": tuple(listen or ()),
        "cloud_mount": _cloud_mount(args.cloud_mount or cfg.cloud_mount),
    }


def _ipv4_endpoint(text: str, name: str, example: str, port_required: bool) -> tuple[str, int | None]:
    """`IPV4:PORT` (or `IPV4` alone when the port is not required: None, any port), strict: an address in
    dotted-quad form, as a socket reports it ("127.1" or "010.0.0.1" would never match one). ConfigError."""
    import ipaddress

    host, colon, port = text.rpartition(":") if ":" in text else (text, "", "")
    try:
        host = str(ipaddress.IPv4Address(host))
        if (port_required and not colon) or (
            colon and not (port.isascii() and port.isdigit() and 0 < int(port) < 65536)
        ):
            raise ValueError
    except ValueError:
        raise ConfigError(f"{name}: expected {example}, got {text[:60]!r}") from None
    return host, int(port) if colon else None


def _endpoint(text: str | None, mavlink: str) -> tuple[str, int] | None:
    """`autopilot_endpoint: IPV4:PORT`, for a udpin MAVLink address only."""
    if text is None:
        return None
    endpoint = _ipv4_endpoint(text, "autopilot_endpoint", "IPV4:PORT, e.g. 10.41.10.1:14580", port_required=True)
    if not mavlink.startswith("udpin://"):
        raise ConfigError("autopilot_endpoint: only for a udpin:// MAVLink address (udpout names its autopilot)")
    return endpoint


def _cloud_sender(text: str | None) -> tuple[str, int | None] | None:
    """`cloud_sender: IPV4:PORT` or `IPV4` (any port): the only address the cloud receiver pins
    (docs/cloud-stream.md)."""
    if text is None:
        return None
    example = "IPV4:PORT or IPV4, e.g. 10.41.10.2:7502 or 10.41.10.2"
    return _ipv4_endpoint(text, "cloud_sender", example, port_required=False)


def _key(option_file: str | None, inline: str | None, config_file: Path | None, name: str, config) -> bytes | None:
    """A key from, in this order: the command line's key file, the config's `NAME_file` (a path relative to
    the config), the config's inline `NAME` (the config file must then be readable by its owner only).
    None when none is given. Raises KeyFileError or ConfigError."""
    from flight.keys import check_private, load_key_file, parse_key

    if option_file:
        return load_key_file(option_file)
    if inline is not None and config_file is not None:
        raise ConfigError(f"{config}: `{name}` and `{name}_file`: give one or the other")
    if config_file is not None:
        return load_key_file(config_file)
    if inline is not None:
        check_private(Path(config), "config file")
        return parse_key(inline, f"{config}: {name}")
    return None


def _mavlink_key(args: argparse.Namespace, cfg: _ConfigFile, mavlink: str, from_file) -> bytes | None:
    """The MAVLink signing key (--mavlink-key-file, `mavlink_key_file:` or `mavlink_key:`); None: unsigned."""
    key = _key(args.mavlink_key_file, cfg.mavlink_key, from_file(cfg.mavlink_key_file), "mavlink_key", args.config)
    if key is None:
        return None
    if not mavlink.startswith(("udpin://", "udpout://")):
        raise ConfigError(f"{mavlink}: MAVLink signing is done by the flight process's gate, which speaks UDP only")
    return key


def _cloud_key(
    args: argparse.Namespace, cfg: _ConfigFile, from_file, unsigned_source: str | None = None
) -> bytes | None:
    """The cloud stream's key (--cloud-key-file, `cloud_key_file:` or `cloud_key:`); None only with
    --insecure-cloud. A zenoh or Ouster source (`unsigned_source`, its URL) has no MAC to check: it needs
    --insecure-cloud, and no key. Raises KeyFileError or ConfigError."""
    key = _key(args.cloud_key_file, cfg.cloud_key, from_file(cfg.cloud_key_file), "cloud_key", args.config)
    if unsigned_source:
        if key is not None or not args.insecure_cloud:
            what, secure = (
                ("an Ouster's lidar packets carry", "keep the sensor on its own link to this computer")
                if unsigned_source.startswith("ouster:")
                else ("a ROS 2 PointCloud2 carries", "secure the zenoh session")
            )
            raise ConfigError(
                f"--cloud {unsigned_source.split(':')[0]}: {what} no MAC, so dualtrack cannot tell who sent it: run "
                f"with --insecure-cloud and no cloud key, and {secure} (docs/companion.md)"
            )
        return None
    if key is not None and args.insecure_cloud:
        raise ConfigError("--insecure-cloud and a cloud key: give one or the other")
    if key is None and not args.insecure_cloud:
        raise ConfigError(
            "no cloud key: give --cloud-key-file FILE (or `cloud_key_file:` in --config), the key the LiDAR bridge "
            "signs the cloud stream with; or --insecure-cloud to read it unauthenticated (docs/cloud-stream.md)"
        )
    return key


SERIAL_SCHEMES = ("serial", "serial_flowcontrol")


def check_mavlink_url(url: str) -> None:
    """A MAVLink address MAVSDK can open: udpin://HOST:PORT, udpout://HOST:PORT, or a serial port as
    serial://DEVICE:BAUD (serial_flowcontrol://DEVICE:BAUD with RTS/CTS), e.g. serial:///dev/ttyAMA0:921600.
    Raises UrlError."""
    scheme, sep, rest = url.partition("://")
    if sep and scheme in SERIAL_SCHEMES:
        device, colon, baud = rest.rpartition(":")
        if not colon or not device.startswith("/") or not baud.isdigit() or int(baud) <= 0:
            raise UrlError(f"{url!r}: expected {scheme}://DEVICE:BAUD, e.g. serial:///dev/ttyAMA0:921600")
        return
    try:
        parse_udp_url(url)
    except UrlError as exc:
        raise UrlError(f"{exc}; or serial://DEVICE:BAUD for a serial port") from None


def expand_log_dir(path: Path) -> Path:
    """A log folder with `{timestamp}` in it (e.g. `log: /var/lib/dualtrack/flights/{timestamp}` in a config
    file, so that every flight of a service gets a new folder) gets the time of this start there."""
    if "{timestamp}" not in str(path):
        return path
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    candidate, n = Path(str(path).replace("{timestamp}", stamp)), 1
    while candidate.exists():
        n += 1
        candidate = Path(str(path).replace("{timestamp}", f"{stamp}-{n}"))
    return candidate


def default_log_dir() -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    path = Path("runs") / "flights" / stamp
    n = 1
    while path.exists():
        n += 1
        path = Path("runs") / "flights" / f"{stamp}-{n}"
    return path


# ---------------------------------------------------------------------------------------------------
# The flight


class FlightFailure(Exception):
    """The flight cannot go on; `str()` says why, for the pilot. Exit status 1."""


class Interrupted(FlightFailure):
    pass


class Flight:
    """One run of the flight process, from the validated inputs to the exit status."""

    def __init__(self, settings: FlightSettings, mission, brain, log, meta: dict):
        from flight.link import Link

        self.settings = settings
        self.mission = mission
        self.brain = brain
        self.log = log
        self.meta = meta
        self.link = Link(
            log.log_event,
            system_id=settings.autopilot_system_id,
            component_id=settings.autopilot_component_id,
            signing_key=settings.mavlink_key,
            autopilot_endpoint=settings.autopilot_endpoint,
        )
        self.clouds = None
        self.signals: list[str] = []
        self._signal_event: asyncio.Event | None = None

    # ---- messages, signals, waits ----------------------------------------------------------------

    def say(self, text: str, **fields: Any) -> None:
        print(f"flight: {text}", flush=True)
        self.log.log_event("message", text=text, **fields)

    def warn(self, text: str, **fields: Any) -> None:
        print(f"flight: {text}", file=sys.stderr, flush=True)
        self.log.log_event("error", text=text, **fields)

    def _on_signal(self, name: str) -> None:
        self.signals.append(name)
        self.log.log_event("signal", signal=name, count=len(self.signals))
        print(f"flight: {name} received" + (" again: exiting now" if len(self.signals) > 1 else ""), flush=True)
        if self._signal_event is not None:
            self._signal_event.set()

    def interrupted(self) -> str | None:
        return self.signals[0] if self.signals else None

    def _check_link(self) -> None:
        tel = self.link.telemetry
        now = time.monotonic()
        if not tel.connected or tel.silence_s(now) > self.settings.limits.link_lost_s:
            why = "disconnected" if not tel.connected else f"no telemetry for {tel.silence_s(now):.1f} s"
            raise FlightFailure(f"link to the vehicle lost on {self.settings.mavlink}: {why}")

    async def until(self, ready: Callable[[], bool], timeout_s: float, what: str, *, signals_allowed: int = 0) -> None:
        """Poll `ready()` until it holds; FlightFailure after timeout_s (saying `what` was awaited) or when
        the link is lost; Interrupted on more than `signals_allowed` signals."""
        end = time.monotonic() + timeout_s
        while not ready():
            if len(self.signals) > signals_allowed:
                raise Interrupted(f"{self.signals[-1]} received while waiting for {what}")
            if self.link.telemetry.received_at_s > -math.inf:
                self._check_link()
            if time.monotonic() > end:
                raise FlightFailure(f"timed out after {timeout_s:g} s waiting for {what}")
            await asyncio.sleep(POLL_S)

    async def interruptible(self, awaitable, what: str):
        """Await `awaitable`, or raise Interrupted as soon as a signal comes."""
        task = asyncio.ensure_future(awaitable)
        stop = asyncio.ensure_future(self._signal_event.wait())
        done, _ = await asyncio.wait({task, stop}, return_when=asyncio.FIRST_COMPLETED)
        stop.cancel()
        if task in done:
            return task.result()
        task.cancel()
        raise Interrupted(f"{self.signals[-1]} received while {what}")

    # ---- the sequence ----------------------------------------------------------------------------

    async def run(self) -> int:
        from flight.link import LinkAddressError, LinkError

        loop = asyncio.get_running_loop()
        self._signal_event = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self._on_signal, sig.name)
        code = EXIT_FAILED
        try:
            code = await self._run()
        except LinkAddressError as exc:
            self.warn(f"error: {exc}")
            code = EXIT_BAD_INPUT
        except (FlightFailure, LinkError) as exc:
            self.warn(f"failed: {exc}")
            code = EXIT_FAILED
        except Exception as exc:  # a bug: the log says so; closing the link below stops every setpoint
            import traceback

            traceback.print_exc()
            self.warn(f"failed: internal error {exc!r}; the setpoint stream stops, PX4's failsafe takes over")
            code = EXIT_FAILED
        finally:
            stats = self.clouds.stats if self.clouds is not None else None
            try:
                self.log.note_clocks(self.link.clock_report())
            except Exception as exc:  # the clocks are for the log: never in the way of closing the link
                self.warn(f"warning: the clocks were not recorded: {exc!r}")
            self.log.log_event(
                "exit",
                code=code,
                cloud_stats=dataclasses.asdict(stats) if stats is not None else None,
                cloud_scans=self.clouds.scans if self.clouds is not None else 0,
                setpoints_sent=self.link.setpoints_sent,
                mavlink_gate=self.link.gate.stats.as_dict() if self.link.gate is not None else None,
            )
            if stats is not None:
                print(f"flight: {cloud_summary(stats)}", flush=True)
            if self.link.gate is not None:
                print(f"flight: {mavlink_gate_summary(self.link.gate.stats)}", flush=True)
            await self.link.close()
            if self.clouds is not None:
                self.clouds.close()
        return code

    async def _run(self) -> int:
        """The sequence (the module's steps 2 to 5): listen for the cloud, connect, wait until the vehicle
        and the cloud are ready, arm, start offboard, fly the loop, then land or not (`_finish`)."""
        if not await self._listen_for_clouds():
            return EXIT_BAD_INPUT
        await self._connect_until_healthy()
        if not self._start_within_reach():
            return EXIT_BAD_INPUT
        await self._wait_for_clouds()
        flight_loop = await self._arm_and_start_offboard()
        outcome = await flight_loop.run()
        self.log.log_event("outcome", kind=outcome.kind, message=outcome.message)
        if flight_loop.first_track_setpoint_s is not None:
            self.log.log_event(
                "first_track_setpoint",
                since_process_start_s=round(flight_loop.first_track_setpoint_s - PROCESS_START_S, 3),
            )
        return await self._finish(outcome)

    async def _listen_for_clouds(self) -> bool:
        """Open the cloud receiver (self.clouds) and log it; False, said, when the address cannot be listened on."""
        from flight.cloud_rx import CloudReceiver
        from flight.keys import describe

        s = self.settings
        if s.zenoh_key is not None:
            return await self._subscribe_to_zenoh()
        if s.ouster_host is not None:
            return await self._listen_to_ouster()
        try:
            self.clouds = await CloudReceiver.open(
                s.cloud,
                key=s.cloud_key,
                insecure=s.insecure_cloud,
                vehicle_clock=self.link.clock.now,
                max_age_s=self.brain.config.stale_cloud_s,
                future_tolerance_s=CLOUD_FUTURE_TOLERANCE_S,
                sender_host=s.cloud_sender[0] if s.cloud_sender else None,
                sender_port=s.cloud_sender[1] if s.cloud_sender else None,
                on_event=self._cloud_event,
            )
        except OSError as exc:
            self.warn(f"error: cannot listen for the cloud on {s.cloud}: {exc}")
            return False
        self.log.log_event(
            "cloud_listening",
            url=s.cloud,
            receive_buffer_bytes=self.clouds.receive_buffer_bytes,
            key=describe(s.cloud_key),
            insecure=s.insecure_cloud,
        )
        if s.insecure_cloud:
            self.warn(
                f"WARNING: --insecure-cloud: the cloud stream on {s.cloud} is read without authentication; anyone "
                "who can reach that port can feed the vehicle obstacles, or none"
            )
        return True

    def _source_mount(self):
        """The sensor's mounting for a source that does not carry it: --cloud-mount, else the mission's."""
        from perception.cloud import SensorMount

        s = self.settings
        if s.cloud_mount is not None:
            return SensorMount.from_rpy_deg(s.cloud_mount[:3], s.cloud_mount[3:])
        m = self.mission.sensor.mount
        return SensorMount.from_rpy_deg(m.translation_m, m.rpy_deg)

    async def _listen_to_ouster(self) -> bool:
        """--cloud ouster:HOST: listen for the sensor's lidar packets (flight/cloud_ouster.py); False, said, when
        the SDK is missing, the metadata is bad or the ports cannot be opened."""
        from flight.cloud_ouster import OusterCloudSource, OusterMetadataError, OusterUnavailable

        s = self.settings
        mount = self._source_mount()
        try:
            self.clouds = await OusterCloudSource.open(
                s.ouster_host,
                vehicle_clock=self.link.clock.now,
                metadata=s.ouster_metadata,
                lidar_port=s.ouster_lidar_port,
                imu_port=s.ouster_imu_port,
                mount=mount,
                max_age_s=self.brain.config.stale_cloud_s,
                future_tolerance_s=CLOUD_FUTURE_TOLERANCE_S,
                on_event=self.log.log_event,
            )
        except (OSError, OusterMetadataError, OusterUnavailable) as exc:
            self.warn(f"error: cannot listen for the cloud from {s.cloud}: {exc}")
            return False
        info = self.clouds.info
        self.log.log_event(
            "cloud_listening",
            url=s.cloud,
            metadata=str(s.ouster_metadata) if s.ouster_metadata else "fetched from the sensor",
            product=str(info.prod_line),
            serial=str(info.sn),
            mode=f"{info.format.columns_per_frame}x{info.format.fps}",
            lidar_port=s.ouster_lidar_port,
            mount={"translation_m": list(mount.translation_m), "quaternion_wxyz": list(mount.quaternion_wxyz)},
            insecure=True,
        )
        self.warn(
            f"WARNING: --insecure-cloud: an Ouster's lidar packets on port {s.ouster_lidar_port} are believed "
            "unauthenticated: whoever can reach that port can feed the vehicle obstacles, or none"
        )
        return True

    async def _subscribe_to_zenoh(self) -> bool:
        """--cloud zenoh:KEY: subscribe to the PointCloud2 topic (flight/cloud_zenoh.py); False, said, when no
        zenoh session can be opened."""
        from flight.cloud_zenoh import ZenohCloudSource, ZenohUnavailable

        s = self.settings
        mount = self._source_mount()
        try:
            self.clouds = await ZenohCloudSource.open(
                s.zenoh_key,
                vehicle_clock=self.link.clock.now,
                mount=mount,
                max_age_s=self.brain.config.stale_cloud_s,
                future_tolerance_s=CLOUD_FUTURE_TOLERANCE_S,
                connect=s.zenoh_connect,
                listen=s.zenoh_listen,
                on_event=self.log.log_event,
            )
        except (OSError, ValueError, ZenohUnavailable) as exc:
            self.warn(f"error: cannot subscribe to the cloud on {s.cloud}: {exc}")
            return False
        self.log.log_event(
            "cloud_listening",
            url=s.cloud,
            zenoh_connect=list(s.zenoh_connect),
            zenoh_listen=list(s.zenoh_listen),
            mount={"translation_m": list(mount.translation_m), "quaternion_wxyz": list(mount.quaternion_wxyz)},
            insecure=True,
        )
        self.warn(
            f"WARNING: --insecure-cloud: clouds from {s.cloud} (zenoh {', '.join(s.zenoh_connect + s.zenoh_listen)}) "
            "are believed unauthenticated: whoever can publish on that key can feed the vehicle obstacles, or none"
        )
        return True

    async def _connect_until_healthy(self) -> None:
        """Connect to the autopilot and wait for its telemetry and health; FlightFailure unless the vehicle
        is on the ground, disarmed."""
        from mavsdk.plugins.telemetry import LandedState

        s, tel = self.settings, self.link.telemetry
        self.say(f"connecting to the vehicle on {s.mavlink}")
        await self.interruptible(self.link.connect(s.mavlink, s.connect_timeout_s), "connecting")
        self.say("autopilot found; waiting for its telemetry and health")
        await self.until(self._healthy, s.ready_timeout_s, "the vehicle's telemetry and health (local position, home)")
        if tel.armed or tel.landed_state != LandedState.ON_GROUND:
            raise FlightFailure(
                f"the vehicle is {'armed' if tel.armed else 'not on the ground'}; dualtrack takes off from the "
                "ground, disarmed"
            )

    def _healthy(self) -> bool:
        """Whether the vehicle may arm: PX4's health checks, fresh and finite telemetry, the clock synced."""
        s, tel = self.settings, self.link.telemetry
        h, now = tel.health, time.monotonic()
        return (
            h is not None
            and h.is_local_position_ok
            and h.is_home_position_ok
            and h.is_armable
            and tel.position_age_s(now) < s.limits.telemetry_stale_s
            and bool(np.all(np.isfinite(tel.position_ned)) and np.all(np.isfinite(tel.quaternion_wxyz)))
            and now - tel.attitude_at_s < s.limits.telemetry_stale_s
            and self.link.clock.synced
            and tel.flight_mode is not None
            and tel.armed is not None
            and tel.landed_state is not None
        )

    def _start_within_reach(self) -> bool:
        """Whether the mission's start is within max_start_distance_m of the vehicle; False, said, if not."""
        s, tel = self.settings, self.link.telemetry
        start_distance_m = float(np.linalg.norm(self.mission.start_ned - tel.position_ned))
        if not start_distance_m <= s.max_start_distance_m:  # `not <=`: a NaN position is refused too
            self.warn(
                f"error: the mission's start {np.round(self.mission.start_ned, 2).tolist()} is "
                f"{start_distance_m:.1f} m from the vehicle at {np.round(tel.position_ned, 2).tolist()} "
                f"(PX4's local frame), more than max_start_distance_m = {s.max_start_distance_m:g} m: not "
                "arming. Place the vehicle below the start, or check the mission's origin (docs/companion.md)",
                start_distance_m=start_distance_m,
            )
            return False
        return True

    async def _wait_for_clouds(self) -> None:
        """Wait for a first cloud (FlightFailure saying what came instead, when nothing valid did), then
        for a fresh one; say that the vehicle is ready."""
        s, tel = self.settings, self.link.telemetry
        try:
            await self.until(
                lambda: self.clouds.latest is not None,
                s.cloud_timeout_s,
                f"a first LiDAR cloud on {s.cloud} (no cloud: not arming)",
            )
        except FlightFailure as exc:
            self._raise_why_no_cloud(exc)
            raise
        stale_s = self.brain.config.stale_cloud_s
        await self.until(
            lambda: -CLOUD_FUTURE_TOLERANCE_S <= self._cloud_age_s() <= stale_s,  # a cloud from the future is not fresh
            max(2.0, 3 * stale_s),
            f"a fresh LiDAR cloud (the last one is {self._cloud_age_s():.2f} s old; not arming)",
        )
        self.say(
            f"ready: position {np.round(tel.position_ned, 2).tolist()}, cloud {len(self.clouds.latest.points_sensor)} "
            f"points, {self._cloud_age_s() * 1e3:.0f} ms old"
        )

    def _raise_why_no_cloud(self, exc: FlightFailure) -> None:
        """No first cloud came in time (exc): a FlightFailure that says so with what was refused, if
        datagrams came and were refused; returns if none was."""
        from flight.keys import describe

        s, cs = self.settings, self.clouds.stats
        if s.ouster_host is not None or s.zenoh_key is not None:  # the sources without the stream's MAC
            received, refused, hint = (
                (cs.packets, "error", "check that the metadata is this sensor's, in its current mode")
                if s.ouster_host is not None
                else (
                    cs.samples,
                    "refused",
                    "a PointCloud2 must hold float x, y, z and be stamped with this computer's clock (ROS time, "
                    "not use_sim_time)",
                )
            )
            if received:
                last = f" (the last {refused}: {self.clouds.last_error})" if self.clouds.last_error else ""
                raise FlightFailure(f"{exc}: {cloud_summary(cs)}{last}; {hint} (docs/companion.md)") from None
            return
        if cs.wrong_version:
            raise FlightFailure(
                f"{exc}: {cs.wrong_version} datagrams of another version of the cloud stream "
                f"came (an old sender?); this flight process reads version {CLOUD_STREAM_VERSION} only "
                "(docs/cloud-stream.md): update the LiDAR bridge"
            ) from None
        if cs.unauthenticated or cs.wrong_sender or cs.from_future or cs.too_old or cs.stale_replays:
            raise FlightFailure(
                f"{exc}: {cs.unauthenticated} datagrams failed authentication ({cs.wrong_key} of them signed "
                f"with another key than {describe(s.cloud_key)}), {cs.wrong_sender} came from another sender "
                f"than {self.clouds.reassembler.pinned_sender}, {cs.stale_replays} were authentic but stale "
                f"(a replay, or a bridge stamping on another clock), {cs.from_future} scans were stamped in the "
                f"future and {cs.too_old} too old on the vehicle's clock (docs/cloud-stream.md)"
            ) from None

    async def _arm_and_start_offboard(self):
        """Arm, send the first (zero velocity) setpoint and start OFFBOARD; the flight loop, ready to run.
        Offboard not started: the setpoint stream cut, the vehicle disarmed, the error raised."""
        from mavsdk.plugins.telemetry import FlightMode

        from flight.link import LinkError
        from flight.loop import FlightLoop

        s, tel = self.settings, self.link.telemetry
        await self.interruptible(self.link.arm(), "arming")
        self.say("armed")
        arm_position = tel.position_ned.copy()
        flight_loop = FlightLoop(
            self.link,
            self.clouds,
            self.brain,
            self.mission,
            self.log,
            limits=s.limits,
            interrupted=self.interrupted,
            debug_stall_at_s=s.debug_stall_at_s,
        )
        target = np.array(flight_loop.climb_target())
        # Offboard needs a setpoint before it starts (PX4): a zero velocity, so that nothing moves the
        # vehicle before the loop's first guarded command (a position setpoint would fly it unguarded).
        self.link.set_velocity_ned(np.zeros(3), flight_loop.yaw_rad)
        first_setpoint_s = time.monotonic() - PROCESS_START_S
        self.log.log_event("first_setpoint", since_process_start_s=round(first_setpoint_s, 3), target_ned=target)
        try:
            for attempt in range(3):
                try:
                    await self.interruptible(self.link.start_offboard(), "starting offboard")
                    break
                except LinkError:
                    if attempt == 2:
                        raise
                    await asyncio.sleep(0.3)
            await self.until(lambda: tel.flight_mode == FlightMode.OFFBOARD, 3.0, "the vehicle to report OFFBOARD")
        except (FlightFailure, LinkError):
            self.link.cut_setpoint_stream("offboard did not start")
            await self._disarm_on_ground()
            raise
        self.say(f"offboard: climbing to the start {target.tolist()} from {np.round(arm_position, 2).tolist()}")
        return flight_loop

    def _cloud_event(self, kind: str, **fields: Any) -> None:
        """The cloud receiver pinned a sender (a re-pin: the one before was silent): say it and log it."""
        self.log.log_event(kind, **fields)
        again = f", in place of {fields['previous']} (silent)" if fields.get("repin") else ""
        print(f"flight: cloud sender pinned: {fields.get('sender')}{again}", flush=True)

    def _cloud_age_s(self) -> float:
        latest = self.clouds.latest
        if latest is None:
            return math.inf
        return self.link.clock.now(time.monotonic()) - latest.capture_time_s

    async def _finish(self, outcome) -> int:
        """Land (or not) according to how the loop ended; the exit status."""
        from flight.link import LinkError

        kind = outcome.kind
        link = self.link
        if kind in ("link_lost", "offboard_left", "stalled", "disarmed"):
            self.warn(f"failed: {outcome.message}", outcome=kind)
            return EXIT_FAILED
        zero = np.zeros(3)
        if kind == "landing_blocked":  # hold rather than descend onto what stands below
            self.warn(outcome.message, outcome=kind)
            try:
                await link.hold()
                link.cut_setpoint_stream(kind)
                self.say("hold commanded; not landing")
            except LinkError as exc:
                self.warn(f"hold refused ({exc}); the vehicle holds its last position setpoint in OFFBOARD")
            return EXIT_FAILED
        try:
            if kind in ("interrupted", "stalled_no_failsafe"):
                self.warn(outcome.message, outcome=kind)
                link.set_velocity_ned(zero, self.brain.config.yaw_rad)  # brake now, while HOLD is asked for
                try:
                    await link.hold()
                    self.say("hold commanded")
                except LinkError as exc:
                    self.warn(f"hold refused ({exc}); landing")
                link.cut_setpoint_stream(kind)
                await self._wait_braked(2.0)
            else:
                if kind == "timeout":
                    link.set_velocity_ned(zero, self.brain.config.yaw_rad)  # no more tracking while LAND comes
                self.say(outcome.message, outcome=kind)
            await link.land()
            link.cut_setpoint_stream("landing")
            self.say("landing")
            await self._wait_landed()
        except Interrupted as exc:
            self.warn(f"failed: {exc}; the vehicle was left landing")
            return EXIT_FAILED
        except (FlightFailure, LinkError) as exc:
            self.warn(f"failed: {exc}")
            return EXIT_FAILED
        self.say("landed and disarmed")
        if kind == "goal":
            return EXIT_OK
        self.warn(f"failed: {outcome.message}", outcome=kind)
        return EXIT_FAILED

    async def _wait_braked(self, timeout_s: float) -> None:
        tel = self.link.telemetry
        try:
            await self.until(
                lambda: float(np.linalg.norm(tel.velocity_ned)) < 0.3, timeout_s, "braking", signals_allowed=1
            )
        except Interrupted:
            raise
        except FlightFailure:
            pass  # land anyway

    async def _wait_landed(self) -> None:
        from mavsdk.plugins.telemetry import LandedState

        tel = self.link.telemetry
        await self.until(
            lambda: tel.landed_state == LandedState.ON_GROUND and tel.armed is False,
            self.settings.land_timeout_s,
            "the vehicle to land and disarm",
            signals_allowed=1,
        )

    async def _disarm_on_ground(self) -> None:
        from flight.link import LinkError

        try:
            await self.link.disarm()
            self.say("disarmed")
        except LinkError as exc:
            self.warn(f"could not disarm: {exc}")


# ---------------------------------------------------------------------------------------------------
# Entry point


def prepare(args: argparse.Namespace):
    """Validate every input; (settings, mission, brain, meta, the mission as its file says it) or raise the
    error that means status 2. The mission flown has --sensor applied; the log keeps the file's text as it
    was validated, and the option in meta, which replay applies again."""
    from flight.mission import blind_rows, blind_rows_text, brain_config, load_mission, with_sensor
    from policies.reference import Reference

    settings = resolve_settings(args)
    as_written = load_mission(settings.mission)
    mission = with_sensor(as_written, getattr(args, "sensor", None))
    blind = blind_rows(mission.sensor)
    if blind:  # said before anything is armed, and kept in the log
        print(
            f"flight: warning: the sensor ({mission.sensor.vertical_min_deg:g} to {mission.sensor.vertical_max_deg:g} "
            f"deg) leaves the policy {blind_rows_text(blind)} of elevation: an obstacle only there is not seen "
            '(docs/companion.md, "Sensors")',
            file=sys.stderr,
        )
    reference = Reference.from_mission(mission)
    config = brain_config(mission)
    # Warming, before anything is opened, let alone armed.
    brain, warm = warmed_agent(reference, settings.models_dir, config)
    meta = {
        "argv": sys.argv,
        "mission": mission.name,
        "mission_file": str(Path(settings.mission).resolve()),
        "sensor": getattr(args, "sensor", None) or None,  # --sensor over the mission's section (replay redoes it)
        "sensor_blind_deg": [list(band) for band in blind],  # the policy's rows no beam reaches (blind_rows)
        "models": {"trt": str(brain.trt.path), "cva": str(brain.cva.path)},
        "settings": loggable_settings(settings),
        "brain_config": dataclasses.asdict(config),
        "python": platform.python_version(),
        "versions": _versions(),
        "started": datetime.now().isoformat(timespec="seconds"),
        "warm_up": warm,
    }
    return settings, mission, brain, meta, as_written


def loggable_settings(settings: FlightSettings) -> dict:
    """The settings for the log: every key (a field named *_key) replaced by its fingerprint, never itself."""
    from flight.keys import redacted

    return redacted(settings)


def warmed_agent(reference, models_dir, config=None):
    """The dual agent for `reference`, warmed: built (every compiled kernel compiled, from an empty cache,
    or loaded) and rehearsed (every signature a flight gives a kernel, both policies run once;
    `Brain.rehearse`, perception.jit). (brain, what the warming took: seconds, the kernel signatures in
    the process and how many of them it compiled or loaded, numba's cache). Raises PolicyLoadError."""
    from perception import jit as kernels
    from policies.brain import load_agent

    begin, before = time.monotonic(), kernels.signature_count()
    brain = load_agent("dual", reference, models_dir, config)
    signatures = brain.rehearse().signatures
    return brain, {
        "seconds": round(time.monotonic() - begin, 3),
        "signatures": signatures,
        "compiled_or_loaded": signatures - before,
        "numba_cache_dir": os.environ.get("NUMBA_CACHE_DIR") or "__pycache__ beside the sources",
    }


def warm_up_only(args: argparse.Namespace) -> int:
    """`--warm-up`: warm the decision core with the policies (--models, or the shipped ones) on a straight
    line (`warmed_agent`: the kernels go into numba's cache, NUMBA_CACHE_DIR or __pycache__ beside the
    sources) and say how long it took; exit 0, or 2 for policies that cannot be loaded."""
    from policies.reference import Reference
    from policies.runtime import PolicyLoadError

    line = Reference(np.array([[0.0, 0.0, -2.0], [10.0, 0.0, -2.0]]))
    try:
        _, warm = warmed_agent(line, args.models)
    except PolicyLoadError as exc:
        print(f"flight: error: invalid policy: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(
        f"flight: warmed up in {warm['seconds']:.2f} s: {warm['compiled_or_loaded']} kernel signatures "
        f"compiled or loaded ({warm['numba_cache_dir']})",
        flush=True,
    )
    return EXIT_OK


def mavlink_gate_summary(stats) -> str:
    """One line for the pilot: what the MAVLink gate passed and refused (flight.mavlink_gate.GateStats)."""
    line = f"MAVLink gate: autopilot at {stats.pinned or 'never heard'}; {stats.to_mavsdk} frames in, "
    line += f"{stats.to_autopilot} out"
    refused = [
        (stats.foreign_datagrams, f"datagrams from {len(stats.foreign_endpoints)} other endpoints"),
        (stats.wrong_system, "frames of other systems"),
        (stats.unsigned, "unsigned frames"),
        (stats.bad_signature, "badly signed frames"),
        (stats.replayed, "replayed frames"),
        (stats.unsignable, "frames MAVSDK sent that could not be signed"),
        (stats.garbage, "datagrams with garbage"),
    ]
    parts = [f"{n} {what}" for n, what in refused if n]
    return line + ("; refused " + ", ".join(parts) if parts else "; nothing refused")


def cloud_summary(stats) -> str:
    """One line for the pilot on the cloud source: the UDP stream's (below), zenoh's or an Ouster's."""
    from flight.cloud_ouster import OusterStats, ouster_stream_summary
    from flight.cloud_zenoh import ZenohStats, zenoh_stream_summary

    if isinstance(stats, OusterStats):
        return ouster_stream_summary(stats)
    return zenoh_stream_summary(stats) if isinstance(stats, ZenohStats) else cloud_stream_summary(stats)


def cloud_stream_summary(stats) -> str:
    """One line for the pilot: what the cloud stream delivered and lost (flight.cloud_wire counters)."""
    line = (
        f"cloud stream: {stats.scans_delivered} scans ({stats.scans_completed} whole, {stats.scans_partial} with "
        f"{stats.sectors_missing} sectors missing in all), {stats.scans_dropped} dropped, {stats.datagrams} datagrams"
    )
    dropped = [
        f"{n} {what}"
        for n, what in (
            (stats.malformed, "malformed"),
            (stats.wrong_version, "of another stream version"),
            (stats.duplicates, "duplicate"),
            (stats.late, "late"),
            (stats.unauthenticated, "unauthenticated"),
            (stats.wrong_sender, "from another sender"),
            (stats.stale_replays, "replayed (authentic but stale, from another sender)"),
            (stats.unpinned_unsynced, "before the vehicle's clock was known"),
        )
        if n
    ]
    line += f"; {', '.join(dropped)} datagrams dropped" if dropped else ""
    refused = [
        f"{n} {what}"
        for n, what in (
            (stats.from_future, "from the future"),
            (stats.too_old, "too old"),
            (stats.unsynced, "before the vehicle's clock was known"),
        )
        if n
    ]
    line += f"; scans refused: {', '.join(refused)}" if refused else ""
    return line + (f"; sender re-pinned {stats.repins} times" if stats.repins else "")


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("dualtrack", "mavsdk", "onnxruntime", "numpy"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def main(argv: list[str] | None = None) -> int:
    from flight.log.writer import FlightLog
    from flight.mission import MissionError
    from policies.runtime import PolicyLoadError

    args = build_parser().parse_args(argv)
    if args.warm_up:
        return warm_up_only(args)
    try:
        settings, mission, brain, meta, as_written = prepare(args)
    except KeyboardInterrupt:
        print("flight: interrupted before anything started", file=sys.stderr)
        return EXIT_FAILED
    except MissionError as exc:
        print(f"flight: error: invalid mission: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except PolicyLoadError as exc:
        print(f"flight: error: invalid policy: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (ConfigError, UrlError, KeyFileError) as exc:
        print(f"flight: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        log = FlightLog.open(settings.log_dir, meta, as_written, brain=brain)
    except OSError as exc:
        print(f"flight: error: cannot write the log to {settings.log_dir}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"flight: {mission.name}: log in {settings.log_dir}", flush=True)
    warm = meta["warm_up"]
    print(
        f"flight: warmed up in {warm['seconds']:.2f} s: {warm['compiled_or_loaded']} kernel signatures compiled or "
        f"loaded, {warm['signatures']} in all, both policies run",
        flush=True,
    )
    loop = asyncio.new_event_loop()
    try:
        return loop.run_until_complete(Flight(settings, mission, brain, log, meta).run())
    finally:
        log.close()
        loop.close()  # does not wait for executor threads (a MAVSDK call blocked on a dead link)


def run_and_exit(argv: list[str] | None = None) -> None:
    """`python -m flight`: main(), then os._exit once the output is flushed (a MAVSDK call still blocked in a
    worker thread on a dead link never keeps the process alive)."""
    status = main(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


if __name__ == "__main__":
    if __package__ in (None, ""):  # `python flight/main.py`: flight/ would be on sys.path, not the repository
        print("flight/main.py: run the flight process as `python -m flight`", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)
    run_and_exit()  # python -m flight.main
