"""PX4, as a MAVLink peer sees it: commander (arming, modes, failsafes), navigator (take-off, hold, land,
return), the land detector, the offboard interface and the mavlink module's streams, parameters and
commands.

This is what makes the SITL vehicle indistinguishable from PX4 SITL for an unmodified MAVSDK client (and
MAVProxy or QGroundControl) in everything dualtrack and a ground station use. It speaks MAVLink 2 as
system 1, component 1. It reads no socket and no clock: the runner (sitl/runner.py) hands it the
messages that arrived and the simulation time, and sends what it queues.

The parts are PX4's and talk as PX4's do, through topics (sitl/px4/topics.py, after uORB):

| module | part | publishes |
| --- | --- | --- |
| commander.py | arming, modes, the failsafes (offboard loss, auto-disarm), its own commands | `VehicleStatus` |
| navigator.py | the setpoint of each mode: take-off, hold, AUTO.LAND, AUTO.RTL, OFFBOARD | `NavigatorState` |
| land_detector.py | on the ground, taking off, in the air, landing | `LandDetected` |
| offboard.py | SET_POSITION_TARGET_LOCAL_NED, checked and turned into local NED | `OffboardSetpoint` |
| receiver.py | each message from a peer to the part that answers it; PING, TIMESYNC, missions | `VehicleCommand` |
| streams.py, messages.py | the telemetry streams at their rates, messages on request, command acks | MAVLink |
| param_protocol.py, params.py | the parameter protocol, and the table of PX4's parameters | |
| collision.py | the simulator's contact check: a crash | `VehicleState` |

`Px4` wires them, steps them in PX4's order, and keeps the one interface the runner and the tests use.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from sitl.px4.collision import CollisionCheck
from sitl.px4.commander import FORCE_MAGIC, Commander, prearm_ok
from sitl.px4.land_detector import LandDetector
from sitl.px4.messages import EARTH_RADIUS_M, PX4_VERSION
from sitl.px4.navigator import Navigator
from sitl.px4.offboard import Offboard
from sitl.px4.outbox import Outbox
from sitl.px4.param_protocol import ParamProtocol
from sitl.px4.params import ParamTable, vehicle_limits
from sitl.px4.receiver import COMPONENT_ID, SYSTEM_ID, Receiver
from sitl.px4.streams import DEFAULT_STREAMS_HZ, Streams
from sitl.px4.topics import Address, Event, Home, Landed, Mode, OffboardSetpoint, Topic, Topics, VehicleStatus
from sitl.vehicle import VehicleModel, VehicleState
from sitl.world import World

__all__ = [
    "COMPONENT_ID",
    "DEFAULT_STREAMS_HZ",
    "EARTH_RADIUS_M",
    "FORCE_MAGIC",
    "PX4_VERSION",
    "SYSTEM_ID",
    "Address",
    "Event",
    "Home",
    "Landed",
    "Mode",
    "OffboardSetpoint",
    "Px4",
]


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
        self.outbox = Outbox(self.mav, statustext_hook)
        self.topics = Topics(vehicle_state=Topic(model.state))
        self.commander = Commander(self.topics, self.outbox, self.params, self.home)
        self.navigator = Navigator(self.topics, self.outbox, self.params, self.home, self.commander.on_mode_request)
        self.land_detector = LandDetector(self.topics, self.outbox)
        self.offboard = Offboard(self.topics, self.outbox)
        self.streams = Streams(self.topics, self.outbox, self.home)
        self.collision = CollisionCheck(world, self.topics, self.outbox, self.commander.crash)
        param_protocol = ParamProtocol(self.params, self.outbox, self._apply_limits)
        self.receiver = Receiver(self.outbox, self.commander, self.streams, self.offboard, param_protocol)
        self._apply_limits()

    # ---- what the runner and the tests read ------------------------------------------------------

    @property
    def state(self) -> VehicleState:
        """The true state of the vehicle after the last step."""
        return self.topics.vehicle_state.latest

    @property
    def status(self) -> VehicleStatus:
        return self.topics.vehicle_status.latest

    @property
    def armed(self) -> bool:
        return self.status.armed

    @property
    def crashed(self) -> bool:
        return self.status.crashed

    @property
    def mode(self) -> Mode:
        return self.status.mode

    @property
    def landed(self) -> Landed:
        return self.topics.land_detected.latest.landed

    @property
    def events(self) -> list[Event]:
        return self.outbox.events

    @property
    def dropped_setpoints(self) -> int:
        return self.offboard.dropped_setpoints

    @property
    def last_clearance_m(self) -> float:
        """To the nearest obstacle, after the last step (inf: no obstacles)."""
        return self.collision.last_clearance_m

    def prearm_ok(self) -> bool:
        return prearm_ok(self.status, self.topics.land_detected.latest)

    # ---- in and out ------------------------------------------------------------------------------

    def handle(self, msg: mavlink.MAVLink_message, sender: Address | None, now_s: float) -> None:
        """One message from a peer. Garbage never gets here (the parser drops it); a message for
        another system is ignored, as PX4 does."""
        self.outbox.now_s = now_s
        self.receiver.handle(msg, sender)

    def drain(self) -> list[tuple[mavlink.MAVLink_message, Address | None]]:
        return self.outbox.drain()

    def statustext(self, severity: int, text: str) -> None:
        self.outbox.statustext(severity, text)

    def telemetry(self, now_s: float) -> None:
        """Queue every stream that is due at now_s."""
        self.outbox.now_s = now_s
        self.streams.telemetry()

    # ---- the control loop ------------------------------------------------------------------------

    def step(self, now_s: float, dt_s: float) -> VehicleState:
        """Advance commander, navigator and the vehicle by dt_s; returns the new true state."""
        self.outbox.now_s = now_s
        vehicle_state = self.topics.vehicle_state
        if self.crashed:  # the wreck lies where it hit; time goes on
            vehicle_state.publish(dataclasses.replace(self.state, t_s=now_s))
            return self.state
        self.commander.failsafes()
        setpoint = self.navigator.setpoint()
        vehicle_state.publish(self.model.step(dt_s, setpoint, self.armed))
        self.land_detector.update()
        self.collision.check()
        return self.state

    def _apply_limits(self) -> None:
        self.model.limits = vehicle_limits(self.params)
