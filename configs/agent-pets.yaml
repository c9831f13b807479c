# A real camera: PETS 2009 S2.L1 View_001 (the shared data's development half: 400 frames, 768x576, 7 fps,
# a campus square seen from about 7 m) played as camera `pets` of the demo site. The silhouette detector
# finds people (person boxes through the camera the homography implies), their foot points go through the
# data's image -> ground homography, the tracker follows them on the ground, and the agent publishes
# ground-frame positions (X, Y, 0 on the calibration's world ground, metres). The ego needs the pose of that
# ground frame relative to its camera, X_ground = R X_ego + t; for a level ego camera whose ground (x, z)
# should meet the square's (X, Y) shifted by t:  poses: {pets: {rpy_deg: [-90, 0, 0], t: [tx, ty, 0]}}.
# Relative paths are relative to this file (the data sits in ../shared/data beside the checkout).
# `coop-agent --config configs/agent-pets.yaml`
site: demo
camera: pets
bus:
  mode: peer
  connect: ["tcp/127.0.0.1:7447"]
source:
  kind: images
  path: ../../shared/data/video/pets2009_s2l1_view001_dev/frames
  fps: 7                   # the capture rate (the original AVI header's 10 fps is wrong)
  loop: false              # after frame 399 the agent publishes empty batches
  homography: ../../shared/data/video/pets2009_s2l1_view001_dev/calibration/H_image_to_ground.txt
  homography_order: uv     # the file takes (u = column, v = row, 1)
  anchor: foot
  frame: ground
  pixel_std_px: 2.5        # a foot point is good to about 2.5 px ...
  position_std_m: 0.2      # ... and 0.2 m of where in the body it falls
  detector:
    kind: silhouette       # or: background (plain blobs)
tracker:                   # walkers on the ground at 7 fps (as `coop track-eval` scores them)
  accel_std: 1.0
  min_hits: 3
  max_coast_s: 2.0
  appearance_weight: 1.0   # tell people apart by what they wear when they pass close
publish_coasting_s: 0.8
