# /etc/coop/ego.yaml: the ego node, read by coop-ego.service.
# As shipped, the demo site on one host (see agent-cam1.yaml). The service may write only /var/lib/coop
# (systemd's StateDirectory): the pose registry's state lives there and recordings in its recordings/.
site: demo
name: ego1
camera: cam2
agents: [cam1, cam2]
# What the ego subscribes to: site (everything under coop/<site>/**) or agents (only the listed agents'
# tracks: give this to every ego of a site that runs several; deploy/README.md, "Several egos").
subscribe: site
# Surveyed poses of the demo (its scenario's camera placement); a real site lists them under `poses:`.
poses_from_scenario: demo_scenario.yaml
bus:
  mode: peer
  zenoh_config: /etc/coop/zenoh/peer-loopback.json5
  listen: ["tcp/127.0.0.1:7447"]
forecaster:
  kind: constant_velocity   # or lstm, with model: /opt/coop/models/<name>.pt
  n_samples: 50
  threads: 2
# When a tick's forecasts would not fit (deploy/README.md, Load): fewer MC samples first, then the
# pedestrians hidden from this camera and nearest to it first. Health says "degraded: ..." when it happens.
budget:
  tick_budget_ms: 250
  min_samples: 10
  min_tracks: 8
recording:
  dir: /var/lib/coop/recordings
  rotate_mb: 256
  rotate_s: 3600
  chunk_kb: 256
  flush_s: 1.0
state_dir: /var/lib/coop
