"""The brake guard: a last check on every velocity command a policy makes, against the current cloud.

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

Pure: no clock, no I/O. It reads only the level-frame cloud the decision core has already perceived.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GuardConfig:
    """The brake guard's parameters.

    radius_m: a point is on the path along e when the vehicle's centre would pass within this of it:
    the 0.25 m collision distance plus 5 cm. reaction_s: the time before the vehicle brakes once
    commanded to: PX4's dead time and part of its lag. brake_mps2: the deceleration then (MPC_ACC_HOR).
    margin_m: the distance the stop keeps from the free distance. reach_m: points further than this
    are left out (at 1.5 m/s the bound needs about 1.2 m).
    """

    radius_m: float = 0.30
    reaction_s: float = 0.3
    brake_mps2: float = 2.0
    margin_m: float = 0.1
    reach_m: float = 3.0

    def __post_init__(self) -> None:
        for name in ("radius_m", "brake_mps2", "reach_m"):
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
    if points.shape[0] == 0:
        return math.inf
    along = points @ direction
    lateral2 = np.einsum("ij,ij->i", points, points) - along * along
    ahead = (along > 0.0) & (lateral2 < radius_m * radius_m)
    if not ahead.any():
        return math.inf
    return max(0.0, float(np.min(along[ahead] - np.sqrt(radius_m * radius_m - lateral2[ahead]))))


def speed_bound(free_m: float, config: GuardConfig) -> float:
    """The highest speed (m/s) from which the vehicle stops within free_m - margin_m (see the module)."""
    if math.isinf(free_m):
        return math.inf
    room = max(free_m - config.margin_m, 0.0)
    a, t = config.brake_mps2, config.reaction_s
    return a * (-t + math.sqrt(t * t + 2.0 * room / a))


def guard_command(
    command_ned: np.ndarray, velocity_ned: np.ndarray, points_level: np.ndarray, config: GuardConfig
) -> tuple[np.ndarray, bool]:
    """The command (3,) m/s NED the vehicle may fly, and whether the guard changed it.

    command_ned: the policy's command, already clamped to the vehicle's limits. velocity_ned: the
    measured velocity. points_level: the level-frame cloud (M, 3), metres (origin at the vehicle).
    The bound is applied along the command's direction, then along the velocity's (when either speed is
    above 5 cm/s); each only lowers the component along its direction, so the result is never faster
    than the command."""
    command = np.asarray(command_ned, dtype=float)
    velocity = np.asarray(velocity_ned, dtype=float)
    points = np.asarray(points_level, dtype=float)
    near = points[np.einsum("ij,ij->i", points, points) <= config.reach_m * config.reach_m]
    if near.shape[0] == 0:
        return command.copy(), False
    out = command.copy()
    changed = False
    for vector in (command, velocity):
        speed = float(np.linalg.norm(vector))
        if speed <= 0.05:
            continue
        e = vector / speed
        bound = speed_bound(free_distance(near, e, config.radius_m), config)
        excess = max(float(out @ e), float(velocity @ e)) - bound
        if excess > 0.0:
            out = out - excess * e
            changed = True
    return out, changed
