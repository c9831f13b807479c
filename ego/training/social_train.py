"""Training of the social forecaster (`social_model`) on scene windows: Gaussian NLL, Adam, seeded,
checkpoints, best-on-validation, resume; and its covariance calibration.

As `train` does for the LSTM: inputs and targets are canonicalised once (neighbours with them: their
features are fixed per window), a random mirror (y -> -y) per window is the augmentation, and the
epoch's model is kept when its validation NLL (dropout off) is the best so far. During training each
neighbour is also dropped with probability `neighbour_dropout`, so the model cannot lean on one of them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from ego.training.lstm_model import aggregate, rotate, to_canonical
from ego.training.scene_windows import SceneWindows
from ego.training.social_model import SocialEncoderDecoder, canonical_neighbours, neighbour_features
from ego.training.train import CHI2_2D_2SIGMA, TrainConfig, TrainState, gaussian_nll, mahalanobis_sq

# columns of the 40 neighbour features that change sign under the mirror y -> -y: dy and dv of each step
_MIRROR_COLS = torch.tensor([4 * t + 1 for t in range(8)] + [4 * t + 3 for t in range(8)])


@dataclass
class SocialConfig:
    """The social model's own hyper-parameters (the rest is `TrainConfig`)."""

    social: int = 16  # attention key/value size
    radius: float = 4.0  # m: neighbours farther than this (at every observed step) are ignored
    max_neighbours: int = 16  # K nearest neighbours the model sees
    neighbour_dropout: float = 0.2  # probability to hide a neighbour in a training batch
    gate_init: float = -4.0  # initial logit of the context gate (near "no neighbours")
    future: bool = False  # attention at every decoder step over the neighbours extrapolated by constant velocity


@dataclass(frozen=True)
class SceneTensors:
    """Canonical training tensors: `x` (W, 8, 4), `feat` (W, K, 40), `usable` (W, K) bool, `y` (W, 12, 2)."""

    x: torch.Tensor
    feat: torch.Tensor
    usable: torch.Tensor
    y: torch.Tensor

    def __len__(self) -> int:
        return int(self.x.shape[0])


def scene_tensors(sw: SceneWindows, radius: float) -> SceneTensors:
    """Scene windows -> canonical tensors (neighbour features within `radius` m)."""
    obs = torch.as_tensor(sw.windows.obs, dtype=torch.float32)
    x, origin, cos, sin = to_canonical(obs)
    y = rotate(torch.as_tensor(sw.windows.future, dtype=torch.float32) - origin.unsqueeze(1), cos, sin)
    nb = canonical_neighbours(torch.as_tensor(sw.neighbours, dtype=torch.float32), origin, cos, sin)
    feat, usable = neighbour_features(x, nb, torch.as_tensor(sw.mask), radius)
    return SceneTensors(x, feat, usable, y)


def evaluate_val(model: SocialEncoderDecoder, t: SceneTensors, batch: int = 4096) -> tuple[float, float, float]:
    """Mean per-step NLL, ADE and FDE (m) of the deterministic pass over canonical scene tensors."""
    nll = ade = fde = 0.0
    with torch.no_grad():
        for i in range(0, len(t), batch):
            s = slice(i, i + batch)
            out, yb = model.core(t.x[s], t.feat[s], t.usable[s], 1, False), t.y[s]
            nll += float(gaussian_nll(out, yb).sum())
            err = torch.sqrt(((out[..., 0:2] - yb) ** 2).sum(-1))
            ade += float(err.mean(1).sum())
            fde += float(err[:, -1].sum())
    return nll / (len(t) * t.y.shape[1]), ade / len(t), fde / len(t)


def train_social(model: SocialEncoderDecoder, tr: SceneTensors, va: SceneTensors, cfg: TrainConfig,
                 scfg: SocialConfig, checkpoint_dir: Path, resume: bool = False,
                 log: Callable[[str], None] = print) -> TrainState:
    """Trains `model` in place (cfg: epochs, batch, lr, seed, patience, mirror, schedule; scfg:
    neighbour_dropout), then loads its best-on-validation weights. Writes `last.pt` and `best.pt` in
    `checkpoint_dir`; with `resume`, continues from `last.pt` if present."""
    checkpoint_dir.mkdir(parents=True, exist_ok=True)
    last_path, best_path = checkpoint_dir / "last.pt", checkpoint_dir / "best.pt"
    torch.manual_seed(cfg.seed)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = (torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs)
             if cfg.schedule == "cosine" else None)
    state = TrainState()
    gen = torch.Generator().manual_seed(cfg.seed)
    if resume and last_path.is_file():
        ck = torch.load(last_path, weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optim"])
        if sched is not None and ck.get("sched") is not None:
            sched.load_state_dict(ck["sched"])
        state = TrainState(**ck["state"])
        gen.set_state(ck["gen"])
        torch.set_rng_state(ck["torch_rng"])
        log(f"resumed from {last_path} after epoch {state.epoch}")
    n = len(tr)
    batches = math.ceil(n / cfg.batch)
    while state.epoch < cfg.epochs:
        if cfg.patience and state.epoch - state.best_epoch > cfg.patience:
            log(f"early stop: no better val loss for {cfg.patience} epochs (best epoch {state.best_epoch + 1})")
            break
        t0 = time.perf_counter()
        model.train()
        perm = torch.randperm(n, generator=gen)
        flips = torch.rand(n, generator=gen) < 0.5 if cfg.mirror else torch.zeros(n, dtype=torch.bool)
        running = 0.0
        for b in range(batches):
            idx = perm[b * cfg.batch : (b + 1) * cfg.batch]
            xb, fb, yb = tr.x[idx].clone(), tr.feat[idx].clone(), tr.y[idx].clone()
            ub = tr.usable[idx]
            f = flips[idx]
            xb[f, :, 1] *= -1.0  # mirror: y and v change sign, for the pedestrian and its neighbours
            xb[f, :, 3] *= -1.0
            yb[f, :, 1] *= -1.0
            fb[f.nonzero()[:, 0].unsqueeze(1), :, _MIRROR_COLS.unsqueeze(0)] *= -1.0
            if scfg.neighbour_dropout > 0.0:
                ub = ub & (torch.rand(ub.shape, generator=gen) >= scfg.neighbour_dropout)
            loss = gaussian_nll(model.core(xb, fb, ub, 1, True), yb).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            running += loss.item()
        if sched is not None:
            sched.step()
        model.eval()
        val, val_ade, val_fde = evaluate_val(model, va)
        state.epoch += 1
        train_loss = running / batches
        state.history.append({"epoch": state.epoch, "train_nll": train_loss, "val_nll": val, "val_ade": val_ade,
                              "val_fde": val_fde, "gate": float(torch.sigmoid(model.gate.detach())),
                              "seconds": time.perf_counter() - t0})
        better = val < state.best_val
        if better:
            state.best_val, state.best_epoch = val, state.epoch - 1
            torch.save(model.state_dict(), best_path)
        torch.save({"model": model.state_dict(), "optim": opt.state_dict(), "state": asdict(state),
                    "gen": gen.get_state(), "torch_rng": torch.get_rng_state(),
                    "sched": sched.state_dict() if sched is not None else None,
                    "config": asdict(cfg), "social": asdict(scfg)}, last_path)
        log(f"epoch {state.epoch:3d}/{cfg.epochs}  train NLL {train_loss:.4f}  val NLL {val:.4f}  "
            f"ADE/FDE {val_ade:.3f}/{val_fde:.3f}  gate {float(torch.sigmoid(model.gate.detach())):.3f}"
            + (f"  future gate {float(torch.sigmoid(model.f_gate.detach())):.3f}" if model.future else "")
            + f"{'  *best' if better else ''}  {time.perf_counter() - t0:.1f} s")
    if state.best_epoch >= 0:
        model.load_state_dict(torch.load(best_path, weights_only=True))
    model.eval()
    return state


def fit_social_cov_scale(model: SocialEncoderDecoder, t: SceneTensors, n_samples: int, seed: int,
                         batch: int = 256) -> torch.Tensor:
    """Per-step covariance scale (12,) so that the 2-sigma ellipse of the MC-dropout predictive Gaussian
    covers 86.5 % of the canonical validation windows `t` (as `train.fit_cov_scale` for the LSTM)."""
    torch.manual_seed(seed)
    ones = torch.ones(t.y.shape[1])
    d2 = []
    with torch.no_grad():
        for i in range(0, len(t), batch):
            s = slice(i, i + batch)
            xb = t.x[s]
            out = model.core(xb, t.feat[s], t.usable[s], n_samples, True)
            d2.append(mahalanobis_sq(aggregate(out.reshape(len(xb), n_samples, t.y.shape[1], 5), False, ones),
                                     t.y[s]))
    return torch.quantile(torch.cat(d2, 0), 0.8647, dim=0) / CHI2_2D_2SIGMA
