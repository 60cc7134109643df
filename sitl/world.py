"""The world of a mission: its obstacles as Open3D triangle meshes, plus the ground.

This is the one world model of dualtrack: the LiDAR simulator casts its rays here, the collision check
and the metrics ask it for clearances. Queries take a time, so that a moving obstacle is where its
constant velocity has carried it: each moving obstacle keeps its own Open3D RaycastingScene built at
t = 0, and a query at time t is shifted by -velocity * t into that scene (exact, and no scene is rebuilt).

The ground is the plane z = 0 (NED, z down). It is seen by rays but is not an obstacle: clearance
(`clearance`) is to obstacle surfaces only, and height above the ground is `-z`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from flight.mission import COLLISION_CLEARANCE_M, Box, Cylinder, Hoop, Mesh, Mission, Sphere, placed_mesh
from perception.frames import yaw_matrix_ned

GROUND_Z_M = 0.0

# Tessellation of round obstacles. The mesh is inscribed in the true surface, so a distance to it is
# at most r * (1 - cos(pi / n)) longer than the analytic one: 0.3 mm for a 0.665 m cylinder at n = 96.
_ROUND_RESOLUTION = 96
_TUBE_RESOLUTION = 24

_VEC3_F32 = np.dtype((np.void, 12))  # the raw bytes of three float32: one half of an Open3D ray (origin | direction)

# How much nearer than the exact distance Open3D may report a hit: it casts in float32, so the origins and
# vertices are rounded (by well under a millimetre in a world of kilometres). A scene is skipped for a
# ray query with a range only when all of it is farther than the range plus this margin.
_RANGE_MARGIN_M = 0.05


@dataclass(frozen=True)
class PlacedObstacle:
    """One obstacle of the world: its mission entry and its mesh at t = 0 (NED)."""

    index: int  # position in the mission's obstacle list
    spec: Box | Cylinder | Sphere | Hoop | Mesh
    mesh: o3d.geometry.TriangleMesh
    velocity_ned: np.ndarray  # m/s, constant

    @property
    def moving(self) -> bool:
        return bool(np.any(self.velocity_ned != 0.0))

    def vertices_at(self, t_s: float) -> np.ndarray:
        """Mesh vertices (V, 3) at time t."""
        return np.asarray(self.mesh.vertices) + self.velocity_ned * t_s

    @property
    def triangles(self) -> np.ndarray:
        return np.asarray(self.mesh.triangles)


def obstacle_mesh(
    spec: Box | Cylinder | Sphere | Hoop | Mesh, mission: Mission | None = None
) -> o3d.geometry.TriangleMesh:
    """The closed triangle mesh (NED, at t = 0) of one obstacle of a mission."""
    center = np.asarray(spec.center, dtype=float)
    if isinstance(spec, Box):
        size = np.asarray(spec.size, dtype=float)
        mesh = o3d.geometry.TriangleMesh.create_box(*size)
        mesh.translate(-size / 2.0)
        mesh.rotate(yaw_matrix_ned(spec.yaw_rad), center=np.zeros(3))
    elif isinstance(spec, Cylinder):
        mesh = o3d.geometry.TriangleMesh.create_cylinder(spec.radius_m, spec.height_m, _ROUND_RESOLUTION, 1)
    elif isinstance(spec, Sphere):
        mesh = o3d.geometry.TriangleMesh.create_sphere(spec.radius_m, _ROUND_RESOLUTION // 2)
    elif isinstance(spec, Hoop):
        mesh = o3d.geometry.TriangleMesh.create_torus(spec.radius_m, spec.tube_m, _ROUND_RESOLUTION, _TUBE_RESOLUTION)
        # Open3D's torus lies in its xy plane (axis z); stand it up with its axis along x, then yaw.
        stand_up = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
        mesh.rotate(yaw_matrix_ned(spec.yaw_rad) @ stand_up, center=np.zeros(3))
    elif isinstance(spec, Mesh):
        if mission is None:
            raise ValueError("a mesh obstacle needs its mission, to find the file")
        vertices, triangles = placed_mesh(spec, mission)  # scaled, in NED, yawed and already at its centre
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
        mesh.compute_vertex_normals()
        return mesh
    else:  # pragma: no cover - the schema admits no other kind
        raise TypeError(f"unknown obstacle {spec!r}")
    mesh.translate(center)
    mesh.compute_vertex_normals()
    return mesh


@dataclass(frozen=True)
class _Scene:
    """One Open3D scene of the world: obstacles that move together at velocity_ned (m/s), built at t = 0,
    with each one's axis-aligned bounding box (n, 3) at t = 0 (NED m), to tell when none of them is near."""

    raycasting: o3d.t.geometry.RaycastingScene
    velocity_ned: np.ndarray
    boxes_min: np.ndarray
    boxes_max: np.ndarray

    @classmethod
    def of(cls, obstacles: list[PlacedObstacle], velocity_ned: np.ndarray) -> _Scene:
        scene = o3d.t.geometry.RaycastingScene()
        for o in obstacles:
            scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o.mesh))
        vertices = [v for v in (np.asarray(o.mesh.vertices) for o in obstacles) if len(v)]
        boxes_min = np.array([v.min(axis=0) for v in vertices]).reshape(-1, 3)
        boxes_max = np.array([v.max(axis=0) for v in vertices]).reshape(-1, 3)
        return cls(scene, velocity_ned, boxes_min, boxes_max)

    def distance_bound(self, point: np.ndarray) -> float:
        """A lower bound (m) of the distance from point (3,) (NED, the scene at t = 0) to every surface of the
        scene: the distance to the nearest bounding box (0 inside one; +inf for a scene without vertices)."""
        if not len(self.boxes_min):
            return math.inf
        gap = np.maximum(np.maximum(self.boxes_min - point, point - self.boxes_max), 0.0)
        return math.sqrt(float(np.min(np.einsum("ij,ij->i", gap, gap))))


# Open3D's threads per query (0: one per core). A worker of a parallel bench, one of several on the machine,
# takes one (`use_one_thread`): each ray's and each point's answer is its own, so the results are the same.
_threads = [0]


def use_one_thread() -> None:
    """Every World of this process queries Open3D on one thread (a worker among others, one per core)."""
    _threads[0] = 1


class World:
    """Obstacles and ground of one mission, with distance and ray queries at a given time.

    All arrays are NED metres; `t_s` is the time since the world started (the SITL's clock), a scalar
    or one time per query point.
    """

    def __init__(self, obstacles: list[PlacedObstacle]):
        self.obstacles = tuple(obstacles)
        static = [o for o in self.obstacles if not o.moving]
        # One scene for everything that stands still, one per moving obstacle.
        self._scenes: list[_Scene] = []
        if static:
            self._scenes.append(_Scene.of(static, np.zeros(3)))
        for o in self.obstacles:
            if o.moving:
                self._scenes.append(_Scene.of([o], o.velocity_ned))

    @classmethod
    def from_mission(cls, mission: Mission) -> World:
        return cls(
            [
                PlacedObstacle(i, spec, obstacle_mesh(spec, mission), spec.velocity_ned)
                for i, spec in enumerate(mission.obstacles)
            ]
        )

    @property
    def has_obstacles(self) -> bool:
        return bool(self.obstacles)

    def _shifted(self, points: np.ndarray, velocity: np.ndarray, t_s: np.ndarray | float) -> np.ndarray:
        """The points (K, 3) moved into a scene built at t = 0: minus velocity * t, as float32 for Open3D."""
        t = np.asarray(t_s, dtype=float)
        shift = velocity[None, :] * (t[:, None] if t.ndim else t)
        return (points - shift).astype(np.float32)

    def clearance(self, points_ned: np.ndarray, t_s: np.ndarray | float = 0.0) -> np.ndarray:
        """Signed distance from each point (K, 3) (or one (3,)) to the nearest obstacle surface:
        negative inside an obstacle, +inf in a world without obstacles. The ground does not count."""
        q = np.asarray(points_ned, dtype=float)
        pts = np.atleast_2d(q)
        out = None
        for scene in self._scenes:
            shifted = self._shifted(pts, scene.velocity_ned, t_s)  # alive while Open3D reads it (from_numpy shares it)
            # nsamples=3: the inside test votes over three ray directions, robust at edges and seams.
            d = scene.raycasting.compute_signed_distance(
                o3d.core.Tensor.from_numpy(shifted), nthreads=_threads[0], nsamples=3
            ).numpy()
            out = d.astype(float) if out is None else np.minimum(out, d)
        if out is None:
            out = np.full(len(pts), np.inf)
        return out[0] if q.ndim == 1 else out

    def height_above_ground(self, points_ned: np.ndarray) -> np.ndarray:
        """Height of each point above the ground plane, metres (NED z is down)."""
        return GROUND_Z_M - np.asarray(points_ned, dtype=float)[..., 2]

    def collides(self, points_ned: np.ndarray, t_s: np.ndarray | float = 0.0) -> np.ndarray:
        """True where the vehicle centre is within COLLISION_CLEARANCE_M (0.25 m) of an obstacle surface."""
        return self.clearance(points_ned, t_s) < COLLISION_CLEARANCE_M

    def cast_rays(
        self,
        origins_ned: np.ndarray,
        directions_ned: np.ndarray,
        t_s: float = 0.0,
        ground: bool = True,
        *,
        max_range_m: float | None = None,
    ) -> np.ndarray:
        """Distance along each ray to the first surface it hits (obstacles and, if `ground`, the ground),
        +inf where it hits nothing. origins (K, 3) or (3,) shared by all; directions (K, 3), unit length.

        max_range_m: the caller wants only the hits up to this distance (a LiDAR's maximum range). With one
        shared origin, the obstacles that are all farther are not cast, so a ray whose first hit is beyond
        max_range_m may report +inf instead of that distance; every hit within it is the same as without."""
        d = np.asarray(directions_ned, dtype=float)
        o = np.asarray(origins_ned, dtype=float)
        shared = o.ndim == 1  # one origin (3,) for all rays, as a LiDAR scan's: no (K, 3) array of it
        rays = halves = None  # made for the first scene that is cast
        hit = None
        for scene in self._scenes:
            if shared:
                origin = o - scene.velocity_ned * t_s  # in the scene as built at t = 0
                if max_range_m is not None and scene.distance_bound(origin) > max_range_m + _RANGE_MARGIN_M:
                    continue  # nothing of this scene within range: its hits would all be beyond it
            if rays is None:
                rays = np.empty((len(d), 6), dtype=np.float32)  # filled in place: no float64 (K, 6)
                # Open3D wants rows (origin, direction). Seen as (K, 2) elements of 12 raw bytes, a row's
                # halves are copied whole: twice as fast as numpy's strided loop over 3 floats (same values).
                halves = rays.view(_VEC3_F32)
                halves[:, 1] = d.astype(np.float32, order="C").view(_VEC3_F32)[:, 0]
            if shared:
                halves[:, 0] = origin.astype(np.float32).view(_VEC3_F32)[0]  # one row, into every ray
            else:
                np.subtract(o, scene.velocity_ned * t_s, out=rays[:, :3], casting="same_kind")
            t_hit = scene.raycasting.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=_threads[0])["t_hit"].numpy()
            if hit is None:
                hit = t_hit.astype(float)
            else:
                np.minimum(hit, t_hit, out=hit)
        if hit is None:
            hit = np.full(len(d), np.inf)
        if ground:
            self._hit_ground(hit, o, d)
        return hit

    @staticmethod
    def _hit_ground(hit: np.ndarray, origins: np.ndarray, directions: np.ndarray) -> None:
        """Lowers hit (K,) in place to each ray's distance to the ground plane where that is nearer: rays
        that point down (d_z > 0) from an origin above (or on) the ground, at (GROUND_Z_M - o_z) / d_z."""
        dz = directions[:, 2]
        height = GROUND_Z_M - origins[2] if origins.ndim == 1 else None
        if height is not None and height >= 0.0:
            # One origin on or above the ground: exactly the rays with d_z > 0 reach it, at t >= 0. Only
            # those are computed (gathered with take(); against a ufunc with a where= mask over all rays:
            # docs/BENCHMARKS.md, "Implementation choices").
            down = np.flatnonzero(dz > 0.0)
            t_ground = height / dz.take(down)
            np.minimum(hit.take(down), t_ground, out=t_ground)
            hit[down] = t_ground
            return
        o = np.broadcast_to(origins, directions.shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_ground = (GROUND_Z_M - o[:, 2]) / dz
        t_ground = np.where((dz > 0.0) & (t_ground >= 0.0), t_ground, np.inf)
        np.minimum(hit, t_ground, out=hit)

    def meshes_at(self, t_s: float = 0.0) -> list[tuple[PlacedObstacle, np.ndarray, np.ndarray]]:
        """(obstacle, vertices (V, 3), triangles (F, 3)) of every obstacle at time t, for plots and logs."""
        return [(o, o.vertices_at(t_s), o.triangles) for o in self.obstacles]

    def bounds(self, t_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned (min, max) corners of all obstacles at time t; zeros for an empty world."""
        if not self.obstacles:
            return np.zeros(3), np.zeros(3)
        allv = np.vstack([o.vertices_at(t_s) for o in self.obstacles])
        return allv.min(axis=0), allv.max(axis=0)
