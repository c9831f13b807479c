"""how far the offline regions' miss on each test scene is a shift no validation-only fit can learn

`coop region-shift [--fold NAME ...]`: `ego.training.region_shift.fold_shift` for each fold. The 1/2/3-sigma
coverage on the test scene of the shipped per-step radii, of radii per bin of observed speed and of a local
fit over the k validation windows nearest in speed, roughness and crowding, all fitted on the fold's
validation windows only; and the radius the test scene itself needs, over the shipped one. Prints a Markdown
table (also written to --out, and the figures to --json).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from ego.forecast.registry import MODELS_DIR
from ego.training.eth_ucy import FOLDS
from ego.training.region_shift import fold_shift, shift_table
from shared.errors import ConfigError
from shared.paths import default_data_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=default_data_dir("eth_ucy"),
                        help="ETH/UCY folder (default ../shared/data/eth_ucy)")
    parser.add_argument("--models-dir", type=Path, default=MODELS_DIR,
                        help="where <fold>.pt and <fold>.regions.json are")
    parser.add_argument("--fold", choices=FOLDS, action="append", help="only these folds (default: all five)")
    parser.add_argument("--samples", type=int, default=100, help="MC-dropout samples per window (N)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sampling, the noise draw and subsets")
    parser.add_argument("--k", type=int, default=300, help="validation windows of the local fit (default 300)")
    parser.add_argument("--max-windows", type=int, default=0, help="at most this many windows per split (0: all)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--out", type=Path, help="also write the Markdown table here")
    parser.add_argument("--json", type=Path, help="also write the figures here")


def run(args: argparse.Namespace) -> int:
    if args.data is None:
        raise ConfigError("--data: ETH/UCY folder not given and ../shared/data/eth_ucy not found")
    if args.samples < 2:
        raise ConfigError(f"--samples {args.samples}: expected an integer >= 2")
    if args.k < 1:
        raise ConfigError(f"--k {args.k}: expected an integer >= 1")
    torch.set_num_threads(args.threads)
    results = {}
    for fold in args.fold or FOLDS:
        results[fold] = fold_shift(args.data, args.models_dir, fold, args.samples, args.seed, args.k, args.max_windows)
        print(f"{fold}: {results[fold]['val_windows']} val / {results[fold]['test_windows']} test windows", flush=True)
    table = shift_table(results)
    print(table)
    if args.out:
        args.out.write_text(table + "\n")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    return 0
