"""`coop eval`'s work: each fold's model and the constant-velocity baseline on the fold's test windows.

For a fold, `ego/models/<fold>.pt` forecasts the test windows with N MC-dropout samples; the scores are ADE/FDE
of the predictive mean, Gaussian NLL per step and 1/2-sigma ellipse coverage, beside the constant-velocity
baseline (`cv_<fold>.json`) on the same windows, and best-of-K as an oracle. When `social_<fold>.pt` exists,
the social forecaster is scored on the same windows too, each window with its neighbours from the scene
(`scene_windows`: the other pedestrians over the same 8 observed frames). `markdown_table` lays the folds
out as the per-scene table (with the social columns when every fold has them). Folders given as `versus` have
their own `<fold>.pt` (and regions fit) scored on the same windows with the same samples; `versus_table`
puts every folder's model beside constant velocity.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ego.forecast.constant_velocity import ConstantVelocityForecaster
from ego.forecast.lstm_runtime import load_torchscript
from ego.forecast.regions import (
    FIT_COVERAGES,
    SIGMA_COVERAGES,
    Regions,
    gaussian_radii,
    mahalanobis_sq,
    region_coverage,
    region_nll,
    regions_for_model,
)
from ego.forecast.registry import MODELS_DIR
from ego.training.eth_ucy import load_split
from ego.training.evaluate import gaussian_scores, predictive_from_samples, score_samples
from ego.training.figures import plot_examples
from ego.training.metrics import NOMINAL_1SIGMA, NOMINAL_2SIGMA, ade_fde
from ego.training.scene_windows import load_scene_split
from shared.errors import ConfigError


def sample_windows(module: torch.jit.ScriptModule, obs: np.ndarray, n: int, seed: int, batch: int = 64) -> np.ndarray:
    """MC-dropout samples (W, N, 12, 5) in the windows' frame, `batch` windows x N samples per call."""
    torch.manual_seed(seed)
    out = []
    with torch.inference_mode():
        for i in range(0, len(obs), batch):
            out.append(module(torch.as_tensor(obs[i : i + batch]), n).numpy().astype(np.float64))
    return np.concatenate(out, 0)


def sample_scene_windows(module: torch.jit.ScriptModule, obs: np.ndarray, neighbours: np.ndarray, mask: np.ndarray,
                         n: int, seed: int, batch: int = 64) -> np.ndarray:
    """MC-dropout samples (W, N, 12, 5) of a social module for scene windows (`obs` (W, 8, 4), `neighbours`
    (W, K, 8, 4), `mask` (W, K, 8)), `batch` windows x N samples per call."""
    torch.manual_seed(seed)
    out = []
    with torch.inference_mode():
        for i in range(0, len(obs), batch):
            s = slice(i, i + batch)
            out.append(module.scene_samples(torch.as_tensor(obs[s]), torch.as_tensor(neighbours[s]),
                                            torch.as_tensor(mask[s]), n, True).numpy().astype(np.float64))
    return np.concatenate(out, 0)


def neighbour_ablation(module: torch.jit.ScriptModule, obs: np.ndarray, neighbours: np.ndarray, mask: np.ndarray,
                       truth: np.ndarray, batch: int = 512) -> dict[str, dict[str, float]]:
    """ADE/FDE (m) of a social module's deterministic pass (dropout off) with the windows' neighbours and with
    every neighbour hidden (mask False): what the social context adds to the mean."""
    out: dict[str, dict[str, float]] = {}
    for name, m in (("neighbours", mask), ("hidden", np.zeros_like(mask))):
        parts = []
        with torch.inference_mode():
            for i in range(0, len(obs), batch):
                s = slice(i, i + batch)
                parts.append(module.scene_samples(torch.as_tensor(obs[s]), torch.as_tensor(neighbours[s]),
                                                  torch.as_tensor(m[s]), 1, False)[:, 0, :, 0:2].numpy())
        ade, fde = ade_fde(np.concatenate(parts).astype(np.float64), truth)
        out[name] = {"ade": ade, "fde": fde}
    return out


def evaluate_fold(data: Path, models_dir: Path, fold: str, samples: int, best_of: int, seed: int,
                  max_windows: int, figure: Path, versus: list[Path] | None = None) -> dict[str, object]:
    """Scores of `models_dir`/<fold>.pt (`samples` MC-dropout samples per window, best-of-`best_of`), of
    social_<fold>.pt if present (as `social`, and its `social_ablation`) and of
    cv_<fold>.json (beside the models, else the shipped one) on the test windows of `fold` (at most `max_windows`, 0: all, a `seed`ed subset), and a
    PNG of four example forecasts at `figure`. Each folder of `versus` has its <fold>.pt scored on the same
    windows (`versus`: {folder: scores}, as `scores` without best-of). Returns {windows, samples, scores,
    seconds[, social, social_ablation, versus]}."""
    t0 = time.perf_counter()
    model_path = models_dir / f"{fold}.pt"
    cv_path = models_dir / f"cv_{fold}.json"
    if not cv_path.is_file():  # the CV fit depends on the fold's data only: the shipped one serves any models_dir
        cv_path = MODELS_DIR / f"cv_{fold}.json"
    for p in (model_path, cv_path, *(d / f"{fold}.pt" for d in versus or [])):
        if not p.is_file():
            raise ConfigError(f"{p}: missing (run `coop train --fold {fold}` and `coop fit-cv`)")
    module = load_torchscript(model_path)
    social_path = models_dir / f"social_{fold}.pt"
    scene = load_scene_split(data, fold, "test") if social_path.is_file() else None
    test = scene.windows if scene is not None else load_split(data, fold, "test")
    if max_windows and len(test) > max_windows:
        pick_w = np.random.default_rng(seed).permutation(len(test))[:max_windows]
        test = test.subset(pick_w)
        scene = scene.subset(pick_w) if scene is not None else None
    truth = test.future.astype(np.float64)
    drawn = sample_windows(module, test.obs, samples, seed)
    scale = module.cov_scale.numpy().astype(np.float64)
    scores: dict[str, Any] = dict(score_samples(drawn, truth, scale, best_of))
    cv_means, cv_covs = ConstantVelocityForecaster.load(cv_path).forecast(test.obs.astype(np.float64))
    scores["constant_velocity"] = gaussian_scores(cv_means, cv_covs, truth)
    means, covs = predictive_from_samples(drawn, False, scale)
    regions = regions_for_model(model_path)
    if regions is not None:
        scores["regions"] = region_scores(means, covs, truth, regions, last_speeds(test.obs))
        cv_d2 = mahalanobis_sq(cv_means, cv_covs, truth)
        scores["regions"]["cv_gaussian"] = {f"{p:.4f}": float(np.mean(cv_d2 <= r * r))
                                            for p, r in zip(FIT_COVERAGES, gaussian_radii(FIT_COVERAGES)[0])}
    other = {str(d): model_scores(d / f"{fold}.pt", test.obs, truth, samples, seed) for d in versus or []}
    if scene is not None:
        social = load_torchscript(social_path)
        s_drawn = sample_scene_windows(social, scene.windows.obs, scene.neighbours, scene.mask, samples, seed)
        s_scale = social.cov_scale.numpy().astype(np.float64)
    result: dict[str, object] = {"windows": len(test), "samples": samples, "scores": scores}
    if other:
        result["versus"] = other
    if scene is not None:
        result["social"] = score_samples(s_drawn, truth, s_scale, best_of)
        result["social_ablation"] = neighbour_ablation(social, scene.windows.obs, scene.neighbours, scene.mask, truth)
    result["seconds"] = round(time.perf_counter() - t0, 1)
    pick = np.random.default_rng(seed).choice(len(test), size=min(4, len(test)), replace=False)
    figure.parent.mkdir(parents=True, exist_ok=True)
    plot_examples(figure, f"{fold}: {samples} MC-dropout samples, calibrated", test.obs[pick],
                  truth[pick], means[pick], covs[pick], cv_means[pick])
    return result


def model_scores(path: Path, obs: np.ndarray, truth: np.ndarray, samples: int, seed: int) -> dict[str, Any]:
    """The scores of the model file `path` on windows `obs` (W, 8, 4) against `truth` (W, 12, 2), as
    `evaluate_fold` scores its own (no best-of), with its regions' scores when it has a fit."""
    module = load_torchscript(path)
    drawn = sample_windows(module, obs, samples, seed)
    scale = module.cov_scale.numpy().astype(np.float64)
    scores: dict[str, Any] = dict(score_samples(drawn, truth, scale, 0))
    regions = regions_for_model(path)
    if regions is not None:
        means, covs = predictive_from_samples(drawn, False, scale)
        scores["regions"] = region_scores(means, covs, truth, regions)
    return scores


def versus_table(results: dict[str, dict[str, object]], models_dir: Path) -> str:
    """Every folder's fold model beside constant velocity on the same windows: ADE/FDE, NLL, 1σ/2σ coverage of
    the Gaussian and how many of the five calibrated region levels lie within ±3 % (with the regions' NLL),
    per scene and averaged; "" without `versus` folders."""
    first = next(iter(results.values()))
    if "versus" not in first:
        return ""
    others = first["versus"]
    assert isinstance(others, dict)
    dirs = [str(models_dir), *others]
    head = "| scene | " + " | ".join(f"{d} ADE/FDE, NLL, cov 1σ/2σ, regions ±3 % (NLL)" for d in dirs) + \
        " | CV ADE/FDE, NLL, cov 1σ/2σ |"
    rows = [head, "|---|" + "---|" * (len(dirs) + 1)]
    acc: dict[int, list[list[float]]] = {}
    for fold, r in results.items():
        own = r["scores"]
        assert isinstance(own, dict)
        vs = r["versus"]
        assert isinstance(vs, dict)
        cells = []
        for i, s in enumerate([own, *(vs[d] for d in dirs[1:])]):
            c = s["calibrated"]
            g = s.get("regions")
            within = (sum(abs(g["calibrated"][f"{p:.4f}"] - p) <= 0.03 for p in FIT_COVERAGES) if g else float("nan"))
            v = [c["ade"], c["fde"], c["nll"], c["cov1"], c["cov2"], within, g["nll"] if g else float("nan")]
            acc.setdefault(i, []).append(v)
            cells.append(_versus_cell(v))
        cv = own["constant_velocity"]
        v = [cv["ade"], cv["fde"], cv["nll"], cv["cov1"], cv["cov2"]]
        acc.setdefault(len(dirs), []).append(v)
        rows.append(f"| {fold} | " + " | ".join(cells) + f" | {_versus_cell(v)} |")
    if len(results) > 1:
        means = [np.mean(np.array(acc[i])[:, :5], axis=0).tolist() for i in range(len(dirs) + 1)]
        within = [np.array(acc[i])[:, 5] for i in range(len(dirs))]
        totals = [f"{int(np.nansum(w))} of {5 * len(results)}" if np.all(np.isfinite(w)) else "–" for w in within]
        rows.append("| **avg** | " + " | ".join(_versus_cell(m[:5], total) for m, total in zip(means, totals))
                    + f" | {_versus_cell(means[-1])} |")
    return ("\nEvery folder's model on the same windows with the same samples (`coop eval --versus DIR`).\n\n"
            + "\n".join(rows) + "\n")


def _versus_cell(v: list[float], total: str = "") -> str:
    """ADE/FDE, NLL, cov 1σ/2σ[, regions within ±3 % (regions NLL)] of one model on one scene."""
    text = f"{v[0]:.3f}/{v[1]:.3f}, {v[2]:.3f}, {100 * v[3]:.1f}/{100 * v[4]:.1f} %"
    if total:
        return text + f", {total}"
    if len(v) > 5:
        return text + (f", {int(v[5])} of 5 ({v[6]:.3f})" if v[5] == v[5] else ", –")
    return text


# m/s, the edges of the observed-speed bins the regions' coverage is also reported in (standing, slow, walking)
SPEED_BINS = (0.1, 0.4, 0.8, 1.2)


def last_speeds(obs: np.ndarray) -> np.ndarray:
    """(W,) m/s: the speed of each window's last observed state (`obs` (W, 8, 4) {x, y, u, v})."""
    return np.hypot(obs[:, -1, 2], obs[:, -1, 3]).astype(np.float64)


def speed_bin_labels() -> list[str]:
    """The labels of the bins SPEED_BINS cuts speeds into: '< 0.1', '0.1-0.4', ..., '>= 1.2' (m/s)."""
    e = SPEED_BINS
    return [f"< {e[0]:g}", *(f"{a:g}-{b:g}" for a, b in zip(e[:-1], e[1:])), f">= {e[-1]:g}"]


def region_scores(means: np.ndarray, covs: np.ndarray, truth: np.ndarray, regions: Regions,
                  speeds: np.ndarray | None = None) -> dict[str, Any]:
    """Coverage at FIT_COVERAGES of the fitted regions and of the Gaussian's own ellipses, and the NLL of the
    density the regions imply (nats per step), for `means` (W, 12, 2), `covs` (W, 12, 2, 2), `truth` (W, 12, 2);
    with `speeds` (W,) m/s, also the fitted regions' 1/2/3-sigma coverage per bin of SPEED_BINS (`by_speed`:
    label -> {windows, coverage}; a bin without windows is left out)."""
    d2 = mahalanobis_sq(means, covs, truth)
    fitted = region_coverage(d2, regions.radii_for(FIT_COVERAGES)).mean(0)
    gauss = region_coverage(d2, gaussian_radii(FIT_COVERAGES)).mean(0)
    out: dict[str, Any] = {"calibrated": {f"{p:.4f}": float(c) for p, c in zip(FIT_COVERAGES, fitted)},
                           "gaussian": {f"{p:.4f}": float(c) for p, c in zip(FIT_COVERAGES, gauss)},
                           "nll": region_nll(d2, covs, regions.coverages, regions.radii)}
    if speeds is not None:
        which = np.digitize(speeds, SPEED_BINS)
        radii = regions.radii_for(SIGMA_COVERAGES)
        out["by_speed"] = {
            label: {"windows": int(np.sum(which == b)),
                    "coverage": {f"{p:.4f}": float(c)
                                 for p, c in zip(SIGMA_COVERAGES, region_coverage(d2[which == b], radii).mean(0))}}
            for b, label in enumerate(speed_bin_labels()) if np.any(which == b)}
    return out


def speed_table(results: dict[str, dict[str, object]]) -> str:
    """The calibrated regions' 1/2/3-sigma coverage per scene and bin of observed speed ("" when no fold has
    them): where a region fitted over all speeds holds too much or too little."""
    labels = speed_bin_labels()
    rows = ["| scene | " + " | ".join(f"{lab} m/s" for lab in labels) + " |", "|---|" + "---|" * len(labels)]
    for fold, r in results.items():
        s = r["scores"]
        assert isinstance(s, dict)
        by = (s.get("regions") or {}).get("by_speed")
        if not by:
            continue
        cells = []
        for lab in labels:
            b = by.get(lab)
            cells.append("–" if b is None else " / ".join(f"{100 * b['coverage'][f'{p:.4f}']:.0f}"
                                                        for p in SIGMA_COVERAGES) + f" ({b['windows']})")
        rows.append(f"| {fold} | " + " | ".join(cells) + " |")
    if len(rows) == 2:
        return ""
    names = " / ".join(f"{100 * p:.1f}" for p in SIGMA_COVERAGES)
    return (f"\nThe calibrated regions' coverage ({names} % nominal) by the speed of the last observed state, "
            "per scene (windows in parentheses). The radii are fitted over all speeds.\n\n" + "\n".join(rows) + "\n")


def regions_table(results: dict[str, dict[str, object]]) -> str:
    """Coverage of the calibrated regions beside the Gaussian ellipses', and their NLL beside the
    constant-velocity Gaussian's, per scene (folds without a regions fit are left out)."""
    names = " / ".join(f"{100 * p:.1f}" for p in FIT_COVERAGES)
    rows = [f"| scene | regions cov {names} % | Gaussian cov {names} % | CV cov {names} % | within ±3 % "
            "| regions NLL | LSTM Gaussian NLL | CV NLL |", "|---|---|---|---|---|---|---|---|"]
    for fold, r in results.items():
        s = r["scores"]
        assert isinstance(s, dict)
        g = s.get("regions")
        if g is None:
            continue
        cal = [g["calibrated"][f"{p:.4f}"] for p in FIT_COVERAGES]
        gau = [g["gaussian"][f"{p:.4f}"] for p in FIT_COVERAGES]
        cv = [g["cv_gaussian"][f"{p:.4f}"] for p in FIT_COVERAGES]
        ok = sum(abs(c - p) <= 0.03 for c, p in zip(cal, FIT_COVERAGES))
        rows.append(f"| {fold} | {' / '.join(f'{100 * c:.1f}' for c in cal)} | "
                    f"{' / '.join(f'{100 * c:.1f}' for c in gau)} | {' / '.join(f'{100 * c:.1f}' for c in cv)} | "
                    f"{ok} of 5 | {g['nll']:.3f} | {s['calibrated']['nll']:.3f} | "
                    f"{s['constant_velocity']['nll']:.3f} |")
    head = ("\nCalibrated regions (Mahalanobis radii per step fitted on each fold's validation split, "
            "`coop fit-regions`) on the test windows; NLL of the density the regions imply (ego/forecast/regions.py "
            "`region_nll`), nats per step.\n\n")
    return head + "\n".join(rows) + "\n" if len(rows) > 2 else ""


def markdown_table(results: dict[str, dict[str, object]], samples: int) -> str:
    """The per-scene table (and the average over scenes) as Markdown."""
    social = all("social" in r for r in results.values())
    rows = ["| scene | windows | LSTM ADE/FDE | CV ADE/FDE | LSTM NLL | CV NLL | LSTM cov 1σ/2σ | CV cov 1σ/2σ "
            "| raw cov 2σ | paper-variant cov 2σ | best-of-20 ADE/FDE |"
            + (" Social ADE/FDE | Social NLL | Social cov 1σ/2σ | Social best-of-20 ADE/FDE |" if social else ""),
            "|---|---|---|---|---|---|---|---|---|---|---|" + ("---|---|---|---|" if social else "")]
    keys = ("ade", "fde", "nll", "cov1", "cov2")
    acc: dict[str, list[float]] = {}
    for fold, r in results.items():
        s = r["scores"]
        assert isinstance(s, dict)
        c, v, raw, paper = s["calibrated"], s["constant_velocity"], s["raw"], s["spread_only"]
        bo = s.get("best_of", {"ade": float("nan"), "fde": float("nan")})
        vals = [*(c[k] for k in keys), *(v[k] for k in keys), raw["cov2"], paper["cov2"], bo["ade"], bo["fde"]]
        if social:
            sc = r["social"]
            assert isinstance(sc, dict)
            sbo = sc.get("best_of", {"ade": float("nan"), "fde": float("nan")})
            vals += [*(sc["calibrated"][k] for k in keys), sbo["ade"], sbo["fde"]]
        for i, x in enumerate(vals):
            acc.setdefault(str(i), []).append(x)
        rows.append(_row(fold, str(r["windows"]), vals))
    if len(results) > 1:
        rows.append(_row("**avg**", "", [float(np.mean(acc[str(i)])) for i in range(len(acc))]))
    head = (f"Per-scene test windows (leave one scene out), predictive mean and calibrated covariance from "
            f"N = {samples} MC-dropout samples; nominal coverage {100 * NOMINAL_1SIGMA:.1f} % / "
            f"{100 * NOMINAL_2SIGMA:.1f} %. NLL in nats per step. 'raw': total variance before calibration; "
            f"'paper variant': spread of the sample means only. Best-of-20 is an oracle metric."
            + (" Social: the social forecaster (calibrated, same windows, neighbours from the scene's same 8 "
               "observed frames)." if social else "") + "\n\n")
    return head + "\n".join(rows) + "\n"


def _row(name: str, windows: str, v: list[float]) -> str:
    row = (f"| {name} | {windows} | {v[0]:.3f}/{v[1]:.3f} | {v[5]:.3f}/{v[6]:.3f} | {v[2]:.3f} | {v[7]:.3f} "
           f"| {100 * v[3]:.1f}/{100 * v[4]:.1f} % | {100 * v[8]:.1f}/{100 * v[9]:.1f} % | {100 * v[10]:.1f} % "
           f"| {100 * v[11]:.1f} % | {v[12]:.3f}/{v[13]:.3f} |")
    if len(v) > 14:  # the social columns
        row += (f" {v[14]:.3f}/{v[15]:.3f} | {v[16]:.3f} | {100 * v[17]:.1f}/{100 * v[18]:.1f} % "
                f"| {v[19]:.3f}/{v[20]:.3f} |")
    return row
