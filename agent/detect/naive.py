"""The plain baseline the detectors are measured against: the data set README's pipeline (a thresholded
difference to the background, or OpenCV's default MOG2, then a 5x5 opening, a 9x9 closing and blob
centroids through the homography), with no person model at all."""

from __future__ import annotations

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
