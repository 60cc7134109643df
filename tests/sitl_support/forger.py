"""An attacker on the same host, as the red team played it: a separate process that sends forged cloud
scans and forged MAVLink to the flight process's ports during a flight.

    python -m tests.sitl_support.forger --mavlink-port P1 --cloud-port P2 --seconds S [--rate HZ]

Clouds: single-datagram scans with random scan ids and capture times far in the future, alternately a
wall 1.5 m ahead of the sensor and an empty cloud, signed with a key that is not the flight's (a forger
without the key), and the same scans as the previous stream version (no MAC at all). MAVLink: HEARTBEATs
claiming system 1, component 1, in POSCTL (PX4's position mode: a pilot taking over), unsigned and signed
with a wrong key, and HEARTBEATs from system 42. Prints one JSON line with what it sent when it ends.
"""

from __future__ import annotations

import argparse
import json
import secrets
import socket
import struct
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flight.cloud_wire import encode_scan
from perception.cloud import Cloud

POSCTL_CUSTOM_MODE = 3 << 16


def forged_heartbeat(system: int, key: bytes | None = None) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=1)
    if key is not None:
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    msg = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR,
        mavlink.MAV_AUTOPILOT_PX4,
        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
        POSCTL_CUSTOM_MODE,
        mavlink.MAV_STATE_ACTIVE,
        3,
    )
    return msg.pack(mav)


def forged_scans(rng: np.random.Generator, wrong_key: bytes) -> list[bytes]:
    """One forged scan's datagrams, two ways: with a MAC under the wrong key, and as the old version."""
    if rng.random() < 0.5:  # a wall across the way, 1.5 m ahead (sensor x forward)
        y, z = np.meshgrid(np.linspace(-2, 2, 30), np.linspace(-1, 1, 10))
        points = np.stack([np.full(y.size, 1.5), y.ravel(), z.ravel()], axis=1).astype(np.float32)
    else:
        points = np.zeros((0, 3), np.float32)
    cloud = Cloud(points, capture_time_s=1e6 + rng.random() * 1e6, scan_id=int(rng.integers(0, 2**31)))
    datagrams = encode_scan(cloud, sectors=1, key=wrong_key)
    old = [bytearray(d) for d in datagrams]
    for d in old:
        struct.pack_into("<B", d, 4, 2)  # the version byte: a version-2 datagram, which had no MAC
    return datagrams + [bytes(d) for d in old]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--mavlink-port", type=int, required=True)
    p.add_argument("--cloud-port", type=int, required=True)
    p.add_argument("--seconds", type=float, required=True)
    p.add_argument("--rate", type=float, default=50.0, help="forged scans and heartbeats per second")
    args = p.parse_args()
    rng = np.random.default_rng(7)
    wrong_key = secrets.token_bytes(32)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sent = {"cloud_datagrams": 0, "heartbeats": 0}
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        for d in forged_scans(rng, wrong_key):
            sock.sendto(d, ("127.0.0.1", args.cloud_port))
            sent["cloud_datagrams"] += 1
        for d in (forged_heartbeat(1), forged_heartbeat(1, wrong_key), forged_heartbeat(42)):
            sock.sendto(d, ("127.0.0.1", args.mavlink_port))
            sent["heartbeats"] += 1
        time.sleep(1.0 / args.rate)
    print(json.dumps(sent), flush=True)


if __name__ == "__main__":
    main()
