# VALIDATION mission for the brake guard's tracking of moving obstacles (policies/tracks.py, issue 16):
# not one of the paper's scenarios, and not for tuning the policies. A 0.8 x 0.8 x 2.5 m box crosses the
# path from west to east at 0.35 m/s and reaches it (east = 0, 6 m along) about when the vehicle does:
# it starts 3.2 m west at the world clock's 0 (the spawn), and the vehicle's climb takes about 3 s.
name: crossing_mover
description: "Validation (not a paper scenario): a box crossing the 12 m path at 0.35 m/s, timed to meet the vehicle"
frame: NED
start: [0.0, 0.0, -2.0]
reference:
  kind: polyline
  points:
    - [0.0, 0.0, -2.0]
    - [12.0, 0.0, -2.0]
  speed_mps: 1.0
goal_radius_m: 0.3
timeout_s: 60
obstacles:
  - {kind: box, center: [6.0, -3.2, -2.0], size: [0.8, 0.8, 2.5], yaw_rad: 0.0, velocity_mps: [0.0, 0.35, 0.0]}
vehicle: {max_speed_mps: 1.5, max_accel_mps2: 2.0}
sensor: {rate_hz: 10, range_noise_m: 0.0, dropout: 0.0}
