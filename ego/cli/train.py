"""`coop train`: trains the LSTM forecaster on ETH/UCY and exports TorchScript files to ego/models/.

`--fold eth` trains without the eth scene (train/val of that fold); `--all-folds` does the five folds one
after another; `--default` trains the shipped default on every source's train split (validated on every
source's val split). Each run writes `<name>.pt` (TorchScript) and `<name>.card.json` (what it was
trained on, with which settings, and its loss history).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch

from ego.forecast.eth_ucy import FOLDS, Windows, load_all_sources, load_split
from ego.forecast.factory import MODELS_DIR
from ego.forecast.lstm_model import LstmEncoderDecoder
from ego.forecast.train import TrainConfig, canonical_tensors, export_torchscript, fit_cov_scale, train
from shared.errors import ConfigError
from shared.paths import PROJECT_ROOT, default_data_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = TrainConfig()
    parser.add_argument("--data", type=Path, default=default_data_dir("eth_ucy"),
                        help="ETH/UCY folder (default ../shared/data/eth_ucy)")
    parser.add_argument("--fold", choices=FOLDS, action="append", help="train without this scene (repeatable)")
    parser.add_argument("--all-folds", action="store_true", help="train the five leave-one-out folds")
    parser.add_argument("--default", action="store_true", help="train the default model on all sources")
    parser.add_argument("--epochs", type=int, default=d.epochs)
    parser.add_argument("--batch", type=int, default=d.batch)
    parser.add_argument("--lr", type=float, default=d.lr)
    parser.add_argument("--hidden", type=int, default=d.hidden, help="LSTM hidden size")
    parser.add_argument("--embed", type=int, default=d.embed, help="input embedding size")
    parser.add_argument("--dropout", type=float, default=d.dropout, help="dropout probability p")
    parser.add_argument("--seed", type=int, default=d.seed)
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
    parser.add_argument("--no-mirror", action="store_true", help="no left/right mirror augmentation")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--calibration-samples", type=int, default=50,
                        help="MC samples for fitting the covariance scale on val (0: no calibration)")
    parser.add_argument("--max-windows", type=int, default=0, help="use at most this many train/val windows")
    parser.add_argument("--out-dir", type=Path, default=MODELS_DIR)
    parser.add_argument("--checkpoint-dir", type=Path, default=PROJECT_ROOT / "runs" / "train")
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
                      mse_weight=args.mse_weight, mse_warmup=args.mse_warmup, ema=args.ema)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    for name in names:
        train_one(name, args, cfg)
    return 0


def _data(args: argparse.Namespace, name: str) -> tuple[Windows, Windows, str]:
    if name == "default":
        return load_all_sources(args.data, "train"), load_all_sources(args.data, "val"), "train/val of every source"
    return load_split(args.data, name, "train"), load_split(args.data, name, "val"), f"{name}/train, {name}/val"


def _cap(w: Windows, n: int, seed: int) -> Windows:
    if n <= 0 or len(w) <= n:
        return w
    idx = torch.randperm(len(w), generator=torch.Generator().manual_seed(seed))[:n].numpy()
    return w.subset(idx)


def train_one(name: str, args: argparse.Namespace, cfg: TrainConfig) -> None:
    """Trains, calibrates and exports one model; prints per-epoch losses."""
    t0 = time.perf_counter()
    tr, va, described = _data(args, name)
    tr, va = _cap(tr, args.max_windows, cfg.seed), _cap(va, args.max_windows, cfg.seed + 1)
    print(f"[{name}] {len(tr)} train / {len(va)} val windows ({described}); {asdict(cfg)}", flush=True)
    train_xy = canonical_tensors(tr.obs, tr.future)
    val_xy = canonical_tensors(va.obs, va.future)
    torch.manual_seed(cfg.seed)
    model = LstmEncoderDecoder(cfg.hidden, cfg.embed, cfg.dropout)
    state = train(model, train_xy, val_xy, cfg, args.checkpoint_dir / name, resume=args.resume,
                  log=lambda s: print(f"[{name}] {s}", flush=True))
    if args.calibration_samples > 0:
        scale = fit_cov_scale(model, *val_xy, n_samples=args.calibration_samples, seed=cfg.seed)
        model.get_buffer("cov_scale").copy_(scale)
        print(f"[{name}] covariance scale on val (2-sigma coverage 86.5 %): "
              + " ".join(f"{s:.2f}" for s in scale.tolist()), flush=True)
    out = args.out_dir / f"{name}.pt"
    export_torchscript(model, out)
    card = {
        "model": name, "file": out.name, "trained_on": described,
        "train_windows": len(tr), "val_windows": len(va), "config": asdict(cfg),
        "best_epoch": state.best_epoch + 1, "best_val_nll": state.best_val, "epochs_run": state.epoch,
        "cov_scale": model.get_buffer("cov_scale").tolist(), "calibration_samples": args.calibration_samples,
        "threads": args.threads, "seconds": round(time.perf_counter() - t0, 1),
        "command": "coop " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
        "history": state.history,
    }
    (args.out_dir / f"{name}.card.json").write_text(json.dumps(card, indent=1) + "\n")
    print(f"[{name}] wrote {out} ({out.stat().st_size // 1024} KB), best epoch {state.best_epoch + 1}, "
          f"val NLL {state.best_val:.4f}, {time.perf_counter() - t0:.0f} s", flush=True)
