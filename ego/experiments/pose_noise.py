"""Pose noise and its first-order propagation into transformed states and forecasts: pure functions of arrays.

A pose (R, t) of camera C maps ego points to C's, X_C = R X_ego + t, so C's points come into the ego's
ground plane as g(X_C; rpy, t) = ground(R(rpy)^T (X_C - t)). Euler angles follow the project's convention
(`shared.geometry.euler_to_matrix`, also `rpy_deg` of `ego.pose`): roll, pitch, yaw in degrees of
R itself, R = Rz(yaw) Ry(pitch) Rx(roll) about the OpenCV camera axes, so the pan of a level camera is the
pitch slot.

Noise model (the paper's): each Euler angle gets zero-mean Gaussian noise with sigma = s * |angle|
(rotation noise), or each translation component sigma = s * |t_i| (translation noise), s relative.

Propagation: the pose parameters theta = (roll, pitch, yaw [deg], tx, ty, tz [m]) with covariance S_theta
enter a ground position through J = dg/dtheta (central differences), adding J S_theta J^T to its
covariance. A forecast moves with its input track: an error of the pose moves the whole transformed track
(almost) rigidly, and the forecaster works in a canonical frame (origin at the last position, heading along
the track), so its output moves with it. So the forecast covariance at step k gets J_k S_theta J_k^T with J
evaluated at the forecast mean of step k lifted back into C's frame at the track's height.
"""

from __future__ import annotations

import numpy as np

from shared.geometry import camera_to_ground, euler_to_matrix, level_from_camera, matrix_to_euler

PARAMS = ("roll_deg", "pitch_deg", "yaw_deg", "tx_m", "ty_m", "tz_m")


def pose_params(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """theta (6,): rpy (deg, project convention) and t (m) of a pose."""
    return np.concatenate([matrix_to_euler(R), np.asarray(t, dtype=float).reshape(3)])


def pose_from_params(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of theta (6,)."""
    theta = np.asarray(theta, dtype=float)
    return euler_to_matrix(theta[:3]), theta[3:].copy()


def noise_sigmas(theta: np.ndarray, rel_sigma: float, kind: str) -> np.ndarray:
    """(6,) standard deviations of the paper's noise model: `rel_sigma` times each nominal Euler angle
    ('rotation') or each translation component ('translation'); zero for the other half."""
    theta = np.asarray(theta, dtype=float)
    out = np.zeros(6)
    if kind == "rotation":
        out[:3] = rel_sigma * np.abs(theta[:3])
    elif kind == "translation":
        out[3:] = rel_sigma * np.abs(theta[3:])
    else:
        raise ValueError(f"kind must be 'rotation' or 'translation', got {kind!r}")
    return out


def draw_poses(theta: np.ndarray, sigmas: np.ndarray, draws: int, rng: np.random.Generator) -> np.ndarray:
    """(draws, 6) noisy pose parameters theta + N(0, diag(sigmas^2))."""
    return np.asarray(theta, dtype=float)[None, :] + rng.normal(0.0, 1.0, (draws, 6)) * np.asarray(sigmas)[None, :]


def ground_of(theta: np.ndarray, X_c: np.ndarray, pitch_down_deg: float = 0.0) -> np.ndarray:
    """C-frame points (N, 3) -> ego ground (N, 2) m through the pose theta (6,)."""
    R, t = pose_from_params(theta)
    return camera_to_ground((np.asarray(X_c, dtype=float) - t) @ R, pitch_down_deg)


def ground_jacobian(theta: np.ndarray, X_c: np.ndarray, pitch_down_deg: float = 0.0) -> np.ndarray:
    """(N, 2, 6) d ground / d theta at C-frame points X_c (N, 3): m per degree (rotation) and m per m."""
    theta = np.asarray(theta, dtype=float)
    steps = np.array([1e-3, 1e-3, 1e-3, 1e-5, 1e-5, 1e-5])
    cols = []
    for i in range(6):
        d = np.zeros(6)
        d[i] = steps[i]
        cols.append((ground_of(theta + d, X_c, pitch_down_deg) - ground_of(theta - d, X_c, pitch_down_deg)) / (2 * steps[i]))
    return np.stack(cols, axis=-1)


def lift_to_camera(theta: np.ndarray, ground: np.ndarray, height_cam_y: float, pitch_down_deg: float = 0.0) -> np.ndarray:
    """Ego ground positions (N, 2) at ego-camera height coordinate `height_cam_y` (the y of the level frame,
    m, down positive) -> C-frame points (N, 3) through the pose theta (X_C = R X_ego + t)."""
    g = np.asarray(ground, dtype=float).reshape(-1, 2)
    level = np.column_stack([g[:, 0], np.full(len(g), height_cam_y), g[:, 1]])
    X_ego = level @ level_from_camera(pitch_down_deg)  # level = L X_ego, L orthonormal
    R, t = pose_from_params(theta)
    return X_ego @ R.T + t


def propagated(covs: np.ndarray, J: np.ndarray, param_cov: np.ndarray) -> np.ndarray:
    """covs (N, 2, 2) + J S J^T with J (N, 2, 6) and S (6, 6): the covariances including the pose's."""
    return np.asarray(covs, dtype=float) + np.einsum("nij,jk,nlk->nil", J, param_cov, J)


def forecast_pose_covariance(theta: np.ndarray, means: np.ndarray, height_cam_y: np.ndarray, param_cov: np.ndarray,
                             pitch_down_deg: float = 0.0) -> np.ndarray:
    """(P, K, 2, 2) covariance the pose uncertainty adds to forecasts with means (P, K, 2) m (ego ground),
    made from tracks at heights `height_cam_y` (P,) (level-frame y, m), through the pose theta (6,)."""
    P, K = means.shape[:2]
    out = np.empty((P, K, 2, 2))
    for p in range(P):
        X_c = lift_to_camera(theta, means[p], float(height_cam_y[p]), pitch_down_deg)
        J = ground_jacobian(theta, X_c, pitch_down_deg)
        out[p] = np.einsum("nij,jk,nlk->nil", J, param_cov, J)
    return out
