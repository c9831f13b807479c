"""The simulator and everything built on it: pedestrians and detections (`simulator`), the rendered RGB-D
views (`render`, `footage`), the offline run of every camera (`simulate`) and the simulated detection
sources (`sources`). Imported only when a `simulated*` source is configured or a tool asks for it: the live
agent on a real camera never loads it."""
