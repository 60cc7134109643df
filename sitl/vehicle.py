"""The vehicle model interface of the SITL: one interface, two models (`simple` numpy, `jsbsim`).

The PX4 emulation (sitl/px4/) owns modes, arming and failsafes; it hands the model a `Setpoint` each
step, as PX4's position controller receives a trajectory setpoint, and reads back a `VehicleState`.
All vectors are PX4 local NED (metres, m/s); attitude is a body(FRD)-to-NED quaternion (w, x, y, z).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Limits:
    """PX4's multicopter limits, named after the parameters that set them (defaults: the paper's vehicle
    where it has one, PX4's defaults otherwise)."""

    xy_vel_max_mps: float = 1.5  # MPC_XY_VEL_MAX
    z_vel_max_up_mps: float = 1.0  # MPC_Z_VEL_MAX_UP
    z_vel_max_dn_mps: float = 1.0  # MPC_Z_VEL_MAX_DN
    acc_hor_mps2: float = 2.0  # MPC_ACC_HOR
    acc_up_mps2: float = 4.0  # MPC_ACC_UP_MAX
    acc_down_mps2: float = 3.0  # MPC_ACC_DOWN_MAX
    tilt_max_rad: float = np.deg2rad(45.0)  # MPC_TILTMAX_AIR
    yaw_rate_max_rad_s: float = np.deg2rad(60.0)  # MPC_YAWRAUTO_MAX


@dataclass(frozen=True)
class Setpoint:
    """What the vehicle should do this step. Each field is None when not commanded.

    position_ned: hold or go to this point (the controller limits the speed it takes to get there).
    velocity_ned: fly this velocity (used as feed-forward when a position is also given).
    yaw_rad / yaw_rate_rad_s: heading, or its rate. thrust_idle: armed on the ground, motors idling
    (no setpoint flies nothing: the vehicle hovers where it is, or stays on the ground)."""

    position_ned: np.ndarray | None = None
    velocity_ned: np.ndarray | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None


@dataclass(frozen=True)
class VehicleState:
    """The true state of the vehicle at time t_s (seconds since the simulation started)."""

    t_s: float
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    quaternion_wxyz: np.ndarray  # body (FRD) to NED
    angular_velocity_frd: np.ndarray  # rad/s, body frame
    acceleration_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m/s^2, without gravity
    on_ground: bool = True


class VehicleModel(Protocol):
    """A vehicle the SITL can fly. `step` advances the model by dt_s under the setpoint; `armed` False
    means motors off (on the ground it stays there; in the air it falls)."""

    limits: Limits

    def reset(self, position_ned: np.ndarray, yaw_rad: float = 0.0) -> VehicleState: ...

    def step(self, dt_s: float, setpoint: Setpoint | None, armed: bool) -> VehicleState: ...

    def set_wind(self, wind_ned_mps: np.ndarray, turbulence: bool = False) -> None: ...

    @property
    def state(self) -> VehicleState: ...
