# The ego node of the demo: it sits on camera cam2 and fuses cam1's tracks into its own frame.
site: demo
name: ego1
camera: cam2
agents: [cam1, cam2]
# Surveyed poses: taken here from the demo scenario's camera placement (the simulator's truth).
poses_from_scenario: demo_scenario.yaml
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]
forecaster:
  kind: constant_velocity   # or: lstm (TorchScript model, MC dropout)
  n_samples: 50
  threads: 2
  seed: 7
fusion:
  gate_m: 1.0
  max_age_s: 2.0
max_wait_s: 0.25
recording:
  dir: ../recordings
  rotate_mb: 256
  rotate_s: 3600
  chunk_kb: 256
  flush_s: 1.0
