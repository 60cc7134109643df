name: broken
frame: NED
start: [0.0, 0.0, -2.0]
reference:
  kind: polyline
  points: [[0, 0, -2], [10, 0, -2]]
  speed_mps: 3.0
goal_radius_m: 0.3
timeout_s: 60
obstacles:
  - {kind: box, center: [5, 1, -2.5], size: [1.0, 1.0, 5.0]}
