"""The MAVLink messages PX4 sends about itself, one builder each, from a `Snapshot` of the topics (the true
state: an ideal estimator)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from perception.frames import quat_wxyz_to_euler
from sitl.px4.commander import prearm_ok
from sitl.px4.topics import Home, LandDetected, Mode, Topics, VehicleStatus
from sitl.vehicle import VehicleState

EARTH_RADIUS_M = 6_378_137.0
PX4_VERSION = (1, 15, 4)  # reported in AUTOPILOT_VERSION

_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_GEOFENCE  # present, enabled and healthy: no breach (ground stations watch it)
)

_CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)

_AUTO_MODES = (Mode.OFFBOARD, Mode.TAKEOFF, Mode.LOITER, Mode.RTL, Mode.LAND, Mode.MISSION)


@dataclass(frozen=True)
class Snapshot:
    """What the builders read: the topics at one time."""

    now_s: float
    state: VehicleState
    status: VehicleStatus
    land: LandDetected
    home: Home

    @classmethod
    def of(cls, topics: Topics, home: Home, now_s: float) -> Snapshot:
        return cls(now_s, topics.vehicle_state.latest, topics.vehicle_status.latest, topics.land_detected.latest, home)

    def time_boot_ms(self) -> int:
        return int(self.now_s * 1000.0) & 0xFFFFFFFF

    def battery_remaining(self) -> int:
        return max(5, 100 - int(self.now_s / 60.0))  # about 1 % a minute, never empty in a test

    def battery_voltage(self) -> float:
        return 4 * (3.6 + 0.6 * self.battery_remaining() / 100.0)

    def geodetic(self, position_ned: np.ndarray) -> tuple[float, float, float]:
        """Flat-earth lat/lon (deg) and AMSL altitude (m) of a local NED point."""
        home = self.home
        d = position_ned - home.position_ned
        lat = home.lat_deg + math.degrees(d[0] / EARTH_RADIUS_M)
        lon = home.lon_deg + math.degrees(d[1] / (EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg))))
        return lat, lon, home.alt_m - d[2]


Builder = Callable[[mavlink.MAVLink, Snapshot], mavlink.MAVLink_message]


def heartbeat(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_message:
    status = s.status
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    if status.mode in _AUTO_MODES:
        base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    else:
        base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    if status.armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if status.crashed:
        system_status = mavlink.MAV_STATE_EMERGENCY
    elif status.armed:
        system_status = mavlink.MAV_STATE_ACTIVE
    else:
        system_status = mavlink.MAV_STATE_STANDBY
    return mav.heartbeat_encode(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, status.mode.custom_mode, system_status
    )


def sys_status(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_message:
    armed = s.status.armed
    health = _SENSORS | (mavlink.MAV_SYS_STATUS_PREARM_CHECK if prearm_ok(s.status, s.land) or armed else 0)
    present = _SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK
    remaining = s.battery_remaining()
    return mav.sys_status_encode(
        present,
        _SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK,
        health,
        250,
        int(s.battery_voltage() * 1000),
        1000 if armed else 50,
        remaining,
        0,
        0,
        0,
        0,
        0,
        0,
    )


def extended_sys_state(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_message:
    return mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_MC, int(s.land.landed))


def local_position_ned(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_message:
    p, v = s.state.position_ned, s.state.velocity_ned
    return mav.local_position_ned_encode(s.time_boot_ms(), *p, *v)


def global_position_int(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_message:
    state = s.state
    lat, lon, alt = s.geodetic(state.position_ned)
    _, _, yaw = quat_wxyz_to_euler(state.quaternion_wxyz)
    rel = -(state.position_ned[2] - s.home.position_ned[2])
    v = state.velocity_ned * 100.0
    return mav.global_position_int_encode(
        s.time_boot_ms(),
        int(lat * 1e7),
        int(lon * 1e7),
        int(alt * 1000),
        int(rel * 1000),
        int(v[0]),
        int(v[1]),
        int(v[2]),
        int(math.degrees(yaw) % 360 * 100),
    )


def attitude(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_message:
    roll, pitch, yaw = quat_wxyz_to_euler(s.state.quaternion_wxyz)
    return mav.attitude_encode(s.time_boot_ms(), roll, pitch, yaw, *s.state.angular_velocity_frd)


def attitude_quaternion(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_message:
    q = s.state.quaternion_wxyz
    return mav.attitude_quaternion_encode(s.time_boot_ms(), *q, *s.state.angular_velocity_frd, [0.0, 0.0, 0.0, 0.0])


def gps_raw_int(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_message:
    state = s.state
    lat, lon, alt = s.geodetic(state.position_ned)
    ground_speed = float(np.linalg.norm(state.velocity_ned[:2]))
    cog = math.degrees(math.atan2(state.velocity_ned[1], state.velocity_ned[0])) % 360 if ground_speed > 0.1 else 0.0
    return mav.gps_raw_int_encode(
        int(s.now_s * 1e6),
        mavlink.GPS_FIX_TYPE_3D_FIX,
        int(lat * 1e7),
        int(lon * 1e7),
        int(alt * 1000),
        80,
        120,
        int(ground_speed * 100),
        int(cog * 100),
        12,
    )


def battery_status(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_message:
    cells = [int(3600 + 600 * s.battery_remaining() / 100.0)] * 4 + [65535] * 6
    return mav.battery_status_encode(
        0,
        mavlink.MAV_BATTERY_FUNCTION_ALL,
        mavlink.MAV_BATTERY_TYPE_LIPO,
        2500,
        cells,
        1000 if s.status.armed else 50,
        -1,
        -1,
        s.battery_remaining(),
    )


def home_position(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_message:
    lat, lon, alt = s.geodetic(s.home.position_ned)
    return mav.home_position_encode(
        int(lat * 1e7),
        int(lon * 1e7),
        int(alt * 1000),
        *s.home.position_ned,
        [1.0, 0.0, 0.0, 0.0],
        0.0,
        0.0,
        0.0,
        int(s.now_s * 1e6),
    )


def altitude(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_message:
    z = s.state.position_ned[2]
    amsl = s.home.alt_m - z
    rel = s.home.position_ned[2] - z
    return mav.altitude_encode(int(s.now_s * 1e6), amsl, amsl, -z, rel, -z, rel)


def vfr_hud(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_message:
    state = s.state
    _, _, yaw = quat_wxyz_to_euler(state.quaternion_wxyz)
    speed = float(np.linalg.norm(state.velocity_ned[:2]))
    return mav.vfr_hud_encode(
        speed,
        speed,
        int(math.degrees(yaw) % 360),
        50 if s.status.armed else 0,
        s.home.alt_m - state.position_ned[2],
        -state.velocity_ned[2],
    )


def system_time(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_message:
    # PX4 SITL's real-time clock is the host's: its Unix time now, beside its boot clock (as PX4 sends it)
    return mav.system_time_encode(time.time_ns() // 1000, s.time_boot_ms())


def autopilot_version(mav: mavlink.MAVLink, s: Snapshot) -> mavlink.MAVLink_message:
    major, minor, patch = PX4_VERSION
    version = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
    return mav.autopilot_version_encode(
        _CAPABILITIES, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x0011, 0x44545241434B0001, [0] * 18
    )


# The streamed messages, and those sent only on request.
STREAMED: dict[int, Builder] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: heartbeat,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: sys_status,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: extended_sys_state,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: local_position_ned,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: global_position_int,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: attitude,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: attitude_quaternion,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: gps_raw_int,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: battery_status,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: home_position,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: altitude,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: vfr_hud,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: system_time,
}
ON_REQUEST: dict[int, Builder] = {
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: autopilot_version,
}
