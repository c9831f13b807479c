# One camera agent of the demo site (simulated source). Relative paths are relative to this file.
site: demo
camera: cam1
bus:
  mode: peer
  connect: ["tcp/127.0.0.1:7447"]
source:
  kind: simulated
  scenario: demo_scenario.yaml
  seed: 1
  # orb_features: 1500   # keypoints of the features served to the pose registry (README, "Relative pose")
tracker:
  accel_std: 3.0
  min_hits: 3
  max_coast_s: 1.0
publish_coasting_s: 0.8
