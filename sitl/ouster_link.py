"""The SITL as an Ouster sensor (`dualtrack sitl --cloud ouster:HOST:PORT --ouster-metadata FILE`): each
scan cast along an emulated Ouster's beams and sent as that sensor's UDP lidar packets (the Ouster SDK's
own encoder, `frame_to_packets`, in the LEGACY profile every OS sensor speaks), paced over the scan period
as a spinning sensor sends them, and its metadata JSON written to FILE, which the flight process's
`--cloud ouster:HOST --ouster-metadata FILE` reads (flight/cloud_ouster.py).

The emulated sensor is the mission's `sensor:` (flight/sensors.py), which must be an Ouster's: 16-128 beams,
512, 1024 or 2048 columns at 10 or 20 Hz (the presets ouster-os0-32/64/128 and ouster-os1-64 are). Its beams
are the mission's, evenly spaced from vertical_max_deg (row 0, the top beam, as an Ouster orders them) to
vertical_min_deg, with no azimuth offsets and the beam and sensor origins at the mount (a real sensor's
metadata has a few centimetres and degrees of both: the flight source takes whatever the metadata says).

Clocks: columns are stamped on the sensor's own clock (TIME_FROM_INTERNAL_OSC: from the sensor's power-on,
here `SENSOR_CLOCK_AHEAD_S` ahead of the vehicle's boot), first column at the scan's capture, the others
one column period apart; packet k leaves once its last column is "measured", k + 1 packet periods after
the capture. `--cloud-loss` drops single packets, as a real link does.
"""

from __future__ import annotations

import collections
import json
import os
import socket
import time

import numpy as np

from flight.cloud_ouster import DEFAULT_LIDAR_PORT, check_metadata, lut_frd, ouster_client
from sitl.lidar import LidarConfig

SCHEME = "ouster:"
SENSOR_CLOCK_AHEAD_S = 7.25  # the emulated sensor was powered on this long before the vehicle booted
COLUMNS = (512, 1024, 2048)
RATES_HZ = (10, 20)
MAX_QUEUED_PACKETS = 4096


def parse_ouster_destination(text: str) -> tuple[str, int]:
    """`ouster:HOST:PORT` (the SITL's destination for its packets; PORT default 7502) -> (host, port).
    ValueError, one line."""
    if not text.startswith(SCHEME):
        raise ValueError(f"{text[:80]!r}: not an ouster:HOST[:PORT] destination")
    rest = text[len(SCHEME) :]
    host, _, port = rest.partition(":")
    try:
        port_n = int(port) if port else DEFAULT_LIDAR_PORT
        socket.inet_aton(host)
    except (ValueError, OSError):
        raise ValueError(f"{text[:80]!r}: expected ouster:IPV4[:PORT], e.g. ouster:127.0.0.1:7502") from None
    if not 0 < port_n < 65536 or host.count(".") != 3:
        raise ValueError(f"{text[:80]!r}: expected ouster:IPV4[:PORT], e.g. ouster:127.0.0.1:7502")
    return host, port_n


def is_ouster_destination(text: str | None) -> bool:
    return bool(text) and text.startswith(SCHEME)


def emulated_metadata(lidar: LidarConfig, seed: int = 0) -> str:
    """The metadata JSON of an Ouster with this scan pattern (ValueError when no Ouster has it)."""
    client = ouster_client()
    rows = lidar.elevations_deg[::-1]  # an Ouster's row 0 is its top beam
    columns, rate = len(lidar.azimuths_deg), round(lidar.rate_hz)
    if columns not in COLUMNS or rate not in RATES_HZ or abs(lidar.rate_hz - rate) > 1e-9 or not 16 <= len(rows) <= 128:
        raise ValueError(
            f"--cloud ouster: the mission's sensor ({len(rows)} beams x {columns} columns at {lidar.rate_hz:g} Hz) "
            "is not an Ouster's: 16-128 beams, 512, 1024 or 2048 columns at 10 or 20 Hz (e.g. --sensor ouster-os0-64)"
        )
    if lidar.horizontal_fov_deg != 360.0:
        raise ValueError("--cloud ouster: an Ouster scans all round (horizontal_fov_deg 360)")
    h = len(rows)
    wide = lidar.vertical_max_deg - lidar.vertical_min_deg > 60.0
    identity = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    # The metadata as an Ouster's HTTP API serves it (the flat form every SDK reads; the SDK writes it out in
    # its own nested form below). The lidar frame is the sensor frame turned half round (an Ouster's
    # connector faces its lidar frame's +x); the beams and both origins at the mount.
    flat = {
        "prod_line": f"OS-{0 if wide else 1}-{h}",
        "prod_sn": str(990000 + seed % 10000),
        "prod_pn": "dualtrack-sitl-emulated",
        "build_rev": "v3.1.0",  # the firmware it speaks as: without a version the SDK reads no packet profile
        "image_rev": "dualtrack-sitl",
        "status": "RUNNING",
        "initialization_id": (seed * 7919 + 12345) % (1 << 24),
        "lidar_mode": f"{columns}x{rate}",
        "udp_port_lidar": 7502,
        "udp_port_imu": 7503,
        "beam_altitude_angles": [float(a) for a in rows],
        "beam_azimuth_angles": [0.0] * h,
        "lidar_origin_to_beam_origin_mm": 0.0,
        "lidar_to_sensor_transform": [-1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        "imu_to_sensor_transform": identity,
        "data_format": {
            "pixels_per_column": h,
            "columns_per_packet": 16,
            "columns_per_frame": columns,
            "column_window": [0, columns - 1],
            "pixel_shift_by_row": [0] * h,
            "udp_profile_lidar": "LEGACY",
            "udp_profile_imu": "LEGACY",
        },
    }
    info = client.SensorInfo(json.dumps(flat))
    text = info.to_json_string()
    check_metadata(client.SensorInfo(text), "the emulated sensor")
    return text


class OusterCloudLink:
    """The SITL's scans as an Ouster's lidar packets to HOST:PORT (SitlConfig.cloud_url ouster:HOST:PORT),
    the metadata written to `metadata_path` (a new file) at start. The SITL's cloud link (sitl/runner.py):
    each scan cast along the sensor's own beams (`directions_sensor`); `loss` drops single packets, `delay_s`
    holds each one back."""

    def __init__(
        self,
        destination: str,
        lidar: LidarConfig,
        metadata_path: str | None,
        loss: float = 0.0,
        delay_s: float = 0.0,
        seed: int = 0,
    ):
        client = ouster_client()
        self.destination = parse_ouster_destination(destination)
        text = emulated_metadata(lidar, seed)
        self.info = client.SensorInfo(text)
        if metadata_path is not None:
            fd = os.open(metadata_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o644)
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
        fmt = self.info.format
        self.h, self.w = fmt.pixels_per_column, fmt.columns_per_frame
        self.period_s = 1.0 / fmt.fps
        self._client = client
        self._format = client.PacketFormat(self.info)
        # the emulated sensor's unit ray directions (h * w, 3), FRD, in the order of its RANGE field: the flight
        # source's own lookup table (its beams start at the sensor's origin: no offsets)
        self.directions_sensor = lut_frd(self.info)[0].reshape(-1, 3)
        self.loss = loss
        self.delay_s = delay_s
        self._rng = np.random.default_rng(seed + 1)
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._queue: collections.deque[tuple[float, bytes]] = collections.deque()
        self.frames = 0
        self.packets_sent = 0
        self.dropped = 0
        self.last_dropped: list[int] = []  # the packets of the last scan dropped by `loss`, by index

    def _packets(self, ranges_m: np.ndarray, t_s: float) -> list[bytes]:
        frame = self._client.LidarFrame(self.info)
        mm = np.where(np.isfinite(ranges_m), np.round(ranges_m * 1000.0), 0.0)
        frame.field("RANGE")[:] = np.clip(mm, 0, (1 << 20) - 1).astype(np.uint32).reshape(self.h, self.w)
        t0_ns = round((t_s + SENSOR_CLOCK_AHEAD_S) * 1e9)
        column_ns = self.period_s * 1e9 / self.w
        frame.timestamp[:] = t0_ns + np.round(np.arange(self.w) * column_ns).astype(np.uint64)
        frame.measurement_id[:] = np.arange(self.w, dtype=np.uint16)
        frame.status[:] = 0xFFFFFFFF
        frame.frame_id = self.frames & 0xFFFF
        self.frames += 1
        packets = self._client.frame_to_packets(frame, self._format, self.info.init_id, self.info.sn)
        return [p.buf.tobytes() for p in packets]

    def warm_up(self, lidar, position_ned, quaternion_wxyz) -> None:
        self._packets(lidar.measure_ranges(position_ned, quaternion_wxyz, 0.0), 0.0)

    def send_scan(self, lidar, position_ned, quaternion_wxyz, t_s: float, scan_id: int) -> None:
        """The scan `lidar` (cast along `directions_sensor`) measures now, at vehicle time t_s."""
        self.send_ranges(lidar.measure_ranges(position_ned, quaternion_wxyz, t_s), t_s)

    def send_ranges(self, ranges_m: np.ndarray, t_s: float) -> None:
        """One scan's ranges (h * w,), metres (inf: no return), captured now at vehicle time t_s: queued, packet
        k due k + 1 packet periods from now."""
        packets = self._packets(ranges_m, t_s)
        now = time.monotonic() + self.delay_s
        step = self.period_s / len(packets)
        self.last_dropped = []
        for k, buf in enumerate(packets):
            if self.loss and self._rng.random() < self.loss:
                self.dropped += 1
                self.last_dropped.append(k)
                continue
            if len(self._queue) < MAX_QUEUED_PACKETS:
                self._queue.append((now + (k + 1) * step, buf))

    def poll(self) -> None:
        now = time.monotonic()
        while self._queue and self._queue[0][0] <= now:
            _, buf = self._queue.popleft()
            try:
                self._socket.sendto(buf, self.destination)
                self.packets_sent += 1
            except OSError:
                self.dropped += 1  # nobody listening (ICMP refused), a full buffer: a sensor does not care

    def close(self) -> None:
        self._socket.close()
