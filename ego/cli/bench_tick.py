"""time one ego tick in-process, stage by stage, at a site of agents x tracks

`coop bench-tick`: `EgoPipeline.process_tick` on the walkers of `coop bench-load`, without the bus, every due
pedestrian forecast with every sample (`ego.bench.tick`): median ms per tick of decoding the agents'
TrackBatches, fusion, forecasting (due windows, forecaster, online calibration) and encoding the ForecastBatch,
with the collector's time and full collections per tick. One row per forecaster setting (`--model` files and
`--forecaster` kinds) and per `--collector` mode (paused in the codecs as shipped, or running as CPython's
default), run one after the other in one process.
"""

from __future__ import annotations

import argparse

from ego.bench.tick import bench_ticks, describe


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--agents", type=int, default=50, help="cameras (default 50)")
    p.add_argument("--tracks", type=int, default=20, help="pedestrians per camera (default 20)")
    p.add_argument("--forecaster", nargs="+", default=["lstm"], help="forecaster kinds (default lstm)")
    p.add_argument("--model", nargs="*", default=[None], help="model files for lstm (default: the shipped one)")
    p.add_argument("--samples", type=int, default=20, help="MC samples per pedestrian (default 20)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--ticks", type=int, default=40, help="ticks stepped (default 40)")
    p.add_argument("--warmup", type=int, default=15, help="first ticks not timed (default 15)")
    p.add_argument("--collector", nargs="+", choices=["paused", "running"], default=["paused"],
                   help="the collector in the codecs: paused (shipped) or running (CPython's default)")


def run(args: argparse.Namespace) -> int:
    if not 0 <= args.warmup < args.ticks:
        print(f"coop bench-tick: --warmup {args.warmup} must be below --ticks {args.ticks}")
        return 2
    settings = [(kind, model) for kind in args.forecaster for model in (args.model if kind == "lstm" else [None])]
    print(f"{args.agents} agents x {args.tracks} pedestrians, {args.samples} samples, {args.threads} torch threads; "
          f"median ms per tick over ticks {args.warmup}..{args.ticks - 1} (collector: mean per tick)")
    print("| forecaster | collector | decode | fuse | forecast | encode | total | collector ms | full collections "
          "| forecasts |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for kind, model in settings:
        for mode in args.collector:
            s = bench_ticks(args.agents, args.tracks, kind, model, args.samples, args.threads, args.ticks,
                            args.warmup, mode == "paused")
            print(f"| {describe(kind, model)} | {mode} | {s.decode_ms:.1f} | {s.fuse_ms:.1f} | {s.forecast_ms:.1f} "
                  f"| {s.encode_ms:.1f} | {s.total_ms:.1f} | {s.collector_ms:.1f} | {s.full_collections:.2f} "
                  f"| {s.forecasts:.0f} |", flush=True)
    return 0
