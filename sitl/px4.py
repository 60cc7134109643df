"""PX4, as a MAVLink peer sees it: commander (arming, modes, failsafes), navigator (take-off, hold, land,
return), the offboard interface and the mavlink module's streams, parameters and commands.

This is what makes the SITL vehicle indistinguishable from PX4 SITL for an unmodified MAVSDK client (and
MAVProxy or QGroundControl) in everything dualtrack and a ground station use. It speaks MAVLink 2 as
system 1, component 1. It reads no socket and no clock: the runner (sitl/runner.py) hands it the
messages that arrived and the simulation time, and sends what it queues.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flight.mission import COLLISION_CLEARANCE_M
from perception.frames import quat_wxyz_to_euler, yaw_matrix_ned
from sitl.px4_params import ParamError, ParamTable
from sitl.vehicle import Limits, Setpoint, VehicleModel, VehicleState
from sitl.world import World

SYSTEM_ID, COMPONENT_ID = 1, 1
FORCE_MAGIC = 21196  # param2 of COMPONENT_ARM_DISARM: arm or disarm without checks
EARTH_RADIUS_M = 6_378_137.0
PX4_VERSION = (1, 15, 4)  # reported in AUTOPILOT_VERSION

Address = tuple[str, int]


class Mode(enum.Enum):
    """PX4 navigation modes, as (main mode, sub mode) of its custom_mode."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    TAKEOFF = (4, 2)
    LOITER = (4, 3)
    MISSION = (4, 4)
    RTL = (4, 5)
    LAND = (4, 6)
    OFFBOARD = (6, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @property
    def label(self) -> str:
        return {
            Mode.TAKEOFF: "AUTO.TAKEOFF",
            Mode.LOITER: "AUTO.LOITER",
            Mode.MISSION: "AUTO.MISSION",
            Mode.RTL: "AUTO.RTL",
            Mode.LAND: "AUTO.LAND",
        }.get(self, self.name)

    @classmethod
    def from_custom(cls, main: int, sub: int) -> Mode | None:
        for mode in cls:
            if mode.value == (main, sub) or (main != 4 and mode.value[0] == main):
                return mode
        return None


# Modes that need sticks: without RC (COM_RC_IN_MODE 4) PX4 refuses them.
_NEEDS_RC = (Mode.MANUAL, Mode.ALTCTL)

# Default stream rates of PX4's "onboard" mavlink mode (the instance on UDP 14540), Hz.
DEFAULT_STREAMS_HZ = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 10.0,  # "unlimited" in PX4: as fast as the GPS, 10 Hz here
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: 10.0,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 10.0,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
}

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

# SET_POSITION_TARGET_LOCAL_NED type_mask bits
_IGNORE_POS = 0b111
_IGNORE_VEL = 0b111 << 3
_IGNORE_ACC = 0b111 << 6
_IGNORE_YAW = 1 << 10
_IGNORE_YAW_RATE = 1 << 11


class Landed(enum.IntEnum):
    ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
    IN_AIR = mavlink.MAV_LANDED_STATE_IN_AIR
    TAKEOFF = mavlink.MAV_LANDED_STATE_TAKEOFF
    LANDING = mavlink.MAV_LANDED_STATE_LANDING


@dataclass
class OffboardSetpoint:
    """The latest SET_POSITION_TARGET_LOCAL_NED, converted to local NED."""

    received_s: float
    position_ned: np.ndarray | None
    velocity_ned: np.ndarray | None
    yaw_rad: float | None
    yaw_rate_rad_s: float | None


@dataclass(frozen=True)
class Event:
    """Something the ground-truth log should hold: a mode change, a failsafe, a crash, a disarm."""

    t_s: float
    kind: str
    text: str


@dataclass
class Home:
    lat_deg: float = 47.397742  # PX4 SITL's default home (Zurich)
    lon_deg: float = 8.545594
    alt_m: float = 488.0  # AMSL of the ground at home
    position_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))


class Px4:
    """The autopilot. Feed it with `handle(msg, sender, now_s)`, advance it with `step(now_s, dt_s)`,
    ask it for streams with `telemetry(now_s)`, and send what `drain()` returns (message, address or
    None for every peer)."""

    def __init__(
        self,
        model: VehicleModel,
        world: World | None = None,
        home: Home | None = None,
        params: ParamTable | None = None,
        statustext_hook: Callable[[str], None] | None = None,
    ):
        self.model = model
        self.world = world
        self.home = home or Home()
        self.params = params or ParamTable()
        self.mav = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self.mav.robust_parsing = True
        self._out: list[tuple[mavlink.MAVLink_message, Address | None]] = []
        self.events: list[Event] = []
        self._statustext_hook = statustext_hook

        self.armed = False
        self.crashed = False
        self.mode = Mode.LOITER
        self.landed = Landed.ON_GROUND
        self.state: VehicleState = model.state
        self._hold_ned: np.ndarray | None = None  # where LOITER / POSCTL hold
        self._takeoff_target_ned: np.ndarray | None = None
        self._rtl_phase = "climb"
        self._offboard: OffboardSetpoint | None = None
        self._armed_at_s = 0.0
        self._mode_since_s = 0.0
        self._took_off = False
        self._landed_since_s: float | None = None
        self._intervals_s = {msg_id: 1.0 / hz for msg_id, hz in DEFAULT_STREAMS_HZ.items()}
        self._next_due_s = dict.fromkeys(self._intervals_s, 0.0)
        self._now_s = 0.0
        self.dropped_setpoints = 0
        self.last_clearance_m = math.inf  # to the nearest obstacle, after the last step (inf: no obstacles)
        self._apply_limits()

    # ---- output ----------------------------------------------------------------------------------

    def drain(self) -> list[tuple[mavlink.MAVLink_message, Address | None]]:
        out, self._out = self._out, []
        return out

    def _send(self, msg: mavlink.MAVLink_message, to: Address | None = None) -> None:
        self._out.append((msg, to))

    def statustext(self, severity: int, text: str) -> None:
        self._send(self.mav.statustext_encode(severity, text[:50].encode()))
        if self._statustext_hook:
            self._statustext_hook(text)

    def _event(self, kind: str, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.events.append(Event(self._now_s, kind, text))
        self.statustext(severity, text)

    def _time_boot_ms(self) -> int:
        return int(self._now_s * 1000.0) & 0xFFFFFFFF

    # ---- input -----------------------------------------------------------------------------------

    def handle(self, msg: mavlink.MAVLink_message, sender: Address | None, now_s: float) -> None:
        """One message from a peer. Garbage never gets here (the parser drops it); a message for
        another system is ignored, as PX4 does."""
        self._now_s = now_s
        kind = msg.get_type()
        if getattr(msg, "target_system", 0) not in (0, SYSTEM_ID):
            return
        if getattr(msg, "target_component", 0) not in (0, COMPONENT_ID):
            return  # for a camera, a gimbal, ...: not the autopilot's to answer
        handler = getattr(self, f"_on_{kind.lower()}", None)
        if handler is not None:
            handler(msg, sender)

    def _on_command_long(self, msg, sender) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg.command, params, msg, sender)

    def _on_command_int(self, msg, sender) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z)
        self._command(msg.command, params, msg, sender)

    def _command(self, command: int, p: tuple, msg, sender) -> None:
        result = self._run_command(command, p, sender)
        self._send(
            self.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()), sender
        )

    def _run_command(self, command: int, p: tuple, sender) -> int:
        accepted, denied = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = _as_int(p[1]) == FORCE_MAGIC
            return self._arm(force) if _as_int(p[0]) == 1 else self._disarm(force, "disarmed by command")
        if command == mavlink.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6])
        if command == mavlink.MAV_CMD_NAV_LAND:
            return self._set_mode(Mode.LAND)
        if command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self._set_mode(Mode.RTL)
        if command == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
            return self._set_mode(Mode.LOITER)
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            if not _as_int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return denied
            mode = Mode.from_custom(_as_int(p[1]), _as_int(p[2]))
            return denied if mode is None else self._set_mode(mode)
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(_as_int(p[0]), p[1]) if math.isfinite(p[1]) else denied
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(_as_int(p[0]), sender)
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send(self._autopilot_version(), sender)
            return accepted
        if command == mavlink.MAV_CMD_GET_HOME_POSITION:
            self._send(self._home_position(), sender)
            return accepted
        return mavlink.MAV_RESULT_UNSUPPORTED

    # ---- commander -------------------------------------------------------------------------------

    def _arm(self, force: bool) -> int:
        if self.armed:
            return mavlink.MAV_RESULT_ACCEPTED  # a retry of an arm that already worked
        if self.crashed:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Arming denied: vehicle crashed, reboot")
            return mavlink.MAV_RESULT_DENIED
        if not force and self.landed != Landed.ON_GROUND:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Arming denied: not landed")
            return mavlink.MAV_RESULT_DENIED
        self.armed = True
        self._armed_at_s = self._now_s
        self._took_off = False
        self._hold_ned = self.state.position_ned.copy()
        self._event("armed", "Armed by external command")
        return mavlink.MAV_RESULT_ACCEPTED

    def _disarm(self, force: bool, why: str) -> int:
        if not self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if not force and self.landed != Landed.ON_GROUND:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return mavlink.MAV_RESULT_DENIED
        self.armed = False
        self._event("disarmed", f"Disarmed: {why}")
        return mavlink.MAV_RESULT_ACCEPTED

    def _takeoff(self, altitude_amsl_m: float) -> int:
        if self.mode == Mode.TAKEOFF and self.armed:
            return mavlink.MAV_RESULT_ACCEPTED  # retry
        if not self.armed:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if math.isfinite(altitude_amsl_m):
            height = altitude_amsl_m - self.home.alt_m
        else:
            height = self.params["MIS_TAKEOFF_ALT"]
        here = self.state.position_ned
        self._takeoff_target_ned = np.array([here[0], here[1], self.home.position_ned[2] - max(height, 0.5)])
        return self._set_mode(Mode.TAKEOFF)

    def _set_mode(self, mode: Mode) -> int:
        if mode == self.mode:
            return mavlink.MAV_RESULT_ACCEPTED
        if mode in _NEEDS_RC:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Switching to {mode.label} denied: no RC")
            return mavlink.MAV_RESULT_DENIED
        if mode == Mode.MISSION:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Mission denied: no mission uploaded")
            return mavlink.MAV_RESULT_DENIED
        if mode == Mode.OFFBOARD and not self._offboard_fresh():
            # PX4 refuses OFFBOARD until a setpoint stream is there.
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == Mode.TAKEOFF and self._takeoff_target_ned is None:
            here = self.state.position_ned
            self._takeoff_target_ned = np.array(
                [here[0], here[1], self.home.position_ned[2] - self.params["MIS_TAKEOFF_ALT"]]
            )
        self._enter(mode)
        return mavlink.MAV_RESULT_ACCEPTED

    def _enter(self, mode: Mode, why: str = "") -> None:
        self.mode = mode
        self._mode_since_s = self._now_s
        self._hold_ned = self.state.position_ned.copy()
        if mode == Mode.RTL:
            self._rtl_phase = "climb"
        if mode != Mode.TAKEOFF:
            self._takeoff_target_ned = None
        self.events.append(Event(self._now_s, "mode", f"{mode.label}{f' ({why})' if why else ''}"))

    def _offboard_fresh(self) -> bool:
        return self._offboard is not None and self._now_s - self._offboard.received_s <= self.params["COM_OF_LOSS_T"]

    # ---- offboard --------------------------------------------------------------------------------

    def _on_set_position_target_local_ned(self, msg, sender) -> None:
        mask = msg.type_mask
        if msg.coordinate_frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
            self.dropped_setpoints += 1
            self.statustext(
                mavlink.MAV_SEVERITY_WARNING,
                f"Offboard: frame {msg.coordinate_frame} unsupported, use LOCAL_NED or BODY_NED",
            )
            return
        use_pos = (mask & _IGNORE_POS) != _IGNORE_POS
        use_vel = (mask & _IGNORE_VEL) != _IGNORE_VEL
        if not use_pos and not use_vel:
            self.dropped_setpoints += 1
            self.statustext(mavlink.MAV_SEVERITY_WARNING, "Offboard: only position and velocity setpoints")
            return
        pos = np.array([msg.x, msg.y, msg.z]) if use_pos else None
        vel = np.array([msg.vx, msg.vy, msg.vz]) if use_vel else None
        yaw = msg.yaw if not mask & _IGNORE_YAW else None
        yaw_rate = msg.yaw_rate if not mask & _IGNORE_YAW_RATE else None
        values = [v for v in (pos, vel) if v is not None] + [np.array([x]) for x in (yaw, yaw_rate) if x is not None]
        if not all(np.all(np.isfinite(v)) for v in values):
            self.dropped_setpoints += 1  # NaN or inf in a field that is not masked out: drop it
            return
        if msg.coordinate_frame == mavlink.MAV_FRAME_BODY_NED:
            # PX4's BODY_NED: axes turned with the vehicle's heading, position relative to the vehicle.
            _, _, heading = quat_wxyz_to_euler(self.state.quaternion_wxyz)
            turn = yaw_matrix_ned(heading)
            vel = turn @ vel if vel is not None else None
            pos = self.state.position_ned + turn @ pos if pos is not None else None
        self._offboard = OffboardSetpoint(self._now_s, pos, vel, yaw, yaw_rate)

    # ---- parameters ------------------------------------------------------------------------------

    def _param_value(self, name: str) -> mavlink.MAVLink_param_value_message:
        spec = self.params.spec(name)
        return self.mav.param_value_encode(
            name.encode(), self.params.wire_value(name), spec.kind, len(self.params), self.params.index(name)
        )

    def _on_param_request_list(self, msg, sender) -> None:
        for name in self.params.names():
            self._send(self._param_value(name), sender)

    def _on_param_request_read(self, msg, sender) -> None:
        name = _param_name(msg.param_id)
        names = self.params.names()
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._send(self._param_value(names[msg.param_index]), sender)
        elif name in names:
            self._send(self._param_value(name), sender)

    def _on_param_set(self, msg, sender) -> None:
        name = _param_name(msg.param_id)
        try:
            value = (
                self.params.from_wire(name, msg.param_value, msg.param_type) if name in self.params.names() else None
            )
            if value is None:
                raise ParamError(f"unknown parameter {name!r}")
            self.params.set(name, value)
        except ParamError as exc:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"Param set refused: {exc}"[:50])
            return
        self._apply_limits()
        self._send(self._param_value(name))  # every set is echoed, to every peer, as PX4 does

    def _apply_limits(self) -> None:
        p = self.params
        self.model.limits = Limits(
            xy_vel_max_mps=p["MPC_XY_VEL_MAX"],
            z_vel_max_up_mps=p["MPC_Z_VEL_MAX_UP"],
            z_vel_max_dn_mps=p["MPC_Z_VEL_MAX_DN"],
            acc_hor_mps2=p["MPC_ACC_HOR"],
            acc_up_mps2=p["MPC_ACC_UP_MAX"],
            acc_down_mps2=p["MPC_ACC_DOWN_MAX"],
            tilt_max_rad=math.radians(p["MPC_TILTMAX_AIR"]),
            yaw_rate_max_rad_s=math.radians(p["MPC_YAWRAUTO_MAX"]),
        )

    # ---- small protocol pieces -------------------------------------------------------------------

    def _on_ping(self, msg, sender) -> None:
        if msg.target_system == 0 and msg.target_component == 0:  # a request, not a reply
            self._send(
                self.mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()), sender
            )

    def _on_timesync(self, msg, sender) -> None:
        if msg.tc1 == 0:
            self._send(self.mav.timesync_encode(int(self._now_s * 1e9), msg.ts1), sender)

    def _on_mission_request_list(self, msg, sender) -> None:
        # No mission: say so, so that a ground station does not wait for one.
        self._send(
            self.mav.mission_count_encode(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, getattr(msg, "mission_type", 0)
            ),
            sender,
        )

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        if msg_id not in self._intervals_s and msg_id not in _ON_REQUEST:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if interval_us < 0:
            self._intervals_s[msg_id] = math.inf  # -1: stop the stream
        elif interval_us == 0:
            hz = DEFAULT_STREAMS_HZ.get(msg_id)
            self._intervals_s[msg_id] = 1.0 / hz if hz else math.inf
        else:
            self._intervals_s[msg_id] = max(interval_us * 1e-6, 0.002)
        self._next_due_s[msg_id] = self._now_s
        return mavlink.MAV_RESULT_ACCEPTED

    def _request_message(self, msg_id: int, sender) -> int:
        builder = _ON_REQUEST.get(msg_id) or _STREAM_BUILDERS.get(msg_id)
        if builder is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        self._send(builder(self), sender)
        return mavlink.MAV_RESULT_ACCEPTED

    # ---- the control loop ------------------------------------------------------------------------

    def step(self, now_s: float, dt_s: float) -> VehicleState:
        """Advance commander, navigator and the vehicle by dt_s; returns the new true state."""
        self._now_s = now_s
        if self.crashed:  # the wreck lies where it hit; time goes on
            self.state = dataclasses.replace(self.state, t_s=now_s)
            return self.state
        self._failsafes()
        setpoint = self._navigator_setpoint()
        self.state = self.model.step(dt_s, setpoint, self.armed)
        self._land_detector()
        self._collision_check()
        return self.state

    def _failsafes(self) -> None:
        if self.mode == Mode.OFFBOARD and not self._offboard_fresh():
            action = self.params.get_int("COM_OBL_RC_ACT")
            target = {3: Mode.RTL, 4: Mode.LAND, 5: Mode.LOITER}.get(action, Mode.POSCTL)
            self._event("failsafe", f"Failsafe: offboard signal lost, {target.label}", mavlink.MAV_SEVERITY_CRITICAL)
            if action in (6, 7):
                self._disarm(True, "offboard lost (terminate)")
                self._enter(Mode.LOITER, "offboard lost")
            else:
                self._enter(target, "offboard lost")
        if self.armed and not self._took_off:
            limit = self.params["COM_DISARM_PRFLT"]
            if limit > 0 and self._now_s - self._armed_at_s > limit and self.landed == Landed.ON_GROUND:
                self._disarm(True, "auto disarm, no take-off")
        if self.armed and self._took_off and self._landed_since_s is not None:
            limit = self.params["COM_DISARM_LAND"]
            if limit >= 0 and self._now_s - self._landed_since_s > limit:
                self._disarm(True, "auto disarm after landing")

    def _navigator_setpoint(self) -> Setpoint | None:
        if not self.armed:
            return None
        s = self.state
        if self.mode == Mode.OFFBOARD and self._offboard is not None:
            o = self._offboard
            return Setpoint(o.position_ned, o.velocity_ned, o.yaw_rad, o.yaw_rate_rad_s)
        if self.mode == Mode.TAKEOFF and self._takeoff_target_ned is not None:
            # The setpoint climbs at MPC_TKO_SPEED from where the take-off began; the position loop
            # follows it and settles on the target.
            target = self._takeoff_target_ned.copy()
            if abs(s.position_ned[2] - target[2]) < 0.1:
                self._enter(Mode.LOITER, "take-off done")
                self._hold_ned = target  # hold the take-off altitude, not where the climb was
                return Setpoint(position_ned=target)
            climbed = self.params["MPC_TKO_SPEED"] * (self._now_s - self._mode_since_s)
            ramp = target.copy()
            ramp[2] = max(target[2], self._hold_ned[2] - climbed)
            return Setpoint(position_ned=ramp)
        if self.mode == Mode.LAND:
            return self._descend_setpoint(self._hold_ned)
        if self.mode == Mode.RTL:
            return self._rtl_setpoint()
        # LOITER, POSCTL (no sticks: hold), and OFFBOARD before a first setpoint.
        if self.landed == Landed.ON_GROUND:
            return Setpoint()  # idling on the ground
        return Setpoint(position_ned=self._hold_ned.copy())

    def _descend_setpoint(self, over_ned: np.ndarray) -> Setpoint:
        horizontal = 1.0 * (over_ned[:2] - self.state.position_ned[:2])  # hold the spot while descending
        down = self.params["MPC_LAND_SPEED"]
        return Setpoint(velocity_ned=np.array([horizontal[0], horizontal[1], down]))

    def _rtl_setpoint(self) -> Setpoint:
        s, home = self.state, self.home.position_ned
        return_z = home[2] - self.params["RTL_RETURN_ALT"]
        if self._rtl_phase == "climb":
            target = np.array([s.position_ned[0], s.position_ned[1], min(return_z, s.position_ned[2])])
            if abs(s.position_ned[2] - target[2]) < 0.2:
                self._rtl_phase = "return"
            return Setpoint(position_ned=target)
        if self._rtl_phase == "return":
            target = np.array([home[0], home[1], min(return_z, s.position_ned[2])])
            if np.linalg.norm(s.position_ned[:2] - home[:2]) < 0.3:
                self._rtl_phase = "land"
            return Setpoint(position_ned=target)
        return self._descend_setpoint(home)

    def _land_detector(self) -> None:
        s = self.state
        before = self.landed
        if s.on_ground:
            if self.landed != Landed.ON_GROUND:
                self._landed_since_s = self._now_s
            self.landed = Landed.ON_GROUND
            if self.mode in (Mode.LAND, Mode.RTL) and before != Landed.ON_GROUND:
                self._event("landed", "Landing detected")
        else:
            self._landed_since_s = None
            if self.armed:
                self._took_off = True
            if self.mode == Mode.TAKEOFF:
                self.landed = Landed.TAKEOFF
            elif self.mode == Mode.LAND or (self.mode == Mode.RTL and self._rtl_phase == "land"):
                self.landed = Landed.LANDING
            else:
                self.landed = Landed.IN_AIR

    def _collision_check(self) -> None:
        if self.world is None or not self.world.has_obstacles:
            return
        clearance = float(self.world.clearance(self.state.position_ned, self._now_s))
        self.last_clearance_m = clearance
        if clearance < COLLISION_CLEARANCE_M:
            self.crashed = True
            self.armed = False
            self.state = VehicleState(
                self.state.t_s,
                self.state.position_ned.copy(),
                np.zeros(3),
                self.state.quaternion_wxyz.copy(),
                np.zeros(3),
                np.zeros(3),
                self.state.on_ground,
            )
            n, e, d = self.state.position_ned
            self._event(
                "crash",
                f"Collision at N {n:.1f} E {e:.1f} D {d:.1f}: crashed, disarmed",
                mavlink.MAV_SEVERITY_EMERGENCY,
            )

    # ---- telemetry -------------------------------------------------------------------------------

    def telemetry(self, now_s: float) -> None:
        """Queue every stream that is due at now_s."""
        self._now_s = now_s
        for msg_id, interval in self._intervals_s.items():
            if not math.isfinite(interval) or now_s < self._next_due_s.get(msg_id, 0.0):
                continue
            builder = _STREAM_BUILDERS.get(msg_id)
            if builder is not None:
                self._send(builder(self))
            due = self._next_due_s.get(msg_id, now_s) + interval
            self._next_due_s[msg_id] = due if due > now_s else now_s + interval

    # Builders: one per message, from the true state (an ideal estimator).

    def _heartbeat(self):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in (Mode.OFFBOARD, Mode.TAKEOFF, Mode.LOITER, Mode.RTL, Mode.LAND, Mode.MISSION):
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        else:
            base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.crashed:
            status = mavlink.MAV_STATE_EMERGENCY
        elif self.armed:
            status = mavlink.MAV_STATE_ACTIVE
        else:
            status = mavlink.MAV_STATE_STANDBY
        return self.mav.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, self.mode.custom_mode, status
        )

    def prearm_ok(self) -> bool:
        return not self.crashed and self.landed == Landed.ON_GROUND

    def _sys_status(self):
        health = _SENSORS | (mavlink.MAV_SYS_STATUS_PREARM_CHECK if self.prearm_ok() or self.armed else 0)
        present = _SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK
        remaining = self._battery_remaining()
        return self.mav.sys_status_encode(
            present,
            _SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK,
            health,
            250,
            int(self._battery_voltage() * 1000),
            1000 if self.armed else 50,
            remaining,
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def _battery_remaining(self) -> int:
        return max(5, 100 - int(self._now_s / 60.0))  # about 1 % a minute, never empty in a test

    def _battery_voltage(self) -> float:
        return 4 * (3.6 + 0.6 * self._battery_remaining() / 100.0)

    def _extended_sys_state(self):
        return self.mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_MC, int(self.landed))

    def _local_position_ned(self):
        p, v = self.state.position_ned, self.state.velocity_ned
        return self.mav.local_position_ned_encode(self._time_boot_ms(), *p, *v)

    def _geodetic(self, position_ned: np.ndarray) -> tuple[float, float, float]:
        """Flat-earth lat/lon (deg) and AMSL altitude (m) of a local NED point."""
        d = position_ned - self.home.position_ned
        lat = self.home.lat_deg + math.degrees(d[0] / EARTH_RADIUS_M)
        lon = self.home.lon_deg + math.degrees(d[1] / (EARTH_RADIUS_M * math.cos(math.radians(self.home.lat_deg))))
        return lat, lon, self.home.alt_m - d[2]

    def _global_position_int(self):
        s = self.state
        lat, lon, alt = self._geodetic(s.position_ned)
        _, _, yaw = quat_wxyz_to_euler(s.quaternion_wxyz)
        rel = -(s.position_ned[2] - self.home.position_ned[2])
        v = s.velocity_ned * 100.0
        return self.mav.global_position_int_encode(
            self._time_boot_ms(),
            int(lat * 1e7),
            int(lon * 1e7),
            int(alt * 1000),
            int(rel * 1000),
            int(v[0]),
            int(v[1]),
            int(v[2]),
            int(math.degrees(yaw) % 360 * 100),
        )

    def _attitude(self):
        roll, pitch, yaw = quat_wxyz_to_euler(self.state.quaternion_wxyz)
        return self.mav.attitude_encode(self._time_boot_ms(), roll, pitch, yaw, *self.state.angular_velocity_frd)

    def _attitude_quaternion(self):
        q = self.state.quaternion_wxyz
        return self.mav.attitude_quaternion_encode(
            self._time_boot_ms(), *q, *self.state.angular_velocity_frd, [0.0, 0.0, 0.0, 0.0]
        )

    def _gps_raw_int(self):
        s = self.state
        lat, lon, alt = self._geodetic(s.position_ned)
        ground_speed = float(np.linalg.norm(s.velocity_ned[:2]))
        cog = math.degrees(math.atan2(s.velocity_ned[1], s.velocity_ned[0])) % 360 if ground_speed > 0.1 else 0.0
        return self.mav.gps_raw_int_encode(
            int(self._now_s * 1e6),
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

    def _battery_status(self):
        cells = [int(3600 + 600 * self._battery_remaining() / 100.0)] * 4 + [65535] * 6
        return self.mav.battery_status_encode(
            0,
            mavlink.MAV_BATTERY_FUNCTION_ALL,
            mavlink.MAV_BATTERY_TYPE_LIPO,
            2500,
            cells,
            1000 if self.armed else 50,
            -1,
            -1,
            self._battery_remaining(),
        )

    def _home_position(self):
        lat, lon, alt = self._geodetic(self.home.position_ned)
        return self.mav.home_position_encode(
            int(lat * 1e7),
            int(lon * 1e7),
            int(alt * 1000),
            *self.home.position_ned,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            int(self._now_s * 1e6),
        )

    def _altitude(self):
        z = self.state.position_ned[2]
        amsl = self.home.alt_m - z
        rel = self.home.position_ned[2] - z
        return self.mav.altitude_encode(int(self._now_s * 1e6), amsl, amsl, -z, rel, -z, rel)

    def _vfr_hud(self):
        s = self.state
        _, _, yaw = quat_wxyz_to_euler(s.quaternion_wxyz)
        speed = float(np.linalg.norm(s.velocity_ned[:2]))
        return self.mav.vfr_hud_encode(
            speed,
            speed,
            int(math.degrees(yaw) % 360),
            50 if self.armed else 0,
            self.home.alt_m - s.position_ned[2],
            -s.velocity_ned[2],
        )

    def _system_time(self):
        return self.mav.system_time_encode(0, self._time_boot_ms())  # no GPS time in the simulation

    def _autopilot_version(self):
        major, minor, patch = PX4_VERSION
        version = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
        return self.mav.autopilot_version_encode(
            _CAPABILITIES, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x0011, 0x44545241434B0001, [0] * 18
        )


def _as_int(x: float) -> int:
    """A command parameter as an integer; NaN (MAVSDK's "unused") and infinities read as 0."""
    return int(round(x)) if math.isfinite(x) else 0


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.rstrip("\x00")


_STREAM_BUILDERS: dict[int, Callable[[Px4], mavlink.MAVLink_message]] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: Px4._heartbeat,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: Px4._sys_status,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: Px4._extended_sys_state,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: Px4._local_position_ned,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: Px4._global_position_int,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: Px4._attitude,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: Px4._attitude_quaternion,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: Px4._gps_raw_int,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: Px4._battery_status,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: Px4._home_position,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: Px4._altitude,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: Px4._vfr_hud,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: Px4._system_time,
}
_ON_REQUEST: dict[int, Callable[[Px4], mavlink.MAVLink_message]] = {
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: Px4._autopilot_version,
}
