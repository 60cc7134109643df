"""PX4's mavlink module, receiving side: each message from a peer goes to the part that answers it.

COMMAND_LONG and COMMAND_INT become a `VehicleCommand` for the commander or the streams, and every one is
acknowledged to its sender; SET_POSITION_TARGET_LOCAL_NED goes to the offboard interface, the PARAM_*
requests to the parameter protocol. PING, TIMESYNC and MISSION_REQUEST_LIST are answered here. A message
for another system, or for another component (a camera, a gimbal), is ignored, as PX4 does.
"""

from __future__ import annotations

from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from sitl.px4.commander import Commander
from sitl.px4.offboard import Offboard
from sitl.px4.outbox import Outbox
from sitl.px4.param_protocol import ParamProtocol
from sitl.px4.streams import Streams
from sitl.px4.topics import Address, VehicleCommand

SYSTEM_ID, COMPONENT_ID = 1, 1

Handler = Callable[[mavlink.MAVLink_message, Address | None], None]


class Receiver:
    def __init__(
        self, outbox: Outbox, commander: Commander, streams: Streams, offboard: Offboard, params: ParamProtocol
    ):
        self._out = outbox
        self._commander = commander
        self._streams = streams
        self._handlers: dict[str, Handler] = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_POSITION_TARGET_LOCAL_NED": lambda msg, sender: offboard.on_set_position_target_local_ned(msg),
            "PARAM_REQUEST_LIST": params.on_param_request_list,
            "PARAM_REQUEST_READ": params.on_param_request_read,
            "PARAM_SET": params.on_param_set,
            "PING": self._on_ping,
            "TIMESYNC": self._on_timesync,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
        }

    def handle(self, msg: mavlink.MAVLink_message, sender: Address | None) -> None:
        if getattr(msg, "target_system", 0) not in (0, SYSTEM_ID):
            return
        if getattr(msg, "target_component", 0) not in (0, COMPONENT_ID):
            return  # for a camera, a gimbal, ...: not the autopilot's to answer
        handler = self._handlers.get(msg.get_type())
        if handler is not None:
            handler(msg, sender)

    def _on_command_long(self, msg, sender: Address | None) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(VehicleCommand(msg.command, params, msg.get_srcSystem(), msg.get_srcComponent(), sender))

    def _on_command_int(self, msg, sender: Address | None) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z)
        self._command(VehicleCommand(msg.command, params, msg.get_srcSystem(), msg.get_srcComponent(), sender))

    def _command(self, cmd: VehicleCommand) -> None:
        result = self._commander.command(cmd)
        if result is None:
            result = self._streams.command(cmd)
        self._streams.ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED if result is None else result)

    def _on_ping(self, msg, sender: Address | None) -> None:
        if msg.target_system == 0 and msg.target_component == 0:  # a request, not a reply
            reply = self._out.mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())
            self._out.send(reply, sender)

    def _on_timesync(self, msg, sender: Address | None) -> None:
        if msg.tc1 == 0:
            self._out.send(self._out.mav.timesync_encode(int(self._out.now_s * 1e9), msg.ts1), sender)

    def _on_mission_request_list(self, msg, sender: Address | None) -> None:
        # No mission: say so, so that a ground station does not wait for one.
        count = self._out.mav.mission_count_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), 0, getattr(msg, "mission_type", 0)
        )
        self._out.send(count, sender)
