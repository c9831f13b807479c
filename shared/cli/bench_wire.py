"""time decode + validate of a 20-track TrackBatch and encode of a 20-forecast ForecastBatch beside plain JSON, and a
large ForecastBatch with the collector paused and not

`coop bench-wire`: the wire codec (`shared.wire`) on the two messages that dominate a site's traffic, beside
`json.loads` / `json.dumps` of the same JSON (the floor), in one run; see `shared.wire.bench`.
"""

from __future__ import annotations

import argparse

from shared.wire.bench import BENCH_FORECASTS, BENCH_TRACKS, bench_collector, bench_large_checks, bench_wire


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--calls", type=int, default=2000, help="calls per round")
    p.add_argument("--rounds", type=int, default=7, help="rounds; the median round is reported")
    p.add_argument("--large", type=int, default=1000, help="forecasts of the large batch (0: skip that table)")
    p.add_argument("--heap-objects", type=int, default=500_000,
                   help="live tracked objects around the large batch's encode (default 500000)")


def run(args: argparse.Namespace) -> int:
    b = bench_wire(args.calls, args.rounds)
    us = 1e6
    print(f"coop bench-wire: median of {args.rounds} rounds of {args.calls} calls, microseconds per call")
    print(f"  TrackBatch, {BENCH_TRACKS} tracks with covariances ({b.track_bytes} bytes), decode + validate:")
    print(f"    json.loads (the floor)   {b.decode_json_s * us:8.1f}")
    print(f"    shared.wire              {b.decode_wire_s * us:8.1f}   ({b.decode_wire_s / b.decode_json_s:.1f} x the floor)")
    print(f"  ForecastBatch, {BENCH_FORECASTS} forecasts ({b.forecast_bytes} bytes), encode:")
    print(f"    json.dumps (the floor)   {b.encode_json_s * us:8.1f}")
    print(f"    shared.wire              {b.encode_wire_s * us:8.1f}   ({b.encode_wire_s / b.encode_json_s:.1f} x the floor)")
    print(f"  ForecastBatch decode + validate, shared.wire: {b.decode_forecasts_wire_s * us:.1f}")
    if args.large > 0:
        c = bench_collector(args.large, args.heap_objects, args.rounds)
        print(f"  ForecastBatch of {c.forecasts} forecasts among {c.heap_objects} live objects, encode, median ms of "
              f"{args.rounds}, alternating:")
        print(f"    collector paused (shipped)  {c.paused_ms:8.1f}   ({c.paused_collections} collections)")
        print(f"    collector running           {c.unpaused_ms:8.1f}   ({c.unpaused_collections} collections; "
              f"{c.unpaused_ms / c.paused_ms:.1f} x)")
        for n in (args.large, 4 * args.large):
            arrays, decoded = bench_large_checks(n, args.rounds)
            print(f"  ForecastBatch of {n} forecasts, encode, median ms of {args.rounds}, alternating, collector paused:")
            print(f"    fields checked on the arrays (shipped)  {arrays:8.1f}")
            print(f"    bytes decoded again (before)            {decoded:8.1f}   ({decoded / arrays:.1f} x)")
    return 0
