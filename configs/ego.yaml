# The ego node of the demo: it sits on camera cam2 and fuses cam1's tracks into its own frame.
site: demo
name: ego1
camera: cam2
agents: [cam1, cam2]
# What the ego subscribes to: site (everything under coop/<site>/**) or agents (only the listed agents'
# tracks: give this to every ego of a site that runs several; deploy/README.md, "Several egos").
subscribe: site
# Poses of the other cameras are recovered from their shared ORB features (pose_recovery below) and kept in
# state_dir. Surveyed poses, if you have them, override recovery:
#   poses: {cam1: {rpy_deg: [0.0, 0.0, 30.0], t: [1.5, 0.0, 0.4]}}
# or take them from a scenario file (the simulator's truth):
#   poses_from_scenario: demo_scenario.yaml
pose_recovery:
  enabled: true
  method: auto            # rigid3d when both cameras have depth, else pnp, else essential
  min_inliers: 15
  max_rotation_sigma_deg: 1.0
  max_translation_sigma_m: 0.10
  retry_s: 5.0
# Poses from the pedestrians both cameras track (ego/track_pose.py): places a camera that shares no background
# with any other (registry source `tracks`), checks every other pose (health: pose_tracks_disagree_<cam>), and
# withholds a camera's tracks while its pose no longer fits (bumped). Never replaces a configured pose.
pose_from_tracks:
  enabled: true
  default_std_m: 0.3          # sigma of a track sent without a covariance
  max_chain_pairs: 8          # extra pairs watched to chain a camera through one already placed
  max_estimates_per_tick: 1   # full estimates per tick on average, over all pairs
  # estimator: {window_ticks: 25, accumulate_ticks: 25, min_associations: 3, ...}   # TrackPoseConfig, ego/pose/track_config.py
state_dir: ../state
bus:
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]
forecaster:
  kind: lstm                # MC-dropout LSTM (ego/models/default.pt); or constant_velocity; or social
                            # (with model: ../ego/models/social_<fold>.pt, no social default shipped)
  n_samples: 50
  threads: 2                # cores per call: the LSTM runs its pedestrians as that many parts at once
  # parts: true             # false: one call on `threads` torch threads (the runtime before 2026-12-18)
  seed: 7
fusion:
  gate_m: 1.0
  # a camera's new sighting joins a track another camera sees at the same tick only if the two agree
  # within their covariances at this probability (chi^2, 2 dof; 1.0 = the gate alone)
  # consistency_probability: 0.9999
  max_age_s: 2.0
  # the observed window a forecast starts from: Kalman-smoothed states of every camera's positions of the track
  # (kalman, the default) or the fused positions with backward differences; the smoother's white acceleration
  # and, on two steps in a row its prediction cannot explain, its manoeuvre noise (m/s^2, `coop fit-window`)
  # window: kalman
  # window_accel_std: 0.125
  # window_maneuver_accel_std: 0.4   # 0 = off
  # each forecast's covariance carries the uncertainty of the state it starts from: the fused position's
  # (tracker and pose) and, with the kalman window, the smoothed velocity's, propagated by constant velocity
  # state_uncertainty: true
  # velocity_uncertainty: true
# The regions published with every forecast (ForecastBatch v2: per step the Mahalanobis radius holding 90 % and
# 95 %, from <model>.regions.json, `coop fit-regions`) and their online calibration by what the ego sees later
# calibration: {regions: true, enabled: true, gamma: 0.02, targets: [0.9, 0.95], max_log_scale: 2.3}
max_wait_s: 0.25
recording:
  dir: ../recordings
  rotate_mb: 256
  rotate_s: 3600
  chunk_kb: 256
  flush_s: 1.0
  # max_total_mb: 10000   # keep this ego's recordings under a total: the oldest are removed first (default: none)
  # keep_days: 30         # remove recordings older than this (default: none)
  # retry_s: 5.0          # a full or read-only disk: a new file (and the pose state) is tried this often
  # Foxglove scene channels beside the coop channels (cameras, tracks, forecasts in 3-D; README "Viewing a
  # recording"). Off by default; `coop export-scene` adds them to any recording afterwards.
  scene: true
  frustum: {hfov_deg: 62.7, vfov_deg: 49.1, range_m: 14.0}   # drawn for every camera
