"""Other features than the wire's for the pose evaluation: what `coop pose-eval --features` extracts.

The wire's `Features` message carries ORB (binary descriptors, (N, 32) uint8). To measure whether another
feature type gives better poses before the message changes, the estimators also take `FloatFeatures`: the
same fields with float descriptors (N, D) float32 (SIFT: D = 128), matched by L2 distance with the same ratio
test (`ego.pose.base.match_descriptors` picks the norm by the descriptors' dtype).

Kinds (`FEATURE_KINDS`): "orb" (the agents' extraction, `DEFAULT_N_FEATURES` keypoints), "orb500", "orb1000"
and "orb3000" (the same with that many), "sift" (OpenCV's SIFT, `DEFAULT_N_FEATURES` keypoints).

SIFT keypoints get a pyramid "octave" in the wire's sense, the level whose `scale_factor ** level` is the
keypoint's scale relative to the full-resolution image: level = round(3 log2(size / SIFT_BASE_SIZE)),
at least 0, with scale_factor 2^(1/3) (SIFT's 3 layers per octave), so the estimators' keypoint noise model
`pixel_sigma * scale_factor ** level` reads the same for both kinds. Keypoints of SIFT's up-sampled first
octave (finer than full resolution) get level 0, the full resolution's noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from shared.errors import MessageError
from shared.features import DEFAULT_N_FEATURES, extract_features, sample_depth
from shared.wire import Features, Intrinsics
from shared.wire.features import DESCRIPTOR_BYTES

FEATURE_KINDS = ("orb", "orb500", "orb1000", "orb3000", "sift")
# the kinds with fewer keypoints than the agents send: what the estimate's speed costs in accuracy
FEWER_ORB = {"orb500": 500, "orb1000": 1000}

# Diameter (pixels) OpenCV gives a SIFT keypoint of octave 0, layer 0: 2 x its base sigma of 1.6.
SIFT_BASE_SIZE = 3.2
SIFT_SCALE_FACTOR = 2.0 ** (1.0 / 3.0)


@dataclass(frozen=True)
class FloatFeatures:
    """Features with float descriptors (SIFT): the fields, frames and units of `shared.wire.Features` (see it),
    except descriptors (N, D) float32, finite."""

    keypoints: np.ndarray
    octaves: np.ndarray
    descriptors: np.ndarray
    depth: np.ndarray | None
    intrinsics: Intrinsics
    image_size: tuple[int, int]
    scale_factor: float = SIFT_SCALE_FACTOR
    sender: str = ""
    seq: int = 0
    stamp: float = 0.0

    def __post_init__(self) -> None:
        d = self.descriptors
        if not isinstance(d, np.ndarray) or d.dtype != np.float32 or d.ndim != 2:
            raise MessageError("bad_type", "descriptors must be a (N, D) float32 array")
        if d.shape[0] != self.keypoints.shape[0]:
            raise MessageError("bad_shape", f"descriptors must have {self.keypoints.shape[0]} rows, got {d.shape[0]}")
        if not np.all(np.isfinite(d)):
            raise MessageError("non_finite", "descriptors contain NaN or infinity")
        # every other field as the wire message checks it
        Features(self.keypoints, self.octaves, np.zeros((len(d), DESCRIPTOR_BYTES), np.uint8), self.depth,
                 self.intrinsics, self.image_size, self.scale_factor, self.sender, self.seq, self.stamp)  # fmt: skip

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    @property
    def has_depth(self) -> bool:
        return self.depth is not None and bool(np.any(self.depth > 0))


def sift_level(size: np.ndarray) -> np.ndarray:
    """The pyramid level (N,) uint8 of SIFT keypoints of diameter `size` (N,) pixels (module docstring)."""
    lvl = np.rint(3.0 * np.log2(np.maximum(size, 1e-6) / SIFT_BASE_SIZE))
    return np.clip(lvl, 0, 31).astype(np.uint8)


def extract_sift(
    image: np.ndarray, intrinsics: Intrinsics, depth_m: np.ndarray | None = None, n_features: int = DEFAULT_N_FEATURES
) -> FloatFeatures:
    """SIFT keypoints and descriptors of `image` ((H, W) uint8 grey or (H, W, 3) BGR, raw), with depth at the
    keypoints (`shared.features.sample_depth`) when `depth_m` ((H, W) metres, registered) is given."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise MessageError("bad_image", "image must be a uint8 array of shape (H, W) or (H, W, 3)")
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    h, w = grey.shape
    if depth_m is not None and depth_m.shape != (h, w):
        raise MessageError("bad_shape", f"depth image is {depth_m.shape[1::-1]}, colour image is {(w, h)}")
    kps, desc = cv2.SIFT.create(nfeatures=n_features).detectAndCompute(grey, None)
    n = len(kps)
    keypoints = np.array([k.pt for k in kps], np.float32).reshape(n, 2)
    levels = sift_level(np.array([k.size for k in kps], np.float64).reshape(n))
    descriptors = np.zeros((0, 128), np.float32) if desc is None else np.ascontiguousarray(desc, np.float32)
    depth = None if depth_m is None else sample_depth(depth_m, keypoints)
    return FloatFeatures(keypoints, levels, descriptors, depth, intrinsics, (int(w), int(h)))


def extract_kind(
    kind: str, image: np.ndarray, intrinsics: Intrinsics, depth_m: np.ndarray | None = None,
    n_features: int = DEFAULT_N_FEATURES,
) -> Features | FloatFeatures:  # fmt: skip
    """Features of `kind` (FEATURE_KINDS) of one image; n_features is the count of "orb" and "sift" ("orb3000"
    takes 3000 or n_features, whichever is more; "orb500" and "orb1000" exactly that many). ValueError for an
    unknown kind."""
    if kind == "orb":
        return extract_features(image, intrinsics, depth_m, n_features=n_features)
    if kind == "orb3000":
        return extract_features(image, intrinsics, depth_m, n_features=max(3000, n_features))
    if kind in FEWER_ORB:
        return extract_features(image, intrinsics, depth_m, n_features=FEWER_ORB[kind])
    if kind == "sift":
        return extract_sift(image, intrinsics, depth_m, n_features)
    raise ValueError(f"feature kind must be one of {FEATURE_KINDS}, got {kind!r}")
