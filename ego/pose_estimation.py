"""Relative pose of two cameras from their ORB features: pure functions of arrays.

Convention: the pose (R, t) maps points of camera A to camera B, X_B = R X_A + t, which is what
`cv2.recoverPose(E, pts_A, pts_B)` estimates. Camera frames are OpenCV's (x right, y down, z forward),
metres. The ego, as camera A, brings the other camera's points into its own frame as X_A = R^T (X_B - t).

Methods (`estimate_pose(a, b, method=...)`):

* "paper": the paper's pipeline as published: brute-force Hamming kNN, ratio 0.7, essential matrix with
  OpenCV's RANSAC (1 px), recoverPose with the cheirality check, scale = median of depth / triangulated
  depth. It only refuses when it cannot produce an answer: it has no reliability check of its own.
* "essential": the same idea made robust: one-to-one matches, MAGSAC++ (USAC) essential matrix,
  Levenberg-Marquardt refinement of the Sampson error of the inliers, and metric scale (when depth is
  known on either side) from the reprojection of the depth points along the recovered direction, which is
  not biased the way depth / triangulated depth is at short baselines.
* "pnp": depth on one side: 3-D points from that camera's depth against the other camera's keypoints,
  RANSAC P3P, then refinement of the reprojection error on the inliers.
* "rigid3d": depth on both sides: RANSAC over 3-point rigid alignments (Kabsch), inliers by the
  reprojection error in both images, refinement of the symmetric reprojection error on the inliers (which
  weighs each depth by how well it is observed, unlike a plain 3-D least-squares fit).
* "auto" (the default) picks by the data, never by trying several and keeping the best (which would turn
  refusals into chance acceptances): rigid3d if enough matches have depth on both sides, else pnp if
  enough have depth on one side, else essential.

Every result carries its quality (matches, inliers, residual, bootstrap uncertainty of rotation and
translation) and a status: "ok", or "refused" with a reason key when the pair cannot give a reliable pose.
Keypoint noise is modelled as `pixel_sigma * scale_factor ** octave` (ORB pyramid level); inlier gates,
weights and the refusal thresholds are all expressed in that unit, not tuned to any data set.

Euler angles: `rpy_deg` follows the project's convention (`shared.geometry`, and the `rpy_deg` of a
configured pose): roll, pitch, yaw in degrees of R itself with R = Rz(yaw) Ry(pitch) Rx(roll) about the
OpenCV camera axes, so `coop pose` output can be pasted into a configuration unchanged. Note that in
camera axes a level camera's pan is about y (the pitch slot). `body_rpy_deg` gives the vehicle reading:
camera B's orientation relative to A in A's body frame (x forward, y left, z up), positive yaw = B turned
left of A, which is how the paper's IMU-based figures (yaw 19 deg) read.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from shared.geometry import euler_to_matrix, matrix_to_euler, rotation_angle_deg
from shared.wire import Features, Intrinsics

METHODS = ("auto", "rigid3d", "pnp", "essential", "paper")
DEFAULT_METHOD = "auto"
MATCHERS = ("bf", "flann")
ESSENTIAL_ESTIMATORS = {"ransac": cv2.RANSAC, "magsac": cv2.USAC_MAGSAC, "accurate": cv2.USAC_ACCURATE}

# Reason keys of a refusal (stable: the registry counts them).
TOO_FEW_FEATURES = "too_few_features"
NO_OVERLAP = "no_overlap"
NO_DEPTH = "no_depth"
TOO_FEW_INLIERS = "too_few_inliers"
LOW_PARALLAX = "low_parallax"
DEGENERATE = "degenerate_geometry"
UNCERTAIN_ROTATION = "uncertain_rotation"
UNCERTAIN_TRANSLATION = "uncertain_translation"
SOLVER_FAILED = "solver_failed"

# Iterations of each refine-then-regate round before the final refinement (which runs to convergence).
_ROUND_ITERATIONS = 4

# Camera (x right, y down, z forward) to body (x forward, y left, z up): v_body = _CAM_TO_BODY @ v_cam.
_CAM_TO_BODY = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class PoseConfig:
    """Parameters of the estimators. Thresholds derive from the keypoint noise model, see each field."""

    ratio: float = 0.7  # nearest-neighbour distance ratio (the paper's)
    matcher: str = "bf"  # "bf" (brute-force Hamming) or "flann" (FLANN-LSH)
    one_to_one: bool = True  # drop all but the best of several A keypoints matched to one B keypoint
    essential_estimator: str = "magsac"  # "ransac", "magsac" (USAC_MAGSAC) or "accurate" (USAC_ACCURATE)
    pixel_sigma: float = 1.0  # keypoint localisation noise at pyramid level 0, pixels
    gate_sigmas: float = 2.5  # inlier gate, in units of the keypoint noise (about 2.5 sigma of a 2-D error)
    essential_gate_sigmas: float = 1.5  # the same for the (1-D) Sampson distance of the essential matrix
    max_noise_scale: float = 4.0  # gates widen with the measured keypoint noise, up to this times the model
    confidence: float = 0.999  # RANSAC success probability
    max_iterations: int = 2000  # RANSAC hypotheses at most
    min_features: int = 20  # keypoints per image below which nothing is attempted
    min_inliers: int = 15  # floor on the inlier count; the chance level below may raise it
    chance_factor: float = 3.0  # inliers must exceed this times what a wrong model collects by chance
    max_rotation_sigma_deg: float = 1.0  # bootstrap 1-sigma; 5 sigma = the 5 degree bound of the issue
    max_translation_sigma_m: float = 0.05  # bootstrap 1-sigma of metric t
    max_translation_dir_sigma_deg: float = 2.0  # bootstrap 1-sigma of the direction of t (scale unknown)
    min_parallax_sigmas: float = 20.0  # essential: median parallax >= 20 noise units (1/20 rad ~ 3 deg)
    max_homography_fraction: float = 0.9  # essential: a homography explaining this share means degenerate
    bootstrap_samples: int = 64  # linearized bootstrap replicates (pnp, rigid3d, scale)
    essential_replicas: int = 16  # full re-estimations of the essential matrix on resampled inliers
    seed: int = 0
    refine_iterations: int = 10  # final Levenberg-Marquardt iterations at most


@dataclass(frozen=True, eq=False)
class PoseResult:
    """A relative pose with its quality, or a refusal.

    R: (3, 3), t: (3,) with X_B = R X_A + t; t in metres when scale_known, else unit length. Both None
    when refused (a refused pose must not be used); `candidate_R`, `candidate_t` keep what the estimator
    had computed when it refused, for diagnostics only.
    rpy_deg: (3,) roll, pitch, yaw of R, degrees, R = Rz(yaw) Ry(pitch) Rx(roll) (module docstring);
    None when refused. `body_rpy_deg(R)` gives the vehicle-style reading.
    residual_px: RMS over inliers of the reprojection error (pnp, rigid3d: both images) or the Sampson
    distance (essential, paper), pixels. rotation_sigma_deg, translation_sigma_m (NaN when the scale is
    unknown), translation_dir_sigma_deg: bootstrap (resampling the inliers) 1-sigma uncertainties.
    parallax_deg: median angle between the rotation-compensated rays of the inliers.
    stage_ms: time of each stage; time_ms: their total, from features to pose.
    """

    status: str
    reason: str
    detail: str
    method: str
    R: np.ndarray | None
    t: np.ndarray | None
    scale_known: bool
    rpy_deg: np.ndarray | None
    features_a: int
    features_b: int
    matches: int
    inliers: int
    residual_px: float = math.nan
    rotation_sigma_deg: float = math.nan
    translation_sigma_m: float = math.nan
    translation_dir_sigma_deg: float = math.nan
    parallax_deg: float = math.nan
    candidate_R: np.ndarray | None = None
    candidate_t: np.ndarray | None = None
    stage_ms: dict[str, float] = field(default_factory=dict)
    time_ms: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: the keys of `coop pose --json` plus the quality figures; NaN becomes None."""

        def num(x: float) -> float | None:
            return None if not math.isfinite(x) else round(float(x), 6)

        def arr(a: np.ndarray | None) -> Any:
            return (
                None
                if a is None
                else [[num(v) for v in row] for row in a]
                if a.ndim == 2
                else [num(v) for v in a]
            )

        return {
            "status": self.status,
            "reason": self.reason,
            "detail": self.detail,
            "method": self.method,
            "R": arr(self.R),
            "t": arr(self.t),
            "scale_known": self.scale_known,
            "rpy_deg": arr(self.rpy_deg),
            "body_rpy_deg": None if self.R is None else arr(body_rpy_deg(self.R)),
            "features_a": self.features_a,
            "features_b": self.features_b,
            "matches": self.matches,
            "inliers": self.inliers,
            "residual_px": num(self.residual_px),
            "rotation_sigma_deg": num(self.rotation_sigma_deg),
            "translation_sigma_m": num(self.translation_sigma_m),
            "translation_dir_sigma_deg": num(self.translation_dir_sigma_deg),
            "parallax_deg": num(self.parallax_deg),
            "stage_ms": {k: round(v, 3) for k, v in self.stage_ms.items()},
            "time_ms": round(self.time_ms, 3),
        }


# --------------------------------------------------------------------------------------------------
# Rotations, Euler angles and error metrics


def skew(v: np.ndarray) -> np.ndarray:
    """[v]x, (3, 3), such that skew(v) @ w = cross(v, w)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of the rotation vector w (3,), radians (Rodrigues)."""
    theta = float(np.linalg.norm(w))
    k = skew(w)
    if theta < 1e-12:
        return np.eye(3) + k
    return np.eye(3) + math.sin(theta) / theta * k + (1 - math.cos(theta)) / theta**2 * (k @ k)


def body_rpy_deg(R: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (degrees) of camera B relative to camera A in A's body frame, for X_B = R X_A + t.

    Camera B's orientation in camera A's (OpenCV) frame is R^T; in the body frame (x forward, y left,
    z up) it is C R^T C^T, decomposed as Rz(yaw) Ry(pitch) Rx(roll). Positive yaw: B turned left of A.
    """
    return matrix_to_euler(_CAM_TO_BODY @ R.T @ _CAM_TO_BODY.T)


def rotation_from_body_rpy_deg(rpy_deg: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    """Inverse of `body_rpy_deg`: the R of X_B = R X_A + t for camera B at `rpy_deg` relative to A."""
    return (_CAM_TO_BODY.T @ euler_to_matrix(np.asarray(rpy_deg, float)) @ _CAM_TO_BODY).T


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle of R_est^T R_gt, degrees: arccos((tr(R_est^T R_gt) - 1) / 2)."""
    return rotation_angle_deg(R_est, R_gt)


def translation_direction_error_deg(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Angle between the directions of t_est and t_gt, degrees (NaN if either is zero)."""
    ne, ng = float(np.linalg.norm(t_est)), float(np.linalg.norm(t_gt))
    if ne == 0 or ng == 0:
        return math.nan
    c = float(t_est @ t_gt) / (ne * ng)
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


# --------------------------------------------------------------------------------------------------
# Matching and keypoint geometry


def match_descriptors(
    desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = 0.7, matcher: str = "bf", one_to_one: bool = True
) -> np.ndarray:
    """Ratio-test kNN (k=2) matches of binary descriptors (N, 32) uint8; returns (M, 2) int64 indices (a, b).

    matcher "bf" is brute-force Hamming, "flann" FLANN with LSH (approximate). one_to_one keeps only the
    closest of several A descriptors matched to the same B descriptor.
    """
    if matcher not in MATCHERS:
        raise ValueError(f"matcher must be one of {MATCHERS}, got {matcher!r}")
    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros((0, 2), np.int64)
    if matcher == "bf":
        m: Any = cv2.BFMatcher(cv2.NORM_HAMMING)
    else:
        # FLANN_INDEX_LSH = 6; 6 tables of 12-bit keys with multi-probe 1 is the usual ORB setting.
        m = cv2.FlannBasedMatcher(
            {"algorithm": 6, "table_number": 6, "key_size": 12, "multi_probe_level": 1}, {"checks": 50}
        )
    knn = m.knnMatch(desc_a, desc_b, k=2)
    rows = [
        (p[0].queryIdx, p[0].trainIdx, p[0].distance)
        for p in knn
        if len(p) == 2 and p[0].distance < ratio * p[1].distance
    ]
    if not rows:
        return np.zeros((0, 2), np.int64)
    arr = np.array(rows)
    if one_to_one:
        order = np.lexsort((arr[:, 2], arr[:, 1]))  # by b index, then distance
        arr = arr[order]
        first = np.ones(len(arr), bool)
        first[1:] = arr[1:, 1] != arr[:-1, 1]
        arr = arr[first]
        arr = arr[np.argsort(arr[:, 0], kind="stable")]
    return arr[:, :2].astype(np.int64)


def undistort_keypoints(keypoints: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Normalized image coordinates (N, 2) (z = 1 plane, OpenCV camera frame) of raw pixel keypoints (N, 2)."""
    if len(keypoints) == 0:
        return np.zeros((0, 2))
    pts = np.asarray(keypoints, np.float64).reshape(-1, 1, 2)
    if intrinsics.has_distortion:
        # 20 iterations: OpenCV's default 5 leaves ~0.1 px of error for strong (Kinect-like) distortion.
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-10)
        out = cv2.undistortPoints(
            pts, intrinsics.matrix, np.asarray(intrinsics.dist), R=np.eye(3), P=np.eye(3), criteria=crit
        )
        return np.asarray(out, np.float64).reshape(-1, 2)
    k = intrinsics
    p = pts.reshape(-1, 2)
    return np.column_stack(((p[:, 0] - k.cx) / k.fx, (p[:, 1] - k.cy) / k.fy))


def backproject(normalized: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """3-D points (N, 3) in the camera frame, metres, from normalized coordinates (N, 2) and z-depth (N,)."""
    return np.column_stack((normalized * depth[:, None], depth))


def _project(P: np.ndarray) -> np.ndarray:
    z = np.where(P[..., 2:3] > 1e-9, P[..., 2:3], 1e-9)
    return P[..., :2] / z


# --------------------------------------------------------------------------------------------------
# Shared machinery: matched data, refinement, bootstrap


@dataclass
class _Matched:
    ua: np.ndarray  # (M, 2) normalized, camera A
    ub: np.ndarray
    za: np.ndarray  # (M,) depth metres, 0 = unknown
    zb: np.ndarray
    sa: np.ndarray  # (M,) keypoint noise, pixels
    sb: np.ndarray
    fa: float  # focal length, pixels (normalized error -> pixels)
    fb: float
    area_a: float  # image area, pixels^2
    area_b: float
    diag: float  # mean image diagonal, pixels


def _prepare(a: Features, b: Features, matches: np.ndarray, cfg: PoseConfig) -> _Matched:
    ia, ib = matches[:, 0], matches[:, 1]
    za = a.depth[ia].astype(np.float64) if a.depth is not None else np.zeros(len(ia))
    zb = b.depth[ib].astype(np.float64) if b.depth is not None else np.zeros(len(ib))
    wa, ha = a.image_size
    wb, hb = b.image_size
    return _Matched(
        ua=undistort_keypoints(a.keypoints[ia], a.intrinsics),
        ub=undistort_keypoints(b.keypoints[ib], b.intrinsics),
        za=za,
        zb=zb,
        sa=cfg.pixel_sigma * a.scale_factor ** a.octaves[ia].astype(np.float64),
        sb=cfg.pixel_sigma * b.scale_factor ** b.octaves[ib].astype(np.float64),
        fa=a.intrinsics.focal,
        fb=b.intrinsics.focal,
        area_a=float(wa * ha),
        area_b=float(wb * hb),
        diag=0.5 * (math.hypot(wa, ha) + math.hypot(wb, hb)),
    )


def _tangent_basis(t: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane orthogonal to unit vector t."""
    x, y, z = float(t[0]), float(t[1]), float(t[2])
    # e1 = t x helper with helper the x or y axis, whichever is further from t (np.cross is slow for 3-vectors)
    e1 = np.array([0.0, z, -y]) if abs(x) < 0.9 else np.array([-z, 0.0, x])
    e1 /= math.sqrt(float(e1 @ e1))
    a, b, c = e1
    return np.array([[a, y * c - z * b], [b, z * a - x * c], [c, x * b - y * a]])


def _apply(R: np.ndarray, t: np.ndarray, d: np.ndarray, unit_t: bool) -> tuple[np.ndarray, np.ndarray]:
    """Local update: R <- exp(d[:3]) R; t <- t + d[3:6], or for a unit t a step in its tangent plane."""
    R2 = so3_exp(d[:3]) @ R
    if unit_t:
        t2 = t + _tangent_basis(t) @ d[3:5]
        return R2, t2 / np.linalg.norm(t2)
    return R2, t + d[3:6]


def _neg_skew_rows(q: np.ndarray) -> np.ndarray:
    """-[q]x for each row of q (n, 3), as (n, 3, 3): d(exp(w) q)/dw at w = 0."""
    z = np.zeros(len(q))
    return np.stack(
        (
            np.stack((z, q[:, 2], -q[:, 1]), -1),
            np.stack((-q[:, 2], z, q[:, 0]), -1),
            np.stack((q[:, 1], -q[:, 0], z), -1),
        ),
        1,
    )


def _projection_jacobian(P: np.ndarray) -> np.ndarray:
    """d(x/z, y/z)/dP, (n, 2, 3), for points P (n, 3) in front of the camera."""
    z = np.maximum(P[:, 2], 1e-9)
    iz = 1.0 / z
    zero = np.zeros(len(P))
    return np.stack(
        (np.stack((iz, zero, -P[:, 0] * iz * iz), -1), np.stack((zero, iz, -P[:, 1] * iz * iz), -1)), 1
    )


class _Model:
    """Weighted residuals (n, k) of n points as a function of the pose, and their Jacobian (n, k, p)
    with respect to the local update of `_apply` (numerical unless a subclass gives it in closed form)."""

    unit_t = False

    def residual(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def jacobian(self, R: np.ndarray, t: np.ndarray, r0: np.ndarray) -> np.ndarray:
        p = 5 if self.unit_t else 6
        h = 1e-7
        cols = []
        for j in range(p):
            d = np.zeros(p)
            d[j] = h
            cols.append((self.residual(*_apply(R, t, d, self.unit_t)) - r0) / h)
        return np.stack(cols, axis=-1)


class _PnPModel(_Model):
    """Reprojection error in the destination image of 3-D points X of the source camera, X_dst = R X + t.

    X (n, 3) metres; u (n, 2) normalized coordinates; weights f / sigma (n,) turn errors into noise units."""

    def __init__(self, X: np.ndarray, u: np.ndarray, w: np.ndarray) -> None:
        self.X, self.u, self.w = X, u, w[:, None]

    def residual(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        return (_project(self.X @ R.T + t) - self.u) * self.w

    def jacobian(self, R: np.ndarray, t: np.ndarray, r0: np.ndarray) -> np.ndarray:
        RX = self.X @ R.T
        dP = np.concatenate((_neg_skew_rows(RX), np.broadcast_to(np.eye(3), (len(RX), 3, 3))), axis=2)
        return _projection_jacobian(RX + t) @ dP * self.w[:, :, None]


class _SymmetricModel(_Model):
    """Reprojection errors of A's depth points in B and of B's depth points in A (n, 4), noise units."""

    def __init__(
        self, XA: np.ndarray, ua: np.ndarray, wa: np.ndarray, XB: np.ndarray, ub: np.ndarray, wb: np.ndarray
    ) -> None:
        self.to_b = _PnPModel(XA, ub, wb)
        self.XB, self.ua, self.wa = XB, ua, wa[:, None]

    def residual(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        ea = (_project((self.XB - t) @ R) - self.ua) * self.wa
        return np.concatenate((self.to_b.residual(R, t), ea), axis=1)

    def jacobian(self, R: np.ndarray, t: np.ndarray, r0: np.ndarray) -> np.ndarray:
        D = self.XB - t
        Q = D @ R  # R^T (X_B - t), per row
        # dQ/dw = R^T [X_B - t]x, dQ/dt = -R^T
        dQw = R.T[None] @ -_neg_skew_rows(D)
        dQ = np.concatenate((dQw, np.broadcast_to(-R.T, (len(Q), 3, 3))), axis=2)
        ja = _projection_jacobian(Q) @ dQ * self.wa[:, :, None]
        return np.concatenate((self.to_b.jacobian(R, t, r0), ja), axis=1)


class _SampsonModel(_Model):
    """Sampson distance (n, 1) of the epipolar constraint x_B^T [t]x R x_A = 0 for a unit t, noise units."""

    unit_t = True

    def __init__(self, ua: np.ndarray, ub: np.ndarray, w: np.ndarray) -> None:
        self.xa = np.column_stack((ua, np.ones(len(ua))))
        self.xb = np.column_stack((ub, np.ones(len(ub))))
        self.w = w

    def residual(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        E = skew(t) @ R
        Ex = self.xa @ E.T
        Etx = self.xb @ E
        num = np.sum(self.xb * Ex, 1)
        den = np.sqrt(Ex[:, 0] ** 2 + Ex[:, 1] ** 2 + Etx[:, 0] ** 2 + Etx[:, 1] ** 2) + 1e-15
        return (num / den * self.w)[:, None]


def _refine(
    model: _Model, R: np.ndarray, t: np.ndarray, iterations: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on the model's residuals; returns R, t, residuals (n, k), Jacobian (n, k, p)."""
    r = model.residual(R, t)
    cost = float(np.sum(r * r))
    lam = 1e-4
    J = model.jacobian(R, t, r)
    for _ in range(iterations):
        Jf = J.reshape(-1, J.shape[-1])
        A = Jf.T @ Jf
        g = Jf.T @ r.reshape(-1)
        try:
            d = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
        except np.linalg.LinAlgError:
            break
        R2, t2 = _apply(R, t, d, model.unit_t)
        r2 = model.residual(R2, t2)
        cost2 = float(np.sum(r2 * r2))
        if cost2 <= cost:
            small = cost - cost2 <= 1e-6 * cost or float(np.max(np.abs(d))) < 1e-10
            R, t, r, cost, lam = R2, t2, r2, cost2, max(lam * 0.1, 1e-9)
            J = model.jacobian(R, t, r)
            if small:
                break
        else:
            lam *= 10.0
            if lam > 1e6:
                break
    return R, t, r, J


def _bootstrap(J: np.ndarray, r: np.ndarray, samples: int, seed: int) -> np.ndarray | None:
    """Parameter deviations (samples, p) of the one-step (linearized) Poisson bootstrap over the points.

    Each replicate reweights the points by Poisson(1) counts and takes the Gauss-Newton step from the
    refined solution; the spread of those steps is the spread of the refined estimate under resampling
    of the inliers, to first order. Returns None when the normal equations are singular (degenerate).
    """
    n, _, p = J.shape
    Jt = J.transpose(0, 2, 1)
    Ai = (Jt @ J).reshape(n, p * p)
    gi = (Jt @ r[:, :, None])[:, :, 0]
    full = Ai.sum(0).reshape(p, p)
    if not np.all(np.isfinite(full)) or np.linalg.cond(full) > 1e12:
        return None
    W = np.random.default_rng(seed).poisson(1.0, (samples, n)).astype(np.float64)
    # einsum, not W @ Ai: a BLAS call of this size goes multi-threaded and stalls on a busy machine.
    A = np.einsum("bn,nq->bq", W, Ai).reshape(samples, p, p)
    g = np.einsum("bn,nq->bq", W, gi)
    try:
        return -np.linalg.solve(A, g[..., None])[..., 0]
    except np.linalg.LinAlgError:
        return None


def _so3_exp_batch(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) of rotation vectors w (n, 3), radians."""
    theta = np.linalg.norm(w, axis=1)
    k = -_neg_skew_rows(w)
    small = theta < 1e-12
    th = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(th) / th)[:, None, None]
    b = np.where(small, 0.5, (1 - np.cos(th)) / th**2)[:, None, None]
    return np.eye(3)[None] + a * k + b * (k @ k)


def _spread(
    Rs: np.ndarray, ts: np.ndarray, R0: np.ndarray, t0: np.ndarray, unit_t: bool
) -> tuple[float, float, float]:
    """RMS deviation of replicate poses Rs (n, 3, 3), ts (n, 3) from (R0, t0): rotation (deg), metric
    translation (m, NaN if unit_t) and direction of t (deg). NaNs when there are no replicates."""
    if len(Rs) == 0:
        return math.nan, math.nan, math.nan
    c = (np.trace(np.swapaxes(Rs, 1, 2) @ R0, axis1=1, axis2=2) - 1.0) / 2.0
    rot = np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
    trans = np.linalg.norm(ts - t0, axis=1)
    n0 = float(np.linalg.norm(t0))
    nt = np.linalg.norm(ts, axis=1)
    cosd = (ts @ t0) / np.maximum(nt * n0, 1e-300)
    dirs = np.degrees(np.arccos(np.clip(cosd, -1.0, 1.0)))

    def rms(v: np.ndarray) -> float:
        return math.sqrt(float(np.mean(np.square(v))))

    return rms(rot), (math.nan if unit_t else rms(trans)), rms(dirs)


def _linear_replicas(
    deltas: np.ndarray, R: np.ndarray, t: np.ndarray, invert: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Bootstrap replicate poses (R, t) + delta (metric t), as (n, 3, 3), (n, 3); inverted to A -> B
    when (R, t) maps B to A."""
    Rb = _so3_exp_batch(deltas[:, :3]) @ R
    tb = t + deltas[:, 3:6]
    if invert:
        RbT = np.swapaxes(Rb, 1, 2)
        return RbT, -(RbT @ tb[:, :, None])[:, :, 0]
    return Rb, tb


def _parallax_deg(R: np.ndarray, ua: np.ndarray, ub: np.ndarray) -> float:
    """Median angle (deg) between camera-B rays and the rotated camera-A rays of the same points."""
    if len(ua) == 0:
        return math.nan
    ra = np.column_stack((ua, np.ones(len(ua)))) @ R.T
    rb = np.column_stack((ub, np.ones(len(ub))))
    c = np.sum(ra * rb, 1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1))
    return float(np.degrees(np.median(np.arccos(np.clip(c, -1.0, 1.0)))))


def _required_inliers(cfg: PoseConfig, candidates: int, sample: int, chance_p: float) -> int:
    """Inliers needed: the floor, or `chance_factor` times what a wrong model gathers (its own minimal
    sample plus the candidates that fall inside the gate by chance, with probability chance_p each)."""
    return max(cfg.min_inliers, math.ceil(cfg.chance_factor * (sample + candidates * chance_p)))


def _noise_scale(e: np.ndarray, gate: float, median_chi2: float, cfg: PoseConfig) -> float:
    """How many times noisier than `pixel_sigma` the correspondences of a model are, in [1, max_noise_scale].

    e: errors in noise units (each keypoint's sigma) of all candidates; median_chi2: median of e^2 for
    noise that follows the model (1.386 for a 2-D error, 0.455 for a 1-D one). Estimated from the
    candidates within twice the current gate, so distant outliers do not move it; when the keypoints are
    noisier than modelled (blur, rolling shutter) the gate widens instead of keeping only the luckiest
    points, which would make the pose look more certain than it is.
    """
    scale = 1.0
    for _ in range(4):
        near = e[np.isfinite(e) & (e < 2.0 * gate * scale)]
        if len(near) < cfg.min_inliers:
            break
        new = min(max(math.sqrt(float(np.median(near**2)) / median_chi2), 1.0), cfg.max_noise_scale)
        if abs(new - scale) < 0.02:
            scale = new
            break
        scale = new
    return scale


_MEDIAN_CHI2_2D = 2.0 * math.log(2.0)  # median of a chi-square with 2 degrees of freedom
_MEDIAN_CHI2_1D = 0.4549364  # ... with 1


class _Timer:
    def __init__(self) -> None:
        self.stages: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.stages[name] = self.stages.get(name, 0.0) + 1e3 * (now - self._t)
        self._t = now


@dataclass
class _Outcome:
    """What a method computed; turned into a PoseResult by `_finish`."""

    method: str
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    scale_known: bool = False
    inliers: int = 0
    residual_px: float = math.nan
    rot_sigma: float = math.nan
    trans_sigma: float = math.nan
    dir_sigma: float = math.nan
    parallax: float = math.nan
    reason: str = ""
    detail: str = ""


# --------------------------------------------------------------------------------------------------
# The methods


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


def _metric_quality(
    out: _Outcome,
    model: _Model,
    sigma_px: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    cfg: PoseConfig,
    invert: bool = False,
) -> _Outcome:
    """Final refinement and linearized bootstrap of a metric pose; `invert` when (R, t) maps B to A.

    sigma_px (n, images): the keypoint noise in pixels of each 2-D residual block of the model, to report
    the residual in pixels."""
    R, t, r, J = _refine(model, R, t, cfg.refine_iterations)
    out.R, out.t = (R.T, -R.T @ t) if invert else (R, t)
    out.scale_known = True
    px = r.reshape(len(r), -1, 2) * sigma_px[:, :, None]
    out.residual_px = math.sqrt(float(np.mean(np.sum(px**2, -1))))
    deltas = _bootstrap(J, r, cfg.bootstrap_samples, cfg.seed)
    if deltas is None:
        out.reason = DEGENERATE
        out.detail = "the refinement is singular: the inliers do not constrain all 6 degrees of freedom"
        return out
    out.rot_sigma, out.trans_sigma, out.dir_sigma = _spread(
        *_linear_replicas(deltas, R, t, invert), out.R, out.t, False
    )
    return out


def _rigid3d(m: _Matched, cfg: PoseConfig, timer: _Timer) -> _Outcome:
    out = _Outcome("rigid3d")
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
        ea = np.where(front, np.linalg.norm(_project(PA) - ua, axis=-1) / na, np.inf)
        eb = np.where(front, np.linalg.norm(_project(PB) - ub, axis=-1) / nb, np.inf)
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

    def gate(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, float]:
        ea, eb = noise_errors(R, t)
        scale = _noise_scale(np.concatenate((ea, eb)), cfg.gate_sigmas, _MEDIAN_CHI2_2D, cfg)
        return np.nonzero(np.maximum(ea, eb) < cfg.gate_sigmas * scale)[0], scale

    inl, scale = gate(R, t)
    for _ in range(2):  # refine on the inliers, re-gate, refine again
        if len(inl) < 3:
            break
        model = _SymmetricModel(
            XA[inl], ua[inl], m.fa / m.sa[valid[inl]], XB[inl], ub[inl], m.fb / m.sb[valid[inl]]
        )
        R, t, _, _ = _refine(model, R, t, _ROUND_ITERATIONS)
        inl, scale = gate(R, t)
    out.R, out.t, out.inliers = R, t, len(inl)
    timer.lap("refine")
    # A wrong model keeps its 3 sample points plus the points that fall inside both gates by chance.
    g = cfg.gate_sigmas * scale * cfg.pixel_sigma
    need = _required_inliers(cfg, n, 3, (math.pi * g**2) ** 2 / (m.area_a * m.area_b))
    if len(inl) < need:
        out.reason, out.detail = TOO_FEW_INLIERS, f"{len(inl)} of {n} depth matches are inliers, need {need}"
        return out
    model = _SymmetricModel(
        XA[inl], ua[inl], m.fa / m.sa[valid[inl]], XB[inl], ub[inl], m.fb / m.sb[valid[inl]]
    )
    out = _metric_quality(out, model, np.column_stack((m.sb[valid[inl]], m.sa[valid[inl]])), R, t, cfg)
    out.parallax = _parallax_deg(out.R if out.R is not None else R, ua[inl], ub[inl])
    timer.lap("bootstrap")
    return out


def _pnp(m: _Matched, cfg: PoseConfig, timer: _Timer) -> _Outcome:
    out = _Outcome("pnp")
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
        e = np.where(P[:, 2] > 0, np.linalg.norm(_project(P) - u, axis=1) / noise, np.inf)
        scale = _noise_scale(e, cfg.gate_sigmas, _MEDIAN_CHI2_2D, cfg)
        return np.nonzero(e < cfg.gate_sigmas * scale)[0], scale

    inl, scale = gated(Rs, ts)
    for _ in range(2):
        if len(inl) < 4:
            break
        Rs, ts, _, _ = _refine(_PnPModel(X[inl], u[inl], f / s[inl]), Rs, ts, _ROUND_ITERATIONS)
        inl, scale = gated(Rs, ts)
    out.R, out.t = (Rs, ts) if from_a else (Rs.T, -Rs.T @ ts)
    out.inliers = len(inl)
    timer.lap("refine")
    g = cfg.gate_sigmas * scale * cfg.pixel_sigma
    need = _required_inliers(cfg, len(valid), 4, math.pi * g**2 / area)
    if len(inl) < need:
        out.reason, out.detail = (
            TOO_FEW_INLIERS,
            f"{len(inl)} of {len(valid)} depth matches are inliers, need {need}",
        )
        return out
    model = _PnPModel(X[inl], u[inl], f / s[inl])
    out = _metric_quality(out, model, s[inl, None], Rs, ts, cfg, invert=not from_a)
    assert out.R is not None
    out.parallax = _parallax_deg(out.R, m.ua[valid[inl]], m.ub[valid[inl]])
    timer.lap("bootstrap")
    return out


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][min(len(x) - 1, int(np.searchsorted(cw, 0.5 * cw[-1])))])


def _depth_scale(
    m: _Matched, R: np.ndarray, t: np.ndarray, idx: np.ndarray, cfg: PoseConfig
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
    m: _Matched, inl: np.ndarray, f: float, s: np.ndarray, cfg: PoseConfig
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
        R, t, _, _ = _refine(
            _SampsonModel(m.ua[idx], m.ub[idx], f / s[idx]),
            np.asarray(R, np.float64),
            np.asarray(t, np.float64).reshape(3),
            5,
        )
        out.append((R, t))
    return out


def _essential(m: _Matched, cfg: PoseConfig, timer: _Timer) -> _Outcome:
    out = _Outcome("essential")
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
    everything = _SampsonModel(m.ua, m.ub, f / s)

    def gated(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, float]:
        la, lb = _two_ray_depths(xa, xb, R, t)  # cheirality: in front of both cameras
        e = np.where((la > 0) & (lb > 0), np.abs(everything.residual(R, t)[:, 0]), np.inf)
        scale = _noise_scale(e, cfg.essential_gate_sigmas, _MEDIAN_CHI2_1D, cfg)
        return np.nonzero(e < cfg.essential_gate_sigmas * scale)[0], scale

    inl, scale = gated(R, t)
    for _ in range(2):
        if len(inl) < 6:
            break
        R, t, _, _ = _refine(_SampsonModel(m.ua[inl], m.ub[inl], f / s[inl]), R, t, _ROUND_ITERATIONS)
        inl, scale = gated(R, t)
    out.R, out.t, out.inliers = R, t, len(inl)
    out.parallax = _parallax_deg(R, m.ua[inl], m.ub[inl])
    timer.lap("refine")
    # A wrong model keeps its 5 sample points plus those within the gate of an epipolar line by chance.
    g = cfg.essential_gate_sigmas * scale * cfg.pixel_sigma
    need = _required_inliers(cfg, n, 5, 2 * g / m.diag)
    if len(inl) < need:
        out.reason, out.detail = TOO_FEW_INLIERS, f"{len(inl)} of {n} matches are inliers, need {need}"
        return out
    model = _SampsonModel(m.ua[inl], m.ub[inl], f / s[inl])
    R, t, r, _ = _refine(model, R, t, cfg.refine_iterations)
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
    out.rot_sigma, _, out.dir_sigma = _spread(Rs, ts, R, t, True)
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


def _paper(m: _Matched, cfg: PoseConfig, timer: _Timer) -> _Outcome:
    out = _Outcome("paper")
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
    out.parallax = _parallax_deg(R, m.ua[inl], m.ub[inl])
    out.residual_px = math.sqrt(
        float(np.mean(_SampsonModel(m.ua[inl], m.ub[inl], np.full(len(inl), f)).residual(R, t) ** 2))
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


def choose_method(a: Features, b: Features, matches: np.ndarray, cfg: PoseConfig | None = None) -> str:
    """What "auto" runs for these matches: rigid3d, pnp or essential, by how many matches have depth."""
    cfg = cfg or PoseConfig()
    za = a.depth[matches[:, 0]] > 0 if a.depth is not None else np.zeros(len(matches), bool)
    zb = b.depth[matches[:, 1]] > 0 if b.depth is not None else np.zeros(len(matches), bool)
    if int(np.sum(za & zb)) >= cfg.min_inliers:
        return "rigid3d"
    if max(int(za.sum()), int(zb.sum())) >= cfg.min_inliers:
        return "pnp"
    return "essential"


_METHODS: dict[str, Callable[[_Matched, PoseConfig, _Timer], _Outcome]] = {
    "rigid3d": _rigid3d,
    "pnp": _pnp,
    "essential": _essential,
    "paper": _paper,
}


def estimate_pose(
    a: Features, b: Features, method: str = DEFAULT_METHOD, config: PoseConfig | None = None
) -> PoseResult:
    """Relative pose X_B = R X_A + t of camera B with respect to camera A from their features.

    method: one of METHODS (module docstring). Returns a PoseResult; refused (R, t None) with a reason when
    the pair cannot give a reliable pose. Raises ValueError for an unknown method or configuration value.
    """
    cfg = config or PoseConfig()
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if cfg.essential_estimator not in ESSENTIAL_ESTIMATORS:
        raise ValueError(f"essential_estimator must be one of {tuple(ESSENTIAL_ESTIMATORS)}")
    timer = _Timer()
    paper = method == "paper"
    nfa, nfb = len(a), len(b)

    def result(out: _Outcome, n_matches: int) -> PoseResult:
        return _finish(out, cfg, nfa, nfb, n_matches, timer, paper)

    if nfa < cfg.min_features or nfb < cfg.min_features:
        out = _Outcome(
            method,
            reason=TOO_FEW_FEATURES,
            detail=f"{nfa} and {nfb} keypoints, need {cfg.min_features} in each",
        )
        return result(out, 0)
    matches = match_descriptors(
        a.descriptors, b.descriptors, 0.7 if paper else cfg.ratio, "bf" if paper else cfg.matcher,
        one_to_one=False if paper else cfg.one_to_one,
    )  # fmt: skip
    timer.lap("match")
    if not paper and len(matches) < cfg.min_inliers:
        out = _Outcome(
            method,
            reason=NO_OVERLAP,
            detail=f"{len(matches)} matches pass the ratio test, need {cfg.min_inliers}: the views share too little",
        )
        return result(out, len(matches))
    chosen = choose_method(a, b, matches, cfg) if method == "auto" else method
    m = _prepare(a, b, matches, cfg)
    timer.lap("undistort")
    return result(_METHODS[chosen](m, cfg, timer), len(matches))


def _finish(
    out: _Outcome, cfg: PoseConfig, nfa: int, nfb: int, n_matches: int, timer: _Timer, paper: bool
) -> PoseResult:
    reason, detail = out.reason, out.detail
    if not reason and not paper:
        if not out.rot_sigma <= cfg.max_rotation_sigma_deg:
            reason = UNCERTAIN_ROTATION
            detail = f"rotation uncertainty {out.rot_sigma:.2f} deg > {cfg.max_rotation_sigma_deg} deg"
        elif out.scale_known and not out.trans_sigma <= cfg.max_translation_sigma_m:
            reason = UNCERTAIN_TRANSLATION
            detail = f"translation uncertainty {out.trans_sigma:.3f} m > {cfg.max_translation_sigma_m} m"
        elif not out.scale_known and not out.dir_sigma <= cfg.max_translation_dir_sigma_deg:
            reason = UNCERTAIN_TRANSLATION
            detail = f"translation direction uncertainty {out.dir_sigma:.1f} deg > {cfg.max_translation_dir_sigma_deg} deg"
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
        candidate_R=out.R,
        candidate_t=out.t,
        stage_ms=stages,
        time_ms=float(sum(stages.values())),
    )
