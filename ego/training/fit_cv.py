"""The constant-velocity baseline's fit: its per-step covariance from training windows (`coop fit-cv`)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ego.forecast.canonical import canonical_pose, positions_to_canonical
from ego.forecast.constant_velocity import ConstantVelocityForecaster, constant_velocity_means
from ego.training.eth_ucy import load_all_sources, load_split
from shared.errors import ConfigError


def fit_canonical_covariance(obs: np.ndarray, future: np.ndarray) -> np.ndarray:
    """Per-step residual second moment (12, 2, 2) m^2 in the canonical frame.

    `obs` (W, 8, 4) and `future` (W, 12, 2) in any common frame.
    """
    if len(obs) == 0:
        raise ConfigError("fit-cv: no training windows to fit the covariance on")
    origin, rot = canonical_pose(obs)
    resid = positions_to_canonical(future.astype(np.float64), origin, rot) - positions_to_canonical(
        constant_velocity_means(obs), origin, rot
    )
    return np.einsum("wki,wkj->kij", resid, resid) / len(obs)


def fit_folds(data: Path, targets: list[str], out_dir: Path) -> Iterator[tuple[Path, int, np.ndarray]]:
    """Fits and writes `out_dir`/cv_<target>.json for each target: a fold name (its train split) or
    'default' (the train split of every source). Yields (file written, training windows, covariances
    (12, 2, 2) m^2 canonical) as each is done."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for target in targets:
        train = load_all_sources(data, "train") if target == "default" else load_split(data, target, "train")
        covs = fit_canonical_covariance(train.obs, train.future)
        out = out_dir / f"cv_{target}.json"
        trained_on = "train split of every source" if target == "default" else f"{target}/train"
        ConstantVelocityForecaster(covs).save(out, {"trained_on": trained_on, "windows": len(train)})
        yield out, len(train), covs
