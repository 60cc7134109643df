"""A local flooder: another process on the flight computer that sends datagrams to the flight process's
MAVLink and cloud ports as fast as one Python process can (security issue, part 4: the flight process's
receive paths must hold under any inbound rate).

    python -m tests.sitl_support.flooder --mavlink-port P1 --cloud-port P2 --seconds S
        [--target both|mavlink|cloud] [--cloud-key-hex HEX] [--rate N]

MAVLink port: random junk (some of it behind a MAVLink 2 start byte), and well-formed MAVLink 2 HEARTBEATs
claiming the autopilot's system 1, component 1 in POSCTL (unsigned, and signed with a wrong key) and from
system 42. Cloud port: random junk, single-datagram scans signed with a wrong key and as the unsigned old
version, and, with --cloud-key-hex, authentic datagrams (signed with the stream's key, as a replay of
captured datagrams would be) sent from the flooder's own port, which only the sender check refuses. Both
targets: the two lists alternate in batches of 32, from one socket.

Prints "ready" when its payloads are built, and when it ends one JSON line: datagrams sent to each port,
send errors (ENOBUFS, ...), the seconds it sent for and the achieved rate (datagrams per second).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import socket
import struct
import time

import numpy as np

from flight.cloud_wire import encode_scan
from perception.cloud import Cloud
from tests.sitl_support.forger import forged_heartbeat

BATCH = 32


def heartbeat(system: int, key: bytes | None = None) -> bytes:
    return forged_heartbeat(system, key)


def mavlink_payloads(rng: np.random.Generator) -> list[bytes]:
    wrong_key = secrets.token_bytes(32)
    junk = [b"\x00" + rng.bytes(n) for n in (7, 40, 120, 279)]
    junk += [b"\xfd" + rng.bytes(40), b"\xfd\x09\x00\x00\x00" + rng.bytes(30)]
    return junk + [heartbeat(1), heartbeat(1, wrong_key), heartbeat(42)]


def cloud_payloads(rng: np.random.Generator, key: bytes | None) -> list[bytes]:
    wrong_key = secrets.token_bytes(32)
    y, z = np.meshgrid(np.linspace(-2, 2, 30), np.linspace(-1, 1, 10))
    wall = np.stack([np.full(y.size, 1.5), y.ravel(), z.ravel()], axis=1).astype(np.float32)
    forged = encode_scan(Cloud(wall, capture_time_s=1e6, scan_id=int(rng.integers(0, 2**31))), sectors=1, key=wrong_key)
    old = bytearray(forged[0])
    struct.pack_into("<B", old, 4, 2)  # version 2: no MAC
    payloads = [rng.bytes(int(n)) for n in (20, 300, 1400)] + forged[:2] + [bytes(old)]
    if key is not None:  # authentic datagrams (an old scan, 1 s of vehicle time) from the wrong address
        payloads += encode_scan(Cloud(wall, capture_time_s=1.0, scan_id=5), sectors=1, key=key)[:2]
    return payloads


def flood(sock: socket.socket, plan: list[tuple[tuple[str, int], list[bytes], str]], seconds: float, rate: float):
    sent = {name: 0 for _, _, name in plan}
    errors = 0
    start = time.monotonic()
    end = start + seconds
    pause = 0.0 if rate <= 0 else BATCH / rate
    while time.monotonic() < end:
        for addr, payloads, name in plan:
            n = 0
            for _ in range(BATCH // len(payloads) + 1):
                for p in payloads:
                    try:
                        sock.sendto(p, addr)
                        n += 1
                    except OSError:  # ENOBUFS: the loopback queue is full
                        errors += 1
            sent[name] += n
            if pause:
                time.sleep(pause)
    elapsed = time.monotonic() - start
    total = sum(sent.values())
    return {**sent, "errors": errors, "seconds": elapsed, "rate": total / elapsed if elapsed > 0 else 0.0}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--mavlink-port", type=int, default=0)
    p.add_argument("--cloud-port", type=int, default=0)
    p.add_argument("--seconds", type=float, required=True)
    p.add_argument("--target", choices=("both", "mavlink", "cloud"), default="both")
    p.add_argument("--cloud-key-hex", default=None, help="the stream's key: also send authentic datagrams")
    p.add_argument("--rate", type=float, default=0.0, help="datagrams per second per target (0: as fast as it can)")
    args = p.parse_args()
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
    key = bytes.fromhex(args.cloud_key_hex) if args.cloud_key_hex else None
    plan = []
    if args.target in ("both", "mavlink"):
        plan.append((("127.0.0.1", args.mavlink_port), mavlink_payloads(rng), "mavlink"))
    if args.target in ("both", "cloud"):
        plan.append((("127.0.0.1", args.cloud_port), cloud_payloads(rng, key), "cloud"))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    sock.bind(("127.0.0.1", 0))
    print("ready", flush=True)
    print(json.dumps(flood(sock, plan, args.seconds, args.rate)), flush=True)


if __name__ == "__main__":
    main()
