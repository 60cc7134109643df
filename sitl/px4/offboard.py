"""PX4's offboard interface: SET_POSITION_TARGET_LOCAL_NED, checked and turned into local NED.

Frames LOCAL_NED and BODY_NED (axes turned with the heading, position relative to the vehicle); position
and/or velocity, with yaw or yaw rate. Anything else (another frame, acceleration only, NaN or inf in a
field that is used) is dropped and counted. Each accepted setpoint is published as `OffboardSetpoint`:
it keeps offboard alive in any mode, and moves the vehicle only in OFFBOARD.
"""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from perception.frames import quat_wxyz_to_euler, yaw_matrix_ned
from sitl.px4.outbox import Outbox
from sitl.px4.topics import OffboardSetpoint, Topics

# SET_POSITION_TARGET_LOCAL_NED type_mask bits
_IGNORE_POS = 0b111
_IGNORE_VEL = 0b111 << 3
_IGNORE_ACC = 0b111 << 6
_IGNORE_YAW = 1 << 10
_IGNORE_YAW_RATE = 1 << 11


class Offboard:
    def __init__(self, topics: Topics, outbox: Outbox):
        self._topics = topics
        self._out = outbox
        self.dropped_setpoints = 0

    def on_set_position_target_local_ned(self, msg: mavlink.MAVLink_set_position_target_local_ned_message) -> None:
        mask = msg.type_mask
        if msg.coordinate_frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
            self.dropped_setpoints += 1
            self._out.statustext(
                mavlink.MAV_SEVERITY_WARNING,
                f"Offboard: frame {msg.coordinate_frame} unsupported, use LOCAL_NED or BODY_NED",
            )
            return
        use_pos = (mask & _IGNORE_POS) != _IGNORE_POS
        use_vel = (mask & _IGNORE_VEL) != _IGNORE_VEL
        if not use_pos and not use_vel:
            self.dropped_setpoints += 1
            self._out.statustext(mavlink.MAV_SEVERITY_WARNING, "Offboard: only position and velocity setpoints")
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
            state = self._topics.vehicle_state.latest
            _, _, heading = quat_wxyz_to_euler(state.quaternion_wxyz)
            turn = yaw_matrix_ned(heading)
            vel = turn @ vel if vel is not None else None
            pos = state.position_ned + turn @ pos if pos is not None else None
        self._topics.offboard_setpoint.publish(OffboardSetpoint(self._out.now_s, pos, vel, yaw, yaw_rate))
