"""`coop eval`: per-scene table of every fold's model against constant velocity, in one run.

For each fold, `ego/models/<fold>.pt` forecasts the fold's test windows with N MC-dropout samples; the
table gives ADE/FDE of the predictive mean, Gaussian NLL per step and 1/2-sigma ellipse coverage, the
constant-velocity baseline (`cv_<fold>.json`) on the same windows, and best-of-20 as an oracle column.
Writes EVAL.md, EVAL.json and one PNG of example forecasts per fold.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from ego.forecast.constant_velocity import ConstantVelocityForecaster
from ego.forecast.eth_ucy import FOLDS, load_split
from ego.forecast.evaluate import gaussian_scores, predictive_from_samples, score_samples
from ego.forecast.factory import MODELS_DIR
from ego.forecast.figures import plot_examples
from ego.forecast.metrics import NOMINAL_1SIGMA, NOMINAL_2SIGMA
from ego.forecast.train import load_torchscript
from shared.errors import ConfigError
from shared.paths import default_data_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=default_data_dir("eth_ucy"),
                        help="ETH/UCY folder (default ../shared/data/eth_ucy)")
    parser.add_argument("--models-dir", type=Path, default=MODELS_DIR, help="where <fold>.pt and cv_<fold>.json are")
    parser.add_argument("--fold", choices=FOLDS, action="append", help="only these folds (default: all five)")
    parser.add_argument("--samples", type=int, default=100, help="MC-dropout samples per window (N)")
    parser.add_argument("--best-of", type=int, default=20, help="oracle best-of-K column (0: none)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--max-windows", type=int, default=0, help="evaluate at most this many windows per scene")
    parser.add_argument("--out-dir", type=Path, default=MODELS_DIR, help="where EVAL.md/.json and figures go")
    parser.add_argument("--name", default="EVAL", help="file stem of the Markdown/JSON outputs")


def sample_windows(module: torch.jit.ScriptModule, obs: np.ndarray, n: int, seed: int, batch: int = 64) -> np.ndarray:
    """MC-dropout samples (W, N, 12, 5) in the windows' frame, `batch` windows x N samples per call."""
    torch.manual_seed(seed)
    out = []
    with torch.inference_mode():
        for i in range(0, len(obs), batch):
            out.append(module(torch.as_tensor(obs[i : i + batch]), n).numpy().astype(np.float64))
    return np.concatenate(out, 0)


def run(args: argparse.Namespace) -> int:
    if args.data is None:
        raise ConfigError("--data: ETH/UCY folder not given and ../shared/data/eth_ucy not found")
    torch.set_num_threads(args.threads)
    folds = args.fold or list(FOLDS)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, object]] = {}
    for fold in folds:
        t0 = time.perf_counter()
        model_path = args.models_dir / f"{fold}.pt"
        cv_path = args.models_dir / f"cv_{fold}.json"
        for p in (model_path, cv_path):
            if not p.is_file():
                raise ConfigError(f"{p}: missing (run `coop train --fold {fold}` and `coop fit-cv`)")
        module = load_torchscript(model_path)
        test = load_split(args.data, fold, "test")
        if args.max_windows and len(test) > args.max_windows:
            test = test.subset(np.random.default_rng(args.seed).permutation(len(test))[: args.max_windows])
        truth = test.future.astype(np.float64)
        samples = sample_windows(module, test.obs, args.samples, args.seed)
        scale = module.cov_scale.numpy().astype(np.float64)
        scores = score_samples(samples, truth, scale, args.best_of)
        cv_means, cv_covs = ConstantVelocityForecaster.load(cv_path).forecast(test.obs.astype(np.float64))
        scores["constant_velocity"] = gaussian_scores(cv_means, cv_covs, truth)
        results[fold] = {"windows": len(test), "samples": args.samples, "scores": scores,
                         "seconds": round(time.perf_counter() - t0, 1)}
        means, covs = predictive_from_samples(samples, False, scale)
        pick = np.random.default_rng(args.seed).choice(len(test), size=min(4, len(test)), replace=False)
        fig = args.out_dir / "figures" / f"{fold}.png"
        fig.parent.mkdir(parents=True, exist_ok=True)
        plot_examples(fig, f"{fold}: {args.samples} MC-dropout samples, calibrated", test.obs[pick],
                      truth[pick], means[pick], covs[pick], cv_means[pick])
        print(f"{fold}: {len(test)} windows in {results[fold]['seconds']} s", flush=True)
    table = markdown_table(results, args.samples)
    print(table)
    (args.out_dir / f"{args.name}.md").write_text(table)
    (args.out_dir / f"{args.name}.json").write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {args.out_dir / (args.name + '.md')}, .json and figures/")
    return 0


def markdown_table(results: dict[str, dict[str, object]], samples: int) -> str:
    """The per-scene table (and the average over scenes) as Markdown."""
    rows = ["| scene | windows | LSTM ADE/FDE | CV ADE/FDE | LSTM NLL | CV NLL | LSTM cov 1σ/2σ | CV cov 1σ/2σ "
            "| raw cov 2σ | paper-variant cov 2σ | best-of-20 ADE/FDE |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    keys = ("ade", "fde", "nll", "cov1", "cov2")
    acc: dict[str, list[float]] = {}
    for fold, r in results.items():
        s = r["scores"]
        assert isinstance(s, dict)
        c, v, raw, paper = s["calibrated"], s["constant_velocity"], s["raw"], s["spread_only"]
        bo = s.get("best_of", {"ade": float("nan"), "fde": float("nan")})
        vals = [*(c[k] for k in keys), *(v[k] for k in keys), raw["cov2"], paper["cov2"], bo["ade"], bo["fde"]]
        for i, x in enumerate(vals):
            acc.setdefault(str(i), []).append(x)
        rows.append(_row(fold, str(r["windows"]), vals))
    if len(results) > 1:
        rows.append(_row("**avg**", "", [float(np.mean(acc[str(i)])) for i in range(len(acc))]))
    head = (f"Per-scene test windows (leave one scene out), predictive mean and calibrated covariance from "
            f"N = {samples} MC-dropout samples; nominal coverage {100 * NOMINAL_1SIGMA:.1f} % / "
            f"{100 * NOMINAL_2SIGMA:.1f} %. NLL in nats per step. 'raw': total variance before calibration; "
            f"'paper variant': spread of the sample means only. Best-of-20 is an oracle metric.\n\n")
    return head + "\n".join(rows) + "\n"


def _row(name: str, windows: str, v: list[float]) -> str:
    return (f"| {name} | {windows} | {v[0]:.3f}/{v[1]:.3f} | {v[5]:.3f}/{v[6]:.3f} | {v[2]:.3f} | {v[7]:.3f} "
            f"| {100 * v[3]:.1f}/{100 * v[4]:.1f} % | {100 * v[8]:.1f}/{100 * v[9]:.1f} % | {100 * v[10]:.1f} % "
            f"| {100 * v[11]:.1f} % | {v[12]:.3f}/{v[13]:.3f} |")
