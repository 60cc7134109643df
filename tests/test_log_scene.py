"""The flight log's /scene (flight/log/scene.py) draws a mesh obstacle where the simulator's world puts it: both
take its triangles from flight.mission.placed_mesh. The flight-only install has no Open3D: there a mission
with meshes still loads (flight.mission.check_mesh_file makes the checks it can without reading the
triangles), and the log's scene writes each mesh's entity without triangles, saying why.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from flight.log.scene import NOT_DRAWN, mission_scene
from flight.mission import load_mission, placed_mesh
from tests.conftest import MISSIONS_DIR, REPO

WAREHOUSE = MISSIONS_DIR / "warehouse.yaml"  # six ENU meshes, cylinders and boxes


def _meta(entity: dict) -> dict[str, str]:
    return {kv["key"]: kv["value"] for kv in entity["metadata"]}


def _rows(a: np.ndarray) -> np.ndarray:
    """The rows of a (N, 3) in lexicographic order, rounded to 1e-6 m (Open3D reads OBJ floats as float32)."""
    a = np.round(np.asarray(a, dtype=float), 6)
    return a[np.lexsort(a.T[::-1])]


def test_a_mesh_is_placed_where_the_mission_says():
    """An independent placement: the OBJ's own `v` lines, ENU to NED by hand (N = y, E = x, D = -z), scaled
    and moved to the centre (yaw 0 in the warehouse), against placed_mesh (which reads through Open3D)."""
    pytest.importorskip("open3d")
    mission = load_mission(WAREHOUSE)
    meshes = [o for o in mission.obstacles if o.kind == "mesh"]
    assert len(meshes) == 6
    for obstacle in meshes:
        assert obstacle.file_frame == "ENU" and obstacle.yaw_rad == 0.0
        lines = mission.mesh_path(obstacle).read_text().splitlines()
        raw = np.array([[float(x) for x in line.split()[1:4]] for line in lines if line.startswith("v ")])
        expected = np.stack([raw[:, 1], raw[:, 0], -raw[:, 2]], axis=1) * obstacle.scale + obstacle.center
        vertices, triangles = placed_mesh(obstacle, mission)
        assert vertices.shape == raw.shape and triangles.max() < len(vertices)
        np.testing.assert_allclose(_rows(vertices), _rows(expected), atol=2e-6)
        # the rack stands on the ground (D = 0 at its foot) and rises 4.5 m, 1 m deep and 6 m long
        np.testing.assert_allclose(vertices.max(axis=0) - vertices.min(axis=0), [1.0, 6.0, 4.5], atol=1e-6)
        assert abs(vertices[:, 2].max()) < 1e-9


def test_the_scene_draws_a_mesh_where_the_world_places_it():
    world_module = pytest.importorskip("sitl.world")  # the simulator's install (Open3D)
    mission = load_mission(WAREHOUSE)
    world = world_module.World.from_mission(mission)
    entities = {e["id"]: e for e in mission_scene(mission, 0)["entities"]}
    meshes = [i for i, spec in enumerate(mission.obstacles) if spec.kind == "mesh"]
    assert meshes
    for i in meshes:
        placed = world.obstacles[i]
        vertices, triangles = placed_mesh(mission.obstacles[i], mission)
        assert np.array_equal(vertices, np.asarray(placed.mesh.vertices))  # bit for bit: one computation
        assert np.array_equal(triangles, placed.triangles)
        entity = entities[f"obstacle_{i}"]
        assert "geometry" not in _meta(entity)
        (prim,) = entity["triangles"]
        drawn = np.array([[p["x"], p["y"], p["z"]] for p in prim["points"]])
        assert np.array_equal(drawn, placed.vertices_at(0.0)[placed.triangles].reshape(-1, 3))


# Run without Open3D: `import open3d` fails (sys.modules[name] = None makes every import of it an
# ImportError), as in the flight-only install. The mission is loaded and logged; what the scene holds is printed.
_WITHOUT_OPEN3D = """
import json, sys
sys.modules["open3d"] = None
from flight.log.reader import read_log
from flight.log.schemas import T_SCENE
from flight.log.writer import FlightLog
from flight.mission import check_mesh_file, load_mission

try:
    import open3d  # noqa: F401
except ImportError:
    pass
else:
    raise SystemExit("open3d is importable")
mission = load_mission(sys.argv[1])
checked = [check_mesh_file(mission.mesh_path(o)) for o in mission.obstacles if o.kind == "mesh"]
log = FlightLog.open(sys.argv[2], {"mission_file": sys.argv[1]}, mission)
log.close()
(scene,) = read_log(sys.argv[2]).topic(T_SCENE)
loaded = sorted(m for m in sys.modules if m.startswith(("open3d", "sitl")))
print(json.dumps({"checked": checked, "entities": scene["entities"], "loaded": loaded}))
"""


def test_without_open3d_a_mesh_mission_loads_and_its_meshes_are_not_drawn(tmp_path):
    result = subprocess.run(
        [sys.executable, "-c", _WITHOUT_OPEN3D, str(WAREHOUSE), str(tmp_path / "log")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert out["loaded"] == ["open3d"]  # the blocked entry alone: no Open3D, no simulator module
    mission = load_mission(WAREHOUSE)
    kinds = [spec.kind for spec in mission.obstacles]
    assert out["checked"] == [[0, 0]] * kinds.count("mesh")  # the header checks only: nothing counted
    entities = {e["id"]: e for e in out["entities"]}
    assert {"reference", "start", "goal"} <= set(entities)
    for i, kind in enumerate(kinds):
        entity = entities[f"obstacle_{i}"]
        meta = _meta(entity)
        assert meta["kind"] == kind
        if kind == "mesh":
            assert meta["geometry"] == NOT_DRAWN == "not drawn: open3d is not installed"
            assert not {"triangles", "cubes", "cylinders", "spheres", "lines"} & set(entity)
        else:
            assert "geometry" not in meta
            assert entity[{"box": "cubes", "cylinder": "cylinders", "sphere": "spheres", "hoop": "lines"}[kind]]


def test_a_moving_obstacle_moves_in_the_logs_scene(tmp_path):
    """A moving obstacle is drawn in a frame of its own, which /tf moves by velocity x t on the vehicle's
    clock (the SITL's world time, the clock its obstacles move on): 0 at the start, v x t every tick."""
    from flight.log.reader import read_log
    from flight.log.writer import FlightLog
    from policies.brain import Observation

    mission = load_mission(MISSIONS_DIR / "dynamic_obstacle.yaml")
    (index,) = [i for i, o in enumerate(mission.obstacles) if o.moving]
    velocity = mission.obstacles[index].velocity_mps
    log = FlightLog.open(tmp_path, {"test": True}, mission=mission)
    for t_s in (10.0, 10.5, 11.0):
        log.log_tick(Observation(t_s, 0.0, np.array([0.0, 0.0, -2.0]), np.zeros(3), np.eye(4)[0], None), None, {})
    log.close()
    whole = read_log(tmp_path)
    (scene,) = whole.topic("/scene")
    entity = next(e for e in scene["entities"] if e["id"] == f"obstacle_{index}")
    assert entity["frame_id"] == f"obstacle_{index}" and entity["frame_locked"] is True
    assert all(e["frame_id"] == "ned" for e in scene["entities"] if e["id"] != f"obstacle_{index}")
    moved = [t for m in whole.topic("/tf") for t in m["transforms"] if t["child_frame_id"] == f"obstacle_{index}"]
    assert [t["parent_frame_id"] for t in moved] == ["ned"] * 3  # every 0.2 s or more of the vehicle's clock
    for t, t_s in zip(moved, (10.0, 10.5, 11.0), strict=True):
        assert [t["translation"][a] for a in "xyz"] == pytest.approx([v * t_s for v in velocity])
