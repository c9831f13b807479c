"""Forecast scores: displacement errors, Gaussian NLL and ellipse coverage, as functions of arrays.

Shapes: `means` (W, 12, 2) m, `covs` (W, 12, 2, 2) m^2, `truth` (W, 12, 2) m, all in one frame.
"""

from __future__ import annotations

import math

import numpy as np

NOMINAL_1SIGMA = 1.0 - math.exp(-0.5)  # 39.3 %: a 2-D Gaussian's mass inside its 1-sigma ellipse
NOMINAL_2SIGMA = 1.0 - math.exp(-2.0)  # 86.5 %


def ade_fde(means: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Average and final displacement error (m) over windows."""
    err = np.linalg.norm(means - truth, axis=-1)
    return float(err.mean()), float(err[:, -1].mean())


def best_of_k(samples: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Oracle best-of-K ADE/FDE (m): `samples` (W, K, 12, 2); the sample with the lowest ADE per window."""
    err = np.linalg.norm(samples - truth[:, None], axis=-1)  # (W, K, 12)
    best = np.argmin(err.mean(-1), axis=1)
    chosen = err[np.arange(len(err)), best]
    return float(chosen.mean()), float(chosen[:, -1].mean())


def mahalanobis_sq(means: np.ndarray, covs: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distance (W, 12) of the truth under each step's Gaussian."""
    r = truth - means
    a, b, c = covs[..., 0, 0], covs[..., 0, 1], covs[..., 1, 1]
    det = np.maximum(a * c - b * b, 1e-12)
    return (c * r[..., 0] ** 2 - 2 * b * r[..., 0] * r[..., 1] + a * r[..., 1] ** 2) / det


def gaussian_nll(means: np.ndarray, covs: np.ndarray, truth: np.ndarray) -> float:
    """Mean per-step 2-D Gaussian negative log-likelihood (nats)."""
    det = np.maximum(covs[..., 0, 0] * covs[..., 1, 1] - covs[..., 0, 1] ** 2, 1e-12)
    return float(np.mean(0.5 * (np.log(det) + mahalanobis_sq(means, covs, truth)) + math.log(2 * math.pi)))


def coverage(means: np.ndarray, covs: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Fractions of (window, step) truths inside the 1-sigma and 2-sigma ellipses (nominal 0.393 / 0.865)."""
    d2 = mahalanobis_sq(means, covs, truth)
    return float(np.mean(d2 <= 1.0)), float(np.mean(d2 <= 4.0))
