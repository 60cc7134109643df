# The landing check: a 6 m line whose goal stands 1.1 m above a 0.9 m box (the LiDAR, +-30 deg, cannot see
# it from the goal; it sees it on the way in). The vehicle must land beside the box, not on it.
name: landing_box_under_goal
description: "a box 0.8 x 0.8 x 0.9 m under the goal"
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
  - {kind: box, center: [6.0, 0.0, -0.45], size: [0.8, 0.8, 0.9], yaw_rad: 0.0}
vehicle: {max_speed_mps: 1.5, max_accel_mps2: 2.0}
sensor: {rate_hz: 10, range_noise_m: 0.0, dropout: 0.0}
