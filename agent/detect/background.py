"""Pedestrian detection for static colour cameras without downloaded weights: background subtraction and
blobs (`kind: background`).

A foreground mask (OpenCV MOG2 or KNN learned over the frames, or the difference against a static
background image), morphological clean-up, connected components, then each blob is kept only if its size
in metres, measured through the ground mapping, is that of a person. A blob's position is its anchor point
mapped to metres: by default the FOOT point (the blob's extreme towards the image vertical's lower end),
which is where a person touches the ground plane. Positions are in the mapping's frame: "ground" (the
homography's plane, Z = 0) or "camera" (3-D camera frame, OpenCV axes, metres).

The RGB-D variant (nearer than the background depth) is `agent.detect.depth`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

import cv2
import numpy as np

from agent.detect.base import Anchor, Detections, DetectorContext, DetectorSettings, PersonSizeLimits
from agent.ground_mapping import GroundMapping, HomographyMapping, PositionFrame
from agent.sources import Frame
from shared.config_loader import bounded
from shared.errors import ConfigError


@dataclass(frozen=True)
class BackgroundDetectorConfig:
    """Settings of `BackgroundDetector`.

    method: "mog2" or "knn" (learned over the frames) or "image" (difference to a fixed background image).
    scale: the masks are computed on the image resized by this factor (0.5 is 4x less work).
    threshold / low_threshold: for "image", a pixel is foreground where its largest per-channel absolute
      difference (0-255, after a blur of `blur_px`) exceeds `threshold`, or exceeds `low_threshold` and is
      connected to such a pixel (hysteresis: whole people without the noise of a low threshold).
    history, var_threshold, detect_shadows, learning_rate: passed to OpenCV's MOG2/KNN (var_threshold is
      MOG2's varThreshold or KNN's dist2Threshold); shadows are never foreground.
    open_px, close_px: sizes in full-resolution pixels of the opening (removes specks) and the closing
      (joins the parts of one person); 0 skips.
    min_blob_px: blobs with fewer full-resolution pixels are dropped before measuring.
    illumination_cell_px, illumination_median_cells: for "image", the background is first scaled by a
      smooth gain (median brightness ratio over cells of this many full-resolution pixels, see
      `illumination_gain`), so a change of lighting is not foreground; 0 turns this off.
    anchor: which point of a blob is mapped: "foot" (ground contact; right for a homography fit to the
      ground, or a calibrated camera), "head" (for a homography fit to head height, as the ETH/UCY
      annotations are), "centroid".
    extreme_fraction: the share of a blob's pixels, at its lower (foot) or upper (head) end along the
      image vertical, whose mean is the foot or head point.
    split_width_m, person_width_m: blobs wider than split_width_m are split into round(width /
      person_width_m) people (groups walking side by side merge into one blob); max_group: blobs of
      more people than this are not people (a tram, a change of lighting).
    size: the person size limits a detection must meet.
    """

    method: Literal["mog2", "knn", "image"] = "mog2"
    scale: float = 1.0
    threshold: float = 50.0
    low_threshold: float = 40.0
    blur_px: int = 5
    history: int = 500
    var_threshold: float = 16.0
    detect_shadows: bool = True
    learning_rate: float = -1.0
    open_px: int = 5
    close_px: int = 9
    min_blob_px: int = 60
    illumination_cell_px: int = 16
    illumination_median_cells: int = 5
    anchor: Anchor = "foot"
    extreme_fraction: float = 0.05
    split_width_m: float = 0.8
    person_width_m: float = 0.5
    max_group: int = 4
    size: PersonSizeLimits = field(default_factory=PersonSizeLimits)

    def __post_init__(self) -> None:
        def bad(name: str, want: str) -> ConfigError:
            return ConfigError(f"background detector: '{name}' must be {want}, got {getattr(self, name)!r}")

        if self.method not in ("mog2", "knn", "image"):
            raise bad("method", "'mog2', 'knn' or 'image'")
        if not (0.05 <= self.scale <= 1.0):
            raise bad("scale", "in [0.05, 1]")
        if not (0 <= self.low_threshold <= self.threshold <= 255):
            raise ConfigError("background detector: need 0 <= low_threshold <= threshold <= 255, got "
                              f"low_threshold={self.low_threshold}, threshold={self.threshold}")
        for name in ("blur_px", "open_px", "close_px", "min_blob_px", "illumination_cell_px",
                     "illumination_median_cells"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 0):
                raise bad(name, "an integer >= 0")
        if not (self.history >= 1 and self.var_threshold > 0):
            raise ConfigError("background detector: need history >= 1 and var_threshold > 0")
        if self.anchor not in ("foot", "head", "centroid"):
            raise bad("anchor", "'foot', 'head' or 'centroid'")
        if not (0 < self.extreme_fraction <= 0.5):
            raise bad("extreme_fraction", "in (0, 0.5]")
        if not (isinstance(self.max_group, int) and self.max_group >= 1):
            raise bad("max_group", "an integer >= 1")
        if not (0 < self.person_width_m <= self.split_width_m):
            raise ConfigError("background detector: need 0 < person_width_m <= split_width_m, got "
                              f"person_width_m={self.person_width_m}, split_width_m={self.split_width_m}")


# ----------------------------------------------------------------------------------------------------------
# Masks


def odd(n: int) -> int:
    """n, or n + 1 if n is even: OpenCV kernel sides are odd."""
    return n if n % 2 == 1 else n + 1


def colour_difference(image: np.ndarray, background: np.ndarray) -> np.ndarray:
    """(H, W) uint8: the largest per-channel absolute difference of two (H, W, 3) uint8 images."""
    d = cv2.absdiff(image, background)
    if d.ndim == 2:
        return d
    b, g, r = cv2.split(d)
    return cv2.max(cv2.max(b, g), r)


def illumination_gain(image: np.ndarray, background: np.ndarray, cell_px: int, median_cells: int = 5) -> np.ndarray:
    """(H, W) float32 gain g such that image ~ g * background where the scene is unchanged.

    A lighting change (sun, cloud, auto exposure, a shadow band) multiplies the background's brightness
    smoothly; people are small next to `median_cells` x `median_cells` cells of `cell_px` pixels, so a
    median of the brightness ratio over such cells follows the lighting but not the people.
    """
    h, w = image.shape[:2]
    gi = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    gb = cv2.cvtColor(background, cv2.COLOR_BGR2GRAY) if background.ndim == 3 else background
    cw, ch = max(1, w // cell_px), max(1, h // cell_px)
    si = cv2.resize(gi, (cw, ch), interpolation=cv2.INTER_AREA).astype(np.float32)
    sb = cv2.resize(gb, (cw, ch), interpolation=cv2.INTER_AREA).astype(np.float32)
    # ratio coded in uint8 (gain 0..2.55 in steps of 0.01): medianBlur takes large windows only on uint8
    coded: np.ndarray = np.clip(100.0 * (si + 4.0) / (sb + 4.0), 0, 255).astype(np.uint8)
    if median_cells > 1:
        coded = cv2.medianBlur(coded, odd(median_cells))
    return cv2.resize(coded.astype(np.float32) * 0.01, (w, h), interpolation=cv2.INTER_LINEAR)


def compensated_difference(image: np.ndarray, background: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """(H, W) uint8: the largest per-channel |image - gain * background| of two (H, W, 3) uint8 images."""
    scaled = cv2.multiply(background, cv2.merge([gain] * background.shape[2]) if background.ndim == 3 else gain,
                          dtype=cv2.CV_8U)
    return colour_difference(image, scaled)


def hysteresis_mask(diff: np.ndarray, high: float, low: float) -> np.ndarray:
    """(H, W) uint8 mask (255 = foreground): pixels above `high`, plus pixels above `low` connected to them."""
    strong = diff > high
    if low >= high:
        return strong.astype(np.uint8) * 255
    weak = (diff > low).astype(np.uint8)
    n, labels = cv2.connectedComponents(weak, connectivity=8)
    keep = np.zeros(n, dtype=bool)
    keep[np.unique(labels[strong])] = True
    keep[0] = False
    return keep[labels].astype(np.uint8) * 255


def clean_mask(mask: np.ndarray, open_px: int, close_px: int) -> np.ndarray:
    """Opening (drops specks smaller than open_px) then closing (joins gaps narrower than close_px)."""
    out = mask
    if open_px > 1:
        out = cv2.morphologyEx(out, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (open_px,) * 2))
    if close_px > 1:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close_px,) * 2)
        out = cv2.morphologyEx(out, cv2.MORPH_CLOSE, k)
    return out


# ----------------------------------------------------------------------------------------------------------
# Blobs -> detections


@dataclass(frozen=True)
class _Part:
    """One person candidate: its full-resolution pixels and where it came from."""

    pts: np.ndarray  # (n, 2) u, v
    certain: float  # share of certain-foreground pixels
    down: np.ndarray  # (2,) image direction towards the feet


def _quantile_pair(x: np.ndarray, q: float) -> tuple[float, float]:
    """The q and 1 - q quantiles (nearest rank) of a 1-D array; partition is much cheaper than a sort."""
    n = len(x)
    lo_i, hi_i = int(q * (n - 1)), int(round((1.0 - q) * (n - 1)))
    part = np.partition(x, (lo_i, hi_i))
    return float(part[lo_i]), float(part[hi_i])


def _measure(parts: list[_Part], extreme_fraction: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Foot point, head point (each (N, 2)) and width across the vertical (N,), pixels, of each part."""
    feet, heads, widths = [], [], []
    for part in parts:
        c = part.pts.mean(axis=0)
        rel = part.pts - c
        along = rel @ part.down
        across = rel[:, 0] * -part.down[1] + rel[:, 1] * part.down[0]
        lo, hi = _quantile_pair(along, extreme_fraction)
        feet.append(part.pts[along >= hi].mean(axis=0))
        heads.append(part.pts[along <= lo].mean(axis=0))
        a_lo, a_hi = _quantile_pair(across, 0.02)
        widths.append(a_hi - a_lo)
    return np.array(feet).reshape(-1, 2), np.array(heads).reshape(-1, 2), np.array(widths)


def _split_across(part: _Part, k: int, certain: np.ndarray) -> list[_Part]:
    """Split a blob of k people standing side by side: 1-D k-means of its pixels across the vertical."""
    across = part.pts @ np.array([-part.down[1], part.down[0]])
    centres = np.quantile(across, (np.arange(k) + 0.5) / k)
    assign = np.zeros(len(across), dtype=np.int64)
    for _ in range(10):
        # 1-D: the nearest centre is found from the sorted midpoints between centres
        order = np.argsort(centres)
        centres = centres[order]
        assign = np.searchsorted(0.5 * (centres[1:] + centres[:-1]), across)
        counts = np.bincount(assign, minlength=k)
        sums = np.bincount(assign, weights=across, minlength=k)
        new = np.where(counts > 0, sums / np.maximum(counts, 1), centres)
        if np.allclose(new, centres, atol=0.25):
            break
        centres = new
    out = []
    for j in range(k):
        sel = assign == j
        if np.count_nonzero(sel) >= 3:
            out.append(_Part(part.pts[sel], float(certain[sel].mean()), part.down))
    return out


def blobs_to_detections(
    mask: np.ndarray,
    mapping: GroundMapping,
    size: PersonSizeLimits,
    *,
    scale: float = 1.0,
    min_blob_px: int = 60,
    anchor: Anchor = "foot",
    extreme_fraction: float = 0.05,
    split_width_m: float = 0.8,
    person_width_m: float = 0.5,
    max_group: int = 4,
    strength: np.ndarray | None = None,
) -> Detections:
    """Connected components of a (h, w) foreground mask -> person detections.

    mask: uint8, non-zero = foreground, computed on the image resized by `scale` (pixel coordinates are
      mapped back to the full-resolution image before the ground mapping).
    split_width_m, person_width_m: a blob wider than split_width_m (across the image vertical, metres) is
      taken as round(width / person_width_m) people side by side and split across the vertical; blobs
      that would be more than max_group people, or larger than max_group people's area, are no persons.
    strength: optional (h, w) bool, "certain" foreground; the confidence of a detection is the share of
      its pixels that are certain (without it, 1).
    """
    n, labels, stats, cents = cv2.connectedComponentsWithStats((mask > 0).astype(np.uint8), connectivity=8)
    inv = 1.0 / scale
    min_px_scaled = max(1, int(round(min_blob_px * scale * scale)))
    cand_arr = np.nonzero(stats[1:, cv2.CC_STAT_AREA] >= min_px_scaled)[0] + 1
    if len(cand_arr):
        # full-resolution coordinates of a pixel centre: (p + 0.5) / scale - 0.5
        blob_area = stats[cand_arr, cv2.CC_STAT_AREA] * inv * inv
        blob_area_m2 = blob_area * mapping.pixel_area_m2((cents[cand_arr] + 0.5) * inv - 0.5)
        # cheap early rejection of blobs too big for a group (trams, lighting changes): NaN passes
        cand_arr = cand_arr[~(blob_area_m2 > max_group * size.max_area_m2)]
    cand = [int(i) for i in cand_arr]
    if not cand:
        return Detections.empty(mapping.frame)
    down = mapping.down_direction((cents[cand] + 0.5) * inv - 0.5)
    parts: list[_Part] = []
    certain_of: list[np.ndarray] = []
    for j, i in enumerate(cand):
        x, y, w, h = (int(v) for v in stats[i, :4])
        sub = labels[y:y + h, x:x + w] == i
        ys, xs = np.nonzero(sub)
        pts = (np.c_[xs + x, ys + y] + 0.5) * inv - 0.5
        cert = strength[y:y + h, x:x + w][sub] if strength is not None else np.ones(len(pts), dtype=bool)
        parts.append(_Part(pts, float(cert.mean()), down[j]))
        certain_of.append(cert)
    # one pixel at the processing scale is `inv` full-resolution pixels wide: extents count pixel centres
    feet, heads, widths = _measure(parts, extreme_fraction)
    _, width_m = mapping.person_size(feet, heads, widths + inv)
    if np.any(width_m > split_width_m):
        split: list[_Part] = []
        for part, cert, wm in zip(parts, certain_of, width_m, strict=True):
            if not (np.isfinite(wm) and wm > split_width_m):
                split.append(part)
                continue
            k = max(2, int(round(wm / person_width_m)))
            if k <= max_group:
                split.extend(_split_across(part, k, cert))
        parts = split
        feet, heads, widths = _measure(parts, extreme_fraction)
    if not parts:
        return Detections.empty(mapping.frame)
    centroids = np.array([p.pts.mean(axis=0) for p in parts])
    height_m, width_m = mapping.person_size(feet, heads, widths + inv)
    area_m2 = np.array([len(p.pts) for p in parts]) * inv * inv * mapping.pixel_area_m2(centroids)
    if anchor == "foot":
        anchor_px = feet
    elif anchor == "head":
        anchor_px = heads
    else:
        anchor_px = centroids
    positions = mapping.to_position(anchor_px)
    keep = size.accepts(height_m, width_m, area_m2) & np.all(np.isfinite(positions), axis=1)
    lo = np.array([p.pts.min(axis=0) for p in parts]) - 0.5 * inv
    hi = np.array([p.pts.max(axis=0) for p in parts]) + 0.5 * inv
    boxes = np.c_[lo, hi - lo]
    confidence = np.clip(np.array([p.certain for p in parts]), 1e-3, 1.0)
    return Detections(
        positions=positions[keep],
        confidence=confidence[keep],
        frame=mapping.frame,
        boxes_px=boxes[keep],
        anchors_px=anchor_px[keep],
        height_m=height_m[keep],
        width_m=width_m[keep],
    )


class BackgroundDetector:
    """Background subtraction -> blobs -> persons, for one static colour camera.

    `detect(image)` takes (H, W, 3) BGR uint8 frames in order (MOG2/KNN learn from each one) and returns
    `Detections` in `mapping.frame`.
    background: the empty scene, (H, W, 3) BGR uint8, for method "image".
    roi: optional (H, W) mask, non-zero where people can be (leaves out e.g. a road with trams, a
      balcony, a screen); foreground outside it is ignored.
    """

    def __init__(
        self,
        config: BackgroundDetectorConfig,
        mapping: GroundMapping,
        background: np.ndarray | None = None,
        roi: np.ndarray | None = None,
    ) -> None:
        self.config = config
        self.mapping = mapping
        self._model: cv2.BackgroundSubtractor | None = None
        self._background: np.ndarray | None = None
        self._roi: np.ndarray | None = None
        if roi is not None:
            r = (np.asarray(roi) != 0).astype(np.uint8) * 255
            if r.ndim != 2:
                raise ConfigError(f"background detector: roi must be an (H, W) mask, got shape {r.shape}")
            self._roi = self._resize(r) if config.scale == 1.0 else cv2.resize(
                r, None, fx=config.scale, fy=config.scale, interpolation=cv2.INTER_NEAREST)
        if config.method == "image":
            if background is None:
                raise ConfigError("background detector: method 'image' needs a background image")
            self._background = self._prepare(np.asarray(background))
        elif config.method == "mog2":
            self._model = cv2.createBackgroundSubtractorMOG2(
                history=config.history, varThreshold=config.var_threshold, detectShadows=config.detect_shadows)
        else:
            self._model = cv2.createBackgroundSubtractorKNN(
                history=config.history, dist2Threshold=config.var_threshold, detectShadows=config.detect_shadows)

    def _resize(self, image: np.ndarray) -> np.ndarray:
        if self.config.scale == 1.0:
            return image
        return cv2.resize(image, None, fx=self.config.scale, fy=self.config.scale, interpolation=cv2.INTER_AREA)

    def _prepare(self, image: np.ndarray) -> np.ndarray:
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ConfigError(f"background detector: expected an (H, W, 3) uint8 BGR image, got "
                              f"{image.shape} {image.dtype}")
        small = self._resize(image)
        b = odd(max(1, int(round(self.config.blur_px * self.config.scale))))
        return cv2.GaussianBlur(small, (b, b), 0) if b > 1 else small

    def foreground(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mask, certain) at the processing scale: uint8 foreground mask after clean-up, and bool
        "certain" pixels (above the high threshold, or MOG2/KNN foreground rather than shadow)."""
        c = self.config
        if self._background is not None:
            small = self._prepare(image)
            if small.shape != self._background.shape:
                raise ConfigError(f"background detector: frame {image.shape} does not match the background "
                                  f"image {self._background.shape} (after scaling)")
            if c.illumination_cell_px > 0:
                cell = max(1, int(round(c.illumination_cell_px * c.scale)))
                gain = illumination_gain(small, self._background, cell, c.illumination_median_cells)
                diff = compensated_difference(small, self._background, gain)
            else:
                diff = colour_difference(small, self._background)
            raw = hysteresis_mask(diff, c.threshold, c.low_threshold)
            certain = diff > c.threshold
        else:
            assert self._model is not None
            small = self._resize(image)
            fg = self._model.apply(small, learningRate=c.learning_rate)
            raw = np.where(fg > 200, 255, 0).astype(np.uint8)  # 127 is a shadow
            certain = raw > 0
        s = c.scale
        mask = clean_mask(raw, odd(int(round(c.open_px * s))) if c.open_px else 0,
                          odd(int(round(c.close_px * s))) if c.close_px else 0)
        if self._roi is not None:
            if self._roi.shape != mask.shape:
                raise ConfigError(f"background detector: roi {self._roi.shape} does not match the frame "
                                  f"{mask.shape} (after scaling)")
            mask = cv2.bitwise_and(mask, self._roi)
        return mask, certain

    @property
    def frame(self) -> PositionFrame:
        """The frame of its positions: the mapping's."""
        return self.mapping.frame

    def detect_frame(self, frame: Frame) -> Detections:
        """`detect` of the frame's colour image (the `Detector` protocol)."""
        return self.detect(frame.image)

    def detect(self, image: np.ndarray) -> Detections:
        """The people of one (H, W, 3) BGR uint8 frame, in `mapping.frame`."""
        mask, certain = self.foreground(image)
        c = self.config
        return blobs_to_detections(mask, self.mapping, c.size, scale=c.scale, min_blob_px=c.min_blob_px,
                                   anchor=c.anchor, extreme_fraction=c.extreme_fraction,
                                   split_width_m=c.split_width_m, person_width_m=c.person_width_m,
                                   max_group=c.max_group, strength=certain)


# ----------------------------------------------------------------------------------------------------------
# The blob-area limit through a homography


@dataclass(frozen=True)
class WithoutAreaLimit:
    """`inner` with the blob's ground area left unmeasured (NaN), so no area limit applies.

    Through a homography, the area of a person's image flattened onto the ground is a person's size only
    for a camera looking down steeply. A low camera that sees the horizon flattens the upper body's
    pixels, which lie near the horizon, onto tens of square metres: the limit would reject everyone.
    Width across the vertical at the foot (and height, where measured) still apply.
    """

    inner: GroundMapping

    @property
    def frame(self) -> PositionFrame:
        return self.inner.frame

    def to_position(self, pixels: np.ndarray) -> np.ndarray:
        return self.inner.to_position(pixels)

    def down_direction(self, pixels: np.ndarray) -> np.ndarray:
        return self.inner.down_direction(pixels)

    def person_size(self, foot: np.ndarray, head: np.ndarray, width_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.inner.person_size(foot, head, width_px)

    def pixel_area_m2(self, pixels: np.ndarray) -> np.ndarray:
        return np.full(len(np.asarray(pixels).reshape(-1, 2)), np.nan)


def horizon_in_view(h_uv: np.ndarray, width: int, height: int) -> bool:
    """Whether the horizon of a (u, v, 1) -> ground homography crosses the image (or lies above it by less
    than a tenth of its height): W changes sign between the bottom centre (ground) and some point of the
    widened image top."""
    w_of = lambda u, v: float(h_uv[2] @ np.array([u, v, 1.0]))  # noqa: E731
    ground = w_of((width - 1) / 2.0, height - 1.0)
    top = -0.1 * height
    return any(np.sign(w_of(u, v)) != np.sign(ground) or abs(w_of(u, v)) < 1e-12
               for u in (0.0, (width - 1) / 2.0, width - 1.0) for v in (top, 0.0))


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


# ----------------------------------------------------------------------------------------------------------
# Settings in the agent's config, and the factory


@dataclass(frozen=True)
class BackgroundSettings(DetectorSettings):
    """`source.detector` with `kind: background`: colour background subtraction, blobs, size filter in
    metres (what is not here keeps `BackgroundDetectorConfig`'s defaults).

    method: "mog2"/"knn" learned over the frames, or "image" (difference to the empty scene `background`;
    simulated_images renders its own). background, roi: image files (relative to the config file): the
    empty scene, and a mask of where people can be. area_limit: the blob-area limit through a homography:
    "auto" leaves it out when the camera sees the horizon (low cameras flatten a person's upper body onto
    tens of square metres), "on", "off".
    """

    kind: Literal["background"] = "background"
    method: Literal["mog2", "knn", "image"] = "mog2"
    background: str | None = None
    roi: str | None = None
    scale: float = bounded(1.0, 0.05, 1.0)  # masks computed at this image scale
    threshold: float = bounded(50.0, 0.0, 255.0)  # "image": grey-level difference that is foreground
    low_threshold: float = bounded(40.0, 0.0, 255.0)  # "image": hysteresis low threshold
    history: int = bounded(500, 1, 1_000_000)  # mog2/knn: frames of history
    var_threshold: float = bounded(16.0, 0.01, 1.0e6)  # mog2 varThreshold / knn dist2Threshold
    min_blob_px: int = bounded(60, 0, 10_000_000)  # smaller blobs are dropped before measuring
    area_limit: Literal["auto", "on", "off"] = "auto"

    path_fields: ClassVar[tuple[str, ...]] = ("background", "roi")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.low_threshold > self.threshold:
            raise ValueError(f"field 'low_threshold': expected <= threshold ({self.threshold}), got "
                             f"{self.low_threshold}")

    def check_source(self, *, renders_background: bool) -> None:
        if self.method == "image" and not self.background and not renders_background:
            raise ValueError("field 'detector.background': method 'image' needs an image of the empty scene")


def _read_image(path: str, what: str, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    image = cv2.imread(path, flags)
    if image is None:
        raise ConfigError(f"source.detector.{what}: {path!r} is not a readable image")
    return image


def build(settings: BackgroundSettings, ctx: DetectorContext) -> BackgroundDetector:
    """The background detector `settings` describe, on the context's ground mapping (with the area limit
    `settings.area_limit` says for a homography), placing the context's anchor point; the empty scene is
    the context's (simulated sources) or else the `background` image file."""
    if ctx.mapping is None:
        raise ConfigError("source: the background detector needs a homography, or intrinsics and "
                          "camera_height_m, to place people")
    mapping = ctx.mapping
    if isinstance(mapping, HomographyMapping):
        mapping = area_limited(mapping, settings.area_limit, ctx.first_frame())
    bg = ctx.background_image
    if settings.method == "image" and bg is None:
        if settings.background is None:
            raise ConfigError("source.detector.background: method 'image' needs the empty scene's image")
        bg = _read_image(settings.background, "background")
    roi = _read_image(settings.roi, "roi", cv2.IMREAD_GRAYSCALE) if settings.roi else None
    cfg = BackgroundDetectorConfig(method=settings.method, scale=settings.scale, threshold=settings.threshold,
                                   low_threshold=settings.low_threshold, history=settings.history,
                                   var_threshold=settings.var_threshold, min_blob_px=settings.min_blob_px,
                                   anchor=ctx.anchor, size=settings.size_limits())
    return BackgroundDetector(cfg, mapping, background=bg if settings.method == "image" else None, roi=roi)
