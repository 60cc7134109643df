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
"""

from __future__ import annotations

import math

import numpy as np

from flight.frames import euler_to_quat_wxyz
from sitl.control import (
    GRAVITY_NED,
    PositionGains,
    SetpointTracker,
    acceleration_to_thrust,
    body_z_to_quaternion,
    limit_acceleration,
    position_to_velocity,
    quat_conjugate,
    quat_multiply,
)
from sitl.vehicle import Limits, Setpoint, VehicleState

AIR_DENSITY_KG_M3 = 1.225  # ISA sea level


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
        self._wind_ned = np.zeros(3)
        self._turbulence = False
        self._gust_ned = np.zeros(3)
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
        self._p = np.array(position_ned, dtype=float)
        self._ground_z_m = float(self._p[2])
        self._v = np.zeros(3)
        self._a = np.zeros(3)
        self._drag_estimate = np.zeros(3)
        self._gust_ned = np.zeros(3)
        self._yaw_rad = float(yaw_rad)
        self._q = euler_to_quat_wxyz(0.0, 0.0, yaw_rad)
        self._on_ground = True
        self._tracker.reset(yaw_rad, self._ground_z_m)
        self._state = self._make_state(np.zeros(3))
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
        self._wind_ned = np.array(wind_ned_mps, dtype=float)
        self._turbulence = bool(turbulence)
        if not turbulence:
            self._gust_ned = np.zeros(3)

    @property
    def state(self) -> VehicleState:
        return self._state

    # ---- one integration step ------------------------------------------------------------------------

    def _substep(self, h: float, setpoint: Setpoint | None, armed: bool) -> None:
        drag = self._drag_acceleration(h)
        if not armed:
            self._motors_off(drag)
        else:
            targets = self._tracker.update(setpoint, self._p, h)
            velocity_sp = position_to_velocity(targets, self._p, self.limits, self.position_gains)
            if self._on_ground and velocity_sp[2] >= 0.0:
                self._idle_on_ground()  # landed and not asked to climb: motors idle, nothing moves
            else:
                self._fly(h, velocity_sp, drag)
        self._integrate(h)

    def _drag_acceleration(self, h: float) -> np.ndarray:
        """Quadratic drag of the air-relative velocity (m/s^2); advances the gusts by h."""
        if self._turbulence:
            tc, sigma = self.turbulence_time_constant_s, self.turbulence_sigma_mps
            self._gust_ned += -self._gust_ned * h / tc + sigma * math.sqrt(2.0 * h / tc) * self._rng.standard_normal(3)
        air = self._v - self._wind_ned - self._gust_ned
        return -self.drag_per_mass * float(np.linalg.norm(air)) * air

    def _motors_off(self, drag: np.ndarray) -> None:
        self._drag_estimate = np.zeros(3)
        self._tracker.reset(self._yaw_rad, self._ground_z_m)
        self._a = np.zeros(3) if self._on_ground else GRAVITY_NED + drag  # it falls

    def _idle_on_ground(self) -> None:
        self._drag_estimate = np.zeros(3)
        self._tracker.yaw_setpoint_rad = self._yaw_rad
        self._a = np.zeros(3)

    def _fly(self, h: float, velocity_sp: np.ndarray, drag: np.ndarray) -> None:
        wanted = (velocity_sp - self._v) / self.time_constant_s + drag - self._drag_estimate
        self._a = limit_acceleration(wanted, self.limits)
        self._drag_estimate += (drag - self._drag_estimate) * (h / self.drag_estimate_time_constant_s)
        self._yaw_rad = self._tracker.yaw_setpoint_rad  # the tracker already slews it at MPC_YAWRAUTO_MAX
        # The rotors make what is left after drag; a multicopter tilts to point them along it.
        specific_force = acceleration_to_thrust(self._a - drag, self.limits.tilt_max_rad)
        self._q = body_z_to_quaternion(-specific_force, self._yaw_rad)

    def _integrate(self, h: float) -> None:
        v_next = self._v + self._a * h
        self._p = self._p + 0.5 * (self._v + v_next) * h
        self._v = v_next
        if self._p[2] >= self._ground_z_m:  # on or through the ground: it stops there, level
            if not self._on_ground:
                self._q = euler_to_quat_wxyz(0.0, 0.0, self._yaw_rad)
            self._p[2] = self._ground_z_m
            self._v = np.zeros(3)
            self._a = np.zeros(3)
            self._on_ground = True
        else:
            self._on_ground = False

    def _make_state(self, rate_frd: np.ndarray) -> VehicleState:
        return VehicleState(
            t_s=self._t_s,
            position_ned=self._p.copy(),
            velocity_ned=self._v.copy(),
            quaternion_wxyz=self._q.copy(),
            angular_velocity_frd=rate_frd,
            acceleration_ned=self._a.copy(),
            on_ground=self._on_ground,
        )


def _body_rate_between(q_from: np.ndarray, q_to: np.ndarray, dt_s: float) -> np.ndarray:
    """Mean body rate (3,) rad/s FRD that turns attitude q_from into q_to in dt_s."""
    dq = quat_multiply(quat_conjugate(q_from), q_to)
    if dq[0] < 0.0:
        dq = -dq
    return 2.0 * dq[1:] / dt_s if dt_s > 0.0 else np.zeros(3)
