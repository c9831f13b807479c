"""fit the constant-velocity baseline's per-step covariance on ETH/UCY

`coop fit-cv [--fold NAME ...]`: `ego.training.fit_cv.fit_folds`, one cv_<fold>.json per fold (default:
every fold and 'default') in ego/models/.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ego.forecast.registry import MODELS_DIR
from ego.training.eth_ucy import FOLDS
from ego.training.fit_cv import fit_folds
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
    for out, windows, covs in fit_folds(args.data, args.fold or [*FOLDS, "default"], args.out_dir):
        sd = covs[[0, -1]][:, [0, 1], [0, 1]] ** 0.5
        print(f"{out}: {windows} windows, sd along/across step 1 {sd[0, 0]:.3f}/{sd[0, 1]:.3f} m, "
              f"step 12 {sd[1, 0]:.3f}/{sd[1, 1]:.3f} m")
    return 0
