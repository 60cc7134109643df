"""The simulator's contact check (not PX4's: Gazebo's, in PX4 SITL): within COLLISION_CLEARANCE_M of an
obstacle surface, the flight ends as a crash. The vehicle stops where it hit and disarms, and an emergency
STATUSTEXT and the ground-truth log say where."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flight.mission import COLLISION_CLEARANCE_M
from sitl.px4.outbox import Outbox
from sitl.px4.topics import Topics
from sitl.vehicle import VehicleState
from sitl.world import World


class CollisionCheck:
    def __init__(self, world: World | None, topics: Topics, outbox: Outbox, crash: Callable[[], None]):
        self._world = world
        self._topics = topics
        self._out = outbox
        self._crash = crash
        self.last_clearance_m = math.inf  # to the nearest obstacle, after the last step (inf: no obstacles)

    def check(self) -> None:
        if self._world is None or not self._world.has_obstacles:
            return
        state = self._topics.vehicle_state.latest
        clearance = float(self._world.clearance(state.position_ned, self._out.now_s))
        self.last_clearance_m = clearance
        if not clearance < COLLISION_CLEARANCE_M:  # (NaN: no crash)
            return
        self._crash()
        state = VehicleState(
            state.t_s,
            state.position_ned.copy(),
            np.zeros(3),
            state.quaternion_wxyz.copy(),
            np.zeros(3),
            np.zeros(3),
            state.on_ground,
        )
        self._topics.vehicle_state.publish(state)
        n, e, d = state.position_ned
        self._out.event(
            "crash",
            f"Collision at N {n:.1f} E {e:.1f} D {d:.1f}: crashed, disarmed",
            mavlink.MAV_SEVERITY_EMERGENCY,
        )
