"""`coop eval --obs-noise`: forecasters fed the inputs the ego really gives them, beside clean ones.

In the ego, the observed window is the window smoother's output over tracked positions that carry the agents'
noise. Here every fold's test windows are scored twice: clean (annotated positions, backward-difference
velocities, as `coop eval` scores them) and noisy (the observed positions with N(0, noise^2) per axis, through
the ego's smoother: `ego/training/obs_noise.py`), each time for the models of every given folder (e.g. the
shipped ones and those trained with `coop train --obs-noise`) and constant velocity on the same windows. The
scores: ADE/FDE of the mean, NLL, 1σ/2σ coverage of the calibrated Gaussian, and the 90 % and 95 % coverage of
the regions the ego publishes (the model's region fit, else the Gaussian's).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ego.forecast.constant_velocity import ConstantVelocityForecaster
from ego.forecast.lstm_runtime import load_torchscript
from ego.forecast.regions import gaussian_radii, mahalanobis_sq, region_coverage, regions_for_model
from ego.forecast.registry import MODELS_DIR
from ego.training.eth_ucy import Windows, load_split
from ego.training.evaluate import gaussian_scores, predictive_from_samples
from ego.training.fold_eval import sample_windows
from ego.training.obs_noise import noisy_states_and_cov
from ego.window_smoother import propagated_state_cov
from shared.errors import ConfigError

REGION_COVERAGES = (0.9, 0.95)
NOISE_SEED_OFFSET = 7919  # the test draw's noise stream: seed + this (apart from the training streams)


def model_scores(model_path: Path, obs: np.ndarray, truth: np.ndarray, samples: int, seed: int,
                 state_cov: np.ndarray | None = None) -> list[dict[str, float]]:
    """Scores of one TorchScript model on windows `obs` (W, 8, 4), `truth` (W, 12, 2): `gaussian_scores` of its
    calibrated predictive Gaussian plus `r90`, `r95`, the share of steps inside its published regions; with
    `state_cov` (W, 12, 2, 2), a second set with that added to every step's covariance (what the ego publishes:
    `fusion.state_uncertainty`), from the same samples."""
    module = load_torchscript(model_path)
    drawn = sample_windows(module, obs.astype(np.float32), samples, seed)
    means, covs = predictive_from_samples(drawn, False, module.cov_scale.numpy().astype(np.float64))
    regions = regions_for_model(model_path)
    radii = regions.radii_for(REGION_COVERAGES) if regions is not None else gaussian_radii(REGION_COVERAGES)
    out = []
    for c in (covs,) if state_cov is None else (covs, covs + state_cov):
        s = gaussian_scores(means, c, truth)
        s["r90"], s["r95"] = region_coverage(mahalanobis_sq(means, c, truth), radii).mean(axis=0).tolist()
        out.append(s)
    return out


def noise_fold(data: Path, model_dirs: list[Path], fold: str, noise_m: float, samples: int, seed: int,
               max_windows: int) -> dict[str, Any]:
    """{windows, clean: {cv, <dir>: scores}, noisy: {cv, <dir>: scores, <dir> + state: scores}} for `fold`'s test
    windows (at most `max_windows`, a seeded subset; 0: all) and each folder's `<fold>.pt`; "+ state" is the
    model's covariance with the uncertainty of the smoothed state it starts from added, as the ego adds it (the
    measured position's σ² I and the window's velocity uncertainty, `propagated_state_cov`)."""
    paths = [d / f"{fold}.pt" for d in model_dirs]
    cv_path = MODELS_DIR / f"cv_{fold}.json"
    for p in (*paths, cv_path):
        if not p.is_file():
            raise ConfigError(f"{p}: missing (run `coop train --fold {fold}` and `coop fit-cv`)")
    test = load_split(data, fold, "test")
    if max_windows and len(test) > max_windows:
        test = test.subset(np.random.default_rng(seed).permutation(len(test))[:max_windows])
    truth = test.future.astype(np.float64)
    cv = ConstantVelocityForecaster.load(cv_path)
    states, last_cov = noisy_states_and_cov(test.obs[:, :, 0:2], noise_m, np.random.default_rng(seed + NOISE_SEED_OFFSET))
    anchor = np.broadcast_to(noise_m**2 * np.eye(2), (len(test), 2, 2))
    inputs = {"clean": (test, None), "noisy": (Windows(states, test.future, test.source),
                                               propagated_state_cov(last_cov, anchor))}
    out: dict[str, Any] = {"windows": len(test)}
    for name, (w, state_cov) in inputs.items():
        means, covs = cv.forecast(w.obs.astype(np.float64))
        scores = {"cv": gaussian_scores(means, covs, truth)}
        if state_cov is not None:
            scores["cv + state"] = gaussian_scores(means, covs + state_cov, truth)
        for label, p in zip(labels(model_dirs), paths, strict=True):
            got = model_scores(p, w.obs, truth, samples, seed, state_cov)
            scores[label] = got[0]
            if len(got) > 1:
                scores[f"{label} + state"] = got[1]
        out[name] = scores
    return out


def labels(model_dirs: list[Path]) -> list[str]:
    """Column names of the model folders: their own names, or their paths where two names are the same."""
    names = [d.resolve().name for d in model_dirs]
    return names if len(set(names)) == len(names) else [str(d) for d in model_dirs]


def noise_table(results: dict[str, dict[str, Any]], model_dirs: list[Path], noise_m: float, samples: int) -> str:
    """Markdown: a row per (scene, inputs) and the averages, a column group per model folder (and, on the noisy
    inputs, per folder with the state's uncertainty added) and CV."""
    names = [n for label in labels(model_dirs) for n in (label, f"{label} + state")]
    head = (f"Test windows of each fold, clean and with {noise_m} m of observation noise smoothed as the ego smooths "
            f"it; N = {samples} MC-dropout samples; cov 1σ/2σ of the calibrated Gaussian (nominal 39.3 / 86.5 %), "
            f"90/95 %: the published regions' coverage; NLL nats per step; '+ state': the covariance with the "
            f"smoothed state's uncertainty added as the ego adds it (fusion.state_uncertainty, noisy inputs "
            f"only).\n\n")
    cols = ["scene", "inputs", "CV ADE/FDE", "CV NLL", "CV cov 2σ", "CV + state NLL", "CV + state cov 2σ"]
    for n in names:
        cols += [f"{n} ADE/FDE", f"{n} NLL", f"{n} cov 1σ/2σ", f"{n} 90/95 %"]
    rows = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    acc: dict[tuple[str, str, str], list[float]] = {}
    for fold, r in results.items():
        for inputs in ("clean", "noisy"):
            rows.append(_row(fold, inputs, r[inputs], names))
            for key, s in r[inputs].items():
                for metric, v in s.items():
                    acc.setdefault((inputs, key, metric), []).append(v)
    if len(results) > 1:
        for inputs in ("clean", "noisy"):
            mean: dict[str, dict[str, float]] = {}
            for (i, key, metric), v in acc.items():
                if i == inputs:
                    mean.setdefault(key, {})[metric] = float(np.mean(v))
            rows.append(_row("**avg**", inputs, mean, names))
    return head + "\n".join(rows) + "\n"


def _row(scene: str, inputs: str, s: dict[str, dict[str, float]], names: list[str]) -> str:
    c = s["cv"]
    cells = [scene, inputs, f"{c['ade']:.3f}/{c['fde']:.3f}", f"{c['nll']:.3f}", f"{100 * c['cov2']:.1f} %"]
    cs = s.get("cv + state")
    cells += ["–", "–"] if cs is None else [f"{cs['nll']:.3f}", f"{100 * cs['cov2']:.1f} %"]
    for n in names:
        m = s.get(n)
        if m is None:
            cells += ["–"] * 4
            continue
        cells += [f"{m['ade']:.3f}/{m['fde']:.3f}", f"{m['nll']:.3f}", f"{100 * m['cov1']:.1f}/{100 * m['cov2']:.1f} %",
                  f"{100 * m['r90']:.1f}/{100 * m['r95']:.1f} %"]
    return "| " + " | ".join(cells) + " |"
