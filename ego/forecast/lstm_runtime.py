"""The MC-dropout LSTM forecaster coop-ego runs: a TorchScript file, P pedestrians x N samples per call; and its
social sibling, whose P rows of a call are one scene at one time (each row sees the others as neighbours)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from shared.errors import ConfigError
from shared.timegrid import OBS_STEPS, PRED_STEPS


def load_torchscript(path: Path) -> torch.jit.ScriptModule:
    """Loads a TorchScript forecaster file (CPU): the runtime needs no model code, only the file."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.load(str(path), map_location="cpu")


def params_to_covs(params: np.ndarray) -> np.ndarray:
    """(..., 5) {x, y, sxx, sxy, syy} -> covariance matrices (..., 2, 2)."""
    covs = np.empty(params.shape[:-1] + (2, 2), dtype=np.float64)
    covs[..., 0, 0] = params[..., 2]
    covs[..., 0, 1] = covs[..., 1, 0] = params[..., 3]
    covs[..., 1, 1] = params[..., 4]
    return covs


class LstmForecaster:
    """Forecaster protocol over a TorchScript file from `coop train` (or any file with the same methods).

    `n_samples`: MC-dropout samples per pedestrian a call draws unless told otherwise (kept as `samples`);
    `threads`: torch intra-op threads (process-wide);
    `spread_only`: the paper's covariance (spread of the sample means only) instead of the law of total
    variance; `mc_dropout=False` runs one deterministic pass (covariance = the model's own).
    """

    name = "lstm"
    samples: int | None

    def __init__(self, path: Path, n_samples: int = 100, threads: int = 2, spread_only: bool = False,
                 mc_dropout: bool = True) -> None:
        try:
            self.module = load_torchscript(Path(path))
        except (RuntimeError, ValueError, OSError) as exc:
            raise ConfigError(f"forecaster.model_path '{path}': not a loadable TorchScript file ({exc})") from exc
        for method in ("predictive", "deterministic"):
            if not hasattr(self.module, method):
                raise ConfigError(f"forecaster.model_path '{path}': TorchScript module lacks '{method}'")
        # one deterministic pass draws no samples: the budget then has none to trade
        self.samples = n_samples if mc_dropout else None
        self.threads = threads
        self.spread_only = spread_only
        self.mc_dropout = mc_dropout
        torch.set_num_threads(threads)
        # TorchScript's profiling executor optimises on the first calls (tens of ms each): pay that here,
        # not on the first tick
        warm = torch.zeros(2, OBS_STEPS, 4)
        warm[:, :, 0] = torch.arange(OBS_STEPS) * 0.5
        with torch.inference_mode():
            for _ in range(2):
                self.module.predictive(warm, n_samples, spread_only)
                self.module.deterministic(warm)

    def forecast(self, obs: np.ndarray, seed: int = 0,
                 samples: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """`obs` (P, 8, 4) -> means (P, 12, 2) m and covs (P, 12, 2, 2) m^2 in the frame of `obs`, from
        `samples` MC-dropout passes per pedestrian (None: `self.samples`; unused without MC dropout).

        Same `obs`, `seed` and `samples` give the same output (the dropout masks come from torch's
        generator, seeded here on every call)."""
        obs = np.asarray(obs)
        if obs.ndim != 3 or obs.shape[1:] != (OBS_STEPS, 4):
            raise ValueError(f"obs: expected shape (P, 8, 4), got {obs.shape}")
        if obs.shape[0] == 0:
            return np.zeros((0, PRED_STEPS, 2)), np.zeros((0, PRED_STEPS, 2, 2))
        x = torch.as_tensor(obs, dtype=torch.float32)
        torch.manual_seed(seed)
        with torch.inference_mode():
            if self.samples is not None:
                n = self.samples if samples is None else samples
                out = self.module.predictive(x, n, self.spread_only)
            else:
                out = self.module.deterministic(x)[:, 0]
        params = out.numpy().astype(np.float64)
        return params[..., 0:2], params_to_covs(params)


class SocialForecaster(LstmForecaster):
    """The social forecaster (ego.training.social_model, `coop train --kind social`) over its TorchScript file:
    the same methods and shapes as the LSTM's, but the P rows of one `forecast` call must be ONE SCENE AT ONE
    TIME (every pedestrian of the tick, including those not due, whose outputs the caller discards): a row's
    forecast depends on the other rows within the model's radius."""

    name = "social"
    scene_batch = True  # the caller puts every neighbour of the scene in the batch
