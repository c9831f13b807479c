# The built-in demo: two level RGB-D cameras 3 m apart, 30 degrees between their optical axes, and a wall
# that hides part of the walkway from cam2 (the ego) but not from cam1.
# World frame: X, Y on the ground in metres, Z up; yaw is the optical axis' heading from +X, counter-clockwise.
site: demo
target_height_m: 1.0
cameras:
  - name: cam1
    position: [0.0, -1.5, 1.5]
    yaw_deg: 15.0
    max_range_m: 14.0
    fps: 10
  - name: cam2
    position: [0.0, 1.5, 1.5]
    yaw_deg: -15.0
    max_range_m: 14.0
    fps: 10
walls:
  # x1, y1, x2, y2: a 1.8 m wall 3 m in front of cam2
  - [3.0, 0.6, 3.0, 2.4]
  # a building facade behind the walkway (everyone walks in front of it: it hides nobody)
  - [15.0, -9.0, 15.0, 9.0]
wall_height_m: 2.5
# render-only clutter (lower than the tracked point, so it hides nobody): texture for pose recovery
boxes:
  - {center: [12.5, -5.0], size: [1.0, 1.2, 0.9], yaw_deg: 20}
  - {center: [13.0, 0.5], size: [1.5, 0.8, 0.7], yaw_deg: -10}
  - {center: [12.0, 5.0], size: [0.9, 0.9, 0.9], yaw_deg: 35}
  - {center: [6.0, -5.5], size: [1.2, 0.7, 0.6], yaw_deg: 0}
walkers:
  # crosses the walkway: seen by the ego at first, then hidden behind the wall (intermittent for the ego)
  - waypoints: [[7.6, -3.6], [7.8, 3.6], [9.0, 3.6], [8.8, -3.6]]
    speed: 1.2
  # walks along the near side, seen by both cameras
  - waypoints: [[4.5, -2.0], [11.0, -2.4], [11.0, -3.4], [4.5, -3.0]]
    speed: 1.0
    start_s: 1.0
  # walks behind the wall as seen from the ego: only cam1 sees it
  - waypoints: [[5.5, 2.4], [11.0, 2.0], [11.0, 3.0], [5.5, 3.4]]
    speed: 1.1
    start_s: 2.0
