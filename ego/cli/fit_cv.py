"""`coop fit-cv`: fits the constant-velocity baseline's per-step covariance on training windows."""

from __future__ import annotations

import argparse
from pathlib import Path

from ego.forecast.constant_velocity import ConstantVelocityForecaster, fit_canonical_covariance
from ego.forecast.eth_ucy import FOLDS, load_all_sources, load_split
from ego.forecast.factory import MODELS_DIR
from shared.errors import ConfigError
from shared.paths import default_data_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=default_data_dir("eth_ucy"),
                        help="ETH/UCY folder (default ../shared/data/eth_ucy)")
    parser.add_argument("--fold", choices=FOLDS, action="append",
                        help="fit on this fold's train split (repeatable; default: every fold and 'default')")
    parser.add_argument("--out-dir", type=Path, default=MODELS_DIR, help="where cv_<fold>.json files go")


def run(args: argparse.Namespace) -> int:
    if args.data is None:
        raise ConfigError("--data: ETH/UCY folder not given and ../shared/data/eth_ucy not found")
    targets = args.fold or [*FOLDS, "default"]
    args.out_dir.mkdir(parents=True, exist_ok=True)
    for target in targets:
        train = load_all_sources(args.data, "train") if target == "default" else load_split(args.data, target, "train")
        covs = fit_canonical_covariance(train.obs, train.future)
        out = args.out_dir / f"cv_{target}.json"
        trained_on = "train split of every source" if target == "default" else f"{target}/train"
        ConstantVelocityForecaster(covs).save(out, {"trained_on": trained_on, "windows": len(train)})
        sd = covs[[0, -1]][:, [0, 1], [0, 1]] ** 0.5
        print(f"{out}: {len(train)} windows, sd along/across step 1 {sd[0, 0]:.3f}/{sd[0, 1]:.3f} m, "
              f"step 12 {sd[1, 0]:.3f}/{sd[1, 1]:.3f} m")
    return 0
