"""The SITL's parameter table: PX4's names, types and meanings, with defaults for the paper's vehicle.

Integers go over MAVLink as PX4 sends them: their four bytes copied into the float field of
PARAM_VALUE/PARAM_SET ("bytewise" encoding, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from sitl.vehicle import Limits

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32


@dataclass(frozen=True)
class ParamSpec:
    name: str
    kind: int  # REAL32 or INT32
    default: float
    minimum: float
    maximum: float
    meaning: str


# (name, type, default, min, max, meaning). Defaults are PX4's, except the velocity and acceleration
# limits, which are the paper's vehicle (1.5 m/s, 2 m/s^2), and the RTL altitude, which clears the
# paper's 5 m obstacles.
PARAMS: tuple[ParamSpec, ...] = tuple(
    ParamSpec(*row)
    for row in (
        ("COM_OF_LOSS_T", REAL32, 1.0, 0.0, 60.0, "offboard loss timeout, s"),
        (
            "COM_OBL_RC_ACT",
            INT32,
            0,
            0,
            7,
            "offboard loss action: 0 position, 1 altitude, 2 manual, 3 return, 4 land, 5 hold, 6 terminate, 7 disarm",
        ),
        ("COM_DISARM_LAND", REAL32, 2.0, -1.0, 20.0, "auto-disarm after landing, s (< 0: off)"),
        ("COM_DISARM_PRFLT", REAL32, 10.0, -1.0, 20.0, "auto-disarm when armed and not taking off, s (< 0: off)"),
        ("MIS_TAKEOFF_ALT", REAL32, 2.5, 0.0, 100.0, "take-off altitude above home, m"),
        ("MPC_XY_VEL_MAX", REAL32, 1.5, 0.0, 20.0, "horizontal velocity limit, m/s"),
        ("MPC_XY_CRUISE", REAL32, 1.5, 0.0, 20.0, "horizontal cruise speed in auto modes, m/s"),
        ("MPC_Z_VEL_MAX_UP", REAL32, 1.5, 0.5, 8.0, "climb rate limit, m/s"),
        ("MPC_Z_VEL_MAX_DN", REAL32, 1.0, 0.5, 4.0, "descent rate limit, m/s"),
        ("MPC_ACC_HOR", REAL32, 2.0, 0.5, 15.0, "horizontal acceleration limit, m/s^2"),
        ("MPC_ACC_UP_MAX", REAL32, 4.0, 1.0, 15.0, "upward acceleration limit, m/s^2"),
        ("MPC_ACC_DOWN_MAX", REAL32, 3.0, 1.0, 15.0, "downward acceleration limit, m/s^2"),
        ("MPC_TILTMAX_AIR", REAL32, 45.0, 20.0, 89.0, "tilt limit, deg"),
        ("MPC_TKO_SPEED", REAL32, 1.5, 1.0, 5.0, "take-off climb rate, m/s"),
        ("MPC_LAND_SPEED", REAL32, 0.7, 0.6, 4.0, "landing descent rate, m/s"),
        ("MPC_YAWRAUTO_MAX", REAL32, 60.0, 5.0, 360.0, "yaw rate limit, deg/s"),
        ("RTL_RETURN_ALT", REAL32, 6.0, 0.0, 150.0, "return altitude above home, m"),
        ("MAV_SYS_ID", INT32, 1, 1, 250, "MAVLink system id (fixed at 1 in this SITL)"),
        ("MAV_COMP_ID", INT32, 1, 1, 250, "MAVLink component id (fixed at 1 in this SITL)"),
        ("MAV_TYPE", INT32, mavlink.MAV_TYPE_QUADROTOR, 0, 40, "vehicle type"),
        ("SYS_AUTOSTART", INT32, 4001, 0, 9999999, "airframe (4001: generic quadrotor X)"),
        ("SYS_HITL", INT32, 0, -1, 2, "hardware in the loop (0: off)"),
        ("NAV_RCL_ACT", INT32, 0, 0, 6, "RC loss action (0: disabled; this SITL has no RC)"),
        ("COM_RC_IN_MODE", INT32, 4, 0, 4, "RC input mode (4: no RC checks)"),
        ("CBRK_SUPPLY_CHK", INT32, 894281, 0, 894281, "circuit breaker: power supply check (disabled)"),
    )
)


class ParamError(ValueError):
    pass


class ParamTable:
    """Current values by name, in a fixed order (param_index is the position in PARAMS)."""

    def __init__(self, overrides: dict[str, float] | None = None):
        self._specs = {p.name: p for p in PARAMS}
        self._order = [p.name for p in PARAMS]
        self._values = {p.name: float(p.default) for p in PARAMS}
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __len__(self) -> int:
        return len(self._order)

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def get_int(self, name: str) -> int:
        return int(self._values[name])

    def names(self) -> list[str]:
        return list(self._order)

    def index(self, name: str) -> int:
        return self._order.index(name)

    def spec(self, name: str) -> ParamSpec:
        return self._specs[name]

    def set(self, name: str, value: float) -> float:
        """Set a value, clamped to the parameter's range; returns what it became."""
        if name not in self._specs:
            raise ParamError(f"unknown parameter {name!r}")
        if not math.isfinite(value):
            raise ParamError(f"{name}: value must be finite, got {value}")
        spec = self._specs[name]
        value = min(max(float(value), spec.minimum), spec.maximum)
        if spec.kind == INT32:
            value = float(int(round(value)))
        self._values[name] = value
        return value

    def wire_value(self, name: str) -> float:
        """The float that goes in PARAM_VALUE.param_value: an int32's bytes, or the float itself."""
        value = self._values[name]
        return int_to_wire(int(value)) if self._specs[name].kind == INT32 else value

    def from_wire(self, name: str, wire: float, wire_type: int) -> float:
        """Decode PARAM_SET's param_value for this parameter (its bytes, for an integer type)."""
        if wire_type in (mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_REAL64):
            return float(wire)
        return float(wire_to_int(wire, wire_type))


def int_to_wire(value: int) -> float:
    return struct.unpack("<f", struct.pack("<i", value))[0]


def wire_to_int(wire: float, wire_type: int = INT32) -> int:
    raw = struct.pack("<f", wire)
    fmt = {
        mavlink.MAV_PARAM_TYPE_UINT8: "<B3x",
        mavlink.MAV_PARAM_TYPE_INT8: "<b3x",
        mavlink.MAV_PARAM_TYPE_UINT16: "<H2x",
        mavlink.MAV_PARAM_TYPE_INT16: "<h2x",
        mavlink.MAV_PARAM_TYPE_UINT32: "<I",
    }.get(wire_type, "<i")
    return struct.unpack(fmt, raw)[0]


def vehicle_limits(params: ParamTable) -> Limits:
    """The limits the vehicle model obeys, from the MPC_* parameters (PX4's multicopter position control)."""
    p = params
    return Limits(
        xy_vel_max_mps=p["MPC_XY_VEL_MAX"],
        z_vel_max_up_mps=p["MPC_Z_VEL_MAX_UP"],
        z_vel_max_dn_mps=p["MPC_Z_VEL_MAX_DN"],
        acc_hor_mps2=p["MPC_ACC_HOR"],
        acc_up_mps2=p["MPC_ACC_UP_MAX"],
        acc_down_mps2=p["MPC_ACC_DOWN_MAX"],
        tilt_max_rad=math.radians(p["MPC_TILTMAX_AIR"]),
        yaw_rate_max_rad_s=math.radians(p["MPC_YAWRAUTO_MAX"]),
    )
