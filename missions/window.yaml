# A wall across the line with a window in it (issue 21): 10 m wide and 5 m high, so the way is through the
# 1.4 x 1.4 m window. Its centre is 0.8 m east of the line and 2.3 m up (sill at 1.6 m, top at 3.0 m): the
# line meets the wall 0.1 m west of the window, so the vehicle must step east and through.
name: window
description: "A wall across a straight line with a 1.4 m window beside the line: through it"
frame: NED
start: [0.0, 0.0, -2.0]
reference:
  kind: polyline
  points:
    - [0.0, 0.0, -2.0]
    - [14.0, 0.0, -2.0]
  speed_mps: 1.0
goal_radius_m: 0.3
timeout_s: 60
obstacles:
  - {kind: box, center: [7.0, -2.45, -2.5], size: [0.2, 5.1, 5.0], yaw_rad: 0.0}  # west of the window
  - {kind: box, center: [7.0, 3.25, -2.5], size: [0.2, 3.5, 5.0], yaw_rad: 0.0}   # east of it
  - {kind: box, center: [7.0, 0.8, -0.8], size: [0.2, 1.4, 1.6], yaw_rad: 0.0}    # below the sill
  - {kind: box, center: [7.0, 0.8, -4.0], size: [0.2, 1.4, 2.0], yaw_rad: 0.0}    # above the top
vehicle: {max_speed_mps: 1.5, max_accel_mps2: 2.0}
sensor: {rate_hz: 10, range_noise_m: 0.0, dropout: 0.0}
