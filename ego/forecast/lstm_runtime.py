"""The MC-dropout LSTM forecaster coop-ego runs: a TorchScript file, P pedestrians x N samples per call; and its
social sibling, whose P rows of a call are one scene at one time (each row sees the others as neighbours)."""

from __future__ import annotations

import warnings
from concurrent.futures import ThreadPoolExecutor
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
    `threads`: the cores a call uses. With `split` (default) and a file that has `predictive_drawn`, a call's
    pedestrians run as `threads` parts at once, one per thread (this one and `threads` - 1 workers), each part
    given its share of the call's one dropout draw, with torch's intra-op threads at 1; else one call on
    `threads` torch intra-op threads (process-wide). oneDNN's LSTM keeps about one core busy, so the split
    is the faster (README "Forecaster"). The forecast is a function of the inputs, the seed and `threads`
    (the parts' float sums may round differently in the last bit from one call's).
    `spread_only`: the paper's covariance (spread of the sample means only) instead of the law of total
    variance; `mc_dropout=False` runs one deterministic pass (covariance = the model's own).
    """

    name = "lstm"
    samples: int | None
    scene_batch = False  # the rows of a call are independent of each other

    def __init__(self, path: Path, n_samples: int = 100, threads: int = 2, spread_only: bool = False,
                 mc_dropout: bool = True, split: bool = True) -> None:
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
        # parts in parallel threads: only where rows are independent and the file takes a given draw
        self.parts = threads if split and not self.scene_batch and hasattr(self.module, "predictive_drawn") else 1
        self._pool = ThreadPoolExecutor(self.parts - 1, thread_name_prefix="forecast") if self.parts > 1 else None
        self.torch_threads = 1 if self.parts > 1 else threads
        torch.set_num_threads(self.torch_threads)
        # TorchScript's profiling executor optimises on the first calls (tens of ms each): pay that here,
        # not on the first tick
        warm = torch.zeros(2, OBS_STEPS, 4)
        warm[:, :, 0] = torch.arange(OBS_STEPS) * 0.5
        with torch.inference_mode():
            for _ in range(2):
                self.module.predictive(warm, n_samples, spread_only)
                self.module.deterministic(warm)
                if self.parts > 1:  # the methods the parts run (one pedestrian each here)
                    self._predictive_in_parts(warm, n_samples)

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
        if torch.get_num_threads() != self.torch_threads:  # another forecaster of this process changed it
            torch.set_num_threads(self.torch_threads)
        with torch.inference_mode():
            if self.samples is not None:
                n = self.samples if samples is None else samples
                if self.parts > 1 and x.shape[0] > 1:
                    out = self._predictive_in_parts(x, n)
                else:
                    out = self.module.predictive(x, n, self.spread_only)
            else:
                out = self.module.deterministic(x)[:, 0]
        params = out.numpy().astype(np.float64)
        return params[..., 0:2], params_to_covs(params)

    def _predictive_in_parts(self, x: torch.Tensor, n: int) -> torch.Tensor:
        """`predictive` of (P, 8, 4) `x` as min(parts, P) runs of consecutive pedestrians at once: the call's
        dropout draw is made here, as `predictive` would make it after the seed, and each part gets the masks
        of its own rows (`uniform_rows`), so the samples are those of one call."""
        p = x.shape[0]
        rows = p * n
        u = torch.rand(self.module.uniform_size(rows), dtype=x.dtype)
        bounds = part_bounds(p, self.parts)
        k = len(bounds) - 1
        mod, spread = self.module, self.spread_only

        def part(i: int) -> torch.Tensor:
            w0, w1 = bounds[i], bounds[i + 1]
            with torch.inference_mode():  # per thread, as the mode is
                return mod.predictive_drawn(x[w0:w1], n, spread, mod.uniform_rows(u, rows, w0 * n, w1 * n))

        assert self._pool is not None
        others = [self._pool.submit(part, i) for i in range(1, k)]
        return torch.cat([part(0)] + [f.result() for f in others])


def part_bounds(windows: int, parts: int) -> list[int]:
    """Where a call of `windows` pedestrians is cut into min(parts, windows) runs of consecutive pedestrians, as
    even as whole pedestrians allow: part i is windows bounds[i] .. bounds[i + 1] - 1."""
    k = max(1, min(parts, windows))
    return [round(i * windows / k) for i in range(k + 1)]


class SocialForecaster(LstmForecaster):
    """The social forecaster (ego.training.social_model, `coop train --kind social`) over its TorchScript file:
    the same methods and shapes as the LSTM's, but the P rows of one `forecast` call must be ONE SCENE AT ONE
    TIME (every pedestrian of the tick, including those not due, whose outputs the caller discards): a row's
    forecast depends on the other rows within the model's radius."""

    name = "social"
    scene_batch = True  # the caller puts every neighbour of the scene in the batch
