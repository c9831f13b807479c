"""Recovering the poses the registry lacks from the cameras' shared ORB features.

`recover_pose` estimates camera C relative to the ego directly; if that is refused (no overlap, too few
inliers, ...) it tries each camera B whose pose is already known and that sees C, and chains the two.
An estimate is accepted only if it passes the configured quality bounds: a confident wrong pose is the
worst outcome, so a refusal is always preferred to a doubtful answer.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ego.config import PoseRecoveryConfig
from ego.pose.base import PoseResult
from ego.pose.estimate import estimate_pose
from ego.pose_registry import PoseEntry, PoseRegistry, compose
from shared.wire import Features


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
    direct = estimate_pose(features[ego], features[camera], method=cfg.method)
    reason = check_quality(direct, cfg)
    if reason == "ok":
        return Outcome(camera, True, "ok", _entry(direct, "estimated"), direct)
    for via in sorted(features):
        known = registry.get(via)
        if via in (camera, ego) or known is None:
            continue
        hop = estimate_pose(features[via], features[camera], method=cfg.method)
        if check_quality(hop, cfg) != "ok":
            continue
        entry = _entry(hop, "chained", via)
        entry.R, entry.t = compose(entry, known)
        # uncertainties of the two links add (first order, independent errors)
        entry.rot_std_deg = float(np.hypot(entry.rot_std_deg, known.rot_std_deg))
        entry.trans_std_m = float(np.hypot(entry.trans_std_m, known.trans_std_m))
        return Outcome(camera, True, "ok", entry, hop)
    return Outcome(camera, False, reason, None, direct)
