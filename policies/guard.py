"""The brake guard: a last check on every velocity command a policy makes, against the cloud.

The policies were trained on the `simple` vehicle, which follows a command with a 0.15 s time constant.
PX4's velocity loop with its default gains (MPC_XY_VEL_P_ACC = 1.8, the JSBSim vehicle's) is slower:
about 0.14 s of dead time, then a 0.5 s lag (docs/BENCHMARKS.md). A policy's command is a change of
the last one, at most the acceleration limit times the period, so when a policy decides to brake the
command itself ramps down at 2 m/s^2 and the vehicle follows it a lag later. At 1.5 m/s that adds
about 0.8 m to the stopping distance, and that is how the dual agent hit obstacles on the JSBSim
vehicle: pi_cva had turned or braked in time for the `simple` model, not for PX4.

The guard bounds the speed towards whatever lies on the path, so that the vehicle can always stop short
of it, whatever the policy commands next. For a direction e (that of the command, and that of the
measured velocity), the free distance d is how far a sphere of `radius_m` around the vehicle could move
along e before it touched a point of the cloud; the room is d - margin_m.

The stopping model (measured on the JSBSim vehicle, tests/benchmarks/vehicle_response.py): a command
acts after a dead time T_d, and then the velocity follows it as a first-order lag with an acceleration
limit,

    dv/dt = clip((u(t - T_d) - v) / tau, -A, A),    T_d = 0.18 s, tau = 0.475 s, A = 2 m/s^2.

Along e, from the measured speed v0 and the commands already sent (those that act during the next
T_d: `GuardMemory.issued`), the vehicle flies T_d on what was sent; then the command u the guard sends
now, for one control period T_c; then the brake (full speed away, which the lag saturates at A, counted
at brake_mps2 = 1.6 m/s^2: PX4 limits the norm of the horizontal acceleration, so a command that turns
at the same time takes some of it), until it stops. Its farthest point along e is, in closed form
(`_lag` per piece),

    X(u) = max over the flight of x(t),    x after T_d + T_c, then + v^2 / (2 brake_mps2).

X is also taken for a vehicle quicker than the model (no dead time, lag quick_lag_s = 0.1 s, from v0),
and the larger counts, so that the `simple` vehicle is not moved on by the credit of brakes that the
slow model expects to act during the dead time. The command's component along e becomes the largest
u <= its own with X(u) <= room (bisection: X grows with u); when even the brake does not fit (too late),
the brake. In steady flight (everything sent equal to v) this is the speed bound
v_max(d) = b(-T + sqrt(T^2 + 2 (d - margin) / b)), b = brake_mps2, T = T_d + T_c (`speed_bound`).
Only that component changes: a command to slide past an obstacle, or away from it, passes untouched; a
brake that pushes the command past the speed limit keeps its component along e and loses speed across e.

Moving obstacles (`policies.tracks`): the clusters of successive scans are tracked, each with a
velocity; the points of a moving cluster are added at their predicted positions over the stopping time
(T_d + T_c + |v| / brake_mps2 + 0.5 s, every sweep_step_s), so the guard stops short of where the
obstacle will be, not only of where it is.

The LiDAR sees 30 degrees above and below the horizon, so what is just below the vehicle (the top of
a box it flies over) or just above it (the top bar of a gate it flies through) is out of its view: the
guard would let it descend or climb onto it. `GuardMemory` keeps the points below and above the vehicle
from the last scans (in the world frame), and the guard reads those that have fallen out of view below
the current scan's lower edge or above its upper edge along with the current cloud.

Pure: no clock, no I/O. It reads the level-frame clouds the decision core has already perceived.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from perception.jit import jit
from perception.level import kernel_input
from policies.tracks import Tracker, TrackerConfig, swept_points


@dataclass(frozen=True)
class GuardConfig:
    """The brake guard's parameters.

    radius_m: a point is on the path along e when the vehicle's centre would pass within this of it:
    the 0.25 m collision distance plus 5 cm.
    The stopping model (module docstring), measured on the JSBSim vehicle under PX4's cascade with its
    default gains (tests/benchmarks/vehicle_response.py, docs/BENCHMARKS.md): dead_time_s: how long a
    new command takes to act (0.18 s horizontally; the vertical axis is faster, 0.02 s, and the model
    uses the horizontal figures along every direction, which is conservative there). lag_s: the
    first-order lag's time constant after it (0.475 s; 1 / MPC_XY_VEL_P_ACC = 0.56 s). accel_mps2: the
    lag's acceleration limit (MPC_ACC_HOR, 2.0 m/s^2 measured). quick_lag_s: the quickest vehicle the
    guard allows for as well (no dead time, this lag: the `simple` model has 0.15 s), so that it is not
    moved on by the credit of brakes that the slow model expects to act during the dead time.
    brake_mps2: the deceleration the model counts on once it brakes (a command of full speed away):
    MPC_ACC_HOR less a share, because PX4 limits the norm of the horizontal acceleration, so that a
    command that also turns takes some
    of it. period_s: the control period: the guard's next command comes this much later, so the one it
    sends now is flown for that long before it can brake. margin_m: the distance the stop keeps from the
    free distance. reach_m: points further than this are left out (at 1.5 m/s the stop needs about
    1.1 m). max_speed_mps: the brake's command (the vehicle's speed limit; `apply_guard` passes the
    mission's).
    memory_scans: how many past scans the memory of points below and above the vehicle keeps (1 s at
    the paper's 10 Hz); 0 keeps none. memory_points: the most points kept of one scan on each side, the
    nearest (a box top within reach at 8 cm is a few hundred voxels; this bounds the guard's cost on
    clutter). view_bottom_rad, view_top_rad: the current scan's lower and upper edges: remembered points
    below the one or above the other (as seen from the vehicle now) are added to the cloud, with a few
    degrees of overlap inside the LiDAR's +-30 deg.
    tracks: the tracker of moving clusters (policies.tracks), or None to treat every point as static.
    sweep_step_s: the spacing in time of the predicted positions of a moving cluster's points over the
    stopping time (at 0.35 m/s, 0.2 s is 7 cm, under a voxel).

    The slide (see `GuardMemory.slide`): stuck_steps: after this many consecutive steps in which the
    guard cut the command while the vehicle's horizontal speed was under stuck_speed_mps, it steers
    round instead (25 steps: 1 s at 25 Hz); 0 never. A step whose command passes does not break the
    count, nor end a slide, unless pass_steps of them come in a row or the vehicle moves (at a
    standstill the envelope lets a period of the command through every few steps). slide_steps: the
    longest a slide lasts before the policy's own (guarded) command is flown again. slide_clearance_m:
    a heading is free when the free distance along it is at least this. slide_speed_mps: the slide's
    speed, at most (the bound along the heading caps it too). slide_headings: the horizontal headings
    tried, evenly spaced.
    """

    radius_m: float = 0.30
    dead_time_s: float = 0.18
    lag_s: float = 0.475
    quick_lag_s: float = 0.1
    accel_mps2: float = 2.0
    brake_mps2: float = 1.6
    period_s: float = 0.04
    margin_m: float = 0.1
    reach_m: float = 3.0
    max_speed_mps: float = 1.5
    memory_scans: int = 10
    memory_points: int = 1000
    view_bottom_rad: float = math.radians(-25.0)
    view_top_rad: float = math.radians(25.0)
    tracks: TrackerConfig | None = field(default_factory=TrackerConfig)
    sweep_step_s: float = 0.2
    stuck_steps: int = 25
    stuck_speed_mps: float = 0.15
    pass_steps: int = 3
    slide_steps: int = 25
    slide_clearance_m: float = 0.8
    slide_speed_mps: float = 0.5
    slide_headings: int = 36

    def __post_init__(self) -> None:
        if self.stuck_steps < 0 or self.slide_steps < 1 or self.slide_headings < 4 or self.pass_steps < 1:
            raise ValueError(
                f"GuardConfig: need stuck_steps >= 0, slide_steps >= 1, slide_headings >= 4 and pass_steps >= 1, "
                f"got {self.stuck_steps}, {self.slide_steps}, {self.slide_headings}, {self.pass_steps}"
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
        for name in (
            "radius_m",
            "lag_s",
            "quick_lag_s",
            "accel_mps2",
            "brake_mps2",
            "period_s",
            "reach_m",
            "max_speed_mps",
            "sweep_step_s",
            "stuck_speed_mps",
            "slide_clearance_m",
            "slide_speed_mps",
        ):
            value = getattr(self, name)
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"GuardConfig: {name} must be positive and finite, got {value}")
        for name in ("dead_time_s", "margin_m"):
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


def _lag(v: float, c: float, duration: float, lag_s: float, accel: float) -> tuple[float, float, float]:
    """The model's lag, dv/dt = clip((c - v) / lag_s, -accel, accel), for `duration` s from speed v
    (m/s) towards the command c, exactly: (speed, displacement, the largest displacement on the way)."""
    x, x_max = 0.0, 0.0
    error = c - v
    if abs(error) > accel * lag_s:  # saturated: a straight ramp, until the error is accel * lag_s
        a = math.copysign(accel, error)
        t = min(duration, (abs(error) - accel * lag_s) / accel)
        if v > 0.0 > v + a * t:  # turns back: the farthest point is where the speed crosses 0
            x_max = max(x_max, -v * v / (2.0 * a))
        x += v * t + 0.5 * a * t * t
        v += a * t
        duration -= t
        x_max = max(x_max, x)
    if duration > 0.0:  # exponential: v(t) = c + (v - c) exp(-t / lag_s)
        decay = math.exp(-duration / lag_s)
        v_end = c + (v - c) * decay
        if v > 0.0 > v_end:
            t0 = lag_s * math.log((v - c) / -c)
            x_max = max(x_max, x + c * t0 + (v - c) * lag_s * (1.0 - math.exp(-t0 / lag_s)))
        x += c * duration + (v - c) * lag_s * (1.0 - decay)
        v = v_end
        x_max = max(x_max, x)
    return v, x, x_max


def _brake_extent(v: float, x: float, x_max: float, config: GuardConfig) -> float:
    """How far the vehicle gets at most, from speed v at displacement x (the largest so far x_max),
    once it brakes at brake_mps2."""
    return max(x_max, x + v * v / (2.0 * config.brake_mps2)) if v > 0.0 else x_max


def pipeline_state(speed_mps: float, issued: list[tuple[float, float]], config: GuardConfig):
    """Speed, displacement and largest displacement along a direction after the dead time, under the
    commands already sent: issued [(time s relative to now, <= 0; command along the direction m/s), ...],
    oldest first. A command sent at s acts from s + dead_time_s until the next one acts; before the
    first one known (a new flight), the vehicle's own speed stands for the command."""
    dead = config.dead_time_s
    v, x, x_max = speed_mps, 0.0, 0.0
    t = 0.0  # the model's time from now
    command = speed_mps
    for sent_s, value in issued:
        end = min(sent_s + dead, dead)  # the command before this one acts until then
        if end > t:
            v, dx, dmax = _lag(v, command, end - t, config.lag_s, config.accel_mps2)
            x_max, x, t = max(x_max, x + dmax), x + dx, end
        command = value
    if dead > t:
        v, dx, dmax = _lag(v, command, dead - t, config.lag_s, config.accel_mps2)
        x_max, x = max(x_max, x + dmax), x + dx
    return v, x, x_max, speed_mps


def stop_extent(state: tuple[float, float, float, float], command_mps: float, config: GuardConfig) -> float:
    """The farthest the vehicle gets along a direction (m) when the command along it (m/s) is sent now,
    flown for period_s, and the brake comes next: state is `pipeline_state`'s (after the dead time).
    The larger of that and the same without the dead time and with the lag quick_lag_s (the command
    flown at once, from the speed now): a vehicle quicker than the model (the `simple` one) must not
    move on the credit of brakes the model expects to act during the dead time."""
    v, x, x_max, v_now = state
    v, dx, dmax = _lag(v, command_mps, config.period_s, config.lag_s, config.accel_mps2)
    slow = _brake_extent(v, x + dx, max(x_max, x + dmax), config)
    v, dx, dmax = _lag(v_now, command_mps, config.period_s, config.quick_lag_s, config.accel_mps2)
    return max(slow, _brake_extent(v, dx, dmax, config))


def bounded_command(
    state: tuple[float, float, float, float],
    command_mps: float,
    room_m: float,
    config: GuardConfig,
    brake_mps: float | None = None,
) -> float:
    """The largest command along a direction, at most command_mps and at least -brake_mps (the brake:
    full speed away, config.max_speed_mps unless given), whose `stop_extent` stays within room_m;
    -brake_mps when none does (too late: the hardest brake)."""
    if stop_extent(state, command_mps, config) <= room_m:
        return command_mps
    low = -(config.max_speed_mps if brake_mps is None else brake_mps)
    if command_mps <= low or stop_extent(state, low, config) > room_m:
        return min(command_mps, low)
    high = command_mps
    for _ in range(24):  # the extent grows with the command: bisect, to 1e-7 m/s of 3 m/s
        mid = 0.5 * (low + high)
        if stop_extent(state, mid, config) <= room_m:
            low = mid
        else:
            high = mid
    return low


def speed_bound(free_m: float, config: GuardConfig) -> float:
    """The highest steady speed (m/s; commanded and flown) from which the vehicle stops within
    free_m - margin_m: it flies on for dead_time_s + period_s, then brakes at brake_mps2."""
    if math.isinf(free_m):
        return math.inf
    room = max(free_m - config.margin_m, 0.0)
    a, t = config.brake_mps2, config.dead_time_s + config.period_s
    return a * (-t + math.sqrt(t * t + 2.0 * room / a))


def guard_command(
    command_ned: np.ndarray,
    velocity_ned: np.ndarray,
    points_level: np.ndarray,
    config: GuardConfig,
    hidden_points: np.ndarray | None = None,
    issued: list[tuple[float, np.ndarray]] | None = None,
    max_speed_mps: float | None = None,
) -> tuple[np.ndarray, bool]:
    """The command (3,) m/s NED the vehicle may fly, and whether the guard changed it.

    command_ned: the policy's command, already clamped to the vehicle's limits. velocity_ned: the
    measured velocity. points_level: the level-frame cloud (M, 3), metres (origin at the vehicle);
    hidden_points: remembered points out of its view and the predicted points of moving clusters, in
    the same frame (GuardMemory.hidden). issued: the commands sent within the last dead time, [(time s
    relative to now, command (3,) NED m/s), ...] oldest first (GuardMemory.issued); None: none known.
    The bound is applied along the command's direction, then along the velocity's (when either speed is
    above 5 cm/s); each only lowers the component along its direction (down to the brake, -max_speed_mps
    along it), so the result is never faster towards a point than the command. max_speed_mps: the
    speed limit (config.max_speed_mps unless given): the brake's speed, and a result that the brake
    pushed past it keeps its component along the last direction that bound it and loses speed across
    it instead (the brake first; the norm clamp would weaken it)."""
    command = np.asarray(command_ned, dtype=float)
    limit = config.max_speed_mps if max_speed_mps is None else float(max_speed_mps)
    velocity = np.asarray(velocity_ned, dtype=float)
    speeds = [float(np.linalg.norm(command)), float(np.linalg.norm(velocity))]
    if max(speeds) <= 0.05:
        return command.copy(), False
    # Only points within reach can bind: a point at range r is at least r - 2 radius_m away along any
    # direction it is on, and no stop from the speed limit needs more than margin_m plus the steady stop
    # from the fastest speed in play (the velocity, the command, those in the pipeline).
    s = max([*speeds, *(float(np.linalg.norm(c)) for _, c in issued or ())])
    t = config.dead_time_s + config.period_s
    reach_m = 2.0 * config.radius_m + config.margin_m + s * t + s * s / (2.0 * config.brake_mps2) + 0.1
    reach_m = min(reach_m, config.reach_m)
    directions = np.array([v / speed for v, speed in zip((command, velocity), speeds, strict=True) if speed > 0.05])
    free_m = _free_along(points_level, hidden_points, directions, config.radius_m, reach_m)
    out = command.copy()
    changed = False
    for e, free in zip(directions, free_m, strict=True):
        if math.isinf(free):
            continue
        room = max(float(free) - config.margin_m, 0.0)
        along = [(sent_s, float(c @ e)) for sent_s, c in issued or ()]
        state = pipeline_state(float(velocity @ e), along, config)
        wanted = float(out @ e)
        allowed = bounded_command(state, wanted, room, config, limit)
        if allowed < wanted:
            out = out - (wanted - allowed) * e
            changed = True
            binding = e
    if changed and float(out @ out) > limit * limit:
        along = float(out @ binding)
        across = out - along * binding
        room2 = max(limit * limit - along * along, 0.0)
        norm2 = float(across @ across)
        out = along * binding + (across * math.sqrt(room2 / norm2) if norm2 > room2 else across)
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
        self._sent: list[tuple[float, np.ndarray]] = []  # (time s, command NED m/s) sent, the newest last
        self.tracker = Tracker(config.tracks) if config.tracks is not None else None
        self._scan_time_s = 0.0  # the capture time of the scan the tracker last saw
        self._stuck = 0  # consecutive steps the guard has held the vehicle still
        self._passed = 0  # consecutive steps the policy's command passed the guard
        self.max_speed_mps = config.max_speed_mps  # the mission's limit (apply_guard sets it)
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
        issued: list[tuple[float, np.ndarray]] | None = None,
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
        standing = math.hypot(float(velocity_ned[0]), float(velocity_ned[1])) < cfg.stuck_speed_mps
        self._passed = 0 if changed else self._passed + 1
        if self._passed >= cfg.pass_steps or (not changed and not standing):
            # The policy's own command passes (for pass_steps in a row: at a standstill the envelope lets
            # one step of a command through every other step, which is not the end of a standoff).
            self._stuck, self._slide_left, self._side = 0, 0, 0.0
            return guarded_command, changed
        if self._slide_left == 0:
            self._stuck = self._stuck + 1 if standing and (changed or self._stuck > 0) else 0
            if self._stuck < cfg.stuck_steps:
                return guarded_command, changed
            self._stuck, self._slide_left, self._side = 0, cfg.slide_steps, 0.0
        self._slide_left -= 1
        command = self._slide_command(
            policy_command, guarded_command, velocity_ned, points_level, hidden_points, issued
        )
        return (guarded_command, changed) if command is None else (command, True)

    def _slide_command(self, policy_command, guarded_command, velocity_ned, points_level, hidden_points, issued):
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
        return guard_command(command, velocity_ned, points_level, cfg, hidden_points, issued, self.max_speed_mps)[0]

    def sent(self, t_s: float, command_ned: np.ndarray) -> None:
        """Note the command sent at t_s (s): the stopping model's pipeline (`issued`)."""
        keep = self.config.dead_time_s + 2.0 * self.config.period_s
        self._sent = [(t, c) for t, c in self._sent if t >= t_s - keep and t < t_s] + [
            (float(t_s), np.array(command_ned, dtype=float))
        ]

    def issued(self, t_s: float) -> list[tuple[float, np.ndarray]]:
        """The commands sent that still act within the dead time from t_s: [(time relative to t_s, <= 0,
        command (3,) NED m/s), ...], oldest first: the one acting at t_s (sent at or before
        t_s - dead_time_s) and those sent since."""
        dead = self.config.dead_time_s
        # Only what was sent within the dead time and two periods: after a gap (the flight process
        # held, or did not step the Brain), the last command noted is no longer what the vehicle flies,
        # and the vehicle's own speed stands for it (pipeline_state).
        oldest = t_s - dead - 2.0 * self.config.period_s
        out = [(t - t_s, c) for t, c in self._sent if oldest <= t <= t_s]
        while len(out) > 1 and out[1][0] <= -dead:
            out = out[1:]
        return out

    def moving_points(self, t_s: float, position_ned: np.ndarray, velocity_ned: np.ndarray) -> np.ndarray:
        """The moving clusters' points where they will be over the stopping time from t_s (relative to
        position_ned, (K, 3) float64; none without a tracker). The stopping time: the dead time, a
        period and the brake from the vehicle's speed, plus half a second for the cluster to be seen
        moving again."""
        if self.tracker is None:
            return np.zeros((0, 3))
        moving = self.tracker.moving()
        if not moving:
            return np.zeros((0, 3))
        cfg = self.config
        speed = float(np.linalg.norm(velocity_ned))
        horizon = cfg.dead_time_s + cfg.period_s + speed / cfg.brake_mps2 + 0.5
        return swept_points(moving, self._scan_time_s, t_s, position_ned, horizon, cfg.sweep_step_s)

    def hidden(
        self,
        scan_id: int,
        points_level: np.ndarray,
        position_ned: np.ndarray,
        scan_time_s: float | None = None,
        velocity_ned: np.ndarray | None = None,
    ) -> np.ndarray:
        """Remember this scan (points_level (M, 3), level frame, seen from position_ned) if it is new, and
        return the remembered points now below the view, relative to position_ned (K, 3) float64.
        scan_time_s: the scan's capture time; with it, a new scan also updates the tracker of moving
        clusters (`moving_points`), with the vehicle's velocity_ned (for the view's drift)."""
        cfg = self.config
        position = np.asarray(position_ned, dtype=float)
        if scan_id != self._last_scan_id and self.tracker is not None and scan_time_s is not None:
            self.tracker.update(points_level, position, float(scan_time_s), velocity_ned)
            self._scan_time_s = float(scan_time_s)
        if cfg.memory_scans == 0:
            self._last_scan_id = scan_id
            return np.zeros((0, 3))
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
