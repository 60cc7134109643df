# A beam across the line at flight altitude (issue 21): it is passed over or under, not round (it is 10 m
# wide). The bar is 0.3 m deep and 0.4 m high, from 1.8 to 2.2 m above the ground; the line flies at 2 m.
name: beam
description: "A horizontal beam across a straight line at flight altitude: over or under"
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
  - {kind: box, center: [7.0, 0.0, -2.0], size: [0.3, 10.0, 0.4], yaw_rad: 0.0}
vehicle: {max_speed_mps: 1.5, max_accel_mps2: 2.0}
sensor: {rate_hz: 10, range_noise_m: 0.0, dropout: 0.0}
