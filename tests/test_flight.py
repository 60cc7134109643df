"""The flight process (flight/main.py) as a real subprocess, against the SITL over UDP loopback, through
real MAVSDK (native asyncio API): it flies a mission to its goal and lands, refuses bad input before
anything arms, does not arm without a cloud, and each watchdog does what docs/DESIGN.md's "Safety
behaviour a pilot expects" says, judged by the SITL's ground truth and the flight log.

The policies are the shipped-architecture stand-ins of tests/policy_standins.py (the shipped files may
change); the mission is curriculum_trt_lines (a 6.7 m line at 1 m/s from a 2 m start, empty world).
A few fast tests of the loop's parts (the fixed-rate ticker, the vehicle clock, the cloud log) come first.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from flight.cloud_wire import encode_scan
from flight.link import VehicleClock
from flight.log.reader import (
    LogReadError,
    read_clouds,
    read_events,
    read_flight_log,
    read_log,
    read_ticks,
)
from flight.log.schemas import TOPICS
from flight.log.writer import FlightLog
from flight.loop import FixedRateTicker
from flight.mission import load_mission
from perception.cloud import Cloud, SensorMount
from policies.brain import BrainConfig, Decision, Observation, load_agent
from policies.observations import ObservationConfig
from policies.reference import Reference
from sitl.truth_log import read_truth
from tests.conftest import BROKEN_DIR, DUALTRACK, MISSIONS_DIR, REPO
from tests.policy_standins import standin_policies
from tests.sitl_support.harness import CLOUD_KEY, MavClient, free_udp_port, start_sitl, write_cloud_key

MISSION = "curriculum_trt_lines"
MISSION_FILE = MISSIONS_DIR / f"{MISSION}.yaml"


# ---------------------------------------------------------------------------------------------------
# Helpers


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("standins")
    standin_policies(folder, ObservationConfig())
    return folder


class FlightProcess:
    """`python -m flight ...` as a subprocess; its output goes to a file (a pipe could fill up). `python` (this
    interpreter unless given) runs it in `cwd` (the repository unless given) with `env` (this process's unless
    given); models None: no --models, the policies it ships with."""

    def __init__(
        self,
        tmp_path: Path,
        mavlink_port: int,
        cloud_port: int,
        models: Path | None,
        *extra: str,
        mission=None,
        python: str | Path = sys.executable,
        cwd: Path = REPO,
        env: dict[str, str] | None = None,
    ):
        self.log_dir = tmp_path / "flight"
        self.out_path = tmp_path / "flight_output.txt"
        self._out = open(self.out_path, "w")  # noqa: SIM115
        cmd = [
            str(python),
            "-m",
            "flight",
            "--mission",
            str(mission or MISSION_FILE),
            "--mavlink",
            f"udpin://127.0.0.1:{mavlink_port}",
            "--cloud",
            f"udpin://127.0.0.1:{cloud_port}",
            "--log",
            str(self.log_dir),
            *(() if models is None else ("--models", str(models))),
            *(() if "--insecure-cloud" in extra else ("--cloud-key-file", write_cloud_key(tmp_path))),
            *extra,
        ]
        self.started = time.monotonic()
        self.proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=self._out, stderr=subprocess.STDOUT, text=True)

    @property
    def output(self) -> str:
        if not self._out.closed:
            self._out.flush()
        return self.out_path.read_text()

    def wait(self, timeout_s: float) -> int:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
            pytest.fail(f"the flight process did not exit within {timeout_s} s:\n{self.output}")
        finally:
            self._out.close()

    def events(self) -> list[dict]:
        """The events so far, read from the flight.mcap being written (up to its last flushed chunk)."""
        path = self.log_dir / "flight.mcap"
        if not path.exists():
            return []
        try:
            return read_events(path)
        except LogReadError:  # created, its magic not written yet
            return []

    def wait_event(self, predicate, timeout_s: float) -> dict:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for e in self.events():
                if predicate(e):
                    return e
            if self.proc.poll() is not None:
                pytest.fail(f"the flight process exited with {self.proc.returncode}:\n{self.output}")
            time.sleep(0.1)
        pytest.fail(f"no such event within {timeout_s} s:\n{self.output}")

    def wait_phase(self, phase: str, timeout_s: float = 30.0) -> dict:
        return self.wait_event(lambda e: e["event"] == "phase" and e["phase"] == phase, timeout_s)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        if not self._out.closed:
            self._out.close()


def sitl_kinds(sitl) -> list[str]:
    return [e.kind for e in sitl.sim.px4.events]


def pilot_client(sitl) -> MavClient:
    """A second MAVLink peer (a pilot's ground station) talking to the SITL's own port."""
    client = MavClient(free_udp_port(), system_id=250)
    client.vehicle = ("127.0.0.1", sitl.sim.mav_link.local_address[1])
    return client


class CloudRelay:
    """A UDP middlebox between the SITL's cloud publisher and the flight process: it forwards every
    datagram, except during an outage (`cut(seconds)`), as a sensor that stops would."""

    def __init__(self, listen_port: int, to_port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        self.sock.bind(("127.0.0.1", listen_port))
        self.sock.settimeout(0.05)
        self.to = ("127.0.0.1", to_port)
        self.cut_until = 0.0
        self.dropped = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def cut(self, seconds: float) -> None:
        self.cut_until = time.monotonic() + seconds

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            if time.monotonic() < self.cut_until:
                self.dropped += 1
                continue
            self.sock.sendto(data, self.to)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


def garbage_datagrams(rng: np.random.Generator) -> list[bytes]:
    """Datagrams the reassembler must refuse as unauthenticated (docs/cloud-stream.md): random bytes, a
    truncated header, a sector with a point flipped (bad MAC), garbage behind this version's magic and version
    byte, and a well-formed scan signed with another key."""
    sectors = encode_scan(Cloud(rng.normal(size=(50, 3)).astype(np.float32), 1.0, scan_id=7), key=CLOUD_KEY)
    forged = encode_scan(Cloud(rng.normal(size=(50, 3)).astype(np.float32), 1e6, scan_id=9), key=bytes(range(1, 33)))
    real = max(sectors, key=len)  # a sector with points (most of the 72 are empty)
    flipped = bytearray(real)
    flipped[80] ^= 0xFF  # in its first point
    return [rng.bytes(int(rng.integers(1, 1400))), real[:40], bytes(flipped), b"DTLC\x03" + rng.bytes(200), forged[0]]


# ---------------------------------------------------------------------------------------------------
# The loop's parts


async def test_ticker_keeps_its_schedule_and_skips_what_an_overrun_missed():
    ticker = FixedRateTicker(0.02)
    ticks = [await ticker.tick()]
    for k in range(1, 12):
        if k == 5:
            time.sleep(0.07)  # an overrun after tick 4: deadlines 5 and 6 (and maybe 7) pass during it
        ticks.append(await ticker.tick())
    t0 = ticks[0].deadline_s
    for t in ticks:
        assert t.deadline_s == pytest.approx(t0 + t.index * 0.02, abs=1e-9)  # computed, never accumulated
        assert 0.0 <= t.lateness_s < 0.02
    for before, t in zip(ticks, ticks[1:], strict=False):  # whatever else this busy machine adds
        assert t.skipped == t.index - before.index - 1  # every passed deadline is counted, none run twice
    assert ticks[5].skipped >= 2  # the forced overrun: one late tick at the latest deadline, no burst
    assert ticker.skipped_total == sum(t.skipped for t in ticks)


def test_round_trip_counts_only_answers_to_its_own_timesync_requests():
    from flight.link import RoundTrip

    trips = RoundTrip(window=3)
    assert math.isnan(trips.estimate_s)
    for k in range(4):
        trips.sent(k * 1_000_000_000)
    assert trips.reply(123, 10**9) is None  # a TIMESYNC we did not ask for (forged, or someone else's)
    assert trips.reply(0, 300_000_000) == pytest.approx(0.3)
    assert trips.reply(0, 400_000_000) is None  # answered already
    assert trips.reply(1_000_000_000, 7_000_000_000) is None  # older than 5 s
    trips.reply(2_000_000_000, 2_100_000_000)
    trips.reply(3_000_000_000, 3_500_000_000)
    assert trips.estimate_s == pytest.approx(0.3) and trips.replies == 3 and trips.ignored == 3


def test_vehicle_clock_takes_the_least_delayed_stamp():
    clock = VehicleClock(window_s=2.0)
    assert math.isnan(clock.now(1.0))
    for k, delay in enumerate([0.030, 0.004, 0.020, 0.012]):
        clock.observe(5.0 + 0.02 * k, 100.0 + 0.02 * k + delay)
    assert clock.now(100.5) == pytest.approx(5.5 - 0.004)
    clock.observe(0.1, 101.0)  # the vehicle rebooted: its clock started again
    assert clock.now(101.2) == pytest.approx(0.3)


def test_the_log_gives_back_exactly_what_the_brain_was_given(tmp_path):
    rng = np.random.default_rng(3)
    points = rng.normal(size=(300, 3)).astype(np.float32)
    points[5] = np.nan
    points[9, 1] = np.inf
    mount = SensorMount((0.1, 0.0, -0.05), (0.9998477, 0.0, 0.0174524, 0.0))
    clouds = [Cloud(points, 12.345678, 41, mount), Cloud(points[:0], 12.445678, 42)]
    log = FlightLog.open(tmp_path, {"test": True})
    observations = []
    for k, cloud in enumerate([clouds[0], clouds[0], clouds[1]]):
        position = np.array([1.0, 2.0, -2.0]) + rng.normal(size=3)
        obs = Observation(12.4 + 0.04 * k, 0.04 * k, position, np.full(3, np.nan), np.eye(4)[0], cloud)
        observations.append(obs)
        decision = Decision(np.array([0.1, 1 / 3, 0.0]), 0.0, "trt", 0.5)
        log.log_tick(obs, decision, {"index": k}, brain="reset+step" if k == 0 else "step")
    log.log_event("marker")  # an event writes out the chunk in progress: a killed process leaves it readable
    alive = read_log(tmp_path)
    assert not alive.complete and alive.problem is not None  # no footer yet: read up to the last chunk
    assert [s.tick for s in read_flight_log(tmp_path)] == [0, 1, 2]
    log.close()
    whole = read_log(tmp_path)
    assert whole.complete and whole.problem is None
    assert set(whole.messages) == {"/tf", "/vehicle/pose", "/lidar/points", "/telemetry", "/loop/timing"} | {
        "/brain/input",
        "/brain/decision",
        "/events",
        "/log",
    }
    assert set(TOPICS) - set(whole.messages) == {"/scene"}  # no mission given, no scene
    assert len(whole.messages["/lidar/points"]) == 2 and "git_revision" in whole.dualtrack
    cut = tmp_path / "cut" / "flight.mcap"  # a file cut short anywhere reads up to its last whole record
    cut.parent.mkdir()
    data = (tmp_path / "flight.mcap").read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    assert read_log(cut).problem is not None
    back = read_clouds(tmp_path)
    assert len(back) == 2  # each cloud once, however many ticks used it
    for a, b in zip(back, clouds, strict=True):
        assert a.points_sensor.dtype == np.float32
        assert a.points_sensor.tobytes() == b.points_sensor.tobytes()  # NaN and inf bit for bit
        assert (a.capture_time_s, a.scan_id, a.mount) == (b.capture_time_s, b.scan_id, b.mount)
    steps = read_flight_log(tmp_path)
    assert [s.reset_before for s in steps] == [True, False, False]
    for step, obs in zip(steps, observations, strict=True):
        o = step.observation
        assert (o.t_s, o.reference_time_s) == (obs.t_s, obs.reference_time_s)
        for field in ("position_ned", "velocity_ned", "quaternion_wxyz"):
            assert np.array_equal(getattr(o, field), getattr(obs, field), equal_nan=True)
        assert o.cloud.points_sensor.tobytes() == obs.cloud.points_sensor.tobytes()
        assert step.velocity_ned.tolist() == [0.1, 1 / 3, 0.0]


# ---------------------------------------------------------------------------------------------------
# Flights


def test_flies_to_the_goal_lands_and_ignores_garbage_on_the_cloud_port(tmp_path, models, cleanup):
    sitl = start_sitl(MISSION, "simple")
    cleanup.append(sitl)
    flight = FlightProcess(tmp_path, sitl.mavlink_port, sitl.cloud_port, models)
    cleanup.append(flight)

    flight.wait_event(lambda e: e["event"] == "cloud_listening", 20.0)
    sent = 0
    stop = threading.Event()

    def spray() -> None:  # garbage from another sender, mixed into the real stream, until the goal
        nonlocal sent
        rng = np.random.default_rng(0)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            while not stop.wait(0.02):
                for d in garbage_datagrams(rng):
                    s.sendto(d, ("127.0.0.1", sitl.cloud_port))
                    sent += 1

    sprayer = threading.Thread(target=spray, daemon=True)
    sprayer.start()
    flight.wait_phase("hold_goal", 45.0)
    stop.set()
    sprayer.join(2)
    rc = flight.wait(40.0)
    assert rc == 0, flight.output

    # Ground truth: at the goal (the hold and the landing keep it within the goal radius), on the ground,
    # disarmed by PX4 after the landing; no failsafe, no crash.
    mission = load_mission(MISSION_FILE)
    px4 = sitl.sim.px4
    position = px4.state.position_ned
    assert np.linalg.norm(position[:2] - mission.goal_ned[:2]) < mission.goal_radius_m
    assert position[2] > -0.05 and px4.landed == px4.landed.ON_GROUND and not px4.armed and not px4.crashed
    kinds = sitl_kinds(sitl)
    assert "failsafe" not in kinds and kinds[-1] == "disarmed" and "landed" in kinds
    assert [e.text for e in px4.events if e.kind == "mode"] == ["OFFBOARD", "AUTO.LAND"]

    # Every garbage datagram was counted as unauthenticated, and nothing else was.
    events = read_events(flight.log_dir)
    final = next(e for e in events if e["event"] == "exit")
    assert final["code"] == 0
    stats = final["cloud_stats"]
    assert sent > 500 and stats["unauthenticated"] == sent and stats["malformed"] == stats["wrong_sender"] == 0
    assert stats["scans_completed"] > 100 and stats["duplicates"] == stats["late"] == 0

    # The loop kept its 25 Hz schedule: deadlines t0 + k x 40 ms, period p50 40 ms.
    ticks = list(read_ticks(flight.log_dir))
    t0 = ticks[0]["timing"]["deadline_s"]
    assert all(abs(t["timing"]["deadline_s"] - t0 - 0.04 * t["timing"]["index"]) < 1e-6 for t in ticks)
    summary = next(e for e in events if e["event"] == "loop_summary")
    assert summary["period_ms_p50"] == pytest.approx(40.0, abs=1.0)
    assert any(e["event"] == "first_setpoint" for e in events)

    # Replay: the logged inputs through a fresh Brain give the same decisions, bit for bit.
    # The climb is Brain.transit steps (with their target logged), tracking Brain.step from a reset.
    steps = read_flight_log(flight.log_dir)
    transit = [s for s in steps if s.transit_target_ned is not None]
    tracking = [s for s in steps if s.transit_target_ned is None]
    assert len(transit) > 10 and {s.acting for s in transit} <= {"transit", "hold"}
    assert [s.tick for s in steps[: len(transit)]] == [s.tick for s in transit]  # the climb comes first
    assert len(tracking) > 100 and tracking[0].reset_before
    np.testing.assert_array_equal(transit[0].transit_target_ned, mission.start_ned)
    assert transit[0].transit_ground_z_ned == pytest.approx(0.0, abs=0.05)  # the ground it took off from
    config = dataclasses.replace(BrainConfig(), max_speed_mps=mission.vehicle.max_speed_mps)
    brain = load_agent("dual", Reference.from_mission(mission), models, config)
    for step in steps:
        if step.reset_before:
            brain.reset()
        if step.transit_target_ned is not None:
            decision = brain.transit(step.observation, step.transit_target_ned, step.transit_ground_z_ned)
        else:
            decision = brain.step(step.observation)
        assert decision.acting == step.acting
        assert np.array_equal(decision.velocity_ned, step.velocity_ned)

    # The MCAP file: closed cleanly, every channel, and what replay needs to rebuild the Brain.
    log = read_log(flight.log_dir)
    assert log.complete and log.problem is None and set(log.messages) == set(TOPICS)
    assert log.dualtrack["mission_yaml"] == MISSION_FILE.read_text(encoding="utf-8")
    for kind in ("trt", "cva"):
        data = (models / f"{kind}.onnx").read_bytes()
        assert log.models[kind]["sha256"] == hashlib.sha256(data).hexdigest()
        assert log.attachments[f"models/{kind}.onnx"] == data


def test_bad_input_exits_2_before_anything_arms(tmp_path, models, cleanup):
    sitl = start_sitl(MISSION, "simple")
    cleanup.append(sitl)
    empty_models = tmp_path / "no_models"
    empty_models.mkdir()
    (tmp_path / "bad.yaml").write_text("mission: x\nstall_ms: 200\n")
    cases = {
        "mission": ([], BROKEN_DIR / "frame_not_ned.yaml", "invalid mission"),
        "models": (["--models", str(empty_models)], None, "invalid policy"),  # the last --models wins
        "config": (["--config", str(tmp_path / "bad.yaml")], None, "stall_ms"),
        "address": (["--mavlink", "tcp://somewhere"], None, "udpin://HOST:PORT"),
    }
    for name, (extra, mission, expected) in cases.items():
        run_dir = tmp_path / name
        run_dir.mkdir()
        flight = FlightProcess(run_dir, sitl.mavlink_port, sitl.cloud_port, models, *extra, mission=mission)
        cleanup.append(flight)
        assert flight.wait(30.0) == 2, flight.output
        assert expected in flight.output
        assert not flight.log_dir.exists()  # nothing was started, not even the log
    assert "armed" not in sitl_kinds(sitl) and not sitl.sim.px4.armed


def test_no_cloud_no_arming(tmp_path, models, cleanup):
    sitl = start_sitl(MISSION, "simple")  # its cloud goes to sitl.cloud_port; the flight listens elsewhere
    cleanup.append(sitl)
    config = tmp_path / "flight.yaml"
    config.write_text("cloud_timeout_s: 1.5\n")
    flight = FlightProcess(tmp_path, sitl.mavlink_port, free_udp_port(), models, "--config", str(config))
    cleanup.append(flight)
    assert flight.wait(30.0) == 1, flight.output
    assert "no cloud: not arming" in flight.output
    assert "armed" not in sitl_kinds(sitl)


def test_a_start_too_far_from_the_vehicle_is_refused_before_arming(tmp_path, models, cleanup):
    """The SITL spawns the vehicle on the ground 2 m below the mission's start: with at most 1.5 m allowed
    between the two, the flight process refuses to arm (exit 2) and says why; nothing is armed."""
    sitl = start_sitl(MISSION, "simple")
    cleanup.append(sitl)
    flight = FlightProcess(tmp_path, sitl.mavlink_port, sitl.cloud_port, models, "--max-start-distance", "1.5")
    cleanup.append(flight)
    assert flight.wait(40.0) == 2, flight.output
    assert "is 2.0 m from the vehicle" in flight.output and "max_start_distance_m = 1.5 m: not arming" in flight.output
    assert "armed" not in sitl_kinds(sitl)


def test_link_loss_ends_the_flight_within_seconds(tmp_path, models, cleanup):
    mavlink_port, cloud_port = free_udp_port(), free_udp_port()
    sitl = subprocess.Popen(
        [
            str(DUALTRACK),
            "sitl",
            str(MISSION_FILE),
            "--fdm",
            "simple",
            "--mavlink",
            f"udpout://127.0.0.1:{mavlink_port}",
            "--cloud",
            f"udpout://127.0.0.1:{cloud_port}",
            "--cloud-key-file",
            write_cloud_key(tmp_path),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        flight = FlightProcess(tmp_path, mavlink_port, cloud_port, models)
        cleanup.append(flight)
        flight.wait_phase("track", 40.0)
        time.sleep(1.0)
        sitl.kill()  # the vehicle is gone mid-flight: no heartbeat, no telemetry, no cloud
        killed = time.monotonic()
        rc = flight.wait(15.0)
        took = time.monotonic() - killed
    finally:
        if sitl.poll() is None:
            sitl.kill()
        sitl.wait(5)
    assert rc == 1, flight.output
    assert took < 6.0, f"took {took:.1f} s"
    assert "link to the vehicle lost" in flight.output
    checks = [e.get("check") for e in read_events(flight.log_dir) if e["event"] == "watchdog"]
    assert "telemetry_stale" in checks and "cloud_stale" in checks  # it braked before it gave up


def test_a_stalled_loop_hands_the_vehicle_to_px4s_offboard_failsafe(tmp_path, models, cleanup):
    """The event loop blocks for 1 s (the hidden --debug-stall-at hook). Without the watchdog, MAVSDK would
    go on re-sending the last setpoint at 20 Hz and PX4 would never notice; with it, the stream stops
    200 ms into the stall, and PX4's offboard-loss failsafe (COM_OBL_RC_ACT = 0: position hold) takes
    over COM_OF_LOSS_T (1 s) later. The flight process then exits 1 without commanding anything."""
    sitl = start_sitl(MISSION, "simple")
    cleanup.append(sitl)
    flight = FlightProcess(tmp_path, sitl.mavlink_port, sitl.cloud_port, models, "--debug-stall-at", "1.0")
    cleanup.append(flight)
    rc = flight.wait(60.0)
    assert rc == 1, flight.output
    assert "offboard-loss failsafe took over (POSCTL)" in flight.output

    px4 = sitl.sim.px4
    failsafes = [e for e in px4.events if e.kind == "failsafe"]
    assert len(failsafes) == 1 and "offboard signal lost" in failsafes[0].text
    modes = [e.text for e in px4.events if e.kind == "mode"]
    assert modes == ["OFFBOARD", "POSCTL (offboard lost)"]  # not fought for: no OFFBOARD again
    assert px4.armed and not px4.crashed and px4.landed != px4.landed.ON_GROUND  # holding in the air

    events = read_events(flight.log_dir)
    trip = next(e for e in events if e["event"] == "watchdog" and e["check"] == "stall")
    cut = next(e for e in events if e["event"] == "setpoint_stream_cut")
    assert trip["stream_cut"] and 200.0 <= trip["age_ms"] < 300.0  # > 200 ms, logged to 0.1 ms
    # On a machine starved by other jobs the loop can stall by itself before the hook does: the watchdog
    # must then hand over the same way; the hook's timing is checked when it was the stall.
    stall = next((e for e in events if e["event"] == "debug_stall"), None)
    if stall is not None:
        assert 0.1 < cut["t_s"] - stall["t_s"] < 0.3  # cut during the stall, 200 ms after the last tick
    px4_said = next(e for e in events if e["event"] == "statustext" and "offboard signal lost" in e["text"])
    assert px4_said["t_s"] - cut["t_s"] > 0.9  # the failsafe came COM_OF_LOSS_T after the cut: nothing was sent


def test_the_pilot_takes_over_and_is_not_fought(tmp_path, models, cleanup):
    sitl = start_sitl(MISSION, "simple")
    cleanup.append(sitl)
    flight = FlightProcess(tmp_path, sitl.mavlink_port, sitl.cloud_port, models)
    cleanup.append(flight)
    flight.wait_phase("track", 40.0)
    time.sleep(1.0)
    pilot = pilot_client(sitl)
    cleanup.append(pilot)
    main, sub = sitl.sim.px4.mode.LOITER.value
    ack, _ = pilot.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)
    assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
    switched = time.monotonic()
    rc = flight.wait(15.0)
    assert rc == 1, flight.output
    assert time.monotonic() - switched < 4.0  # heartbeats come at 1 Hz
    assert "left OFFBOARD for HOLD" in flight.output
    time.sleep(1.5)  # MAVSDK would have been re-sending setpoints meanwhile, had the stream not been cut
    px4 = sitl.sim.px4
    assert [e.text for e in px4.events if e.kind == "mode"] == ["OFFBOARD", "AUTO.LOITER"]
    assert px4.mode.label == "AUTO.LOITER" and px4.armed and not px4.crashed  # the pilot's, still flying


def test_stale_cloud_and_stale_telemetry_brake_then_the_flight_goes_on(tmp_path, models, cleanup):
    """A 1.5 s cloud outage (through a relay), then a 1.2 s gap in LOCAL_POSITION_NED (a ground station
    turns the stream off): each time the vehicle is commanded zero velocity and brakes to a hover, then
    the flight resumes and reaches the goal."""
    sitl = start_sitl(MISSION, "simple", log_dir=str(tmp_path / "truth"))
    cleanup.append(sitl)
    flight_cloud_port = free_udp_port()
    relay = CloudRelay(sitl.cloud_port, flight_cloud_port)
    cleanup.append(relay)
    flight = FlightProcess(tmp_path, sitl.mavlink_port, flight_cloud_port, models)
    cleanup.append(flight)
    flight.wait_phase("track", 40.0)
    time.sleep(1.0)
    relay.cut(1.5)
    time.sleep(1.5 + 1.5)  # the outage, then time to get going again
    pilot = pilot_client(sitl)
    cleanup.append(pilot)
    msg_id = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    ack, _ = pilot.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1)
    assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
    time.sleep(1.2)
    ack, _ = pilot.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 0)  # back to its default rate
    assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
    rc = flight.wait(60.0)
    assert rc == 0, flight.output
    sitl.stop()

    truth = read_truth(tmp_path / "truth")
    speed = np.linalg.norm(truth.velocity_ned, axis=1)

    def speed_at(t_s: float) -> float:
        return float(speed[np.searchsorted(truth.t_s, t_s)])

    ticks = [t for t in read_ticks(flight.log_dir) if t["phase"] == "track"]
    cloud_hold = [t for t in ticks if t["decision"] and t["decision"]["reason"].startswith("stale cloud")]
    telemetry_hold = [t for t in ticks if t["command"].get("why") == "telemetry stale"]
    for held, duration_s in ((cloud_hold, 1.5 - 0.3), (telemetry_hold, 1.2 - 0.5)):
        assert held and all(t["command"]["ned"] == [0.0, 0.0, 0.0] for t in held)  # zero is what was sent
        times = [t["obs"]["t_s"] for t in held]  # the vehicle's clock: the SITL's
        assert max(times) - min(times) > duration_s - 0.3
        assert speed_at(min(times)) > 0.5  # it was flying when the input went stale ...
        assert speed_at(max(times)) < 0.25  # ... and hovering by the end of the outage
    checks = [e.get("check") for e in read_events(flight.log_dir) if e["event"] == "watchdog"]
    assert checks == ["cloud_stale", "cloud_fresh", "telemetry_stale", "telemetry_fresh"]
    assert not truth.crashed and not any(e["kind"] == "failsafe" for e in truth.events)


def test_sigint_holds_and_lands(tmp_path, models, cleanup):
    sitl = start_sitl(MISSION, "simple")
    cleanup.append(sitl)
    flight = FlightProcess(tmp_path, sitl.mavlink_port, sitl.cloud_port, models)
    cleanup.append(flight)
    flight.wait_phase("track", 40.0)
    time.sleep(1.0)
    flight.proc.send_signal(signal.SIGINT)
    rc = flight.wait(40.0)
    assert rc == 1, flight.output
    assert "SIGINT received: holding and landing" in flight.output and "landed and disarmed" in flight.output
    px4 = sitl.sim.px4
    assert [e.text for e in px4.events if e.kind == "mode"] == ["OFFBOARD", "AUTO.LOITER", "AUTO.LAND"]
    assert px4.landed == px4.landed.ON_GROUND and not px4.armed and not px4.crashed


def test_the_log_follows_the_vehicle_stamps_clouds_at_capture_and_shows_events_in_foxgloves_log(tmp_path):
    """Foxglove's view of a log: ned -> base_link every tick, base_link -> lidar with the mount, each cloud
    stamped at its capture (0.1 s before the tick here), events on /log with their levels, the clocks."""
    log = FlightLog.open(tmp_path, {"test": True})
    mount = SensorMount((0.1, 0.0, -0.05), (1.0, 0.0, 0.0, 0.0))
    cloud = Cloud(np.ones((4, 3), np.float32), capture_time_s=99.9, scan_id=3, mount=mount)
    for k in range(5):
        obs = Observation(100.0 + 0.04 * k, 0.04 * k, np.array([k, 0.0, -2.0]), np.zeros(3), np.eye(4)[0], cloud)
        px4 = {"position": obs.t_s - 0.03, "attitude": obs.t_s - 0.01}  # measured 30 ms before the tick
        log.log_tick(obs, Decision(np.zeros(3), 0.0, "trt", 0.5), {"index": k}, brain="step", px4_time_s=px4)
    log.note_clocks({"unix_minus_monotonic_s": 1000.0, "vehicle_boot_minus_monotonic_timesync_s": -5.0})
    log.log_event("watchdog", check="stall", age_ms=250.0)
    log.log_event("message", text="armed")
    log.close()
    whole = read_log(tmp_path)
    tf = [t for m in whole.topic("/tf") for t in m["transforms"]]
    body = [t for t in tf if t["child_frame_id"] == "base_link"]
    assert len(body) == 5 and [t["translation"]["x"] for t in body] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert [t["translation"] for t in tf if t["child_frame_id"] == "lidar"] == [{"x": 0.1, "y": 0.0, "z": -0.05}]
    (points,) = whole.topic("/lidar/points")
    first_tick = whole.messages["/telemetry"][0]
    stamp_ns = points["timestamp"]["sec"] * 10**9 + points["timestamp"]["nsec"]
    assert points["frame_id"] == "lidar" and abs((first_tick.log_time_ns - stamp_ns) * 1e-9 - 0.1) < 1e-6
    lines = whole.topic("/log")
    assert [(x["level"], x["message"]) for x in lines] == [
        (3, 'watchdog: {"check":"stall","age_ms":250.0}'),
        (2, "message: armed"),
    ]
    offset = float(whole.metadata["clocks"]["unix_minus_vehicle_boot_s"])
    assert abs(offset - (first_tick.log_time_ns * 1e-9 - 100.0)) < 1.0
    assert float(whole.metadata["clocks"]["unix_minus_vehicle_boot_timesync_s"]) == 1005.0
    # the pose and the vehicle's transform at PX4's measurement, 30 ms before the tick
    for pose, tick, t in zip(whole.messages["/vehicle/pose"], whole.messages["/telemetry"], body, strict=True):
        stamp = pose.data["timestamp"]["sec"] * 10**9 + pose.data["timestamp"]["nsec"]
        assert abs((tick.log_time_ns - stamp) * 1e-9 - 0.03) < 1e-6 and t["timestamp"] == pose.data["timestamp"]
