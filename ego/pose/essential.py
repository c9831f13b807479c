"""Method "essential": the paper's idea made robust.

One-to-one matches, MAGSAC++ (USAC) essential matrix, Levenberg-Marquardt refinement of the Sampson error of
the inliers, and metric scale (when depth is known on either side) from the reprojection of the depth points
along the recovered direction, which is not biased the way depth / triangulated depth is at short baselines.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ego.pose.base import (
    DEGENERATE,
    ESSENTIAL_ESTIMATORS,
    LOW_PARALLAX,
    MEDIAN_CHI2_1D,
    SOLVER_FAILED,
    TOO_FEW_INLIERS,
    Matched,
    Outcome,
    PoseConfig,
    SampsonModel,
    Timer,
    backproject,
    noise_scale,
    parallax_deg,
    refine,
    refine_on_inliers,
    required_inliers,
    spread,
)


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][min(len(x) - 1, int(np.searchsorted(cw, 0.5 * cw[-1])))])


def _depth_scale(
    m: Matched, R: np.ndarray, t: np.ndarray, idx: np.ndarray, cfg: PoseConfig
) -> tuple[float, float] | None:
    """Metric length of the unit translation t from the depth of the inliers `idx`, and its bootstrap sigma.

    For a point with depth in A, R X_A + s t must lie on B's ray x_b: x_b x (R X_A) + s (x_b x t) = 0,
    solved for s in least squares per point; likewise for depth in B with X_A = R^T (X_B - s t). The
    per-point solutions are combined by their median weighted with |x_b x t|^2 (points near the epipole
    say nothing about s). None when fewer than min_inliers inliers have depth.
    """
    vals, wts = [], []
    ia = idx[m.za[idx] > 0]
    if len(ia):
        xb = np.column_stack((m.ub[ia], np.ones(len(ia))))
        c = np.cross(xb, backproject(m.ua[ia], m.za[ia]) @ R.T)
        a = np.cross(xb, t)
        aa = np.sum(a * a, 1)
        vals.append(-np.sum(a * c, 1) / np.maximum(aa, 1e-300))
        wts.append(aa)
    ib = idx[m.zb[idx] > 0]
    if len(ib):
        xa = np.column_stack((m.ua[ib], np.ones(len(ib))))
        c = np.cross(xa, backproject(m.ub[ib], m.zb[ib]) @ R)
        a = np.cross(xa, R.T @ t)
        aa = np.sum(a * a, 1)
        vals.append(np.sum(a * c, 1) / np.maximum(aa, 1e-300))
        wts.append(aa)
    if not vals:
        return None
    v, w = np.concatenate(vals), np.concatenate(wts)
    keep = np.isfinite(v) & (w > 0)
    v, w = v[keep], w[keep]
    if len(v) < cfg.min_inliers:
        return None
    s = _weighted_median(v, w)
    counts = np.random.default_rng(cfg.seed + 1).poisson(1.0, (cfg.bootstrap_samples, len(v)))
    boots = [_weighted_median(v, w * c) for c in counts if c.any()]
    return s, float(np.sqrt(np.mean((np.array(boots) - s) ** 2)))


def _two_ray_depths(
    xa: np.ndarray, xb: np.ndarray, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares depths (lambda_a, lambda_b) with lambda_b x_b = R (lambda_a x_a) + t, per point (n,).
    Parallel rays (no parallax) get 0, i.e. the cheirality test leaves them undecided (rejected)."""
    ra = xa @ R.T
    aa, ab, bb = np.sum(ra * ra, 1), -np.sum(ra * xb, 1), np.sum(xb * xb, 1)
    ga, gb = -(ra @ t), xb @ t
    det = aa * bb - ab * ab
    det = np.where(np.abs(det) < 1e-18, np.inf, det)
    return (bb * ga - ab * gb) / det, (aa * gb - ab * ga) / det


def _essential_replicas(
    m: Matched, inl: np.ndarray, f: float, s: np.ndarray, cfg: PoseConfig
) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """Re-run the whole estimate (five-point RANSAC, recoverPose, refinement) on resamplings of the inliers.

    The essential matrix has ambiguities (near-planar scenes, the rotation-translation trade-off of a
    narrow view) with several nearly equally good minima; a linearized bootstrap around one of them cannot
    see the others, a re-estimation from fresh minimal samples can. None marks a failed replicate.
    """
    rng = np.random.default_rng(cfg.seed)
    thr = cfg.essential_gate_sigmas * cfg.pixel_sigma / f
    out: list[tuple[np.ndarray, np.ndarray] | None] = []
    for _ in range(cfg.essential_replicas):
        idx = rng.choice(inl, len(inl), replace=True)
        try:
            E, mask = cv2.findEssentialMat(
                m.ua[idx], m.ub[idx], np.eye(3), method=cv2.RANSAC, prob=0.99, threshold=thr, maxIters=200
            )
            if E is None or E.shape != (3, 3):
                out.append(None)
                continue
            _, R, t, _, _ = cv2.recoverPose(E, m.ua[idx], m.ub[idx], np.eye(3), distanceThresh=1e6, mask=mask)
        except cv2.error:
            out.append(None)
            continue
        R, t, _, _ = refine(
            SampsonModel(m.ua[idx], m.ub[idx], f / s[idx]),
            np.asarray(R, np.float64),
            np.asarray(t, np.float64).reshape(3),
            5,
        )
        out.append((R, t))
    return out


def estimate(m: Matched, cfg: PoseConfig, timer: Timer) -> Outcome:
    out = Outcome("essential")
    n = len(m.ua)
    f = 0.5 * (m.fa + m.fb)
    s = np.sqrt(0.5 * (m.sa**2 + m.sb**2))
    thr = cfg.essential_gate_sigmas * cfg.pixel_sigma / f
    try:
        E, mask = cv2.findEssentialMat(
            m.ua, m.ub, np.eye(3), method=ESSENTIAL_ESTIMATORS[cfg.essential_estimator], prob=cfg.confidence,
            threshold=thr, maxIters=cfg.max_iterations,
        )  # fmt: skip
        if E is None or E.shape != (3, 3) or mask is None:
            raise cv2.error("no essential matrix found")
        _, R, t, _, _ = cv2.recoverPose(E, m.ua, m.ub, np.eye(3), distanceThresh=1e6, mask=mask.copy())
    except cv2.error as e:
        timer.lap("ransac")
        out.reason, out.detail = SOLVER_FAILED, f"essential matrix: {str(e).strip().splitlines()[-1]}"
        return out
    timer.lap("ransac")
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3)
    xa = np.column_stack((m.ua, np.ones(n)))
    xb = np.column_stack((m.ub, np.ones(n)))
    everything = SampsonModel(m.ua, m.ub, f / s)

    def gated(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, float]:
        la, lb = _two_ray_depths(xa, xb, R, t)  # cheirality: in front of both cameras
        e = np.where((la > 0) & (lb > 0), np.abs(everything.residual(R, t)[:, 0]), np.inf)
        scale = noise_scale(e, cfg.essential_gate_sigmas, MEDIAN_CHI2_1D, cfg)
        return np.nonzero(e < cfg.essential_gate_sigmas * scale)[0], scale

    def model_of(inl: np.ndarray) -> SampsonModel:
        return SampsonModel(m.ua[inl], m.ub[inl], f / s[inl])

    R, t, inl, scale = refine_on_inliers(gated, model_of, R, t, 6)
    out.R, out.t, out.inliers = R, t, len(inl)
    out.parallax = parallax_deg(R, m.ua[inl], m.ub[inl])
    timer.lap("refine")
    # A wrong model keeps its 5 sample points plus those within the gate of an epipolar line by chance.
    g = cfg.essential_gate_sigmas * scale * cfg.pixel_sigma
    need = required_inliers(cfg, n, 5, 2 * g / m.diag)
    if len(inl) < need:
        out.reason, out.detail = TOO_FEW_INLIERS, f"{len(inl)} of {n} matches are inliers, need {need}"
        return out
    model = model_of(inl)
    R, t, r, _ = refine(model, R, t, cfg.refine_iterations)
    out.R, out.t = R, t
    out.residual_px = math.sqrt(float(np.mean((r[:, 0] * s[inl]) ** 2)))
    # Degenerate: a homography explaining nearly all inliers (planar scene, or too little baseline) leaves E ambiguous.
    try:
        H, _ = cv2.findHomography(m.ua[inl], m.ub[inl], cv2.RANSAC, 2 * cfg.gate_sigmas * cfg.pixel_sigma / f)
    except cv2.error as e:
        out.reason, out.detail = DEGENERATE, f"homography check failed: {str(e).strip().splitlines()[-1]}"
        return out
    if H is not None:
        pb = xa[inl] @ H.T
        err = np.linalg.norm(pb[:, :2] / pb[:, 2:3] - m.ub[inl], axis=1) * f / s[inl]
        frac = float(np.mean(err < cfg.gate_sigmas))
        if frac >= cfg.max_homography_fraction:
            out.reason = DEGENERATE
            out.detail = f"a homography explains {100 * frac:.0f} % of the inliers (planar scene, or too little baseline)"
            return out
    # Too little baseline: the direction of t rests on the parallax, which must dwarf the keypoint noise.
    parallax_px = math.radians(out.parallax) * f
    need_px = cfg.min_parallax_sigmas * cfg.pixel_sigma
    if not parallax_px >= need_px:
        out.reason = LOW_PARALLAX
        out.detail = f"median parallax {parallax_px:.1f} px < {need_px:.0f} px: too little baseline for the essential matrix"
        return out
    timer.lap("checks")
    replicas = _essential_replicas(m, inl, f, s, cfg)
    good = [x for x in replicas if x is not None]
    Rs = np.array([x[0] for x in good]).reshape(-1, 3, 3)
    ts = np.array([x[1] for x in good]).reshape(-1, 3)
    out.rot_sigma, _, out.dir_sigma = spread(Rs, ts, R, t, True)
    if len(good) < len(replicas):  # a replicate that finds no model counts as an arbitrarily wrong one
        out.rot_sigma = out.dir_sigma = math.inf
    timer.lap("bootstrap")
    metric = _depth_scale(m, R, t, inl, cfg)
    if metric is not None and metric[0] > 0:
        sv, ss = metric
        out.t = t * sv
        out.scale_known = True
        out.trans_sigma = math.hypot(ss, sv * math.radians(out.dir_sigma))
    timer.lap("scale")
    return out
