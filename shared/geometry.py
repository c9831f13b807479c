"""Rigid transforms, Euler angles, and Gaussians: pure functions of arrays.

Convention: a pose (R, t) of camera B relative to camera A maps A's points to B's, X_B = R X_A + t
(the `cv2.recoverPose(E, pts_A, pts_B)` convention). Bringing B's observations into A is then
X_A = R^T (X_B - t), velocities v_A = R^T v_B, covariances S_A = R^T S_B R (the paper's equations).
Euler angles are roll (x), pitch (y), yaw (z) in degrees with R = Rz(yaw) Ry(pitch) Rx(roll).
"""

from __future__ import annotations

import functools

import numpy as np


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_to_matrix(rpy_deg: np.ndarray | list[float]) -> np.ndarray:
    """(roll, pitch, yaw) in degrees -> 3x3 rotation Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = np.radians(np.asarray(rpy_deg, dtype=float))
    return rot_z(y) @ rot_y(p) @ rot_x(r)


def matrix_to_euler(R: np.ndarray) -> np.ndarray:
    """3x3 rotation -> (roll, pitch, yaw) degrees, the inverse of `euler_to_matrix` (pitch in [-90, 90])."""
    R = np.asarray(R, dtype=float)
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    if abs(np.cos(pitch)) < 1e-9:  # gimbal lock: put everything in yaw
        roll = 0.0
        yaw = np.arctan2(-R[0, 1], R[1, 1])
    else:
        roll = np.arctan2(R[2, 1], R[2, 2])
        yaw = np.arctan2(R[1, 0], R[0, 0])
    return np.degrees(np.array([roll, pitch, yaw]))


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of R_a^T R_b in degrees: arccos((tr(R_a^T R_b) - 1) / 2)."""
    c = (np.trace(np.asarray(R_a).T @ np.asarray(R_b)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def is_rotation(R: np.ndarray, tol: float = 1e-6) -> bool:
    R = np.asarray(R, dtype=float)
    return R.shape == (3, 3) and bool(np.allclose(R.T @ R, np.eye(3), atol=tol)) and np.linalg.det(R) > 0


def se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from R (3x3) and t (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def se3_inverse(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return se3(R.T, -R.T @ t)


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    return np.asarray(points, dtype=float) @ T[:3, :3].T + T[:3, 3]


def into_reference(R: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, 3) of camera B -> camera A, given X_B = R X_A + t: X_A = R^T (X_B - t)."""
    return (np.asarray(points, dtype=float) - np.asarray(t, dtype=float)) @ np.asarray(R, dtype=float)


def rotate_vectors_into_reference(R: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Velocities (N, 3) of camera B -> camera A: v_A = R^T v_B (translation does not act on them)."""
    return np.asarray(vectors, dtype=float) @ np.asarray(R, dtype=float)


def rotate_covariances_into_reference(R: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """Covariances (N, 3, 3) of camera B -> camera A: S_A = R^T S_B R."""
    R = np.asarray(R, dtype=float)
    return np.einsum("ji,njk,kl->nil", R, np.asarray(covs, dtype=float), R)


def rotate_2d(points: np.ndarray, angle: float) -> np.ndarray:
    """Rotate (..., 2) vectors counter-clockwise by `angle` radians."""
    c, s = np.cos(angle), np.sin(angle)
    return np.asarray(points) @ np.array([[c, s], [-s, c]])


def gaussian_kl(mu_p: np.ndarray, cov_p: np.ndarray, mu_q: np.ndarray, cov_q: np.ndarray) -> np.ndarray:
    """KL(p || q) in nats between Gaussians of dimension d; batched over leading axes.

    mu: (..., d), cov: (..., d, d). KL = 0.5 [tr(Sq^-1 Sp) + (mq-mp)^T Sq^-1 (mq-mp) - d + ln(|Sq|/|Sp|)].
    """
    d = mu_p.shape[-1]
    inv_q = np.linalg.inv(cov_q)
    diff = (mu_q - mu_p)[..., None]
    trace = np.einsum("...ij,...ji->...", inv_q, cov_p)
    maha = (np.swapaxes(diff, -1, -2) @ inv_q @ diff)[..., 0, 0]
    _, logdet_q = np.linalg.slogdet(cov_q)
    _, logdet_p = np.linalg.slogdet(cov_p)
    return np.asarray(0.5 * (trace + maha - d + logdet_q - logdet_p))


def gaussian_entropy(cov: np.ndarray) -> np.ndarray:
    """Differential (Shannon) entropy in nats of Gaussians with covariances (..., d, d): 0.5 ln((2 pi e)^d |S|)."""
    d = cov.shape[-1]
    _, logdet = np.linalg.slogdet(cov)
    return np.asarray(0.5 * (d * np.log(2.0 * np.pi * np.e) + logdet))


def mahalanobis_sq(x: np.ndarray, mu: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distance of x from N(mu, cov); batched over leading axes, last axis d."""
    diff = (x - mu)[..., None]
    return np.asarray((np.swapaxes(diff, -1, -2) @ np.linalg.inv(cov) @ diff)[..., 0, 0])


@functools.lru_cache(maxsize=64)
def level_from_camera(pitch_down_deg: float) -> np.ndarray:
    """Rotation R_L_C taking OpenCV camera axes to a level frame (x right, y down along gravity, z forward).

    A camera pitched down by `pitch_down_deg` has its optical axis (0, sin p, cos p) in the level frame.
    The ground plane coordinates of a point are then (X_L[0], X_L[2]). Computed once per pitch (the ego maps
    every agent's tracks with its one pitch, tick after tick): the array is shared, hence read-only.
    """
    level = rot_x(-np.radians(pitch_down_deg))
    level.setflags(write=False)
    return level


def camera_to_ground(points: np.ndarray, pitch_down_deg: float = 0.0) -> np.ndarray:
    """(N, 3) camera-frame points or vectors -> (N, 2) ground-plane (x right, z forward) of the level frame."""
    level = np.asarray(points, dtype=float) @ level_from_camera(pitch_down_deg).T
    return level[:, [0, 2]]


def camera_cov_to_ground(covs: np.ndarray, pitch_down_deg: float = 0.0) -> np.ndarray:
    """(N, 3, 3) camera-frame covariances -> (N, 2, 2) ground-plane covariances."""
    R = level_from_camera(pitch_down_deg)
    level = np.einsum("ij,njk,lk->nil", R, np.asarray(covs, dtype=float), R)
    return level[:, [0, 2]][:, :, [0, 2]]
