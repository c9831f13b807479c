"""fit each fold model's calibrated forecast regions (Mahalanobis radii per step) on its validation split

`coop fit-regions [--fold NAME ...]`: `ego.training.fit_regions.fit_folds`, one <fold>.regions.json beside
each <fold>.pt (default: every fold and 'default') in ego/models/; coop-ego publishes the 90/95 % radii.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from ego.forecast.regions import FIT_COVERAGES
from ego.forecast.registry import MODELS_DIR
from ego.training.eth_ucy import FOLDS
from ego.training.fit_regions import fit_folds
from shared.errors import ConfigError
from shared.paths import default_data_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=default_data_dir("eth_ucy"),
                        help="ETH/UCY folder (default ../shared/data/eth_ucy)")
    parser.add_argument("--fold", choices=[*FOLDS, "default"], action="append",
                        help="fit this model on its val split (repeatable; default: every fold and 'default')")
    parser.add_argument("--models-dir", type=Path, default=MODELS_DIR, help="where <fold>.pt are; the fits go beside")
    parser.add_argument("--samples", type=int, default=100, help="MC-dropout samples per window (N)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sampling and of the window subset")
    parser.add_argument("--max-windows", type=int, default=0, help="fit on at most this many val windows (0: all)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")


def run(args: argparse.Namespace) -> int:
    if args.data is None:
        raise ConfigError("--data: ETH/UCY folder not given and ../shared/data/eth_ucy not found")
    if args.samples < 2:
        raise ConfigError(f"--samples {args.samples}: expected an integer >= 2")
    torch.set_num_threads(args.threads)
    for out, windows, regions in fit_folds(args.data, args.models_dir, args.fold or [*FOLDS, "default"],
                                           args.samples, args.seed, args.max_windows):
        r = regions.radii_for(FIT_COVERAGES)
        names = "/".join(f"{100 * p:.1f}" for p in FIT_COVERAGES)
        print(f"{out}: {windows} val windows; radii {names} % at step 1: "
              + " ".join(f"{x:.2f}" for x in r[0]) + "; step 12: " + " ".join(f"{x:.2f}" for x in r[-1])
              + " (Gaussian: 1.00 2.00 3.00 2.15 2.45)", flush=True)
    return 0
