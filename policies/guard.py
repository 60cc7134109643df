"""The brake guard: a last check on every velocity command a policy makes, against the cloud.

The policies were trained on the `simple` vehicle, which follows a command with a 0.15 s time constant.
PX4's velocity loop with its default gains (MPC_XY_VEL_P_ACC = 1.8, the JSBSim vehicle's) is slower:
about 0.14 s of dead time, then a 0.5 s lag (docs/BENCHMARKS.md). A policy's command is a change of
the last one, at most the acceleration limit times the period, so when a policy decides to brake the
command itself ramps down at 2 m/s^2 and the vehicle follows it a lag later. At 1.5 m/s that adds
about 0.8 m to the stopping distance, and that is how the dual agent hit obstacles on the JSBSim
vehicle: pi_cva had turned or braked in time for the `simple` model, not for PX4.

The guard bounds the speed towards whatever lies on the path, so that the vehicle can always stop short
of it. For a direction e (that of the command, and that of the measured velocity), the free distance d
is how far a sphere of `radius_m` around the vehicle could move along e before it touched a point of
the cloud. Stopping within d - margin_m from speed v takes v * reaction_s (before the vehicle starts
to brake) plus v^2 / (2 brake_mps2), so the speed along e is bounded by

    v_max(d) = a * (-T + sqrt(T^2 + 2 (d - margin) / a)),    a = brake_mps2, T = reaction_s

The command's component along e is lowered by the larger of two excesses over v_max(d): the
command's own, and the measured velocity's. A command faster than the bound comes down to it; a
vehicle still faster than the bound (it lags its commands) is commanded that much lower again, so that
PX4's velocity loop, which brakes in proportion to the error, brakes harder. Only that component
changes: a command to slide past an obstacle, or away from it, passes untouched.

The LiDAR sees 30 degrees above and below the horizon, so what is just below the vehicle (the top of
a box it flies over) or just above it (the top bar of a gate it flies through) is out of its view: the
guard would let it descend or climb onto it. `GuardMemory` keeps the points below and above the vehicle
from the last scans (in the world frame), and the guard reads those that have fallen out of view below
the current scan's lower edge or above its upper edge along with the current cloud.

Pure: no clock, no I/O. It reads the level-frame clouds the decision core has already perceived.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from perception.jit import jit
from perception.level import kernel_input


@dataclass(frozen=True)
class GuardConfig:
    """The brake guard's parameters.

    radius_m: a point is on the path along e when the vehicle's centre would pass within this of it:
    the 0.25 m collision distance plus 5 cm. reaction_s: the time before the vehicle brakes once
    commanded to: PX4's dead time and part of its lag. brake_mps2: the deceleration then (MPC_ACC_HOR).
    margin_m: the distance the stop keeps from the free distance. reach_m: points further than this
    are left out (at 1.5 m/s the bound needs about 1.2 m). memory_scans: how many past scans the memory
    of points below and above the vehicle keeps (1 s at the paper's 10 Hz); 0 keeps none.
    memory_points: the most points kept of one scan on each side, the nearest (a box top within reach
    at 8 cm is a few hundred voxels; this bounds the guard's cost on clutter). view_bottom_rad,
    view_top_rad: the current scan's lower and upper edges: remembered points below the one or above
    the other (as seen from the vehicle now) are added to the cloud, with a few degrees of overlap
    inside the LiDAR's +-30 deg.

    The slide (see `GuardMemory.slide`): stuck_steps: after this many consecutive steps in which the
    guard cut the command while the vehicle's horizontal speed was under stuck_speed_mps, it steers
    round instead (25 steps: 1 s at 25 Hz); 0 never. slide_steps: the longest a slide lasts before the
    policy's own (guarded) command is flown again. slide_clearance_m: a heading is free when the free
    distance along it is at least this. slide_speed_mps: the slide's speed, at most (the bound along the
    heading caps it too). slide_headings: the horizontal headings tried, evenly spaced.
    """

    radius_m: float = 0.30
    reaction_s: float = 0.3
    brake_mps2: float = 2.0
    margin_m: float = 0.1
    reach_m: float = 3.0
    memory_scans: int = 10
    memory_points: int = 1000
    view_bottom_rad: float = math.radians(-25.0)
    view_top_rad: float = math.radians(25.0)
    stuck_steps: int = 25
    stuck_speed_mps: float = 0.15
    slide_steps: int = 25
    slide_clearance_m: float = 0.8
    slide_speed_mps: float = 0.5
    slide_headings: int = 36

    def __post_init__(self) -> None:
        if self.stuck_steps < 0 or self.slide_steps < 1 or self.slide_headings < 4:
            raise ValueError(
                f"GuardConfig: need stuck_steps >= 0, slide_steps >= 1 and slide_headings >= 4, got "
                f"{self.stuck_steps}, {self.slide_steps}, {self.slide_headings}"
            )
        if self.memory_scans < 0 or self.memory_points < 1:
            raise ValueError(
                f"GuardConfig: need memory_scans >= 0 and memory_points >= 1, got {self.memory_scans}, "
                f"{self.memory_points}"
            )
        if not (-math.pi / 2 < self.view_bottom_rad < 0.0 < self.view_top_rad < math.pi / 2):
            raise ValueError(
                "GuardConfig: need -pi/2 < view_bottom_rad < 0 < view_top_rad < pi/2, got "
                f"{self.view_bottom_rad}, {self.view_top_rad}"
            )
        for name in ("radius_m", "brake_mps2", "reach_m", "stuck_speed_mps", "slide_clearance_m", "slide_speed_mps"):
            value = getattr(self, name)
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"GuardConfig: {name} must be positive and finite, got {value}")
        for name in ("reaction_s", "margin_m"):
            value = getattr(self, name)
            if not (value >= 0.0 and math.isfinite(value)):
                raise ValueError(f"GuardConfig: {name} must be non-negative and finite, got {value}")


def free_distance(points: np.ndarray, direction: np.ndarray, radius_m: float) -> float:
    """How far a sphere of radius_m at the origin can move along the unit vector `direction` before it
    touches one of `points` (M, 3); inf when none lies ahead within radius_m of the line. Points beside
    or behind the vehicle (not ahead along the direction) never count, so that a vehicle close to a wall
    may still fly along it or away from it. 0 when a point ahead is already within the sphere."""
    directions = np.asarray(direction, dtype=np.float64).reshape(1, 3)
    return float(_free_distances(kernel_input(points), directions, float(radius_m), math.inf)[0])


def _free_along(points_level, hidden_points, directions, radius_m, reach_m) -> np.ndarray:
    """`_free_distances` over the cloud and the remembered points (hidden_points, None for none)."""
    free = _free_distances(kernel_input(points_level), directions, radius_m, reach_m)
    if hidden_points is not None and hidden_points.shape[0]:
        free = np.minimum(free, _free_distances(kernel_input(hidden_points), directions, radius_m, reach_m))
    return free


@jit
def _free_distances(points, directions, radius_m, reach_m):
    """`free_distance` along each of the unit vectors directions (D, 3), over the finite points (M, 3)
    within reach_m of the origin (a centimetre to spare), in one pass: (D,) float64. Per point, in
    float64: along = p . e, lateral^2 = |p|^2 - along^2; ahead when along > 0 and lateral^2 < r^2, at
    along - sqrt(r^2 - lateral^2)."""
    out = np.full(directions.shape[0], np.inf)
    radius2 = radius_m * radius_m
    cut = (reach_m + 0.01) ** 2
    for i in range(points.shape[0]):
        x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
        range2 = x * x + y * y + z * z
        if not range2 <= cut:  # also NaN
            continue
        for k in range(directions.shape[0]):
            along = x * directions[k, 0] + y * directions[k, 1] + z * directions[k, 2]
            lateral2 = range2 - along * along
            if along > 0.0 and lateral2 < radius2:
                out[k] = min(out[k], max(0.0, along - np.sqrt(radius2 - lateral2)))
    return out


def speed_bound(free_m: float, config: GuardConfig) -> float:
    """The highest speed (m/s) from which the vehicle stops within free_m - margin_m (see the module)."""
    if math.isinf(free_m):
        return math.inf
    room = max(free_m - config.margin_m, 0.0)
    a, t = config.brake_mps2, config.reaction_s
    return a * (-t + math.sqrt(t * t + 2.0 * room / a))


def guard_command(
    command_ned: np.ndarray,
    velocity_ned: np.ndarray,
    points_level: np.ndarray,
    config: GuardConfig,
    hidden_points: np.ndarray | None = None,
) -> tuple[np.ndarray, bool]:
    """The command (3,) m/s NED the vehicle may fly, and whether the guard changed it.

    command_ned: the policy's command, already clamped to the vehicle's limits. velocity_ned: the
    measured velocity. points_level: the level-frame cloud (M, 3), metres (origin at the vehicle);
    hidden_points: remembered points out of its view, in the same frame (GuardMemory.hidden).
    The bound is applied along the command's direction, then along the velocity's (when either speed is
    above 5 cm/s); each only lowers the component along its direction, so the result is never faster
    than the command."""
    command = np.asarray(command_ned, dtype=float)
    velocity = np.asarray(velocity_ned, dtype=float)
    speeds = [float(np.linalg.norm(command)), float(np.linalg.norm(velocity))]
    if max(speeds) <= 0.05:
        return command.copy(), False
    # Only points within reach of the faster of the two speeds can bind: a point at range r is at least
    # r - 2 radius_m away along any direction it is on, and the bound exceeds the speed s from
    # margin_m + s * reaction_s + s^2 / (2 brake_mps2) on. Leaving the others out changes no result.
    s = max(speeds)
    reach_m = 2.0 * config.radius_m + config.margin_m + s * config.reaction_s + s * s / (2.0 * config.brake_mps2)
    reach_m = min(reach_m, config.reach_m)
    directions = np.array([v / speed for v, speed in zip((command, velocity), speeds, strict=True) if speed > 0.05])
    free_m = _free_along(points_level, hidden_points, directions, config.radius_m, reach_m)
    out = command.copy()
    changed = False
    for e, free in zip(directions, free_m, strict=True):
        bound = speed_bound(float(free), config)
        excess = max(float(out @ e), float(velocity @ e)) - bound
        if excess > 0.0:
            out = out - excess * e
            changed = True
    return out, changed


class GuardMemory:
    """The points below the vehicle from the last `memory_scans` scans, in the world frame (NED).

    `hidden` gives the remembered points that lie below the current scan's view
    (config.view_bottom_rad) within reach, relative to the vehicle now. A scan is remembered once (by
    its scan_id); a new GuardMemory is a new flight. It also holds the slide's state (`slide`)."""

    def __init__(self, config: GuardConfig):
        self.config = config
        self._scans: list[np.ndarray] = []
        self._stack = np.zeros((0, 3))  # the scans, concatenated once per new scan
        self._last_scan_id: int | None = None
        self._stuck = 0  # consecutive steps the guard has held the vehicle still
        self._slide_left = 0  # steps of the current slide still to go
        self._side = 0.0  # the side the current slide turned to: +1 right of the command, -1 left, 0 none yet
        angles = 2.0 * math.pi * np.arange(config.slide_headings) / config.slide_headings
        self._headings = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)

    def slide(
        self,
        policy_command: np.ndarray,
        guarded_command: np.ndarray,
        changed: bool,
        velocity_ned: np.ndarray,
        points_level: np.ndarray,
        hidden_points: np.ndarray,
    ) -> tuple[np.ndarray, bool]:
        """The command to fly after `guard_command`, and whether the guard changed the policy's.

        The guard turns a collision into a stop, but a policy that keeps commanding into what stopped it
        (pi_cva beside a hoop or a post, out of what it was trained on) then stays there until the
        mission times out: nothing in the guard moves it. So, after config.stuck_steps consecutive steps
        in which the guard cut the policy's command and the vehicle stood (horizontal speed under
        stuck_speed_mps), the guard steers round: of the slide_headings horizontal headings, it flies the
        one nearest the policy's own horizontal command among those with slide_clearance_m of free
        distance, at up to slide_speed_mps (and within the speed bound along it), on the side of the
        command it first turned to, keeping the guarded command's vertical part. The slide ends when the
        policy's command passes the guard again, or after slide_steps steps; then the policy's guarded
        command is flown, and the count starts again. No free heading, or no horizontal command to
        follow: the guarded command, as without the slide."""
        cfg = self.config
        if cfg.stuck_steps == 0:
            return guarded_command, changed
        if not changed:  # the policy's own command passes: no standoff
            self._stuck, self._slide_left, self._side = 0, 0, 0.0
            return guarded_command, changed
        if self._slide_left == 0:
            standing = math.hypot(float(velocity_ned[0]), float(velocity_ned[1])) < cfg.stuck_speed_mps
            self._stuck = self._stuck + 1 if standing else 0
            if self._stuck < cfg.stuck_steps:
                return guarded_command, changed
            self._stuck, self._slide_left, self._side = 0, cfg.slide_steps, 0.0
        self._slide_left -= 1
        command = self._slide_command(policy_command, guarded_command, velocity_ned, points_level, hidden_points)
        return (guarded_command, changed) if command is None else (command, True)

    def _slide_command(self, policy_command, guarded_command, velocity_ned, points_level, hidden_points):
        cfg = self.config
        desired = np.asarray(policy_command, dtype=float)[:2]
        norm = math.hypot(float(desired[0]), float(desired[1]))
        if norm < 0.05:
            return None
        desired = desired / norm
        free = _free_along(points_level, hidden_points, self._headings, cfg.radius_m, cfg.reach_m)
        closeness = self._headings[:, :2] @ desired
        side = np.sign(desired[0] * self._headings[:, 1] - desired[1] * self._headings[:, 0])
        usable = free >= cfg.slide_clearance_m
        if self._side != 0.0:
            usable &= side * self._side >= 0.0
        if not usable.any():
            return None
        k = int(np.argmax(np.where(usable, closeness, -np.inf)))
        if self._side == 0.0:
            self._side = float(side[k])
        speed = min(cfg.slide_speed_mps, speed_bound(float(free[k]), cfg))
        command = self._headings[k] * speed
        command[2] = float(guarded_command[2])
        return guard_command(command, velocity_ned, points_level, cfg, hidden_points)[0]

    def hidden(self, scan_id: int, points_level: np.ndarray, position_ned: np.ndarray) -> np.ndarray:
        """Remember this scan (points_level (M, 3), level frame, seen from position_ned) if it is new, and
        return the remembered points now below the view, relative to position_ned (K, 3) float64."""
        cfg = self.config
        if cfg.memory_scans == 0:
            return np.zeros((0, 3))
        position = np.asarray(position_ned, dtype=float)
        if scan_id != self._last_scan_id:
            self._last_scan_id = scan_id
            level = kernel_input(points_level)
            # Only what is below or above the vehicle and within reach can fall out of view below or
            # above it later; of each, the nearest memory_points.
            kept = []
            for side in (1.0, -1.0):  # below (down > 0), above
                keep, range2 = _beside_within(level, cfg.reach_m * cfg.reach_m, side)
                if keep.shape[0] > cfg.memory_points:
                    keep = keep[np.argpartition(range2, cfg.memory_points - 1)[: cfg.memory_points]]
                kept.append(level[keep].astype(np.float64) + position)
            self._scans = [*self._scans, np.concatenate(kept)][-cfg.memory_scans :]
            self._stack = np.concatenate(self._scans)
        if self._stack.shape[0] == 0:
            return np.zeros((0, 3))
        below2, above2 = math.tan(-cfg.view_bottom_rad) ** 2, math.tan(cfg.view_top_rad) ** 2
        return _out_of_view(self._stack, position, below2, above2, cfg.reach_m * cfg.reach_m)


@jit
def _beside_within(points, reach2, side):
    """The rows of points (M, 3) below the vehicle (side 1: down > 0) or above it (side -1: down < 0)
    within sqrt(reach2) of it, and their squared ranges: (indices (K,) int64, range2 (K,)). The squared
    range in the points' own precision (float32 for a level cloud), x^2 + y^2 + z^2 in this order."""
    indices = np.empty(points.shape[0], dtype=np.int64)
    range2 = np.empty(points.shape[0], dtype=points.dtype)
    count = 0
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        r2 = x * x + y * y + z * z
        indices[count], range2[count] = i, r2  # kept by counting it: no branch to mispredict
        count += (z * side > 0.0) & (r2 <= reach2)
    return indices[:count], range2[:count]


@jit
def _out_of_view(stack, position, below2, above2, reach2):
    """The remembered points stack (K, 3), world frame, relative to position (3,), that lie out of the
    view within sqrt(reach2): below it (down > 0 and down^2 > below2 * horizontal^2) or above it
    (down < 0 and down^2 > above2 * horizontal^2). (J, 3) float64."""
    out = np.empty_like(stack)
    count = 0
    for i in range(stack.shape[0]):
        north, east, down = stack[i, 0] - position[0], stack[i, 1] - position[1], stack[i, 2] - position[2]
        horizontal2 = north * north + east * east
        steep = down * down > (below2 if down > 0.0 else above2) * horizontal2
        out[count, 0], out[count, 1], out[count, 2] = north, east, down
        count += (down != 0.0) & steep & (horizontal2 + down * down <= reach2)
    return out[:count]
