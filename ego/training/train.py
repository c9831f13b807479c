"""Training of the LSTM encoder-decoder: Gaussian NLL, Adam, seeded, checkpoints, best-on-validation, resume.

Functions here take arrays and a model; `ego.training.runs` (behind `coop train`) picks the data and files.
Training happens in the canonical frame (inputs and targets canonicalised once), with a random mirror
(y -> -y) per window as augmentation: walking is left/right symmetric.
"""

from __future__ import annotations

import copy
import math
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ego.forecast.lstm_runtime import load_torchscript
from ego.training.lstm_model import LstmEncoderDecoder, aggregate, rotate, to_canonical

CHI2_2D_2SIGMA = -2.0 * math.log(1.0 - 0.8647)  # squared Mahalanobis radius of the 2-sigma ellipse: 4.0


@dataclass
class TrainConfig:
    """Hyper-parameters; defaults are the paper's (Adam 1e-3, 150 epochs, batch 32)."""

    epochs: int = 150
    batch: int = 32
    lr: float = 1e-3
    hidden: int = 64
    embed: int = 64
    dropout: float = 0.1
    seed: int = 0
    patience: int = 0  # stop after this many epochs without a better val loss; 0 = never
    mirror: bool = True
    beta: float = 0.0  # beta-NLL (Seitzer et al. 2022): NLL weighted by detached det(Sigma)^(beta/2); 0 = NLL
    schedule: str = "constant"  # "constant" (the paper) or "cosine" (lr annealed to 0 over `epochs`)
    mse_weight: float = 0.0  # loss = NLL + mse_weight * squared error of the mean (m^2 per step); 0 = NLL
    mse_warmup: int = 0  # train the mean on squared error only for this many first epochs; 0 = none
    ema: float = 0.0  # decay per step of an exponential moving average of the weights, validated and kept; 0 = off
    obs_noise: float = 0.0  # m per axis: train on smoothed noisy observed windows (ego/training/obs_noise.py); 0 = clean
    obs_noise_uniform: bool = False  # each window's noise drawn uniformly up to obs_noise instead of obs_noise
    layers: int = 2  # LSTM layers per side (the paper's 2, or 1)
    stride: int = 1  # forecast steps per decoder step (a divisor of 12)
    balance: float = 0.0  # a window weighs count(its source)^-balance in batches and validation; 0 = as the files give


@dataclass
class TrainState:
    """What a checkpoint holds besides the weights: progress and history."""

    epoch: int = 0
    best_val: float = float("inf")
    best_epoch: int = -1
    history: list[dict[str, float]] = field(default_factory=list)


def canonical_tensors(obs: np.ndarray, future: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Inputs (W, 8, 4) and targets (W, 12, 2) in the canonical frame, float32."""
    o = torch.as_tensor(obs, dtype=torch.float32)
    x, origin, cos, sin = to_canonical(o)
    y = rotate(torch.as_tensor(future, dtype=torch.float32) - origin.unsqueeze(1), cos, sin)
    return x, y


def gaussian_nll(params: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-step 2-D Gaussian negative log-likelihood (..., 12) in nats.

    `params` (..., 12, 5) {x, y, sxx, sxy, syy} (m, m^2); `target` (..., 12, 2) m, same frame.
    """
    dx = target[..., 0] - params[..., 0]
    dy = target[..., 1] - params[..., 1]
    a, b, c = params[..., 2], params[..., 3], params[..., 4]
    det = (a * c - b * b).clamp_min(1e-12)
    maha = (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det
    return 0.5 * (torch.log(det) + maha) + math.log(2.0 * math.pi)


def training_loss(
    params: torch.Tensor, target: torch.Tensor, beta: float, mse_weight: float = 0.0, mse_only: bool = False
) -> torch.Tensor:
    """Mean Gaussian NLL; with `beta` > 0, each step's NLL is weighted by det(Sigma)^(beta/2) (detached),
    which stops the NLL from neglecting the mean on uncertain windows (beta = 1: mean gradients as MSE).
    `mse_weight` adds that times the mean squared distance of the mean to the target (m^2 per step);
    `mse_only` returns that squared distance alone (a warm-up of the mean, covariance untrained)."""
    sq = ((params[..., 0:2] - target) ** 2).sum(-1)
    if mse_only:
        return sq.mean()
    nll = gaussian_nll(params, target)
    if beta <= 0.0:
        loss = nll.mean()
    else:
        det = (params[..., 2] * params[..., 4] - params[..., 3] ** 2).clamp_min(1e-12)
        loss = (nll * det.detach() ** (0.5 * beta)).mean()
    if mse_weight > 0.0:
        loss = loss + mse_weight * sq.mean()
    return loss


def mahalanobis_sq(params: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Squared Mahalanobis distance (..., 12) of `target` (..., 12, 2) under `params` (..., 12, 5)."""
    dx = target[..., 0] - params[..., 0]
    dy = target[..., 1] - params[..., 1]
    a, b, c = params[..., 2], params[..., 3], params[..., 4]
    det = (a * c - b * b).clamp_min(1e-12)
    return (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det


def evaluate_loss(model: LstmEncoderDecoder, x: torch.Tensor, y: torch.Tensor, batch: int = 4096) -> float:
    """Mean per-step NLL of the deterministic pass (dropout off) over canonical windows."""
    return evaluate_val(model, x, y, batch)[0]


def evaluate_val(
    model: LstmEncoderDecoder, x: torch.Tensor, y: torch.Tensor, batch: int = 4096,
    weights: torch.Tensor | None = None,
) -> tuple[float, float, float]:
    """Mean per-step NLL, ADE and FDE (m) of the deterministic pass (dropout off) over canonical windows; with
    `weights` (W,) >= 0, the weighted means (windows of weight 0 are not evaluated)."""
    if weights is not None:
        keep = weights > 0
        x, y, w = x[keep], y[keep], weights[keep].double()
    parts = []
    with torch.no_grad():
        for i in range(0, len(x), batch):
            out, yb = model.core(x[i : i + batch], 1, False), y[i : i + batch]
            err = torch.sqrt(((out[..., 0:2] - yb) ** 2).sum(-1))
            parts.append(torch.stack([gaussian_nll(out, yb).mean(1), err.mean(1), err[:, -1]], 1).double())
    per_window = torch.cat(parts)  # (W, 3): NLL per step, ADE, FDE
    m = per_window.mean(0) if weights is None else (per_window * w[:, None]).sum(0) / w.sum()
    return float(m[0]), float(m[1]), float(m[2])


def source_weights(sources: np.ndarray, balance: float) -> torch.Tensor:
    """Weights (W,) float64 of windows from `sources` (W,) file stems: count(source)^-balance, so that with
    balance 1 every source weighs the same in total, with 0 every window (the files' own mix)."""
    _, index, counts = np.unique(sources, return_inverse=True, return_counts=True)
    return torch.as_tensor(counts.astype(np.float64) ** -balance)[torch.as_tensor(index)]


def train(
    model: LstmEncoderDecoder,
    train_xy: tuple[torch.Tensor, torch.Tensor],
    val_xy: tuple[torch.Tensor, torch.Tensor],
    cfg: TrainConfig,
    checkpoint_dir: Path,
    resume: bool = False,
    log: Callable[[str], None] = print,
    inputs: Callable[[int], tuple[torch.Tensor, torch.Tensor]] | None = None,
    weights: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> TrainState:
    """Trains `model` in place, then loads its best-on-validation weights (with `cfg.ema`, those of the
    moving average of the weights, which is what is validated then). With `inputs`, epoch e (0-based) trains
    on the canonical inputs and targets `inputs(e)` instead of `train_xy` (the same windows, e.g. with a
    fresh draw of observation noise, which moves the canonical frame too).

    Writes `last.pt` (weights, optimiser, RNG, state; every epoch) and `best.pt` (weights) in
    `checkpoint_dir`; with `resume`, continues from `last.pt` if present. With `weights` (train (W,), val
    (V,)), an epoch's windows are drawn with replacement in proportion to the train weights (as many as there
    are windows) and validation is the val weights' weighted mean (`cfg.balance`, `source_weights`).
    """
    checkpoint_dir.mkdir(parents=True, exist_ok=True)
    last_path, best_path = checkpoint_dir / "last.pt", checkpoint_dir / "best.pt"
    torch.manual_seed(cfg.seed)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    state = TrainState()
    gen = torch.Generator().manual_seed(cfg.seed)
    sched = (torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs)
             if cfg.schedule == "cosine" else None)
    ema = copy.deepcopy(model) if cfg.ema > 0.0 else None
    if resume and last_path.is_file():
        ck = torch.load(last_path, weights_only=False)
        model.load_state_dict(ck["model"])
        if ema is not None and ck.get("ema") is not None:
            ema.load_state_dict(ck["ema"])
        opt.load_state_dict(ck["optim"])
        if sched is not None and ck.get("sched") is not None:
            sched.load_state_dict(ck["sched"])
        state = TrainState(**ck["state"])
        gen.set_state(ck["gen"])
        torch.set_rng_state(ck["torch_rng"])
        log(f"resumed from {last_path} after epoch {state.epoch}")
    x, y = train_xy
    n = len(x)
    batches = math.ceil(n / cfg.batch)
    while state.epoch < cfg.epochs:
        if cfg.patience and state.epoch - max(state.best_epoch, cfg.mse_warmup - 1) > cfg.patience:
            log(f"early stop: no better val loss for {cfg.patience} epochs (best epoch {state.best_epoch + 1})")
            break
        t0 = time.perf_counter()
        if inputs is not None:
            x, y = inputs(state.epoch)
        model.train()
        perm = (torch.randperm(n, generator=gen) if weights is None
                else torch.multinomial(weights[0], n, replacement=True, generator=gen))
        flips = torch.rand(n, generator=gen) < 0.5 if cfg.mirror else torch.zeros(n, dtype=torch.bool)
        running = 0.0
        for b in range(batches):
            idx = perm[b * cfg.batch : (b + 1) * cfg.batch]
            xb, yb = x[idx].clone(), y[idx].clone()
            f = flips[idx]
            xb[f, :, 1] *= -1.0  # mirror: y and v change sign
            xb[f, :, 3] *= -1.0
            yb[f, :, 1] *= -1.0
            loss = training_loss(model.core(xb, 1, True), yb, cfg.beta, cfg.mse_weight,
                                 mse_only=state.epoch < cfg.mse_warmup)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if ema is not None:
                with torch.no_grad():
                    for pe, pm in zip(ema.parameters(), model.parameters(), strict=True):
                        pe.lerp_(pm, 1.0 - cfg.ema)
            running += loss.item()
            if sys.stderr.isatty() or b == batches - 1:
                _progress(state.epoch + 1, cfg.epochs, b + 1, batches, running / (b + 1))
        if sched is not None:
            sched.step()
        model.eval()
        kept = model if ema is None else ema
        val, val_ade, val_fde = evaluate_val(kept, *val_xy, weights=None if weights is None else weights[1])
        warm = state.epoch < cfg.mse_warmup
        state.epoch += 1
        train_loss = running / batches  # "train_nll" below: the training loss (NLL unless mse_* are set)
        state.history.append({"epoch": state.epoch, "train_nll": train_loss, "val_nll": val, "val_ade": val_ade,
                              "val_fde": val_fde, "seconds": time.perf_counter() - t0})
        better = not warm and val < state.best_val  # the NLL of a warm-up epoch is meaningless
        if better:
            state.best_val, state.best_epoch = val, state.epoch - 1
            torch.save(kept.state_dict(), best_path)
        torch.save({"model": model.state_dict(), "optim": opt.state_dict(), "state": asdict(state),
                    "ema": ema.state_dict() if ema is not None else None,
                    "gen": gen.get_state(), "torch_rng": torch.get_rng_state(),
                    "sched": sched.state_dict() if sched is not None else None, "config": asdict(cfg)}, last_path)
        log(f"epoch {state.epoch:3d}/{cfg.epochs}  train {'MSE' if warm else 'loss'} {train_loss:.4f}  "
            f"val NLL {val:.4f}  ADE/FDE {val_ade:.3f}/{val_fde:.3f}{'  *best' if better else ''}  {time.perf_counter() - t0:.1f} s")
    if state.best_epoch >= 0:
        model.load_state_dict(torch.load(best_path, weights_only=True))
    elif ema is not None:  # only warm-up epochs ran: nothing validated, keep the last average
        model.load_state_dict(ema.state_dict())
    model.eval()
    return state


def _progress(epoch: int, epochs: int, done: int, total: int, loss: float) -> None:
    width = 30
    filled = width * done // total
    sys.stderr.write(f"\repoch {epoch}/{epochs} [{'#' * filled}{'.' * (width - filled)}] "
                     f"{done}/{total} NLL {loss:.4f}")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def fit_cov_scale(
    model: LstmEncoderDecoder, x: torch.Tensor, y: torch.Tensor, n_samples: int, seed: int, batch: int = 256
) -> torch.Tensor:
    """Per-step covariance scale (12,) so that the 2-sigma ellipse of the MC-dropout predictive Gaussian
    covers 86.5 % of `(x, y)` (canonical validation windows): s_k = quantile_0.865(d_k^2) / 4.
    The model's own `cov_scale` is ignored while fitting."""
    torch.manual_seed(seed)
    ones = torch.ones(y.shape[1])
    d2 = []
    with torch.no_grad():
        for i in range(0, len(x), batch):
            xb = x[i : i + batch]
            s = model.core(xb, n_samples, True).reshape(len(xb), n_samples, y.shape[1], 5)
            d2.append(mahalanobis_sq(aggregate(s, False, ones), y[i : i + batch]))
    q = torch.quantile(torch.cat(d2, 0), 0.8647, dim=0)
    return q / CHI2_2D_2SIGMA


def export_torchscript(model: torch.nn.Module, path: Path) -> None:
    """Scripts and saves `model` as a self-contained TorchScript file."""
    model.eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = torch.jit.script(model)
        torch.jit.save(scripted, str(path))


def eager_from_torchscript(path: Path) -> LstmEncoderDecoder:
    """The same weights as a plain eager module (for the naive-runtime benchmark and for fine-tuning)."""
    scripted = load_torchscript(path)
    model = LstmEncoderDecoder(int(scripted.hidden), int(scripted.embed_size), float(scripted.p),
                               layers=model_layers(scripted), stride=model_stride(scripted))
    model.load_state_dict(scripted.state_dict())
    return model.eval()


def model_layers(scripted: torch.nn.Module) -> int:
    """LSTM layers per side of a TorchScript LSTM file (files from before `layers` existed have 2)."""
    return int(getattr(scripted, "layers", 2))


def model_stride(scripted: torch.nn.Module) -> int:
    """Forecast steps per decoder step of a TorchScript LSTM file (files from before `stride` existed: 1)."""
    return int(getattr(scripted, "stride", 1))


def reexport_torchscript(path: Path) -> LstmEncoderDecoder:
    """Rewrites the TorchScript file at `path` with this project's module code and the file's own weights
    and calibration (state dict, hidden, embedding size, dropout): how the shipped files take up a change of
    the code that leaves the function unchanged. Returns the eager module that was written."""
    model = eager_from_torchscript(path)
    export_torchscript(model, path)
    return model
