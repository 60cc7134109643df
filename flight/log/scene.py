"""The flight log's /scene (foxglove.SceneUpdate), written once at the start: the mission's reference as a
line strip, each obstacle where it is at t = 0 (boxes as cubes, cylinders, spheres; hoops as thick line
loops, meshes as triangle lists; moving ones say their velocity in the entity's metadata), the start and
the goal, all in the "ned" frame but for moving obstacles: obstacle i in the frame "obstacle_i"
(`moving_frame`), which /tf moves by velocity x t every tick (t the vehicle's clock, the SITL's world
time), so that Foxglove shows it where it is.

A mesh obstacle's triangles are the world's own (flight.mission.placed_mesh, the function sitl/world.py
builds its mesh from). Reading the file needs Open3D, which the flight-only install does not have: there
the entity is written without triangles, and its metadata says "not drawn: open3d is not installed".
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from flight.log.schemas import IDENTITY_POSE, NED_FRAME, foxglove_pose, foxglove_time
from flight.mission import placed_mesh


def _yaw_quat(yaw_rad: float) -> tuple[float, float, float, float]:
    """About NED z (down): a positive yaw turns north towards east."""
    return (math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2))


def _colour(r: float, g: float, b: float, a: float = 1.0) -> dict:
    return {"r": r, "g": g, "b": b, "a": a}


_GREY, _ORANGE = _colour(0.5, 0.55, 0.55, 0.85), _colour(0.9, 0.49, 0.13, 0.85)  # static, moving
NOT_DRAWN = "not drawn: open3d is not installed"


def mission_scene(mission, ns: int) -> dict:
    """The SceneUpdate of a mission, stamped ns: the reference as a line strip, each obstacle (where it is
    at t = 0; moving ones say their velocity in the entity's metadata), the start and the goal."""
    from policies.reference import Reference

    stamp = foxglove_time(ns)
    reference = Reference.from_mission(mission)
    line = [{"x": float(p[0]), "y": float(p[1]), "z": float(p[2])} for p in reference.sample(step_m=0.1)]
    goal_d = 2 * mission.goal_radius_m
    entities = [
        _entity(
            stamp,
            "reference",
            lines=[
                {
                    "type": 0,
                    "pose": IDENTITY_POSE,
                    "thickness": 0.04,
                    "scale_invariant": False,
                    "points": line,
                    "color": _colour(0.1, 0.15, 0.2),
                    "colors": [],
                    "indices": [],
                }
            ],
            metadata=[{"key": "kind", "value": mission.reference.kind}],
        ),
        _entity(stamp, "start", spheres=[_ball(mission.start_ned, 0.2, _colour(0.15, 0.68, 0.38))]),
        _entity(stamp, "goal", spheres=[_ball(mission.goal_ned, goal_d, _colour(0.56, 0.27, 0.68, 0.4))]),
    ]
    for i, spec in enumerate(mission.obstacles):
        entities.append(_obstacle(stamp, i, spec, mission))
    return {"deletions": [], "entities": entities}


def _entity(stamp: dict, eid: str, metadata: list[dict] | None = None, **prims: Any) -> dict:
    return {
        "timestamp": stamp,
        "frame_id": NED_FRAME,
        "id": eid,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [] if metadata is None else metadata,
        **prims,
    }


def _ball(center, d: float, colour: dict) -> dict:
    return {"pose": foxglove_pose(center, (1, 0, 0, 0)), "size": {"x": d, "y": d, "z": d}, "color": colour}


def _obstacle(stamp: dict, i: int, spec, mission) -> dict:
    """The entity of the mission's obstacle i: its primitives (none for a mesh without Open3D to read it,
    whose metadata says so), its kind and, for a moving one, its velocity."""
    colour = _ORANGE if spec.moving else _GREY
    meta = [{"key": "kind", "value": spec.kind}]
    if spec.moving:
        meta.append({"key": "velocity_mps", "value": json.dumps(list(spec.velocity_mps))})
    prims = _PRIMITIVES[spec.kind](spec, colour, mission)
    if prims is None:
        meta.append({"key": "geometry", "value": NOT_DRAWN})
        prims = {}
    entity = _entity(stamp, f"obstacle_{i}", metadata=meta, **prims)
    if spec.moving:  # drawn in its own frame, and locked to it: Foxglove moves it with that frame's /tf
        entity["frame_id"] = moving_frame(i)
        entity["frame_locked"] = True
    return entity


def moving_frame(i: int) -> str:
    """The frame of the mission's moving obstacle i: "ned" shifted by its velocity x t (flight/log/writer.py)."""
    return f"obstacle_{i}"


def _box(spec, colour: dict, mission) -> dict:
    prim = {
        "pose": foxglove_pose(spec.center, _yaw_quat(spec.yaw_rad)),
        "size": {"x": spec.size[0], "y": spec.size[1], "z": spec.size[2]},
        "color": colour,
    }
    return {"cubes": [prim]}


def _cylinder(spec, colour: dict, mission) -> dict:
    """Upright: its axis is NED z, as Foxglove's is the frame's z."""
    d = 2 * spec.radius_m
    prim = {
        "pose": foxglove_pose(spec.center, (1, 0, 0, 0)),
        "size": {"x": d, "y": d, "z": spec.height_m},
        "bottom_scale": 1.0,
        "top_scale": 1.0,
        "color": colour,
    }
    return {"cylinders": [prim]}


def _sphere(spec, colour: dict, mission) -> dict:
    return {"spheres": [_ball(spec.center, 2 * spec.radius_m, colour)]}


def _hoop(spec, colour: dict, mission) -> dict:
    """A ring in the vertical plane across its axis, as thick as the tube."""
    theta = np.linspace(0.0, 2 * math.pi, 64, endpoint=False)
    ring = np.stack([np.zeros_like(theta), np.cos(theta), np.sin(theta)], axis=1) * spec.radius_m
    cy, sy = math.cos(spec.yaw_rad), math.sin(spec.yaw_rad)
    ring = ring @ np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]]).T + np.asarray(spec.center, dtype=float)
    prim = {
        "type": 1,  # LINE_LOOP
        "pose": IDENTITY_POSE,
        "thickness": 2 * spec.tube_m,
        "scale_invariant": False,
        "points": [{"x": float(a), "y": float(b), "z": float(z)} for a, b, z in ring],
        "color": colour,
        "colors": [],
        "indices": [],
    }
    return {"lines": [prim]}


def _mesh(spec, colour: dict, mission) -> dict | None:
    """The world's own triangles (flight.mission.placed_mesh), or None where Open3D cannot read them."""
    try:
        vertices, triangles = placed_mesh(spec, mission)
    except ImportError:
        return None
    # At t = 0 as sitl.world's PlacedObstacle.vertices_at(0.0) has them, bit for bit (-0.0 + 0.0 included).
    v = (vertices + spec.velocity_ned * 0.0)[triangles].reshape(-1, 3)
    prim = {
        "pose": IDENTITY_POSE,
        "points": [{"x": float(a), "y": float(b), "z": float(z)} for a, b, z in v],
        "color": colour,
        "colors": [],
        "indices": [],
    }
    return {"triangles": [prim]}


_PRIMITIVES = {"box": _box, "cylinder": _cylinder, "sphere": _sphere, "hoop": _hoop, "mesh": _mesh}
