"""The flight process under a flood (security issue, part 4: "the flight process's receive paths likewise"
have a budget): while it tracks, another local process sends, as fast as one process can for FLOOD_S,
junk and well-formed forged MAVLink HEARTBEATs to its MAVLink port, and junk, forged, old-version and
authentic-but-replayed cloud datagrams to its cloud port (tests/sitl_support/flooder.py). The flight
must not notice: the mission is flown to its goal and landed, no failsafe, no stall cut, the control
loop keeps its 25 Hz schedule, and the exit event counts the flood where the gate and the cloud
receiver refused it.

Real SITL (a thread of this process, signed MAVLink, the authenticated cloud stream), the real flight
process (flight/main.py, a subprocess, the shipped policies), the flooder a third process. The bounds on
the loop's timing are behaviour bounds with wide margins for a slow, shared two-core machine (where the
flooder itself takes a whole core), not benchmarks: tests/benchmarks/floods.py measures. The flooder runs 5
nice levels below the flight process, the gap deploy/dualtrack-flight.service gives the flight process over
the companion's other processes (Nice=-5). A flight that fails while the machine itself paused (the
simulator's loop, in this process, held up at the same time as the flight's: a starved or descheduled
virtual machine) is flown once more (tests/sitl_support/harness.py, `flown_again_if_the_machine_paused`).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from flight.cloud_rx import OTHERS_PAUSE_S, OTHERS_READ_BUDGET
from flight.log.reader import read_ticks
from flight.mavlink_gate import FOREIGN_READ_BUDGET, READ_PAUSE_S
from tests.conftest import REPO
from tests.sitl_support.harness import CLOUD_KEY, flown_again_if_the_machine_paused
from tests.test_security_flight import BELOW_THE_FLIGHT, assert_flown_to_the_goal, start_signed_flight

MISSION = "five_obstacles"
FLOOD_S = 4.0
QUIET_S = 2.0
PERIOD_MS = 40.0


# A stale cloud (older than 0.3 s, the Brain's stale_cloud_s) with scans every 0.1 s: the sensor sent no scan
# for more than this before it, or the flight lost scans.
SENSOR_QUIET_S = 0.15


def sensor_silence_s(sent_monotonic_s, at_s: float, window_s: float = 1.0) -> float:
    """The longest interval without a scan sent in the window_s before at_s (monotonic s), the time from the
    last scan to at_s included."""
    times = [t for t in sent_monotonic_s if at_s - window_s <= t <= at_s]
    if not times:
        return window_s
    edges = [at_s - window_s, *times, at_s]
    return max(b - a for a, b in zip(edges, edges[1:], strict=False))


class Stopper:
    """A subprocess for the cleanup fixture: killed if it still runs."""

    def __init__(self, proc: subprocess.Popen):
        self.proc = proc

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process, from /proc (s)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def test_a_flood_on_both_ports_leaves_the_flight_and_its_loop_unchanged(tmp_path, cleanup):
    flown_again_if_the_machine_paused(lambda folder, started: flood_flight(folder, cleanup, started), tmp_path)


def flood_flight(tmp_path, cleanup, started: dict) -> None:
    sitl, flight, mission_file = start_signed_flight(tmp_path, cleanup, MISSION)
    started.update(sitl=sitl, flight=flight)
    flight.wait_phase("track", 60.0)
    cpu0, quiet_start = cpu_seconds(flight.proc.pid), time.monotonic()
    time.sleep(QUIET_S)  # the flight process's own CPU, tracking, before the flood
    quiet_cpu = (cpu_seconds(flight.proc.pid) - cpu0) / (time.monotonic() - quiet_start)

    flooder = subprocess.Popen(
        [
            *BELOW_THE_FLIGHT,
            sys.executable,
            "-m",
            "tests.sitl_support.flooder",
            "--mavlink-port",
            str(sitl.mavlink_port),
            "--cloud-port",
            str(sitl.cloud_port),
            "--seconds",
            str(FLOOD_S),
            "--cloud-key-hex",
            CLOUD_KEY.hex(),
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        text=True,
    )
    cleanup.append(Stopper(flooder))
    assert flooder.stdout.readline().strip() == "ready"
    cpu0, flood_start = cpu_seconds(flight.proc.pid), time.monotonic()
    out, _ = flooder.communicate(timeout=FLOOD_S + 30)
    flood_end = time.monotonic()
    flood_cpu = (cpu_seconds(flight.proc.pid) - cpu0) / (flood_end - flood_start)
    assert flooder.returncode == 0
    sent = json.loads(out.strip().splitlines()[-1])
    rc = flight.wait(120.0)
    assert rc == 0, flight.output

    events = assert_flown_to_the_goal(sitl, flight, mission_file)
    cuts = [e["reason"] for e in events if e["event"] == "setpoint_stream_cut"]
    assert cuts == ["landing"], cuts  # the landing's own cut only: no stall cut
    assert not any(e["event"] == "mavlink_gate_error" for e in events)
    # It was a flood: at least 10k datagrams/s from one process, on both ports.
    ticks = list(read_ticks(flight.log_dir))

    # No stall and no stale telemetry. A stale cloud only where the sensor itself went quiet: on two cores
    # the flooder takes one, and the simulator (a thread of this process, casting the scans) can be starved
    # as the flight is not; a hold then is the flight doing right. Where the simulator sent its scans on
    # time, the flight must have had them.
    watchdogs = [e.get("check") for e in events if e["event"] == "watchdog"]
    assert set(watchdogs) <= {"cloud_stale", "cloud_fresh"}, watchdogs
    for tick in ticks:
        reason = (tick["decision"] or {}).get("reason", "")
        if reason.startswith("stale cloud"):
            gap = sensor_silence_s(sitl.sim.scan_sent_monotonic_s, tick["timing"]["deadline_s"])
            assert gap > SENSOR_QUIET_S, (
                f"tick {tick['tick']}: {reason}, yet the simulator's longest wait between two scans in the "
                f"second before was {gap * 1e3:.0f} ms: the flight lost scans that were sent"
            )
    during = [t for t in ticks if flood_start <= t["timing"]["deadline_s"] <= flood_end]
    final = next(e for e in events if e["event"] == "exit")
    gate, clouds = final["mavlink_gate"], final["cloud_stats"]
    lateness = sorted(t["timing"]["lateness_ms"] for t in during)
    periods = [t["timing"]["period_ms"] for t in during]
    print(
        f"\nflood: {sent['mavlink']} datagrams to the MAVLink port, {sent['cloud']} to the cloud port in "
        f"{sent['seconds']:.2f} s ({sent['rate']:.0f}/s, {sent['errors']} send errors); the flight process "
        f"used {flood_cpu:.0%} of a core meanwhile ({quiet_cpu:.0%} before it, tracking). Gate: "
        f"{gate['foreign_datagrams']} foreign datagrams read "
        f"({gate['foreign_heartbeats']} heartbeats), {gate['to_mavsdk']} frames to MAVSDK. Cloud: "
        f"{clouds['unauthenticated']} unauthenticated, {clouds['wrong_version']} wrong version, "
        f"{clouds['wrong_sender']} wrong sender, {clouds['stale_replays']} stale replays, "
        f"{clouds['scans_completed']} scans completed; the simulator's longest wait between scans "
        f"{sensor_silence_s(sitl.sim.scan_sent_monotonic_s, flood_end, flood_end - flood_start) * 1e3:.0f} ms. "
        f"Loop during the "
        f"flood: {len(during)} ticks, {sum(t['timing']['skipped'] for t in during)} skipped, lateness p50 "
        f"{lateness[len(lateness) // 2]:.1f} ms max {lateness[-1]:.1f} ms, longest period {max(periods):.1f} ms"
    )
    assert sent["rate"] > 10_000, "not a flood: the test proves nothing"
    assert sent["mavlink"] > 10_000 and sent["cloud"] > 10_000

    # Every datagram the gate and the receiver read of it was refused and counted (what they did not read
    # the kernel dropped: the budgets), and the real streams went through.
    assert gate["pinned"] == "{}:{}".format(*sitl.sim.mav_link.local_address)
    assert gate["foreign_datagrams"] > 1_000 and gate["foreign_heartbeats"] > 100
    # The budgets held: what the gate and the receiver read of the flood is bounded by their read rates
    # (plus what their small kernel buffers held), whatever was offered: the rest cost them nothing.
    gate_rate = FOREIGN_READ_BUDGET / READ_PAUSE_S
    assert gate["foreign_datagrams"] <= min(sent["mavlink"], gate_rate * (sent["seconds"] + 1.0))
    assert gate["unsigned"] == gate["bad_signature"] == gate["replayed"] == gate["wrong_system"] == 0
    assert gate["to_mavsdk"] > 1_000
    # The authentic datagrams it sends are an old scan's (capture time 1 s): from another address they are
    # stale replays (docs/cloud-stream.md: only a fresh datagram may pin or count as a rival sender).
    assert clouds["unauthenticated"] > 1_000 and clouds["wrong_version"] > 100 and clouds["stale_replays"] > 100
    cloud_refused = (
        clouds["unauthenticated"] + clouds["wrong_version"] + clouds["wrong_sender"] + clouds["stale_replays"]
    )
    assert cloud_refused <= min(sent["cloud"], OTHERS_READ_BUDGET / OTHERS_PAUSE_S * (sent["seconds"] + 1.0))
    assert clouds["repins"] == 0 and clouds["scans_completed"] > 100
    assert "POSCTL" not in {e["mode"] for e in events if e["event"] == "flight_mode"}

    # The loop kept its schedule through the flood: deadlines t0 + k x 40 ms, no stall, few late ticks.
    t0 = ticks[0]["timing"]["deadline_s"]
    assert all(abs(t["timing"]["deadline_s"] - t0 - 0.04 * t["timing"]["index"]) < 1e-6 for t in ticks)
    assert len(during) >= 0.7 * FLOOD_S * 1e3 / PERIOD_MS  # ticks ran (at most 30 % skipped)
    assert max(periods) < 150.0  # far from the 200 ms stall cut
    assert lateness[len(lateness) // 2] < 10.0  # the typical tick on time
    assert sum(1 for x in lateness if x > PERIOD_MS / 2) <= 0.1 * len(during)
    summary = next(e for e in events if e["event"] == "loop_summary")
    assert abs(summary["period_ms_p50"] - PERIOD_MS) < 1.0
