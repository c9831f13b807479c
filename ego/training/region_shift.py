"""Why the offline regions miss on some test scenes (`coop region-shift`): the shift between the validation
windows a fit can use and the test scene, measured against fits that condition on what a window shows.

For a fold, the squared Mahalanobis distances d² of its model's predictive Gaussian on the fold's validation
windows (as `coop fit-regions` computes them) and on its test windows (as `coop eval` scores them). A test
window's region for coverage p at step k is then taken from the validation windows only, three ways:
- `shipped`: the fold's stored fit (`<fold>.regions.json`), one radius per step;
- `by_speed`: one radius per step and bin of the last observed speed (`fold_eval.SPEED_BINS`);
- `nearest`: per step, the p-quantile of d² among the k validation windows nearest in the window's observable
  features (`window_features`: speed, roughness, neighbours), a local fit.
If a validation-only fit could reach nominal coverage on a test scene, the last two would come close where
the first does not. `own_ratio` is the radius the test scene's own d² needs divided by the shipped one (mean
over steps): the factor no validation-only fit can know.

Pure functions of arrays, plus `fold_shift`, which loads a fold's windows and model.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from ego.forecast.regions import SIGMA_COVERAGES, fit_radii, region_coverage, regions_for_model
from ego.training.fit_regions import fit_windows, model_distances
from ego.training.fold_eval import SPEED_BINS, last_speeds
from ego.training.scene_windows import load_scene_split
from shared.errors import ConfigError

NEAR_RADIUS_M = 4.0  # m: the neighbours a window's crowding feature counts (the social model's radius)
MIN_BIN_WINDOWS = 30  # a speed bin with fewer validation windows takes the radii of all of them


def window_features(obs: np.ndarray, neighbours: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Features (W, 4) of windows `obs` (W, 8, 4) {x, y, u, v} with `neighbours` (W, K, 8, 4) and `mask`
    (W, K, 8), all observable at forecast time: log(speed + 0.05) of the last state (m/s); log(roughness +
    0.005), roughness the RMS second difference of the 8 observed positions (m); log(1 + neighbours within 4 m
    at the last step); log(distance to the nearest neighbour at the last step, capped at 10 m, + 0.1)."""
    pos = obs[:, :, :2].astype(np.float64)
    speed = last_speeds(obs)
    second = np.diff(pos, 2, axis=1)
    rough = np.sqrt(np.mean(np.sum(second * second, -1), 1))
    rel = neighbours[:, :, -1, :2].astype(np.float64) - pos[:, None, -1]
    dist = np.where(mask[:, :, -1], np.hypot(rel[..., 0], rel[..., 1]), np.inf)
    near = np.sum(dist < NEAR_RADIUS_M, 1)
    nearest = np.minimum(dist.min(1, initial=np.inf), 10.0)
    return np.stack([np.log(speed + 0.05), np.log(rough + 0.005), np.log1p(near), np.log(nearest + 0.1)], 1)


def speed_bin_radii(d2_fit: np.ndarray, speed_fit: np.ndarray, speed_test: np.ndarray,
                    coverages: tuple[float, ...]) -> np.ndarray:
    """Radii (W_test, K, C) for each test window from the fit windows of its bin of SPEED_BINS (m/s); a bin with
    fewer than MIN_BIN_WINDOWS fit windows takes the radii of all of them."""
    every = fit_radii(d2_fit, coverages)
    fit_bin, test_bin = np.digitize(speed_fit, SPEED_BINS), np.digitize(speed_test, SPEED_BINS)
    out = np.empty((len(speed_test), *every.shape))
    for b in range(len(SPEED_BINS) + 1):
        rows = d2_fit[fit_bin == b]
        out[test_bin == b] = fit_radii(rows, coverages) if len(rows) >= MIN_BIN_WINDOWS else every
    return out


def nearest_radii(d2_fit: np.ndarray, feat_fit: np.ndarray, feat_test: np.ndarray, k: int,
                  coverages: tuple[float, ...], chunk: int = 2000) -> np.ndarray:
    """Radii (W_test, K, C) for each test window: per step, the square root of the 'higher' p-quantile of d² among
    the `k` fit windows nearest to it in features standardised by the fit windows' mean and deviation.
    ValueError if k is not in [1, W_fit]."""
    if not 1 <= k <= len(d2_fit):
        raise ValueError(f"k: expected 1 <= k <= {len(d2_fit)} fit windows, got {k}")
    mu, sd = feat_fit.mean(0), feat_fit.std(0)
    sd = np.where(sd > 0, sd, 1.0)
    tree = cKDTree((feat_fit - mu) / sd)
    _, idx = tree.query((feat_test - mu) / sd, k=k)
    idx = idx.reshape(len(feat_test), k)
    out = np.empty((len(feat_test), d2_fit.shape[1], len(coverages)))
    for i in range(0, len(feat_test), chunk):
        q = np.quantile(d2_fit[idx[i : i + chunk]], coverages, axis=1, method="higher")  # (C, B, K)
        out[i : i + chunk] = np.sqrt(np.moveaxis(q, 0, -1))
    return out


def shift_scores(d2_fit: np.ndarray, feat_fit: np.ndarray, speed_fit: np.ndarray, d2_test: np.ndarray,
                 feat_test: np.ndarray, speed_test: np.ndarray, shipped: np.ndarray, k: int,
                 coverages: tuple[float, ...] = SIGMA_COVERAGES) -> dict[str, Any]:
    """Coverage at `coverages` on the test windows (d² (W, K), features (W, F), last speeds (W,) m/s) of the
    `shipped` radii (K, C), of radii per speed bin and of the k-nearest local fit, each from the fit windows
    only, and `own_ratio`: the test windows' own radii over the shipped ones, mean over steps (C,)."""
    def pooled(radii: np.ndarray) -> list[float]:  # every (window, step) pair of the test windows
        return region_coverage(d2_test, radii).mean(0).tolist()

    return {
        "shipped": pooled(shipped),
        "by_speed": pooled(speed_bin_radii(d2_fit, speed_fit, speed_test, coverages)),
        "nearest": pooled(nearest_radii(d2_fit, feat_fit, feat_test, k, coverages)),
        "own_ratio": np.mean(fit_radii(d2_test, coverages) / shipped, 0).tolist(),
    }


def fold_shift(data: Path, models_dir: Path, fold: str, samples: int, seed: int, k: int,
               max_windows: int = 0) -> dict[str, Any]:
    """`shift_scores` of `models_dir`/<fold>.pt against its stored regions: d² on the fold's val windows (with
    the model's training observation noise, the draw `coop fit-regions` seeded `seed` uses) and its test
    windows, `samples` MC-dropout samples each; at most `max_windows` of each (a seeded subset; 0: all).
    Returns the scores with `val_windows`, `test_windows` and `k`."""
    model = models_dir / f"{fold}.pt"
    regions = regions_for_model(model) if model.is_file() else None
    if regions is None:
        raise ConfigError(f"{model}: missing, or without its regions fit (run `coop train` and `coop fit-regions`)")
    parts = {}
    for split in ("val", "test"):
        scene = load_scene_split(data, fold, split)
        if max_windows and len(scene) > max_windows:
            scene = scene.subset(np.random.default_rng(seed).permutation(len(scene))[:max_windows])
        w = fit_windows(model, scene.windows, seed) if split == "val" else scene.windows
        parts[split] = (model_distances(model, w.obs, w.future, samples, seed),
                        window_features(w.obs, scene.neighbours, scene.mask), last_speeds(w.obs))
    val_windows, test_windows = len(parts["val"][0]), len(parts["test"][0])
    k = min(k, val_windows)
    scores = shift_scores(*parts["val"], *parts["test"], regions.radii_for(SIGMA_COVERAGES), k)
    return {**scores, "val_windows": val_windows, "test_windows": test_windows, "k": k}


def shift_table(results: dict[str, dict[str, Any]], tolerance: float = 0.03) -> str:
    """Markdown: per fold, the 1/2/3-sigma coverage (%) of the three fits, how many of its levels each holds
    within `tolerance`, and the test scene's own radius over the shipped one."""
    head = ("| scene | val / test windows | shipped per step | per speed bin | k nearest | within ±3 % (shipped / speed /"
            " nearest) | own radius ÷ shipped |\n|---|---|---|---|---|---|---|")
    rows = [head]
    nominal = np.asarray(SIGMA_COVERAGES)
    for fold, r in results.items():
        cells = [" / ".join(f"{100 * c:.1f}" for c in r[m]) for m in ("shipped", "by_speed", "nearest")]
        held = [str(int(np.sum(np.abs(np.asarray(r[m]) - nominal) <= tolerance + 1e-12)))
                for m in ("shipped", "by_speed", "nearest")]
        ratio = " / ".join(f"{x:.2f}" for x in r["own_ratio"])
        rows.append(f"| {fold} | {r['val_windows']} / {r['test_windows']} | {' | '.join(cells)} | "
                    f"{' / '.join(held)} of 3 | {ratio} |")
    return "\n".join(rows)

