"""How close the forecaster runs to what this machine's matrix products allow (`coop bench-forecast --floor`).

Every MC-dropout pass has its own masks, so each pass runs every LSTM product of its own: the products are
work that cannot be shared between samples. `pass_products` lists them for a model's shape; `ProductsAlone`
and `PartsAlone` run exactly those products (the same shapes, in the same blocks of rows, as plain
`torch.addmm` on random tensors: no gates, no nonlinearities, no state updates), as one call and as the
runtime's parts; `peak_gflops` is the machine's rate on one large square product. The shipped call cannot
run faster than its own products alone. And no formulation of the model, whatever shapes it chooses, can run
faster than its irreducible products (`pass_products(..., hoisted=True)`: decoder 1's input, the same
encoded vector at every step, projected once per pass) at the peak rate. When those floors exceed a time
budget on a machine, no software change that keeps the model and its per-sample masks meets it there.
"""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial

import numpy as np
import torch

from ego.bench.timing import alternating_ms, timings_ms
from ego.forecast.lstm_runtime import LstmForecaster, part_bounds
from ego.training.lstm_model import LstmEncoderDecoder, windows_per_block
from shared.timegrid import OBS_STEPS, PRED_STEPS


@dataclass(frozen=True)
class Product:
    """`steps` products of (rows x k) by (k x n) per block of rows; `stacked`: one product of (steps * rows x k)
    instead (an LSTM's input projection, computed for all its steps at once by the fused kernel)."""

    name: str
    steps: int
    k: int
    n: int
    stacked: bool

    def flops(self, rows: int) -> int:
        return 2 * self.steps * rows * self.k * self.n


def pass_products(hidden: int, embed: int, layers: int = 2, stride: int = 1, hoisted: bool = False) -> list[Product]:
    """The matrix products of one pass of `LstmEncoderDecoder` (hidden, embed, layers, decoder stride): per LSTM
    its input projection (stacked over its steps) and its recurrent product per step, then the head. The
    embedding runs once per window, not per pass, and is left out. `hoisted`: decoder 1's input projection
    once per pass instead of at each of its steps (its input is the same vector at every step; the shipped
    fused kernel projects it at each)."""
    gates = 4 * hidden
    dec_steps = PRED_STEPS // stride
    out = [Product("encoder 1 input", OBS_STEPS, embed, gates, True),
           Product("encoder 1 recurrent", OBS_STEPS, hidden, gates, False)]
    if layers == 2:
        out += [Product("encoder 2 input", OBS_STEPS, hidden, gates, True),
                Product("encoder 2 recurrent", OBS_STEPS, hidden, gates, False)]
    out += [Product("decoder 1 input", 1 if hoisted else dec_steps, hidden, gates, True),
            Product("decoder 1 recurrent", dec_steps, hidden, gates, False)]
    if layers == 2:
        out += [Product("decoder 2 input", dec_steps, hidden, gates, True),
                Product("decoder 2 recurrent", dec_steps, hidden, gates, False)]
    out.append(Product("head", dec_steps, hidden, 5 * stride, True))
    return out


def call_flops(products: list[Product], rows: int) -> int:
    """Floating-point operations (multiply and add counted apart) of the products of a call of `rows` passes."""
    return sum(p.flops(rows) for p in products)


def block_rows(windows: int, n_samples: int, chunk_rows: int) -> list[int]:
    """The rows of each block a call of `windows` x `n_samples` runs in (as `LstmEncoderDecoder.core` cuts it)."""
    per = windows_per_block(windows, n_samples, chunk_rows, 1)
    return [(min(windows, w0 + per) - w0) * n_samples for w0 in range(0, windows, per)]


class ProductsAlone:
    """A call's products alone, ready to time: random operands of every shape, allocated once."""

    def __init__(self, products: list[Product], blocks: list[int], seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        self.work: list[tuple[int, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = []
        for rows in sorted(set(blocks)):
            count = blocks.count(rows)
            for p in products:
                m = p.steps * rows if p.stacked else rows
                a = torch.randn(m, p.k, generator=g)
                w = torch.randn(p.k, p.n, generator=g)
                bias = torch.randn(p.n, generator=g)
                self.work.append((count * (1 if p.stacked else p.steps), a, w, bias, torch.empty(m, p.n)))

    def __call__(self) -> None:
        for times, a, w, bias, out in self.work:
            for _ in range(times):
                torch.addmm(bias, a, w, out=out)


@contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """torch's intra-op threads at `threads` inside the block, as they were after it."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def peak_gflops(threads: int, size: int = 2048, reps: int = 7) -> float:
    """GFLOP/s of one (size x size) by (size x size) float32 product on `threads` torch threads, from the fastest
    of `reps` (the run least disturbed by other load: on a shared machine the median understates the rate)."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    out = torch.empty(size, size)
    with torch_threads(threads):
        _, fastest = timings_ms(lambda: torch.mm(a, b, out=out), reps)
    return 2 * size**3 / (fastest / 1000.0) / 1e9


def part_blocks(windows: int, n_samples: int, chunk_rows: int, parts: int) -> list[list[int]]:
    """The blocks' rows of each part of a call cut as `LstmForecaster` cuts it (`parts` runs of consecutive
    pedestrians, each a call of its own)."""
    bounds = part_bounds(windows, parts)
    return [block_rows(w1 - w0, n_samples, chunk_rows) for w0, w1 in zip(bounds, bounds[1:])]


class PartsAlone:
    """The products of a call in parts: each part's products on a thread of its own, torch on one thread, as
    the runtime runs them (`torch.addmm` releases the GIL)."""

    def __init__(self, products: list[Product], parts: list[list[int]]) -> None:
        self.parts = [ProductsAlone(products, blocks, seed=i) for i, blocks in enumerate(parts)]
        self.pool = ThreadPoolExecutor(len(self.parts) - 1) if len(self.parts) > 1 else None

    def __call__(self) -> None:
        others = [self.pool.submit(p) for p in self.parts[1:]] if self.pool else []
        self.parts[0]()
        for f in others:
            f.result()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()


@dataclass(frozen=True)
class FloorTiming:
    """One (P, N) cell: the shipped call and its products alone, timed in turn (median ms of each)."""

    peds: int
    samples: int
    gflop: float  # of the call's products
    irreducible_gflop: float  # of the products any formulation must do (decoder 1's input projected once)
    shipped_ms: float
    one_call_ms: float  # the products of one call on `threads` torch threads
    parts_ms: float  # the products of the call cut in `threads` parts, one thread each


def floor_table(forecaster: LstmForecaster, model: LstmEncoderDecoder, obs_all: np.ndarray,
                cells: list[tuple[int, int]], threads: int, reps: int) -> Iterator[FloorTiming]:
    """For every (P, N) in `cells`: `forecaster` on the first P windows of `obs_all`, against the products of
    `model`'s shape alone in both layouts (one call on `threads` torch threads; `threads` parts on one each),
    the three timed in turn within each of `reps` rounds. The products' thread counts hold only around their
    own runs."""
    products = pass_products(model.hidden, model.embed_size, model.layers, model.stride)
    irreducible = pass_products(model.hidden, model.embed_size, model.layers, model.stride, hoisted=True)
    chunk = int(getattr(forecaster.module, "chunk_rows", model.chunk_rows))  # the file's own blocks
    for p, n in cells:
        one = ProductsAlone(products, block_rows(p, n, chunk))
        parts = PartsAlone(products, part_blocks(p, n, chunk, threads))

        def one_call(one: ProductsAlone = one) -> None:
            with torch_threads(threads):
                one()

        def in_parts(parts: PartsAlone = parts) -> None:
            with torch_threads(1):
                parts()

        try:
            with torch.inference_mode():
                (shipped, _), (one_ms, _), (parts_ms, _) = alternating_ms(
                    [partial(forecaster.forecast, obs_all[:p], 1, n), one_call, in_parts], reps)
        finally:
            parts.close()
        yield FloorTiming(p, n, call_flops(products, p * n) / 1e9, call_flops(irreducible, p * n) / 1e9, shipped,
                          one_ms, parts_ms)
