"""per-scene ADE/FDE, NLL and coverage of every fold's forecaster vs CV

`coop eval`: per-scene table of every fold's model against constant velocity, in one run
(`ego.training.fold_eval`). For each fold, `ego/models/<fold>.pt` forecasts the fold's test windows with N
MC-dropout samples; the table gives ADE/FDE of the predictive mean, Gaussian NLL per step and 1/2-sigma
ellipse coverage, the constant-velocity baseline (`cv_<fold>.json`) on the same windows, and best-of-20 as
an oracle column. When every evaluated fold also has `social_<fold>.pt` (`coop train --kind social`), the
social forecaster's columns (ADE/FDE, NLL, coverage, best-of-20) follow, on the same windows with their
neighbours from the scene. Writes EVAL.md, EVAL.json and one PNG of example forecasts per fold.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

from ego.config import CalibrationConfig
from ego.forecast.lstm_runtime import LstmForecaster
from ego.forecast.regions import regions_for_model
from ego.forecast.registry import MODELS_DIR
from ego.training.eth_ucy import FOLDS
from ego.training.fold_eval import evaluate_fold, markdown_table, regions_table, speed_table, versus_table
from ego.training.noise_eval import noise_fold, noise_table
from ego.training.online_eval import online_fold, online_table
from shared.errors import ConfigError
from shared.paths import default_data_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=default_data_dir("eth_ucy"),
                        help="ETH/UCY folder (default ../shared/data/eth_ucy)")
    parser.add_argument("--models-dir", type=Path, default=MODELS_DIR, help="where <fold>.pt, cv_<fold>.json (and social_<fold>.pt) are")
    parser.add_argument("--fold", choices=FOLDS, action="append", help="only these folds (default: all five)")
    parser.add_argument("--samples", type=int, default=100, help="MC-dropout samples per window (N)")
    parser.add_argument("--best-of", type=int, default=20, help="oracle best-of-K column (0: none)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the MC-dropout sampling (default 0)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--max-windows", type=int, default=0, help="evaluate at most this many windows per scene")
    parser.add_argument("--out-dir", type=Path, default=MODELS_DIR, help="where EVAL.md/.json and figures go")
    parser.add_argument("--name", default="EVAL", help="file stem of the Markdown/JSON outputs")
    parser.add_argument("--online", action="store_true",
                        help="instead: stream each test scene in time order through the ego's online calibration "
                             "and print the coverage of its 90/95 %% regions after the first 60 s, static vs online")
    parser.add_argument("--gamma", type=float, default=CalibrationConfig().gamma,
                        help="--online: the ACI step per check (default: the ego's calibration.gamma)")
    parser.add_argument("--warmup-s", type=float, default=60.0, help="--online: seconds of each scene not counted")
    parser.add_argument("--targets", type=coverage_arg, nargs="+", metavar="P",
                        help="--online: the coverages calibrated, fractions or Ks for the Gaussian's K-sigma "
                             "ellipse (1s = 0.3935, 2s = 0.8647, 3s = 0.9889); default: the ego's "
                             "calibration.targets, 0.9 0.95")
    parser.add_argument("--obs-noise", type=float, metavar="M",
                        help="instead: score on the test windows clean and with M m of observation noise smoothed as "
                             "the ego smooths it, the models of --models-dir and of each --versus folder side by side")
    parser.add_argument("--versus", type=Path, action="append", default=[], metavar="DIR",
                        help="another folder of <fold>.pt (and regions fits) scored on the same windows beside --models-dir, "
                             "in a table of its own (and with --obs-noise beside it there; repeatable)")
    parser.add_argument("--split", choices=("test", "val"), default="test",
                        help="--online: the split streamed (val: to choose --gamma without the test scenes)")


def coverage_arg(text: str) -> float:
    """A coverage on the command line: a fraction, or `Ks` for the coverage of a 2-D Gaussian's K-sigma ellipse,
    1 - exp(-K^2 / 2) (what the model's region fit holds for K = 1, 2, 3)."""
    try:
        if text.endswith("s"):
            return 1.0 - math.exp(-float(text[:-1]) ** 2 / 2.0)
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a fraction such as 0.9, or Ks such as 2s") from None


def run(args: argparse.Namespace) -> int:
    if args.data is None:
        raise ConfigError("--data: ETH/UCY folder not given and ../shared/data/eth_ucy not found")
    torch.set_num_threads(args.threads)
    folds = args.fold or list(FOLDS)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    if args.online:
        return run_online(args, folds)
    if args.obs_noise is not None:
        return run_noise(args, folds)
    results: dict[str, dict[str, object]] = {}
    for fold in folds:
        results[fold] = evaluate_fold(args.data, args.models_dir, fold, args.samples, args.best_of, args.seed,
                                      args.max_windows, args.out_dir / "figures" / f"{fold}.png", args.versus)
        print(f"{fold}: {results[fold]['windows']} windows in {results[fold]['seconds']} s", flush=True)
        ab = results[fold].get("social_ablation")
        if isinstance(ab, dict):
            w, h = ab["neighbours"], ab["hidden"]
            print(f"{fold}: social, dropout off: ADE/FDE {w['ade']:.3f}/{w['fde']:.3f} with neighbours, "
                  f"{h['ade']:.3f}/{h['fde']:.3f} with them hidden", flush=True)
    table = (markdown_table(results, args.samples) + regions_table(results) + speed_table(results)
             + versus_table(results, args.models_dir))
    print(table)
    (args.out_dir / f"{args.name}.md").write_text(table)
    (args.out_dir / f"{args.name}.json").write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {args.out_dir / (args.name + '.md')}, .json and figures/")
    return 0


def run_noise(args: argparse.Namespace, folds: list[str]) -> int:
    """`--obs-noise`: each folder's fold models on clean and on smoothed noisy test windows (ego.training.noise_eval)."""
    if not 0.0 < args.obs_noise <= 1.0:
        raise ConfigError(f"--obs-noise {args.obs_noise}: expected a noise in (0, 1] m")
    dirs = [args.models_dir, *args.versus]
    results = {}
    for fold in folds:
        results[fold] = noise_fold(args.data, dirs, fold, args.obs_noise, args.samples, args.seed, args.max_windows)
        print(f"{fold}: {results[fold]['windows']} windows", flush=True)
    table = noise_table(results, dirs, args.obs_noise, args.samples)
    print(table)
    (args.out_dir / f"{args.name}_obs_noise.md").write_text(table)
    print(f"wrote {args.out_dir / (args.name + '_obs_noise.md')}")
    return 0


def run_online(args: argparse.Namespace, folds: list[str]) -> int:
    """`--online`: each fold's model over its test scenes, tick by tick (ego.training.online_eval)."""
    cal = CalibrationConfig()
    if not 1e-5 <= args.gamma <= 0.5:
        raise ConfigError(f"--gamma {args.gamma}: expected a value in [1e-05, 0.5]")
    targets = tuple(args.targets) if args.targets else cal.targets
    if not 1 <= len(targets) <= 8 or not all(0.0 < p < 1.0 for p in targets) or len(set(targets)) != len(targets):
        raise ConfigError(f"--targets {' '.join(map(str, targets))}: expected 1 to 8 different fractions in (0, 1)")
    results = {}
    for fold in folds:
        model = args.models_dir / f"{fold}.pt"
        if not model.is_file():
            raise ConfigError(f"{model}: missing (run `coop train --fold {fold}`)")
        regions = regions_for_model(model)
        forecaster = LstmForecaster(model, n_samples=args.samples, threads=args.threads)
        results[fold] = online_fold(forecaster, args.data, fold, regions, targets, args.gamma, cal.max_log_scale,
                                    args.warmup_s, args.seed, args.split)
        print(f"{fold}: {'fitted' if regions else 'Gaussian'} radii, "
              + ", ".join(f"{k} {s.checks} checks" for k, s in results[fold].items()), flush=True)
    table = online_table(results, targets, args.warmup_s, args.split)
    print(table)
    (args.out_dir / f"{args.name}_online.md").write_text(table)
    print(f"wrote {args.out_dir / (args.name + '_online.md')}")
    return 0
