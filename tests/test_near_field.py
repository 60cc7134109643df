"""The near field's memory (perception/near_field.py): what a LiDAR with a minimum range saw before it got too
close, kept in the world frame and given back while it is inside the blind zone; off for the paper's sensor;
and the configuration every caller makes from a mission (flight.mission.brain_config)."""

from __future__ import annotations

import numpy as np
import pytest

from flight.mission import brain_config, load_mission, with_sensor
from perception.cloud import Cloud
from perception.level import preprocess
from perception.near_field import NearFieldConfig, NearFieldMemory, near_field_for
from tests.conftest import MISSIONS_DIR

LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
WALL_N = 2.0  # a wall across north = 2 m


def wall_scan(position_n: float, min_range_m: float, scan_id: int, t_s: float) -> Cloud:
    """A sensor at (position_n, 0, -1) facing a wall at north WALL_N: the points of a patch of it that the
    sensor returns (none nearer than min_range_m), in the sensor frame."""
    e, d = np.meshgrid(np.linspace(-0.2, 0.2, 5), np.linspace(-0.2, 0.2, 5))
    wall = np.column_stack([np.full(e.size, WALL_N), e.ravel(), d.ravel() - 1.0])
    sensor = wall - np.array([position_n, 0.0, -1.0])
    seen = sensor[np.linalg.norm(sensor, axis=1) >= min_range_m]
    return Cloud(seen.astype(np.float32), capture_time_s=t_s, scan_id=scan_id)


def step(memory: NearFieldMemory, position_n: float, scan_id: int, t_s: float, min_range_m: float = 0.5):
    cloud = wall_scan(position_n, min_range_m, scan_id, t_s)
    level = preprocess(cloud, LEVEL, np.zeros(3), t_s)
    points, added = memory.fill(cloud, level, level.points, np.array([position_n, 0.0, -1.0]))
    return level, points, added


def test_a_wall_the_sensor_is_too_close_to_see_is_remembered():
    memory = NearFieldMemory(NearFieldConfig(blind_m=0.5))
    _, points, added = step(memory, 1.2, 0, 10.0)  # 0.8 m away: seen, nothing to add
    assert added == 0 and len(points) > 0
    level, points, added = step(memory, 1.7, 1, 10.3)  # 0.3 m away: the sensor returns nothing of it
    assert len(level.points) == 0 and added > 0
    # what comes back is the wall, where it is: 0.3 m ahead of the vehicle now
    assert np.allclose(points[:, 0], WALL_N - 1.7, atol=0.05) and np.abs(points[:, 1]).max() <= 0.25
    _, points, again = step(memory, 1.7, 1, 10.3)  # the same scan, a later step: the same points
    assert again == added


def test_a_remembered_point_the_sensor_should_see_now_is_forgotten():
    memory = NearFieldMemory(NearFieldConfig(blind_m=0.5))
    step(memory, 1.2, 0, 10.0)
    _, _, added = step(memory, 1.75, 1, 10.1)
    assert added > 0
    # backed off to 0.9 m: the wall is out of the blind zone, and the scan (which shows it) is the truth
    level, points, added = step(memory, 1.1, 2, 10.2)
    assert added == 0 and len(points) == len(level.points)


def test_a_remembered_point_expires():
    memory = NearFieldMemory(NearFieldConfig(blind_m=0.5, max_age_s=2.0))
    step(memory, 1.2, 0, 10.0)
    assert step(memory, 1.7, 1, 11.9)[2] > 0
    assert step(memory, 1.7, 2, 12.1)[2] == 0  # 2.1 s after it was seen


def test_the_memory_is_bounded_to_its_nearest_points():
    memory = NearFieldMemory(NearFieldConfig(blind_m=0.5, max_points=10))
    step(memory, 1.2, 0, 10.0)
    _, _, added = step(memory, 1.7, 1, 10.3)
    assert 0 < added <= 10


def test_off_it_changes_nothing():
    memory = NearFieldMemory(NearFieldConfig())
    step(memory, 1.2, 0, 10.0)
    level, points, added = step(memory, 1.7, 1, 10.3)
    assert added == 0 and points is level.points


@pytest.mark.parametrize(
    "preset, blind",
    [(None, 0.0), ("ouster-os0-64", 0.3), ("ouster-os1-64", 0.5), ("velodyne-vlp16", 0.5), ("livox-mid360", 0.0)],
)
def test_each_sensor_gets_the_memory_its_minimum_range_needs(preset, blind):
    mission = with_sensor(load_mission(MISSIONS_DIR / "five_obstacles.yaml"), preset)
    config = brain_config(mission)
    assert config.near_field.blind_m == pytest.approx(blind)
    assert config.max_speed_mps == mission.vehicle.max_speed_mps


def test_a_bad_config_is_refused():
    for bad in (dict(blind_m=-0.1), dict(max_age_s=float("nan")), dict(max_points=0)):
        with pytest.raises(ValueError, match="NearFieldConfig"):
            NearFieldConfig(**bad)
    assert not near_field_for(0.12, 0.12).on and near_field_for(0.5, 0.12).blind_m == 0.5
