"""Scores of MC-dropout samples and of the constant-velocity baseline on one set of windows.

Pure functions of arrays: `samples` (W, N, 12, 5) {x, y, sxx, sxy, syy} per dropout sample (m, m^2),
`truth` (W, 12, 2) m, same frame.
"""

from __future__ import annotations

import numpy as np

from ego.forecast.lstm_runtime import params_to_covs
from ego.training.metrics import ade_fde, best_of_k, coverage, gaussian_nll


def predictive_from_samples(
    samples: np.ndarray, spread_only: bool = False, cov_scale: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Means (W, 12, 2) and covariances (W, 12, 2, 2) of the MC-dropout predictive Gaussian.

    Mean of the sample means; covariance = covariance of the sample means (N - 1 denominator) plus,
    unless `spread_only` (the paper's variant), the mean of the sample covariances; times `cov_scale` (12,).
    """
    means = samples[..., 0:2].mean(1)
    dev = samples[..., 0:2] - means[:, None]
    n = max(samples.shape[1] - 1, 1)
    covs = np.einsum("wnki,wnkj->wkij", dev, dev) / n
    if not spread_only:
        covs = covs + params_to_covs(samples).mean(1)
    if cov_scale is not None:
        covs = covs * np.asarray(cov_scale)[None, :, None, None]
    return means, covs


def gaussian_scores(means: np.ndarray, covs: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """ADE, FDE (m), per-step NLL (nats) and 1/2-sigma coverage (fractions)."""
    ade, fde = ade_fde(means, truth)
    c1, c2 = coverage(means, covs, truth)
    return {"ade": ade, "fde": fde, "nll": gaussian_nll(means, covs, truth), "cov1": c1, "cov2": c2}


def score_samples(
    samples: np.ndarray, truth: np.ndarray, cov_scale: np.ndarray, best_of: int = 20
) -> dict[str, dict[str, float]]:
    """Scores of the shipped predictive (calibrated total variance), the uncalibrated one, the paper's
    spread-only variant, and best-of-`best_of` oracle ADE/FDE over the first samples' means."""
    out = {
        "calibrated": gaussian_scores(*predictive_from_samples(samples, False, cov_scale), truth),
        "raw": gaussian_scores(*predictive_from_samples(samples, False, None), truth),
        "spread_only": gaussian_scores(*predictive_from_samples(samples, True, None), truth),
    }
    if best_of > 0 and samples.shape[1] >= best_of:
        ade, fde = best_of_k(samples[:, :best_of, :, 0:2], truth)
        out["best_of"] = {"k": float(best_of), "ade": ade, "fde": fde}
    return out
