"""Method "paper": the paper's pipeline as published.

Brute-force Hamming kNN, ratio 0.7, essential matrix with OpenCV's RANSAC (1 px), recoverPose with the
cheirality check, scale = median of depth / triangulated depth. It only refuses when it cannot produce an
answer: it has no reliability check of its own.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ego.pose.base import (
    NO_OVERLAP,
    SOLVER_FAILED,
    Matched,
    Outcome,
    PoseConfig,
    SampsonModel,
    Timer,
    parallax_deg,
)


def estimate(m: Matched, cfg: PoseConfig, timer: Timer) -> Outcome:
    out = Outcome("paper")
    n = len(m.ua)
    f = 0.5 * (m.fa + m.fb)
    if n < 5:
        out.reason, out.detail = NO_OVERLAP, f"{n} matches, the five-point algorithm needs 5"
        return out
    try:
        E, mask = cv2.findEssentialMat(
            m.ua, m.ub, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=1.0 / f
        )
        timer.lap("essential")
        if E is None or E.shape[0] < 3 or mask is None:
            raise cv2.error("no essential matrix found")
        _, R, t, pmask = cv2.recoverPose(E[:3], m.ua, m.ub, np.eye(3), mask=mask.copy())
    except cv2.error as e:
        out.reason, out.detail = SOLVER_FAILED, f"essential matrix: {str(e).strip().splitlines()[-1]}"
        return out
    timer.lap("recover_pose")
    inl = np.nonzero(pmask.ravel() > 0)[0]
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3)
    out.R, out.t, out.inliers = R, t, len(inl)
    if len(inl) == 0:
        out.reason, out.detail = SOLVER_FAILED, "no point passes the cheirality check"
        return out
    out.parallax = parallax_deg(R, m.ua[inl], m.ub[inl])
    out.residual_px = math.sqrt(
        float(np.mean(SampsonModel(m.ua[inl], m.ub[inl], np.full(len(inl), f)).residual(R, t) ** 2))
    )
    # Scale as in the paper's pipeline: measured depth over the depth triangulated with a unit baseline.
    try:
        Xh = cv2.triangulatePoints(np.eye(3, 4), np.hstack((R, t[:, None])), m.ua[inl].T, m.ub[inl].T)
    except cv2.error:
        return out  # no triangulation, no scale: the unit-length t stands
    with np.errstate(divide="ignore", invalid="ignore"):
        XA = (Xh[:3] / Xh[3]).T
    for z_meas, z_tri in ((m.za[inl], XA[:, 2]), (m.zb[inl], (XA @ R.T + t)[:, 2])):
        ok = (z_meas > 0) & (z_tri > 0)
        if ok.any():
            out.t, out.scale_known = t * float(np.median(z_meas[ok] / z_tri[ok])), True
            break
    timer.lap("scale")
    return out
