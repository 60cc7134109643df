"""PX4's commander: arming, the navigation mode, and the failsafes (offboard loss, auto-disarm, a crash).

It owns `VehicleStatus` and publishes a new one on every change; the navigator follows it. It answers the
commands that are its own (arm, take-off, land, return, hold, set mode) and reads the offboard setpoint
(is it fresh?) and the land detector (on the ground? since when? in the air since arming?).
"""

from __future__ import annotations

import dataclasses
import math

from pymavlink.dialects.v20 import common as mavlink

from sitl.px4.outbox import Outbox
from sitl.px4.params import ParamTable
from sitl.px4.topics import Home, LandDetected, Landed, Mode, ModeRequest, Topics, VehicleCommand, VehicleStatus

FORCE_MAGIC = 21196  # param2 of COMPONENT_ARM_DISARM: arm or disarm without checks

# Modes that need sticks: without RC (COM_RC_IN_MODE 4) PX4 refuses them.
_NEEDS_RC = (Mode.MANUAL, Mode.ALTCTL)

# COM_OBL_RC_ACT: the mode offboard loss switches to (6 and 7 disarm; anything else: POSCTL).
_OFFBOARD_LOSS_MODE = {3: Mode.RTL, 4: Mode.LAND, 5: Mode.LOITER}

_MODE_COMMANDS = {
    mavlink.MAV_CMD_NAV_LAND: Mode.LAND,
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: Mode.RTL,
    mavlink.MAV_CMD_NAV_LOITER_UNLIM: Mode.LOITER,
}


def prearm_ok(status: VehicleStatus, land: LandDetected) -> bool:
    """PX4's pre-arm checks, as this vehicle can fail them: never after a crash, only on the ground."""
    return not status.crashed and land.landed == Landed.ON_GROUND


class Commander:
    def __init__(self, topics: Topics, outbox: Outbox, params: ParamTable, home: Home):
        self._topics = topics
        self._out = outbox
        self._params = params
        self._home = home
        self._took_off = False  # in the air since arming
        topics.land_detected.subscribe(self._on_land_detected)

    @property
    def status(self) -> VehicleStatus:
        return self._topics.vehicle_status.latest

    def _publish(self, **changes) -> None:
        self._topics.vehicle_status.publish(dataclasses.replace(self.status, **changes))

    # ---- commands ------------------------------------------------------------------------------------

    def command(self, cmd: VehicleCommand) -> int | None:
        """The MAV_RESULT of a command that is the commander's; None for any other."""
        if cmd.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = cmd.int_param(1) == FORCE_MAGIC
            return self.arm(force) if cmd.int_param(0) == 1 else self.disarm(force, "disarmed by command")
        if cmd.command == mavlink.MAV_CMD_NAV_TAKEOFF:
            return self.takeoff(cmd.params[6])
        if cmd.command in _MODE_COMMANDS:
            return self.set_mode(_MODE_COMMANDS[cmd.command])
        if cmd.command == mavlink.MAV_CMD_DO_SET_MODE:
            if not cmd.int_param(0) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return mavlink.MAV_RESULT_DENIED
            mode = Mode.from_custom(cmd.int_param(1), cmd.int_param(2))
            return mavlink.MAV_RESULT_DENIED if mode is None else self.set_mode(mode)
        return None

    def arm(self, force: bool) -> int:
        status = self.status
        if status.armed:
            return mavlink.MAV_RESULT_ACCEPTED  # a retry of an arm that already worked
        if status.crashed:
            self._out.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Arming denied: vehicle crashed, reboot")
            return mavlink.MAV_RESULT_DENIED
        if not force and self._topics.land_detected.latest.landed != Landed.ON_GROUND:
            self._out.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Arming denied: not landed")
            return mavlink.MAV_RESULT_DENIED
        self._took_off = False
        self._publish(armed=True, armed_at_s=self._out.now_s)
        self._out.event("armed", "Armed by external command")
        return mavlink.MAV_RESULT_ACCEPTED

    def disarm(self, force: bool, why: str) -> int:
        if not self.status.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if not force and self._topics.land_detected.latest.landed != Landed.ON_GROUND:
            self._out.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return mavlink.MAV_RESULT_DENIED
        self._publish(armed=False)
        self._out.event("disarmed", f"Disarmed: {why}")
        return mavlink.MAV_RESULT_ACCEPTED

    def takeoff(self, altitude_amsl_m: float) -> int:
        status = self.status
        if status.mode == Mode.TAKEOFF and status.armed:
            return mavlink.MAV_RESULT_ACCEPTED  # retry
        if not status.armed:
            self._out.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if math.isfinite(altitude_amsl_m):
            height = altitude_amsl_m - self._home.alt_m
        else:
            height = self._params["MIS_TAKEOFF_ALT"]
        return self.set_mode(Mode.TAKEOFF, max(height, 0.5))

    def set_mode(self, mode: Mode, takeoff_height_m: float | None = None) -> int:
        """A mode switch a peer asked for, with PX4's checks. AUTO.TAKEOFF climbs takeoff_height_m above
        home (default MIS_TAKEOFF_ALT)."""
        if mode == self.status.mode:
            return mavlink.MAV_RESULT_ACCEPTED
        if mode in _NEEDS_RC:
            self._out.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Switching to {mode.label} denied: no RC")
            return mavlink.MAV_RESULT_DENIED
        if mode == Mode.MISSION:
            self._out.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Mission denied: no mission uploaded")
            return mavlink.MAV_RESULT_DENIED
        if mode == Mode.OFFBOARD and not self.offboard_fresh():
            # PX4 refuses OFFBOARD until a setpoint stream is there.
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == Mode.TAKEOFF and takeoff_height_m is None:
            takeoff_height_m = self._params["MIS_TAKEOFF_ALT"]
        self.enter(mode, takeoff_height_m=takeoff_height_m)
        return mavlink.MAV_RESULT_ACCEPTED

    def enter(self, mode: Mode, why: str = "", takeoff_height_m: float | None = None) -> None:
        """Switch to a mode, unchecked."""
        height = takeoff_height_m if mode == Mode.TAKEOFF else None
        self._publish(mode=mode, mode_since_s=self._out.now_s, takeoff_height_m=height)
        self._out.log("mode", f"{mode.label}{f' ({why})' if why else ''}")

    def on_mode_request(self, request: ModeRequest) -> None:
        self.enter(request.mode, request.why)

    def offboard_fresh(self) -> bool:
        sp = self._topics.offboard_setpoint.latest
        return sp is not None and self._out.now_s - sp.received_s <= self._params["COM_OF_LOSS_T"]

    # ---- every step ----------------------------------------------------------------------------------

    def failsafes(self) -> None:
        """Offboard loss, then the auto-disarms (no take-off after arming; after landing)."""
        if self.status.mode == Mode.OFFBOARD and not self.offboard_fresh():
            self._offboard_lost()
        now, land = self._out.now_s, self._topics.land_detected.latest
        if self.status.armed and not self._took_off:
            limit = self._params["COM_DISARM_PRFLT"]
            if limit > 0 and now - self.status.armed_at_s > limit and land.landed == Landed.ON_GROUND:
                self.disarm(True, "auto disarm, no take-off")
        if self.status.armed and self._took_off and land.since_s is not None:
            limit = self._params["COM_DISARM_LAND"]
            if limit >= 0 and now - land.since_s > limit:
                self.disarm(True, "auto disarm after landing")

    def _offboard_lost(self) -> None:
        action = self._params.get_int("COM_OBL_RC_ACT")
        target = _OFFBOARD_LOSS_MODE.get(action, Mode.POSCTL)
        self._out.event("failsafe", f"Failsafe: offboard signal lost, {target.label}", mavlink.MAV_SEVERITY_CRITICAL)
        if action in (6, 7):
            self.disarm(True, "offboard lost (terminate)")
            self.enter(Mode.LOITER, "offboard lost")
        else:
            self.enter(target, "offboard lost")

    def _on_land_detected(self, land: LandDetected) -> None:
        if land.landed != Landed.ON_GROUND and self.status.armed:
            self._took_off = True

    def crash(self) -> None:
        """The vehicle hit something: it is a wreck, disarmed, until a reboot."""
        self._publish(crashed=True, armed=False)
