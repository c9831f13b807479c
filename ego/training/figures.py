"""PNG figures of example forecasts: observed steps, truth, predictive mean and 1/2-sigma ellipses."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402


def ellipse_axes(cov: np.ndarray, radius: float) -> tuple[float, float, float]:
    """Width, height (m) and angle (degrees) of the `radius`-sigma ellipse of a 2x2 covariance."""
    vals, vecs = np.linalg.eigh(cov)
    vals = np.maximum(vals, 0.0)
    angle = float(np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1])))
    return 2 * radius * float(np.sqrt(vals[1])), 2 * radius * float(np.sqrt(vals[0])), angle


def plot_examples(
    path: Path, title: str, obs: np.ndarray, truth: np.ndarray, means: np.ndarray, covs: np.ndarray,
    cv_means: np.ndarray | None = None,
) -> None:
    """One panel per window. `obs` (K, 8, >=2), `truth`/`means`/`cv_means` (K, 12, 2) m, `covs` (K, 12, 2, 2)."""
    k = len(obs)
    fig, axes = plt.subplots(1, k, figsize=(3.6 * k, 3.8), squeeze=False)
    for i, ax in enumerate(axes[0]):
        for step in range(truth.shape[1]):
            for radius, alpha in ((2.0, 0.10), (1.0, 0.22)):
                w, h, ang = ellipse_axes(covs[i, step], radius)
                ax.add_patch(Ellipse(tuple(means[i, step]), w, h, angle=ang, color="tab:blue", alpha=alpha, lw=0))
        ax.plot(obs[i, :, 0], obs[i, :, 1], "k.-", label="observed")
        ax.plot(truth[i, :, 0], truth[i, :, 1], "g.-", label="truth")
        ax.plot(means[i, :, 0], means[i, :, 1], "b.-", label="mean (1/2-sigma shaded)")
        if cv_means is not None:
            ax.plot(cv_means[i, :, 0], cv_means[i, :, 1], "r:", label="constant velocity")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("y [m]")
    axes[0][0].legend(fontsize=7, loc="best")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
