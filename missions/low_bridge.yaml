# A low bridge across the line (issue 21): a deck 2 m deep and 10 m wide from 1.4 m above the ground up to
# 5 m, so the way on is under it, through the 1.4 m gap; the line flies at 2 m, into the deck.
name: low_bridge
description: "A low bridge across a straight line at flight altitude: under it"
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
  - {kind: box, center: [7.0, 0.0, -3.2], size: [2.0, 10.0, 3.6], yaw_rad: 0.0}
vehicle: {max_speed_mps: 1.5, max_accel_mps2: 2.0}
sensor: {rate_hz: 10, range_noise_m: 0.0, dropout: 0.0}
