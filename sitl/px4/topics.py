"""The messages the parts of the PX4 emulation exchange, after PX4's uORB topics.

A `Topic` holds the latest message of one kind and tells its subscribers, at once, of each new one: the
commander publishes `VehicleStatus`, the land detector `LandDetected`, the offboard interface
`OffboardSetpoint`, the navigator `NavigatorState`, the simulation the vehicle's `VehicleState` (PX4's
vehicle_local_position, from an ideal estimator). Every message is frozen: a part changes what it owns by
publishing a new one, and reads the others' latest.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Generic, NamedTuple, TypeVar

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sitl.vehicle import VehicleState

Address = tuple[str, int]
T = TypeVar("T")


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


class Landed(enum.IntEnum):
    ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
    IN_AIR = mavlink.MAV_LANDED_STATE_IN_AIR
    TAKEOFF = mavlink.MAV_LANDED_STATE_TAKEOFF
    LANDING = mavlink.MAV_LANDED_STATE_LANDING


@dataclass
class Home:
    lat_deg: float = 47.397742  # PX4 SITL's default home (Zurich)
    lon_deg: float = 8.545594
    alt_m: float = 488.0  # AMSL of the ground at home
    position_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass(frozen=True)
class Event:
    """Something the ground-truth log should hold: a mode change, a failsafe, a crash, a disarm."""

    t_s: float
    kind: str
    text: str


@dataclass(frozen=True)
class VehicleStatus:
    """The commander's state (PX4's vehicle_status): arming, the navigation mode and since when.

    takeoff_height_m: in AUTO.TAKEOFF, the height above home to climb to (None in every other mode)."""

    armed: bool = False
    mode: Mode = Mode.LOITER
    crashed: bool = False
    armed_at_s: float = 0.0
    mode_since_s: float = 0.0
    takeoff_height_m: float | None = None


@dataclass(frozen=True)
class LandDetected:
    """The land detector's verdict (PX4's vehicle_land_detected); since_s: when it last touched down
    (None in the air, and on the ground before a first landing)."""

    landed: Landed = Landed.ON_GROUND
    since_s: float | None = None


@dataclass(frozen=True)
class OffboardSetpoint:
    """The latest SET_POSITION_TARGET_LOCAL_NED, converted to local NED."""

    received_s: float
    position_ned: np.ndarray | None
    velocity_ned: np.ndarray | None
    yaw_rad: float | None
    yaw_rate_rad_s: float | None


@dataclass(frozen=True)
class NavigatorState:
    """What the navigator flies to: the point it holds (LOITER, POSCTL, LAND), the AUTO.TAKEOFF target and
    the phase of AUTO.RTL ("climb", "return", "land")."""

    hold_ned: np.ndarray | None = None
    takeoff_target_ned: np.ndarray | None = None
    rtl_phase: str = "climb"


@dataclass(frozen=True)
class VehicleCommand:
    """A COMMAND_LONG or COMMAND_INT (PX4's vehicle_command): its seven parameters, who sent it and from where."""

    command: int
    params: tuple[float, ...]
    source_system: int
    source_component: int
    sender: Address | None

    def int_param(self, i: int) -> int:
        """Parameter i (0-based) as an integer; NaN (MAVSDK's "unused") and infinities read as 0."""
        x = self.params[i]
        return int(round(x)) if math.isfinite(x) else 0


class ModeRequest(NamedTuple):
    """The navigator asks the commander for a mode, unchecked (a take-off that is done goes to AUTO.LOITER)."""

    mode: Mode
    why: str


class Topic(Generic[T]):
    """The latest message of one kind; each subscriber is called with every new one, as it is published."""

    def __init__(self, first: T):
        self.latest = first
        self._subscribers: list[Callable[[T], None]] = []

    def subscribe(self, callback: Callable[[T], None]) -> None:
        self._subscribers.append(callback)

    def publish(self, msg: T) -> None:
        self.latest = msg
        for callback in self._subscribers:
            callback(msg)


@dataclass
class Topics:
    """Every topic of one vehicle."""

    vehicle_state: Topic[VehicleState]
    vehicle_status: Topic[VehicleStatus] = field(default_factory=lambda: Topic(VehicleStatus()))
    land_detected: Topic[LandDetected] = field(default_factory=lambda: Topic(LandDetected()))
    offboard_setpoint: Topic[OffboardSetpoint | None] = field(default_factory=lambda: Topic(None))
    navigator_state: Topic[NavigatorState] = field(default_factory=lambda: Topic(NavigatorState()))
