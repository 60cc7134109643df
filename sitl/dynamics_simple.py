"""The fast vehicle model of the SITL: a point mass that tracks PX4's velocity setpoint with a first-order lag.

For training and the bench, where thousands of steps per second matter more than rotor dynamics. It
shares the top of the controller cascade with the JSBSim model (`sitl.control`: setpoint handling and the
position loop) and replaces everything below the velocity setpoint with

    a = limit((v_sp - v) / tau + a_drag - a_drag_estimate)      (NED, m/s^2, net kinematic acceleration)

where `limit` is PX4's acceleration limits (MPC_ACC_HOR, MPC_ACC_UP_MAX, MPC_ACC_DOWN_MAX), so the
acceleration never exceeds them. Wind acts as quadratic drag on the air-relative velocity;
`a_drag_estimate` is a first-order estimate of that drag which stands in for PX4's velocity integrator:
without wind it is (nearly) zero and the response is exactly first order, with a steady wind it
converges to the drag and the vehicle holds its position against it.

The attitude is what a multicopter needs to make that acceleration: its thrust points along
a - a_drag - g (tilt limited to MPC_TILTMAX_AIR), with the yaw setpoint slewed at MPC_YAWRAUTO_MAX.
The ground is the plane z = ground_z (the z of the reset position, normally 0).

The state is kept as Python floats and stepped with the float functions of `sitl.control`: numpy's
overhead per call on a 3-vector was most of this model's cost. The numbers are those of the same
equations on numpy arrays, bit for bit (see `sitl.control`); the `VehicleState` it returns holds arrays.
"""

from __future__ import annotations

import math

import numpy as np

from perception.frames import euler_to_quat_wxyz
from sitl.control import (
    GRAVITY_MPS2,
    PositionGains,
    SetpointTracker,
    Vec3,
    acceleration_to_thrust_xyz,
    body_z_to_quaternion_xyz,
    limit_acceleration_xyz,
    position_to_velocity_xyz,
    vector_norm,
)
from sitl.vehicle import Limits, Setpoint, VehicleState

AIR_DENSITY_KG_M3 = 1.225  # ISA sea level
_ZERO: Vec3 = (0.0, 0.0, 0.0)


class SimpleQuadModel:
    """A first-order velocity-tracking multicopter (see the module docstring).

    limits: PX4's limits the vehicle flies within (default Limits()). time_constant_s: tau of the velocity response (s).
    mass_kg, drag_area_m2: mass and drag area Cd*S (m^2) for the wind's drag. drag_estimate_time_constant_s:
    how fast the drag estimate (the stand-in for the velocity integrator) follows the drag (s).
    max_substep_s: longer steps are split so that the first-order lag integrates stably.
    turbulence_sigma_mps, turbulence_time_constant_s: a Gauss-Markov gust added to the wind when
    turbulence is on (per axis, m/s and s). seed: of the gusts' random numbers."""

    def __init__(
        self,
        limits: Limits | None = None,
        time_constant_s: float = 0.15,
        mass_kg: float = 1.5,
        drag_area_m2: float = 0.1,
        drag_estimate_time_constant_s: float = 1.0,
        max_substep_s: float = 0.02,
        position_gains: PositionGains | None = None,
        turbulence_sigma_mps: float = 1.0,
        turbulence_time_constant_s: float = 1.0,
        seed: int = 0,
    ) -> None:
        self.limits = limits or Limits()
        self.time_constant_s = time_constant_s
        self.drag_per_mass = 0.5 * AIR_DENSITY_KG_M3 * drag_area_m2 / mass_kg  # 1/m
        self.drag_estimate_time_constant_s = drag_estimate_time_constant_s
        self.max_substep_s = max_substep_s
        self.position_gains = position_gains or PositionGains()
        self.turbulence_sigma_mps = turbulence_sigma_mps
        self.turbulence_time_constant_s = turbulence_time_constant_s
        self._rng = np.random.default_rng(seed)
        self._tracker = SetpointTracker(self.limits)
        # The state, as floats: vectors (x, y, z) NED, the attitude (w, x, y, z).
        self._wind_ned: Vec3 = _ZERO  # m/s
        self._turbulence = False
        self._gust_ned: Vec3 = _ZERO  # m/s
        self.reset(np.zeros(3), 0.0)

    # ---- the VehicleModel interface ----------------------------------------------------------------

    @property
    def limits(self) -> Limits:
        """PX4's limits the vehicle flies within; the PX4 emulation sets them when MPC_* parameters change."""
        return self._limits

    @limits.setter
    def limits(self, limits: Limits) -> None:
        self._limits = limits
        if hasattr(self, "_tracker"):
            self._tracker.limits = limits

    def reset(self, position_ned: np.ndarray, yaw_rad: float = 0.0) -> VehicleState:
        """At rest on the ground at position_ned (its z is the ground's), heading yaw_rad."""
        self._t_s = 0.0
        x, y, z = np.array(position_ned, dtype=float).tolist()
        self._p: Vec3 = (x, y, z)  # m
        self._ground_z_m = z
        self._v: Vec3 = _ZERO  # m/s
        self._a: Vec3 = _ZERO  # m/s^2
        self._drag_estimate: Vec3 = _ZERO  # m/s^2
        self._gust_ned = _ZERO
        self._yaw_rad = float(yaw_rad)
        self._q = _level(yaw_rad)
        self._on_ground = True
        self._tracker.reset(yaw_rad, self._ground_z_m)
        self._state = self._make_state(_ZERO)
        return self._state

    def step(self, dt_s: float, setpoint: Setpoint | None, armed: bool) -> VehicleState:
        """Advance by dt_s (s) under the setpoint; armed False is motors off."""
        q_before = self._q
        substeps = max(1, math.ceil(dt_s / self.max_substep_s - 1e-9))
        h = dt_s / substeps
        for _ in range(substeps):
            self._substep(h, setpoint, armed)
        self._t_s += dt_s
        self._state = self._make_state(_body_rate_between(q_before, self._q, dt_s))
        return self._state

    def set_wind(self, wind_ned_mps: np.ndarray, turbulence: bool = False) -> None:
        """Steady wind (NED, m/s, the direction the air moves towards), plus gusts if turbulence."""
        x, y, z = np.array(wind_ned_mps, dtype=float).tolist()
        self._wind_ned = (x, y, z)
        self._turbulence = bool(turbulence)
        if not turbulence:
            self._gust_ned = _ZERO

    @property
    def state(self) -> VehicleState:
        return self._state

    # ---- one integration step ------------------------------------------------------------------------

    def _substep(self, h: float, setpoint: Setpoint | None, armed: bool) -> None:
        drag = self._drag_acceleration(h)
        if not armed:
            self._motors_off(drag)
        else:
            target, velocity, _ = self._tracker.update_xyz(setpoint, self._p, h)
            velocity_sp = position_to_velocity_xyz(target, velocity, self._p, self.limits, self.position_gains)
            if self._on_ground and velocity_sp[2] >= 0.0:
                self._idle_on_ground()  # landed and not asked to climb: motors idle, nothing moves
            else:
                self._fly(h, velocity_sp, drag)
        self._integrate(h)

    def _drag_acceleration(self, h: float) -> Vec3:
        """Quadratic drag of the air-relative velocity (m/s^2); advances the gusts by h."""
        gx, gy, gz = self._gust_ned
        if self._turbulence:
            tc = self.turbulence_time_constant_s
            kick = self.turbulence_sigma_mps * math.sqrt(2.0 * h / tc)
            nx, ny, nz = self._rng.standard_normal(3).tolist()
            gx += -gx * h / tc + kick * nx
            gy += -gy * h / tc + kick * ny
            gz += -gz * h / tc + kick * nz
            self._gust_ned = (gx, gy, gz)
        vx, vy, vz = self._v
        wx, wy, wz = self._wind_ned
        air_x, air_y, air_z = vx - wx - gx, vy - wy - gy, vz - wz - gz
        scale = -self.drag_per_mass * vector_norm(air_x, air_y, air_z)
        return scale * air_x, scale * air_y, scale * air_z

    def _motors_off(self, drag: Vec3) -> None:
        self._drag_estimate = _ZERO
        self._tracker.reset(self._yaw_rad, self._ground_z_m)
        # In the air it falls: g + drag (0.0 + x, not x: the sign of a zero drag is that of the sum).
        self._a = _ZERO if self._on_ground else (0.0 + drag[0], 0.0 + drag[1], GRAVITY_MPS2 + drag[2])

    def _idle_on_ground(self) -> None:
        self._drag_estimate = _ZERO
        self._tracker.yaw_setpoint_rad = self._yaw_rad
        self._a = _ZERO

    def _fly(self, h: float, velocity_sp: Vec3, drag: Vec3) -> None:
        tau = self.time_constant_s
        (vx, vy, vz), (dx, dy, dz), (ex, ey, ez) = self._v, drag, self._drag_estimate
        ax, ay, az = limit_acceleration_xyz(
            (velocity_sp[0] - vx) / tau + dx - ex,
            (velocity_sp[1] - vy) / tau + dy - ey,
            (velocity_sp[2] - vz) / tau + dz - ez,
            self.limits,
        )
        self._a = (ax, ay, az)
        k = h / self.drag_estimate_time_constant_s
        self._drag_estimate = (ex + (dx - ex) * k, ey + (dy - ey) * k, ez + (dz - ez) * k)
        self._yaw_rad = self._tracker.yaw_setpoint_rad  # the tracker already slews it at MPC_YAWRAUTO_MAX
        # The rotors make what is left after drag; a multicopter tilts to point them along it.
        fx, fy, fz = acceleration_to_thrust_xyz(ax - dx, ay - dy, az - dz, self.limits.tilt_max_rad)
        self._q = body_z_to_quaternion_xyz(-fx, -fy, -fz, self._yaw_rad)

    def _integrate(self, h: float) -> None:
        (vx, vy, vz), (ax, ay, az), (px, py, pz) = self._v, self._a, self._p
        nx, ny, nz = vx + ax * h, vy + ay * h, vz + az * h
        px, py, pz = px + 0.5 * (vx + nx) * h, py + 0.5 * (vy + ny) * h, pz + 0.5 * (vz + nz) * h
        if pz >= self._ground_z_m:  # on or through the ground: it stops there, level
            if not self._on_ground:
                self._q = _level(self._yaw_rad)
            self._p = (px, py, self._ground_z_m)
            self._v = self._a = _ZERO
            self._on_ground = True
        else:
            self._p, self._v = (px, py, pz), (nx, ny, nz)
            self._on_ground = False

    def _make_state(self, rate_frd: Vec3) -> VehicleState:
        return VehicleState(
            t_s=self._t_s,
            position_ned=np.array(self._p),
            velocity_ned=np.array(self._v),
            quaternion_wxyz=np.array(self._q),
            angular_velocity_frd=np.array(rate_frd),
            acceleration_ned=np.array(self._a),
            on_ground=self._on_ground,
        )


def _level(yaw_rad: float) -> tuple[float, float, float, float]:
    """Attitude (w, x, y, z) of a level vehicle heading yaw_rad."""
    w, x, y, z = euler_to_quat_wxyz(0.0, 0.0, yaw_rad).tolist()
    return w, x, y, z


def _body_rate_between(q_from: tuple[float, ...], q_to: tuple[float, ...], dt_s: float) -> Vec3:
    """Mean body rate (x, y, z) rad/s FRD that turns attitude q_from into q_to (w, x, y, z) in dt_s:
    2 * the vector part of conj(q_from) * q_to (Hamilton, as perception.frames.quat_multiply), w >= 0."""
    aw, ax, ay, az = q_from[0], -q_from[1], -q_from[2], -q_from[3]
    bw, bx, by, bz = q_to
    dw = aw * bw - ax * bx - ay * by - az * bz
    dx = aw * bx + ax * bw + ay * bz - az * by
    dy = aw * by - ax * bz + ay * bw + az * bx
    dz = aw * bz + ax * by - ay * bx + az * bw
    if dw < 0.0:
        dx, dy, dz = -dx, -dy, -dz
    return (2.0 * dx / dt_s, 2.0 * dy / dt_s, 2.0 * dz / dt_s) if dt_s > 0.0 else _ZERO
