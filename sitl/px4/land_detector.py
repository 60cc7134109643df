"""PX4's land detector: on the ground, taking off, in the air or landing, from the true state (the model
says when it touches the ground) and the mode. It publishes `LandDetected` after every step, and
announces a landing in AUTO.LAND or AUTO.RTL."""

from __future__ import annotations

from sitl.px4.outbox import Outbox
from sitl.px4.topics import LandDetected, Landed, Mode, Topics


class LandDetector:
    def __init__(self, topics: Topics, outbox: Outbox):
        self._topics = topics
        self._out = outbox

    def update(self) -> None:
        before = self._topics.land_detected.latest
        mode = self._topics.vehicle_status.latest.mode
        if self._topics.vehicle_state.latest.on_ground:
            since = before.since_s if before.landed == Landed.ON_GROUND else self._out.now_s
            self._topics.land_detected.publish(LandDetected(Landed.ON_GROUND, since))
            if mode in (Mode.LAND, Mode.RTL) and before.landed != Landed.ON_GROUND:
                self._out.event("landed", "Landing detected")
            return
        if mode == Mode.TAKEOFF:
            landed = Landed.TAKEOFF
        elif mode == Mode.LAND or (mode == Mode.RTL and self._topics.navigator_state.latest.rtl_phase == "land"):
            landed = Landed.LANDING
        else:
            landed = Landed.IN_AIR
        self._topics.land_detected.publish(LandDetected(landed, None))
