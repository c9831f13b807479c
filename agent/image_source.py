"""Image-pipeline detection sources for coop-agent: frames -> person detector -> metric positions with
covariances, behind the daemon's `DetectionSource` interface (`fps`, `frame`, `detections(t)`,
`features(sender, stamp)`).

`RecordedImageSource` plays a video, an image folder or a TUM RGB-D folder (`agent.sources`) on the agent's
clock: the recording's first frame is shown at the first call, and each later call takes the frames that
are due (at least one, skipping those more than half a frame late); live devices and streams simply give
their newest frame. (The simulator's rendered frames are `agent.sim.sources.SimulatedImageSource`.)

Covariances: a detection's point is uncertain by the sensor's noise propagated through the mapping
(depth: sigma_z = a + b z^2 along the ray and the pixel noise across it; ground mappings: the pixel noise
through the mapping's Jacobian), plus `position_std_m` in every direction for where in the body the
detected point falls.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from agent.detect.base import Detections, Detector
from agent.ground_mapping import GroundMapping, PositionFrame
from agent.sources import Frame
from shared.errors import ConfigError
from shared.features import DEFAULT_N_FEATURES, extract_features
from shared.wire import Features, Intrinsics

log = logging.getLogger("coop-agent")


# ----------------------------------------------------------------------------------------------------------
# Covariance models and centre corrections (pure functions of arrays)


def depth_covariances(points: np.ndarray, k: np.ndarray, pixel_std_px: float, depth_noise_a: float,
                      depth_noise_b: float, position_std_m: float) -> np.ndarray:
    """(M, 3, 3) camera-frame covariances (m^2) of (M, 3) camera-frame points measured by depth.

    x = (u - cx) z / fx: pixel noise moves a point across the ray by pixel_std * z / f, depth noise
    sigma_z = a + b z^2 moves it along the ray (first order); plus position_std_m^2 I.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    z = np.maximum(pts[:, 2], 0.1)
    sz = depth_noise_a + depth_noise_b * z * z
    j = np.zeros((len(pts), 3, 3))
    j[:, 0, 0] = pixel_std_px * z / k[0, 0]
    j[:, 1, 1] = pixel_std_px * z / k[1, 1]
    j[:, 0, 2] = pts[:, 0] / z * sz
    j[:, 1, 2] = pts[:, 1] / z * sz
    j[:, 2, 2] = sz
    return j @ j.transpose(0, 2, 1) + position_std_m**2 * np.eye(3)


def mapped_covariances(mapping: GroundMapping, pixels: np.ndarray, pixel_std_px: float,
                       position_std_m: float, step_px: float = 0.5) -> np.ndarray:
    """(M, 3, 3) covariances (m^2) in `mapping.frame` of the positions of (M, 2) anchor pixels: isotropic
    pixel noise through the mapping's Jacobian (central differences of `step_px`), plus position_std_m^2 I."""
    px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    m = len(px)
    if m == 0:
        return np.zeros((0, 3, 3))
    du, dv = np.array([step_px, 0.0]), np.array([0.0, step_px])
    stacked = np.concatenate([px + du, px - du, px + dv, px - dv])
    pos = mapping.to_position(stacked).reshape(4, m, 3)
    j = np.stack([(pos[0] - pos[1]) / (2 * step_px), (pos[2] - pos[3]) / (2 * step_px)], axis=2)  # (M, 3, 2)
    cov = pixel_std_px**2 * j @ j.transpose(0, 2, 1) + position_std_m**2 * np.eye(3)
    return np.where(np.isfinite(cov), cov, position_std_m**2 * np.eye(3))


def away_horizontally(points: np.ndarray, up: np.ndarray, distance_m: float) -> np.ndarray:
    """(M, 3) camera-frame points moved `distance_m` away from the camera, parallel to the ground (`up`
    is the ground's unit up vector in the camera frame): from a body's visible front to its centre."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if distance_m == 0 or len(pts) == 0:
        return pts.copy()
    flat = pts - np.outer(pts @ up, up)
    n = np.linalg.norm(flat, axis=1, keepdims=True)
    return pts + distance_m * np.where(n > 1e-9, flat / np.maximum(n, 1e-9), 0.0)


def away_on_ground(mapping: GroundMapping, anchors: np.ndarray, positions: np.ndarray, distance_m: float,
                   step_px: float = 4.0) -> np.ndarray:
    """(M, 3) ground-frame positions of foot pixels moved `distance_m` away from the camera on the ground.

    "Away" is where the image's vertical leads from the foot upwards (towards the horizon): the mapped
    direction of a step of `step_px` against `mapping.down_direction`. Needs no camera position.
    """
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if distance_m == 0 or len(pos) == 0:
        return pos.copy()
    px = np.asarray(anchors, dtype=np.float64).reshape(-1, 2)
    farther = mapping.to_position(px - step_px * mapping.down_direction(px))
    d = farther - pos
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return pos + distance_m * np.where(n > 1e-12, d / np.maximum(n, 1e-12), 0.0)


def merge_close(positions: np.ndarray, covs: np.ndarray, confidence: np.ndarray, min_separation_m: float,
                up: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Detections nearer each other than `min_separation_m` merged into one: two people's centres are never
    that close, so such pairs are one person seen as two blobs (a blob split across the vertical, a body
    in two parts). Distances are horizontal: along the plane for ground positions (Z = 0), or with the
    component along `up` removed for camera-frame points. Greedy, most confident first; a merged detection
    is the confidence-weighted mean of its parts with the most confident part's covariance.
    Returns (positions (K, 3), covs (K, 3, 3), leaders (K,): the index of each group's most confident part)."""
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    cov = np.asarray(covs, dtype=np.float64).reshape(-1, 3, 3)
    n = len(pos)
    if n < 2 or min_separation_m <= 0:
        return pos.copy(), cov.copy(), np.arange(n)
    flat = pos if up is None else pos - np.outer(pos @ up, up)
    d = np.linalg.norm(flat[:, None, :] - flat[None, :, :], axis=2)
    w = np.maximum(np.asarray(confidence, dtype=np.float64).reshape(-1), 1e-6)
    taken = np.zeros(n, dtype=bool)
    out_p, out_c, leaders = [], [], []
    for i in np.argsort(-w, kind="stable"):
        if taken[i]:
            continue
        group = np.nonzero((d[i] < min_separation_m) & ~taken)[0]
        taken[group] = True
        out_p.append((w[group, None] * pos[group]).sum(axis=0) / w[group].sum())
        out_c.append(cov[i])
        leaders.append(int(i))
    return np.array(out_p), np.array(out_c), np.array(leaders, dtype=np.int64)


# ----------------------------------------------------------------------------------------------------------
# Frames -> detections with covariances


@dataclass(frozen=True)
class ImageDetections:
    """One frame's detections: positions (M, 3) metres in `frame`, covariances (M, 3, 3) m^2, appearance
    descriptors (M, D) or None where the detector gives none, and the detector's raw output (boxes,
    anchors, sizes; positions before the centre correction and merging)."""

    positions: np.ndarray
    covs: np.ndarray
    frame: PositionFrame
    raw: Detections
    appearance: np.ndarray | None = None

    def __len__(self) -> int:
        return int(len(self.positions))


class ImageDetector:
    """A person detector with its covariance model and its centre correction.

    detector: any `Detector` (agent/detect/). mapping: the ground mapping its mapped (not depth)
    detections came through, for their covariances. k: (3, 3) intrinsics of a source with depth (depth
    covariances), else None. up: the ground's up vector in the camera frame (horizontal corrections).
    surface_to_centre_m, foot_to_centre_m: from the detected point (the body's near surface for depth
    detections, the foot point for mapped ones) to the body's centre, moved away from the camera.
    anchor: the mapped blob point ("foot" gets the correction; "head"/"centroid" are taken as the body's
    ground position already).
    """

    def __init__(self, detector: Detector, *, mapping: GroundMapping | None, k: np.ndarray | None,
                 up: np.ndarray, pixel_std_px: float, position_std_m: float, depth_noise: tuple[float, float],
                 surface_to_centre_m: float, foot_to_centre_m: float, anchor: str = "foot",
                 min_separation_m: float = 0.0) -> None:
        self.detector = detector
        self.mapping = mapping
        self.k = None if k is None else np.asarray(k, dtype=np.float64)
        self.up = np.asarray(up, dtype=np.float64)
        self.pixel_std_px = pixel_std_px
        self.position_std_m = position_std_m
        self.depth_noise = depth_noise
        self.surface_to_centre_m = surface_to_centre_m
        self.foot_to_centre_m = foot_to_centre_m
        self.anchor = anchor
        self.min_separation_m = min_separation_m
        self.frame: PositionFrame = detector.frame

    def detect(self, frame: Frame) -> ImageDetections:
        """Detect the people of one frame (image BGR uint8; depth metres, NaN/0 = none, where the
        detector uses it)."""
        raw = self.detector.detect_frame(frame)
        looks = raw.appearance if len(raw.appearance) == len(raw) and len(raw) else None
        if len(raw) == 0:
            return ImageDetections(np.zeros((0, 3)), np.zeros((0, 3, 3)), raw.frame, raw)
        pos = raw.positions
        if raw.from_depth:
            if self.k is None:
                raise ConfigError("source.intrinsics: positions from depth need [fx, fy, cx, cy]")
            pos = away_horizontally(pos, self.up, self.surface_to_centre_m)
            covs = depth_covariances(pos, self.k, self.pixel_std_px, *self.depth_noise, self.position_std_m)
        else:
            if self.mapping is None:
                raise ConfigError("source: mapped detections need a homography, or intrinsics and "
                                  "camera_height_m")
            if self.anchor == "foot":
                if raw.frame == "ground":
                    pos = away_on_ground(self.mapping, raw.anchors_px, pos, self.foot_to_centre_m)
                else:
                    pos = away_horizontally(pos, self.up, self.foot_to_centre_m)
            covs = mapped_covariances(self.mapping, raw.anchors_px, self.pixel_std_px, self.position_std_m)
        if self.min_separation_m > 0 and len(pos) > 1:
            pos, covs, leaders = merge_close(pos, covs, raw.confidence, self.min_separation_m,
                                             None if raw.frame == "ground" else self.up)
            looks = None if looks is None else looks[leaders]
        return ImageDetections(pos, covs, raw.frame, raw, looks)


# ----------------------------------------------------------------------------------------------------------
# Sources with the daemon's interface


class RecordedImageSource:
    """A recording or live camera (`open_frames()` gives its frames in time order) through `detector`,
    played on the agent's clock.

    fps: the recording's frame rate (the daemon asks for detections this often). live: every call reads
    the newest frame (devices, streams). loop: start again when the recording ends; otherwise, after the
    end, every call returns no detections and `finished` is True. intrinsics: for the features the pose
    registry asks for (None: a nominal pinhole, fx = image width, with a warning).
    """

    def __init__(self, open_frames: Callable[[], Iterator[Frame]], fps: float, detector: ImageDetector, *,
                 live: bool = False, loop: bool = False, intrinsics: Intrinsics | None = None,
                 name: str = "recording") -> None:
        self.open_frames = open_frames
        self.fps = float(fps)
        self.detector = detector
        self.frame: PositionFrame = detector.frame
        self.live = live
        self.loop = loop
        self.intrinsics = intrinsics
        self.name = name
        self.finished = False
        self.frames_read = 0
        self.frames_skipped = 0
        self.last_frame: Frame | None = None
        self.last_detections: ImageDetections | None = None
        self._appearance: np.ndarray | None = None
        self._it: Iterator[Frame] | None = None
        self._next: Frame | None = None
        self._offset: float | None = None  # agent time - recording time

    def _read(self) -> Frame | None:
        if self._it is None:
            self._it = self.open_frames()
        frame = next(self._it, None)
        if frame is not None:
            self.frames_read += 1
        return frame

    def _due(self, t: float) -> Frame | None:
        if self.finished:
            return None
        if self.live:
            return self._read()
        if self._next is None:
            self._next = self._read()
            if self._next is None:
                self.finished = True
                return None
        if self._offset is None:
            self._offset = t - self._next.t
        target = t - self._offset
        chosen, self._next = self._next, self._read()
        while self._next is not None and self._next.t <= target + 0.5 / self.fps:
            chosen, self._next = self._next, self._read()
            self.frames_skipped += 1
        if self._next is None and self.loop:
            self._it, self._offset = None, None
        elif self._next is None:
            self.finished = True
            log.info("%s: end of the recording after %d frames (%d skipped to keep up)", self.name,
                     self.frames_read, self.frames_skipped)
        return chosen

    def detections(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Positions (M, 3) m and covariances (M, 3, 3) m^2 in `frame`, from the frame due at agent time t."""
        frame = self._due(t)
        if frame is None:
            self._appearance = None
            return np.zeros((0, 3)), np.zeros((0, 3, 3))
        out = self.detector.detect(frame)
        self.last_frame, self.last_detections = frame, out
        self._appearance = out.appearance
        return out.positions, out.covs

    def appearance(self) -> np.ndarray | None:
        """The appearance descriptors of what the latest `detections` call returned (None: none given)."""
        return self._appearance

    def features(self, sender: str, stamp: float, n_features: int = DEFAULT_N_FEATURES) -> Features:
        """ORB features (with depth where the source has it) of the recording's first frame (live: of the
        newest frame). The frame is read through the playing iterator, so a device is opened only once."""
        if self.live:
            first = self._read()
        else:
            if self._next is None and self._offset is None and not self.finished:
                self._next = self._read()
            first = self._next if self._next is not None else self.last_frame
        if first is None:
            raise ConfigError(f"{self.name}: no frames to extract features from")
        intr = self.intrinsics
        if intr is None:
            h, w = first.image.shape[:2]
            log.warning("%s: no intrinsics configured: features for the pose registry use a nominal pinhole "
                        "(fx = fy = %d px): poses recovered from them are not metric", self.name, w)
            intr = Intrinsics(float(w), float(w), (w - 1) / 2.0, (h - 1) / 2.0)
        return extract_features(first.image, intr, first.depth, n_features=n_features, sender=sender, stamp=stamp)
