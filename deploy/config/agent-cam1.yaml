# /etc/coop/agent-cam1.yaml: camera agent cam1, read by coop-agent@cam1.service.
# As shipped, the demo site on one host: a simulated camera (configs/demo_scenario.yaml, installed beside
# this file) and Zenoh peers on 127.0.0.1. For a site of several hosts, see deploy/README.md: set
# bus.mode to client and bus.zenoh_config to client.json5 / client-tls.json5 / a client-mtls copy.
# Relative paths are relative to this file; the service can write nothing, so nothing here is written.
site: demo
camera: cam1
bus:
  mode: peer
  zenoh_config: /etc/coop/zenoh/peer-loopback.json5
  connect: ["tcp/127.0.0.1:7447"]
source:
  kind: simulated
  scenario: demo_scenario.yaml
  seed: 1
