"""`estimate_pose`: features of two cameras -> their relative pose with its quality, or a refusal.

Matches the descriptors, picks the method ("auto": by how many matches have depth, see `choose_method`), runs
it, and accepts the pose only if its calibrated covariance keeps it within the wrong-pose bounds of
`PoseConfig` (`acceptance`; the "paper" method skips them, as published).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ego.pose import essential, paper, pnp, rigid3d
from ego.pose.base import (
    ESSENTIAL_ESTIMATORS,
    NO_OVERLAP,
    SOLVER_FAILED,
    TOO_FEW_FEATURES,
    UNCERTAIN_ROTATION,
    UNCERTAIN_TRANSLATION,
    AnyFeatures,
    Matched,
    Outcome,
    PoseConfig,
    PoseResult,
    Timer,
    match_descriptors,
    prepare_matches,
)
from ego.pose.covariance import error_bound
from shared.geometry import matrix_to_euler

METHODS = ("auto", "rigid3d", "pnp", "essential", "paper")
DEFAULT_METHOD = "auto"


def choose_method(a: AnyFeatures, b: AnyFeatures, matches: np.ndarray, cfg: PoseConfig | None = None) -> str:
    """What "auto" runs for these matches: rigid3d, pnp or essential, by how many matches have depth."""
    cfg = cfg or PoseConfig()
    za = a.depth[matches[:, 0]] > 0 if a.depth is not None else np.zeros(len(matches), bool)
    zb = b.depth[matches[:, 1]] > 0 if b.depth is not None else np.zeros(len(matches), bool)
    if int(np.sum(za & zb)) >= cfg.min_inliers:
        return "rigid3d"
    if max(int(za.sum()), int(zb.sum())) >= cfg.min_inliers:
        return "pnp"
    return "essential"


# The methods by name ("auto" picks one of the first three): each maps matched keypoints to an Outcome.
_METHODS: dict[str, Callable[[Matched, PoseConfig, Timer], Outcome]] = {
    "rigid3d": rigid3d.estimate,
    "pnp": pnp.estimate,
    "essential": essential.estimate,
    "paper": paper.estimate,
}


def estimate_pose(
    a: AnyFeatures, b: AnyFeatures, method: str = DEFAULT_METHOD, config: PoseConfig | None = None
) -> PoseResult:
    """Relative pose X_B = R X_A + t of camera B with respect to camera A from their features.

    a, b: the wire's ORB `Features`, or `ego.pose.feature_kinds.FloatFeatures` (SIFT), both of one kind.
    method: one of METHODS (module docstring). Returns a PoseResult; refused (R, t None) with a reason when
    the pair cannot give a reliable pose. Raises ValueError for an unknown method or configuration value, or
    features of two kinds.
    """
    cfg = config or PoseConfig()
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if cfg.essential_estimator not in ESSENTIAL_ESTIMATORS:
        raise ValueError(f"essential_estimator must be one of {tuple(ESSENTIAL_ESTIMATORS)}")
    timer = Timer()
    paper = method == "paper"
    nfa, nfb = len(a), len(b)

    def result(out: Outcome, n_matches: int) -> PoseResult:
        return _finish(out, cfg, nfa, nfb, n_matches, timer, paper)

    if nfa < cfg.min_features or nfb < cfg.min_features:
        out = Outcome(
            method,
            reason=TOO_FEW_FEATURES,
            detail=f"{nfa} and {nfb} keypoints, need {cfg.min_features} in each",
        )
        return result(out, 0)
    matches = match_descriptors(
        a.descriptors, b.descriptors, 0.7 if paper else cfg.ratio, "bf" if paper else cfg.matcher,
        one_to_one=False if paper else cfg.one_to_one, seed=cfg.seed,
    )  # fmt: skip
    timer.lap("match")
    if not paper and len(matches) < cfg.min_inliers:
        out = Outcome(
            method,
            reason=NO_OVERLAP,
            detail=f"{len(matches)} matches pass the ratio test, need {cfg.min_inliers}: the views share too little",
        )
        return result(out, len(matches))
    chosen = choose_method(a, b, matches, cfg) if method == "auto" else method
    m = prepare_matches(a, b, matches, cfg)
    timer.lap("undistort")
    return result(_METHODS[chosen](m, cfg, timer), len(matches))


def acceptance(out: Outcome, cfg: PoseConfig) -> tuple[str, str]:
    """('', '') if the calibrated covariance keeps the pose within the wrong-pose bounds at the configured
    confidence (rotation; direction of t when the scale is unknown; the metric t's sigma when known),
    else (reason, detail)."""
    p = cfg.accept_confidence
    if out.cov is None:
        return UNCERTAIN_ROTATION, "no covariance was computed"
    rot = math.degrees(error_bound(out.cov[:3, :3], p))
    if not rot <= cfg.max_rotation_error_deg:
        return UNCERTAIN_ROTATION, (
            f"rotation error up to {rot:.2f} deg at {100 * p:g} % (sigma {out.rot_sigma:.2f} deg) "
            f"> {cfg.max_rotation_error_deg} deg"
        )
    if out.scale_known:
        if not out.trans_sigma <= cfg.max_translation_sigma_m:
            return UNCERTAIN_TRANSLATION, (
                f"translation uncertainty {out.trans_sigma:.3f} m > {cfg.max_translation_sigma_m} m"
            )
        return "", ""
    d = math.degrees(error_bound(out.cov[3:5, 3:5], p))
    if not d <= cfg.max_direction_error_deg:
        return UNCERTAIN_TRANSLATION, (
            f"translation direction error up to {d:.1f} deg at {100 * p:g} % (sigma {out.dir_sigma:.1f} deg) "
            f"> {cfg.max_direction_error_deg} deg"
        )
    return "", ""


def _finish(
    out: Outcome, cfg: PoseConfig, nfa: int, nfb: int, n_matches: int, timer: Timer, paper: bool
) -> PoseResult:
    reason, detail = out.reason, out.detail
    if not reason and not paper:
        reason, detail = acceptance(out, cfg)
    ok = not reason and out.R is not None and out.t is not None
    if not ok and not reason:
        reason, detail = SOLVER_FAILED, "no pose was computed"
    stages = dict(timer.stages)
    return PoseResult(
        status="ok" if ok else "refused",
        reason=reason,
        detail=detail,
        method=out.method,
        R=out.R if ok else None,
        t=out.t if ok else None,
        scale_known=out.scale_known,
        rpy_deg=matrix_to_euler(out.R) if ok and out.R is not None else None,
        features_a=nfa,
        features_b=nfb,
        matches=n_matches,
        inliers=out.inliers,
        residual_px=out.residual_px,
        rotation_sigma_deg=out.rot_sigma,
        translation_sigma_m=out.trans_sigma,
        translation_dir_sigma_deg=out.dir_sigma,
        parallax_deg=out.parallax,
        covariance=out.cov,
        noise_sigma=out.noise_sigma,
        candidate_R=out.R,
        candidate_t=out.t,
        stage_ms=stages,
        time_ms=float(sum(stages.values())),
    )
