"""Time per tick of the shipped MC-dropout runtime vs the naive reading of the paper (`coop bench-forecast`).

Shipped: `LstmForecaster.forecast` on the TorchScript file, P pedestrians x N samples as one batch.
Naive: the same weights as an eager module, N separate forward passes per pedestrian, aggregated after.
`engineering_steps` times the steps from one to the other at one (P, N) on same-shape random weights (time
does not depend on the weights' values). The measurements are generators: each row comes as it is measured.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ego.bench.timing import median_ms, timings_ms
from ego.forecast.lstm_runtime import LstmForecaster
from ego.training.eth_ucy import load_split
from ego.training.lstm_model import LstmEncoderDecoder
from shared.timegrid import STEP_S


def naive_forecast(model: LstmEncoderDecoder, obs: torch.Tensor, n_samples: int) -> torch.Tensor:
    """The straightforward reading: for each pedestrian, N separate eager passes with dropout on, then
    the mean and spread of those samples. Returns the (P, N, 12, 5) samples in the input frame."""
    out = []
    with torch.inference_mode():
        for i in range(obs.shape[0]):
            one = obs[i : i + 1]
            out.append(torch.cat([model(one, 1) for _ in range(n_samples)], dim=1))
    return torch.cat(out, 0)


class PerStepDropout(LstmEncoderDecoder):
    """Reference for the steps table: a fresh dropout mask at every time step and element (`F.dropout`),
    the input expanded to P x N rows before the embedding, as a direct batched reading would do."""

    def core(self, x: torch.Tensor, n_samples: int, sample: bool) -> torch.Tensor:
        p = self.p
        b = x.shape[0]
        rows = b * n_samples
        x = x.unsqueeze(1).expand(b, n_samples, 8, 4).reshape(rows, 8, 4)
        e = F.dropout(F.relu(self.embed(x)), p, sample)
        o1, (h1, c1) = self.enc1(e)
        o1 = F.dropout(F.relu(o1), p, sample)
        _, (h2, c2) = self.enc2(o1)
        z = F.dropout(F.relu(h2[0]), p, sample)
        d1, _ = self.dec1(z.unsqueeze(1).expand(rows, 12, self.hidden), (h1, c1))
        d1 = F.dropout(F.relu(d1), p, sample)
        d2, _ = self.dec2(d1, (h2, c2))
        d2 = F.dropout(F.relu(d2), p, sample)
        out = self.head(d2)
        k = torch.arange(1, 13, dtype=x.dtype).reshape(1, 12, 1)
        mean = x[:, -1:, 2:4] * (k * 0.4) + out[..., 0:2]
        la = torch.exp(out[..., 2].clamp(-7.0, 4.0))
        lc = torch.exp(out[..., 4].clamp(-7.0, 4.0))
        lb = out[..., 3]
        cov = torch.stack([la * la + 1e-4, la * lb, lb * lb + lc * lc + 1e-4], dim=-1)
        return torch.cat([mean, cov], dim=-1)


def script(model: torch.nn.Module) -> torch.jit.ScriptModule:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.script(model.eval())


def bench_inputs(data: Path | None, count: int) -> np.ndarray:
    """`count` observed windows (count, 8, 4): real ETH/UCY test windows when available."""
    if data is not None:
        obs = load_split(data, "zara1", "test").obs
        return obs[np.random.default_rng(0).permutation(len(obs))[:count]]
    rng = np.random.default_rng(0)
    vel = 1.2 * np.array([1.0, 0.0]) + 0.1 * rng.standard_normal((count, 8, 2))
    pos = np.cumsum(vel * STEP_S, axis=1)
    return np.concatenate([pos, vel], -1).astype(np.float32)


def aggregate_naive(model: LstmEncoderDecoder, obs: torch.Tensor, n: int) -> np.ndarray:
    """Predictive means (P, 12, 2) of `naive_forecast`: what the naive reading computes per tick."""
    s = naive_forecast(model, obs, n)
    return s[..., 0:2].mean(1).numpy()



@dataclass(frozen=True)
class TickTiming:
    """One (P pedestrians, N samples) cell: the shipped forecaster's median and minimum ms per tick, and the
    naive reading's ms (one run; None when skipped for taking P x N passes)."""

    peds: int
    samples: int
    shipped_ms: float
    shipped_min_ms: float
    naive_ms: float | None


def shipped_vs_naive(shipped: LstmForecaster, eager: LstmEncoderDecoder, obs_all: np.ndarray, peds: list[int],
                     samples: list[int], reps: int, naive_max_passes: int) -> Iterator[TickTiming]:
    """Times both on the first P windows of `obs_all` (count, 8, 4) for every P in `peds` x N in `samples`:
    the shipped forecaster `reps` times (median), the naive one once when P x N <= `naive_max_passes`."""
    for p in peds:
        obs = obs_all[:p]
        for n in samples:
            t_ship, t_min = timings_ms(partial(shipped.forecast, obs, 1, n), reps)
            t_naive = None
            if p * n <= naive_max_passes:
                t_naive = median_ms(partial(aggregate_naive, eager, torch.as_tensor(obs), n), 1, warmup=0)
            yield TickTiming(p, n, t_ship, t_min, t_naive)


def engineering_steps(obs_all: np.ndarray, shipped: LstmEncoderDecoder, p: int, n: int, threads: int,
                      reps: int) -> Iterator[tuple[str, float]]:
    """(step, median ms per tick) of the engineering steps one at a time at P pedestrians x N samples, then
    the shipped model on 1 thread (when `threads` is not 1) and on `threads`; leaves torch on `threads`."""
    obs = torch.as_tensor(obs_all[:p])
    torch.manual_seed(0)
    h64_step = PerStepDropout(64, 64, shipped.p).eval()
    h64_var = LstmEncoderDecoder(64, 64, shipped.p).eval()
    small_step = PerStepDropout(shipped.hidden, shipped.embed_size, shipped.p).eval()
    small_var = LstmEncoderDecoder(shipped.hidden, shipped.embed_size, shipped.p).eval()
    s_h64_step, s_h64_var, s_small_step, s_small_var = (script(m) for m in (h64_step, h64_var, small_step, small_var))
    rows: list[tuple[str, Callable[[], object]]] = [
        ("hidden 64, eager, per-step dropout masks, one batch of P x N", lambda: h64_step(obs, n)),
        ("hidden 64, TorchScript, per-step masks", lambda: s_h64_step(obs, n)),
        ("hidden 64, TorchScript, per-sequence masks + embedding shared", lambda: s_h64_var(obs, n)),
        (f"hidden {shipped.hidden}, TorchScript, per-step masks", lambda: s_small_step(obs, n)),
        (f"hidden {shipped.hidden}, TorchScript, per-sequence masks + embedding shared (shipped)",
         lambda: s_small_var(obs, n)),
        (f"hidden {shipped.hidden}, shipped + predictive aggregation inside TorchScript",
         lambda: s_small_var.predictive(obs, n, False)),
    ]
    with torch.inference_mode():
        for name, fn in rows:
            yield name, median_ms(fn, reps)
        for th in ([1] if threads != 1 else []) + [threads]:
            torch.set_num_threads(th)
            yield f"shipped, {th} thread(s)", median_ms(lambda: s_small_var.predictive(obs, n, False), reps)
    torch.set_num_threads(threads)
