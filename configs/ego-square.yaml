# The ego of configs/square_scenario.yaml: on camera `south`; camera `east` shares no background with it, so
# its pose comes from the pedestrians both cameras track (pose_from_tracks), registry source `tracks`.
site: demo
name: ego1
camera: south
agents: [south, east]
pose_recovery:
  enabled: true           # tried, and refused: no shared features; a features estimate would replace `tracks`
pose_from_tracks:
  enabled: true
  default_std_m: 0.3      # the sigma of a track the wire gives without a covariance
  max_chain_pairs: 8
forecaster:
  kind: constant_velocity
state_dir: ../state
recording:
  dir: ../recordings
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]
