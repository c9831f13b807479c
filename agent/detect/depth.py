"""Pedestrian detection for RGB-D cameras (`kind: depth`): the foreground is what is nearer than the
background depth; each blob's pixels are back-projected to 3-D and the blob kept if its 3-D height and width
are a person's. Positions are camera-frame 3-D points (OpenCV axes, metres)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

import cv2
import numpy as np

from agent.detect.background import clean_mask, odd
from agent.detect.base import Detections, DetectorContext, DetectorSettings, PersonSizeLimits
from agent.ground_mapping import GroundPlane, PositionFrame, backproject_depth_image
from agent.sources import Frame
from shared.config_loader import bounded
from shared.errors import ConfigError


@dataclass(frozen=True)
class DepthDetectorConfig:
    """Settings of `DepthForegroundDetector`.

    min_diff_m, rel_diff: a pixel is foreground where it is nearer than the background by more than
      max(min_diff_m, rel_diff * depth) (depth noise grows with distance).
    step: process every step-th pixel in both directions (2 = a quarter of the work).
    open_px, close_px: clean-up sizes in full-resolution pixels.
    min_points: blobs with fewer valid (sub-sampled) depth pixels are dropped.
    foreground_where_no_background: pixels with depth where the background has none count as foreground.
    """

    min_diff_m: float = 0.15
    rel_diff: float = 0.05
    step: int = 2
    open_px: int = 5
    close_px: int = 9
    min_points: int = 40
    foreground_where_no_background: bool = False
    size: PersonSizeLimits = field(default_factory=PersonSizeLimits)

    def __post_init__(self) -> None:
        if not (self.min_diff_m > 0 and self.rel_diff >= 0):
            raise ConfigError(f"depth detector: need min_diff_m > 0 and rel_diff >= 0, got "
                              f"{self.min_diff_m}, {self.rel_diff}")
        if not (isinstance(self.step, int) and self.step >= 1):
            raise ConfigError(f"depth detector: 'step' must be an integer >= 1, got {self.step!r}")
        if self.min_points < 1:
            raise ConfigError(f"depth detector: 'min_points' must be >= 1, got {self.min_points}")


def depth_foreground(
    depth_m: np.ndarray, background_m: np.ndarray, min_diff_m: float, rel_diff: float,
    where_no_background: bool = False,
) -> np.ndarray:
    """(H, W) uint8 mask (255): valid depth nearer than the background by max(min_diff_m, rel_diff * depth).

    Both inputs are (H, W) float z-depth in metres with NaN (or <= 0) as "no measurement".
    """
    d = np.asarray(depth_m, dtype=np.float32)
    bg = np.asarray(background_m, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0)
        bg_valid = np.isfinite(bg) & (bg > 0)
        nearer = valid & bg_valid & (bg - d > np.maximum(min_diff_m, rel_diff * d))
    if where_no_background:
        nearer |= valid & ~bg_valid
    return nearer.astype(np.uint8) * 255


class DepthForegroundDetector:
    """Persons as blobs nearer than the background depth, back-projected to 3-D (camera frame).

    k: (3, 3) intrinsics of the depth image (registered to colour); plane: the ground plane in the camera
    frame, which says which way is up for measuring a blob's height (only its `up` is used); the
    position is the per-axis median of the blob's 3-D points: the body's centre, camera frame, metres;
    the confidence is the share of the blob's (cleaned-up) pixels that have depth.
    The background is the depth image given to `set_background`, or else the first frame seen; after that
    it is pushed farther wherever a frame sees farther than it (something that stood there has left).
    """

    frame: PositionFrame = "camera"  # 3-D points back-projected from depth

    def __init__(self, config: DepthDetectorConfig, k: np.ndarray, plane: GroundPlane) -> None:
        self.config = config
        self.k = np.asarray(k, dtype=np.float64)
        self.plane = plane
        self._background: np.ndarray | None = None
        s = config.step
        # intrinsics of the sub-sampled image: pixel (u, v) there is (s*u, s*v) here
        self._k_small = self.k.copy()
        self._k_small[:2] /= s

    def _sub(self, depth: np.ndarray) -> np.ndarray:
        d = np.asarray(depth, dtype=np.float32)
        if d.ndim != 2:
            raise ConfigError(f"depth detector: expected an (H, W) depth image in metres, got {d.shape}")
        s = self.config.step
        return d[::s, ::s] if s > 1 else d

    def set_background(self, depth_m: np.ndarray) -> None:
        """Use this (H, W) depth image (metres, NaN = none) as the empty scene."""
        self._background = self._sub(depth_m).copy()

    def detect_frame(self, frame: Frame) -> Detections:
        """`detect` of the frame's depth (the `Detector` protocol); nothing for a frame without depth."""
        if frame.depth is None:
            return Detections.empty("camera")
        return self.detect(frame.depth)

    def detect(self, depth_m: np.ndarray) -> Detections:
        """The people of one (H, W) depth image (metres, NaN = none), camera frame."""
        d = self._sub(depth_m)
        c = self.config
        if self._background is None:
            self._background = d.copy()
            return Detections.empty("camera")
        if d.shape != self._background.shape:
            raise ConfigError(f"depth detector: depth {np.shape(depth_m)} does not match the background")
        raw = depth_foreground(d, self._background, c.min_diff_m, c.rel_diff, c.foreground_where_no_background)
        with np.errstate(invalid="ignore"):
            farther = np.isfinite(d) & (~np.isfinite(self._background) | (d > self._background + c.min_diff_m))
        self._background[farther] = d[farther]
        s = c.step
        mask = clean_mask(raw, odd(max(1, c.open_px // s)) if c.open_px else 0,
                          odd(max(1, c.close_px // s)) if c.close_px else 0)
        return self._blobs_3d(d, mask)

    def _blobs_3d(self, d: np.ndarray, mask: np.ndarray) -> Detections:
        c = self.config
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        up = self.plane.up
        pos, conf, hgt, wid, boxes = [], [], [], [], []
        s = c.step
        for i in range(1, n):
            x, y, w, h, area = (int(v) for v in stats[i])
            if area < c.min_points:
                continue
            sub_mask = labels[y:y + h, x:x + w] == i
            k = self._k_small.copy()
            k[0, 2] -= x
            k[1, 2] -= y
            pts, _ = backproject_depth_image(d[y:y + h, x:x + w], k, sub_mask)
            if len(pts) < c.min_points:
                continue
            centre = np.median(pts, axis=0)
            heights = pts @ up
            across_axis = np.cross(up, centre)
            nrm = np.linalg.norm(across_axis)
            if nrm < 1e-9:
                continue
            acr = pts @ (across_axis / nrm)
            h_lo, h_hi = np.quantile(heights, [0.01, 0.99])
            a_lo, a_hi = np.quantile(acr, [0.02, 0.98])
            pos.append(centre)
            hgt.append(h_hi - h_lo)
            wid.append(a_hi - a_lo)
            conf.append(len(pts) / float(area))
            boxes.append([x * s, y * s, w * s, h * s])
        if not pos:
            return Detections.empty("camera")
        height_m, width_m = np.array(hgt), np.array(wid)
        keep = c.size.accepts(height_m, width_m, np.full(len(pos), np.nan))
        return Detections(
            positions=np.array(pos)[keep],
            confidence=np.clip(np.array(conf), 1e-3, 1.0)[keep],
            frame="camera",
            boxes_px=np.array(boxes, dtype=np.float64)[keep],
            anchors_px=np.full((int(keep.sum()), 2), np.nan),
            height_m=height_m[keep],
            width_m=width_m[keep],
            from_depth=True,
        )


# ----------------------------------------------------------------------------------------------------------
# Settings in the agent's config, and the factory


@dataclass(frozen=True)
class DepthSettings(DetectorSettings):
    """`source.detector` with `kind: depth`: nearer than the background depth, back-projected to 3-D (what
    is not here keeps `DepthDetectorConfig`'s defaults).

    depth_min_diff_m, depth_rel_diff: nearer than the background by this much, or by this share of the
    depth, whichever is more. depth_step: every step-th pixel in both directions.
    depth_where_no_background: pixels with depth where the empty scene has none (sky, beyond range) are
    foreground until the detector learns them (off by default: real sensors' holes flicker).
    """

    kind: Literal["depth"] = "depth"
    depth_min_diff_m: float = bounded(0.15, 0.001, 10.0)
    depth_rel_diff: float = bounded(0.05, 0.0, 1.0)
    depth_step: int = bounded(2, 1, 16)
    depth_where_no_background: bool = False

    needs_depth: ClassVar[bool] = True
    places_by_depth: ClassVar[bool] = True


def build(settings: DepthSettings, ctx: DetectorContext) -> DepthForegroundDetector:
    """The depth detector `settings` describe, with the context's intrinsics and ground plane; its
    background is the context's empty-scene depth (simulated sources), else learned from the frames."""
    if ctx.k is None:
        raise ConfigError("source.intrinsics: the depth detector needs [fx, fy, cx, cy]")
    det = DepthForegroundDetector(
        DepthDetectorConfig(min_diff_m=settings.depth_min_diff_m, rel_diff=settings.depth_rel_diff,
                            step=settings.depth_step,
                            foreground_where_no_background=settings.depth_where_no_background,
                            size=settings.size_limits()), ctx.k, ctx.plane)
    if ctx.background_depth is not None:
        det.set_background(ctx.background_depth)
    return det
