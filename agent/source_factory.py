"""The agent's detection source, built from its validated `SourceConfig` by kind (`SOURCES`): a real
recording or camera through the detector and ground mapping the config names, or (imported only when
configured) the simulator's detections or its rendered frames (`agent.sim`)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Protocol

import numpy as np

from agent.config import AgentConfig, SourceConfig
from agent.detect.base import DetectorContext
from agent.detect.registry import build_detector
from agent.ground_mapping import (
    CameraGroundMapping,
    GroundMapping,
    GroundPlane,
    HomographyMapping,
    ground_plane_from_tilt,
    read_homography,
)
from agent.image_source import ImageDetector, RecordedImageSource
from agent.sources import Frame, ImageFolderSource, TumRgbdSource, VideoSource, parse_capture_spec
from shared.errors import ConfigError
from shared.features import DEFAULT_N_FEATURES
from shared.wire import Features, Intrinsics

# From a detected point to the body's centre, metres, when the config leaves it unset. Depth: a body's
# pixels show its near surface; for a real person the median lies about 0.1 m in front of the axis (the
# simulator's cylinders have their own, `agent.sim.sources.SIM_SURFACE_TO_CENTRE_M`). Foot points: the
# mean of a blob's lowest 5 % of pixels sits a few rows above its front edge, which for the rendered
# cylinders lands on the axis (measured bias +0.01 m along the viewing direction): no correction unless
# configured.
REAL_SURFACE_TO_CENTRE_M = 0.1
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

    def appearance(self) -> np.ndarray | None:
        """(M, D) appearance descriptors of the detections the latest `detections` call returned, or None
        where the detector does not describe them."""
        ...

    def features(self, sender: str, stamp: float, n_features: int = DEFAULT_N_FEATURES) -> Features:
        """ORB features (at most `n_features` keypoints) of the camera's view."""
        ...


def build_image_detector(
    src: SourceConfig,
    *,
    k: np.ndarray | None,
    plane: GroundPlane,
    mapping: GroundMapping | None,
    background_image: np.ndarray | None = None,
    background_depth: np.ndarray | None = None,
    depth_noise: tuple[float, float] | None = None,
    default_surface_to_centre_m: float = REAL_SURFACE_TO_CENTRE_M,
    first_frame: Callable[[], Frame | None] = lambda: None,
) -> ImageDetector:
    """The detector `src.detector` names (built through `agent.detect.registry`), with its covariance model
    and centre corrections.

    k: intrinsics (depth detectors, DNN with depth); plane: the ground in the camera frame (its `up`
    orients heights and horizontal corrections); mapping: the ground mapping for colour detections;
    background_image / background_depth: the empty scene (else `src.detector.background`, or learned);
    depth_noise: the sensor's (a, b) of sigma_z = a + b z^2 (default: the config's);
    default_surface_to_centre_m: the centre correction of depth detections when the config leaves it
    unset; first_frame: a frame of the view, for detectors that judge it (None for live sources).
    """
    ctx = DetectorContext(plane=plane, k=k, has_depth=src.has_depth, mapping=mapping, anchor=src.anchor,
                          background_image=background_image, background_depth=background_depth,
                          first_frame=first_frame)
    detector = build_detector(src.detector, ctx)
    surface = src.surface_to_centre_m
    foot = src.foot_to_centre_m
    return ImageDetector(
        detector, mapping=mapping, k=k if src.has_depth else None, up=plane.up, pixel_std_px=src.pixel_std_px,
        position_std_m=src.position_std_m,
        depth_noise=depth_noise or (src.depth_noise_a, src.depth_noise_b),
        surface_to_centre_m=surface if surface is not None else default_surface_to_centre_m,
        foot_to_centre_m=foot if foot is not None else FOOT_TO_CENTRE_M,
        anchor=src.anchor, min_separation_m=src.min_separation_m,
    )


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

    def first_frame() -> Frame | None:
        return None if live else next(open_frames(), None)

    detector = build_image_detector(src, k=k, plane=plane, mapping=mapping, first_frame=first_frame)
    return RecordedImageSource(open_frames, fps, detector, live=live, loop=src.loop, intrinsics=intr, name=name)


def _recorded(cfg: AgentConfig) -> DetectionSource:
    src = cfg.source
    if src.path is not None and src.kind != "video" and not Path(src.path).exists():
        raise ConfigError(f"source.path: {src.path!r} does not exist")
    return build_recorded(src)


def _simulated(cfg: AgentConfig) -> DetectionSource:
    from agent.sim.sources import build_simulated  # the simulator is loaded only for a simulated source

    return build_simulated(cfg)


def _simulated_images(cfg: AgentConfig) -> DetectionSource:
    from agent.sim.sources import build_simulated_images  # the renderer is loaded only when configured

    return build_simulated_images(cfg.source, cfg.camera, cfg.clock.epoch)


# source.kind -> factory (the keys are `agent.config.SourceKind`'s values)
SOURCES: dict[str, Callable[[AgentConfig], DetectionSource]] = {
    "simulated": _simulated,
    "simulated_images": _simulated_images,
    "video": _recorded,
    "images": _recorded,
    "tum_rgbd": _recorded,
}


def build_source(cfg: AgentConfig) -> DetectionSource:
    """The detection source of agent `cfg.camera` as `cfg.source` says."""
    factory = SOURCES.get(cfg.source.kind)
    if factory is None:
        raise ConfigError(f"source.kind: expected one of {list(SOURCES)}, got {cfg.source.kind!r}")
    return factory(cfg)
