"""Partial scans (issue 16): a lost cloud datagram costs its sector, not the scan.

The decision core keeps what it last saw in each sector (perception.sectors) and fills the missing ones
with it, moved to where the vehicle is now; a sector with nothing fresh enough is unknown, and the brake
guard brakes towards it. Over MAVLink, five_obstacles at 20 % cloud datagram loss reaches its goal, and
its log replays exactly (the coverage of every scan is logged).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from flight.cloud_wire import Reassembler, encode_scan
from flight.mission import load_mission
from perception.cloud import Cloud, Coverage
from perception.level import LevelCloud, sensor_to_level_transform
from perception.sectors import SectorConfig, SectorMemory
from policies.brain import Observation, load_agent
from policies.reference import Reference
from tests.conftest import DUALTRACK, MISSIONS_DIR, REPO
from tests.sitl_support.harness import CLOUD_KEY as KEY

LEVEL = np.array([1.0, 0.0, 0.0, 0.0])  # body = NED, sensor = body


def level_cloud(points: np.ndarray) -> LevelCloud:
    """points as the level cloud of a level vehicle at rest with a centred sensor (the level frame is then
    the sensor's), with the transform preprocess would have used."""
    transform = sensor_to_level_transform(LEVEL, np.zeros(3), 0.0, np.zeros(3), LEVEL)
    return LevelCloud(points, len(points), 0, len(points), 0.0, transform)


def wall(x_m: float, spread_m: float = 0.6) -> np.ndarray:
    """A wall of points x_m ahead (north), across +-spread_m east and +-0.3 m up and down: sensor frame."""
    ys, zs = np.meshgrid(np.arange(-spread_m, spread_m + 1e-9, 0.05), np.arange(-0.3, 0.31, 0.1))
    return np.column_stack([np.full(ys.size, x_m), ys.ravel(), zs.ravel()]).astype(np.float32)


def sectors_of_wall(n: int, points: np.ndarray) -> tuple[int, ...]:
    from flight.cloud_wire import sector_of

    return tuple(sorted(set(sector_of(points, n).tolist())))


def test_a_missing_sector_is_filled_with_what_was_seen_there_moved_to_where_the_vehicle_is_now():
    memory = SectorMemory()
    points = wall(2.0)
    whole = Cloud(points, 10.0, 1, coverage=Coverage(72, ()))
    filled = memory.fill(whole, level_cloud(points), np.zeros(3))
    assert filled.points is points and filled.remembered == 0 and filled.unknown == ()
    # The next scan lost the wall's sectors; the vehicle flew 0.5 m north meanwhile.
    lost = sectors_of_wall(72, points)
    empty = np.zeros((0, 3), dtype=np.float32)
    partial = Cloud(empty, 10.1, 2, coverage=Coverage(72, lost))
    filled = memory.fill(partial, level_cloud(empty), np.array([0.5, 0.0, -0.0]))
    assert filled.remembered == len(lost) and filled.unknown == ()
    assert filled.points.dtype == np.float32  # the level cloud's own dtype
    np.testing.assert_allclose(np.sort(filled.points[:, 0]), np.full(len(points), 1.5), atol=1e-6)
    assert filled.unknown_points.shape == (0, 3)


def test_a_sector_not_seen_for_longer_than_the_bound_is_unknown_and_walled_for_the_guard():
    config = SectorConfig()
    memory = SectorMemory(config)
    points = wall(2.0)
    memory.fill(Cloud(points, 10.0, 1, coverage=Coverage(72, ())), level_cloud(points), np.zeros(3))
    lost = sectors_of_wall(72, points)
    empty = np.zeros((0, 3), dtype=np.float32)
    late = 10.0 + config.max_age_s + 0.05
    filled = memory.fill(Cloud(empty, late, 2, coverage=Coverage(72, lost)), level_cloud(empty), np.zeros(3))
    assert filled.remembered == 0 and filled.unknown == lost
    assert filled.points.shape == (0, 3)  # nothing remembered is used
    ranges = np.linalg.norm(filled.unknown_points, axis=1)
    np.testing.assert_allclose(ranges, config.unknown_range_m)
    azimuth = np.arctan2(filled.unknown_points[:, 1], filled.unknown_points[:, 0])
    width = 2 * math.pi / 72
    low, high = -math.pi + width * lost[0], -math.pi + width * (lost[-1] + 1)
    assert np.all((azimuth >= low - 1e-9) & (azimuth <= high + 1e-9))
    # A sector that arrived again is known again.
    again = memory.fill(Cloud(points, late + 0.1, 3, coverage=Coverage(72, ())), level_cloud(points), np.zeros(3))
    assert again.unknown == () and again.unknown_points.shape == (0, 3)


def test_the_stream_and_the_memory_agree_on_sectors():
    """What the wire drops is exactly what the memory fills: a scan through encode_scan and a Reassembler
    with the wall's datagrams removed."""
    points = wall(2.0)
    n = 72
    datagrams = encode_scan(Cloud(points, 1.0, 5), sectors=n, key=KEY)
    lost = set(sectors_of_wall(n, points))
    from flight.cloud_wire import decode_datagram

    kept = [d for d in datagrams if decode_datagram(d, KEY).sector_index not in lost]
    reassembler = Reassembler(KEY)
    clouds = [c for d in kept for c in reassembler.feed(d, 0.0)] + reassembler.expire(1.0)
    assert len(clouds) == 1 and set(clouds[0].coverage.missing) == lost and len(clouds[0].points_sensor) == 0


def test_the_guard_brakes_towards_an_unknown_sector_and_not_away_from_it():
    mission = load_mission(MISSIONS_DIR / "curriculum_trt_lines.yaml")
    brain = load_agent("dual", Reference.from_mission(mission))
    points = wall(3.5, spread_m=0.2)  # a few points far ahead: the sectors north exist in the stream
    lost = sectors_of_wall(72, points)
    empty = np.zeros((0, 3), dtype=np.float32)
    speeds = {}
    for label, coverage, target in (
        ("known", Coverage(72, ()), [3.0, 0.0, -2.0]),
        ("unknown ahead", Coverage(72, lost), [3.0, 0.0, -2.0]),
        ("unknown behind", Coverage(72, lost), [-3.0, 0.0, -2.0]),
    ):
        brain.reset()
        velocity = np.array([1.0, 0.0, 0.0]) if target[0] > 0 else np.array([-1.0, 0.0, 0.0])
        command = velocity
        for k in range(15):  # the same scan id: nothing is stored after the first; 1 s late: unknown
            cloud = Cloud(empty, 10.0 + 0.04 * k, 7, coverage=coverage)
            obs = Observation(10.02 + 0.04 * k, math.nan, np.array([0.0, 0.0, -2.0]), velocity, LEVEL, cloud)
            decision = brain.transit(obs, np.array(target))
            command = decision.velocity_ned
        speeds[label] = (float(np.dot(command, velocity)), decision.sectors_unknown)
    assert speeds["known"][0] == pytest.approx(1.0) and speeds["known"][1] == 0
    assert speeds["unknown ahead"][1] == len(lost)
    assert speeds["unknown ahead"][0] < 0.7  # braked towards what it cannot see
    assert speeds["unknown behind"][0] == pytest.approx(1.0)  # flying away from it is left alone


def test_five_obstacles_at_20_percent_cloud_loss_reaches_its_goal_and_replays(tmp_path):
    out = tmp_path / "run"
    cmd = [str(DUALTRACK)] if DUALTRACK.exists() else [sys.executable, "-m", "flight.cli.main"]
    result = subprocess.run(
        [*cmd, "fly", str(MISSIONS_DIR / "five_obstacles.yaml"), "--cloud-loss", "0.2", "--out", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert metrics["success"] is True and metrics["collided"] is False
    summary = next(line for line in (out / "flight_output.txt").read_text().splitlines() if "cloud stream:" in line)
    assert "sectors missing" in summary and " 0 with" not in summary  # the loss was there, and reported
    from flight.log.reader import read_events

    # The sector memory's path (scans with coverage) compiled nothing in flight either.
    assert not [e for e in read_events(out / "flight.mcap") if e["event"] == "compiled_in_flight"]
    replay = subprocess.run([*cmd, "replay", str(out / "flight.mcap")], cwd=REPO, capture_output=True, text=True)
    assert replay.returncode == 0 and "every step agrees" in replay.stdout, replay.stdout + replay.stderr
