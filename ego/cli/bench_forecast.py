"""time per tick of the MC-dropout forecaster vs the naive reading

`coop bench-forecast`: time per tick of the shipped MC-dropout runtime vs the naive reading of the paper
(`ego.bench.forecast`). Shipped: `LstmForecaster.forecast` on the TorchScript file, P pedestrians x N
samples per call (the pedestrians as `--threads` parts in parallel threads). Naive: the same weights as an eager module, N separate forward passes per pedestrian, aggregated after.
Both run in one process, one after the other, for P in {1, 8, 32, 100} x N in {20, 50, 100}; the ratio is
naive / shipped. A second table times, in the same runtime, the formulation shipped before (one batch of
P x N rows) against the shipped one (blocks of rows) with the same weights, at P x N in {1000 x 20,
1000 x 50, 100 x 100}. `--versus FILE ...` adds a table timing other forecaster files (e.g. the
previous default) beside `--model` at the `--versus-cells`, alternating within each round; `--split-cells` the
shipped parts against one call on `--threads` torch threads, same file; `--floor` the shipped call beside its
matrix products alone and the machine's peak product rate (`ego.bench.floor`: the floors below which no
formulation with per-sample masks can go). A third times the engineering steps at one (P, N), default 1000 x 20, on same-shape
random weights (time does not depend on the weights' values), the rows timed in turn.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from ego.bench.floor import floor_table, peak_gflops
from ego.bench.forecast import (
    OldNewTiming,
    bench_inputs,
    engineering_steps,
    model_label,
    models_side_by_side,
    old_vs_new,
    shipped_vs_naive,
    split_vs_one_call,
)
from ego.forecast.lstm_runtime import LstmForecaster
from ego.forecast.registry import MODELS_DIR
from ego.training.lstm_model import LstmEncoderDecoder
from ego.training.train import eager_from_torchscript
from shared.errors import ConfigError
from shared.paths import default_data_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, default=MODELS_DIR / "default.pt", help="TorchScript forecaster")
    parser.add_argument("--data", type=Path, default=default_data_dir("eth_ucy"),
                        help="ETH/UCY folder: real observed windows as input (random walks if absent)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--reps", type=int, default=7, help="repetitions of each shipped timing (median shown)")
    parser.add_argument("--peds", type=int, nargs="+", default=[1, 8, 32, 100],
                        help="pedestrians per scene, one timing each (default 1 8 32 100)")
    parser.add_argument("--samples", type=int, nargs="+", default=[20, 50, 100],
                        help="MC-dropout samples per pedestrian, one timing each (default 20 50 100)")
    parser.add_argument("--naive-max-passes", type=int, default=10000,
                        help="skip the naive timing when P x N exceeds this (it runs P x N forward passes)")
    parser.add_argument("--compare", nargs="*", default=["1000x20", "1000x50", "100x100"], metavar="PxN",
                        help="cells timed on the formulation shipped before vs the shipped one (none: skip)")
    parser.add_argument("--versus", type=Path, nargs="*", default=[], metavar="FILE",
                        help="other TorchScript forecasters timed beside --model, alternating (none: skip)")
    parser.add_argument("--versus-cells", nargs="+", default=["1000x20", "100x100", "32x100"], metavar="PxN",
                        help="cells of the --versus table (default 1000x20 100x100 32x100)")
    parser.add_argument("--split-cells", nargs="*", default=["1000x20", "100x100", "32x100", "8x20"], metavar="PxN",
                        help="cells timed as the runtime runs a call (pedestrians in parts, one thread each) against "
                             "one call on --threads torch threads (none: skip)")
    parser.add_argument("--floor", nargs="*", default=[], metavar="PxN",
                        help="cells at which the shipped call is timed beside its matrix products alone (the "
                             "same shapes and blocks, no gates), with the machine's peak product rate")
    parser.add_argument("--steps-at", type=int, nargs=2, default=[1000, 20], metavar=("P", "N"),
                        help="(P, N) for the table of engineering steps")
    parser.add_argument("--no-steps", action="store_true", help="skip the engineering-steps table")


def parse_cell(text: str, option: str = "--compare") -> tuple[int, int]:
    """'1000x20' -> (1000, 20); ConfigError naming `option` otherwise."""
    p, sep, n = text.partition("x")
    if not sep or not p.isdigit() or not n.isdigit() or int(p) < 1 or int(n) < 1:
        raise ConfigError(f"{option}: expected cells like 1000x20 (P pedestrians x N samples), got '{text}'")
    return int(p), int(n)


def print_pair_table(title: str, old: str, new: str, rows: Iterable[OldNewTiming]) -> None:
    """A table of two forecasters timed side by side, `old` and `new` naming its columns."""
    print(f"\n{title}")
    print(f"| P | N | {old} ms/tick (median) | {old} min | {new} ms/tick (median) | {new} min | {old} / {new} |")
    print("|---|---|---|---|---|---|---|")
    for c in rows:
        print(f"| {c.peds} | {c.samples} | {c.old_ms:.1f} | {c.old_min_ms:.1f} | {c.new_ms:.1f} | {c.new_min_ms:.1f} "
              f"| {c.old_ms / c.new_ms:.2f}x |", flush=True)


def print_floor_table(shipped: LstmForecaster, eager: LstmEncoderDecoder, obs_all: np.ndarray,
                      cells: list[tuple[int, int]], threads: int, reps: int) -> None:
    """The shipped call beside its matrix products alone, and the bound the machine's peak rate gives."""
    peak = peak_gflops(threads)
    print(f"\nThe shipped call against its matrix products alone (every LSTM's input and recurrent products and "
          f"the head's, the same shapes and blocks as plain torch.addmm: no gates, no state updates), timed in "
          f"turn, median of {reps}; the machine's peak: a 2048^3 product at {peak:.1f} GFLOP/s on {threads} "
          f"thread(s), fastest of 7:")
    print("| P | N | GFLOP of products (irreducible) | shipped ms | products alone, one call ms | products alone, "
          "in parts ms | irreducible at the peak rate ms | shipped GFLOP/s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in floor_table(shipped, eager, obs_all, cells, threads, reps):
        print(f"| {r.peds} | {r.samples} | {r.gflop:.2f} ({r.irreducible_gflop:.2f}) | {r.shipped_ms:.1f} | "
              f"{r.one_call_ms:.1f} | {r.parts_ms:.1f} | {r.irreducible_gflop / peak * 1000:.1f} | "
              f"{r.gflop / r.shipped_ms * 1000:.1f} |", flush=True)


def run(args: argparse.Namespace) -> int:
    cells = [parse_cell(c) for c in args.compare]
    versus_cells = [parse_cell(c, "--versus-cells") for c in args.versus_cells]
    split_cells = [parse_cell(c, "--split-cells") for c in args.split_cells]
    floor_cells = [parse_cell(c, "--floor") for c in args.floor]
    for path in args.versus:
        if not path.is_file():
            raise ConfigError(f"--versus {path}: no such file")
    torch.set_num_threads(args.threads)
    shipped = LstmForecaster(args.model, n_samples=1, threads=args.threads)
    eager = eager_from_torchscript(args.model)
    obs_all = bench_inputs(args.data, max([*args.peds, *(p for p, _ in cells + versus_cells + split_cells + floor_cells),
                                           args.steps_at[0]]))
    print(f"model {args.model} (hidden {eager.hidden}, p {eager.p}), torch threads {torch.get_num_threads()}, "
          f"median of {args.reps} (naive: 1 run)")
    print("| P | N | shipped ms/tick (median) | shipped min | naive ms/tick | naive / shipped (median) |")
    print("|---|---|---|---|---|---|")
    for r in shipped_vs_naive(shipped, eager, obs_all, args.peds, args.samples, args.reps, args.naive_max_passes):
        if r.naive_ms is not None:
            print(f"| {r.peds} | {r.samples} | {r.shipped_ms:.1f} | {r.shipped_min_ms:.1f} | {r.naive_ms:.0f} "
                  f"| {r.naive_ms / r.shipped_ms:.0f}x |", flush=True)
        else:
            print(f"| {r.peds} | {r.samples} | {r.shipped_ms:.1f} | {r.shipped_min_ms:.1f} | (skipped) | |", flush=True)
    if cells:
        print_pair_table(f"Before (one batch of P x N rows) vs shipped (blocks of rows), same weights, same runtime, "
                         f"timed alternately, median of {args.reps}:", "before", "shipped",
                         old_vs_new(args.model, obs_all, cells, args.threads, args.reps))
    if split_cells and args.threads > 1:
        print_pair_table(f"A call's pedestrians in {args.threads} parts at once, one thread each (shipped), against "
                         f"one call on {args.threads} torch threads, same file, timed alternately, median of "
                         f"{args.reps}:", "one call", "parts",
                         split_vs_one_call(args.model, obs_all, split_cells, args.threads, args.reps))
    if floor_cells:
        print_floor_table(shipped, eager, obs_all, floor_cells, args.threads, args.reps)
    if args.versus:
        files = [args.model, *args.versus]
        names = [model_label(path) for path in files]
        print(f"\nForecaster files side by side, same runtime, timed alternately, median (min) ms/tick of {args.reps}:")
        print("| P | N | " + " | ".join(names) + " | " + " | ".join(f"{n} / {names[0]}" for n in names[1:]) + " |")
        print("|---|---|" + "---|" * (2 * len(files) - 1))
        for m in models_side_by_side(files, obs_all, versus_cells, args.threads, args.reps):
            own = m.times[0][0]
            print(f"| {m.peds} | {m.samples} | " + " | ".join(f"{med:.1f} ({low:.1f})" for med, low in m.times)
                  + " | " + " | ".join(f"{med / own:.2f}x" for med, _ in m.times[1:]) + " |", flush=True)
    if not args.no_steps:
        p, n = args.steps_at
        print(f"\nEngineering steps at P = {p}, N = {n} ({args.threads} threads unless noted; same-shape random "
              f"weights; the rows timed in turn, median of {args.reps}):")
        print("| step | ms/tick | vs first row |")
        print("|---|---|---|")
        first = None
        for name, t in engineering_steps(obs_all, eager, p, n, args.threads, args.reps):
            first = first or t
            print(f"| {name} | {t:.1f} | {first / t:.1f}x |", flush=True)
    return 0
