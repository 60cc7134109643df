"""An example LiDAR bridge: points from some source, sent as the cloud stream the flight process listens to
(docs/cloud-stream.md), with flight/cloud_wire.py's encoder. ROS-free, numpy only; a starting point for a
real driver, not a driver.

    python deploy/cloud_sender_example.py --source stub --to udpout://127.0.0.1:15000
    python deploy/cloud_sender_example.py --source scans.npy --rate 10 --mavlink udpin://0.0.0.0:14551

Sources:
- `stub`: a driver stand-in that "scans" a wall 3 m ahead and a post on the right (where a real driver's
  callback would hand over each scan: see `StubDriver.scans`);
- a `.npy` file of one scan (N, 3) or of K scans (K, N, 3), or a `.npz` of arrays, one scan each (in name
  order): float x, y, z in metres in the SENSOR frame (x forward, y right, z down: FRD, as the body when
  the mount is the identity). A driver whose frame is FLU (ROS's x forward, y left, z up) must negate y
  and z; NaN rows (no return) may stay, the flight process drops and counts them.

The capture time is the part a real bridge must get right: the flight process judges a cloud's age
(older than 0.3 s: brake and hover) by its capture time on the VEHICLE's boot clock (MAVLink time_boot_ms),
so the bridge stamps each scan with the vehicle's clock at the moment the scan was taken:
- `--mavlink udpin://HOST:PORT`: listen to a MAVLink stream from PX4 (a second MAVLink instance, or a
  mavlink-router endpoint sharing the flight controller's serial link) and estimate the vehicle's clock
  from the time_boot_ms of ATTITUDE / SYSTEM_TIME messages (the least-delayed stamp of the last 2 s);
- `--boot-offset-s S`: vehicle clock = this computer's monotonic clock + S (a fixed offset you know);
- neither: the monotonic clock itself, with a warning (only right against a vehicle that booted with
  this computer, which no real one does).
Stamp with the time the sensor took the scan (the driver's own stamp, converted), not the time it was
sent: use `--latency-s` for the time from capture to hand-over when the driver gives none.

The sensor's mounting (`--mount-translation`, `--mount-quaternion`: where the sensor sits on the body, FRD,
and the rotation from the sensor frame to the body frame) travels in every datagram.

Every datagram is signed with the cloud stream's key (`--key-file PATH`: 64 hex characters in a file only
its owner can read; the flight process is given the same file with `--cloud-key-file`, or the key inline
as `cloud_key:` in its config): the flight process believes only datagrams whose MAC verifies, and only
from the first address that sent it some (docs/cloud-stream.md). `--insecure` sends unsigned, for a
flight process run with `--insecure-cloud` only.

Each scan is sent as version 3 of the stream: its azimuth (sensor frame) cut into `--sectors` equal sectors
(default 72, 5 degrees each), each sector one datagram or a few, so that a lost datagram costs the flight
process that sector, not the scan. A real driver that hands over columns or packets as they come may send
each sector as soon as the sensor has swept it; the flight process needs the sectors of one scan to share
its id, capture time and mount. The flight process refuses versions 1 and 2 (unsigned).
"""

from __future__ import annotations

import argparse
import math
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from pathlib import Path

if __package__ in (None, ""):  # run as a script: the repository root goes on sys.path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from flight.cloud_wire import (  # noqa: E402
    DEFAULT_SECTORS,
    HEADER_BYTES,
    MAC_BYTES,
    MAX_DATAGRAM_BYTES,
    MAX_SECTORS,
    MAX_UDP_PAYLOAD_BYTES,
    POINT_BYTES,
    encode_scan,
)
from flight.keys import describe, load_key_file  # noqa: E402
from flight.udp_url import UrlError, parse_udp_url  # noqa: E402
from perception.cloud import Cloud, SensorMount  # noqa: E402

# ---------------------------------------------------------------------------------------------------
# Sources of points (sensor frame, metres)


class StubDriver:
    """A stand-in for a LiDAR driver: 360 x 30 rays, returns from a wall 3 m ahead and a post 2 m to the
    right, within 4 m. A real driver calls back with each scan; this one is a generator."""

    def __init__(self, max_range_m: float = 4.0, seed: int = 0):
        az = np.radians(np.arange(0.0, 360.0, 1.0))
        el = np.radians(np.arange(-29.5, 30.0, 2.0))
        a, e = np.meshgrid(az, el)
        self.directions = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), -np.sin(e)], axis=-1).reshape(-1, 3)
        self.max_range_m = max_range_m
        self.rng = np.random.default_rng(seed)

    def scans(self) -> Iterator[np.ndarray]:
        d = self.directions
        while True:
            with np.errstate(divide="ignore", invalid="ignore"):
                wall = np.where(d[:, 0] > 1e-6, 3.0 / d[:, 0], np.inf)  # the plane x = 3
                post = np.where(d[:, 1] > 1e-6, 2.0 / d[:, 1], np.inf)  # the plane y = 2 ...
            hit_post = (np.abs(post * d[:, 0] - 1.0) < 0.2) & (post < wall)  # ... within 0.2 m of x = 1
            r = np.where(hit_post, post, wall)
            r = r + self.rng.normal(0.0, 0.01, size=r.shape)
            keep = r <= self.max_range_m
            yield (d[keep] * r[keep, None]).astype(np.float32)


def file_scans(path: Path, loop: bool) -> Iterator[np.ndarray]:
    """The scans of a .npy (N, 3) / (K, N, 3) or .npz file, in order (again and again with `loop`)."""
    if path.suffix == ".npz":
        with np.load(path) as z:
            scans = [np.asarray(z[k], dtype=np.float32).reshape(-1, 3) for k in sorted(z.files)]
    else:
        data = np.load(path)
        scans = [data.astype(np.float32)] if data.ndim == 2 else [s.astype(np.float32) for s in data]
    for s in scans:
        if s.ndim != 2 or s.shape[1] != 3:
            raise ValueError(f"{path}: each scan must be (N, 3) x, y, z; got {s.shape}")
    while True:
        yield from scans
        if not loop:
            return


# ---------------------------------------------------------------------------------------------------
# The vehicle's clock


class VehicleClockFromMavlink:
    """The vehicle's boot clock from a MAVLink stream's time_boot_ms (pymavlink, a thread). Each stamped
    message gives offset = arrival - stamp, the true offset plus its delay: the smallest offset of the last
    `window_s` seconds is the best estimate (the flight process's VehicleClock does the same)."""

    def __init__(self, url: str, window_s: float = 2.0):
        from pymavlink import mavutil

        parsed = parse_udp_url(url)
        where = f"{'udpin' if parsed.listens else 'udpout'}:{parsed.host}:{parsed.port}"
        self._conn = mavutil.mavlink_connection(where, source_system=254, source_component=191)
        self._window: deque[tuple[float, float]] = deque()
        self._window_s = window_s
        self._lock = threading.Lock()
        threading.Thread(target=self._run, name="mavlink-clock", daemon=True).start()

    def _run(self) -> None:
        while True:
            kinds = ["ATTITUDE", "ATTITUDE_QUATERNION", "SYSTEM_TIME"]
            msg = self._conn.recv_match(type=kinds, blocking=True, timeout=1)
            if msg is None:
                continue
            arrival = time.monotonic()
            offset = arrival - msg.time_boot_ms / 1000.0
            with self._lock:
                while self._window and self._window[-1][1] >= offset:
                    self._window.pop()
                self._window.append((arrival, offset))
                while self._window[0][0] < arrival - self._window_s:
                    self._window.popleft()

    def now(self) -> float | None:
        with self._lock:
            return time.monotonic() - self._window[0][1] if self._window else None


class FixedOffsetClock:
    def __init__(self, offset_s: float):
        self.offset_s = offset_s

    def now(self) -> float:
        return time.monotonic() + self.offset_s


# ---------------------------------------------------------------------------------------------------
# The sender


def _floats(text: str, n: int, name: str) -> tuple[float, ...]:
    values = tuple(float(v) for v in text.split(","))
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name}: expected {n} comma-separated numbers, got {text!r}")
    return values


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Send LiDAR scans as dualtrack's cloud stream (an example bridge).")
    p.add_argument("--source", default="stub", help="`stub`, or a .npy / .npz file of scans (sensor frame, m)")
    p.add_argument("--to", default="udpout://127.0.0.1:15000", help="where the flight process listens (%(default)s)")
    p.add_argument("--rate", type=float, default=10.0, help="scans per second (default %(default)s)")
    p.add_argument("--count", type=int, default=0, help="stop after this many scans (default: run until stopped)")
    p.add_argument("--mavlink", metavar="URL", help="MAVLink stream to take the vehicle's clock from (udpin://...)")
    p.add_argument("--boot-offset-s", type=float, help="vehicle clock = this computer's monotonic clock + S")
    p.add_argument("--key-file", metavar="PATH", help="the cloud stream's key (64 hex characters, mode 600)")
    p.add_argument("--insecure", action="store_true", help="send unsigned (a flight process with --insecure-cloud)")
    p.add_argument("--latency-s", type=float, default=0.0, help="capture to hand-over time to subtract (s)")
    p.add_argument("--mount-translation", default="0,0,0", metavar="X,Y,Z", help="sensor origin, body FRD (m)")
    p.add_argument("--mount-quaternion", default="1,0,0,0", metavar="W,X,Y,Z", help="sensor-to-body rotation")
    p.add_argument("--datagram-bytes", type=int, default=MAX_DATAGRAM_BYTES, help="largest datagram (%(default)s)")
    p.add_argument(
        "--sectors",
        type=int,
        default=DEFAULT_SECTORS,
        metavar="N",
        help=f"azimuth sectors a scan is cut into, 1 to {MAX_SECTORS} (default %(default)s: 5 degrees each)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        to = parse_udp_url(args.to)
        if to.listens:
            raise UrlError(f"--to {args.to!r}: the bridge sends; expected udpout://HOST:PORT")
        mount = SensorMount(
            _floats(args.mount_translation, 3, "--mount-translation"),
            _floats(args.mount_quaternion, 4, "--mount-quaternion"),
        )
        if not args.rate > 0:
            raise ValueError(f"--rate must be positive, got {args.rate}")
        if not 1 <= args.sectors <= MAX_SECTORS:
            raise ValueError(f"--sectors must be in [1, {MAX_SECTORS}], got {args.sectors}")
        if not HEADER_BYTES + MAC_BYTES + POINT_BYTES <= args.datagram_bytes <= MAX_UDP_PAYLOAD_BYTES:
            raise ValueError(
                f"--datagram-bytes must be in [{HEADER_BYTES + MAC_BYTES + POINT_BYTES}, {MAX_UDP_PAYLOAD_BYTES}], "
                f"got {args.datagram_bytes}"
            )
        if bool(args.key_file) == bool(args.insecure):
            raise ValueError("give --key-file PATH (the key the flight process reads the stream with), or --insecure")
        key = load_key_file(args.key_file) if args.key_file else None  # KeyFileError is a ValueError
        scans = StubDriver().scans() if args.source == "stub" else file_scans(Path(args.source), loop=True)
    except (UrlError, ValueError, OSError) as exc:
        print(f"cloud_sender_example: error: {exc}", file=sys.stderr)
        return 2

    if args.mavlink:
        clock = VehicleClockFromMavlink(args.mavlink)
        print(f"cloud_sender_example: waiting for the vehicle's clock on {args.mavlink}", flush=True)
        while clock.now() is None:
            time.sleep(0.1)
    elif args.boot_offset_s is not None:
        clock = FixedOffsetClock(args.boot_offset_s)
    else:
        clock = FixedOffsetClock(0.0)
        print(
            "cloud_sender_example: warning: no --mavlink or --boot-offset-s: capture times are this computer's "
            "monotonic clock, not the vehicle's; the flight process will find the clouds stale",
            file=sys.stderr,
        )

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * 1024 * 1024)
    period = 1.0 / args.rate
    start, sent = time.monotonic(), 0
    signed = f"signed with key {describe(key)}" if key is not None else "UNSIGNED (--insecure)"
    print(
        f"cloud_sender_example: {args.source} at {args.rate:g} Hz in {args.sectors} sectors to {args.to}, {signed}",
        flush=True,
    )
    try:
        for scan_id, points in enumerate(scans):
            if args.count and scan_id >= args.count:
                break
            capture = clock.now() - args.latency_s  # a real driver: its scan's own stamp, on the vehicle clock
            cloud = Cloud(points_sensor=points, capture_time_s=capture, scan_id=scan_id & 0xFFFFFFFF, mount=mount)
            for datagram in encode_scan(cloud, args.datagram_bytes, args.sectors, key=key):
                sock.sendto(datagram, (to.host, to.port))
            sent += 1
            wait = start + sent * period - time.monotonic()
            if wait > 0:
                time.sleep(wait)
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()
    print(f"cloud_sender_example: sent {sent} scans", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
