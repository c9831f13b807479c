"""The pose registry: where every other camera sits relative to the ego camera.

A pose (R, t) of camera C maps ego-camera points to C's: X_C = R X_ego + t, so C's observations come into
the ego frame as X_ego = R^T (X_C - t). The ego's own camera has the identity. Sources, strongest first:
configured (surveyed) poses, then poses derived from a scenario file (the simulator's truth).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from shared.config import EgoConfig
from shared.geometry import euler_to_matrix
from shared.messages import Header, PoseEstimate
from shared.scenario import load_scenario, relative_pose


@dataclass
class PoseEntry:
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,) m
    source: str  # configured | estimated | chained | stored
    rot_std_deg: float = 0.0
    trans_std_m: float = 0.0
    inliers: int = 0
    residual: float = 0.0
    estimated_at: float = 0.0


class PoseRegistry:
    def __init__(self, ego_camera: str) -> None:
        self.ego_camera = ego_camera
        self.entries: dict[str, PoseEntry] = {ego_camera: PoseEntry(np.eye(3), np.zeros(3), "configured")}
        self.version = 0  # bumped on every change, so the daemon knows when to publish

    def get(self, camera: str) -> PoseEntry | None:
        return self.entries.get(camera)

    def set(self, camera: str, entry: PoseEntry) -> None:
        self.entries[camera] = entry
        self.version += 1

    def to_messages(self, sender: str, seq0: int, tick: int) -> list[PoseEstimate]:
        return [
            PoseEstimate(
                Header(sender, seq0 + i, tick, time.time()), cam, self.ego_camera, e.R, e.t, e.source, True,
                e.rot_std_deg, e.trans_std_m, e.inliers, e.residual, e.estimated_at,
            )
            for i, (cam, e) in enumerate(sorted(self.entries.items()))
        ]


def registry_from_config(cfg: EgoConfig) -> PoseRegistry:
    """Scenario-derived poses first, configured (surveyed) poses override them."""
    reg = PoseRegistry(cfg.camera)
    if cfg.poses_from_scenario:
        scenario = load_scenario(cfg.poses_from_scenario)
        ego_cam = scenario.camera(cfg.camera)
        for name in cfg.agents:
            if name != cfg.camera:
                R, t = relative_pose(ego_cam, scenario.camera(name))
                reg.set(name, PoseEntry(R, t, "configured"))
    for name, pose in cfg.poses.items():
        reg.set(name, PoseEntry(euler_to_matrix(list(pose.rpy_deg)), np.asarray(pose.t, dtype=float), "configured"))
    return reg
