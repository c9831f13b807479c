"""`coop bench-forecast`: time per tick of the shipped MC-dropout runtime vs the naive reading of the paper.

Shipped: `LstmForecaster.forecast` on the TorchScript file, P pedestrians x N samples as one batch.
Naive: the same weights as an eager module, N separate forward passes per pedestrian, aggregated after.
Both run in one process, one after the other, for P in {1, 8, 32, 100} x N in {20, 50, 100}; the ratio is
naive / shipped. A second table times the engineering steps at one (P, N) on same-shape random weights
(time does not depend on the weights' values).
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ego.forecast.eth_ucy import load_split
from ego.forecast.factory import MODELS_DIR
from ego.forecast.lstm_model import LstmEncoderDecoder
from ego.forecast.lstm_runtime import LstmForecaster
from ego.forecast.train import eager_from_torchscript
from shared.paths import default_data_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, default=MODELS_DIR / "default.pt", help="TorchScript forecaster")
    parser.add_argument("--data", type=Path, default=default_data_dir("eth_ucy"),
                        help="ETH/UCY folder: real observed windows as input (random walks if absent)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--reps", type=int, default=7, help="repetitions of each shipped timing (median shown)")
    parser.add_argument("--peds", type=int, nargs="+", default=[1, 8, 32, 100])
    parser.add_argument("--samples", type=int, nargs="+", default=[20, 50, 100])
    parser.add_argument("--naive-max-passes", type=int, default=10000,
                        help="skip the naive timing when P x N exceeds this (it runs P x N forward passes)")
    parser.add_argument("--steps-at", type=int, nargs=2, default=[32, 100], metavar=("P", "N"),
                        help="(P, N) for the table of engineering steps")
    parser.add_argument("--no-steps", action="store_true", help="skip the engineering-steps table")


def median_ms(fn: Callable[[], object], reps: int, warmup: int = 2) -> float:
    """Median wall time of `fn` in milliseconds."""
    return timings_ms(fn, reps, warmup)[0]


def timings_ms(fn: Callable[[], object], reps: int, warmup: int = 2) -> tuple[float, float]:
    """Median and minimum wall time of `fn` in milliseconds (the minimum is least disturbed by other load)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000.0)
    return statistics.median(times), min(times)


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


def _script(model: torch.nn.Module) -> torch.jit.ScriptModule:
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
    pos = np.cumsum(vel * 0.4, axis=1)
    return np.concatenate([pos, vel], -1).astype(np.float32)


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    shipped = LstmForecaster(args.model, n_samples=1, threads=args.threads)
    eager = eager_from_torchscript(args.model)
    obs_all = bench_inputs(args.data, max(args.peds))
    print(f"model {args.model} (hidden {eager.hidden}, p {eager.p}), torch threads {torch.get_num_threads()}, "
          f"median of {args.reps} (naive: 1 run)")
    print("| P | N | shipped ms/tick (median) | shipped min | naive ms/tick | naive / shipped (median) |")
    print("|---|---|---|---|---|---|")
    for p in args.peds:
        obs = obs_all[:p]
        for n in args.samples:
            shipped.n_samples = n
            t_ship, t_min = timings_ms(partial(shipped.forecast, obs, 1), args.reps)
            if p * n <= args.naive_max_passes:
                x = torch.as_tensor(obs)
                t_naive = median_ms(partial(_aggregate_naive, eager, x, n), 1, warmup=0)
                print(f"| {p} | {n} | {t_ship:.1f} | {t_min:.1f} | {t_naive:.0f} | {t_naive / t_ship:.0f}x |", flush=True)
            else:
                print(f"| {p} | {n} | {t_ship:.1f} | {t_min:.1f} | (skipped) | |", flush=True)
    if not args.no_steps:
        steps_table(obs_all, eager, args.steps_at[0], args.steps_at[1], args.threads, args.reps)
    return 0


def _aggregate_naive(model: LstmEncoderDecoder, obs: torch.Tensor, n: int) -> np.ndarray:
    s = naive_forecast(model, obs, n)
    return s[..., 0:2].mean(1).numpy()


def steps_table(obs_all: np.ndarray, shipped: LstmEncoderDecoder, p: int, n: int, threads: int, reps: int) -> None:
    """Times the engineering steps one at a time at P pedestrians x N samples."""
    obs = torch.as_tensor(obs_all[:p])
    torch.manual_seed(0)
    h64_step = PerStepDropout(64, 64, shipped.p).eval()
    h64_var = LstmEncoderDecoder(64, 64, shipped.p).eval()
    small_step = PerStepDropout(shipped.hidden, shipped.embed_size, shipped.p).eval()
    small_var = LstmEncoderDecoder(shipped.hidden, shipped.embed_size, shipped.p).eval()
    s_h64_step, s_h64_var, s_small_step, s_small_var = (_script(m) for m in (h64_step, h64_var, small_step, small_var))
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
    print(f"\nEngineering steps at P = {p}, N = {n} ({threads} threads unless noted; same-shape random weights):")
    print("| step | ms/tick | vs first row |")
    print("|---|---|---|")
    first = None
    with torch.inference_mode():
        for name, fn in rows:
            t = median_ms(fn, reps)
            first = first or t
            print(f"| {name} | {t:.1f} | {first / t:.1f}x |", flush=True)
        for th in ([1] if threads != 1 else []) + [threads]:
            torch.set_num_threads(th)
            t = median_ms(lambda: s_small_var.predictive(obs, n, False), reps)
            print(f"| shipped, {th} thread(s) | {t:.1f} | {(first or t) / t:.1f}x |", flush=True)
    torch.set_num_threads(threads)
