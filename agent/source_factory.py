"""The agent's detection source, built from its validated `SourceConfig`: the simulator's detections, its
rendered frames through a detector, or a real recording / camera through the detector and ground mapping
the config names."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from agent.detect_background import (
    BackgroundDetector,
    BackgroundDetectorConfig,
    DepthDetectorConfig,
    DepthForegroundDetector,
    PersonSizeLimits,
)
from agent.detect_dnn import DnnDetector, DnnDetectorConfig
from agent.footage import SceneRenderer, ground_homography
from agent.ground_mapping import (
    CameraGroundMapping,
    GroundMapping,
    GroundPlane,
    HomographyMapping,
    ground_plane_from_tilt,
    read_homography,
)
from agent.image_source import (
    Detector,
    ImageDetector,
    RecordedImageSource,
    SimulatedImageSource,
    WithoutAreaLimit,
    horizon_in_view,
)
from agent.render import PERSON_RADIUS_M
from agent.sim_source import SimulatedSource
from agent.simulator import load_eth_ucy_tracks
from agent.sources import Frame, ImageFolderSource, TumRgbdSource, VideoSource, parse_capture_spec
from shared.config import AgentConfig, SourceConfig
from shared.errors import ConfigError
from shared.scenario import load_scenario
from shared.wire import Features, Intrinsics

# From a detected point to the body's centre, metres, when the config leaves it unset. Depth: a body's
# pixels show its near surface; for a real person the median lies about 0.1 m in front of the axis; the
# simulator's people are cylinders of radius r, whose visible half's median depth lies 0.87 r in front
# (the median of sqrt(1 - x^2) for x uniform in [-1, 1]). Foot points: the mean of a blob's lowest 5 %
# of pixels sits a few rows above its front edge, which for the rendered cylinders lands on the axis
# (measured bias +0.01 m along the viewing direction): no correction unless configured.
REAL_SURFACE_TO_CENTRE_M = 0.1
SIM_SURFACE_TO_CENTRE_M = round(0.866 * PERSON_RADIUS_M, 3)
FOOT_TO_CENTRE_M = 0.0


class DetectionSource(Protocol):
    """What coop-agent needs of a source: its frame rate, the frame its positions are in, the detections
    of the frame at a time, and the features of its view for the pose registry."""

    @property
    def fps(self) -> float:
        """Frames per second: how often the daemon asks for detections."""
        ...

    @property
    def frame(self) -> str:
        """"camera" (3-D, OpenCV camera frame) or "ground" (a ground plane's X, Y and 0)."""
        ...

    def detections(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Positions (M, 3) m and covariances (M, 3, 3) m^2 in `frame`, for the frame at time t (s)."""
        ...

    def features(self, sender: str, stamp: float) -> Features:
        """ORB features of the camera's view."""
        ...


def _read_image(path: str, what: str, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    image = cv2.imread(path, flags)
    if image is None:
        raise ConfigError(f"source.detector.{what}: {path!r} is not a readable image")
    return image


def size_limits(src: SourceConfig) -> PersonSizeLimits:
    d = src.detector
    return PersonSizeLimits(d.min_height_m, d.max_height_m, d.min_width_m, d.max_width_m, d.min_area_m2,
                            d.max_area_m2)


def build_image_detector(
    src: SourceConfig,
    *,
    k: np.ndarray | None,
    dist: np.ndarray | None,
    plane: GroundPlane,
    mapping: GroundMapping | None,
    background_image: np.ndarray | None = None,
    background_depth: np.ndarray | None = None,
    depth_noise: tuple[float, float] | None = None,
    simulated: bool = False,
) -> ImageDetector:
    """The detector `src.detector` names, with its covariance model and centre corrections.

    k, dist: intrinsics and distortion (depth detectors, DNN with depth); plane: the ground in the camera
    frame (its `up` orients heights and horizontal corrections); mapping: the ground mapping for colour
    detections; background_image / background_depth: the empty scene (else `src.detector.background`, or
    learned); simulated: the defaults of the centre corrections are the simulator's cylinders'.
    """
    d = src.detector
    kind = src.detector_kind
    limits = size_limits(src)
    det: Detector
    if kind == "depth":
        if k is None:
            raise ConfigError("source.intrinsics: the depth detector needs [fx, fy, cx, cy]")
        depth_det = DepthForegroundDetector(
            DepthDetectorConfig(min_diff_m=d.depth_min_diff_m, rel_diff=d.depth_rel_diff, step=d.depth_step,
                                foreground_where_no_background=d.depth_where_no_background,
                                size=limits), k, plane)
        if background_depth is not None:
            depth_det.set_background(background_depth)
        det, mapping_used = depth_det, None
    elif kind == "dnn":
        assert d.model is not None
        dnn_k = k if src.has_depth else None
        det = DnnDetector(DnnDetectorConfig(model_path=d.model, input_size=d.input_size,
                                            score_threshold=d.score_threshold, size=limits), mapping, dnn_k)
        mapping_used = mapping
        k = dnn_k
    else:
        if mapping is None:
            raise ConfigError("source: the background detector needs a homography, or intrinsics and "
                              "camera_height_m, to place people")
        bg = background_image
        if d.method == "image" and bg is None:
            if d.background is None:
                raise ConfigError("source.detector.background: method 'image' needs the empty scene's image")
            bg = _read_image(d.background, "background")
        roi = _read_image(d.roi, "roi", cv2.IMREAD_GRAYSCALE) if d.roi else None
        cfg = BackgroundDetectorConfig(method=d.method, scale=d.scale, threshold=d.threshold,
                                       low_threshold=d.low_threshold, history=d.history,
                                       var_threshold=d.var_threshold, min_blob_px=d.min_blob_px,
                                       anchor=src.anchor, size=limits)
        det = BackgroundDetector(cfg, mapping, background=bg if d.method == "image" else None, roi=roi)
        mapping_used = mapping
    surface = src.surface_to_centre_m
    foot = src.foot_to_centre_m
    return ImageDetector(
        det, mapping=mapping_used, k=k, up=plane.up, pixel_std_px=src.pixel_std_px,
        position_std_m=src.position_std_m,
        depth_noise=depth_noise or (src.depth_noise_a, src.depth_noise_b),
        surface_to_centre_m=surface if surface is not None else (
            SIM_SURFACE_TO_CENTRE_M if simulated else REAL_SURFACE_TO_CENTRE_M),
        foot_to_centre_m=foot if foot is not None else FOOT_TO_CENTRE_M,
        anchor=src.anchor, min_separation_m=src.min_separation_m,
    )


def area_limited(mapping: HomographyMapping, area_limit: str, first: Frame | None) -> GroundMapping:
    """The homography mapping with or without the blob-area limit: "on", "off", or "auto" (off when the
    first frame's view holds the horizon; on when there is no frame to tell)."""
    if area_limit == "off":
        return WithoutAreaLimit(mapping)
    if area_limit == "auto" and first is not None:
        h, w = first.image.shape[:2]
        if horizon_in_view(mapping.h_uv, w, h):
            return WithoutAreaLimit(mapping)
    return mapping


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
    renderer = SceneRenderer(scenario, cam, seed=src.seed)
    k = cam.intrinsics.matrix()
    plane = ground_plane_from_tilt(cam.position[2], cam.pitch_down_deg)
    mapping: GroundMapping
    if src.published_frame == "ground":
        mapping = HomographyMapping(ground_homography(cam) if src.homography is None
                                    else read_homography(src.homography, src.homography_order))
    else:
        mapping = CameraGroundMapping(k, None, plane)
    detector = build_image_detector(src, k=k, dist=None, plane=plane, mapping=mapping,
                                    background_image=renderer.background,
                                    background_depth=simulated_background_depth(renderer.background_depth),
                                    depth_noise=(cam.depth_noise_a, cam.depth_noise_b), simulated=True)
    return SimulatedImageSource(scenario, cam, renderer, detector, epoch, load_eth_ucy_tracks(scenario))


def _median_fps(times: list[float], what: str) -> float:
    dt = np.diff(np.asarray(times, dtype=np.float64))
    dt = dt[dt > 0]
    if len(dt) == 0:
        raise ConfigError(f"{what}: cannot tell the frame rate from one frame: set source.fps")
    return float(1.0 / np.median(dt))


def open_recording(src: SourceConfig) -> tuple[Callable[[], Iterator[Frame]], float, bool, str]:
    """(open_frames, fps, live, name) of a video / images / tum_rgbd source. The source is opened once
    here (so a missing file fails at start-up) and again by each later call of open_frames."""
    assert src.path is not None
    if src.kind == "video":
        spec = parse_capture_spec(src.path)
        ts = src.timestamps if src.timestamps != "names" else "auto"

        def open_video() -> VideoSource:
            return VideoSource(spec, timestamps=ts, fps=src.fps)  # type: ignore[arg-type]

        first = open_video()
        live = first.mode == "wallclock"
        fps = src.fps or first.fps
        if fps is None:
            raise ConfigError(f"source.fps: video {src.path!r} states no frame rate: set source.fps")
        held: list[VideoSource | None] = [first]

        def frames() -> Iterator[Frame]:
            vs = held[0] if held[0] is not None else open_video()
            held[0] = None  # a device is opened once; files are reopened when played again
            with vs:
                yield from vs

        return frames, float(fps), live, f"video {src.path}"
    if src.kind == "images":
        its = src.timestamps if src.timestamps in ("auto", "names", "fps") else "auto"
        folder = ImageFolderSource(src.path, timestamps=its, fps=src.fps)  # type: ignore[arg-type]
        fps = src.fps or _median_fps(folder.times, f"image folder {src.path}")
        return (lambda: iter(folder)), fps, False, f"image folder {src.path}"
    if src.kind == "tum_rgbd":
        tum = TumRgbdSource(src.path, depth_scale=src.depth_scale, require_depth=src.uses_depth)
        if len(tum) == 0:
            raise ConfigError(f"source.path: TUM folder {src.path!r} has no colour frames with depth")
        fps = src.fps or _median_fps([e[0] for e in tum.entries], f"TUM folder {src.path}")
        return (lambda: iter(tum)), fps, False, f"TUM folder {src.path}"
    raise ConfigError(f"source.kind: {src.kind!r} is not a recording")


def build_recorded(src: SourceConfig) -> RecordedImageSource:
    """A video / image folder / TUM folder source through the detector and mapping the config names."""
    open_frames, fps, live, name = open_recording(src)
    k = dist = None
    intr = None
    if src.intrinsics is not None:
        fx, fy, cx, cy = src.intrinsics
        k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        dist = np.asarray(src.distortion, dtype=np.float64) if src.distortion else None
        intr = Intrinsics(fx, fy, cx, cy, tuple(src.distortion))
    plane = ground_plane_from_tilt(src.camera_height_m or 1.0, src.camera_pitch_down_deg, src.camera_roll_deg)
    mapping: GroundMapping | None = None
    if src.published_frame == "ground" or (src.homography is not None and not src.calibrated):
        assert src.homography is not None
        mapping = HomographyMapping(read_homography(src.homography, src.homography_order))
    elif src.calibrated:
        assert k is not None
        mapping = CameraGroundMapping(k, dist, plane)
    if isinstance(mapping, HomographyMapping) and src.detector.kind != "dnn":
        mapping = area_limited(mapping, src.detector.area_limit, None if live else next(open_frames(), None))
    detector = build_image_detector(src, k=k, dist=dist, plane=plane, mapping=mapping)
    return RecordedImageSource(open_frames, fps, detector, live=live, loop=src.loop, intrinsics=intr, name=name)


def build_source(cfg: AgentConfig) -> DetectionSource:
    """The detection source of agent `cfg.camera` as `cfg.source` says."""
    src = cfg.source
    if src.kind == "simulated":
        return SimulatedSource(load_scenario(src.scenario), cfg.camera, src.seed, cfg.clock.epoch)
    if src.kind == "simulated_images":
        return build_simulated_images(src, cfg.camera, cfg.clock.epoch)
    if src.path is not None and src.kind != "video" and not Path(src.path).exists():
        raise ConfigError(f"source.path: {src.path!r} does not exist")
    return build_recorded(src)
