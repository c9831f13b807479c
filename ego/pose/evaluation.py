"""Every method on every pair of a data set, scored against the ground truth (`coop pose-eval`'s numbers)."""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from typing import Any

import numpy as np

from ego.pose.base import PoseConfig, PoseResult
from ego.pose.datasets import DEFAULT_N_FEATURES, PairSpec, pair_features
from ego.pose.estimate import estimate_pose
from ego.pose.metrics import rotation_error_deg, translation_direction_error_deg


@dataclass
class EvalRow:
    """One method on one pair: its result, the truth's rotation angle (deg) and baseline (m), and the errors of
    the estimate: rotation (deg), direction of t (deg), metric t (m; NaN when refused or the scale is unknown)."""

    pair: str
    method: str
    result: PoseResult
    gt_rot_deg: float
    gt_baseline_m: float
    rot_err_deg: float
    dir_err_deg: float
    t_err_m: float
    time_ms: float  # extraction of both images + estimation


def evaluate_pairs(
    pairs: list[PairSpec], methods: list[str], config: PoseConfig, n_features: int = DEFAULT_N_FEATURES
) -> list[EvalRow]:
    """Run every method on every pair (features extracted once per pair) and score against the truth."""
    rows = []
    for spec in pairs:
        fa, fb, ta, tb = pair_features(spec, n_features)
        R_gt, t_gt = spec.T_ba[:3, :3], spec.T_ba[:3, 3]
        gt_rot = rotation_error_deg(np.eye(3), R_gt)
        for method in methods:
            r = estimate_pose(fa, fb, method, config)
            rot = dire = terr = math.nan
            if r.R is not None and r.t is not None:
                rot = rotation_error_deg(r.R, R_gt)
                dire = translation_direction_error_deg(r.t, t_gt)
                terr = float(np.linalg.norm(r.t - t_gt)) if r.scale_known else math.nan
            rows.append(
                EvalRow(
                    spec.name,
                    method,
                    r,
                    gt_rot,
                    float(np.linalg.norm(t_gt)),
                    rot,
                    dire,
                    terr,
                    ta + tb + r.time_ms,
                )
            )
    return rows


def summarize(rows: list[EvalRow], max_rotation_error: float = 5.0) -> dict[str, dict[str, Any]]:
    """Per method: pairs, accepted, refused, median/max rotation error, median/max metric translation error
    of the accepted poses, accepted poses beyond `max_rotation_error`, median time."""
    out: dict[str, dict[str, Any]] = {}
    for method in dict.fromkeys(r.method for r in rows):
        mine = [r for r in rows if r.method == method]
        ok = [r for r in mine if r.result.ok]
        rot = [r.rot_err_deg for r in ok]
        terr = [r.t_err_m for r in ok if math.isfinite(r.t_err_m)]
        dire = [r.dir_err_deg for r in ok if math.isfinite(r.dir_err_deg)]
        out[method] = {
            "pairs": len(mine),
            "accepted": len(ok),
            "refused": len(mine) - len(ok),
            "median_rot_err_deg": statistics.median(rot) if rot else None,
            "max_rot_err_deg": max(rot) if rot else None,
            "median_dir_err_deg": statistics.median(dire) if dire else None,
            "median_t_err_m": statistics.median(terr) if terr else None,
            "max_t_err_m": max(terr) if terr else None,
            "wrong_accepted": sum(1 for x in rot if x > max_rotation_error),
            "median_time_ms": statistics.median(r.time_ms for r in mine),
        }
    return out


def row_dict(r: EvalRow) -> dict[str, Any]:
    """One row as JSON-ready numbers (NaN becomes None), as `coop pose-eval --json` prints it."""

    def num(x: float) -> float | None:
        return None if not math.isfinite(x) else round(x, 6)

    return {
        "pair": r.pair,
        "method": r.method,
        "used_method": r.result.method,
        "status": r.result.status,
        "reason": r.result.reason,
        "matches": r.result.matches,
        "inliers": r.result.inliers,
        "gt_rot_deg": num(r.gt_rot_deg),
        "gt_baseline_m": num(r.gt_baseline_m),
        "rot_err_deg": num(r.rot_err_deg),
        "dir_err_deg": num(r.dir_err_deg),
        "t_err_m": num(r.t_err_m),
        "rotation_sigma_deg": num(r.result.rotation_sigma_deg),
        "translation_sigma_m": num(r.result.translation_sigma_m),
        "time_ms": round(r.time_ms, 3),
    }
