"""The plain baseline the detectors are measured against: the data set README's pipeline (a thresholded
difference to the background, or OpenCV's default MOG2, then a 5x5 opening, a 9x9 closing and blob
centroids through the homography), with no person model at all; and `PlainPipeline`, plain background
subtraction with nearest-blob identities as a whole front-end on real footage, the floor the product's
detector and tracker are scored against."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from agent.ground_mapping import apply_homography


def _blob_centroids(mask: np.ndarray, h_uv: np.ndarray, row_range: tuple[float, float] | None) -> np.ndarray:
    """Open 5x5, close 9x9, blobs of 150-4000 px at 720x576 (scaled to the mask's size), centroid row within
    row_range if given; their centroids through the homography: (M, 2) ground positions."""
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
    n, _, stats, cents = cv2.connectedComponentsWithStats(mask)
    area_scale = mask.shape[0] * mask.shape[1] / (720.0 * 576.0)
    area = stats[1:, cv2.CC_STAT_AREA]
    keep = (area >= 150 * area_scale) & (area <= 4000 * area_scale)
    if row_range is not None:
        keep &= (cents[1:, 1] >= row_range[0]) & (cents[1:, 1] <= row_range[1])
    return apply_homography(h_uv, cents[1:][keep])


def naive_centroids(image: np.ndarray, background_blurred: np.ndarray, h_uv: np.ndarray,
                    row_range: tuple[float, float] | None = None) -> np.ndarray:
    """The README baseline: |blur(image) - blur(bg)| > 50, open 5x5, close 9x9, blob centroids (150-4000 px
    at 720x576, centroid row within row_range if given) through the homography. Returns (M, 2) ground
    positions."""
    diff = cv2.absdiff(cv2.GaussianBlur(image, (5, 5), 0), background_blurred).max(axis=2)
    return _blob_centroids((diff > 50).astype(np.uint8), h_uv, row_range)


def naive_mog2(subtractor: cv2.BackgroundSubtractor, image: np.ndarray, h_uv: np.ndarray) -> np.ndarray:
    """MOG2 with OpenCV's defaults, the same clean-up and blob centroids as `naive_centroids`."""
    return _blob_centroids((subtractor.apply(image) > 200).astype(np.uint8), h_uv, None)


# ----------------------------------------------------------------------------------------------------------
# The plain pipeline of real footage: MOG2 blobs, bottom-centre through the homography, nearest-blob ids


@dataclass(frozen=True)
class PlainSettings:
    """The plain pipeline's constants (those of the PETS 2009 data set README's baseline)."""

    history: int = 300  # MOG2 frames
    var_threshold: float = 25.0  # MOG2 squared Mahalanobis distance
    open_px: int = 3  # square opening, then
    close_px: int = 7  # square closing
    min_area_px: int = 250
    min_height_px: int = 25
    min_height_to_width: float = 0.9  # a blob must be taller than this times its width
    carry_m: float = 0.8  # an id is carried to the nearest blob of the previous frame within this


class PlainPipeline:
    """Plain background subtraction as a whole front-end, frame by frame: OpenCV MOG2 (history 300,
    varThreshold 25, shadows detected and dropped: foreground is mask == 255), a 3x3 opening then a 7x7
    closing, connected components with area >= 250 px, bounding-box height >= 25 px and height > 0.9 x width,
    each blob's bottom-centre pixel (x + w/2, y + h) through the (u, v, 1) -> ground homography `h_uv`.
    Identities: each blob takes the id of the nearest blob of the previous frame if it lies within 0.8 m on
    the ground (nearest over all of them, so two blobs may take the same id), else a new id.

    It knows no person model and no motion: it is the floor the product's front-end must beat. On the
    PETS 2009 S2.L1 development frames (400) this gives MOTA 0.609, IDF1 0.407, precision 0.893, recall 0.719,
    ground error median 0.226 / p90 0.522 m with this project's OpenCV (5.1, one thread or the default
    number alike); the data set's README gives 0.617 / 0.416 / 0.891 / 0.735 / 0.236 / 0.604 m
    for the same steps, a difference put down to OpenCV versions (MOG2's output differs between them)."""

    def __init__(self, h_uv: np.ndarray, settings: PlainSettings = PlainSettings()) -> None:
        self.h_uv = np.asarray(h_uv, dtype=np.float64)
        self.settings = settings
        self.subtractor = cv2.createBackgroundSubtractorMOG2(history=settings.history,
                                                             varThreshold=settings.var_threshold,
                                                             detectShadows=True)
        self.open_kernel = np.ones((settings.open_px, settings.open_px), np.uint8)
        self.close_kernel = np.ones((settings.close_px, settings.close_px), np.uint8)
        self.prev_ids = np.zeros(0, dtype=np.int64)
        self.prev_xy = np.zeros((0, 2))
        self.next_id = 1

    def blobs(self, image: np.ndarray) -> np.ndarray:
        """The frame's blobs (updating the background model): (M, 2) ground positions of their bottom-centre
        pixels, in the homography's plane units (metres)."""
        s = self.settings
        mask = (self.subtractor.apply(image) == 255).astype(np.uint8)  # 127 is MOG2's shadow
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self.open_kernel)
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, self.close_kernel)
        _, _, stats, _ = cv2.connectedComponentsWithStats(mask)
        x, y, w, h, area = (stats[1:, i].astype(np.float64) for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP,
                                                                     cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT,
                                                                     cv2.CC_STAT_AREA))
        keep = (area >= s.min_area_px) & (h >= s.min_height_px) & (h > s.min_height_to_width * w)
        xy = apply_homography(self.h_uv, np.stack([x + w / 2.0, y + h], axis=1)[keep])
        return xy[np.all(np.isfinite(xy), axis=1)]

    def step(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One BGR frame (H, W, 3) uint8 -> (ids (M,) int64, xy (M, 2) ground metres) of its blobs."""
        xy = self.blobs(image)
        ids = np.zeros(len(xy), dtype=np.int64)
        for i, p in enumerate(xy):
            if len(self.prev_xy):
                d = np.linalg.norm(self.prev_xy - p, axis=1)
                j = int(np.argmin(d))
                if d[j] <= self.settings.carry_m:
                    ids[i] = self.prev_ids[j]
                    continue
            ids[i] = self.next_id
            self.next_id += 1
        self.prev_ids, self.prev_xy = ids, xy
        return ids, xy
