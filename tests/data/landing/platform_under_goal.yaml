# The landing check: the goal stands 1.1 m above a 6 x 6 m platform 0.9 m high. No clear spot lies within
# 2.5 m of the goal, so the vehicle must hold there and not land.
name: landing_platform_under_goal
description: "a 6 x 6 m platform, 0.9 m high, under the goal: nowhere clear to land"
frame: NED
start: [0.0, 0.0, -2.0]
reference:
  kind: polyline
  points:
    - [0.0, 0.0, -2.0]
    - [6.0, 0.0, -2.0]
  speed_mps: 1.0
goal_radius_m: 0.3
timeout_s: 30
obstacles:
  - {kind: box, center: [6.0, 0.0, -0.45], size: [6.0, 6.0, 0.9], yaw_rad: 0.0}
vehicle: {max_speed_mps: 1.5, max_accel_mps2: 2.0}
sensor: {rate_hz: 10, range_noise_m: 0.0, dropout: 0.0}
