# Camera cam1 of the demo site running the whole image pipeline: the simulator renders cam1's RGB-D
# frames with the pedestrians in them, the depth-foreground detector finds them, and the agent publishes
# their camera-frame 3-D positions (from depth), as the plain simulated source does. Relative paths are
# relative to this file. `coop-agent --config configs/agent-cam1-images.yaml`
site: demo
camera: cam1
bus:
  mode: peer
  connect: ["tcp/127.0.0.1:7447"]
source:
  kind: simulated_images
  scenario: demo_scenario.yaml
  seed: 1
  detector:
    kind: depth            # or: background (colour frames, foot point through the calibrated camera)
    depth_min_diff_m: 0.15
    depth_rel_diff: 0.05
    depth_step: 2
  frame: camera
  pixel_std_px: 2.0        # detected point's pixel noise; depth noise comes from the scenario's camera
  position_std_m: 0.1      # where in the body the detected point falls
tracker:
  accel_std: 3.0
  min_hits: 3
  max_coast_s: 1.0
publish_coasting_s: 0.8
