"""Benchmark (not a test): the flight process's receive paths under a flood, and what MAVLink signing costs.

    .venv/bin/python tests/benchmarks/floods.py [--seconds 4] [--work-ms 5] [--frames 20000] [--skip-flood]
        [--gate-pause-s S]

(a) Floods. A real SITL (a thread of this process, signed MAVLink, the authenticated cloud stream) and, in a
child process (`--victim`), the flight process's receive side as flight/main.py has it: `flight.link.Link`
(MAVSDK through the MAVLink gate, signing on, its telemetry subscriptions) and a `flight.cloud_rx.CloudReceiver`,
on one asyncio loop with the flight loop's 25 Hz `FixedRateTicker`, each tick doing --work-ms of CPU work
(the flight's tick is about 5 ms at p50: tests/test_flight_floods.py's log). For each phase of --seconds (quiet;
the flooder, tests/sitl_support/flooder.py, at full speed on the MAVLink port, on the cloud port, on both)
the child reports: datagrams offered (the flooder's count and rate), read and refused by the gate
(foreign_datagrams) and the receiver (unauthenticated + wrong_version + wrong_sender), the real streams still
passed (gate frames to MAVSDK, scans), the process's CPU (process_time over wall clock, 100 % = one core) and
the gate thread's, the tick's lateness (p50, max), its work time (p50, max: CPU work stretched by the GIL),
skipped ticks and the oldest position telemetry a tick saw. --gate-pause-s overrides the gate's
READ_PAUSE_S (0 reads the flood as fast as it comes, as the gate did before the pause).

(b) Signing. `flight.mavlink_gate.Signer.sign` and `.verify` per frame, on MAVLink 2 frames as MAVSDK sends
them (SET_POSITION_TARGET_LOCAL_NED) and as PX4 sends them (ATTITUDE_QUATERNION), and the SHA-256 and the
X.25 CRC alone; then what that is per second at the flight's rates (about 30 frames/s out, 300 in).

Prints the CPU, the command, the date and markdown tables (docs/BENCHMARKS.md, "Floods and MAVLink signing").
"""

from __future__ import annotations

import argparse
import asyncio
import datetime
import hashlib
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))  # runnable as a plain script from anywhere

from flight.mavlink_gate import Signer, _x25  # noqa: E402
from policies.training.model_card import cpu_model  # noqa: E402

PHASES = ("quiet", "mavlink", "cloud", "both")


def thread_cpu_s(native_id: int) -> float:
    with open(f"/proc/self/task/{native_id}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pct(values, q) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


# ---------------------------------------------------------------------------------------------------
# (a) the victim: the flight process's receive side, in its own process


def calibrate(work_ms: float) -> int:
    """Iterations of a small numpy + Python workload that take work_ms on this machine (quiet)."""
    a = np.random.default_rng(0).normal(size=(64, 3))

    def run(n: int) -> None:
        for _ in range(n):
            np.linalg.norm(a - a.mean(axis=0), axis=1).max()

    n = 100
    while True:
        t = time.perf_counter()
        run(n)
        dt = time.perf_counter() - t
        if dt > 0.05:
            return max(1, int(n * work_ms / 1e3 / dt))
        n *= 2


def work(n: int, a=np.random.default_rng(0).normal(size=(64, 3))) -> None:  # noqa: B008
    for _ in range(n):
        np.linalg.norm(a - a.mean(axis=0), axis=1).max()


async def victim(args) -> list[dict]:
    from flight.cloud_rx import CloudReceiver
    from flight.link import Link
    from flight.loop import FixedRateTicker
    from tests.sitl_support.harness import CLOUD_KEY

    if args.gate_pause_s is not None:  # e.g. 0: the gate as it was before its foreign socket was paused
        import flight.mavlink_gate

        flight.mavlink_gate.READ_PAUSE_S = args.gate_pause_s
    key = bytes.fromhex(args.mavlink_key_hex)
    link = Link(lambda *a, **k: None, signing_key=key)
    await link.connect(f"udpin://127.0.0.1:{args.mavlink_port}", timeout_s=15.0)
    clouds = await CloudReceiver.open(
        f"udpin://127.0.0.1:{args.cloud_port}", key=CLOUD_KEY, vehicle_clock=link.clock.now
    )
    await asyncio.wait_for(clouds.first_scan.wait(), 15.0)
    await asyncio.sleep(1.0)
    n_work = calibrate(args.work_ms)
    gate = link.gate
    rows = []
    try:
        for phase in PHASES:
            flooder = None
            if phase != "quiet":
                flooder = subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "tests.sitl_support.flooder",
                        "--mavlink-port",
                        str(args.mavlink_port),
                        "--cloud-port",
                        str(args.cloud_port),
                        "--seconds",
                        str(args.seconds),
                        "--target",
                        phase,
                        "--cloud-key-hex",
                        CLOUD_KEY.hex(),
                    ],
                    cwd=REPO,
                    stdout=subprocess.PIPE,
                    text=True,
                )
                assert flooder.stdout.readline().strip() == "ready"
            g0, c0 = gate.stats.as_dict(), clouds.stats
            scans0 = clouds.scans
            cpu0, gcpu0, wall0 = time.process_time(), thread_cpu_s(gate._thread.native_id), time.monotonic()
            ticker = FixedRateTicker(0.04)
            lateness, works, ages, skipped = [], [], [], 0
            end = wall0 + args.seconds
            while time.monotonic() < end:
                timing = await ticker.tick()
                t = time.perf_counter()
                ages.append(link.telemetry.position_age_s(time.monotonic()))
                work(n_work)
                works.append((time.perf_counter() - t) * 1e3)
                lateness.append(timing.lateness_s * 1e3)
                skipped += timing.skipped
            wall = time.monotonic() - wall0
            cpu, gcpu = time.process_time() - cpu0, thread_cpu_s(gate._thread.native_id) - gcpu0
            g1, c1 = gate.stats.as_dict(), clouds.stats
            offered = {"mavlink": 0, "cloud": 0, "rate": 0.0}
            if flooder is not None:
                out, _ = flooder.communicate(timeout=args.seconds + 30)
                offered = json.loads(out.strip().splitlines()[-1])
            refused = sum(getattr(c1, k) - getattr(c0, k) for k in ("unauthenticated", "wrong_version", "wrong_sender"))
            rows.append(
                {
                    "phase": phase,
                    "offered_mavlink": offered.get("mavlink", 0),
                    "offered_cloud": offered.get("cloud", 0),
                    "offered_rate": offered["rate"],
                    "gate_foreign": g1["foreign_datagrams"] - g0["foreign_datagrams"],
                    "gate_to_mavsdk": g1["to_mavsdk"] - g0["to_mavsdk"],
                    "cloud_refused": refused,
                    "scans": clouds.scans - scans0,
                    "wall_s": wall,
                    "cpu_pct": 100 * cpu / wall,
                    "gate_cpu_pct": 100 * gcpu / wall,
                    "lateness_p50_ms": pct(lateness, 50),
                    "lateness_max_ms": max(lateness),
                    "work_p50_ms": pct(works, 50),
                    "work_max_ms": max(works),
                    "ticks": len(lateness),
                    "skipped": skipped,
                    "telemetry_age_max_ms": 1e3 * max(ages),
                }
            )
            await asyncio.sleep(1.0)  # the backlog gone before the next phase
    finally:
        clouds.close()
        await link.close()
    return rows


def flood_table(args) -> list[dict]:
    from flight.keys import new_key
    from tests.sitl_support.harness import start_sitl

    key = new_key()
    sitl = start_sitl("curriculum_trt_lines", "simple", mavlink_key=key)
    try:
        out = subprocess.run(
            [
                sys.executable,
                str(Path(__file__).resolve()),
                "--victim",
                "--mavlink-port",
                str(sitl.mavlink_port),
                "--cloud-port",
                str(sitl.cloud_port),
                "--mavlink-key-hex",
                key.hex(),
                "--seconds",
                str(args.seconds),
                "--work-ms",
                str(args.work_ms),
                *(() if args.gate_pause_s is None else ("--gate-pause-s", str(args.gate_pause_s))),
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120 + 8 * args.seconds,
        )
        if out.returncode != 0:
            sys.exit(f"the victim process failed:\n{out.stdout}\n{out.stderr}")
        return json.loads(out.stdout.strip().splitlines()[-1])
    finally:
        sitl.stop()


def print_flood_table(rows: list[dict]) -> None:
    print(
        "| flood on | offered /s | gate read (foreign) | receiver read (refused) | frames to MAVSDK | scans "
        "| CPU % | gate thread CPU % | tick lateness p50 / max ms | tick work p50 / max ms | skipped "
        "| oldest position ms |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        per_s = 1.0 / r["wall_s"]
        print(
            f"| {r['phase']} | {r['offered_rate']:,.0f} | {r['gate_foreign'] * per_s:,.0f}/s "
            f"| {r['cloud_refused'] * per_s:,.0f}/s | {r['gate_to_mavsdk'] * per_s:,.0f}/s "
            f"| {r['scans'] * per_s:.1f}/s "
            f"| {r['cpu_pct']:.0f} | {r['gate_cpu_pct']:.0f} | {r['lateness_p50_ms']:.1f} / {r['lateness_max_ms']:.1f} "
            f"| {r['work_p50_ms']:.1f} / {r['work_max_ms']:.1f} | {r['skipped']} | {r['telemetry_age_max_ms']:.0f} |"
        )


# ---------------------------------------------------------------------------------------------------
# (b) signing


def frames() -> dict[str, bytes]:
    from pymavlink.dialects.v20 import common as mavlink

    mavsdk = mavlink.MAVLink(None, srcSystem=245, srcComponent=191)
    px4 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    sp = mavsdk.set_position_target_local_ned_encode(
        123456, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b0000_1101_1100_0111, 0, 0, 0, 0.8, 0.3, -0.1, 0, 0, 0, 0.5, 0
    )
    att = px4.attitude_quaternion_encode(123456, 0.99, 0.01, -0.02, 0.1, 0.01, 0.02, 0.03, [0, 0, 0, 0])
    return {"SET_POSITION_TARGET_LOCAL_NED": sp.pack(mavsdk), "ATTITUDE_QUATERNION": att.pack(px4)}


def per_call_us(fn, items, repeat: int = 5) -> tuple[float, float]:
    """The median and the best of `repeat` runs, in us per item."""
    runs = []
    for _ in range(repeat):
        t = time.perf_counter()
        for x in items:
            fn(x)
        runs.append((time.perf_counter() - t) / len(items) * 1e6)
    return float(np.median(runs)), min(runs)


def signing_table(n: int) -> list[tuple]:
    key = os.urandom(32)
    rows = []
    for name, frame in frames().items():
        med_sign, best_sign = per_call_us(Signer(key).sign, [frame] * n)
        stream = Signer(key)
        fresh = [stream.sign(frame) for _ in range(n * 5)]  # increasing timestamps: none is a replay
        verifier = Signer(key)
        runs = []
        for i in range(5):
            t = time.perf_counter()
            for f in fresh[i * n : (i + 1) * n]:
                verifier.verify(f)
            runs.append((time.perf_counter() - t) / n * 1e6)
        assert verifier.verify(stream.sign(frame)) is None  # every one verified
        med_verify, best_verify = float(np.median(runs)), min(runs)
        body = fresh[0][:-6]
        med_sha, _ = per_call_us(lambda b: hashlib.sha256(key + b).digest(), [body] * n)
        crc_part = frame[1 : 10 + frame[1]]
        med_crc, _ = per_call_us(_x25, [crc_part] * n)
        rows.append((name, len(frame), len(fresh[0]), med_sign, best_sign, med_verify, best_verify, med_sha, med_crc))
    return rows


def print_signing_table(rows: list[tuple]) -> None:
    print("| frame | bytes unsigned / signed | sign us (best) | verify us (best) | SHA-256 alone us | X.25 CRC us |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name, n0, n1, ms, bs, mv, bv, sha, crc in rows:
        print(f"| {name} | {n0} / {n1} | {ms:.1f} ({bs:.1f}) | {mv:.1f} ({bv:.1f}) | {sha:.1f} | {crc:.1f} |")
    sign = next(r for r in rows if r[0] == "SET_POSITION_TARGET_LOCAL_NED")[3]
    verify = next(r for r in rows if r[0] == "ATTITUDE_QUATERNION")[5]
    print()
    print(
        f"At the flight's rates: 30 frames/s signed x {sign:.1f} us = {30 * sign / 1e3:.2f} ms/s; 300 frames/s "
        f"verified x {verify:.1f} us = {300 * verify / 1e3:.2f} ms/s; together "
        f"{(30 * sign + 300 * verify) / 1e4:.2f} % of one core."
    )


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--work-ms", type=float, default=5.0)
    p.add_argument("--frames", type=int, default=20000)
    p.add_argument("--skip-flood", action="store_true")
    p.add_argument(
        "--gate-pause-s", type=float, default=None, help="override READ_PAUSE_S (0: read the flood unpaused)"
    )
    p.add_argument("--victim", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--mavlink-port", type=int, help=argparse.SUPPRESS)
    p.add_argument("--cloud-port", type=int, help=argparse.SUPPRESS)
    p.add_argument("--mavlink-key-hex", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.victim:
        print(json.dumps(asyncio.run(victim(args))), flush=True)
        return
    print(f"CPU: {cpu_model()}, os.cpu_count() = {os.cpu_count()}, Python {platform.python_version()}")
    print(f"date: {datetime.datetime.now(datetime.UTC).strftime('%Y-%m-%d %H:%M UTC')}, load average {os.getloadavg()}")
    print(f"command: .venv/bin/python tests/benchmarks/floods.py {' '.join(sys.argv[1:])}".rstrip())
    print()
    if not args.skip_flood:
        rows = flood_table(args)
        print_flood_table(rows)
        print()
    print_signing_table(signing_table(args.frames))


if __name__ == "__main__":
    main()
