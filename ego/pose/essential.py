"""Method "essential": the paper's idea made robust.

One-to-one matches, MAGSAC++ (USAC) essential matrix, Levenberg-Marquardt refinement of the Sampson error of
the inliers (each match weighed by its two keypoints' noise; the final fit on a 2.5-sigma gate), the checks of
wrong geometry (chance-level inliers, a homography explaining nearly everything, another minimum or a
direction of t the matches do not fix: `_rival_minimum`), the covariance of rotation and direction of t
(`ego.pose.covariance`), and metric scale (when depth is known on either side) from the reprojection of the
depth points along the recovered direction, which is not biased the way depth / triangulated depth is at
short baselines.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from ego.pose.base import (
    DEGENERATE,
    ESSENTIAL_ESTIMATORS,
    MEDIAN_CHI2_1D,
    ROUND_ITERATIONS,
    SOLVER_FAILED,
    TOO_FEW_INLIERS,
    Matched,
    Outcome,
    PoseConfig,
    SampsonModel,
    Timer,
    backproject,
    neg_skew_rows,
    noise_scale,
    parallax_deg,
    refine,
    refine_on_inliers,
    required_inliers,
    rotation_vector,
    tangent_basis,
)
from ego.pose.chi2 import chi2_quantile
from ego.pose.covariance import angle_sigma_deg, error_bound, pose_covariance, unit_t_covariance


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][min(len(x) - 1, int(np.searchsorted(cw, 0.5 * cw[-1])))])


def _depth_scale(
    m: Matched, R: np.ndarray, t: np.ndarray, idx: np.ndarray, cfg: PoseConfig
) -> tuple[float, float] | None:
    """Metric length of the unit translation t from the depth of the inliers `idx`, and its sigma (m).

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
    # sigma of a weighted median: sqrt(pi / 2) times that of the weighted mean, from a robust spread (MAD)
    mad = 1.4826 * _weighted_median(np.abs(v - s), w)
    n_eff = float(np.sum(w)) ** 2 / float(np.sum(w * w))
    return s, math.sqrt(math.pi / 2.0) * mad / math.sqrt(n_eff)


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


def _two_ray_depths_of(
    xa: np.ndarray, xb: np.ndarray, Rs: np.ndarray, ts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """`_two_ray_depths` for k poses at once (Rs (k, 3, 3), ts (k, 3)): (k, n) each."""
    ra = xa @ np.swapaxes(Rs, 1, 2)  # (k, n, 3)
    aa, ab, bb = np.sum(ra * ra, 2), -np.sum(ra * xb[None], 2), np.sum(xb * xb, 1)[None]
    ga, gb = -np.sum(ra * ts[:, None, :], 2), ts @ xb.T
    det = aa * bb - ab * ab
    det = np.where(np.abs(det) < 1e-18, np.inf, det)
    return (bb * ga - ab * gb) / det, (aa * gb - ab * ga) / det


def _in_front_counts(xa: np.ndarray, xb: np.ndarray, Rs: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """For each pose (Rs (k, 3, 3), ts (k, 3)), how many of the rays xa, xb (n, 3) `_two_ray_depths` puts in
    front of both cameras, (k,): the same test for k poses at once."""
    la, lb = _two_ray_depths_of(xa, xb, Rs, ts)
    return np.sum((la > 0) & (lb > 0), axis=1)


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
        R1, R2, t0 = cv2.decomposeEssentialMat(E)
    except cv2.error as e:
        timer.lap("ransac")
        out.reason, out.detail = SOLVER_FAILED, f"essential matrix: {str(e).strip().splitlines()[-1]}"
        return out
    xa = np.column_stack((m.ua, np.ones(n)))
    xb = np.column_stack((m.ub, np.ones(n)))
    # Of the four decompositions, the one that puts most RANSAC inliers in front of both cameras
    # (recoverPose's choice, without its triangulation of every point four times).
    sel = np.nonzero(mask.ravel() > 0)[0]
    t0 = np.asarray(t0, np.float64).reshape(3)
    candidates = [(np.asarray(Rc, np.float64), sign * t0) for Rc in (R1, R2) for sign in (1.0, -1.0)]

    def in_front(Rc: np.ndarray, tc: np.ndarray) -> int:
        la, lb = _two_ray_depths(xa[sel], xb[sel], Rc, tc)
        return int(np.sum((la > 0) & (lb > 0)))

    R, t = max(candidates, key=lambda c: in_front(*c))
    timer.lap("ransac")
    everything = SampsonModel(m.ua, m.ub, m.fa / m.sa, m.fb / m.sb)

    ray_a, ray_b = xa / np.linalg.norm(xa, axis=1)[:, None], xb / np.linalg.norm(xb, axis=1)[:, None]
    angle_noise = s / f  # a keypoint's noise as an angle, rad

    def behind(la: np.ndarray, lb: np.ndarray, cos_parallax: np.ndarray) -> np.ndarray:
        """Cheirality fails: the match is behind a camera and its parallax (the angle between its two rays)
        exceeds the gate of its noise, so that the sign of its depth is determined (a point of less parallax
        is as likely behind as in front)."""
        parallax = np.arccos(np.clip(cos_parallax, -1.0, 1.0))
        return ((la <= 0) | (lb <= 0)) & (parallax > cfg.gate_sigmas * angle_noise)

    def errors(R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """|Sampson distance| of every match in noise units, inf where cheirality fails (`behind`)."""
        la, lb = _two_ray_depths(xa, xb, R, t)
        back = behind(la, lb, np.sum((ray_a @ R.T) * ray_b, 1))
        return np.where(back, np.inf, np.abs(everything.residual(R, t)[:, 0]))

    def errors_of(Rs: np.ndarray, ts: np.ndarray) -> np.ndarray:
        """`errors` of k poses at once (Rs (k, 3, 3), unit ts (k, 3)): (k, n)."""
        la, lb = _two_ray_depths_of(xa, xb, Rs, ts)
        back = behind(la, lb, np.sum((ray_a @ np.swapaxes(Rs, 1, 2)) * ray_b[None], 2))
        return np.where(back, np.inf, np.abs(everything.residuals_of(Rs, ts)))

    def gated(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, float]:
        e = errors(R, t)
        scale = noise_scale(e, cfg.essential_gate_sigmas, MEDIAN_CHI2_1D, cfg)
        return np.nonzero(e < cfg.essential_gate_sigmas * scale)[0], scale

    def model_of(inl: np.ndarray) -> SampsonModel:
        return SampsonModel(m.ua[inl], m.ub[inl], m.fa / m.sa[inl], m.fb / m.sb[inl])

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
    # The final fit on the wider gate (noise scale measured with the RANSAC gate), to convergence.
    final_gate = cfg.essential_refine_gate_sigmas * scale

    def wide(R: np.ndarray, t: np.ndarray) -> np.ndarray:
        return np.nonzero(errors(R, t) < final_gate)[0]

    inl = wide(R, t)
    R, t, _, _ = refine(model_of(inl), R, t, ROUND_ITERATIONS)
    inl = wide(R, t)
    R, t, r, J = refine(model_of(inl), R, t, cfg.refine_iterations)
    out.R, out.t, out.inliers = R, t, len(inl)
    out.parallax = parallax_deg(R, m.ua[inl], m.ub[inl])
    out.residual_px = math.sqrt(float(np.mean((r[:, 0] * s[inl]) ** 2)))
    # Degenerate: a homography explaining nearly all inliers (planar scene, or too little baseline) leaves E ambiguous.
    try:
        # A near-planar scene gives a high inlier ratio, with which RANSAC stops after few hypotheses; the
        # cap only shortens the search in scenes with depth, where no homography explains most inliers.
        H, _ = cv2.findHomography(
            m.ua[inl], m.ub[inl], cv2.RANSAC, 2 * cfg.gate_sigmas * cfg.pixel_sigma / f, maxIters=200, confidence=0.99
        )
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
    timer.lap("checks")
    fit = pose_covariance(J, r, np.full(len(inl), final_gate))
    if fit is None:
        out.reason = DEGENERATE
        out.detail = "the refinement is singular: the inliers do not fix rotation and direction of t"
        return out
    cov, s2 = fit
    out.cov, out.noise_sigma = cov, math.sqrt(s2)
    out.rot_sigma = angle_sigma_deg(cov[:3, :3])
    out.dir_sigma = angle_sigma_deg(cov[3:5, 3:5])
    if not math.degrees(error_bound(cov[:3, :3], cfg.accept_confidence)) <= cfg.max_rotation_error_deg:
        timer.lap("covariance")
        return out  # its rotation is refused already (`acceptance`): no need to look for rivals
    # Another minimum the inliers cannot tell from this one (near-planar scenes, the rotation-translation
    # trade-off of a narrow view) makes the local covariance meaningless: refuse.
    alt, inflation = _rival_minimum(m, inl, R, t, H, cov, s2, errors, errors_of, model_of, final_gate, cfg)
    if alt:
        out.reason, out.detail = DEGENERATE, alt
        return out
    if inflation > 1.0:  # the profile is flatter than the quadratic at its bound: the direction's variance widened to it
        widen = np.diag([1.0, 1.0, 1.0, math.sqrt(inflation), math.sqrt(inflation)])
        cov = widen @ cov @ widen
        out.cov = cov
        out.dir_sigma = angle_sigma_deg(cov[3:5, 3:5])
    timer.lap("covariance")
    metric = _depth_scale(m, R, t, inl, cfg)
    if metric is not None and metric[0] > 0:
        sv, ss = metric
        out.t = t * sv
        out.scale_known = True
        out.cov = unit_t_covariance(cov, t, sv, ss**2)
        out.trans_sigma = math.sqrt(max(float(np.trace(out.cov[3:, 3:])), 0.0))
    timer.lap("scale")
    return out


def _starts(m: Matched, inl: np.ndarray, H: np.ndarray | None, cfg: PoseConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """Starting poses of other minima: the decompositions of the inliers' homography (where the other
    minimum of a near-planar scene lies), with both signs of t, and the essential matrices of
    `RIVAL_SAMPLES` random 5-point samples of the inliers (seeded), each decomposed as cheirality says (the
    decomposition that puts most of the sample in front of both cameras)."""
    out: list[tuple[np.ndarray, np.ndarray]] = []
    if H is not None:
        try:
            _, Rs, ts, _ = cv2.decomposeHomographyMat(H, np.eye(3))
            for Rc, tc in zip(Rs, ts, strict=True):
                tc = np.asarray(tc, np.float64).reshape(3)
                if np.linalg.norm(tc) > 1e-9:
                    out += [(np.asarray(Rc, np.float64), sg * tc / np.linalg.norm(tc)) for sg in (1.0, -1.0)]
        except cv2.error:
            pass
    rng = np.random.default_rng(cfg.seed)
    for _ in range(RIVAL_SAMPLES):
        idx = rng.choice(inl, 5, replace=False)  # a minimal sample: the five-point solver's up to 10 solutions
        try:
            Es, _ = cv2.findEssentialMat(m.ua[idx], m.ub[idx], np.eye(3), method=cv2.RANSAC, prob=0.5,
                                         threshold=1.0, maxIters=1)  # fmt: skip
        except cv2.error:
            continue
        if Es is None or Es.shape[1:] != (3,) or Es.shape[0] % 3:
            continue
        xa = np.column_stack((m.ua[idx], np.ones(5)))
        xb = np.column_stack((m.ub[idx], np.ones(5)))
        Rs, ts = [], []
        for E in Es.reshape(-1, 3, 3):
            try:
                R1, R2, t0 = cv2.decomposeEssentialMat(E)
            except cv2.error:
                continue
            t0 = np.asarray(t0, np.float64).reshape(3)
            Rs += [R1, R1, R2, R2]
            ts += [t0, -t0, t0, -t0]
        if Rs:
            # cheirality's choice of each solution's four decompositions, on the sample (the first of equals)
            R4 = np.asarray(Rs, np.float64).reshape(-1, 4, 3, 3)
            t4 = np.asarray(ts, np.float64).reshape(-1, 4, 3)
            front = _in_front_counts(xa, xb, R4.reshape(-1, 3, 3), t4.reshape(-1, 3)).reshape(-1, 4)
            pick = np.argmax(front, axis=1)
            sol_R, sol_t = R4[np.arange(len(pick)), pick], t4[np.arange(len(pick)), pick]
            # of the solver's solutions, the one that most other inliers agree with
            check = rng.choice(inl, min(len(inl), 40), replace=False)
            probe = SampsonModel(m.ua[check], m.ub[check], m.fa / m.sa[check], m.fb / m.sb[check])
            agree = np.sum(np.abs(probe.residuals_of(sol_R, sol_t)) < cfg.essential_refine_gate_sigmas, axis=1)
            best = int(np.argmax(agree))
            out.append((sol_R[best], sol_t[best]))
    return out


# Directions of t on which the profile of the cost is evaluated (`_profile`): a Fibonacci grid of the sphere
PROFILE_DIRECTIONS = 100
PROFILE_ITERATIONS = 3
PROFILE_STARTS = 8  # of them, the lowest outside the estimate's basin refined as starts of another minimum


def _fibonacci_sphere(k: int) -> np.ndarray:
    """k nearly evenly spread unit vectors (k, 3)."""
    i = np.arange(k) + 0.5
    z = 1.0 - 2.0 * i / k
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.column_stack((r * np.cos(phi), r * np.sin(phi), z))


def _so3_exp_rows(W: np.ndarray) -> np.ndarray:
    """Rotation matrices (k, 3, 3) of the rotation vectors W (k, 3) (Rodrigues)."""
    theta = np.linalg.norm(W, axis=1)
    K = -neg_skew_rows(W)  # [w]x of each row
    safe = np.maximum(theta, 1e-12)
    a = np.where(theta < 1e-12, 1.0, np.sin(safe) / safe)[:, None, None]
    b = np.where(theta < 1e-12, 0.5, (1.0 - np.cos(safe)) / safe**2)[:, None, None]
    return np.eye(3)[None] + a * K + b * (K @ K)


def _rotation_vectors(Rs: np.ndarray) -> np.ndarray:
    """Rotation vectors (k, 3) of rotations Rs (k, 3, 3) of less than 180 deg (the log map)."""
    c = np.clip(0.5 * (np.trace(Rs, axis1=1, axis2=2) - 1.0), -1.0, 1.0)
    theta = np.arccos(c)
    v = np.stack((Rs[:, 2, 1] - Rs[:, 1, 2], Rs[:, 0, 2] - Rs[:, 2, 0], Rs[:, 1, 0] - Rs[:, 0, 1]), axis=1)
    sin = np.sin(theta)
    scale = np.where(sin > 1e-9, theta / np.maximum(2.0 * sin, 1e-300), 0.5)
    return v * scale[:, None]


def _profile(model: SampsonModel, R: np.ndarray, ts: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """For each direction of t in ts (k, 3) (default: a grid of PROFILE_DIRECTIONS over the sphere), the
    rotation that fits the inliers' Sampson errors best with t held there (Gauss-Newton from R, numeric
    Jacobian): the profile of the cost over the direction of t. Returns (Rs (k, 3, 3), ts (k, 3))."""
    ts = _fibonacci_sphere(PROFILE_DIRECTIONS) if ts is None else ts
    Rs = np.repeat(R[None], len(ts), axis=0)
    h = 1e-6
    steps = [_so3_exp_rows(np.tile(h * e, (len(ts), 1))) for e in np.eye(3)]
    for _ in range(PROFILE_ITERATIONS):
        r0 = model.residuals_of(Rs, ts)  # (k, n)
        J = np.stack([(model.residuals_of(S @ Rs, ts) - r0) / h for S in steps], axis=2)  # (k, n, 3)
        A = np.einsum("kni,knj->kij", J, J) + 1e-9 * np.eye(3)[None]
        g = np.einsum("kni,kn->ki", J, r0)
        Rs = _so3_exp_rows(-np.linalg.solve(A, g[..., None])[..., 0]) @ Rs
    return Rs, ts


# Random minimal samples of the inliers whose essential matrices start the search for another minimum.
RIVAL_SAMPLES = 6


def _rival_minimum(
    m: Matched, inliers: np.ndarray, R: np.ndarray, t: np.ndarray, H: np.ndarray | None, cov: np.ndarray,
    s2: float, errors: Callable[[np.ndarray, np.ndarray], np.ndarray],
    errors_of: Callable[[np.ndarray, np.ndarray], np.ndarray], model_of: Callable[[np.ndarray], SampsonModel],
    gate: float, cfg: PoseConfig,
) -> tuple[str, float]:  # fmt: skip
    """('', inflation) or (why another pose explains the matches as well as (R, t), or better, 1.0);
    inflation >= 1: how many times the variance of (R, t)'s direction must be widened for its quadratic to rise
    no more than the profile at its bound.

    First the profile of the cost over the direction of t (`_profile`: for each direction of a grid, the
    best rotation for it) is scored as it is; then candidates outside (R, t)'s basin (`_starts`, and the
    profile's lowest points) that explain at least half as many matches are refined on the inliers of their
    own gate. At a short baseline the cost is flat along the direction of t, far from the quadratic its
    covariance assumes, and another minimum may lie in a basin narrower than the grid. The score of a pose is the
    truncated quadratic (MSAC) over all matches, sum min(e^2, gate^2) / s^2. A candidate beyond the
    confidence bound chi2_5(accept_confidence) of (R, t)'s covariance whose score is within that bound of
    (R, t)'s (or below it), and rises less than half of what the covariance's quadratic model predicts at
    that distance (a point of the same basin rises about as predicted), is another minimum the data
    cannot tell from this one (or a better one the robust search missed): the pose is not determined."""

    def score(R: np.ndarray, t: np.ndarray) -> float:
        e = errors(R, t)
        return float(np.sum(np.minimum(e, gate) ** 2)) / s2

    best = score(R, t)
    bound = chi2_quantile(cfg.accept_confidence, 5)
    info = np.linalg.inv(cov)
    B = tangent_basis(t)
    def distance(R2: np.ndarray, t2: np.ndarray) -> tuple[np.ndarray, float]:
        """Rotation vector from (R, t) and the squared Mahalanobis distance under its covariance."""
        w = rotation_vector(R2 @ R.T)
        d = np.concatenate((w, B.T @ (t2 - t)))
        return w, float(d @ info @ d)

    def profile_scores(ts: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The profile at the directions ts (`_profile`), with what the quadratic model predicts there and
        how much the score rises: (Rs, ts, predicted, rise)."""
        Rs, ts = _profile(model_of(inliers), R, ts)
        d = np.concatenate((_rotation_vectors(Rs @ R.T), (ts - t) @ B), axis=1)
        predicted = np.einsum("ki,ij,kj->k", d, info, d)
        return Rs, ts, predicted, np.sum(np.minimum(errors_of(Rs, ts), gate) ** 2, axis=1) / s2 - best

    # At the covariance's own bound, along the two axes of the direction's uncertainty (both ways), the
    # profile must rise as the quadratic says: where it rises less, the direction's variance is widened to
    # match (`inflation`), and where it rises less than half, the direction is not determined.
    lam, vec = np.linalg.eigh(0.5 * (cov[3:5, 3:5] + cov[3:5, 3:5].T))
    axes = [math.sqrt(bound * max(float(lam[i]), 0.0)) * vec[:, i] for i in (0, 1)]
    near = t[None] + np.stack([sign * a for a in axes for sign in (1.0, -1.0)]) @ B.T
    _, _, predicted_l, rise_l = profile_scores(near / np.linalg.norm(near, axis=1)[:, None])
    ratios = predicted_l / np.maximum(rise_l, 1e-9)
    k = int(np.argmax(ratios))
    if not ratios[k] < 2.0:
        return (
            f"the direction of t is not determined: at the bound of its covariance the fit rises by {rise_l[k]:.1f}, "
            f"not the {predicted_l[k]:.1f} the covariance predicts"
        ), 1.0
    inflation = max(1.0, float(ratios[k]))
    # the best rotation for each direction of a grid, scored as it is: where the cost is flatter than the
    # quadratic model says
    Rp, tp, predicted_p, rise_p = profile_scores(None)
    flat = np.nonzero((predicted_p > bound) & (rise_p < bound) & (rise_p < 0.5 * predicted_p))[0]
    if len(flat):
        k = int(flat[0])
        ang = math.degrees(math.acos(max(-1.0, min(1.0, float(tp[k] @ t)))))
        return (
            f"the direction of t is not determined: {ang:.0f} deg away (with the best rotation for it) fits the "
            f"matches nearly as well (score {rise_p[k]:+.0f}, bound {bound:.0f}; the covariance predicts {predicted_p[k]:.0f})"
        ), 1.0
    outside = np.nonzero(predicted_p > bound)[0]
    lowest = outside[np.argsort(rise_p[outside], kind="stable")[:PROFILE_STARTS]]
    profile = [(Rp[k], tp[k]) for k in lowest]
    # the lowest of the profile outside (R, t)'s basin start a full refinement too: a narrow basin of another
    # minimum lies between the grid's directions
    for R2, t2 in [*_starts(m, inliers, H, cfg), *profile]:
        if distance(R2, t2)[1] <= bound:
            continue  # starts in (R, t)'s own basin: it would refine back to it
        own = np.nonzero(errors(R2, t2) < gate)[0]
        if len(own) < max(6, len(inliers) // 2):
            continue  # explains too little to be a rival (most of the five-point solver's solutions)
        R2, t2, _, _ = refine(model_of(own), R2, t2, 2 * cfg.refine_iterations)
        w, predicted = distance(R2, t2)  # predicted: the rise the quadratic model of (R, t)'s minimum says
        rise = score(R2, t2) - best
        if predicted > bound and rise < bound and rise < 0.5 * predicted:
            rot = math.degrees(float(np.linalg.norm(w)))
            ang = math.degrees(math.acos(max(-1.0, min(1.0, float(t2 @ t)))))
            how = "better" if rise < 0 else "as well"
            return (
                f"another pose ({rot:.1f} deg of rotation, {ang:.0f} deg of direction away) fits the matches "
                f"{how} (score {rise:+.0f}, bound {bound:.0f}): ambiguous geometry"
            ), 1.0
    return "", inflation
