"""PX4's navigator, with the flight-mode manager's choice of setpoint: what the vehicle flies in each mode.

AUTO.TAKEOFF climbs at MPC_TKO_SPEED to its target, then asks for AUTO.LOITER; AUTO.LOITER and POSCTL
(no sticks) hold a point; AUTO.LAND descends at MPC_LAND_SPEED over the point where it began; AUTO.RTL
climbs to RTL_RETURN_ALT, flies home and lands there; OFFBOARD flies the latest offboard setpoint. It
follows the commander's `VehicleStatus` (a new mode, or arming, starts holding where the vehicle is) and
publishes `NavigatorState`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from sitl.px4.outbox import Outbox
from sitl.px4.params import ParamTable
from sitl.px4.topics import Home, Landed, Mode, ModeRequest, NavigatorState, Topics, VehicleStatus
from sitl.vehicle import Setpoint


class Navigator:
    def __init__(
        self,
        topics: Topics,
        outbox: Outbox,
        params: ParamTable,
        home: Home,
        request_mode: Callable[[ModeRequest], None],
    ):
        self._topics = topics
        self._out = outbox
        self._params = params
        self._home = home
        self._request_mode = request_mode
        self._status = topics.vehicle_status.latest  # the last one seen
        topics.vehicle_status.subscribe(self._on_vehicle_status)

    @property
    def state(self) -> NavigatorState:
        return self._topics.navigator_state.latest

    def _publish(self, **changes) -> None:
        self._topics.navigator_state.publish(dataclasses.replace(self.state, **changes))

    def _on_vehicle_status(self, status: VehicleStatus) -> None:
        before, self._status = self._status, status
        here = self._topics.vehicle_state.latest.position_ned
        if status.mode != before.mode:
            changes: dict = {"hold_ned": here.copy(), "takeoff_target_ned": None}
            if status.mode == Mode.RTL:
                changes["rtl_phase"] = "climb"
            if status.mode == Mode.TAKEOFF:
                height = status.takeoff_height_m
                changes["takeoff_target_ned"] = np.array([here[0], here[1], self._home.position_ned[2] - height])
            self._publish(**changes)
        elif status.armed and not before.armed:
            self._publish(hold_ned=here.copy())

    def setpoint(self) -> Setpoint | None:
        """This step's setpoint for the position controller (None: disarmed)."""
        status, nav = self._topics.vehicle_status.latest, self.state
        if not status.armed:
            return None
        offboard = self._topics.offboard_setpoint.latest
        if status.mode == Mode.OFFBOARD and offboard is not None:
            o = offboard
            return Setpoint(o.position_ned, o.velocity_ned, o.yaw_rad, o.yaw_rate_rad_s)
        if status.mode == Mode.TAKEOFF and nav.takeoff_target_ned is not None:
            return self._takeoff_setpoint(nav, status)
        if status.mode == Mode.LAND:
            return self._descend_setpoint(nav.hold_ned)
        if status.mode == Mode.RTL:
            return self._rtl_setpoint(nav)
        # LOITER, POSCTL (no sticks: hold), and OFFBOARD before a first setpoint.
        if self._topics.land_detected.latest.landed == Landed.ON_GROUND:
            return Setpoint()  # idling on the ground
        return Setpoint(position_ned=nav.hold_ned.copy())

    def _takeoff_setpoint(self, nav: NavigatorState, status: VehicleStatus) -> Setpoint:
        # The setpoint climbs at MPC_TKO_SPEED from where the take-off began; the position loop
        # follows it and settles on the target.
        target = nav.takeoff_target_ned.copy()
        if abs(self._topics.vehicle_state.latest.position_ned[2] - target[2]) < 0.1:
            self._request_mode(ModeRequest(Mode.LOITER, "take-off done"))
            self._publish(hold_ned=target)  # hold the take-off altitude, not where the climb was
            return Setpoint(position_ned=target)
        climbed = self._params["MPC_TKO_SPEED"] * (self._out.now_s - status.mode_since_s)
        ramp = target.copy()
        ramp[2] = max(target[2], nav.hold_ned[2] - climbed)
        return Setpoint(position_ned=ramp)

    def _descend_setpoint(self, over_ned: np.ndarray) -> Setpoint:
        here = self._topics.vehicle_state.latest.position_ned
        horizontal = 1.0 * (over_ned[:2] - here[:2])  # hold the spot while descending
        down = self._params["MPC_LAND_SPEED"]
        return Setpoint(velocity_ned=np.array([horizontal[0], horizontal[1], down]))

    def _rtl_setpoint(self, nav: NavigatorState) -> Setpoint:
        here, home = self._topics.vehicle_state.latest.position_ned, self._home.position_ned
        return_z = home[2] - self._params["RTL_RETURN_ALT"]
        if nav.rtl_phase == "climb":
            target = np.array([here[0], here[1], min(return_z, here[2])])
            if abs(here[2] - target[2]) < 0.2:
                self._publish(rtl_phase="return")
            return Setpoint(position_ned=target)
        if nav.rtl_phase == "return":
            target = np.array([home[0], home[1], min(return_z, here[2])])
            if np.linalg.norm(here[:2] - home[:2]) < 0.3:
                self._publish(rtl_phase="land")
            return Setpoint(position_ned=target)
        return self._descend_setpoint(home)
