"""The red team's attack during a real flight (issue: only the real autopilot and the real sensor are
believed): another local process sends forged clouds (a wall, then empty clouds, random scan ids,
capture times far in the future, under a wrong key and as the old unauthenticated version) and forged
HEARTBEATs (system 1 in POSCTL from another port, unsigned and wrongly signed; system 42) to the flight
process's ports for the whole flight. The flight must not change: the mission is flown to its goal with
no collision and no failsafe, and every forgery is counted as refused.

Real SITL (a thread of this process), the real flight process (flight/main.py, a subprocess, the shipped
policies), the forger a third process (5 nice levels below the flight process, as on the companion:
deploy/dualtrack-flight.service); signed MAVLink and an authenticated cloud stream, as `dualtrack fly` flies
them. A flight that fails while the machine itself paused is flown once more
(tests/sitl_support/harness.py, `flown_again_if_the_machine_paused`).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from flight.keys import new_key, write_key_file
from flight.mission import load_mission
from tests.conftest import MISSIONS_DIR, REPO
from tests.sitl_support.harness import flown_again_if_the_machine_paused, start_sitl
from tests.test_flight import FlightProcess, read_events

MISSION = "five_obstacles"


def start_signed_flight(
    tmp_path, cleanup, mission_name: str = MISSION, models: Path | None = REPO / "policies" / "models", **process
):
    """The SITL (simple) and the flight process with the shipped policies (`models`; None: those the flight
    process's install ships), as `dualtrack fly` flies them: MAVLink signed with a new key, the cloud stream
    signed with the harness's key (CLOUD_KEY, which FlightProcess hands to the flight process). `process`:
    FlightProcess's python, cwd, env. (sitl, flight, mission file)."""
    mavlink_key = new_key()
    mavlink_key_file = write_key_file(tmp_path / "mavlink.key", mavlink_key)
    sitl = start_sitl(mission_name, "simple", mavlink_key=mavlink_key)
    cleanup.append(sitl)
    mission_file = MISSIONS_DIR / f"{mission_name}.yaml"
    flight = FlightProcess(
        tmp_path,
        sitl.mavlink_port,
        sitl.cloud_port,
        models,
        "--mavlink-key-file",
        str(mavlink_key_file),
        mission=mission_file,
        **process,
    )
    cleanup.append(flight)
    return sitl, flight, mission_file


def assert_flown_to_the_goal(sitl, flight, mission_file) -> list[dict]:
    """The goal reached (the hold there; the landing may then move beside what stands under the goal),
    landed, no collision, no failsafe; PX4 saw OFFBOARD then LAND only. The flight log's events."""
    mission = load_mission(mission_file)
    events = read_events(flight.log_dir)
    assert any(e["event"] == "phase" and e["phase"] == "hold_goal" for e in events)
    px4 = sitl.sim.px4
    assert np.linalg.norm(px4.state.position_ned[:2] - mission.goal_ned[:2]) < 2.5  # the landing spot's reach
    assert not px4.crashed and px4.landed == px4.landed.ON_GROUND and not px4.armed
    kinds = [e.kind for e in px4.events]
    assert "failsafe" not in kinds and "crash" not in kinds
    assert [e.text for e in px4.events if e.kind == "mode"] == ["OFFBOARD", "AUTO.LAND"]
    return events


# An attacker's command prefix: 5 nice levels below the flight process, as on the companion, where
# deploy/dualtrack-flight.service runs the flight process at Nice=-5 and the other processes at 0.
BELOW_THE_FLIGHT = ["nice", "-n", "5"]


def test_forged_clouds_and_heartbeats_leave_the_flight_unchanged(tmp_path, cleanup):
    flown_again_if_the_machine_paused(lambda folder, started: forged_flight(folder, cleanup, started), tmp_path)


def forged_flight(tmp_path, cleanup, started: dict) -> None:
    sitl, flight, mission_file = start_signed_flight(tmp_path, cleanup)
    started.update(sitl=sitl, flight=flight)
    flight.wait_event(lambda e: e["event"] == "cloud_listening", 30.0)
    forger = subprocess.run(
        [
            *BELOW_THE_FLIGHT,
            sys.executable,
            "-m",
            "tests.sitl_support.forger",
            "--mavlink-port",
            str(sitl.mavlink_port),
            "--cloud-port",
            str(sitl.cloud_port),
            "--seconds",
            "25",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=90,
        check=True,
    )
    sent = json.loads(forger.stdout.strip().splitlines()[-1])
    rc = flight.wait(90.0)
    assert rc == 0, flight.output

    events = assert_flown_to_the_goal(sitl, flight, mission_file)

    # Every forgery was refused and counted; the real streams went through.
    final = next(e for e in events if e["event"] == "exit")
    gate, clouds = final["mavlink_gate"], final["cloud_stats"]
    print(
        f"forger: {sent['heartbeats']} heartbeats, {sent['cloud_datagrams']} cloud datagrams. Gate: "
        f"{gate['foreign_heartbeats']} foreign heartbeats refused, {gate['to_mavsdk']} autopilot frames passed, "
        f"pinned {gate['pinned']}. Cloud: {clouds['unauthenticated']} unauthenticated, {clouds['wrong_version']} "
        f"wrong version, {clouds['scans_completed']} real scans completed"
    )
    assert sent["heartbeats"] > 500 and sent["cloud_datagrams"] > 1000
    assert gate["foreign_heartbeats"] == gate["foreign_datagrams"] >= sent["heartbeats"] * 0.9  # all after the pin
    assert gate["pinned"] == "{}:{}".format(*sitl.sim.mav_link.local_address)
    assert gate["to_mavsdk"] > 1000 and gate["unsigned"] == gate["bad_signature"] == 0
    refused = clouds["unauthenticated"] + clouds["wrong_version"]
    assert refused >= sent["cloud_datagrams"] * 0.9, clouds
    assert clouds["scans_completed"] > 100
    modes = [e for e in events if e["event"] == "flight_mode"]
    assert "POSCTL" not in {e["mode"] for e in modes}
