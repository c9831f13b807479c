"""What both the agent and the ego import: the wire messages (shared.wire), keys, geometry, config, bus, recording."""
