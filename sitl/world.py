"""The world of a mission: its obstacles as Open3D triangle meshes, plus the ground.

This is the one world model of dualtrack: the LiDAR simulator casts its rays here, the collision check
and the metrics ask it for clearances. Queries take a time, so that a moving obstacle is where its
constant velocity has carried it: each moving obstacle keeps its own Open3D RaycastingScene built at
t = 0, and a query at time t is shifted by -velocity * t into that scene (exact, and no scene is rebuilt).

The ground is the plane z = 0 (NED, z down). It is seen by rays but is not an obstacle: clearance
(`clearance`) is to obstacle surfaces only, and height above the ground is `-z`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from flight.frames import enu_to_ned, yaw_matrix_ned
from flight.mission import COLLISION_CLEARANCE_M, Box, Cylinder, Hoop, Mesh, Mission, Sphere

GROUND_Z_M = 0.0

# Tessellation of round obstacles. The mesh is inscribed in the true surface, so a distance to it is
# at most r * (1 - cos(pi / n)) longer than the analytic one: 0.3 mm for a 0.665 m cylinder at n = 96.
_ROUND_RESOLUTION = 96
_TUBE_RESOLUTION = 24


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
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            mesh = o3d.io.read_triangle_mesh(str(mission.mesh_path(spec)))
        vertices = np.asarray(mesh.vertices) * spec.scale
        triangles = np.asarray(mesh.triangles)
        if spec.file_frame == "ENU":
            vertices = enu_to_ned(vertices)
            triangles = triangles[:, ::-1]  # the ENU -> NED swap mirrors; keep the normals outward
        vertices = vertices @ yaw_matrix_ned(spec.yaw_rad).T
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    else:  # pragma: no cover - the schema admits no other kind
        raise TypeError(f"unknown obstacle {spec!r}")
    mesh.translate(center)
    mesh.compute_vertex_normals()
    return mesh


class World:
    """Obstacles and ground of one mission, with distance and ray queries at a given time.

    All arrays are NED metres; `t_s` is the time since the world started (the SITL's clock), a scalar
    or one time per query point.
    """

    def __init__(self, obstacles: list[PlacedObstacle]):
        self.obstacles = tuple(obstacles)
        static = [o for o in self.obstacles if not o.moving]
        # One scene for everything that stands still, one per moving obstacle.
        self._scenes: list[tuple[o3d.t.geometry.RaycastingScene, np.ndarray]] = []
        if static:
            scene = o3d.t.geometry.RaycastingScene()
            for o in static:
                scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o.mesh))
            self._scenes.append((scene, np.zeros(3)))
        for o in self.obstacles:
            if o.moving:
                scene = o3d.t.geometry.RaycastingScene()
                scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o.mesh))
                self._scenes.append((scene, o.velocity_ned))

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

    def _shifted(self, points: np.ndarray, velocity: np.ndarray, t_s: np.ndarray | float) -> o3d.core.Tensor:
        t = np.asarray(t_s, dtype=float)
        shift = velocity[None, :] * (t[:, None] if t.ndim else t)
        return o3d.core.Tensor((points - shift).astype(np.float32))

    def clearance(self, points_ned: np.ndarray, t_s: np.ndarray | float = 0.0) -> np.ndarray:
        """Signed distance from each point (K, 3) (or one (3,)) to the nearest obstacle surface:
        negative inside an obstacle, +inf in a world without obstacles. The ground does not count."""
        q = np.asarray(points_ned, dtype=float)
        pts = np.atleast_2d(q)
        out = np.full(len(pts), np.inf)
        for scene, velocity in self._scenes:
            # nsamples=3: the inside test votes over three ray directions, robust at edges and seams.
            d = scene.compute_signed_distance(self._shifted(pts, velocity, t_s), nsamples=3).numpy()
            out = np.minimum(out, d.astype(float))
        return out[0] if q.ndim == 1 else out

    def height_above_ground(self, points_ned: np.ndarray) -> np.ndarray:
        """Height of each point above the ground plane, metres (NED z is down)."""
        return GROUND_Z_M - np.asarray(points_ned, dtype=float)[..., 2]

    def collides(self, points_ned: np.ndarray, t_s: np.ndarray | float = 0.0) -> np.ndarray:
        """True where the vehicle centre is within COLLISION_CLEARANCE_M (0.25 m) of an obstacle surface."""
        return self.clearance(points_ned, t_s) < COLLISION_CLEARANCE_M

    def cast_rays(
        self, origins_ned: np.ndarray, directions_ned: np.ndarray, t_s: float = 0.0, ground: bool = True
    ) -> np.ndarray:
        """Distance along each ray to the first surface it hits (obstacles and, if `ground`, the ground),
        +inf where it hits nothing. origins (K, 3) or (3,) shared by all; directions (K, 3), unit length."""
        d = np.asarray(directions_ned, dtype=float)
        o = np.broadcast_to(np.asarray(origins_ned, dtype=float), d.shape)
        hit = np.full(len(d), np.inf)
        rays = np.empty((len(d), 6), dtype=np.float32)  # filled in place: no float64 intermediate of (K, 6)
        rays[:, 3:] = d
        for scene, velocity in self._scenes:
            np.subtract(o, velocity * t_s, out=rays[:, :3], casting="same_kind")
            t_hit = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"].numpy()
            np.minimum(hit, t_hit, out=hit)
        if ground:
            with np.errstate(divide="ignore", invalid="ignore"):
                t_ground = (GROUND_Z_M - o[:, 2]) / d[:, 2]
            t_ground = np.where((d[:, 2] > 0.0) & (t_ground >= 0.0), t_ground, np.inf)
            hit = np.minimum(hit, t_ground)
        return hit

    def meshes_at(self, t_s: float = 0.0) -> list[tuple[PlacedObstacle, np.ndarray, np.ndarray]]:
        """(obstacle, vertices (V, 3), triangles (F, 3)) of every obstacle at time t, for plots and logs."""
        return [(o, o.vertices_at(t_s), o.triangles) for o in self.obstacles]

    def bounds(self, t_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned (min, max) corners of all obstacles at time t; zeros for an empty world."""
        if not self.obstacles:
            return np.zeros(3), np.zeros(3)
        allv = np.vstack([o.vertices_at(t_s) for o in self.obstacles])
        return allv.min(axis=0), allv.max(axis=0)
