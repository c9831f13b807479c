"""The simulated cameras as detection sources, with the daemon's interface (`fps`, `frame`,
`detections(t)`, `features(sender, stamp)`):

* `SimulatedSource` (`kind: simulated`): the simulator's noisy per-frame 3-D detections (no images);
* `SimulatedImageSource` (`kind: simulated_images`): the simulator's rendered RGB-D frames of one camera
  (`agent.sim.footage`) through the configured detector, so the demo's agents can run the whole image
  pipeline instead of receiving detections.

`agent.source_factory` imports this module only when one of these kinds is configured.
"""

from __future__ import annotations

import numpy as np

from agent.config import AgentConfig, SourceConfig
from agent.ground_mapping import (
    CameraGroundMapping,
    GroundMapping,
    HomographyMapping,
    PositionFrame,
    ground_plane_from_tilt,
    read_homography,
)
from agent.image_source import ImageDetections, ImageDetector
from agent.sim.footage import SceneRenderer, ground_homography
from agent.sim.render import PERSON_RADIUS_M, render
from agent.sim.simulator import (
    EthUcyTracks,
    detect,
    detection_covariance,
    load_eth_ucy_tracks,
    pedestrian_positions,
)
from agent.source_factory import build_image_detector
from agent.sources import Frame
from shared.errors import ConfigError
from shared.features import DEFAULT_N_FEATURES, extract_features
from shared.scenario import Scenario, SimCamera, load_scenario
from shared.wire import Features, Intrinsics

# From a depth detection (the body's near surface) to its centre: the simulator's people are cylinders of
# radius r, whose visible half's median depth lies 0.87 r in front of the axis (the median of
# sqrt(1 - x^2) for x uniform in [-1, 1]).
SIM_SURFACE_TO_CENTRE_M = round(0.866 * PERSON_RADIUS_M, 3)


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
        """Positions (M, 3) m and covariances (M, 3, 3) m^2 in the camera frame, for the frame at time t
        (from the camera's `turn`, if it has one, as turned)."""
        cam = self.cam.at(t - self.epoch)
        dets = detect(self.scenario, cam, t - self.epoch, self.rng, self.eth)
        covs = np.array([detection_covariance(cam, p) for p in dets.positions]).reshape(-1, 3, 3)
        return dets.positions, covs

    def appearance(self) -> np.ndarray | None:
        """Simulated detections carry no appearance."""
        return None

    def features(self, sender: str, stamp: float, n_features: int = DEFAULT_N_FEATURES) -> Features:
        """ORB features with depth of the camera's view of the static scene (for the pose registry)."""
        return static_view_features(self.scenario, self.cam, sender, stamp, n_features)


class SimulatedImageSource:
    """Camera `cam` of `scenario` rendered with its pedestrians (RGB-D) and run through `detector`.

    Times are seconds since the epoch; scenario time is t - epoch (as `SimulatedSource`). `last_frame` and
    `last_detections` keep the latest rendered frame and its detections (for tests and diagnostics).
    """

    def __init__(self, scenario: Scenario, cam: SimCamera, renderer: SceneRenderer, detector: ImageDetector,
                 epoch: float, eth: EthUcyTracks | None) -> None:
        self.scenario = scenario
        self.cam = cam
        self.renderer = renderer
        self.detector = detector
        self.epoch = epoch
        self.eth = eth
        self.fps = cam.fps
        self.frame: PositionFrame = detector.frame
        self.last_frame: Frame | None = None
        self.last_detections: ImageDetections | None = None

    def detections(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Positions (M, 3) m and covariances (M, 3, 3) m^2 in `frame`, from the frame rendered at time t."""
        ts = t - self.epoch
        rendered = self.renderer.render(pedestrian_positions(self.scenario, ts, self.eth), int(round(ts * self.fps)))
        frame = Frame(t, rendered.image, rendered.depth)
        out = self.detector.detect(frame)
        self.last_frame, self.last_detections = frame, out
        return out.positions, out.covs

    def appearance(self) -> np.ndarray | None:
        """The appearance descriptors of the latest frame's detections (None: the detector gives none)."""
        return self.last_detections.appearance if self.last_detections is not None else None

    def features(self, sender: str, stamp: float, n_features: int = DEFAULT_N_FEATURES) -> Features:
        """ORB features with depth of the camera's view of the static scene (as `SimulatedSource`)."""
        return static_view_features(self.scenario, self.cam, sender, stamp, n_features)


def static_view_features(scenario: Scenario, cam: SimCamera, sender: str, stamp: float, n_features: int) -> Features:
    """ORB features (at most `n_features`) with depth of camera `cam`'s rendered view of the static scene."""
    image, depth, _ = render(scenario, cam)
    k = cam.intrinsics
    return extract_features(image, Intrinsics(k.fx, k.fy, k.cx, k.cy), depth, n_features=n_features, sender=sender,
                            stamp=stamp)


def simulated_background_depth(zdepth: np.ndarray) -> np.ndarray:
    """The empty scene's depth for the depth detector of simulated_images: the rendered z-depth without
    the range limit (a person before a wall beyond range is nearer than it, not compared with nothing),
    and the sky (nothing hit) as 1 km, so a person before the sky is nearer than it too (with no value
    there, the detector would learn the first person it sees there as background)."""
    return np.where(zdepth > 0, zdepth, 1000.0).astype(np.float32)


def build_simulated_images(src: SourceConfig, camera: str, epoch: float) -> SimulatedImageSource:
    """Camera `camera` of the scenario rendered with its pedestrians and run through the configured detector.

    The detector knows the camera as the simulator does: its intrinsics, its height and pitch over the
    ground, and its empty scene (the rendered background image and depth)."""
    scenario = load_scenario(src.scenario)
    cam = scenario.camera(camera)
    if cam.turn is not None:  # its renderer and detector know the camera's one pose (background, homography)
        raise ConfigError(f"{src.scenario}: cameras.{camera}.turn: a turned camera is simulated by source kind "
                          "'simulated' only, not 'simulated_images'")
    renderer = SceneRenderer(scenario, cam, seed=src.seed)
    k = cam.intrinsics.matrix()
    plane = ground_plane_from_tilt(cam.position[2], cam.pitch_down_deg)
    mapping: GroundMapping
    if src.published_frame == "ground":
        mapping = HomographyMapping(ground_homography(cam) if src.homography is None
                                    else read_homography(src.homography, src.homography_order))
    else:
        mapping = CameraGroundMapping(k, None, plane)
    detector = build_image_detector(src, k=k, plane=plane, mapping=mapping,
                                    background_image=renderer.background,
                                    background_depth=simulated_background_depth(renderer.background_depth),
                                    depth_noise=(cam.depth_noise_a, cam.depth_noise_b),
                                    default_surface_to_centre_m=SIM_SURFACE_TO_CENTRE_M)
    return SimulatedImageSource(scenario, cam, renderer, detector, epoch, load_eth_ucy_tracks(scenario))


def build_simulated(cfg: AgentConfig) -> SimulatedSource:
    """The simulated source of agent `cfg.camera`: its camera of `cfg.source.scenario`, on the clock's epoch."""
    return SimulatedSource(load_scenario(cfg.source.scenario), cfg.camera, cfg.source.seed, cfg.clock.epoch)
