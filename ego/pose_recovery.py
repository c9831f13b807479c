"""Recovering the poses the registry lacks from the cameras' shared ORB features.

`recover_pose` estimates camera C relative to the ego directly; if that is refused (no overlap, too few
inliers, ...) it tries each camera B whose pose is already known and that sees C, and chains the two.
An estimate is accepted only if it passes the configured quality bounds and is not "too good" (`suspect`:
another camera's features relabelled): a confident wrong pose is the worst outcome, so a refusal is always
preferred to a doubtful answer.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ego.config import PoseRecoveryConfig
from ego.pose.base import PoseResult
from ego.pose.estimate import estimate_pose
from ego.pose_registry import PoseEntry, PoseRegistry, compose, same_place
from shared.wire import Features

# Real views of a scene never match to a thousandth of a pixel (keypoint noise alone is ~0.1-1 px).
SUSPECT_RESIDUAL_PX = 1e-3


@dataclass(frozen=True)
class Outcome:
    camera: str
    accepted: bool
    reason: str  # "ok", a refusal reason of the estimator, or a quality bound that failed
    entry: PoseEntry | None = None
    result: PoseResult | None = None


def check_quality(result: PoseResult, cfg: PoseRecoveryConfig) -> str:
    """'ok' if `result` passes the bounds, else the name of the first failed check."""
    if not result.ok or result.R is None or result.t is None:
        return result.reason or "refused"
    if cfg.require_metric and not result.scale_known:
        return "scale_unknown"
    if result.inliers < cfg.min_inliers:
        return "too_few_inliers"
    if not np.isfinite(result.rotation_sigma_deg) or result.rotation_sigma_deg > cfg.max_rotation_sigma_deg:
        return "rotation_too_uncertain"
    if cfg.require_metric and (
        not np.isfinite(result.translation_sigma_m) or result.translation_sigma_m > cfg.max_translation_sigma_m
    ):
        return "translation_too_uncertain"
    return "ok"


def suspect(a: Features, b: Features, result: PoseResult | None = None) -> str:
    """'' if the pair looks like two cameras, else why it is "too good": the same features (keypoints and
    descriptors), a zero residual (below SUSPECT_RESIDUAL_PX) or a pose at the same place (identity, zero
    translation). A confident estimate from relabelled features would otherwise be accepted and stored."""
    if np.array_equal(a.keypoints, b.keypoints) and np.array_equal(a.descriptors, b.descriptors):
        return "suspect_identical_features"
    if result is None or not result.ok or result.R is None or result.t is None:
        return ""
    if result.residual_px < SUSPECT_RESIDUAL_PX:
        return "suspect_zero_residual"
    if same_place(np.asarray(result.R, float), np.asarray(result.t, float)):
        return "suspect_same_place"
    return ""


def _checked(a: Features, b: Features, cfg: PoseRecoveryConfig, method: str) -> tuple[PoseResult | None, str]:
    """Estimate camera b relative to camera a and judge it: (the result or None, 'ok' or why refused)."""
    reason = suspect(a, b)
    if reason:
        return None, reason
    result = estimate_pose(a, b, method=method)
    reason = check_quality(result, cfg)
    if reason == "ok":
        reason = suspect(a, b, result) or "ok"
    return result, reason


def occupied(registry: PoseRegistry, camera: str, entry: PoseEntry) -> bool:
    """Whether `entry` puts `camera` at the place of another camera the registry knows (the ego camera
    included): the same features served under two names give one pose twice."""
    for other, known in registry.entries.items():
        R = entry.R @ known.R.T  # X_camera = R X_other + t
        if other != camera and same_place(R, entry.t - R @ known.t):
            return True
    return False


def _entry(result: PoseResult, source: str, via: str = "") -> PoseEntry:
    assert result.R is not None and result.t is not None
    return PoseEntry(
        np.asarray(result.R, float), np.asarray(result.t, float), source, float(result.rotation_sigma_deg),
        float(result.translation_sigma_m), int(result.inliers), float(result.residual_px), time.time(), via,
    )


def recover_pose(
    registry: PoseRegistry, camera: str, features: dict[str, Features], cfg: PoseRecoveryConfig
) -> Outcome:
    """Try to place `camera` using `features` (camera -> its features; the ego camera's must be there)."""
    ego = registry.ego_camera
    if camera not in features or ego not in features:
        return Outcome(camera, False, "no_features")
    direct, reason = _checked(features[ego], features[camera], cfg, cfg.method)
    if reason == "ok" and direct is not None:
        entry = _entry(direct, "estimated")
        if not occupied(registry, camera, entry):
            return Outcome(camera, True, "ok", entry, direct)
        reason = "suspect_same_place"
    for via in sorted(features):
        known = registry.get(via)
        if via in (camera, ego) or known is None:
            continue
        hop, hop_reason = _checked(features[via], features[camera], cfg, cfg.method)
        if hop_reason != "ok" or hop is None:
            continue
        entry = _entry(hop, "chained", via)
        entry.R, entry.t = compose(entry, known)
        if occupied(registry, camera, entry):
            continue
        # uncertainties of the two links add (first order, independent errors)
        entry.rot_std_deg = float(np.hypot(entry.rot_std_deg, known.rot_std_deg))
        entry.trans_std_m = float(np.hypot(entry.trans_std_m, known.trans_std_m))
        return Outcome(camera, True, "ok", entry, hop)
    return Outcome(camera, False, reason, None, direct)
