"""Clouds over zenoh: the flight process's `--cloud zenoh:KEY` source, a ROS 2 `sensor_msgs/msg/PointCloud2`
topic as zenoh-bridge-ros2dds carries it (the topic `/points` is the key `points`; each sample's payload is
the message's CDR), and the SITL's publisher of the same (`dualtrack sitl --cloud zenoh:KEY`).

A real setup (docs/companion.md, "ROS 2 drivers through zenoh"): the LiDAR's ROS 2 driver publishes
PointCloud2 on the companion computer; `zenoh-bridge-ros2dds` there carries the topic to zenoh and listens
on tcp/127.0.0.1:7447 (zenoh's port; the bridge listens on every interface unless told otherwise, see
docs/companion.md); the flight process connects to it (the default here).

The source is the UDP cloud stream's counterpart for the flight loop (flight/cloud_rx.py): `latest`,
`latest_received_s`, `scans`, `first_scan`, `stats`, `close()`. What it judges:

- zenoh's own thread hands each sample to `_on_sample`, which keeps at most `MAX_RATE_HZ` samples a second
  (the others are `rate_limited`, counted before anything is decoded: a flood costs a counter), decodes it
  there (flight.cloud_ros: `too_big`, `undecodable`, `bad_layout` are counted and dropped), and leaves the
  newest scan in a one-slot mailbox (a scan overwritten before the event loop took it: `superseded`);
- the event loop takes it (one call scheduled at a time, however fast samples come) and stamps it on the
  vehicle's clock: a driver stamps with the companion computer's system clock (ROS time), so the scan's
  age at arrival is `time.time() - stamp`, and its capture time on the vehicle's clock is the vehicle's
  clock at arrival (flight.link.VehicleClock) less that age. A scan stamped more than the tolerance in the
  future (`from_future`: a driver on another clock, or use_sim_time) or older than `max_age_s`
  (`too_old`), or before the vehicle's clock is synced (`unsynced`), is refused.

A whole message is a whole scan (coverage None). The sensor's mounting does not travel in a PointCloud2 (in
ROS it is a TF): it is the flight process's `--cloud-mount` (default the mission's `sensor.mount`).

Authenticity: nothing in a PointCloud2 proves who sent it, and dualtrack cannot check how the zenoh session
is secured, so this source runs only with `--insecure-cloud` (say it, and secure the session yourself:
zenoh's TLS with mutual authentication, or a bridge on the same computer listening on 127.0.0.1 only).
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from flight.cloud_ros import MAX_PAYLOAD_BYTES, PointCloud2Error, decode_pointcloud2, encode_pointcloud2, typestore
from flight.cloud_source import NewestCloud, with_refusals
from perception.cloud import Cloud, SensorMount

SCHEME = "zenoh:"
DEFAULT_CONNECT = ("tcp/127.0.0.1:7447",)  # zenoh's port, where a bridge on this computer listens (by default on all)
MAX_RATE_HZ = 50.0  # samples decoded a second, at most (a LiDAR sends 10-20)
MAX_KEY_CHARS = 256


class ZenohUnavailable(RuntimeError):
    """The zenoh or rosbags package is missing (the [ros] extra)."""


def parse_zenoh_url(text: str) -> str:
    """`zenoh:KEY` -> KEY, a zenoh key expression (no wildcards: one topic). ValueError, one line, otherwise."""
    if not text.startswith(SCHEME):
        raise ValueError(f"{text[:80]!r}: not a zenoh:KEY address")
    key = text[len(SCHEME) :]
    if not key or len(key) > MAX_KEY_CHARS or key.startswith("/") or key.endswith("/") or "//" in key:
        raise ValueError(f"{text[:80]!r}: expected zenoh:KEY, a key such as 'points' or 'robot/lidar/points'")
    if any(c in key for c in "*$?#") or not all(c.isprintable() and not c.isspace() for c in key):
        raise ValueError(f"{text[:80]!r}: the key names one topic: no wildcards (*, $), '?', '#' or spaces")
    return key


def is_zenoh_url(text: str | None) -> bool:
    return bool(text) and text.startswith(SCHEME)


def zenoh_module():
    """The zenoh package, or ZenohUnavailable saying how to install it."""
    try:
        import zenoh
    except ImportError as exc:
        raise ZenohUnavailable("zenoh clouds need the eclipse-zenoh package: pip install 'dualtrack[ros]'") from exc
    return zenoh


def zenoh_config(connect: tuple[str, ...] = (), listen: tuple[str, ...] = ()):
    """A zenoh peer's configuration with these endpoints and scouting off (a flight process finds what it is
    told to, on loopback by default, and announces nothing). ValueError for an endpoint zenoh refuses."""
    import json

    zenoh = zenoh_module()
    config = zenoh.Config()
    try:
        config.insert_json5("mode", '"peer"')
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("scouting/gossip/enabled", "false")
        # zenoh's own default is 1 GiB: a bigger message is refused by zenoh, before any copy here
        config.insert_json5("transport/link/rx/max_message_size", str(MAX_PAYLOAD_BYTES + 4096))
    except zenoh.ZError as exc:
        raise ValueError(f"zenoh endpoints {list(connect) + list(listen)}: {str(exc)[:200]}") from None
    return config


@dataclass
class ZenohStats:
    """What the zenoh source received and refused (every field a count)."""

    samples: int = 0
    rate_limited: int = 0
    too_big: int = 0
    undecodable: int = 0
    bad_layout: int = 0
    superseded: int = 0
    from_future: int = 0
    too_old: int = 0
    unsynced: int = 0
    scans_delivered: int = 0


class ZenohCloudSource(NewestCloud):
    """A PointCloud2 topic over zenoh in, the newest `Cloud` out. `await ZenohCloudSource.open(key, ...)`."""

    def __init__(
        self,
        key: str,
        vehicle_clock: Callable[[float], float],
        mount: SensorMount,
        max_age_s: float,
        future_tolerance_s: float,
        on_event: Callable[..., None] | None = None,
        wall_clock: Callable[[], float] = time.time,
    ):
        self.key = key
        self.vehicle_clock = vehicle_clock
        self.mount = mount
        self.max_age_s = max_age_s
        self.future_tolerance_s = future_tolerance_s
        self.on_event = on_event
        self.wall_clock = wall_clock
        self.stats = ZenohStats()
        self._init_newest()
        self.receive_buffer_bytes = 0  # as CloudReceiver's (zenoh buffers for itself)
        self.last_error = ""
        self.frame_id: str | None = None
        self._lock = threading.Lock()
        self._mailbox: tuple | None = None  # (DecodedCloud, arrival monotonic, arrival wall)
        self._scheduled = False
        self._window_start = -math.inf
        self._in_window = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._session = None
        self._subscriber = None

    @classmethod
    async def open(
        cls,
        key: str,
        *,
        vehicle_clock: Callable[[float], float],
        mount: SensorMount | None = None,
        max_age_s: float = 0.3,
        future_tolerance_s: float = 0.05,
        connect: tuple[str, ...] = DEFAULT_CONNECT,
        listen: tuple[str, ...] = (),
        on_event: Callable[..., None] | None = None,
    ) -> ZenohCloudSource:
        source = cls(key, vehicle_clock, mount or SensorMount(), max_age_s, future_tolerance_s, on_event)
        source._loop = asyncio.get_running_loop()
        zenoh = zenoh_module()
        try:
            typestore()  # rosbags, now: not a cloud counted undecodable one by one until the timeout
        except ImportError as exc:
            raise ZenohUnavailable(str(exc)) from None
        config = zenoh_config(connect, listen)
        try:
            source._session = await asyncio.to_thread(zenoh.open, config)
            source._subscriber = source._session.declare_subscriber(key, source._on_sample)
        except zenoh.ZError as exc:
            source.close()
            raise OSError(f"zenoh: cannot subscribe to {key!r} ({str(exc)[:200]})") from None
        return source

    # zenoh's thread ------------------------------------------------------------------------------------

    def _on_sample(self, sample) -> None:
        try:
            self._receive(sample.payload)
        except Exception as exc:  # nothing from the network may kill zenoh's thread or the flight
            with self._lock:
                self.stats.undecodable += 1
                self.last_error = f"{type(exc).__name__}: {str(exc)[:120]}"

    def _receive(self, payload) -> None:
        """One sample's payload (zenoh.ZBytes, or bytes): counted, rate-limited and size-checked before it is
        copied, decoded, and left in the mailbox with the two clocks read at its arrival."""
        now, wall = time.monotonic(), self.wall_clock()  # together: the age is the same on both
        with self._lock:
            self.stats.samples += 1
            if now - self._window_start >= 1.0:
                self._window_start, self._in_window = now, 0
            if self._in_window >= MAX_RATE_HZ:
                self.stats.rate_limited += 1
                return
            self._in_window += 1
            if len(payload) > MAX_PAYLOAD_BYTES:
                self.stats.too_big += 1
                return
        try:
            decoded = decode_pointcloud2(payload if isinstance(payload, bytes) else payload.to_bytes())
        except PointCloud2Error as exc:
            with self._lock:
                setattr(self.stats, exc.kind, getattr(self.stats, exc.kind) + 1)
                self.last_error = str(exc)
            return
        with self._lock:
            if self._mailbox is not None:
                self.stats.superseded += 1
            self._mailbox = (decoded, now, wall)
            schedule = not self._scheduled
            self._scheduled = True
        if schedule and self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._take)

    # the event loop -----------------------------------------------------------------------------------

    def _take(self) -> None:
        with self._lock:
            item, self._mailbox, self._scheduled = self._mailbox, None, False
        if item is None:
            return
        decoded, arrival_s, arrival_wall_s = item
        vehicle_now = self.vehicle_clock(arrival_s)
        if not math.isfinite(vehicle_now):
            self.stats.unsynced += 1
            return
        age_s = arrival_wall_s - decoded.stamp_s
        if age_s < -self.future_tolerance_s:
            self.stats.from_future += 1
            return
        if age_s > self.max_age_s:
            self.stats.too_old += 1
            return
        if self.frame_id is None:
            self.frame_id = decoded.frame_id
            if self.on_event is not None:
                self.on_event("cloud_source_first_scan", source=f"zenoh:{self.key}", frame_id=decoded.frame_id)
        self._deliver(
            Cloud(
                points_sensor=decoded.points_frd,
                capture_time_s=vehicle_now - max(0.0, age_s),
                scan_id=self.scans,
                mount=self.mount,
            )
        )

    def close(self) -> None:
        if self._subscriber is not None:
            _quietly(self._subscriber.undeclare)
        if self._session is not None:
            _quietly(self._session.close)
        self._subscriber = self._session = None


def _quietly(close: Callable[[], object]) -> None:
    """Close a zenoh entity; one already gone (a session closed under it) has nothing left to free."""
    try:
        close()
    except Exception:  # zenoh raises its own error types for an entity already closed
        pass


def zenoh_stream_summary(stats: ZenohStats) -> str:
    """One line for the pilot: what the zenoh source delivered and refused."""
    return with_refusals(
        f"zenoh clouds: {stats.scans_delivered} scans of {stats.samples} samples",
        (
            (stats.rate_limited, f"over {MAX_RATE_HZ:g} a second"),
            (stats.too_big, "too big"),
            (stats.undecodable, "not a PointCloud2"),
            (stats.bad_layout, "of a layout without float x, y, z"),
            (stats.superseded, "superseded before use"),
            (stats.from_future, "stamped in the future"),
            (stats.too_old, "too old"),
            (stats.unsynced, "before the vehicle's clock was known"),
        ),
    )


class ZenohCloudPublisher:
    """The SITL's side: each scan published as a ROS 2 driver would (CDR PointCloud2 in the sensor's FLU
    frame, stamped with the system clock at capture) on `key`, from a zenoh peer listening on `listen`
    and/or connecting to `connect`."""

    def __init__(self, key: str, listen: tuple[str, ...] = (), connect: tuple[str, ...] = (), frame_id: str = "lidar"):
        self.key = key
        self.frame_id = frame_id
        self.session = zenoh_module().open(zenoh_config(connect, listen))
        self.publisher = self.session.declare_publisher(key)
        self.published = 0

    def publish(self, cloud: Cloud, stamp_s: float) -> None:
        self.publisher.put(encode_pointcloud2(cloud.points_sensor, stamp_s, self.frame_id))
        self.published += 1

    def close(self) -> None:
        _quietly(self.publisher.undeclare)
        _quietly(self.session.close)
