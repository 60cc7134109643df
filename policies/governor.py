"""The deviation governor: no further from the reference than the obstacles make the vehicle go.

M_dev, the largest distance from the reference, is set by how far a detour swings out. pi_cva steers
away from what it sees until the switch's look-ahead hands control back, and it hands back with the
vehicle still moving outwards; at the 2 m/s^2 limit that outward speed alone carries the vehicle
another 0.2-0.3 m out (docs/RESULTS.md, "How M_dev came under the paper"). pi_cva also climbs round
5 m boxes that no climb can clear. The governor bounds the command's speed *away from the reference*
by what the obstacles still require.

Each step, in the plane normal to the reference at the vehicle's nearest point (the cross-section):

- c is the vehicle's offset from the reference, split into its horizontal part and its vertical part;
  each part of at least `min_offset_m` gives an outward direction u (none while on the line: the
  governor never picks a side).
- The obstacles are the cloud's points whose position along the reference lies within `behind_m`
  behind and `ahead_m` ahead of the vehicle, projected into the cross-section. The path ahead is
  *clear* at a cross-section position when every one of them lies at least `pass_radius_m` from it:
  flying parallel to the reference from there passes everything within the window by that much.
- If the path is clear where the vehicle is, no outward motion is needed: the room left along each u
  is 0. Otherwise the detour goes the shorter way: the room along the u whose move clears the path
  soonest (exact: each point blocks an interval of moves) is that move, and along the other u it is 0.
  So no climb round a 5 m box that a step sideways passes. The LiDAR's +-30 deg makes a tall obstacle
  close by look shorter than it is (its top and bottom are out of view), so a climb can look as if it
  cleared it; the shorter way is then nearly always the sideways one. When no move within `search_m`
  clears the path, the governor leaves the command alone.
- The command's component along u is lowered to the speed from which the vehicle stops within the
  room, v(d) = a (-T + sqrt(T^2 + 2 d / a)) (the brake guard's bound: policies.guard), so that the
  detour ends where it clears and no further.

Only outward components are lowered: a command towards the reference, or along it, passes untouched,
and the brake guard still bounds every command towards what lies on its path afterwards. The
governor never steers into an obstacle it can see: it only removes motion that is not needed to pass
everything within the window by `pass_radius_m`.

This is not the paper's method: it is a bound on the policies' commands, like the guard. Pure: no
clock, no I/O; it reads the level-frame cloud the decision core has already perceived.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from perception.jit import jit

_DOWN = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class GovernorConfig:
    """The deviation governor's parameters.

    pass_radius_m: the clearance the parallel path must keep from every point in the window, metres
    (the 0.25 m collision distance plus a margin). ahead_m, behind_m: the window along the reference,
    metres ahead of and behind the vehicle's nearest point. search_m: the farthest outward move tried.
    reaction_s, decel_mps2: the stopping model of the bound: a reaction time (PX4's dead time and part of
    its lag) and MPC_ACC_HOR. It was the brake guard's model; the guard now has a measured one of its own
    (policies.guard), and the governor keeps this simpler one, which its figures were measured with.
    min_offset_m: an offset part shorter than this gives no direction.

    The release (see `GovernorMemory`): after stuck_steps steps in which the vehicle's nearest point on
    the reference got no stuck_progress_m further than it had been, the governor stands aside for
    release_steps steps and then until pi_trt has control again, so that it never holds the vehicle
    where the policies alone move on (75 steps: 3 s at 25 Hz; then at least 2 s).
    """

    pass_radius_m: float = 0.35
    ahead_m: float = 1.5
    behind_m: float = 0.5
    search_m: float = 2.0
    reaction_s: float = 0.3
    decel_mps2: float = 2.0
    min_offset_m: float = 0.05
    stuck_progress_m: float = 0.5
    stuck_steps: int = 75
    release_steps: int = 50

    def __post_init__(self):
        for name in ("pass_radius_m", "ahead_m", "search_m", "decel_mps2", "min_offset_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"GovernorConfig.{name} must be a finite number > 0, got {value}")
        for name in ("behind_m", "reaction_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"GovernorConfig.{name} must be a finite number >= 0, got {value}")
        if not (math.isfinite(self.stuck_progress_m) and self.stuck_progress_m > 0.0):
            raise ValueError(f"GovernorConfig.stuck_progress_m must be finite and > 0, got {self.stuck_progress_m}")
        for name in ("stuck_steps", "release_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"GovernorConfig.{name} must be an integer >= 0, got {value!r}")


class GovernorMemory:
    """The governor's state across one flight's steps: the release when the vehicle makes no progress.

    A bound on outward speed cannot stop a vehicle by itself, but beside an obstacle it can leave next to
    nothing of a command that is mostly outward (pi_cva backing away from a box beside a path that is
    clear straight ahead, while the switch still sees pi_trt's way back as blocked), step after step, and
    hold the vehicle until the time limit where pi_cva alone moves on (seeds 6013 and 6031 of the paper's
    clutter; 7015 of its validation set, where pi_cva swings from side to side in front of a box).

    So the memory keeps the furthest arc length of the vehicle's nearest reference point so far. When
    stuck_steps steps pass without it growing by stuck_progress_m, the governor stands aside for
    release_steps steps, and after those until pi_trt next has control (the end of that detour). A
    release of a fixed 2 s left the vehicle cycling: out while released, back when governed. The rejoin
    point's cap stays: lifting it too sent the vehicle in the warehouse back across its U (the failure
    the cap is for). stuck_steps = 0 never releases."""

    def __init__(self, config: GovernorConfig):
        self.config = config
        self.furthest_m = -math.inf
        self.steps_without_progress = 0
        self.release_left = 0
        self.releases = 0

    @property
    def released(self) -> bool:
        """Whether the governor stands aside this step."""
        return self.release_left > 0

    def note(self, arc_m: float, acting: str) -> None:
        """Record one step a policy flew: the arc length of the vehicle's nearest reference point, metres,
        and the policy that acted (trt or cva)."""
        cfg = self.config
        if arc_m >= self.furthest_m + cfg.stuck_progress_m:  # progress (a NaN never is)
            self.furthest_m = arc_m
            self.steps_without_progress = 0
        else:
            self.steps_without_progress += 1
        if self.release_left > 0:
            if self.release_left > 1 or acting != "trt":
                self.release_left = max(self.release_left - 1, 1)
            else:
                self.release_left = 0
            return
        if cfg.stuck_steps > 0 and self.steps_without_progress >= cfg.stuck_steps:
            self.steps_without_progress = 0
            self.release_left = cfg.release_steps
            self.releases += 1


def stopping_speed(room_m: float, config: GovernorConfig) -> float:
    """The speed from which the vehicle stops within room_m: a(-T + sqrt(T^2 + 2 d / a)), 0 for d <= 0."""
    a, t = config.decel_mps2, config.reaction_s
    return a * (-t + math.sqrt(t * t + 2.0 * max(room_m, 0.0) / a))


@jit
def _blocking_intervals(points, start, direction, radius_m, lo_out, hi_out):
    """The open intervals of moves s that bring start + s * direction within radius_m of each point,
    those that end after 0, into lo_out, hi_out; returns how many. Per point, as numpy would:
    w = p - start, b = w . u, disc = b^2 - |w|^2 + r^2, and s = b -+ sqrt(disc) where disc > 0."""
    k = 0
    r2 = radius_m * radius_m
    for i in range(points.shape[0]):
        wx = points[i, 0] - start[0]
        wy = points[i, 1] - start[1]
        wz = points[i, 2] - start[2]
        b = wx * direction[0] + wy * direction[1] + wz * direction[2]
        disc = b * b - (wx * wx + wy * wy + wz * wz) + r2
        if disc > 0.0:
            root = np.sqrt(disc)
            hi = b + root
            if hi > 0.0:  # an interval wholly behind the start blocks nothing
                lo_out[k] = b - root
                hi_out[k] = hi
                k += 1
    return k


@jit
def _cross_section(points_rel, offset, tangent, behind_m, ahead_m, out):
    """The points (relative to the vehicle) whose position along the reference, measured from the
    vehicle's nearest reference point, lies within (-behind_m, ahead_m), projected into the cross-section
    (relative to that reference point), into out; returns how many."""
    k = 0
    for i in range(points_rel.shape[0]):
        px = points_rel[i, 0] + offset[0]
        py = points_rel[i, 1] + offset[1]
        pz = points_rel[i, 2] + offset[2]
        along = px * tangent[0] + py * tangent[1] + pz * tangent[2]
        if along > -behind_m and along < ahead_m:
            out[k, 0] = px - along * tangent[0]
            out[k, 1] = py - along * tangent[1]
            out[k, 2] = pz - along * tangent[2]
            k += 1
    return k


def smallest_clear_move(points: np.ndarray, start: np.ndarray, direction: np.ndarray, radius_m: float) -> float:
    """The smallest s >= 0 such that every point (K, 3) lies at least radius_m from start + s * direction
    (direction a unit vector): 0 when start is already clear. A point w = p - start blocks the open
    interval of s where |w - s u| < r, s = u.w -+ sqrt((u.w)^2 - |w|^2 + r^2); the answer is the first s
    at or after 0 that no interval covers."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    lo = np.empty(len(points))
    hi = np.empty(len(points))
    k = _blocking_intervals(
        points, np.asarray(start, dtype=np.float64), np.asarray(direction, dtype=np.float64), float(radius_m), lo, hi
    )
    if k == 0:
        return 0.0
    order = np.argsort(lo[:k], kind="stable")
    lo, hi = lo[:k][order], hi[:k][order]
    # The sweep: s starts at 0, and every interval that opens before s pushes s to its end. So the
    # answer is the first reach max(0, max hi before j) that interval j does not open before.
    reach = np.maximum(np.concatenate(([0.0], np.maximum.accumulate(hi)[:-1])), 0.0)
    gap = np.flatnonzero(lo >= reach)
    return float(reach[gap[0]]) if len(gap) else float(max(hi.max(), 0.0))


def govern(
    command: np.ndarray,
    offset: np.ndarray,
    tangent: np.ndarray,
    points_rel: np.ndarray,
    config: GovernorConfig,
    target_rel: np.ndarray | None = None,
) -> tuple[np.ndarray, bool]:
    """The governed command, and whether the governor lowered it.

    command (3,): the velocity command, NED. offset (3,): the vehicle minus its nearest reference point.
    tangent (3,): the reference's unit tangent there. points_rel (K, 3): the cloud's points relative to
    the vehicle in the level, NED-aligned frame (the decision core's level cloud). target_rel (3,): where
    the acting policy is heading, relative to the vehicle (pi_trt's reference point q(t), pi_cva's
    rejoin point): an outward direction with that target on its side is left alone, since flying there
    is tracking the reference (round a corner of it, or catching up with it), not a detour."""
    t = np.asarray(tangent, dtype=np.float64)
    offset = np.asarray(offset, dtype=np.float64)
    c = offset - (offset @ t) * t  # the offset in the cross-section
    points_rel = np.ascontiguousarray(points_rel, dtype=np.float64)
    cross = np.empty((len(points_rel), 3))
    inside = _cross_section(points_rel, offset, t, float(config.behind_m), float(config.ahead_m), cross)
    if inside == 0:
        return command, False
    cross = cross[:inside]
    # The outward directions: the horizontal and the vertical parts of the offset in the cross-section.
    down = _DOWN - (_DOWN @ t) * t
    norm = float(np.linalg.norm(down))
    if norm > 1e-6:
        down = down / norm
        vertical = (c @ down) * down
        parts = (c - vertical, vertical)
    else:  # a vertical reference: its cross-section is horizontal
        parts = (c,)
    lengths = [float(np.linalg.norm(part)) for part in parts]
    directions = [part / length for part, length in zip(parts, lengths, strict=True) if length >= config.min_offset_m]
    if target_rel is not None:
        directions = [u for u in directions if float(u @ target_rel) <= 0.0]
    if not directions:
        return command, False
    r = config.pass_radius_m
    first = smallest_clear_move(cross, c, directions[0], r)
    if first == 0.0:  # clear where the vehicle is: along every direction alike
        rooms = [0.0] * len(directions)
    else:
        moves = [first] + [smallest_clear_move(cross, c, u, r) for u in directions[1:]]
        shortest = min(moves)
        if shortest > config.search_m:
            return command, False
        rooms = [m if m == shortest else 0.0 for m in moves]
    out = np.array(command, dtype=float)
    changed = False
    for u, room in zip(directions, rooms, strict=True):
        allowed = stopping_speed(room, config)
        outward = float(out @ u)
        if outward > allowed:
            out = out - (outward - allowed) * u
            changed = True
    return out, changed
