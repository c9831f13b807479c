"""Method "pnp": depth on one side.

3-D points from that camera's depth against the other camera's keypoints, RANSAC P3P, then refinement of the
reprojection error on the inliers.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ego.pose.base import (
    MEDIAN_CHI2_2D,
    NO_DEPTH,
    SOLVER_FAILED,
    TOO_FEW_INLIERS,
    Matched,
    Outcome,
    PnPModel,
    PoseConfig,
    Timer,
    backproject,
    metric_quality,
    noise_scale,
    parallax_deg,
    project,
    refine_on_inliers,
    required_inliers,
)


def estimate(m: Matched, cfg: PoseConfig, timer: Timer) -> Outcome:
    out = Outcome("pnp")
    va, vb = np.nonzero(m.za > 0)[0], np.nonzero(m.zb > 0)[0]
    from_a = len(va) >= len(vb)
    valid = va if from_a else vb
    if len(valid) < cfg.min_inliers:
        out.reason, out.detail = (
            NO_DEPTH,
            f"{len(valid)} matches have depth in either image, need {cfg.min_inliers}",
        )
        return out
    # Solve X_dst = Rs X_src + ts, src being the camera whose depth is used; invert at the end if src is B.
    if from_a:
        X, u, f, s, area = backproject(m.ua[valid], m.za[valid]), m.ub[valid], m.fb, m.sb[valid], m.area_b
    else:
        X, u, f, s, area = backproject(m.ub[valid], m.zb[valid]), m.ua[valid], m.fa, m.sa[valid], m.area_a
    noise = s / f  # keypoint noise, normalized units
    detail = "no model found"
    try:
        ok, rvec, tvec, idx = cv2.solvePnPRansac(
            X, u, np.eye(3), None, iterationsCount=cfg.max_iterations,
            reprojectionError=float(cfg.gate_sigmas * cfg.pixel_sigma / f), confidence=cfg.confidence,
            flags=cv2.SOLVEPNP_AP3P,
        )  # fmt: skip
    except cv2.error as e:
        ok, detail = False, str(e).strip().splitlines()[-1]
    timer.lap("ransac")
    if not ok or idx is None:
        out.reason, out.detail = SOLVER_FAILED, f"PnP RANSAC failed: {detail}"
        return out
    Rs, ts = cv2.Rodrigues(rvec)[0], np.asarray(tvec, np.float64).reshape(3)

    def gated(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, float]:
        P = X @ R.T + t
        e = np.where(P[:, 2] > 0, np.linalg.norm(project(P) - u, axis=1) / noise, np.inf)
        scale = noise_scale(e, cfg.gate_sigmas, MEDIAN_CHI2_2D, cfg)
        return np.nonzero(e < cfg.gate_sigmas * scale)[0], scale

    def model_of(inl: np.ndarray) -> PnPModel:
        return PnPModel(X[inl], u[inl], f / s[inl])

    Rs, ts, inl, scale = refine_on_inliers(gated, model_of, Rs, ts, 4)
    out.R, out.t = (Rs, ts) if from_a else (Rs.T, -Rs.T @ ts)
    out.inliers = len(inl)
    timer.lap("refine")
    g = cfg.gate_sigmas * scale * cfg.pixel_sigma
    need = required_inliers(cfg, len(valid), 4, math.pi * g**2 / area)
    if len(inl) < need:
        out.reason, out.detail = (
            TOO_FEW_INLIERS,
            f"{len(inl)} of {len(valid)} depth matches are inliers, need {need}",
        )
        return out
    model = model_of(inl)
    out = metric_quality(out, model, s[inl, None], Rs, ts, cfg, invert=not from_a)
    assert out.R is not None
    out.parallax = parallax_deg(out.R, m.ua[valid[inl]], m.ub[valid[inl]])
    timer.lap("bootstrap")
    return out
