"""The simulated camera as a detection source: per-frame 3-D detections, and features of its rendered view."""

from __future__ import annotations

import numpy as np

from agent.render import render
from agent.simulator import detect, detection_covariance, load_eth_ucy_tracks
from shared.features import extract_features
from shared.scenario import Scenario
from shared.wire import Features, Intrinsics


class SimulatedSource:
    """Camera `camera` of `scenario`. Times are seconds since the epoch; scenario time is t - epoch."""

    frame = "camera"  # what the published positions are expressed in

    def __init__(self, scenario: Scenario, camera: str, seed: int, epoch: float) -> None:
        self.scenario = scenario
        self.cam = scenario.camera(camera)
        self.eth = load_eth_ucy_tracks(scenario)
        self.epoch = epoch
        self.fps = self.cam.fps
        self.rng = np.random.default_rng([seed, sum(map(ord, camera))])

    def detections(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Positions (M, 3) m and covariances (M, 3, 3) m^2 in the camera frame, for the frame at time t."""
        dets = detect(self.scenario, self.cam, t - self.epoch, self.rng, self.eth)
        covs = np.array([detection_covariance(self.cam, p) for p in dets.positions]).reshape(-1, 3, 3)
        return dets.positions, covs

    def features(self, sender: str, stamp: float) -> Features:
        """ORB features with depth of the camera's view of the static scene (for the pose registry)."""
        image, depth, _ = render(self.scenario, self.cam)
        k = self.cam.intrinsics
        return extract_features(image, Intrinsics(k.fx, k.fy, k.cx, k.cy), depth, sender=sender, stamp=stamp)
