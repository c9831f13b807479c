"""Method "rigid3d": depth on both sides.

RANSAC over 3-point rigid alignments (Kabsch) scored by the reprojection error in both images, then inliers by
and refinement of the 3-D residual R X_A + t - X_B whitened by its covariance under the keypoint and depth noise
(which weighs each depth by how well it is observed, unlike a plain 3-D least-squares fit).
"""

from __future__ import annotations

import math

import numpy as np

from ego.pose.base import (
    NO_DEPTH,
    TOO_FEW_INLIERS,
    Matched,
    Outcome,
    PoseConfig,
    SymmetricModel,
    Timer,
    backproject,
    noise_scale,
    parallax_deg,
    project,
    refine_on_inliers,
    required_inliers,
)
from ego.pose.chi2 import chi2_quantile
from ego.pose.covariance import (
    RigidModel,
    WhitenedModel,
    depth_sigma,
    gate_for,
    mahalanobis,
    metric_quality,
    point_noise,
    rigid_noise,
    whitening,
)


def _kabsch_batch(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid (R, t) with Q ~ R P + t for each of H point sets P, Q (H, n, 3); returns (H, 3, 3), (H, 3)."""
    cp, cq = P.mean(1), Q.mean(1)
    Hm = (P - cp[:, None]).transpose(0, 2, 1) @ (Q - cq[:, None])
    U, _, Vt = np.linalg.svd(Hm)
    V = Vt.transpose(0, 2, 1)
    D = np.tile(np.eye(3), (len(P), 1, 1))
    D[:, 2, 2] = np.sign(np.linalg.det(V @ U.transpose(0, 2, 1)))  # no reflections
    R = V @ D @ U.transpose(0, 2, 1)
    t = cq - (R @ cp[:, :, None])[:, :, 0]
    return R, t


def _ransac_iterations(inlier_ratio: float, sample: int, confidence: float, cap: int) -> int:
    w = inlier_ratio**sample
    if w <= 0:
        return cap
    if w >= 1:
        return 1
    return min(cap, math.ceil(math.log(1 - confidence) / math.log(1 - w)))


def _sample_indices(rng: np.random.Generator, n: int, k: int, h: int) -> np.ndarray:
    """h random k-subsets of range(n) (rows of distinct indices), (h', k) with h' <= h."""
    s = rng.integers(0, n, (h, k))
    distinct = (s[:, :, None] != s[:, None, :]) | np.eye(k, dtype=bool)[None]
    return s[np.all(distinct, axis=(1, 2))]


def estimate(m: Matched, cfg: PoseConfig, timer: Timer) -> Outcome:
    out = Outcome("rigid3d")
    valid = np.nonzero((m.za > 0) & (m.zb > 0))[0]
    n = len(valid)
    if n < cfg.min_inliers:
        out.reason, out.detail = NO_DEPTH, f"{n} matches have depth in both images, need {cfg.min_inliers}"
        return out
    XA = backproject(m.ua[valid], m.za[valid])
    XB = backproject(m.ub[valid], m.zb[valid])
    ua, ub = m.ua[valid], m.ub[valid]
    # Keypoint noise in normalized units, per point: pixel_sigma * scale_factor ** octave / focal.
    na, nb = m.sa[valid] / m.fa, m.sb[valid] / m.fb

    def noise_errors(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reprojection errors in A and in B in noise units, (..., n) each, inf behind a camera."""
        PB = XA @ np.swapaxes(R, -1, -2) + t[..., None, :]
        PA = (XB - t[..., None, :]) @ R
        front = (PB[..., 2] > 0) & (PA[..., 2] > 0)
        ea = np.where(front, np.linalg.norm(project(PA) - ua, axis=-1) / na, np.inf)
        eb = np.where(front, np.linalg.norm(project(PB) - ub, axis=-1) / nb, np.inf)
        return ea, eb

    def errors(R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Larger of the two reprojection errors in units of the (model) inlier gate, (..., n)."""
        ea, eb = noise_errors(R, t)
        return np.maximum(ea, eb) / cfg.gate_sigmas

    rng = np.random.default_rng(cfg.seed)
    best_cost, best = math.inf, (np.eye(3), np.zeros(3))
    done, needed, chunk = 0, cfg.max_iterations, 32
    while done < needed:
        s = _sample_indices(rng, n, 3, min(chunk, needed - done))
        done += min(chunk, needed - done)
        if len(s) == 0:
            continue
        R, t = _kabsch_batch(XA[s], XB[s])
        e = errors(R, t)
        total = np.sum(np.minimum(e, 1.0) ** 2, axis=1)  # MSAC: truncated quadratic in gate units
        k = int(np.argmin(total))
        if total[k] < best_cost:
            best_cost, best = float(total[k]), (R[k], t[k])
            needed = min(
                needed, _ransac_iterations(float(np.mean(e[k] < 1.0)), 3, cfg.confidence, cfg.max_iterations)
            )
        chunk = min(2 * chunk, 256)
    timer.lap("ransac")
    R, t = best

    za, zb = m.za[valid], m.zb[valid]
    sza = depth_sigma(za, cfg.depth_noise_a, cfg.depth_noise_b)
    szb = depth_sigma(zb, cfg.depth_noise_a, cfg.depth_noise_b)

    cov_a, cov_b = point_noise(ua, za, na, sza), point_noise(ub, zb, nb, szb)

    def noise(R: np.ndarray, t: np.ndarray, i: np.ndarray) -> np.ndarray:
        """Covariance (n, 3, 3) of R X_A + t - X_B of points i: keypoints and depths of both."""
        return rigid_noise(cov_a[i], cov_b[i], R)

    everyone = np.arange(n)
    gate3 = gate_for(3, cfg.gate_sigmas)  # the 3-D residual's gate, keeping what 2.5 sigma keeps in 2-D
    median3 = chi2_quantile(0.5, 3)

    def gate(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, float]:
        e = mahalanobis(XA @ R.T + t - XB, noise(R, t, everyone))
        scale = noise_scale(e, gate3, median3, cfg)
        return np.nonzero(e < gate3 * scale)[0], scale

    def model_of(inl: np.ndarray) -> WhitenedModel:
        return WhitenedModel(RigidModel(XA[inl], XB[inl]), whitening(noise(R, t, inl)))

    R, t, inl, scale = refine_on_inliers(gate, model_of, R, t, 3)
    out.R, out.t, out.inliers = R, t, len(inl)
    timer.lap("refine")
    # A wrong model keeps its 3 sample points plus the points that fall inside both gates by chance; the
    # gate's radius in each image is the keypoint noise widened by what the depth noise adds to it.
    ga = gb = cfg.pixel_sigma
    if len(inl):
        c = noise(R, t, inl)
        lateral = np.sqrt(0.5 * (c[:, 0, 0] + c[:, 1, 1]))  # m, across the ray in B
        ga = float(np.median(lateral / XA[inl, 2])) * m.fa
        gb = float(np.median(lateral / XB[inl, 2])) * m.fb
    gk = cfg.gate_sigmas * scale
    need = required_inliers(cfg, n, 3, (math.pi * (gk * ga) ** 2) * (math.pi * (gk * gb) ** 2) / (m.area_a * m.area_b))
    if len(inl) < need:
        out.reason, out.detail = TOO_FEW_INLIERS, f"{len(inl)} of {n} depth matches are inliers, need {need}"
        return out
    ones = np.ones(len(inl))
    reprojection = SymmetricModel(XA[inl], ua[inl], m.fb * ones, XB[inl], ub[inl], m.fa * ones)

    def residual_px(R: np.ndarray, t: np.ndarray) -> float:
        r = reprojection.residual(R, t).reshape(-1, 2, 2)
        return math.sqrt(float(np.mean(np.sum(r**2, -1))))

    out = metric_quality(
        out, RigidModel(XA[inl], XB[inl]), lambda R, t: noise(R, t, inl), residual_px, gate3 * scale, R, t, cfg
    )
    out.parallax = parallax_deg(out.R if out.R is not None else R, ua[inl], ub[inl])
    timer.lap("covariance")
    return out
