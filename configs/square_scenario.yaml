# Two level RGB-D cameras on two sides of a square, their optical axes 90 degrees apart, and nothing else to
# see but the people crossing it: no walls, no clutter, so the cameras share no background for ORB features
# and only the pedestrians both see can place one relative to the other (ego pose_from_tracks).
# World frame: X, Y on the ground in metres, Z up; yaw is the optical axis' heading from +X, counter-clockwise.
site: demo
target_height_m: 1.0
cameras:
  - name: south            # the ego's camera: 6 m south of the square's centre, looking north
    position: [0.0, -6.0, 1.5]
    yaw_deg: 90.0
    max_range_m: 14.0
    fps: 10
  - name: east             # 6 m east of it, looking west
    position: [6.0, 0.0, 1.5]
    yaw_deg: 180.0
    max_range_m: 14.0
    fps: 10
walkers:
  # loops of different shapes, speeds and phases inside the 5 m square both cameras see
  - waypoints: [[-2.0, -2.0], [2.0, -1.5], [1.5, 2.0], [-1.5, 1.5]]
    speed: 1.2
  - waypoints: [[-2.2, 0.0], [2.2, 0.5]]
    speed: 1.0
    start_s: 1.0
  - waypoints: [[0.5, -2.2], [-0.5, 2.2], [1.8, 1.0]]
    speed: 1.1
    start_s: 2.0
  - waypoints: [[1.0, -1.0], [-1.0, -1.8], [-1.8, 1.0], [0.8, 2.0]]
    speed: 0.9
    start_s: 3.0
