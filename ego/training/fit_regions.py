"""The forecast regions' offline fit (`coop fit-regions`): per fold, the Mahalanobis radii of the model's
predictive Gaussian that hold each stored coverage of the fold's validation windows (never its test scene),
written beside the model as `<fold>.regions.json` (ego/forecast/regions.py)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ego.forecast.lstm_runtime import load_torchscript
from ego.forecast.regions import (
    STORED_COVERAGES,
    Regions,
    file_sha256,
    fit_radii,
    mahalanobis_sq,
    regions_path,
)
from ego.training.eth_ucy import Windows, load_all_sources, load_split
from ego.training.evaluate import predictive_from_samples
from ego.training.fold_eval import sample_windows
from ego.training.obs_noise import VAL_STREAM, epoch_seed, trained_obs_noise, with_noise
from shared.errors import ConfigError


def model_distances(model_path: Path, obs: np.ndarray, future: np.ndarray, samples: int, seed: int) -> np.ndarray:
    """Squared Mahalanobis distances (W, 12) of the truths `future` (W, 12, 2) under the predictive Gaussian of
    the TorchScript model at `model_path` for windows `obs` (W, 8, 4): `samples` MC-dropout samples, with its
    `cov_scale`, as the runtime and `coop eval` use it."""
    module = load_torchscript(model_path)
    drawn = sample_windows(module, obs.astype(np.float32), samples, seed)
    means, covs = predictive_from_samples(drawn, False, module.cov_scale.numpy().astype(np.float64))
    return mahalanobis_sq(means, covs, future.astype(np.float64))


def fit_windows(model_path: Path, val: Windows, seed: int) -> Windows:
    """Validation windows `val` as the fit of the model at `model_path` sees them: for a model trained with
    observation noise (its card's obs_noise), smoothed with that noise, the validation draw of a training run
    seeded `seed`; otherwise `val` itself."""
    noise, uniform = trained_obs_noise(model_path)
    return with_noise(val, noise, epoch_seed(seed, VAL_STREAM), uniform)


def fit_model_regions(model_path: Path, obs: np.ndarray, future: np.ndarray, samples: int,
                      seed: int) -> tuple[Regions, np.ndarray]:
    """Regions of the TorchScript model at `model_path` from windows `obs` (W, 8, 4), `future` (W, 12, 2): the
    quantiles of `model_distances`. Returns the fit and the distances (W, 12)."""
    d2 = model_distances(model_path, obs, future, samples, seed)
    radii = fit_radii(d2, STORED_COVERAGES)
    return Regions(STORED_COVERAGES, radii, file_sha256(model_path)), d2


def fit_folds(data: Path, models_dir: Path, targets: list[str], samples: int, seed: int,
              max_windows: int) -> Iterator[tuple[Path, int, Regions]]:
    """Fits and writes `models_dir`/<target>.regions.json for each target (a fold: its val split; 'default':
    the val split of every source), on at most `max_windows` val windows (a seeded subset; 0: all); for a
    model trained with observation noise (its card's obs_noise), on those windows smoothed with that noise, the
    validation draw of a training run seeded `seed`. Yields (file written, windows, fit)."""
    for target in targets:
        model = models_dir / f"{target}.pt"
        if not model.is_file():
            raise ConfigError(f"{model}: missing (run `coop train --fold {target}`)")
        val = load_all_sources(data, "val") if target == "default" else load_split(data, target, "val")
        if max_windows and len(val) > max_windows:
            val = val.subset(np.random.default_rng(seed).permutation(len(val))[:max_windows])
        val = fit_windows(model, val, seed)  # a model trained on noisy windows is fitted on them too
        noise, uniform = trained_obs_noise(model)
        regions, _ = fit_model_regions(model, val.obs, val.future, samples, seed)
        meta = {"fitted_on": "val split of every source" if target == "default" else f"{target}/val",
                "windows": len(val), "samples": samples, "seed": seed, "obs_noise": noise, "obs_noise_uniform": uniform,
                "quantile": "numpy 'higher' of the squared Mahalanobis distances, per step"}
        regions = Regions(regions.coverages, regions.radii, regions.model_sha256, meta)
        out = regions_path(model)
        regions.save(out)
        yield out, len(val), regions
