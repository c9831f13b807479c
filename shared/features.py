"""ORB features of one camera image: extraction (OpenCV) and depth at the keypoints.

The result is the `Features` wire message (`shared.wire.features`, which defines its fields, frames, units
and binary format); an agent serves it on its `features` queryable.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from shared.errors import MessageError
from shared.wire.features import DESCRIPTOR_BYTES, MAX_DEPTH_M, Features, Intrinsics

# ORB keypoints an agent extracts for the pose registry unless its config says otherwise (`source.orb_features`)
DEFAULT_N_FEATURES = 1500
# ORB's other settings (`extract_features`' defaults): FAST threshold, pyramid scale and levels
FAST_THRESHOLD = 10
SCALE_FACTOR = 1.2
N_LEVELS = 8


def sample_depth(depth_m: np.ndarray, keypoints: np.ndarray, max_relative_spread: float = 0.05) -> np.ndarray:
    """Z-depth at each keypoint from a registered depth image; 0 where it cannot be trusted.

    depth_m: (H, W) metres, 0 or non-finite = no measurement, registered to the raw RGB image.
    keypoints: (N, 2) pixels. Returns (N,) float32 metres.

    Corners, where ORB puts its keypoints, often sit on occlusion boundaries where the depth pixel may
    belong to either surface. So a keypoint gets a depth only if its whole 3x3 neighbourhood is measured
    and varies by at most `max_relative_spread` of its median (far above sensor noise of ~1 %, far below
    the jumps of an occluding edge); the median of that neighbourhood is used.
    """
    h, w = depth_m.shape
    n = keypoints.shape[0]
    out = np.zeros(n, np.float32)
    if n == 0:
        return out
    xi = np.rint(keypoints[:, 0]).astype(np.int64)
    yi = np.rint(keypoints[:, 1]).astype(np.int64)
    inside = (xi >= 1) & (xi < w - 1) & (yi >= 1) & (yi < h - 1)
    idx = np.nonzero(inside)[0]
    if idx.size == 0:
        return out
    offsets = np.array([(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
    # only the keypoints' neighbourhoods are read and cleaned, not the whole image (2 ms at 640x480)
    win = np.asarray(depth_m[yi[idx, None] + offsets[None, :, 0], xi[idx, None] + offsets[None, :, 1]], np.float64)
    win[~np.isfinite(win)] = 0.0  # (n, 9)
    med = np.partition(win, 4, axis=1)[:, 4]  # the median of 9 values, as np.median gives it, in a third of the time
    ok = np.all(win > 0, axis=1) & (win.max(axis=1) - win.min(axis=1) <= max_relative_spread * med)
    ok &= med <= MAX_DEPTH_M
    out[idx[ok]] = med[ok].astype(np.float32)
    return out


def smallest_image_px(scale_factor: float, n_levels: int) -> int:
    """The shortest image side (pixels) whose ORB pyramid of `n_levels` levels, each `scale_factor` smaller,
    keeps at least one pixel on its last level (8 levels of 1.2: 4 px)."""
    return max(1, math.ceil(scale_factor ** (n_levels - 1) - 1e-9))


def orb_detector(
    n_features: int = DEFAULT_N_FEATURES, fast_threshold: int = FAST_THRESHOLD, scale_factor: float = SCALE_FACTOR,
    n_levels: int = N_LEVELS,
) -> cv2.ORB:
    """OpenCV's ORB with these settings (what `extract_features` runs, and `coop bench-pose --floor` times)."""
    return cv2.ORB.create(
        nfeatures=n_features, scaleFactor=scale_factor, nlevels=n_levels, fastThreshold=fast_threshold
    )


def extract_features(
    image: np.ndarray,
    intrinsics: Intrinsics,
    depth_m: np.ndarray | None = None,
    *,
    n_features: int = DEFAULT_N_FEATURES,
    fast_threshold: int = FAST_THRESHOLD,
    scale_factor: float = SCALE_FACTOR,
    n_levels: int = N_LEVELS,
    sender: str = "",
    seq: int = 0,
    stamp: float = 0.0,
) -> Features:
    """ORB keypoints and descriptors of `image`, with depth at the keypoints when `depth_m` is given.

    image: (H, W) uint8 grey or (H, W, 3) uint8 BGR, raw (not undistorted).
    depth_m: (H, W) z-depth in metres registered to `image`, 0 = no measurement.
    n_features caps the count (ORB keeps the strongest); fast_threshold is low (10 rather than OpenCV's 20)
    so that weakly textured scenes still get features, while the cap keeps the best ones elsewhere.
    """
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise MessageError("bad_image", "image must be a uint8 array of shape (H, W) or (H, W, 3)")
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    h, w = grey.shape
    least = smallest_image_px(scale_factor, n_levels)
    if min(h, w) < least:  # else ORB's pyramid shrinks a side to 0 pixels: a cv2.error from resize
        raise MessageError("bad_image", f"image is {w}x{h} pixels: ORB's {n_levels}-level pyramid (scale "
                                        f"{scale_factor:g}) needs at least {least} on each side")
    if depth_m is not None and depth_m.shape != (h, w):
        raise MessageError("bad_shape", f"depth image is {depth_m.shape[1::-1]}, colour image is {(w, h)}")
    kps, desc = orb_detector(n_features, fast_threshold, scale_factor, n_levels).detectAndCompute(grey, None)
    n = len(kps)
    keypoints = np.asarray(cv2.KeyPoint.convert(kps), np.float32).reshape(n, 2)  # 40x the list's speed, same figures
    octaves = np.array([k.octave for k in kps], np.uint8).reshape(n)
    descriptors = np.zeros((0, DESCRIPTOR_BYTES), np.uint8) if desc is None else np.ascontiguousarray(desc)
    depth = None if depth_m is None else sample_depth(depth_m, keypoints)
    return Features(
        keypoints=keypoints,
        octaves=octaves,
        descriptors=descriptors,
        depth=depth,
        intrinsics=intrinsics,
        image_size=(int(w), int(h)),
        scale_factor=float(scale_factor),
        sender=sender,
        seq=seq,
        stamp=stamp,
    )
