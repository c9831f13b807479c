"""measure how many TrackBatches per second a coop-ego process handles

`coop bench-ego`: starts a real coop-ego (constant-velocity forecaster, recording on) and floods it with
TrackBatches from `--agents` agents (`ego.bench.throughput.measure_throughput`); prints the sustained rate
it validated, buffered and recorded, beside the publisher's rate, measured in the same run.
"""

from __future__ import annotations

import argparse

from ego.bench.throughput import measure_throughput


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--agents", type=int, default=50, help="simulated agents publishing (default 50)")
    p.add_argument("--tracks", type=int, default=20, help="tracks per batch")
    p.add_argument("--messages", type=int, default=20000, help="TrackBatches sent in all (default 20000)")


def run(args: argparse.Namespace) -> int:
    r = measure_throughput(args.agents, args.tracks, args.messages)
    print(f"{args.messages} TrackBatches of {args.tracks} tracks ({r.batch_bytes} bytes) from {args.agents} agents")
    print(f"  publisher: {r.publisher_rate:9.0f} msg/s")
    print(f"  coop-ego : {r.ego_rate:9.0f} msg/s validated, buffered and recorded ({r.handled} handled)")
    print(f"  ratio ego/publisher: {r.ego_rate / r.publisher_rate:.2f}")
    return 0 if r.handled >= args.messages else 1
