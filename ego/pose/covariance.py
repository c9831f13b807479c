"""The covariance of a refined pose from the information matrix of its robust cost, and the noise models
that make it calibrated.

Every estimator ends with least squares on the inliers that a hard gate selected, i.e. the M-estimator
with psi(x) = x 1{|x| < g} (a "skipped" mean). For Gaussian residuals of k dimensions with variance s^2
per component, its asymptotic covariance is s^2 (sum_i c_i J_i^T J_i)^-1 over the gated points, with
c_i = P(chi2_{k+2} < g_i^2 / s^2) / P(chi2_k < g_i^2 / s^2) (by Stein's lemma E[psi'] = E[psi^2] / s^2;
the points the gate dropped carry the 1 / P(inside) of the sum). The same c_i corrects the residual scale:
the gated residuals have mean square s^2 k c_i, not s^2 k. Without these two corrections a 1.5-sigma gate
(the essential matrix's) makes the covariance 1.8 times too small in sigma.

Residuals are "whitened": each point's residual (k,) is multiplied by the inverse Cholesky factor of its
covariance under the noise model (keypoints: `pixel_sigma * scale_factor ** octave` pixels per coordinate;
depth: sigma_z = a + b z^2 metres, `PoseConfig.depth_noise_a`, `depth_noise_b`), so that a point whose 3-D
position is poorly known (depth noise, far away) weighs as little as it says. s^2 is estimated from the
inliers and floored at 1 (the noise model's own variance): a pair that happens to fit better than the
keypoints are known to be located is not trusted beyond them.

Gauges: the essential matrix has rotation (3) + the tangent plane of the unit t (2) (`base._apply` with
unit_t); PnP and 3-D-3-D have the full 6-DoF (rotation vector of the left perturbation exp(w) R, then t).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ego.pose.base import (
    DEGENERATE,
    Outcome,
    PoseConfig,
    ResidualModel,
    neg_skew_rows,
    projection_jacobian,
    refine,
    skew,
    tangent_basis,
)
from ego.pose.chi2 import chi2_cdf, chi2_quantile


def truncation_factor(gate: np.ndarray | float, dof: int) -> np.ndarray:
    """E[|e|^2 | |e| < gate] / E[|e|^2] for e ~ N(0, I_dof): the share of the variance a hard gate (in noise
    units) keeps, which is also the efficiency of least squares on the gated points (module docstring)."""
    g2 = np.square(np.asarray(gate, float))
    inside = chi2_cdf(g2, dof)
    return np.where(inside > 1e-12, chi2_cdf(g2, dof + 2) / np.maximum(inside, 1e-300), 1e-6)


class WhitenedModel(ResidualModel):
    """A residual model's residuals (n, k) multiplied by per-point whitening matrices W (n, k, k)."""

    def __init__(self, model: ResidualModel, W: np.ndarray) -> None:
        self.model, self.W = model, W
        self.unit_t = model.unit_t

    def residual(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        r = self.model.residual(R, t)
        return np.einsum("nij,nj->ni", self.W, r)

    def jacobian(self, R: np.ndarray, t: np.ndarray, r0: np.ndarray) -> np.ndarray:
        return self.W @ self.model.jacobian(R, t, r0)


def whitening(cov: np.ndarray) -> np.ndarray:
    """Inverse Cholesky factors (n, k, k) of covariances (n, k, k): W with W cov W^T = I (lower triangular).

    For k = 2 and 3 (the estimators' residuals) in closed form, elementwise over the n points (numpy's batched
    Cholesky and inverse of 3 x 3 matrices cost more than the arithmetic); LinAlgError, as numpy's, when a
    covariance is not positive definite."""
    k = cov.shape[-1]
    c = cov + 1e-18 * np.eye(k)
    if k not in (2, 3) or len(c) == 0:
        return np.linalg.inv(np.linalg.cholesky(c))
    with np.errstate(invalid="ignore", divide="ignore"):
        l11 = np.sqrt(c[:, 0, 0])
        l21 = c[:, 1, 0] / l11
        l22 = np.sqrt(c[:, 1, 1] - l21 * l21)
        W = np.zeros_like(c)
        W[:, 0, 0] = 1.0 / l11
        W[:, 1, 1] = 1.0 / l22
        W[:, 1, 0] = -l21 / (l11 * l22)
        if k == 3:
            l31 = c[:, 2, 0] / l11
            l32 = (c[:, 2, 1] - l31 * l21) / l22
            l33 = np.sqrt(c[:, 2, 2] - l31 * l31 - l32 * l32)
            W[:, 2, 2] = 1.0 / l33
            W[:, 2, 1] = -l32 / (l22 * l33)
            W[:, 2, 0] = (l32 * l21 - l31 * l22) / (l11 * l22 * l33)
    if not np.all(np.isfinite(W)):
        return np.linalg.inv(np.linalg.cholesky(c))  # raises for what is not positive definite
    return W


def depth_sigma(z: np.ndarray, a: float, b: float) -> np.ndarray:
    """Depth noise sigma_z = a + b z^2 (m) of z-depths z (m)."""
    return a + b * z * z


def pnp_noise(
    xs: np.ndarray, z: np.ndarray, R: np.ndarray, t: np.ndarray, ns: np.ndarray, nd: np.ndarray, sz: np.ndarray
) -> np.ndarray:
    """Covariance (n, 2, 2) of the reprojection error pi(R X + t) - u_d of X = z [xs, 1] (normalized units).

    xs (n, 2): source keypoints, z (n,) their depth (m); ns, nd (n,): keypoint noise of the source and of
    the destination image (normalized units, per coordinate); sz (n,): depth noise (m)."""
    xh = np.column_stack((xs, np.ones(len(xs))))
    P = (z[:, None] * xh) @ R.T + t
    JR = projection_jacobian(P) @ R  # (n, 2, 3): d pi / d X
    lateral = JR[:, :, :2] * (z * ns)[:, None, None]  # d/d(xs) scaled by its noise
    along = JR @ xh[:, :, None] * sz[:, None, None]  # d/dz scaled by its noise, (n, 2, 1)
    cov = lateral @ lateral.transpose(0, 2, 1) + along @ along.transpose(0, 2, 1)
    cov[:, 0, 0] += nd**2
    cov[:, 1, 1] += nd**2
    return cov


class RigidModel(ResidualModel):
    """3-D residual R X_A + t - X_B (n, 3) of two back-projected depth points (metres), with the Jacobian
    of the update of `base._apply` (left rotation vector, then t)."""

    def __init__(self, XA: np.ndarray, XB: np.ndarray) -> None:
        self.XA, self.XB = XA, XB

    def residual(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        return self.XA @ R.T + t - self.XB

    def jacobian(self, R: np.ndarray, t: np.ndarray, r0: np.ndarray) -> np.ndarray:
        RX = self.XA @ R.T
        return np.concatenate((neg_skew_rows(RX), np.broadcast_to(np.eye(3), (len(RX), 3, 3))), axis=2)


def point_noise(x: np.ndarray, z: np.ndarray, nk: np.ndarray, sz: np.ndarray) -> np.ndarray:
    """Covariance (n, 3, 3) of back-projected points z [x, 1] (m) from keypoint noise nk (normalized units,
    per coordinate) and depth noise sz (m): across the ray z^2 nk^2, along it sz^2."""
    xh = np.column_stack((x, np.ones(len(x))))
    cov = (sz**2)[:, None, None] * (xh[:, :, None] * xh[:, None, :])
    cov[:, 0, 0] += (z * nk) ** 2
    cov[:, 1, 1] += (z * nk) ** 2
    return cov


def rigid_noise(cov_a: np.ndarray, cov_b: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Covariance (n, 3, 3) of R X_A + t - X_B: R cov(X_A) R^T + cov(X_B), from the `point_noise` of each.

    This residual is linear in every measurement but the back-projection, so its covariance is right to
    first order also where the two views nearly coincide (unlike the pair of reprojection errors, whose
    keypoint terms cancel to first order and leave a direction in which only the neglected second order
    is left)."""
    n = len(cov_a)
    # R cov R^T for every point as two (3n, 3) x (3, 3) products (batched 3x3 products are slow in numpy)
    half = (cov_a.reshape(3 * n, 3) @ R.T).reshape(n, 3, 3)  # cov R^T
    rotated = (half.transpose(0, 2, 1).reshape(3 * n, 3) @ R.T).reshape(n, 3, 3)  # (R cov R^T)^T
    return rotated + cov_b


def pose_covariance(
    J: np.ndarray, r: np.ndarray, gates: np.ndarray, min_variance: float = 1.0
) -> tuple[np.ndarray, float] | None:
    """Covariance (p, p) of the refined pose in the model's local parameters, and the residual variance s^2.

    J (n, k, p), r (n, k): whitened Jacobian and residuals of the gated inliers at the solution; gates (n,):
    the gate each point passed, in the same (whitened) noise units. s^2 solves sum |r|^2 = s^2 k sum c_i
    (module docstring), with the degrees of freedom the fit used (n k - p) and floored at `min_variance`.
    None when the information matrix is singular (the inliers do not fix every parameter)."""
    n, k, p = J.shape
    if n * k <= p:
        return None
    rss = float(np.sum(r * r)) * n * k / (n * k - p)
    Ai = np.einsum("nkp,nkq->npq", J, J)
    s2 = 1.0
    c = np.ones(n)
    for _ in range(8):
        c = truncation_factor(gates / math.sqrt(s2), k)
        new = max(min_variance, rss / (k * float(np.sum(c))))
        done = abs(new - s2) <= 1e-3 * s2
        s2 = new
        if done:
            break
    H = np.einsum("n,npq->pq", c, Ai)
    if not np.all(np.isfinite(H)) or np.linalg.cond(H) > 1e12:
        return None
    return s2 * np.linalg.inv(H), s2


def angle_sigma_deg(cov: np.ndarray) -> float:
    """RMS angle (deg) of a small rotation or direction error with covariance cov (radians^2):
    sqrt(trace). About 61-68 % of errors lie within it and 95-99 % within twice it, depending on its shape."""
    return math.degrees(math.sqrt(max(float(np.trace(cov)), 0.0)))


def invert_covariance(cov: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Covariance (6, 6) of the inverse pose (R^T, -R^T t) from that of (R, t), both in the parameters of
    `base._apply` (left rotation vector, then t)."""
    M = np.zeros((6, 6))
    M[:3, :3] = -R.T
    M[3:, :3] = -R.T @ skew(t)
    M[3:, 3:] = -R.T
    return M @ cov @ M.T


def direction_sigma_deg(cov_t: np.ndarray, t: np.ndarray) -> float:
    """RMS angle (deg) of the direction of t (3,) given the covariance (3, 3) of t."""
    nt = float(np.linalg.norm(t))
    if nt == 0:
        return math.inf
    B = tangent_basis(t / nt)
    return angle_sigma_deg(B.T @ cov_t @ B / nt**2)


def unit_t_covariance(cov5: np.ndarray, t: np.ndarray, scale: float, scale_var: float) -> np.ndarray:
    """Covariance (6, 6) of (rotation, metric t = scale * t) from the (5, 5) one of (rotation, unit t
    tangent) and the variance of the scale (m^2, independent of the rest to first order)."""
    B = tangent_basis(t)
    M = np.zeros((6, 5))
    M[:3, :3] = np.eye(3)
    M[3:, 3:] = scale * B
    out = M @ cov5 @ M.T
    out[3:, 3:] += scale_var * np.outer(t, t)
    return out


def gate_for(dof: int, gate_2d: float) -> float:
    """The gate (noise units) of a dof-dimensional error that keeps the same share of true inliers as
    `gate_2d` keeps of a 2-D one."""
    return math.sqrt(chi2_quantile(float(chi2_cdf(gate_2d**2, 2)), dof))


def mahalanobis(r: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """sqrt(r_i^T cov_i^-1 r_i) of residuals r (n, k) with covariances cov (n, k, k); inf for all when one is
    not positive definite."""
    try:
        W = whitening(cov)  # |W r|^2 = r^T cov^-1 r
    except np.linalg.LinAlgError:
        return np.full(len(r), np.inf)
    wr = np.einsum("nij,nj->ni", W, r)
    return np.sqrt(np.sum(wr * wr, 1))


def metric_quality(
    out: Outcome,
    model: ResidualModel,
    noise: Callable[[np.ndarray, np.ndarray], np.ndarray],
    residual_px: Callable[[np.ndarray, np.ndarray], float],
    gate: float,
    R: np.ndarray,
    t: np.ndarray,
    cfg: PoseConfig,
    invert: bool = False,
) -> Outcome:
    """Final refinement (whitened least squares) and calibrated covariance of a metric pose on its inliers.

    model: the inliers' residuals (unit weights); noise(R, t): their covariances (n, k, k) in the same
    units under the noise model; residual_px(R, t): the RMS reprojection error (pixels) to report; gate:
    the Mahalanobis gate the inliers passed (noise units).
    `invert` when (R, t) maps B to A (the result is given A -> B)."""
    wm = WhitenedModel(model, whitening(noise(R, t)))
    R, t, r, J = refine(wm, R, t, cfg.refine_iterations)
    out.R, out.t = (R.T, -R.T @ t) if invert else (R, t)
    out.scale_known = True
    out.residual_px = residual_px(R, t)
    fit = pose_covariance(J, r, np.full(len(r), gate))
    if fit is None:
        out.reason = DEGENERATE
        out.detail = "the refinement is singular: the inliers do not constrain all 6 degrees of freedom"
        return out
    cov, s2 = fit
    if invert:
        cov = invert_covariance(cov, R, t)
    out.cov, out.noise_sigma = cov, math.sqrt(s2)
    out.rot_sigma = angle_sigma_deg(cov[:3, :3])
    out.trans_sigma = math.sqrt(max(float(np.trace(cov[3:, 3:])), 0.0))
    out.dir_sigma = direction_sigma_deg(cov[3:, 3:], out.t)
    return out


def error_bound(cov: np.ndarray, confidence: float) -> float:
    """A bound (in the units of cov, e.g. radians) that a Gaussian error of covariance cov (k, k) exceeds
    with probability at most 1 - confidence: sqrt(largest eigenvalue * chi2_k quantile). NaN when cov is
    not finite."""
    if not np.all(np.isfinite(cov)):
        return math.nan
    lam = float(np.max(np.linalg.eigvalsh(0.5 * (cov + cov.T))))
    return math.sqrt(max(lam, 0.0) * chi2_quantile(confidence, len(cov)))
