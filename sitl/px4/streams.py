"""PX4's mavlink module, sending side: the telemetry streams at their rates, SET_MESSAGE_INTERVAL,
REQUEST_MESSAGE and the other commands about messages, and the COMMAND_ACK of every command."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from sitl.px4.messages import ON_REQUEST, STREAMED, Snapshot
from sitl.px4.outbox import Outbox
from sitl.px4.topics import Address, Home, Topics, VehicleCommand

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


class Streams:
    def __init__(self, topics: Topics, outbox: Outbox, home: Home):
        self._topics = topics
        self._out = outbox
        self._home = home
        self._intervals_s = {msg_id: 1.0 / hz for msg_id, hz in DEFAULT_STREAMS_HZ.items()}
        self._next_due_s = dict.fromkeys(self._intervals_s, 0.0)

    def _snapshot(self) -> Snapshot:
        return Snapshot.of(self._topics, self._home, self._out.now_s)

    def telemetry(self) -> None:
        """Queue every stream that is due now."""
        now_s, snapshot = self._out.now_s, None
        for msg_id, interval in self._intervals_s.items():
            if not math.isfinite(interval) or now_s < self._next_due_s.get(msg_id, 0.0):
                continue
            builder = STREAMED.get(msg_id)
            if builder is not None:
                if snapshot is None:
                    snapshot = self._snapshot()
                self._out.send(builder(self._out.mav, snapshot))
            due = self._next_due_s.get(msg_id, now_s) + interval
            self._next_due_s[msg_id] = due if due > now_s else now_s + interval

    def command(self, cmd: VehicleCommand) -> int | None:
        """The MAV_RESULT of a command about messages; None for any other."""
        if cmd.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            p = cmd.params
            return self._set_interval(cmd.int_param(0), p[1]) if math.isfinite(p[1]) else mavlink.MAV_RESULT_DENIED
        if cmd.command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(cmd.int_param(0), cmd.sender)
        if cmd.command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._request_message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, cmd.sender)
        if cmd.command == mavlink.MAV_CMD_GET_HOME_POSITION:
            return self._request_message(mavlink.MAVLINK_MSG_ID_HOME_POSITION, cmd.sender)
        return None

    def ack(self, cmd: VehicleCommand, result: int) -> None:
        ack = self._out.mav.command_ack_encode(cmd.command, result, 0, 0, cmd.source_system, cmd.source_component)
        self._out.send(ack, cmd.sender)

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        if msg_id not in self._intervals_s and msg_id not in ON_REQUEST:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if interval_us < 0:
            self._intervals_s[msg_id] = math.inf  # -1: stop the stream
        elif interval_us == 0:
            hz = DEFAULT_STREAMS_HZ.get(msg_id)
            self._intervals_s[msg_id] = 1.0 / hz if hz else math.inf
        else:
            self._intervals_s[msg_id] = max(interval_us * 1e-6, 0.002)
        self._next_due_s[msg_id] = self._out.now_s
        return mavlink.MAV_RESULT_ACCEPTED

    def _request_message(self, msg_id: int, sender: Address | None) -> int:
        builder = ON_REQUEST.get(msg_id) or STREAMED.get(msg_id)
        if builder is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        self._out.send(builder(self._out.mav, self._snapshot()), sender)
        return mavlink.MAV_RESULT_ACCEPTED
