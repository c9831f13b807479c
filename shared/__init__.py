"""What both the agent and the ego import: messages, keys, geometry, config, bus, recording."""
