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
    noise_scale,
    parallax_deg,
    project,
    refine_on_inliers,
    required_inliers,
)
from ego.pose.covariance import depth_sigma, mahalanobis, metric_quality, pnp_noise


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
        xs, z, ss, fs = m.ua[valid], m.za[valid], m.sa[valid], m.fa
        u, f, s, area = m.ub[valid], m.fb, m.sb[valid], m.area_b
    else:
        xs, z, ss, fs = m.ub[valid], m.zb[valid], m.sb[valid], m.fb
        u, f, s, area = m.ua[valid], m.fa, m.sa[valid], m.area_a
    X = backproject(xs, z)
    sz = depth_sigma(z, cfg.depth_noise_a, cfg.depth_noise_b)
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

    def noise(R: np.ndarray, t: np.ndarray, i: np.ndarray) -> np.ndarray:
        """Covariance of the reprojection errors of points i (normalized units): keypoints and depth."""
        return pnp_noise(xs[i], z[i], R, t, ss[i] / fs, s[i] / f, sz[i])

    everyone = np.arange(len(valid))

    def gated(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, float]:
        P = X @ R.T + t
        e = np.where(P[:, 2] > 0, mahalanobis(project(P) - u, noise(R, t, everyone)), np.inf)
        scale = noise_scale(e, cfg.gate_sigmas, MEDIAN_CHI2_2D, cfg)
        return np.nonzero(e < cfg.gate_sigmas * scale)[0], scale

    def model_of(inl: np.ndarray) -> PnPModel:
        return PnPModel(X[inl], u[inl], f / s[inl])

    Rs, ts, inl, scale = refine_on_inliers(gated, model_of, Rs, ts, 4)
    out.R, out.t = (Rs, ts) if from_a else (Rs.T, -Rs.T @ ts)
    out.inliers = len(inl)
    timer.lap("refine")
    # The gate's radius in pixels: the keypoint noise, widened by what the depth noise adds to it.
    spread_px = np.sqrt(0.5 * np.trace(noise(Rs, ts, inl), axis1=1, axis2=2)) * f if len(inl) else s
    g = cfg.gate_sigmas * scale * float(np.median(spread_px))
    need = required_inliers(cfg, len(valid), 4, math.pi * g**2 / area)
    if len(inl) < need:
        out.reason, out.detail = (
            TOO_FEW_INLIERS,
            f"{len(inl)} of {len(valid)} depth matches are inliers, need {need}",
        )
        return out
    model = PnPModel(X[inl], u[inl], np.ones(len(inl)))

    def residual_px(R: np.ndarray, t: np.ndarray) -> float:
        return math.sqrt(float(np.mean(np.sum(model.residual(R, t) ** 2, 1)))) * f

    out = metric_quality(
        out, model, lambda R, t: noise(R, t, inl), residual_px, cfg.gate_sigmas * scale, Rs, ts, cfg,
        invert=not from_a,
    )  # fmt: skip
    assert out.R is not None
    out.parallax = parallax_deg(out.R, m.ua[valid[inl]], m.ub[valid[inl]])
    timer.lap("covariance")
    return out
