"""Clouds from an Ouster sensor: the flight process's `--cloud ouster:HOST` source. The sensor's UDP lidar
packets are read and batched into frames by the Ouster SDK (`ouster-sdk`, the [ouster] extra), turned into
points by the SDK's own lookup table (`XYZLut`: the sensor's beam intrinsics and lidar-to-sensor transform,
from its metadata), and handed to the flight loop as the newest `Cloud`.

A real setup (docs/companion.md, "Ouster, direct"): the sensor sends its lidar packets to the companion
computer's port 7502 (the sensor's `udp_dest` and `udp_port_lidar`); the flight process runs with
`--cloud ouster:HOST --ouster-metadata FILE --insecure-cloud`, FILE being the sensor's metadata JSON (saved
once with `ouster-cli source HOST metadata > FILE.json`, or fetched from HOST over the sensor's HTTP API when no
file is given). The SITL emulates such a sensor (sitl/ouster_link.py; `dualtrack fly --cloud-transport ouster`).

What it judges, in its own thread (the SDK's socket, polled every 0.1 s so that `close()` is prompt):
- a packet the SDK cannot read (a datagram of another size, from another sensor) is the SDK's to drop; what
  it reports (`sdk_errors`) and what it batched or dropped (`packets`, `dropped_packets`) are counted;
- a frame with no valid column (`empty`) is dropped; a frame with columns missing (packets lost) is
  delivered with every azimuth sector those packets touch named in its `coverage`, as the UDP stream's
  partial scans are (perception.sectors keeps what the missing sectors last showed);
- more than `MAX_RATE_HZ` frames a second: the rest are `rate_limited` (a sensor sends 10 or 20).

Clocks. An Ouster stamps each column with its own clock (its internal oscillator from power-on, or PTP/GPS
time when so configured). The sensor's clock is mapped to this computer's monotonic clock as the vehicle's is
(flight.link.VehicleClock): the smallest (arrival - last column's stamp) of the last few seconds is the offset
with the least latency. A frame's capture time is its first valid column's stamp through that offset, then
on the vehicle's clock (a frame sweeps for one scan period after it: the first column is the oldest data).
A stamp that jumps back (the sensor rebooted) restarts the estimate. A frame older than `max_age_s`
(`too_old`), or before the vehicle's clock is synced (`unsynced`), is refused.

Frames. The SDK's points are in the Ouster sensor frame (x forward, y left, z up: FLU); they are turned to
FRD here, and the sensor frame's pose on the body is the flight process's `--cloud-mount` (default the
mission's `sensor.mount`), as for a PointCloud2.

Authenticity: nothing in an Ouster packet proves who sent it, so this source runs only with
`--insecure-cloud` (keep the sensor on its own Ethernet link to the companion computer). The SDK listens on
every interface for the port: an Ouster sends to the address configured as its `udp_dest`.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flight.cloud_source import NewestCloud, with_refusals
from flight.link import VehicleClock
from perception.cloud import Cloud, Coverage, SensorMount, sector_of

SCHEME = "ouster:"
DEFAULT_LIDAR_PORT = 7502  # an Ouster's default udp_port_lidar
DEFAULT_IMU_PORT = 7503  # and udp_port_imu (the SDK listens on both; the IMU's packets are not read)
MAX_RATE_HZ = 50.0  # frames a second, at most (an Ouster scans at 5, 10 or 20 Hz)
MAX_METADATA_BYTES = 1 << 20  # a sensor's metadata JSON is about 20-60 kB
POLL_S = 0.1  # the SDK's socket is polled this long at a time, so that close() is prompt
CLOCK_WINDOW_S = 5.0  # the sensor clock's offset is the least of this many seconds' frames
MAX_HOST_CHARS = 253
# the SDK's column header fields (PacketFormat.packet_header; its ColHeader enum is not exposed): checked
# against a packet the SDK itself encodes when a source opens (check_header_codes)
COL_TIMESTAMP, COL_MEASUREMENT_ID, COL_STATUS = 0, 2, 3
MAX_OFFSET_M = 0.2  # a beam's origin from the sensor frame's (an OS0's is about 4 cm)
MIN_VALID_COLUMNS = 0.5  # a frame with fewer valid columns is not a scan (garbage, or most packets lost)


_LOGGER_SET = False


class OusterUnavailable(RuntimeError):
    """The Ouster SDK is missing (the [ouster] extra)."""


class OusterMetadataError(ValueError):
    """A metadata file that cannot be read as an Ouster sensor's (one line)."""


def parse_ouster_url(text: str) -> str:
    """`ouster:HOST` -> HOST, the sensor's hostname or IPv4 address. ValueError, one line, otherwise."""
    if not text.startswith(SCHEME):
        raise ValueError(f"{text[:80]!r}: not an ouster:HOST address")
    host = text[len(SCHEME) :]
    ok = 0 < len(host) <= MAX_HOST_CHARS and all(c.isalnum() or c in "-._" for c in host)
    if not ok or host.startswith(("-", ".")):
        raise ValueError(f"{text[:80]!r}: expected ouster:HOST, the sensor's hostname or IPv4 address")
    return host


def is_ouster_url(text: str | None) -> bool:
    return bool(text) and text.startswith(SCHEME)


def ouster_client():
    """The Ouster SDK's client bindings, or OusterUnavailable saying how to install them."""
    global _LOGGER_SET
    try:
        from ouster.sdk._bindings import client
    except ImportError as exc:
        raise OusterUnavailable("Ouster sensors need the Ouster SDK: pip install 'dualtrack[ouster]'") from exc
    if not _LOGGER_SET:  # the SDK's own log says "info" of every port it opens: only its warnings, on stderr
        client.init_logger("warning")
        _LOGGER_SET = True
    return client


def load_metadata(path: str | Path, lidar_port: int | None = None):
    """An Ouster sensor's metadata (the SDK's SensorInfo) from its JSON file, with the lidar port set when
    given. OusterMetadataError, one line, for a file that is missing, too big or not a sensor's metadata."""
    client = ouster_client()
    p = Path(path)
    try:
        with p.open("rb") as f:
            data = f.read(MAX_METADATA_BYTES + 1)
    except OSError as exc:
        raise OusterMetadataError(f"{str(path)[:120]}: cannot read the sensor's metadata ({exc.strerror})") from None
    if len(data) > MAX_METADATA_BYTES:
        raise OusterMetadataError(f"{str(path)[:120]}: over {MAX_METADATA_BYTES >> 10} KiB, not a sensor's metadata")
    try:
        info = client.SensorInfo(data.decode("utf-8"))
    except Exception as exc:  # the SDK raises what its JSON parser meets: any of it is "not metadata"
        why = " ".join(str(exc).split())[:160]  # the SDK's validator writes one issue a line
        raise OusterMetadataError(f"{str(path)[:120]}: not an Ouster sensor's metadata ({why})") from None
    check_metadata(info, str(path))
    if lidar_port is not None:
        info.config.udp_port_lidar = int(lidar_port)
    return info


def check_metadata(info, name: str) -> None:
    """The sizes the source relies on, within an Ouster's (an OS sensor has 16-128 beams and 512-4096
    columns): OusterMetadataError otherwise."""
    fmt = info.format
    h, w, per_packet = fmt.pixels_per_column, fmt.columns_per_frame, fmt.columns_per_packet
    if not (1 <= h <= 256 and 1 <= w <= 4096 and 1 <= per_packet <= w and w % per_packet == 0):
        raise OusterMetadataError(
            f"{name[:120]}: {h} beams x {w} columns in packets of {per_packet}: not an Ouster sensor's format"
        )
    angles = np.asarray(info.beam_altitude_angles, dtype=float)
    if len(angles) != h or not np.all(np.isfinite(angles)) or np.any(np.abs(angles) > 90.0):
        raise OusterMetadataError(f"{name[:120]}: the beam altitude angles do not match its {h} beams")
    azimuths = np.asarray(info.beam_azimuth_angles, dtype=float)
    if len(azimuths) != h or not np.all(np.isfinite(azimuths)) or np.any(np.abs(azimuths) > 45.0):
        raise OusterMetadataError(f"{name[:120]}: the beam azimuth angles do not match its {h} beams")
    if fmt.fps not in (5, 10, 20):
        raise OusterMetadataError(f"{name[:120]}: {fmt.fps} frames a second: an Ouster scans at 5, 10 or 20")
    if "RANGE" not in list(ouster_client().LidarFrame(info).fields):
        raise OusterMetadataError(
            f"{name[:120]}: no lidar packet profile the SDK can read (its firmware version or udp_profile_lidar)"
        )
    # What the lookup table makes of it: a point is direction * range + offset, with unit directions and an
    # offset of a few centimetres (the beam and sensor origins). A scaled or sheared transform would put
    # every return elsewhere: the vehicle would see free space where a wall stands.
    directions, offsets = lut_frd(info)
    norms = np.linalg.norm(directions, axis=-1)
    if not (np.all(np.isfinite(directions)) and np.all(np.isfinite(offsets))) or np.any(np.abs(norms - 1.0) > 1e-3):
        raise OusterMetadataError(f"{name[:120]}: its beam and lidar-to-sensor transforms do not keep distances")
    if np.any(np.linalg.norm(offsets, axis=-1) > MAX_OFFSET_M):
        raise OusterMetadataError(f"{name[:120]}: its beams start more than {MAX_OFFSET_M:g} m from the sensor")


def check_header_codes(info, packet_format) -> None:
    """The column header codes (COL_*) read back what the SDK itself encodes: OusterUnavailable for an SDK
    whose codes differ (the [ouster] extra pins the one they are for)."""
    client = ouster_client()
    fmt = info.format
    frame = client.LidarFrame(info)
    frame.timestamp[:] = 10**9 + np.arange(fmt.columns_per_frame, dtype=np.uint64) * 1000
    frame.measurement_id[:] = np.arange(fmt.columns_per_frame, dtype=np.uint16)
    frame.status[:] = 0xFFFFFFFF
    buf = client.frame_to_packets(frame, packet_format, info.init_id, info.sn)[1].buf
    per = fmt.columns_per_packet
    ok = (
        list(packet_format.packet_header(COL_TIMESTAMP, buf)) == [10**9 + 1000 * c for c in range(per, 2 * per)]
        and list(packet_format.packet_header(COL_MEASUREMENT_ID, buf)) == list(range(per, 2 * per))
        and all(int(v) & 1 for v in packet_format.packet_header(COL_STATUS, buf))
    )
    if not ok:
        raise OusterUnavailable(
            "this Ouster SDK's column headers are not the ones dualtrack reads: install 'dualtrack[ouster]'"
        )


def lut_frd(info) -> tuple[np.ndarray, np.ndarray]:
    """The SDK's lookup table (XYZLut) of every pixel as FRD unit direction and offset (h, w, 3) each: a
    point is direction * range + offset, in the order of the frame's (staggered) RANGE field."""
    client = ouster_client()
    h, w = info.format.pixels_per_column, info.format.columns_per_frame
    lut = client.XYZLut(info, use_extrinsics=False)
    frame = client.LidarFrame(info)
    rng = frame.field("RANGE")
    rng[:] = 1000
    with np.errstate(all="ignore"):
        near = np.asarray(lut(frame), dtype=float)
        rng[:] = 2000
        far = np.asarray(lut(frame), dtype=float)
        flip = np.array([1.0, -1.0, -1.0])  # FLU -> FRD
        directions = (far - near) * flip  # near = d * 1 m + o, far = d * 2 m + o
        offsets = (2.0 * near - far) * flip
    return directions.reshape(h, w, 3), offsets.reshape(h, w, 3)


def packet_sectors(info, directions_frd: np.ndarray, offsets_frd: np.ndarray | None = None) -> list[tuple[int, ...]]:
    """The Coverage sectors (perception.cloud.sector_of, n sectors for the n packets of a frame) that each
    packet's points can fall in: a packet spans about one sector, and with its beams' azimuth offsets, their
    origins off the sensor's and the column grid's phase it touches two or three. The points are taken at
    ranges from 0.2 m to 50 m (a beam's offset moves a near point's azimuth), and a point on a sector's edge
    (an Ouster's columns fall on the edges) counts in both, as its float32 point may land on either side. A
    lost packet makes every sector it touches missing: a sector not named missing then arrived whole
    (perception.sectors remembers it)."""
    fmt = info.format
    n, per_packet = fmt.columns_per_frame // fmt.columns_per_packet, fmt.columns_per_packet
    h = directions_frd.shape[0]
    d = directions_frd.reshape(-1, 3)
    o = np.zeros_like(d) if offsets_frd is None else offsets_frd.reshape(-1, 3)
    width = 2.0 * math.pi / n
    cells: list[set[int]] = [set() for _ in range(n)]
    for r in (0.2, 1.0, 50.0):
        p = d * r + o
        azimuth = np.arctan2(p[:, 1], p[:, 0])
        for s in [sector_of(p, n)] + [
            np.floor((azimuth + math.pi + e) / width).astype(np.int64) % n for e in (-1e-5, 1e-5)
        ]:
            per = s.reshape(h, n, per_packet)
            for k in range(n):
                cells[k].update(np.unique(per[:, k, :]).tolist())
    return [tuple(sorted(c)) for c in cells]


@dataclass
class OusterStats:
    """What the Ouster source received and refused (every field a count)."""

    packets: int = 0  # lidar packets the SDK handed over
    bad_packets: int = 0  # of those, packets no sensor sends (columns out of step): never batched
    sdk_errors: int = 0  # the SDK's error events (a socket or parse error it reports)
    dropped_packets: int = 0  # packets the SDK's batcher dropped (of another frame, out of order)
    frames: int = 0
    implausible: int = 0  # too few valid columns, or stamps that do not step as the sensor's do
    empty: int = 0
    partial: int = 0  # delivered with sectors missing
    rate_limited: int = 0
    superseded: int = 0
    too_old: int = 0
    unsynced: int = 0
    clock_resets: int = 0
    scans_delivered: int = 0


class OusterCloudSource(NewestCloud):
    """An Ouster's lidar packets in, the newest `Cloud` out. `await OusterCloudSource.open(host, ...)`; the
    interface of the UDP cloud stream's receiver (flight/cloud_rx.py): `latest`, `latest_received_s`,
    `scans`, `first_scan`, `stats`, `close()`."""

    def __init__(
        self,
        host: str,
        info,
        vehicle_clock: Callable[[float], float],
        mount: SensorMount,
        max_age_s: float,
        future_tolerance_s: float,
        on_event: Callable[..., None] | None = None,
    ):
        client = ouster_client()
        self.host = host
        self.info = info
        self.vehicle_clock = vehicle_clock
        self.mount = mount
        self.max_age_s = max_age_s
        self.future_tolerance_s = future_tolerance_s
        self.on_event = on_event
        self.stats = OusterStats()
        self._init_newest()
        self.receive_buffer_bytes = 0  # as CloudReceiver's (the SDK sizes its own socket)
        self.last_error = ""
        fmt = info.format
        self.columns_per_packet = fmt.columns_per_packet
        self.packets_per_frame = fmt.columns_per_frame // fmt.columns_per_packet
        # unit directions and offsets of every pixel (staggered, as the frame's RANGE field), FRD: a point is
        # direction * range + offset (the SDK's XYZLut, evaluated at two ranges)
        self._directions_frd, self._offsets_frd = lut_frd(info)
        self._sectors = packet_sectors(info, self._directions_frd, self._offsets_frd)
        # the packets the sensor sends: those with a column in its column window (an azimuth window leaves
        # the others out, and their absence is no loss)
        start, end = (int(c) for c in fmt.column_window)
        columns = np.arange(fmt.columns_per_frame)
        inside = (columns >= start) & (columns <= end) if start <= end else (columns >= start) | (columns <= end)
        self._expected_packets = inside.reshape(self.packets_per_frame, self.columns_per_packet).any(axis=1)
        self._min_valid_columns = MIN_VALID_COLUMNS * int(self._expected_packets.sum()) * self.columns_per_packet
        self._column_period_s = 1.0 / max(1, int(fmt.fps)) / fmt.columns_per_frame
        self._sensor_clock = VehicleClock(window_s=CLOCK_WINDOW_S)
        self._last_stamp_s: float | None = None
        self._client = client
        self._packet_format = client.PacketFormat(info)
        check_header_codes(info, self._packet_format)
        self._lock = threading.Lock()
        self._mailbox: tuple | None = None  # (points, capture monotonic, coverage, arrival monotonic)
        self._scheduled = False
        self._window_start = -math.inf
        self._in_window = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._source = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @classmethod
    async def open(
        cls,
        host: str,
        *,
        vehicle_clock: Callable[[float], float],
        metadata: str | Path | None = None,
        lidar_port: int = DEFAULT_LIDAR_PORT,
        imu_port: int = DEFAULT_IMU_PORT,
        mount: SensorMount | None = None,
        max_age_s: float = 0.3,
        future_tolerance_s: float = 0.05,
        on_event: Callable[..., None] | None = None,
    ) -> OusterCloudSource:
        """Open the sensor's packet stream. With `metadata` (the sensor's JSON) nothing is asked of the sensor:
        the SDK only listens on `lidar_port` (and `imu_port`, whose packets are not read); without it, the SDK
        fetches the metadata from HOST's HTTP API.
        OSError when the port cannot be opened or the sensor does not answer; OusterMetadataError for a bad
        file."""
        client = ouster_client()
        if metadata is not None:
            info = load_metadata(metadata, lidar_port)
        else:
            try:
                sensor = client.Sensor(host, client.SensorConfig())
                info = await asyncio.to_thread(sensor.fetch_metadata, 10)
            except Exception as exc:  # the SDK's HTTP client raises its own errors
                raise OSError(f"ouster: cannot fetch the metadata of {host} ({str(exc)[:200]})") from None
            check_metadata(info, host)
            info.config.udp_port_lidar = int(lidar_port)
        source = cls(host, info, vehicle_clock, mount or SensorMount(), max_age_s, future_tolerance_s, on_event)
        source._loop = asyncio.get_running_loop()
        config = client.SensorConfig()
        config.udp_port_lidar = int(lidar_port)
        config.udp_port_imu = int(imu_port)
        info.config.udp_port_imu = int(imu_port)
        try:
            sensor = client.Sensor(host, config)
            source._source = client.SensorPacketSource([sensor], [info], config_timeout=0, buffer_time=0)
        except Exception as exc:  # the SDK's socket errors are its own types
            raise OSError(f"ouster: cannot listen for {host}'s lidar packets on port {lidar_port} ({exc})") from None
        source._thread = threading.Thread(target=source._run, name="ouster-packets", daemon=True)
        source._thread.start()
        return source

    # the packet thread ---------------------------------------------------------------------------------

    def _run(self) -> None:
        client = self._client
        batcher = client.FrameBatcher(self.info)
        frame = client.LidarFrame(self.info)
        packet_types = client.ClientEventType
        while not self._stop.is_set():
            try:
                event = self._source.get_packet(POLL_S)
            except Exception as exc:  # a closed source, an SDK error: counted, and the loop goes on or ends
                if self._stop.is_set():
                    return
                self._error(exc)
                time.sleep(POLL_S)
                continue
            if event.type == packet_types.PollTimeout:
                continue
            if event.type == packet_types.Exit:
                return
            if event.type != packet_types.Packet:
                self._error(RuntimeError("the SDK reported an error event"))
                continue
            packet = event.packet()
            if not isinstance(packet, client.LidarPacket):
                continue  # IMU packets: not read
            arrival = time.monotonic()
            with self._lock:
                self.stats.packets += 1
            if not self._packet_plausible(packet.buf):
                with self._lock:
                    self.stats.bad_packets += 1
                continue  # never to the batcher: a stray frame id would have it drop the sensor's frames
            try:
                done = batcher.batch(packet, frame)
            except Exception as exc:  # a packet the batcher refuses is the sensor's garbage, not a crash
                self._error(exc)
                continue
            if done:
                self._frame(frame, arrival)
                frame = client.LidarFrame(self.info)
            with self._lock:
                self.stats.dropped_packets = int(batcher.dropped_packets())

    def _error(self, exc: Exception) -> None:
        with self._lock:
            self.stats.sdk_errors += 1
            self.last_error = f"{type(exc).__name__}: {str(exc)[:120]}"

    def _frame(self, frame, arrival: float) -> None:
        """A complete (or given-up) frame: its points, capture time and coverage, into the mailbox."""
        with self._lock:
            self.stats.frames += 1
        status = np.asarray(frame.status) & 1  # a column's valid bit
        stamps = np.asarray(frame.timestamp, dtype=np.uint64)
        valid_columns = np.flatnonzero(status)
        if len(valid_columns) == 0:
            with self._lock:
                self.stats.empty += 1
            return
        # columns in the order the sensor measures them (a column window may wrap past column 0)
        order = (valid_columns - int(self.info.format.column_window[0])) % self.info.format.columns_per_frame
        t = stamps[valid_columns].astype(np.float64) * 1e-9
        if len(valid_columns) < self._min_valid_columns or not self._steps_like_columns(t, order):
            with self._lock:
                self.stats.implausible += 1  # too few valid columns, or stamps that do not step as a sensor's
            return
        with self._lock:
            if arrival - self._window_start >= 1.0:
                self._window_start, self._in_window = arrival, 0
            if self._in_window >= MAX_RATE_HZ:
                self.stats.rate_limited += 1
                return
            self._in_window += 1
        first_s, last_s = float(t[np.argmin(order)]), float(t[np.argmax(order)])  # in the order measured
        if self._last_stamp_s is not None and last_s < self._last_stamp_s - 0.5:
            with self._lock:
                self.stats.clock_resets += 1  # VehicleClock restarts its estimate for the same jump
        self._last_stamp_s = last_s
        self._sensor_clock.observe(last_s, arrival)
        # the sensor clock's time at `arrival`, less the first column's stamp: how long ago it was captured
        capture_monotonic = arrival - (self._sensor_clock.now(arrival) - first_s)
        coverage = None
        present = status.reshape(self.packets_per_frame, self.columns_per_packet).any(axis=1)
        present |= ~self._expected_packets
        if not present.all():
            missing = sorted({s for k in np.flatnonzero(~present) for s in self._sectors[k]})
            coverage = Coverage(self.packets_per_frame, tuple(missing))
        rng = np.asarray(frame.field("RANGE"), dtype=np.float64) * 1e-3  # mm -> m; 0: no return
        hit = (rng > 0.0) & status.astype(bool)[None, :]
        r = rng[hit]
        points = (self._directions_frd[hit] * r[:, None] + self._offsets_frd[hit]).astype(np.float32)
        with self._lock:
            if coverage is not None:
                self.stats.partial += 1
            if self._mailbox is not None:
                self.stats.superseded += 1
            self._mailbox = (points, capture_monotonic, coverage, arrival)
            schedule = not self._scheduled
            self._scheduled = True
        if schedule and self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._take)

    def _packet_plausible(self, buf) -> bool:
        """A packet a sensor could have sent: its valid columns' measurement ids consecutive from a packet's
        first column, and their stamps one column period apart (within a third of it, plus 1 ms). LEGACY
        packets carry no serial and no checksum, so a datagram of a packet's size parses as one; its columns
        are noise, and this refuses it before the batcher sees its frame id."""
        pf, fmt = self._packet_format, self.info.format
        try:
            stamps = np.asarray(pf.packet_header(COL_TIMESTAMP, buf), dtype=np.float64) * 1e-9
            ids = np.asarray(pf.packet_header(COL_MEASUREMENT_ID, buf), dtype=np.int64)
            valid = (np.asarray(pf.packet_header(COL_STATUS, buf)) & 1).astype(bool)
        except Exception:  # the SDK refuses to read it: not a packet of this format
            return False
        if not valid.any():
            return True  # a packet of columns outside the window: the batcher fills nothing from it
        k = np.flatnonzero(valid)
        first = int(ids[k[0]]) - int(k[0])
        if first < 0 or first % self.columns_per_packet or first + self.columns_per_packet > fmt.columns_per_frame:
            return False
        if np.any(ids[k] != first + k):
            return False
        return self._steps_like_columns(stamps[k], k)

    def _steps_like_columns(self, stamps_s: np.ndarray, order: np.ndarray) -> bool:
        """Columns' stamps (s) stepping with their place in the sensor's sweep (`order`, column indices) at the
        sensor's column period, within a third of it plus 1 ms of jitter: what a sensor sends, and not what a
        datagram of noise that parses as a packet holds (LEGACY packets carry no serial and no checksum)."""
        first = int(np.argmin(order))
        expected = stamps_s[first] + (order - order[first]) * self._column_period_s
        return bool(np.all(np.abs(stamps_s - expected) <= self._column_period_s / 3.0 + 1e-3))

    # the event loop -----------------------------------------------------------------------------------

    def _take(self) -> None:
        with self._lock:
            item, self._mailbox, self._scheduled = self._mailbox, None, False
        if item is None:
            return
        points, capture_monotonic, coverage, arrival = item
        capture_s = self.vehicle_clock(capture_monotonic)
        if not math.isfinite(capture_s):
            self.stats.unsynced += 1
            return
        if arrival - capture_monotonic > self.max_age_s:
            self.stats.too_old += 1
            return
        if self.scans == 0 and self.on_event is not None:
            fmt = self.info.format
            self.on_event(
                "cloud_source_first_scan",
                source=f"ouster:{self.host}",
                product=str(self.info.prod_line),
                beams=int(fmt.pixels_per_column),
                columns=int(fmt.columns_per_frame),
                fps=int(fmt.fps),
            )
        self._deliver(
            Cloud(
                points_sensor=points,
                capture_time_s=capture_s,
                scan_id=self.scans,
                mount=self.mount,
                coverage=coverage,
            )
        )

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._source is not None:
            try:
                self._source.close()
            except Exception:  # the SDK's own error for a source already closed
                pass
            self._source = None


def ouster_stream_summary(stats: OusterStats) -> str:
    """One line for the pilot: what the Ouster source delivered and refused."""
    return with_refusals(
        f"ouster clouds: {stats.scans_delivered} scans ({stats.partial} partial) of {stats.packets} packets",
        (
            (stats.bad_packets, "packets no sensor sends"),
            (stats.sdk_errors, "errors the SDK reported"),
            (stats.dropped_packets, "packets the SDK dropped"),
            (stats.implausible, "implausible frames (garbage, or most packets lost)"),
            (stats.empty, "frames without a valid column"),
            (stats.rate_limited, f"frames over {MAX_RATE_HZ:g} a second"),
            (stats.superseded, "superseded before use"),
            (stats.too_old, "too old"),
            (stats.unsynced, "before the vehicle's clock was known"),
        ),
    )
