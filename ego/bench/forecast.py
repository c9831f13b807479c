"""Time per tick of the shipped MC-dropout runtime vs the naive reading of the paper (`coop bench-forecast`).

Shipped: `LstmForecaster.forecast` on the TorchScript file, P pedestrians x N samples per call.
Naive: the same weights as an eager module, N separate forward passes per pedestrian, aggregated after.
`engineering_steps` times the steps from one to the other at one (P, N) on same-shape random weights (time
does not depend on the weights' values); `old_vs_new` times the runtime on the formulation shipped before
(`OneBatchModel`) against the shipped one with the same weights. The measurements are generators: each row comes as it is measured.
"""

from __future__ import annotations

import tempfile
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

from ego.bench.timing import alternating_ms, median_ms, timings_ms
from ego.forecast.lstm_runtime import LstmForecaster
from ego.training.eth_ucy import load_split
from ego.training.lstm_model import LstmEncoderDecoder
from ego.training.train import eager_from_torchscript, export_torchscript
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


class OneBatchModel(LstmEncoderDecoder):
    """The formulation shipped before the row blocks: batch-major LSTMs over all P x N rows at once, the
    embedding expanded to the rows by a copy, one `torch.rand` call per dropout mask (the same random
    stream as `dropout_masks`). Same weights and state dict as `LstmEncoderDecoder`: the reference the
    blocked module is tested and timed against. Always the paper's shape (two layers on each side)."""

    if TYPE_CHECKING:  # for the type checker only: TorchScript reads class annotations and knows no module types
        enc2: torch.nn.LSTM
        dec2: torch.nn.LSTM

    def __init__(self, hidden: int = 64, embed: int = 64, dropout: float = 0.1) -> None:
        super().__init__(hidden, embed, dropout)
        for lstm in (self.enc1, self.enc2, self.dec1, self.dec2):
            lstm.batch_first = True

    def core(self, x: torch.Tensor, n_samples: int, sample: bool, u: torch.Tensor | None = None) -> torch.Tensor:
        if u is not None:  # it draws a mask at a time: a given draw has no meaning here
            raise RuntimeError("the formulation shipped before draws its own masks: no given draw")
        p = self.p
        b = x.shape[0]
        rows = b * n_samples
        e = F.relu(self.embed(x))
        e = e.unsqueeze(1).expand(b, n_samples, 8, self.embed_size).reshape(rows, 8, self.embed_size)
        e = seq_dropout(e, p, sample)
        o1, (h1, c1) = self.enc1(e)
        o1 = seq_dropout(F.relu(o1), p, sample)
        _, (h2, c2) = self.enc2(o1)
        z = seq_dropout(F.relu(h2[0]).unsqueeze(1), p, sample)
        d_in = z.expand(rows, 12, self.hidden)
        d1, _ = self.dec1(d_in, (h1, c1))
        d1 = seq_dropout(F.relu(d1), p, sample)
        d2, _ = self.dec2(d1, (h2, c2))
        d2 = seq_dropout(F.relu(d2), p, sample)
        out = self.head(d2)
        k = torch.arange(1, 13, dtype=x.dtype, device=x.device).reshape(1, 12, 1)
        cv = (x[:, -1:, 2:4] * (k * self.step_s)).unsqueeze(1).expand(b, n_samples, 12, 2).reshape(rows, 12, 2)
        mean = cv + out[..., 0:2]
        la = torch.exp(out[..., 2].clamp(-7.0, 4.0))
        lc = torch.exp(out[..., 4].clamp(-7.0, 4.0))
        lb = out[..., 3]
        sxx = la * la + 1e-4
        sxy = la * lb
        syy = lb * lb + lc * lc + 1e-4
        return torch.cat([mean, torch.stack([sxx, sxy, syy], dim=-1)], dim=-1)


def seq_dropout(x: torch.Tensor, p: float, sample: bool) -> torch.Tensor:
    """`OneBatchModel`'s dropout: one mask per sequence of `x` (B, T, F), kept units scaled by 1 / (1 - p)."""
    if not sample or p <= 0.0:
        return x
    keep = (torch.rand(x.shape[0], 1, x.shape[2], dtype=x.dtype, device=x.device) >= p).to(x.dtype)
    return x * (keep * (1.0 / (1.0 - p)))


class PerStepDropout(OneBatchModel):
    """Reference for the steps table: a fresh dropout mask at every time step and element (`F.dropout`),
    the input expanded to P x N rows before the embedding, as a direct batched reading would do."""

    def core(self, x: torch.Tensor, n_samples: int, sample: bool, u: torch.Tensor | None = None) -> torch.Tensor:
        if u is not None:
            raise RuntimeError("a fresh mask per step: no given draw")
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


class HoistedDecoderInput(LstmEncoderDecoder):
    """Tried and kept out: decoder 1's input is the same vector z at all 12 steps, so its input projection
    W_ih z + b is computed once per row and the recurrence is written out (12 x (h W_hh^T + gx), then the
    gates). Same function as `LstmEncoderDecoder.block` to float rounding; op by op it loses to the fused
    kernel, which runs the 12 projections as one GEMM and the gates in one pass."""

    def block(self, e: torch.Tensor, cv: torch.Tensor, e_mask: torch.Tensor, h_mask: torch.Tensor,
              n_samples: int, drop: bool) -> torch.Tensor:
        z, h1, c1, h2, c2 = self.encode(e, e_mask, h_mask, n_samples, drop)
        # nn.Module.__getattr__ types the LSTM's parameters Tensor | Module
        gx = torch.addmm(self.dec1.bias_ih_l0 + self.dec1.bias_hh_l0,  # type: ignore[operator]
                         z, self.dec1.weight_ih_l0.t())  # type: ignore[operator]
        w_hh = self.dec1.weight_hh_l0.t()  # type: ignore[operator]
        h = h1[0]
        c = c1[0]
        steps: list[torch.Tensor] = []
        for _step in range(12):
            i, fg, g, o = torch.addmm(gx, h, w_hh).chunk(4, 1)
            c = torch.sigmoid(fg) * c + torch.sigmoid(i) * torch.tanh(g)
            h = torch.sigmoid(o) * torch.tanh(c)
            steps.append(h)
        return self.decode_rest(F.relu(torch.stack(steps, 0)), h2, c2, cv, h_mask, n_samples, drop)


def script(model: torch.nn.Module) -> torch.jit.ScriptModule:
    """`model` in eval mode, scripted (torch.jit's DeprecationWarning filtered)."""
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


@dataclass(frozen=True)
class OldNewTiming:
    """One (P, N) cell of `LstmForecaster.forecast` on the formulation shipped before (`OneBatchModel`) and
    on the shipped one, same weights, timed alternately: median and minimum ms per tick of each."""

    peds: int
    samples: int
    old_ms: float
    old_min_ms: float
    new_ms: float
    new_min_ms: float


def old_vs_new(model_path: Path, obs_all: np.ndarray, cells: list[tuple[int, int]], threads: int,
               reps: int) -> Iterator[OldNewTiming]:
    """Times the forecaster of `model_path` against the same weights in `OneBatchModel` (written to a
    temporary TorchScript file, loaded by the same runtime) on the first P windows of `obs_all` for every
    (P, N) in `cells`, the two alternating within each of `reps` rounds."""
    eager = eager_from_torchscript(model_path)
    old = OneBatchModel(eager.hidden, eager.embed_size, eager.p)
    old.load_state_dict(eager.state_dict())
    with tempfile.TemporaryDirectory() as tmp:
        old_path = Path(tmp) / "one_batch.pt"
        export_torchscript(old, old_path)
        old_fc = LstmForecaster(old_path, n_samples=1, threads=threads, split=False)  # it draws its own masks
        new_fc = LstmForecaster(model_path, n_samples=1, threads=threads)
        yield from pair_alternating(old_fc, new_fc, obs_all, cells, reps)


def pair_alternating(old: LstmForecaster, new: LstmForecaster, obs_all: np.ndarray, cells: list[tuple[int, int]],
                     reps: int) -> Iterator[OldNewTiming]:
    """Times `old` against `new` on the first P windows of `obs_all` for every (P, N) in `cells`, the two
    alternating within each of `reps` rounds."""
    for p, n in cells:
        obs = obs_all[:p]
        (o_med, o_min), (n_med, n_min) = alternating_ms(
            [partial(old.forecast, obs, 1, n), partial(new.forecast, obs, 1, n)], reps)
        yield OldNewTiming(p, n, o_med, o_min, n_med, n_min)


def model_label(path: Path) -> str:
    """A forecaster file as benchmark tables name it: its folder, name and hidden size ("models/default.pt
    (hidden 32)")."""
    return f"{path.parent.name}/{path.name} (hidden {eager_from_torchscript(path).hidden})"


@dataclass(frozen=True)
class ModelTiming:
    """One (P, N) cell of `LstmForecaster.forecast` for each of several TorchScript files, timed alternately:
    (median, minimum) ms per tick of each file, in the order given."""

    peds: int
    samples: int
    times: list[tuple[float, float]]


def models_side_by_side(paths: list[Path], obs_all: np.ndarray, cells: list[tuple[int, int]], threads: int,
                        reps: int) -> Iterator[ModelTiming]:
    """Times the forecasters of `paths` (each loaded by the shipped runtime) on the first P windows of
    `obs_all` for every (P, N) in `cells`, all files alternating within each of `reps` rounds."""
    forecasters = [LstmForecaster(path, n_samples=1, threads=threads) for path in paths]
    for p, n in cells:
        obs = obs_all[:p]
        yield ModelTiming(p, n, alternating_ms([partial(f.forecast, obs, 1, n) for f in forecasters], reps))


def split_vs_one_call(model_path: Path, obs_all: np.ndarray, cells: list[tuple[int, int]], threads: int,
                      reps: int) -> Iterator[OldNewTiming]:
    """Times `model_path` as the runtime ships it (a call's pedestrians as `threads` parts in parallel threads,
    torch on 1 thread each) against one call on `threads` torch threads (`split=False`), same file, on the first
    P windows of `obs_all` for every (P, N) in `cells`, alternating within each of `reps` rounds: `old_ms` is the
    one call, `new_ms` the parts."""
    one = LstmForecaster(model_path, n_samples=1, threads=threads, split=False)
    parts = LstmForecaster(model_path, n_samples=1, threads=threads)
    yield from pair_alternating(one, parts, obs_all, cells, reps)


def engineering_steps(obs_all: np.ndarray, shipped: LstmEncoderDecoder, p: int, n: int, threads: int,
                      reps: int) -> Iterator[tuple[str, float]]:
    """(step, median ms per tick) of the engineering steps at P pedestrians x N samples, all timed in turn
    within each of `reps` rounds, then the shipped model on 1 thread (when `threads` is not 1) and on
    `threads`; leaves torch on `threads`. Rows marked "tried" are measured alternatives not shipped."""
    obs = torch.as_tensor(obs_all[:p])
    torch.manual_seed(0)
    hid, emb, drop = shipped.hidden, shipped.embed_size, shipped.p
    h64_step = PerStepDropout(64, 64, drop).eval()
    h64_var = OneBatchModel(64, 64, drop).eval()
    small_step = PerStepDropout(hid, emb, drop).eval()
    small_var = OneBatchModel(hid, emb, drop).eval()
    weights = small_var.state_dict()
    one_block = LstmEncoderDecoder(hid, emb, drop, chunk_rows=p * n)
    blocked = LstmEncoderDecoder(hid, emb, drop)
    hoisted = HoistedDecoderInput(hid, emb, drop)
    for m in (one_block, blocked, hoisted):
        m.load_state_dict(weights)
    s_h64_step, s_h64_var, s_small_step, s_small_var, s_one, s_blocked, s_hoisted = (
        script(m) for m in (h64_step, h64_var, small_step, small_var, one_block, blocked, hoisted))
    eager_fp32 = blocked.eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", UserWarning)  # torch's notice that quantized tensors are deprecated
        eager_int8 = torch.ao.quantization.quantize_dynamic(LstmEncoderDecoder(hid, emb, drop).eval(),
                                                            {torch.nn.LSTM, torch.nn.Linear}, dtype=torch.qint8)
    rows: list[tuple[str, Callable[[], object]]] = [
        ("hidden 64, eager, per-step dropout masks, one batch of P x N", lambda: h64_step(obs, n)),
        ("hidden 64, TorchScript, per-step masks", lambda: s_h64_step(obs, n)),
        ("hidden 64, TorchScript, per-sequence masks + embedding shared", lambda: s_h64_var(obs, n)),
        (f"hidden {hid}, TorchScript, per-step masks", lambda: s_small_step(obs, n)),
        (f"hidden {hid}, TorchScript, per-sequence masks + embedding shared", lambda: s_small_var(obs, n)),
        (f"hidden {hid}, + predictive aggregation inside TorchScript (shipped before)",
         lambda: s_small_var.predictive(obs, n, False)),
        ("+ time-major LSTMs, masks broadcast over the window's embedding (no copy), one torch.rand",
         lambda: s_one.predictive(obs, n, False)),
        (f"+ blocks of {blocked.chunk_rows} rows through the whole network (shipped)",
         lambda: s_blocked.predictive(obs, n, False)),
        ("tried: + decoder 1's W_ih z + b once per row, hand-written recurrence",
         lambda: s_hoisted.predictive(obs, n, False)),
        ("tried: shipped code eager (reference for the next row)", lambda: eager_fp32.predictive(obs, n, False)),
        ("tried: eager, int8 dynamic quantization of the LSTMs and Linears",
         lambda: eager_int8.predictive(obs, n, False)),
    ]
    with torch.inference_mode():
        for (name, _), (t, _) in zip(rows, alternating_ms([fn for _, fn in rows], reps), strict=True):
            yield name, t
        for th in ([1] if threads != 1 else []) + [threads]:
            torch.set_num_threads(th)
            yield f"shipped, {th} thread(s)", median_ms(lambda: s_blocked.predictive(obs, n, False), reps)
    torch.set_num_threads(threads)
