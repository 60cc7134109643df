"""A PX4-like cascaded multicopter controller, shared by the SITL's vehicle models.

The cascade is PX4's (v1.14 `mc_pos_control`, `mc_att_control`, `mc_rate_control`, control allocation),
one stage per class or function:

    Setpoint --SetpointTracker--> targets (position | velocity, yaw)
             --position_to_velocity--> velocity setpoint (P, limited)          [MPC_XY_P, MPC_Z_P]
             --VelocityController--> acceleration setpoint (PID, limited)     [MPC_*_VEL_*_ACC]
             --acceleration_to_thrust--> specific-force vector, tilt-limited  [MPC_TILTMAX_AIR]
             --body_z_to_quaternion--> attitude setpoint (with yaw)
             --AttitudeController--> body-rate setpoint (P)                   [MC_ROLL_P ...]
             --RateController--> normalised torque (PID)                      [MC_ROLLRATE_* ...]
             --QuadXMixer--> four motor thrusts (N), saturated                [CA_ROTOR*]

The simple model uses only the first two stages (it tracks the velocity setpoint with a first-order lag);
the JSBSim model flies the whole cascade. All vectors are PX4 local NED (m, m/s, m/s^2), body frame FRD,
quaternions Hamilton (w, x, y, z) body-to-NED, as in `perception/frames.py`.

The first stages also come as `*_xyz` functions on plain floats (a vector is a tuple of its components),
for the simple model, which steps them a few thousand times a simulated minute and where numpy's cost
per call on a 3-vector was most of its time. The array functions are these float functions applied to
an array's elements, so both give the same numbers bit for bit: the same IEEE operations in the same
order, and the norms through numpy's dot (`vector_norm`), as np.linalg.norm computes them.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from perception.frames import quat_multiply, quat_wxyz_to_matrix, wrap_pi
from sitl.vehicle import Limits, Setpoint

GRAVITY_MPS2 = 9.80665  # standard gravity, as JSBSim and PX4 (CONSTANTS_ONE_G)
GRAVITY_NED = np.array([0.0, 0.0, GRAVITY_MPS2])

Vec3 = tuple[float, float, float]  # a vector of the float path: its three components
_NO_SETPOINT = Setpoint()  # what a missing setpoint means: nothing commanded


# ---- float helpers ------------------------------------------------------------------------------------


def vector_norm(*components: float) -> float:
    """Euclidean norm of the vector with these components: the same number as np.linalg.norm of it.

    np.linalg.norm takes the square root of numpy's dot, which BLAS may compute with fused multiply-adds,
    so a sum of squares in Python can differ from it in the last bit; this goes through the same dot."""
    v = np.array(components, dtype=float)
    return math.sqrt(v.dot(v))


def nan_to_num(x: float) -> float:
    """np.nan_to_num of one float: NaN is 0, +-inf the largest finite float of that sign."""
    if math.isfinite(x):
        return x
    if math.isnan(x):
        return 0.0
    return sys.float_info.max if x > 0.0 else -sys.float_info.max


def clip(x: float, lo: float, hi: float) -> float:
    """np.clip of one number, as numpy's clip does it (a NaN stays NaN; on ties the bound is returned), but
    without its cost for a Python float; other types (numpy scalars: their precision) go to np.clip."""
    if type(x) is not float:
        return float(np.clip(x, lo, hi))
    if x == x:
        x = x if x > lo else lo
        if x == x:
            x = x if x < hi else hi
    return float(x)


# ---- parameters ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PositionGains:
    """Position loop: a proportional gain from position error (m) to velocity (m/s)."""

    xy_p: float = 0.95  # MPC_XY_P, 1/s
    z_p: float = 1.0  # MPC_Z_P, 1/s


@dataclass(frozen=True)
class VelocityGains:
    """Velocity loop: PID from velocity error (m/s) to acceleration (m/s^2). PX4 v1.14 defaults."""

    xy_p: float = 1.8  # MPC_XY_VEL_P_ACC, 1/s
    xy_i: float = 0.4  # MPC_XY_VEL_I_ACC, 1/s^2
    xy_d: float = 0.2  # MPC_XY_VEL_D_ACC, dimensionless
    z_p: float = 4.0  # MPC_Z_VEL_P_ACC, 1/s
    z_i: float = 2.0  # MPC_Z_VEL_I_ACC, 1/s^2
    z_d: float = 0.0  # MPC_Z_VEL_D_ACC, dimensionless
    integral_max_mps2: float = 4.0  # bound of each integrator's contribution (PX4 bounds it by the thrust range)


@dataclass(frozen=True)
class AttitudeGains:
    """Attitude loop: P from attitude error (rad) to body rate (rad/s), with rate limits."""

    roll_p: float = 6.5  # MC_ROLL_P, 1/s
    pitch_p: float = 6.5  # MC_PITCH_P, 1/s
    yaw_p: float = 2.8  # MC_YAW_P, 1/s
    yaw_weight: float = 0.4  # MC_YAW_WEIGHT: how much of the yaw error is corrected together with the tilt
    roll_rate_max_rad_s: float = math.radians(220.0)  # MC_ROLLRATE_MAX
    pitch_rate_max_rad_s: float = math.radians(220.0)  # MC_PITCHRATE_MAX
    yaw_rate_max_rad_s: float = math.radians(200.0)  # MC_YAWRATE_MAX


@dataclass(frozen=True)
class RateGains:
    """Body-rate loop: PID from rate error (rad/s) to PX4's normalised torque ([-1, 1] per axis)."""

    roll_p: float = 0.15  # MC_ROLLRATE_P
    roll_i: float = 0.2  # MC_ROLLRATE_I
    roll_d: float = 0.003  # MC_ROLLRATE_D
    pitch_p: float = 0.15  # MC_PITCHRATE_P
    pitch_i: float = 0.2  # MC_PITCHRATE_I
    pitch_d: float = 0.003  # MC_PITCHRATE_D
    yaw_p: float = 0.2  # MC_YAWRATE_P
    yaw_i: float = 0.1  # MC_YAWRATE_I
    yaw_d: float = 0.0  # MC_YAWRATE_D
    integral_limit: tuple[float, float, float] = (0.3, 0.3, 0.3)  # MC_RR_INT_LIM, MC_PR_INT_LIM, MC_YR_INT_LIM

    @property
    def p(self) -> np.ndarray:
        return np.array([self.roll_p, self.pitch_p, self.yaw_p])

    @property
    def i(self) -> np.ndarray:
        return np.array([self.roll_i, self.pitch_i, self.yaw_i])

    @property
    def d(self) -> np.ndarray:
        return np.array([self.roll_d, self.pitch_d, self.yaw_d])


@dataclass(frozen=True)
class QuadXGeometry:
    """A quadrotor in X configuration, PX4's motor order and spin directions (CA_ROTOR*).

    Motor i sits at (x, y) in FRD; motors 1 and 2 spin counter-clockwise seen from above, 3 and 4
    clockwise: 1 front-right, 2 rear-left, 3 front-left, 4 rear-right (PX4 "Quadrotor X")."""

    arm_length_m: float = 0.25  # centre to rotor axis
    thrust_max_n: float = 8.0  # per motor, at full command
    thrust_min_n: float = 0.2  # per motor, armed idle (PX4 keeps the motors spinning: PWM_MAIN_MIN)
    moment_ratio_m: float = 0.05  # rotor drag torque / thrust (CA_ROTORn_KM), m
    motor_time_constant_s: float = 0.03  # first-order lag of a rotor's thrust

    @property
    def rotor_xy_frd_m(self) -> np.ndarray:
        """(4, 2) rotor positions in the body frame (x forward, y right), PX4 order."""
        d = self.arm_length_m / math.sqrt(2.0)
        return np.array([[d, d], [-d, -d], [d, -d], [-d, d]])

    @property
    def spin_ccw(self) -> np.ndarray:
        """(4,) +1 for counter-clockwise (seen from above), -1 for clockwise."""
        return np.array([1.0, 1.0, -1.0, -1.0])

    @property
    def effectiveness(self) -> np.ndarray:
        """(4, 4) matrix from motor thrusts (N) to [collective thrust N, roll, pitch, yaw torque N*m].

        A thrust T at (x, y) pushes along -z (FRD): torque r x F = (-y T, x T, 0). A counter-clockwise
        rotor's drag turns the body clockwise seen from above, which is +yaw about the down axis."""
        xy = self.rotor_xy_frd_m
        return np.vstack([np.ones(4), -xy[:, 1], xy[:, 0], self.moment_ratio_m * self.spin_ccw])

    @property
    def torque_authority_nm(self) -> np.ndarray:
        """(3,) the torque (N*m) that PX4's normalised torque 1.0 stands for, per axis.

        PX4 normalises its allocation matrix (ControlAllocationPseudoInverse): a roll or pitch torque of
        1 moves each motor by 1/sqrt(2) of its thrust range, a yaw torque of 1 by the whole range. The
        rate gains (MC_*RATE_P ...) act on these units."""
        thrust_range = self.thrust_max_n - self.thrust_min_n
        arms = np.abs(self.effectiveness[1:, :]).sum(axis=1)
        return arms * thrust_range * np.array([1.0 / math.sqrt(2.0), 1.0 / math.sqrt(2.0), 1.0])


# ---- stage 0: the setpoint as the controller sees it ------------------------------------------------


@dataclass
class Targets:
    """What one control step aims at: a position (or None: pure velocity), a velocity (feed-forward with a
    position, the setpoint without), a yaw (rad) and its feed-forward rate (rad/s)."""

    position_ned: np.ndarray | None
    velocity_ned: np.ndarray
    yaw_rad: float
    yaw_rate_rad_s: float


@dataclass
class SetpointTracker:
    """Turns the SITL's `Setpoint` into this step's `Targets`, as PX4's flight task does.

    - position given: go there (velocity, if given, is feed-forward);
    - velocity only: fly it (no altitude hold);
    - nothing: hold the position where the vehicle was when the setpoints stopped (hover);
    - a position on (or below) the ground is a landing: the target is put `land_depth_m` below the ground
      so that the vehicle keeps descending until it touches, instead of creeping up to z = 0 forever;
    - yaw: slewed towards the commanded yaw at no more than Limits.yaw_rate_max_rad_s (MPC_YAWRAUTO_MAX);
      a yaw rate is integrated; neither holds the last yaw setpoint.
    NaN means "not commanded", as in PX4's trajectory_setpoint: a NaN yaw or yaw rate is None, a NaN
    position component leaves that axis to the velocity alone, a NaN velocity component is zero.
    """

    limits: Limits = field(default_factory=Limits)
    ground_z_m: float = 0.0
    land_depth_m: float = 0.5
    hold_position_ned: np.ndarray | None = None
    yaw_setpoint_rad: float = 0.0

    def reset(self, yaw_rad: float, ground_z_m: float) -> None:
        self.hold_position_ned = None
        self.yaw_setpoint_rad = yaw_rad
        self.ground_z_m = ground_z_m

    def update(self, setpoint: Setpoint | None, position_ned: np.ndarray, dt_s: float) -> Targets:
        target, velocity, yaw_rate = self.update_xyz(setpoint, position_ned, dt_s)
        return Targets(
            None if target is None else np.array(target), np.array(velocity), self.yaw_setpoint_rad, yaw_rate
        )

    def update_xyz(
        self, setpoint: Setpoint | None, position_ned: np.ndarray | Vec3, dt_s: float
    ) -> tuple[Vec3 | None, Vec3, float]:
        """`update` on floats: (position target or None, velocity, yaw rate feed-forward rad/s) of this step,
        the vectors as (x, y, z) tuples; the yaw is `yaw_setpoint_rad`."""
        sp = setpoint or _NO_SETPOINT
        yaw_rate = self._update_yaw(sp, dt_s)
        position = None if sp.position_ned is None else np.asarray(sp.position_ned, dtype=float).tolist()
        if position is not None and math.isnan(position[0]) and math.isnan(position[1]) and math.isnan(position[2]):
            position = None
        if position is None and sp.velocity_ned is None:
            if self.hold_position_ned is None:
                self.hold_position_ned = np.array(position_ned, dtype=float)
            return self._land_if_on_ground(self.hold_position_ned.tolist()), (0.0, 0.0, 0.0), yaw_rate
        self.hold_position_ned = None
        if sp.velocity_ned is None:
            velocity = (0.0, 0.0, 0.0)
        else:
            vx, vy, vz = np.asarray(sp.velocity_ned, dtype=float).tolist()
            velocity = (nan_to_num(vx), nan_to_num(vy), nan_to_num(vz))
        target = None if position is None else self._land_if_on_ground(position)
        return target, velocity, yaw_rate

    def _land_if_on_ground(self, position_ned: list[float]) -> Vec3:
        # 5 cm: a target that close to the ground means "land", not "hover at 5 cm". (NaN >= x is False.)
        x, y, z = position_ned
        if z >= self.ground_z_m - 0.05:
            return x, y, self.ground_z_m + self.land_depth_m
        return x, y, z

    def _update_yaw(self, sp: Setpoint, dt_s: float) -> float:
        """Moves the yaw setpoint one step; returns the yaw rate feed-forward (rad/s)."""
        rate_max = self.limits.yaw_rate_max_rad_s
        if sp.yaw_rad is not None and math.isfinite(sp.yaw_rad):
            step = clip(wrap_pi(sp.yaw_rad - self.yaw_setpoint_rad), -rate_max * dt_s, rate_max * dt_s)
            self.yaw_setpoint_rad = wrap_pi(self.yaw_setpoint_rad + step)
            return step / dt_s if dt_s > 0 else 0.0
        if sp.yaw_rate_rad_s is not None and math.isfinite(sp.yaw_rate_rad_s):
            rate = clip(sp.yaw_rate_rad_s, -rate_max, rate_max)
            self.yaw_setpoint_rad = wrap_pi(self.yaw_setpoint_rad + rate * dt_s)
            return rate
        return 0.0


# ---- stage 1: position -> velocity ------------------------------------------------------------------


def limit_velocity(velocity_ned: np.ndarray, limits: Limits) -> np.ndarray:
    """The velocity (3,) m/s within MPC_XY_VEL_MAX (horizontal norm) and MPC_Z_VEL_MAX_UP/_DN."""
    v = np.asarray(velocity_ned, dtype=float)
    return np.array(limit_velocity_xyz(v[0], v[1], v[2], limits))


def limit_velocity_xyz(vx: float, vy: float, vz: float, limits: Limits) -> Vec3:
    """`limit_velocity` of the velocity (vx, vy, vz) m/s."""
    speed_xy = math.hypot(vx, vy)
    if speed_xy > limits.xy_vel_max_mps:
        scale = limits.xy_vel_max_mps / speed_xy
        vx, vy = vx * scale, vy * scale
    return vx, vy, min(max(vz, -limits.z_vel_max_up_mps), limits.z_vel_max_dn_mps)  # up is -z


def position_to_velocity(
    targets: Targets, position_ned: np.ndarray, limits: Limits, gains: PositionGains = PositionGains()
) -> np.ndarray:
    """Velocity setpoint (3,) m/s: P on the position error plus the feed-forward, limited; or the
    velocity setpoint alone (limited) when there is no position target (or on the axes where it is NaN)."""
    target = None if targets.position_ned is None else np.asarray(targets.position_ned, dtype=float)
    velocity = np.asarray(targets.velocity_ned, dtype=float)
    return np.array(position_to_velocity_xyz(target, velocity, np.asarray(position_ned, dtype=float), limits, gains))


def position_to_velocity_xyz(
    target_ned: Vec3 | None,
    velocity_ned: Vec3,
    position_ned: Vec3,
    limits: Limits,
    gains: PositionGains = PositionGains(),
) -> Vec3:
    """`position_to_velocity` on floats: the targets' position (m, or None) and velocity (m/s), the
    vehicle's position (m), each a sequence (x, y, z); returns the velocity setpoint (m/s)."""
    if target_ned is None:
        return limit_velocity_xyz(velocity_ned[0], velocity_ned[1], velocity_ned[2], limits)
    # NaN: that axis is not position-controlled (its error is 0).
    error_x = nan_to_num(target_ned[0] - position_ned[0])
    error_y = nan_to_num(target_ned[1] - position_ned[1])
    error_z = nan_to_num(target_ned[2] - position_ned[2])
    return limit_velocity_xyz(
        velocity_ned[0] + gains.xy_p * error_x,
        velocity_ned[1] + gains.xy_p * error_y,
        velocity_ned[2] + gains.z_p * error_z,
        limits,
    )


# ---- stage 2: velocity -> acceleration --------------------------------------------------------------


def limit_acceleration(acceleration_ned: np.ndarray, limits: Limits) -> np.ndarray:
    """The acceleration (3,) m/s^2 within MPC_ACC_HOR (horizontal norm), MPC_ACC_UP_MAX, MPC_ACC_DOWN_MAX."""
    a = np.asarray(acceleration_ned, dtype=float)
    return np.array(limit_acceleration_xyz(a[0], a[1], a[2], limits))


def limit_acceleration_xyz(ax: float, ay: float, az: float, limits: Limits) -> Vec3:
    """`limit_acceleration` of the acceleration (ax, ay, az) m/s^2."""
    acc_xy = math.hypot(ax, ay)
    if acc_xy > limits.acc_hor_mps2:
        scale = limits.acc_hor_mps2 / acc_xy
        ax, ay = ax * scale, ay * scale
    return ax, ay, min(max(az, -limits.acc_up_mps2), limits.acc_down_mps2)


@dataclass
class VelocityController:
    """PID from velocity error to acceleration setpoint (NED, m/s^2), as PX4's PositionControl.

    The derivative acts on the measured velocity (PX4 uses the estimated acceleration), so that a step of
    the setpoint gives no kick. The integrators stop while the output is limited (anti-windup)."""

    limits: Limits = field(default_factory=Limits)
    gains: VelocityGains = field(default_factory=VelocityGains)
    integral_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    integrators_enabled: bool = True

    def reset(self) -> None:
        self.integral_mps2 = np.zeros(3)

    def update(
        self, velocity_sp_ned: np.ndarray, velocity_ned: np.ndarray, acceleration_ned: np.ndarray, dt_s: float
    ) -> np.ndarray:
        g = self.gains
        kp = np.array([g.xy_p, g.xy_p, g.z_p])
        ki = np.array([g.xy_i, g.xy_i, g.z_i])
        kd = np.array([g.xy_d, g.xy_d, g.z_d])
        error = velocity_sp_ned - velocity_ned
        unlimited = kp * error + self.integral_mps2 - kd * acceleration_ned
        limited = limit_acceleration(unlimited, self.limits)
        if self.integrators_enabled:
            # Integrate an axis only when its output is not limited, or when the error unwinds it.
            free = (np.abs(limited - unlimited) < 1e-9) | (np.sign(error) != np.sign(unlimited))
            self.integral_mps2 = self.integral_mps2 + np.where(free, ki * error * dt_s, 0.0)
            self.integral_mps2 = np.clip(self.integral_mps2, -g.integral_max_mps2, g.integral_max_mps2)
        return limited


# ---- stage 3: acceleration -> thrust vector and attitude setpoint ----------------------------------


def acceleration_to_thrust(acceleration_sp_ned: np.ndarray, tilt_max_rad: float) -> np.ndarray:
    """Specific force the rotors must make (3,) m/s^2 NED, for a kinematic acceleration setpoint.

    The rotors must make a - g (they hold the vehicle up and accelerate it). The tilt of that vector is
    limited to tilt_max_rad by shortening its horizontal part, keeping the vertical part, as PX4 does (it
    gives altitude priority over horizontal acceleration). It never points down (a minimum of 10 % of g
    up), so that the attitude setpoint stays defined."""
    a = np.asarray(acceleration_sp_ned, dtype=float)
    return np.array(acceleration_to_thrust_xyz(a[0], a[1], a[2], tilt_max_rad))


def acceleration_to_thrust_xyz(ax: float, ay: float, az: float, tilt_max_rad: float) -> Vec3:
    """`acceleration_to_thrust` of the acceleration setpoint (ax, ay, az) m/s^2."""
    fx, fy, fz = ax, ay, az - GRAVITY_MPS2  # a - g; g has no horizontal part (x - 0.0 is x, bit for bit)
    fz = min(fz, -0.1 * GRAVITY_MPS2)
    f_xy = math.hypot(fx, fy)
    f_xy_max = -fz * math.tan(tilt_max_rad)
    if f_xy > f_xy_max:
        scale = f_xy_max / f_xy
        fx, fy = fx * scale, fy * scale
    return fx, fy, fz


def body_z_to_quaternion(body_z_ned: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Attitude (w, x, y, z) whose body z axis is body_z_ned (unit, NED) with heading yaw_rad, as PX4's
    ControlMath::bodyzToAttitude: body y is perpendicular to the heading's direction and body z."""
    z = np.asarray(body_z_ned, dtype=float)
    return np.array(body_z_to_quaternion_xyz(z[0], z[1], z[2], yaw_rad))


def body_z_to_quaternion_xyz(
    body_z_x: float, body_z_y: float, body_z_z: float, yaw_rad: float
) -> tuple[float, float, float, float]:
    """`body_z_to_quaternion` of the body z axis (body_z_x, body_z_y, body_z_z) (NED, any length > 0):
    the attitude as (w, x, y, z).

    Called with numpy scalars (as `body_z_to_quaternion` does) a zero axis gives NaN, as numpy divides;
    with Python floats it raises ZeroDivisionError."""
    norm = vector_norm(body_z_x, body_z_y, body_z_z)
    zx, zy, zz = body_z_x / norm, body_z_y / norm, body_z_z / norm
    # x_b = y_c x z_b, y_c = (-sin(yaw), cos(yaw), 0): every product kept, as cross3 computes it, so that
    # the signs of zeros (and so the quaternion's bits) do not change.
    cx, cy, cz = -math.sin(yaw_rad), math.cos(yaw_rad), 0.0
    xx, xy, xz = cy * zz - cz * zy, cz * zx - cx * zz, cx * zy - cy * zx
    if abs(zz) < 1e-6:  # thrust horizontal: keep any x perpendicular to z
        xx, xy, xz = 0.0, 0.0, 1.0
    norm = vector_norm(xx, xy, xz)
    xx, xy, xz = xx / norm, xy / norm, xz / norm
    yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx  # y_b = z_b x x_b
    # The rotation matrix has the columns x_b, y_b, z_b.
    return _matrix_to_quat(xx, yx, zx, xy, yy, zy, xz, yz, zz)


def matrix_to_quat_wxyz(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (3, 3) (Shepperd's method)."""
    return np.array(_matrix_to_quat(*np.asarray(r, dtype=float).reshape(9)))


def _matrix_to_quat(
    r00: float, r01: float, r02: float, r10: float, r11: float, r12: float, r20: float, r21: float, r22: float
) -> tuple[float, float, float, float]:
    """`matrix_to_quat_wxyz` of the matrix given row by row, as (w, x, y, z)."""
    trace = r00 + r11 + r22
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    norm = vector_norm(w, x, y, z)
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return (w, x, y, z) if w >= 0.0 else (-w, -x, -y, -z)


# ---- quaternion helpers (Hamilton, w first) --------------------------------------------------------


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors (np.cross is slower on one pair, and this runs at 250 Hz: docs/BENCHMARKS.md,
    "Implementation choices")."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_from_two_vectors(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The shortest rotation (w, x, y, z) that turns unit vector src into unit vector dst."""
    cross = cross3(src, dst)
    q = np.array([1.0 + float(np.dot(src, dst)), *cross])
    norm = np.linalg.norm(q)
    if norm < 1e-9:  # opposite vectors: half a turn about any perpendicular axis
        axis = cross3(src, np.array([1.0, 0.0, 0.0]))
        if np.linalg.norm(axis) < 1e-6:
            axis = cross3(src, np.array([0.0, 1.0, 0.0]))
        return np.array([0.0, *(axis / np.linalg.norm(axis))])
    return q / norm


# ---- stage 4: attitude -> body rates ----------------------------------------------------------------


@dataclass
class AttitudeController:
    """PX4's quaternion attitude controller (AttitudeControl.cpp): tilt first, yaw weighted down.

    The yaw part of the attitude error is scaled by MC_YAW_WEIGHT, and its gain by 1 / MC_YAW_WEIGHT, so
    that a large yaw error does not spoil the tilt (the thrust stays where it should while it turns)."""

    gains: AttitudeGains = field(default_factory=AttitudeGains)

    def update(self, q_wxyz: np.ndarray, q_sp_wxyz: np.ndarray, yaw_rate_ff_rad_s: float = 0.0) -> np.ndarray:
        """Body-rate setpoint (3,) rad/s FRD."""
        g = self.gains
        r = quat_wxyz_to_matrix(q_wxyz)
        e_z = r[:, 2]
        e_z_sp = quat_wxyz_to_matrix(q_sp_wxyz)[:, 2]
        q_reduced = quat_multiply(quat_from_two_vectors(e_z, e_z_sp), q_wxyz)  # current yaw, desired tilt
        q_mix = quat_multiply(quat_conjugate(q_reduced), q_sp_wxyz)  # what remains: a yaw about e_z_sp
        q_mix = q_mix if q_mix[0] >= 0.0 else -q_mix
        half_angle = math.atan2(q_mix[3], q_mix[0]) * g.yaw_weight
        q_sp_weighted = quat_multiply(q_reduced, np.array([math.cos(half_angle), 0.0, 0.0, math.sin(half_angle)]))
        q_error = quat_multiply(quat_conjugate(q_wxyz), q_sp_weighted)
        q_error = q_error if q_error[0] >= 0.0 else -q_error
        error_rad = 2.0 * q_error[1:]
        rate_sp = np.array([g.roll_p, g.pitch_p, g.yaw_p / g.yaw_weight]) * error_rad
        # The yaw rate feed-forward turns about the NED down axis: its body components.
        rate_sp += r.T[:, 2] * yaw_rate_ff_rad_s
        rate_max = np.array([g.roll_rate_max_rad_s, g.pitch_rate_max_rad_s, g.yaw_rate_max_rad_s])
        return np.clip(rate_sp, -rate_max, rate_max)


# ---- stage 5: body rates -> normalised torque -------------------------------------------------------


@dataclass
class RateController:
    """PID from body-rate error (rad/s) to PX4's normalised torque (3,), D on the measured rate."""

    gains: RateGains = field(default_factory=RateGains)
    integral: np.ndarray = field(default_factory=lambda: np.zeros(3))
    previous_rate_frd: np.ndarray | None = None
    integrators_enabled: bool = True

    def reset(self) -> None:
        self.integral = np.zeros(3)
        self.previous_rate_frd = None

    def update(self, rate_sp_frd: np.ndarray, rate_frd: np.ndarray, dt_s: float) -> np.ndarray:
        g = self.gains
        error = rate_sp_frd - rate_frd
        angular_acc = np.zeros(3) if self.previous_rate_frd is None else (rate_frd - self.previous_rate_frd) / dt_s
        self.previous_rate_frd = np.array(rate_frd, dtype=float)
        torque = g.p * error + self.integral - g.d * angular_acc
        if self.integrators_enabled:
            limit = np.array(g.integral_limit)
            self.integral = np.clip(self.integral + g.i * error * dt_s, -limit, limit)
        return np.clip(torque, -1.0, 1.0)


# ---- stage 6: motor mix ------------------------------------------------------------------------------


@dataclass(frozen=True)
class QuadXMixer:
    """Control allocation for a quad X: collective thrust (N) and normalised torques to motor thrusts (N).

    When the motors saturate, roll and pitch come first, then collective thrust, then yaw (PX4's
    airmode-off priorities): the collective is shifted to make room for roll/pitch, and yaw is scaled
    down until it fits."""

    geometry: QuadXGeometry = field(default_factory=QuadXGeometry)

    @cached_property
    def allocation(self) -> np.ndarray:
        """(4, 4) motor thrusts (N) per [collective N, roll, pitch, yaw N*m]: the effectiveness inverted."""
        return np.linalg.inv(self.geometry.effectiveness)  # invertible for an X quad

    @cached_property
    def torque_authority_nm(self) -> np.ndarray:
        return self.geometry.torque_authority_nm

    def mix(self, thrust_n: float, torque_normalised: np.ndarray) -> np.ndarray:
        """Motor thrusts (4,) N, PX4 order, within [thrust_min_n, thrust_max_n]."""
        geo = self.geometry
        allocation = self.allocation
        torque_nm = np.asarray(torque_normalised) * self.torque_authority_nm
        lo, hi = geo.thrust_min_n, geo.thrust_max_n
        exact = allocation @ np.concatenate(([thrust_n], torque_nm))
        if exact.min() >= lo and exact.max() <= hi:
            # Within the motors' range: the exact allocation. (Desaturating roll/pitch before the yaw is
            # added would otherwise move the collective even when the yaw brings every motor back in.)
            return exact
        collective = allocation[:, 0] * thrust_n
        roll_pitch = allocation[:, 1:3] @ torque_nm[:2]
        span = roll_pitch.max() - roll_pitch.min()
        if span > hi - lo:  # even with any collective it cannot fit: scale roll/pitch down
            roll_pitch *= (hi - lo) / span
        motors = collective + roll_pitch
        motors += max(0.0, lo - motors.min()) - max(0.0, motors.max() - hi)  # shift the collective
        yaw = allocation[:, 3] * torque_nm[2]
        # The largest share of the yaw (0..1) that keeps every motor within its range.
        room = np.where(yaw > 0.0, hi - motors, motors - lo)
        magnitude = np.abs(yaw)
        pushing = magnitude > 1e-9
        scale = min(1.0, float(np.min(np.maximum(room[pushing], 0.0) / magnitude[pushing]))) if pushing.any() else 1.0
        return np.clip(motors + scale * yaw, lo, hi)


# ---- the whole cascade -------------------------------------------------------------------------------


@dataclass
class CascadeOutput:
    """One step of the cascade: its intermediate setpoints (for logs and tests) and the motor thrusts."""

    velocity_sp_ned: np.ndarray
    acceleration_sp_ned: np.ndarray
    attitude_sp_wxyz: np.ndarray
    rate_sp_frd: np.ndarray
    torque_normalised: np.ndarray
    motor_thrusts_n: np.ndarray


@dataclass
class MulticopterController:
    """The full cascade from targets to motor thrusts, for a vehicle of mass_kg with the given geometry."""

    mass_kg: float
    limits: Limits = field(default_factory=Limits)
    geometry: QuadXGeometry = field(default_factory=QuadXGeometry)
    position_gains: PositionGains = field(default_factory=PositionGains)
    velocity: VelocityController = field(default_factory=VelocityController)
    attitude: AttitudeController = field(default_factory=AttitudeController)
    rate: RateController = field(default_factory=RateController)

    def __post_init__(self) -> None:
        self.velocity.limits = self.limits
        self.mixer = QuadXMixer(self.geometry)

    def reset(self) -> None:
        self.velocity.reset()
        self.rate.reset()

    def update(
        self,
        targets: Targets,
        position_ned: np.ndarray,
        velocity_ned: np.ndarray,
        acceleration_ned: np.ndarray,
        q_wxyz: np.ndarray,
        rate_frd: np.ndarray,
        dt_s: float,
    ) -> CascadeOutput:
        velocity_sp = position_to_velocity(targets, position_ned, self.limits, self.position_gains)
        acceleration_sp = self.velocity.update(velocity_sp, velocity_ned, acceleration_ned, dt_s)
        specific_force = acceleration_to_thrust(acceleration_sp, self.limits.tilt_max_rad)
        force_norm = float(np.linalg.norm(specific_force))
        attitude_sp = body_z_to_quaternion(-specific_force / force_norm, targets.yaw_rad)
        rate_sp = self.attitude.update(q_wxyz, attitude_sp, targets.yaw_rate_rad_s)
        torque = self.rate.update(rate_sp, rate_frd, dt_s)
        motors = self.mixer.mix(self.mass_kg * force_norm, torque)
        return CascadeOutput(velocity_sp, acceleration_sp, attitude_sp, rate_sp, torque, motors)
