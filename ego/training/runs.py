"""One training run of `coop train`: a fold's windows, training, calibration, the TorchScript file and its card.

`train_model` writes `<name>.pt` (TorchScript) and `<name>.card.json` (what it was trained on, with which
settings, and its loss history) to the output folder; `train_social_model` the same for the social
forecaster (`social_<fold>.pt`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import torch

from ego.training.eth_ucy import Windows, load_all_sources, load_split
from ego.training.lstm_model import LstmEncoderDecoder
from ego.training.obs_noise import VAL_STREAM, epoch_seed, with_noise
from ego.training.scene_windows import load_scene_split
from ego.training.social_model import SocialEncoderDecoder
from ego.training.social_train import SocialConfig, fit_social_cov_scale, scene_tensors, train_social
from ego.training.train import (
    TrainConfig,
    canonical_tensors,
    export_torchscript,
    fit_cov_scale,
    source_weights,
    train,
)
from shared.errors import ConfigError


def fold_data(data: Path, name: str) -> tuple[Windows, Windows, str]:
    """Train and val windows of fold `name` (or of every source for 'default'), and a line saying which."""
    if name == "default":
        return load_all_sources(data, "train"), load_all_sources(data, "val"), "train/val of every source"
    return load_split(data, name, "train"), load_split(data, name, "val"), f"{name}/train, {name}/val"


def cap_windows(w: Windows, n: int, seed: int) -> Windows:
    """At most `n` of the windows `w` (a seeded random subset; n <= 0: all of them)."""
    if n <= 0 or len(w) <= n:
        return w
    idx = torch.randperm(len(w), generator=torch.Generator().manual_seed(seed))[:n].numpy()
    return w.subset(idx)


def training_tensors(tr: Windows, va: Windows, cfg: TrainConfig) -> tuple[
        tuple[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor],
        Callable[[int], tuple[torch.Tensor, torch.Tensor]] | None]:
    """Canonical (train, val) tensors and the per-epoch inputs for `train`. With `cfg.obs_noise`, the observed
    windows are smoothed noisy ones (ego/training/obs_noise.py): validation (and so the choice of epoch and the
    covariance scale) on one fixed draw, training on a fresh draw each epoch."""
    if cfg.obs_noise <= 0.0:
        return canonical_tensors(tr.obs, tr.future), canonical_tensors(va.obs, va.future), None

    def drawn(w: Windows, epoch: int) -> tuple[torch.Tensor, torch.Tensor]:
        noisy = with_noise(w, cfg.obs_noise, epoch_seed(cfg.seed, epoch), cfg.obs_noise_uniform)
        return canonical_tensors(noisy.obs, noisy.future)

    return drawn(tr, 0), drawn(va, VAL_STREAM), lambda epoch: drawn(tr, epoch)


def train_model(name: str, data: Path, cfg: TrainConfig, out_dir: Path, checkpoint_dir: Path, resume: bool = False,
                max_windows: int = 0, calibration_samples: int = 50, threads: int = 1, command: str = "",
                log: Callable[[str], None] = print) -> Path:
    """Trains, calibrates and exports model `name` (a fold, or 'default') from the ETH/UCY folder `data`.

    Checkpoints go to `checkpoint_dir`/`name` (`resume` continues from the last one); at most `max_windows`
    train and val windows are used (0: all); the covariance scale is fitted on val with
    `calibration_samples` MC samples (0: none). `threads` and `command` are written to the card. Logs a
    line per epoch through `log`; returns the TorchScript file written."""
    t0 = time.perf_counter()
    tr, va, described = fold_data(data, name)
    tr, va = cap_windows(tr, max_windows, cfg.seed), cap_windows(va, max_windows, cfg.seed + 1)
    log(f"{len(tr)} train / {len(va)} val windows ({described}); {asdict(cfg)}")
    train_xy, val_xy, inputs = training_tensors(tr, va, cfg)
    torch.manual_seed(cfg.seed)
    model = LstmEncoderDecoder(cfg.hidden, cfg.embed, cfg.dropout, layers=cfg.layers, stride=cfg.stride)
    weights = ((source_weights(tr.source, cfg.balance), source_weights(va.source, cfg.balance))
               if cfg.balance else None)
    state = train(model, train_xy, val_xy, cfg, checkpoint_dir / name, resume=resume, log=log, inputs=inputs,
                  weights=weights)
    if calibration_samples > 0:
        scale = fit_cov_scale(model, *val_xy, n_samples=calibration_samples, seed=cfg.seed)
        model.get_buffer("cov_scale").copy_(scale)
        log("covariance scale on val (2-sigma coverage 86.5 %): " + " ".join(f"{s:.2f}" for s in scale.tolist()))
    out = out_dir / f"{name}.pt"
    export_torchscript(model, out)
    card = {
        "model": name, "file": out.name, "trained_on": described,
        "train_windows": len(tr), "val_windows": len(va), "config": asdict(cfg),
        "best_epoch": state.best_epoch + 1, "best_val_nll": state.best_val, "epochs_run": state.epoch,
        "cov_scale": model.get_buffer("cov_scale").tolist(), "calibration_samples": calibration_samples,
        "threads": threads, "seconds": round(time.perf_counter() - t0, 1),
        "command": command,
        "history": state.history,
    }
    (out_dir / f"{name}.card.json").write_text(json.dumps(card, indent=1) + "\n")
    log(f"wrote {out} ({out.stat().st_size // 1024} KB), best epoch {state.best_epoch + 1}, "
        f"val NLL {state.best_val:.4f}, {time.perf_counter() - t0:.0f} s")
    return out


def train_social_model(name: str, data: Path, cfg: TrainConfig, scfg: SocialConfig, out_dir: Path,
                       checkpoint_dir: Path, resume: bool = False, max_windows: int = 0,
                       calibration_samples: int = 50, threads: int = 1, command: str = "",
                       log: Callable[[str], None] = print) -> Path:
    """As `train_model`, for the social forecaster on scene windows of fold `name` (not 'default'): writes
    `social_<name>.pt` and `social_<name>.card.json`; checkpoints in `checkpoint_dir`/social_<name>."""
    if name == "default":
        raise ConfigError("coop train --kind social: train folds (--fold/--all-folds), not --default")
    t0 = time.perf_counter()
    tr = load_scene_split(data, name, "train", scfg.max_neighbours)
    va = load_scene_split(data, name, "val", scfg.max_neighbours)
    if max_windows > 0:
        gen = torch.Generator()
        if len(tr) > max_windows:
            tr = tr.subset(torch.randperm(len(tr), generator=gen.manual_seed(cfg.seed))[:max_windows].numpy())
        if len(va) > max_windows:
            va = va.subset(torch.randperm(len(va), generator=gen.manual_seed(cfg.seed + 1))[:max_windows].numpy())
    described = f"{name}/train, {name}/val (scene windows)"
    log(f"{len(tr)} train / {len(va)} val windows ({described}); {asdict(cfg)}; {asdict(scfg)}; "
        f"data {time.perf_counter() - t0:.1f} s")
    train_t, val_t = scene_tensors(tr, scfg.radius), scene_tensors(va, scfg.radius)
    log(f"neighbours within {scfg.radius} m per window: train {float(train_t.usable.sum(1).float().mean()):.2f}, "
        f"val {float(val_t.usable.sum(1).float().mean()):.2f}")
    torch.manual_seed(cfg.seed)
    model = SocialEncoderDecoder(cfg.hidden, cfg.embed, cfg.dropout, scfg.social, scfg.radius,
                                 scfg.max_neighbours, scfg.gate_init, scfg.future)
    stem = f"social_{name}"
    state = train_social(model, train_t, val_t, cfg, scfg, checkpoint_dir / stem, resume=resume, log=log)
    if calibration_samples > 0:
        scale = fit_social_cov_scale(model, val_t, calibration_samples, cfg.seed)
        model.get_buffer("cov_scale").copy_(scale)
        log("covariance scale on val (2-sigma coverage 86.5 %): " + " ".join(f"{s:.2f}" for s in scale.tolist()))
    out = out_dir / f"{stem}.pt"
    export_torchscript(model, out)
    card = {
        "model": stem, "kind": "social", "file": out.name, "trained_on": described,
        "train_windows": len(tr), "val_windows": len(va), "config": asdict(cfg), "social": asdict(scfg),
        "best_epoch": state.best_epoch + 1, "best_val_nll": state.best_val, "epochs_run": state.epoch,
        "gate": float(torch.sigmoid(model.gate.detach())),
        **({"future_gate": float(torch.sigmoid(model.f_gate.detach()))} if model.future else {}),
        "cov_scale": model.get_buffer("cov_scale").tolist(), "calibration_samples": calibration_samples,
        "threads": threads, "seconds": round(time.perf_counter() - t0, 1), "command": command,
        "history": state.history,
    }
    (out_dir / f"{stem}.card.json").write_text(json.dumps(card, indent=1) + "\n")
    log(f"wrote {out} ({out.stat().st_size // 1024} KB), best epoch {state.best_epoch + 1}, "
        f"val NLL {state.best_val:.4f}, {time.perf_counter() - t0:.0f} s")
    return out
