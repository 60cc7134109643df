"""A configurable LiDAR (issue 22, part 2): the mission's `sensor:` section and its presets, `--sensor`, the
scan they make with real Open3D rays, where it sits on the body, and what the policy's encoding sees of it."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from flight.mission import MissionError, blind_rows, blind_rows_text, load_mission, parse_mission, with_sensor
from flight.sensors import PRESETS, merged_sensor, parse_sensor_option
from perception.encoding import rows_seen
from perception.frames import quat_wxyz_to_matrix
from perception.level import sensor_to_level_transform
from sitl.lidar import LidarConfig, LidarSimulator, mount_from_mission
from sitl.world import World
from tests.conftest import MISSIONS_DIR

BASE = (MISSIONS_DIR / "curriculum_trt_lines.yaml").read_text()


def mission_with(sensor_yaml: str):
    text = re.sub(r"(?m)^sensor:.*\n", "", BASE)
    return parse_mission(f"{text}\nsensor: {sensor_yaml}\n", source="m.yaml", base_dir=MISSIONS_DIR)


@pytest.mark.parametrize("preset", list(PRESETS))
def test_each_preset_makes_its_scan_pattern(preset):
    sensor = mission_with(f"{{preset: {preset}}}").sensor
    values = PRESETS[preset]
    assert {k: getattr(sensor, k) for k in values} == values
    config = LidarConfig.from_mission(mission_with(f"{{preset: {preset}}}"))
    rows, columns = config.elevations_deg, config.azimuths_deg
    assert len(rows) == values["channels"] and len(columns) == values["columns"]
    assert config.n_rays == values["channels"] * values["columns"]
    assert rows[0] == pytest.approx(values["vertical_min_deg"]) and rows[-1] == pytest.approx(
        values["vertical_max_deg"]
    )
    assert np.allclose(np.diff(rows), np.diff(rows)[0]) and np.allclose(np.diff(columns), 360.0 / values["columns"])
    assert (config.min_range_m, config.max_range_m) == (values["min_range_m"], values["max_range_m"])


def test_the_default_is_the_papers_sensor_ray_for_ray():
    mission = load_mission(MISSIONS_DIR / "five_obstacles.yaml")
    assert LidarConfig.from_mission(mission) == LidarConfig()
    assert np.array_equal(
        LidarConfig.from_mission(mission).ray_directions_sensor(), LidarConfig().ray_directions_sensor()
    )
    assert LidarConfig.from_mission(mission_with("{preset: paper}")) == LidarConfig()
    assert mount_from_mission(mission).quaternion_wxyz == (1.0, 0.0, 0.0, 0.0)


def test_keys_given_override_the_presets():
    sensor = mission_with(
        "{preset: velodyne-vlp16, max_range_m: 20, rate_hz: 20, mount: {rpy_deg: [180, 0, 0]}}"
    ).sensor
    assert (sensor.channels, sensor.columns, sensor.max_range_m, sensor.rate_hz) == (16, 1800, 20.0, 20.0)
    assert sensor.mount.rpy_deg == [180.0, 0.0, 0.0] and sensor.mount.translation_m == [0.0, 0.0, 0.0]


@pytest.mark.parametrize(
    "section, words",
    [
        ("{preset: ouster-os2-32}", "sensor.preset: expected 'paper', 'ouster-os0-32'"),
        ("{min_range_m: 5.0}", "sensor.min_range_m: 5 m is not below max_range_m 4 m"),
        ("{vertical_min_deg: 10, vertical_max_deg: -10}", "sensor.vertical_min_deg: 10 deg is not below"),
        ("{channels: 0}", "sensor.channels: expected a number >= 1"),
        ("{channels: 16.5}", "sensor.channels: expected a whole number"),
        ("{columns: true}", "sensor.columns: expected a whole number, got a boolean"),
        ("{channels: 256, columns: 4096}", "more than the limit of 524,288"),
        ("{vertical_max_deg: 91}", "sensor.vertical_max_deg: expected a number <= 90"),
        ("{max_range_m: .nan}", "sensor.max_range_m: expected a finite number"),
        ("{mount: {rpy_deg: [0, 0]}}", "sensor.mount.rpy_deg: expected 3 numbers"),
        ("{mount: {translation_m: [0, 0, 50]}}", "expected a number <= 10"),
        ("{mount: {rpy: [0, 0, 0]}}", "sensor.mount.rpy: unknown key 'rpy' (did you mean 'rpy_deg'?)"),
        ("{channels: 1}", "sensor.channels: one channel has one elevation"),
    ],
)
def test_a_bad_sensor_is_refused_in_one_line_naming_the_key(section, words):
    with pytest.raises(MissionError) as caught:
        mission_with(section)
    assert words in str(caught.value) and "\n" not in str(caught.value)


def test_the_sensor_option():
    assert parse_sensor_option("ouster-os0-64") == {"preset": "ouster-os0-64"}
    assert parse_sensor_option("livox-mid360, mount_rpy_deg=180:0:0 ,max_range_m=12") == {
        "preset": "livox-mid360",
        "mount": {"rpy_deg": [180.0, 0.0, 0.0]},
        "max_range_m": 12.0,
    }
    assert parse_sensor_option("channels=32,columns=512") == {"channels": 32, "columns": 512}
    for bad, words in [
        ("", "an empty item"),
        ("channels=32,os0", "is not key=value"),
        ("channels=x", "channels='x' is not a number"),
        ("channels=3,channels=4", "given twice"),
        ("mount_rpy_deg=1:a:3", "is not a number"),
        ("x" * 2000, "longer than"),
    ]:
        with pytest.raises(ValueError, match=re.escape(words)):
            parse_sensor_option(bad)
    # a preset replaces the scan and keeps the noise; items alone change only what they name
    noisy = {"range_noise_m": 0.02, "dropout": 0.1, "channels": 8, "columns": 90, "mount": {"rpy_deg": [0, 0, 90]}}
    assert merged_sensor(noisy, {"preset": "velodyne-vlp16"}) == {
        "range_noise_m": 0.02,
        "dropout": 0.1,
        "mount": {"rpy_deg": [0, 0, 90]},
        "preset": "velodyne-vlp16",
    }
    assert merged_sensor(noisy, {"mount": {"translation_m": [0.1, 0, 0]}})["mount"] == {
        "rpy_deg": [0, 0, 90],
        "translation_m": [0.1, 0, 0],
    }
    mission = mission_with("{range_noise_m: 0.01}")
    flown = with_sensor(mission, "ouster-os1-64,rate_hz=20")
    assert (flown.sensor.preset, flown.sensor.rate_hz, flown.sensor.range_noise_m) == ("ouster-os1-64", 20.0, 0.01)
    assert with_sensor(mission, None) is mission
    with pytest.raises(MissionError, match=r"^--sensor: sensor\.channels: expected a number >= 1"):
        with_sensor(mission, "channels=0")


def _ground_ranges(mission) -> np.ndarray:
    """Horizontal distances of the ground points of one scan from a level vehicle 2 m up, where the
    flight's own level-frame transform (perception.level) puts them."""
    lidar = LidarSimulator(World.from_mission(mission), LidarConfig.from_mission(mission), mount_from_mission(mission))
    cloud = lidar.scan(np.array([0.0, 0.0, -2.0]), np.array([1.0, 0.0, 0.0, 0.0]), 0.0)
    a, b = sensor_to_level_transform(
        [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.0, cloud.mount.translation_m, cloud.mount.quaternion_wxyz
    )
    level = cloud.points_sensor.astype(float) @ a.T + b
    ground = level[np.abs(level[:, 2] - 2.0) < 0.05]  # the ground plane is 2 m below the level frame's origin
    return np.hypot(ground[:, 0], ground[:, 1])


def test_the_mount_turns_the_scan_upside_down_sees_the_ground_close():
    upright = mission_with("{preset: livox-mid360}")
    flipped = mission_with("{preset: livox-mid360, mount: {rpy_deg: [180, 0, 0], translation_m: [0.1, 0, 0.05]}}")
    near_up, near_flipped = _ground_ranges(upright), _ground_ranges(flipped)
    # upright, its lowest beam is 7 deg down: the ground from 2 / tan(7 deg) = 16.3 m. Upside down, 52 deg down,
    # from 1.95 m up (mounted 5 cm below the body's origin) and 10 cm ahead of it: nearest behind, at
    # 1.95 / tan(52 deg) - 0.1 = 1.42 m from the vehicle
    assert near_up.min() == pytest.approx(2.0 / math.tan(math.radians(7.0)), rel=0.02)
    assert near_flipped.min() == pytest.approx(1.95 / math.tan(math.radians(52.0)) - 0.1, abs=0.02)
    mount = mount_from_mission(flipped)
    assert np.allclose(quat_wxyz_to_matrix(mount.quaternion_wxyz), np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    assert mount.translation_m == (0.1, 0.0, 0.05)


def _level_elevations(mission) -> np.ndarray:
    config = LidarConfig.from_mission(mission)
    rotation = quat_wxyz_to_matrix(mount_from_mission(mission).quaternion_wxyz)
    d = config.ray_directions_sensor() @ rotation.T
    return np.arcsin(np.clip(-d[:, 2], -1.0, 1.0))


@pytest.mark.parametrize(
    "section, seen",
    [
        ("{preset: paper}", [True] * 5),
        ("{preset: ouster-os0-32}", [True] * 5),
        ("{preset: ouster-os1-64}", [True] * 5),  # +-22.5 deg reaches into the outer rows (+-18..30)
        ("{preset: velodyne-vlp16}", [False, True, True, True, False]),  # +-15 deg: blind above 18, below -18
        ("{preset: livox-mid360}", [False, True, True, True, True]),  # -7 deg and up: blind below -18
        ("{preset: livox-mid360, mount: {rpy_deg: [180, 0, 0]}}", [True, True, True, True, False]),
    ],
)
def test_which_rows_of_the_policys_range_image_a_sensor_reaches(section, seen):
    assert rows_seen(_level_elevations(mission_with(section))).tolist() == seen
    # the flight side's account, from the section alone (no simulator), agrees with the simulator's beams
    edges = [(-30.0, -18.0), (-18.0, -6.0), (-6.0, 6.0), (6.0, 18.0), (18.0, 30.0)]
    blind = [edge for edge, reached in zip(edges, seen, strict=True) if not reached]  # no two are neighbours here
    assert blind_rows(mission_with(section).sensor) == blind


def test_blind_rows_merge_neighbours_and_read_in_words():
    narrow = mission_with("{channels: 4, vertical_min_deg: -3, vertical_max_deg: 3}").sensor  # the middle row only
    assert blind_rows(narrow) == [(-30.0, -6.0), (6.0, 30.0)]
    assert blind_rows_text(blind_rows(narrow)) == "blind from -30 to -6 deg and from +6 to +30 deg"
    assert blind_rows_text([]) == ""
    # pitched 20 deg up, a VLP-16 reaches the top row ahead and the bottom row behind: no row is blind
    assert blind_rows(mission_with("{preset: velodyne-vlp16, mount: {rpy_deg: [0, 20, 0]}}").sensor) == []


@pytest.mark.parametrize(
    "option", [None, "ouster-os0-64,channels=60", "livox-mid360,mount_rpy_deg=180:0:0", "columns=90"]
)
def test_a_written_mission_reads_back_with_its_sensor(option):
    from sitl.harness.generate import mission_to_yaml

    mission = with_sensor(load_mission(MISSIONS_DIR / "five_obstacles.yaml"), option)
    text = mission_to_yaml(mission)
    assert parse_mission(text, base_dir=MISSIONS_DIR).sensor == mission.sensor
    if option is None:  # the shipped files' form, unchanged
        assert "sensor: {rate_hz: 10.0, range_noise_m: 0.0, dropout: 0.0}" in text.splitlines()
