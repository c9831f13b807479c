"""The canonical frame a forecaster sees: origin at the last observed position, heading along +x.

Heading is the direction of the observed displacement (last minus first observed position), which is
steadier than one noisy step; a pedestrian that has not moved (under 1 mm) keeps the input axes.
"""

from __future__ import annotations

import numpy as np

MIN_DISPLACEMENT_M = 1e-3


def canonical_pose(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Origin (P, 2) m and rotation (P, 2, 2) with c = R (p - origin), from `obs` (P, T, >=2) m."""
    origin = obs[:, -1, :2].astype(np.float64)
    d = origin - obs[:, 0, :2].astype(np.float64)
    norm = np.linalg.norm(d, axis=-1)
    moving = norm > MIN_DISPLACEMENT_M
    c = np.where(moving, d[:, 0] / np.where(moving, norm, 1.0), 1.0)
    s = np.where(moving, d[:, 1] / np.where(moving, norm, 1.0), 0.0)
    rot = np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)
    return origin, rot


def to_canonical(obs: np.ndarray, origin: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """States (P, T, 4) {x, y, u, v} into the canonical frame (positions shifted and rotated, velocities rotated)."""
    pos = np.einsum("pij,ptj->pti", rot, obs[..., :2] - origin[:, None, :])
    vel = np.einsum("pij,ptj->pti", rot, obs[..., 2:4])
    return np.concatenate([pos, vel], axis=-1)


def positions_to_canonical(positions: np.ndarray, origin: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Positions (P, K, 2) m into the canonical frame."""
    return np.einsum("pij,ptj->pti", rot, positions - origin[:, None, :])


def from_canonical(
    means: np.ndarray, covs: np.ndarray, origin: np.ndarray, rot: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Means (P, K, 2) and covariances (P, K, 2, 2) from the canonical frame back to the input frame: rot^T m and
    rot^T C rot, as stacked products (a three-operand einsum runs numpy's generic loop: 170 ms at P = 4000)."""
    back = np.swapaxes(rot, 1, 2)[:, None]  # (P, 1, 2, 2) rot^T
    out_means = (back @ means[..., None])[..., 0] + origin[:, None, :]
    out_covs = back @ covs @ rot[:, None]
    return out_means, out_covs
