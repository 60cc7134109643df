"""The mission loader: every shipped mission loads, and every kind of bad input gets its own clear
error naming the file, the field and the line, and exit status 2 from the command line."""

from __future__ import annotations

import subprocess

import numpy as np
import open3d as o3d
import pytest

from flight.cli.main import main
from flight.mission import Box, Cylinder, Hoop, Mesh, MissionError, Sphere, load_mission, parse_mission
from sitl.harness.paper_worlds import PAPER_SCENARIOS
from sitl.world import World
from tests.conftest import BROKEN_DIR, DUALTRACK, SHIPPED_MISSIONS, mission_text


@pytest.mark.parametrize("path", SHIPPED_MISSIONS, ids=lambda p: p.stem)
def test_every_shipped_mission_loads(path):
    mission = load_mission(path)
    assert mission.name == path.stem
    assert mission.frame == "NED"
    assert len(mission.reference.points) >= 2
    assert mission.start_ned[2] < 0.0  # above the ground


def test_the_paper_scenarios_and_curriculum_are_shipped():
    names = {p.stem for p in SHIPPED_MISSIONS}
    assert set(PAPER_SCENARIOS) <= names
    assert {"curriculum_cva_cylinders_010", "curriculum_cva_cylinders_025", "curriculum_cva_cuboids"} <= names


def test_design_example_loads_every_obstacle_kind(write_mission, tmp_path):
    box = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0)
    (tmp_path / "worlds").mkdir()
    assert o3d.io.write_triangle_mesh(str(tmp_path / "worlds" / "racks.obj"), box)
    path = write_mission(
        """
        name: five_obstacles
        description: Straight line through the paper's five-obstacle world
        frame: NED
        start: [0.0, 0.0, -2.0]
        reference:
          kind: polyline
          points: [[0, 0, -2], [15, 0, -2]]
          speed_mps: 1.0
        goal_radius_m: 0.3
        timeout_s: 120
        obstacles:
          - {kind: box, center: [6, 1, -2.5], size: [1.5, 1.6, 5.0], yaw_rad: 0.3}
          - {kind: cylinder, center: [9, -1, -2.5], radius_m: 0.66, height_m: 5.0}
          - {kind: sphere, center: [12, 0, -2.0], radius_m: 0.5}
          - {kind: hoop, center: [14, 0, -2.0], radius_m: 0.8, tube_m: 0.08, yaw_rad: 0.0}
          - {kind: mesh, file: worlds/racks.obj, center: [0, 0, 0], yaw_rad: 0.0}
          - {kind: box, center: [4, 0, -2], size: [0.8, 0.8, 2.5], velocity_mps: [-0.1, 0, 0]}
        vehicle: {max_speed_mps: 1.5, max_accel_mps2: 2.0}
        sensor: {rate_hz: 10, range_noise_m: 0.0, dropout: 0.0}
        """
    )
    m = load_mission(path)
    kinds = [type(o) for o in m.obstacles]
    assert kinds == [Box, Cylinder, Sphere, Hoop, Mesh, Box]
    assert not m.obstacles[0].moving and m.obstacles[5].moving
    np.testing.assert_allclose(m.obstacles[5].velocity_ned, [-0.1, 0.0, 0.0])
    assert m.mesh_path(m.obstacles[4]) == tmp_path / "worlds" / "racks.obj"
    assert m.vehicle.max_speed_mps == 1.5 and m.sensor.rate_hz == 10
    np.testing.assert_allclose(m.goal_ned, [15, 0, -2])


def test_optional_sections_default_to_the_paper_values(write_mission):
    m = load_mission(write_mission(mission_text()))
    assert (m.vehicle.max_speed_mps, m.vehicle.max_accel_mps2) == (1.5, 2.0)
    assert (m.sensor.rate_hz, m.sensor.range_noise_m, m.sensor.dropout) == (10.0, 0.0, 0.0)
    assert m.obstacles == [] and m.description == ""


@pytest.mark.parametrize("suffix", [".obj", ".stl", ".ply"])
def test_mesh_files_of_each_format_load_and_place(write_mission, tmp_path, suffix):
    box = o3d.geometry.TriangleMesh.create_box(2.0, 2.0, 2.0)
    box.translate([-1.0, -1.0, -1.0])
    box.compute_triangle_normals()
    assert o3d.io.write_triangle_mesh(str(tmp_path / f"cube{suffix}"), box)
    path = write_mission(mission_text(f"[{{kind: mesh, file: cube{suffix}, center: [5, 3, -2]}}]"))
    world = World.from_mission(load_mission(path))
    # 2 m cube centred at (5, 3, -2): the point (5, 0, -2) is 2 m from its face y = 2.
    assert world.clearance(np.array([5.0, 0.0, -2.0])) == pytest.approx(2.0, abs=1e-5)
    assert world.clearance(np.array([5.0, 3.0, -2.0])) == pytest.approx(-1.0, abs=1e-5)


def test_mesh_in_enu_is_converted_to_ned(write_mission, tmp_path):
    # A 1 x 2 x 3 box (ENU: 1 m east, 2 m north, 3 m up) standing on the ground at the origin.
    box = o3d.geometry.TriangleMesh.create_box(1.0, 2.0, 3.0)
    assert o3d.io.write_triangle_mesh(str(tmp_path / "enu.obj"), box)
    path = write_mission(mission_text("[{kind: mesh, file: enu.obj, center: [0, 0, 0], file_frame: ENU}]"))
    world = World.from_mission(load_mission(path))
    lo, hi = world.bounds()
    np.testing.assert_allclose(lo, [0.0, 0.0, -3.0], atol=1e-9)  # north, east, down
    np.testing.assert_allclose(hi, [2.0, 1.0, 0.0], atol=1e-9)
    # The mirrored mesh keeps its normals outward: the inside test still works.
    assert world.clearance(np.array([1.0, 0.5, -1.5])) == pytest.approx(-0.5, abs=1e-5)
    assert world.clearance(np.array([3.0, 0.5, -1.5])) == pytest.approx(1.0, abs=1e-5)


# One file per kind of bad input: (file, field, line, words of the message).
BROKEN = [
    ("yaml_syntax.yaml", "", 7, "YAML syntax error"),
    ("unknown_key.yaml", "reference.speed", 7, "unknown key 'speed' (did you mean 'speed_mps'?)"),
    ("wrong_type.yaml", "timeout_s", 9, "expected a number, got a string 'one minute'"),
    ("nan_number.yaml", "start[1]", 3, "expected a finite number, got nan"),
    ("infinite_number.yaml", "goal_radius_m", 8, "expected a finite number, got inf"),
    ("negative_size.yaml", "obstacles[0].size[1]", 11, "expected a number > 0, got -1.0"),
    ("zero_size.yaml", "obstacles[0].radius_m", 11, "expected a number > 0, got 0"),
    ("one_point.yaml", "reference.points", 6, "expected at least 2 reference points, got 1"),
    ("duplicate_points.yaml", "reference.points", 6, "points 1 and 2 are the same point"),
    ("frame_not_ned.yaml", "frame", 2, "expected 'NED', got 'ENU'"),
    ("mesh_missing.yaml", "obstacles[0].file", 11, "no_such_mesh.obj' does not exist"),
    ("mesh_unreadable.yaml", "obstacles[0].file", 11, "garbage.stl' is not a readable .obj/.stl/.ply triangle mesh"),
    ("missing_field.yaml", "name", 1, "required but missing"),
    ("unknown_obstacle_kind.yaml", "obstacles[0]", 11, "unknown obstacle kind 'pyramid'"),
    ("duplicate_key.yaml", "", 10, "duplicate key 'timeout_s' (first at line 9)"),
    ("start_below_ground.yaml", "start", 3, "z = 2.0 is on or below the ground"),
    ("faster_than_vehicle.yaml", "reference.speed_mps", 7, "faster than vehicle.max_speed_mps"),
    ("empty.yaml", "", None, "the mission file is empty"),
    ("not_a_mapping.yaml", "", 1, "must be a YAML mapping"),
]


@pytest.mark.parametrize(("name", "field", "line", "words"), BROKEN, ids=[b[0] for b in BROKEN])
def test_broken_file_gets_its_own_error(name, field, line, words):
    path = BROKEN_DIR / name
    with pytest.raises(MissionError) as info:
        load_mission(path)
    first = info.value.problems[0]
    assert first.field == field
    assert first.line == line
    assert words in first.message
    text = str(info.value).splitlines()[0]
    assert text.startswith(str(path) + (f":{line}" if line else ":"))
    assert (f" {field}: " in text) if field else True


def test_broken_files_have_distinct_messages():
    messages = set()
    for name, *_ in BROKEN:
        with pytest.raises(MissionError) as info:
            load_mission(BROKEN_DIR / name)
        messages.add(info.value.problems[0].message)
    assert len(messages) == len(BROKEN)


@pytest.mark.parametrize(("name", "field", "line", "words"), BROKEN, ids=[b[0] for b in BROKEN])
def test_cli_exits_2_on_each_broken_file(name, field, line, words, capsys, tmp_path):
    path = BROKEN_DIR / name
    out = tmp_path / "never.png"
    assert main(["show", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and words in err
    assert not out.exists()  # nothing was started


def test_missing_mission_file_exits_2(capsys, tmp_path):
    assert main(["check", str(tmp_path / "nope.yaml")]) == 2
    assert "no such mission file" in capsys.readouterr().err


def test_console_script_exit_status():
    good = subprocess.run([str(DUALTRACK), "check", str(SHIPPED_MISSIONS[0])], capture_output=True, text=True)
    assert good.returncode == 0, good.stderr
    bad = subprocess.run([str(DUALTRACK), "check", str(BROKEN_DIR / "nan_number.yaml")], capture_output=True, text=True)
    assert bad.returncode == 2
    assert "start[1]: expected a finite number, got nan" in bad.stderr
    usage = subprocess.run([str(DUALTRACK), "show"], capture_output=True, text=True)
    assert usage.returncode == 2 and "usage" in usage.stderr


@pytest.mark.parametrize(
    ("snippet", "words"),
    [
        ("[{kind: hoop, center: [5, 0, -2], radius_m: 0.5, tube_m: 0.6}]", "must be smaller than radius_m"),
        ("[{kind: box, center: [5, 0, -2], size: [1, 1]}]", "expected 3 numbers [x, y, z], got 2"),
        ("[{kind: box, center: [5, 0, -2], size: [1, 1, true]}]", "expected a number, got a boolean True"),
        ("[{kind: sphere, center: [5, 0, -2], radius_m: 1, yaw_rad: 0.1}]", "unknown key 'yaw_rad'"),
        ("[{kind: mesh, file: thing.dae, center: [5, 0, -2]}]", "a mesh file must be one of .obj, .stl, .ply"),
        ("[{center: [5, 0, -2], radius_m: 1}]", "an obstacle needs a 'kind'"),
    ],
)
def test_obstacle_errors(snippet, words):
    with pytest.raises(MissionError) as info:
        parse_mission(mission_text(snippet), source="inline.yaml")
    assert words in str(info.value)
    assert str(info.value).startswith("inline.yaml:7: obstacles[0]")


def test_reference_below_ground_and_goal_at_start_are_refused():
    with pytest.raises(MissionError, match=r"reference.points\[1\]\[2\]: z = 2.0 is on or below the ground"):
        parse_mission(mission_text(points="[[0, 0, -2], [10, 0, 2]]"))
    with pytest.raises(MissionError, match="already within goal_radius_m"):
        parse_mission(mission_text(points="[[5, 0, -2], [0, 0, -2.1]]"))


def test_sensor_and_vehicle_sections_are_validated():
    with pytest.raises(MissionError, match=r"sensor.dropout: expected a number < 1"):
        parse_mission(mission_text(extra="sensor: {dropout: 1.0}\n"))
    with pytest.raises(MissionError, match=r"vehicle.max_accel_mps2: expected a number > 0"):
        parse_mission(mission_text(extra="vehicle: {max_accel_mps2: -2}\n"))
    with pytest.raises(MissionError, match=r"name: expected letters, digits"):
        parse_mission(mission_text().replace("name: test", "name: my mission"))
