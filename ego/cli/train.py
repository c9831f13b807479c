"""train the MC-dropout LSTM (or social) forecaster on ETH/UCY, export TorchScript

`coop train` trains the LSTM forecaster on ETH/UCY and exports TorchScript files to ego/models/
(`ego.training.runs.train_model` per model). `--fold eth` trains without the eth scene (train/val of that fold); `--all-folds` does the five folds one
after another; `--default` trains the shipped default on every source's train split (validated on every
source's val split). Each run writes `<name>.pt` (TorchScript) and `<name>.card.json` (what it was
trained on, with which settings, and its loss history). `--kind social` trains the social forecaster
(ego.training.social_model) on scene windows instead, per fold, writing `social_<fold>.pt` and its card.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Callable
from pathlib import Path

import torch

from ego.forecast.registry import MODELS_DIR
from ego.training.eth_ucy import FOLDS
from ego.training.runs import train_model, train_social_model
from ego.training.social_train import SocialConfig
from ego.training.train import TrainConfig
from shared.errors import ConfigError
from shared.paths import PROJECT_ROOT, default_data_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = TrainConfig()
    sd = SocialConfig()
    parser.add_argument("--kind", choices=("lstm", "social"), default="lstm",
                        help="which forecaster to train (default %(default)s)")
    parser.add_argument("--social-size", type=int, default=sd.social,
                        help="social: attention key/value size (default %(default)s)")
    parser.add_argument("--radius", type=float, default=sd.radius,
                        help="social: neighbours within this many metres count (default %(default)s)")
    parser.add_argument("--neighbours", type=int, default=sd.max_neighbours,
                        help="social: the K nearest neighbours per window (default %(default)s)")
    parser.add_argument("--neighbour-dropout", type=float, default=sd.neighbour_dropout,
                        help="social: probability to hide a neighbour in a training batch (default %(default)s)")
    parser.add_argument("--gate-init", type=float, default=sd.gate_init,
                        help="social: initial logit of the context gate (default %(default)s)")
    parser.add_argument("--social-future", action="store_true",
                        help="social: also attend, at every decoder step, to the neighbours extrapolated by "
                             "constant velocity")
    parser.add_argument("--data", type=Path, default=default_data_dir("eth_ucy"),
                        help="ETH/UCY folder (default ../shared/data/eth_ucy)")
    parser.add_argument("--fold", choices=FOLDS, action="append", help="train without this scene (repeatable)")
    parser.add_argument("--all-folds", action="store_true", help="train the five leave-one-out folds")
    parser.add_argument("--default", action="store_true", help="train the default model on all sources")
    parser.add_argument("--epochs", type=int, default=d.epochs, help="passes over the training set (default %(default)s)")
    parser.add_argument("--batch", type=int, default=d.batch, help="windows per batch (default %(default)s)")
    parser.add_argument("--lr", type=float, default=d.lr, help="Adam learning rate (default %(default)s)")
    parser.add_argument("--hidden", type=int, default=d.hidden, help="LSTM hidden size")
    parser.add_argument("--embed", type=int, default=d.embed, help="input embedding size")
    parser.add_argument("--layers", type=int, choices=(1, 2), default=d.layers,
                        help="LSTM layers on each side (default %(default)s, the paper's)")
    parser.add_argument("--decoder-stride", type=int, choices=(1, 2, 3, 4, 6, 12), default=d.stride,
                        help="forecast steps each decoder step emits (default %(default)s; 2 halves the decoder)")
    parser.add_argument("--dropout", type=float, default=d.dropout, help="dropout probability p")
    parser.add_argument("--seed", type=int, default=d.seed, help="seed of the initial weights and the batches (default %(default)s)")
    parser.add_argument("--patience", type=int, default=d.patience,
                        help="early stop after this many epochs without better val loss (0: off)")
    parser.add_argument("--beta", type=float, default=d.beta,
                        help="beta-NLL weight exponent (0: plain Gaussian NLL, the paper's loss)")
    parser.add_argument("--schedule", choices=("constant", "cosine"), default=d.schedule,
                        help="learning-rate schedule (constant: the paper; cosine: annealed to 0 over --epochs)")
    parser.add_argument("--mse-weight", type=float, default=d.mse_weight,
                        help="add this times the squared error of the mean to the NLL (0: NLL only, the paper)")
    parser.add_argument("--mse-warmup", type=int, default=d.mse_warmup,
                        help="train the mean on squared error alone for this many first epochs (0: none)")
    parser.add_argument("--ema", type=float, default=d.ema,
                        help="validate and keep a moving average of the weights with this decay per step (0: off)")
    parser.add_argument("--obs-noise", type=float, default=d.obs_noise,
                        help="m per axis: train on observed windows with this white position noise, smoothed as "
                             "the ego smooths them (0: clean annotated windows, the paper)")
    parser.add_argument("--obs-noise-uniform", action="store_true",
                        help="draw each window's noise uniformly up to --obs-noise (a range of trackers) instead")
    parser.add_argument("--balance", type=float, default=d.balance,
                        help="weigh a window count(its source file)^-B in batches and validation (0: the files' "
                             "own mix, 1: every source the same; default %(default)s)")
    parser.add_argument("--no-mirror", action="store_true", help="no left/right mirror augmentation")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--calibration-samples", type=int, default=50,
                        help="MC samples for fitting the covariance scale on val (0: no calibration)")
    parser.add_argument("--max-windows", type=int, default=0, help="use at most this many train/val windows")
    parser.add_argument("--out-dir", type=Path, default=MODELS_DIR, help="where the TorchScript model and its report go")
    parser.add_argument("--checkpoint-dir", type=Path, default=PROJECT_ROOT / "runs" / "train",
                        help="where checkpoints go, for --resume")
    parser.add_argument("--resume", action="store_true", help="continue from the run's last checkpoint")


def run(args: argparse.Namespace) -> int:
    if args.data is None:
        raise ConfigError("--data: ETH/UCY folder not given and ../shared/data/eth_ucy not found")
    names = list(FOLDS) if args.all_folds else list(args.fold or [])
    if args.default:
        names.append("default")
    if not names:
        raise ConfigError("coop train: give --fold NAME, --all-folds or --default")
    torch.set_num_threads(args.threads)
    cfg = TrainConfig(epochs=args.epochs, batch=args.batch, lr=args.lr, hidden=args.hidden, embed=args.embed,
                      dropout=args.dropout, seed=args.seed, patience=args.patience, mirror=not args.no_mirror,
                      schedule=args.schedule, beta=args.beta,
                      mse_weight=args.mse_weight, mse_warmup=args.mse_warmup, ema=args.ema,
                      obs_noise=args.obs_noise, obs_noise_uniform=args.obs_noise_uniform,
                      layers=args.layers, stride=args.decoder_stride, balance=args.balance)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    command = "coop " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    if not 0.0 <= args.balance <= 1.0:
        raise ConfigError(f"coop train --balance: expected 0 to 1, got {args.balance}")
    if not 0.0 <= args.obs_noise <= 1.0:
        raise ConfigError(f"coop train --obs-noise: expected 0 to 1 m, got {args.obs_noise}")
    if args.kind == "social":
        if (args.layers, args.decoder_stride) != (2, 1):
            raise ConfigError("coop train --kind social: --layers and --decoder-stride are for the LSTM")
        if args.obs_noise:
            raise ConfigError("coop train --kind social: --obs-noise is for the LSTM (its neighbours' windows "
                              "would need the same noise)")
        if args.balance:
            raise ConfigError("coop train --kind social: --balance is for the LSTM")
        if args.default:
            raise ConfigError("coop train --kind social: train folds (--fold/--all-folds), not --default")
        if args.neighbours < 0 or args.radius <= 0 or not 0.0 <= args.neighbour_dropout < 1.0:
            raise ConfigError("coop train --kind social: expected --neighbours >= 0, --radius > 0 and "
                              "0 <= --neighbour-dropout < 1")
        scfg = SocialConfig(args.social_size, args.radius, args.neighbours, args.neighbour_dropout, args.gate_init,
                            args.social_future)
        for name in names:
            train_social_model(name, args.data, cfg, scfg, args.out_dir, args.checkpoint_dir, resume=args.resume,
                               max_windows=args.max_windows, calibration_samples=args.calibration_samples,
                               threads=args.threads, command=command, log=_prefixed(f"social_{name}"))
        return 0
    for name in names:
        train_model(name, args.data, cfg, args.out_dir, args.checkpoint_dir, resume=args.resume,
                    max_windows=args.max_windows, calibration_samples=args.calibration_samples,
                    threads=args.threads, command=command, log=_prefixed(name))
    return 0


def _prefixed(name: str) -> Callable[[str], None]:
    """Prints a line of run `name`'s log as `[name] line`, at once (runs take minutes)."""
    return lambda line: print(f"[{name}] {line}", flush=True)
