"""What the pose estimators share: their configuration and result type, descriptor matching and keypoint
geometry, the residual models with their Levenberg-Marquardt refinement, and the per-method outcome that `ego.pose.estimate` turns into a `PoseResult`.

Conventions (frames, the pose's direction, Euler angles) are the package's: see `ego/pose/__init__.py`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from ego.pose.feature_kinds import FloatFeatures
from shared.geometry import euler_to_matrix, matrix_to_euler
from shared.wire import Features, Intrinsics

# What the estimators take: the wire's ORB features, or float-descriptor ones for the evaluation (SIFT).
AnyFeatures = Features | FloatFeatures

MATCHERS = ("bf", "flann")
ESSENTIAL_ESTIMATORS = {"ransac": cv2.RANSAC, "magsac": cv2.USAC_MAGSAC, "accurate": cv2.USAC_ACCURATE}

# Reason keys of a refusal (stable: the registry counts them).
TOO_FEW_FEATURES = "too_few_features"
NO_OVERLAP = "no_overlap"
NO_DEPTH = "no_depth"
TOO_FEW_INLIERS = "too_few_inliers"
DEGENERATE = "degenerate_geometry"
UNCERTAIN_ROTATION = "uncertain_rotation"
UNCERTAIN_TRANSLATION = "uncertain_translation"
SOLVER_FAILED = "solver_failed"

# Iterations of each refine-then-regate round before the final refinement (which runs to convergence).
ROUND_ITERATIONS = 4

# Camera (x right, y down, z forward) to body (x forward, y left, z up): v_body = _CAM_TO_BODY @ v_cam.
_CAM_TO_BODY = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class PoseConfig:
    """Parameters of the estimators. Thresholds derive from the keypoint and depth noise models and from what
    counts as a wrong pose, see each field; none is tuned to a data set."""

    ratio: float = 0.7  # nearest-neighbour distance ratio (the paper's)
    matcher: str = "flann"  # "flann" (FLANN-LSH, 2.5 times faster at 1500 features) or "bf" (brute-force Hamming)
    one_to_one: bool = True  # drop all but the best of several A keypoints matched to one B keypoint
    essential_estimator: str = "magsac"  # "ransac", "magsac" (USAC_MAGSAC) or "accurate" (USAC_ACCURATE)
    pixel_sigma: float = 1.0  # keypoint localisation noise at pyramid level 0, pixels
    depth_noise_a: float = 0.01  # depth noise sigma_z = a + b z^2 (m), the model of the simulated cameras
    depth_noise_b: float = 0.0015  # (shared.scenario's defaults: Kinect-like growth with distance)
    gate_sigmas: float = 2.5  # inlier gate, in units of the keypoint noise (about 2.5 sigma of a 2-D error)
    essential_gate_sigmas: float = 1.5  # the same for the (1-D) Sampson distance of the essential matrix
    essential_refine_gate_sigmas: float = 2.5  # the final fit's 1-D gate (a 1.5 sigma gate wastes half the data)
    max_noise_scale: float = 4.0  # gates widen with the measured keypoint noise, up to this times the model
    confidence: float = 0.999  # RANSAC success probability
    max_iterations: int = 2000  # RANSAC hypotheses at most
    min_features: int = 20  # keypoints per image below which nothing is attempted
    min_inliers: int = 15  # floor on the inlier count; the chance level below may raise it
    chance_factor: float = 3.0  # inliers must exceed this times what a wrong model collects by chance
    # A pose is wrong beyond these errors; it is accepted only if, under its calibrated covariance, the
    # probability of such an error is below 1 - accept_confidence.
    max_rotation_error_deg: float = 5.0
    max_direction_error_deg: float = 30.0  # direction of t, when the scale is unknown
    accept_confidence: float = 0.999
    max_translation_sigma_m: float = 0.05  # 1-sigma (RMS) of metric t
    max_homography_fraction: float = 0.9  # essential: a homography explaining this share means degenerate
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
    unknown), translation_dir_sigma_deg: calibrated 1-sigma uncertainties, the RMS of the rotation angle
    error (deg), of the metric t error (m) and of the direction error of t (deg) under `covariance`.
    covariance: (6, 6) of (w, t) with R_true = exp(w) R, t_true = t + dt, radians and metres, when the
    scale is known; (5, 5) of (w, tangent step of the unit t, radians) when not (`ego.pose.covariance`);
    None when refused before it was computed (and for "paper", which has none). noise_sigma: the residual
    scale the covariance used, in units of the noise model (>= 1).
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
    covariance: np.ndarray | None = None
    noise_sigma: float = math.nan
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
            "covariance": arr(self.covariance),
            "noise_sigma": num(self.noise_sigma),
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


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """Rotation vector w (3,), radians, with so3_exp(w) = R (3, 3)."""
    return np.asarray(cv2.Rodrigues(np.asarray(R, np.float64))[0], np.float64).reshape(3)


def body_rpy_deg(R: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (degrees) of camera B relative to camera A in A's body frame, for X_B = R X_A + t.

    Camera B's orientation in camera A's (OpenCV) frame is R^T; in the body frame (x forward, y left,
    z up) it is C R^T C^T, decomposed as Rz(yaw) Ry(pitch) Rx(roll). Positive yaw: B turned left of A.
    """
    return matrix_to_euler(_CAM_TO_BODY @ R.T @ _CAM_TO_BODY.T)


def rotation_from_body_rpy_deg(rpy_deg: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    """Inverse of `body_rpy_deg`: the R of X_B = R X_A + t for camera B at `rpy_deg` relative to A."""
    return (_CAM_TO_BODY.T @ euler_to_matrix(np.asarray(rpy_deg, float)) @ _CAM_TO_BODY).T


# --------------------------------------------------------------------------------------------------
# Matching and keypoint geometry


def lsh_matcher(seed: int) -> cv2.FlannBasedMatcher:
    """The FLANN-LSH matcher of binary descriptors, its hash functions drawn with `seed`.

    FLANN_INDEX_LSH = 6; 6 tables of 12-bit keys with multi-probe 1, the usual ORB setting: 2.5 times faster
    than brute force at 1500 features with nearly the same matches. (4 x 16 bits is twice as fast again but
    finds the second neighbour less often, so the ratio test lets 3-10 times more false matches through on
    the wide pairs of ../shared/data/multiview: measured, not used.) Its hash functions are drawn from
    OpenCV's (per-thread) random generator: seeded, so that the same features always give the same matches
    (and the same pose).
    """
    cv2.setRNGSeed(seed)
    return cv2.FlannBasedMatcher(
        {"algorithm": 6, "table_number": 6, "key_size": 12, "multi_probe_level": 1}, {"checks": 50}
    )


def match_descriptors(
    desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = 0.7, matcher: str = "bf", one_to_one: bool = True,
    seed: int = 0,
) -> np.ndarray:
    """Ratio-test kNN (k=2) matches of descriptors; returns (M, 2) int64 indices (a, b).

    Binary descriptors ((N, 32) uint8, ORB) are compared by Hamming distance, float ones ((N, D) float32,
    SIFT: `ego.pose.feature_kinds`) by L2 distance, with the same ratio test. matcher "bf" is brute force,
    "flann" FLANN (LSH for binary, randomized k-d trees for float descriptors: approximate, its random
    choices drawn with `seed`). one_to_one keeps only the closest of several A descriptors matched to the
    same B descriptor. ValueError when the two sets are not of the same type and width.
    """
    if matcher not in MATCHERS:
        raise ValueError(f"matcher must be one of {MATCHERS}, got {matcher!r}")
    if desc_a.dtype != desc_b.dtype or desc_a.shape[1:] != desc_b.shape[1:]:
        raise ValueError(f"descriptors differ: {desc_a.dtype} {desc_a.shape[1:]} and {desc_b.dtype} {desc_b.shape[1:]}")
    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros((0, 2), np.int64)
    binary = desc_a.dtype == np.uint8
    bf = cv2.BFMatcher(cv2.NORM_HAMMING if binary else cv2.NORM_L2)
    if matcher == "bf":
        knn = list(bf.knnMatch(desc_a, desc_b, k=2))
    elif not binary:
        # FLANN_INDEX_KDTREE = 1: 4 randomized trees, 64 leaves checked (Lowe's and OpenCV's usual SIFT setting)
        cv2.setRNGSeed(seed)
        m = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
        knn = list(m.knnMatch(desc_a, desc_b, k=2))
    else:
        knn = list(lsh_matcher(seed).knnMatch(desc_a, desc_b, k=2))
        # A query whose buckets held fewer than two candidates has no ratio test: brute force for those
        # (few with real ORB descriptors, which crowd the buckets; most with uniformly random ones).
        short = [i for i, p in enumerate(knn) if len(p) < 2]
        if short:
            for i, p in zip(short, bf.knnMatch(desc_a[short], desc_b, k=2), strict=True):
                for d in p:
                    d.queryIdx = i
                knn[i] = p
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


def project(P: np.ndarray) -> np.ndarray:
    z = np.where(P[..., 2:3] > 1e-9, P[..., 2:3], 1e-9)
    return P[..., :2] / z


# --------------------------------------------------------------------------------------------------
# Shared machinery: matched data, residual models, refinement


@dataclass
class Matched:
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


def prepare_matches(a: AnyFeatures, b: AnyFeatures, matches: np.ndarray, cfg: PoseConfig) -> Matched:
    ia, ib = matches[:, 0], matches[:, 1]
    za = a.depth[ia].astype(np.float64) if a.depth is not None else np.zeros(len(ia))
    zb = b.depth[ib].astype(np.float64) if b.depth is not None else np.zeros(len(ib))
    wa, ha = a.image_size
    wb, hb = b.image_size
    return Matched(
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


def tangent_basis(t: np.ndarray) -> np.ndarray:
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
        t2 = t + tangent_basis(t) @ d[3:5]
        return R2, t2 / np.linalg.norm(t2)
    return R2, t + d[3:6]


def neg_skew_rows(q: np.ndarray) -> np.ndarray:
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


def projection_jacobian(P: np.ndarray) -> np.ndarray:
    """d(x/z, y/z)/dP, (n, 2, 3), for points P (n, 3) in front of the camera."""
    z = np.maximum(P[:, 2], 1e-9)
    iz = 1.0 / z
    zero = np.zeros(len(P))
    return np.stack(
        (np.stack((iz, zero, -P[:, 0] * iz * iz), -1), np.stack((zero, iz, -P[:, 1] * iz * iz), -1)), 1
    )


class ResidualModel:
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


class PnPModel(ResidualModel):
    """Reprojection error in the destination image of 3-D points X of the source camera, X_dst = R X + t.

    X (n, 3) metres; u (n, 2) normalized coordinates; weights f / sigma (n,) turn errors into noise units."""

    def __init__(self, X: np.ndarray, u: np.ndarray, w: np.ndarray) -> None:
        self.X, self.u, self.w = X, u, w[:, None]

    def residual(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        return (project(self.X @ R.T + t) - self.u) * self.w

    def jacobian(self, R: np.ndarray, t: np.ndarray, r0: np.ndarray) -> np.ndarray:
        RX = self.X @ R.T
        dP = np.concatenate((neg_skew_rows(RX), np.broadcast_to(np.eye(3), (len(RX), 3, 3))), axis=2)
        return projection_jacobian(RX + t) @ dP * self.w[:, :, None]


class SymmetricModel(ResidualModel):
    """Reprojection errors of A's depth points in B and of B's depth points in A (n, 4), noise units."""

    def __init__(
        self, XA: np.ndarray, ua: np.ndarray, wa: np.ndarray, XB: np.ndarray, ub: np.ndarray, wb: np.ndarray
    ) -> None:
        self.to_b = PnPModel(XA, ub, wb)
        self.XB, self.ua, self.wa = XB, ua, wa[:, None]

    def residual(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        ea = (project((self.XB - t) @ R) - self.ua) * self.wa
        return np.concatenate((self.to_b.residual(R, t), ea), axis=1)

    def jacobian(self, R: np.ndarray, t: np.ndarray, r0: np.ndarray) -> np.ndarray:
        D = self.XB - t
        Q = D @ R  # R^T (X_B - t), per row
        # dQ/dw = R^T [X_B - t]x, dQ/dt = -R^T
        dQw = R.T[None] @ -neg_skew_rows(D)
        dQ = np.concatenate((dQw, np.broadcast_to(-R.T, (len(Q), 3, 3))), axis=2)
        ja = projection_jacobian(Q) @ dQ * self.wa[:, :, None]
        return np.concatenate((self.to_b.jacobian(R, t, r0), ja), axis=1)


class SampsonModel(ResidualModel):
    """Sampson distance (n, 1) of the epipolar constraint x_B^T [t]x R x_A = 0 for a unit t, noise units.

    w (n,): 1 / keypoint noise (normalized units) of both images; or of image A when w_b (B's) is given,
    and the distance is then the first-order error of the constraint over its standard deviation,
    x_B^T E x_A / sqrt(|(E x_A)_12|^2 / w_b^2 + |(E^T x_B)_12|^2 / w^2)."""

    unit_t = True

    def __init__(self, ua: np.ndarray, ub: np.ndarray, w: np.ndarray, w_b: np.ndarray | None = None) -> None:
        self.xa = np.column_stack((ua, np.ones(len(ua))))
        self.xb = np.column_stack((ub, np.ones(len(ub))))
        self.ia2 = 1.0 / np.asarray(w, np.float64) ** 2  # keypoint variance of A, normalized units
        self.ib2 = self.ia2 if w_b is None else 1.0 / np.asarray(w_b, np.float64) ** 2
        # the parts of the last pose evaluated: Levenberg-Marquardt asks for the Jacobian where it has just
        # evaluated the residual, so those products are not computed twice
        self._last: tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]] | None = None

    def _parts_at(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, ...]:
        last = self._last
        if last is not None and last[0] is R and last[1] is t:
            return last[2]
        parts = self._parts(skew(t) @ R)
        self._last = (R, t, parts)
        return parts

    def _parts(self, E: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        Ex = self.xa @ E.T
        Etx = self.xb @ E
        num = np.sum(self.xb * Ex, 1)
        var = (Ex[:, 0] ** 2 + Ex[:, 1] ** 2) * self.ib2 + (Etx[:, 0] ** 2 + Etx[:, 1] ** 2) * self.ia2
        return Ex, Etx, num, np.maximum(var, 1e-300)

    def residual(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        _, _, num, var = self._parts_at(R, t)
        return (num / np.sqrt(var))[:, None]

    def residuals_of(self, Rs: np.ndarray, ts: np.ndarray) -> np.ndarray:
        """The residuals (k, n) of k poses at once (Rs (k, 3, 3), unit ts (k, 3))."""
        Es = -neg_skew_rows(ts) @ Rs
        Ex = self.xa @ np.swapaxes(Es, 1, 2)  # (k, n, 3): E x_a of every point, as rows
        Etx = self.xb @ Es  # E^T x_b
        num = np.sum(self.xb[None] * Ex, 2)
        var = (Ex[..., 0] ** 2 + Ex[..., 1] ** 2) * self.ib2 + (Etx[..., 0] ** 2 + Etx[..., 1] ** 2) * self.ia2
        return num / np.sqrt(np.maximum(var, 1e-300))

    def jacobian(self, R: np.ndarray, t: np.ndarray, r0: np.ndarray) -> np.ndarray:
        # E = [t]x R; d/dw_k: [t]x [e_k]x R; d/d(tangent_j): [b_j]x R (the unit t moves along b_j)
        Ex, Etx, num, var = self._parts_at(R, t)
        St = skew(t)
        B = tangent_basis(t)
        dE = np.stack([St @ k @ R for k in _SKEW_AXES] + [skew(B[:, j]) @ R for j in range(2)])
        n = len(self.xa)
        # all five dE x_a and dE^T x_b as two (n, 3) x (3, 15) products (batched 3x3 products are slow in numpy)
        dEx = (self.xa @ dE.reshape(15, 3).T).reshape(n, 5, 3)
        dEtx = (self.xb @ dE.transpose(0, 2, 1).reshape(15, 3).T).reshape(n, 5, 3)
        dnum = np.einsum("nki,ni->nk", dEx, self.xb)
        dvar = 2.0 * (
            (Ex[:, None, 0] * dEx[:, :, 0] + Ex[:, None, 1] * dEx[:, :, 1]) * self.ib2[:, None]
            + (Etx[:, None, 0] * dEtx[:, :, 0] + Etx[:, None, 1] * dEtx[:, :, 1]) * self.ia2[:, None]
        )
        sd = np.sqrt(var)[:, None]
        J = dnum / sd - 0.5 * num[:, None] * dvar / (var[:, None] * sd)
        return J[:, None, :]


_SKEW_AXES = [skew(e) for e in np.eye(3)]


def refine_on_inliers(
    gate: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, float]],
    model_of: Callable[[np.ndarray], ResidualModel],
    R: np.ndarray, t: np.ndarray, min_points: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Gate, then twice: refine on the inliers (`model_of(inliers)`, ROUND_ITERATIONS) and gate again; stops
    early when fewer than `min_points` (the minimal sample) are left. gate(R, t) -> (inlier indices, noise
    scale). Returns R, t, the inliers and their scale."""
    inl, scale = gate(R, t)
    for _ in range(2):
        if len(inl) < min_points:
            break
        R, t, _, _ = refine(model_of(inl), R, t, ROUND_ITERATIONS)
        inl, scale = gate(R, t)
    return R, t, inl, scale


def refine(
    model: ResidualModel, R: np.ndarray, t: np.ndarray, iterations: int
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


def parallax_deg(R: np.ndarray, ua: np.ndarray, ub: np.ndarray) -> float:
    """Median angle (deg) between camera-B rays and the rotated camera-A rays of the same points."""
    if len(ua) == 0:
        return math.nan
    ra = np.column_stack((ua, np.ones(len(ua)))) @ R.T
    rb = np.column_stack((ub, np.ones(len(ub))))
    c = np.sum(ra * rb, 1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1))
    return float(np.degrees(np.median(np.arccos(np.clip(c, -1.0, 1.0)))))


def required_inliers(cfg: PoseConfig, candidates: int, sample: int, chance_p: float) -> int:
    """Inliers needed: the floor, or `chance_factor` times what a wrong model gathers (its own minimal
    sample plus the candidates that fall inside the gate by chance, with probability chance_p each)."""
    return max(cfg.min_inliers, math.ceil(cfg.chance_factor * (sample + candidates * chance_p)))


def noise_scale(e: np.ndarray, gate: float, median_chi2: float, cfg: PoseConfig) -> float:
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


MEDIAN_CHI2_2D = 2.0 * math.log(2.0)  # median of a chi-square with 2 degrees of freedom
MEDIAN_CHI2_1D = 0.4549364  # ... with 1


class Timer:
    def __init__(self) -> None:
        self.stages: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.stages[name] = self.stages.get(name, 0.0) + 1e3 * (now - self._t)
        self._t = now


@dataclass
class Outcome:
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
    cov: np.ndarray | None = None  # as PoseResult.covariance
    noise_sigma: float = math.nan
    parallax: float = math.nan
    reason: str = ""
    detail: str = ""


