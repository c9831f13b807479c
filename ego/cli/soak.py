"""days of running in an hour: the demo site plus a simulated load at 10x clock speed, memory, descriptors, sockets

`coop soak`: `ego.bench.soak.run_soak` runs the demo's coop-ego and coop-agents and `--load-agents` simulated
agents on one simulated clock `--speed` times faster than the wall for `--duration` wall seconds, with the
ego's recording rotated every `--rotate-s`; prints a line per sample, then each process's RSS, open file
descriptors, sockets and threads early against late, the ticks the ego skipped or forecast late, and whether
every rotated recording reads strictly.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ego.bench.soak import report, run_soak, sample_line


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=3600.0, help="wall seconds (default 3600)")
    p.add_argument("--speed", type=float, default=10.0, help="simulated clock speed (default 10)")
    p.add_argument("--load-agents", type=int, default=20, help="simulated agents beside the demo's (default 20)")
    p.add_argument("--load-tracks", type=int, default=5, help="pedestrians per load agent")
    p.add_argument("--rotate-s", type=float, default=300.0, help="recording.rotate_s of the ego (wall s)")
    p.add_argument("--sample-s", type=float, default=30.0, help="wall seconds between samples")
    p.add_argument("--forecaster", default=None, help="the ego's forecaster.kind (default: configs/ego.yaml's)")
    p.add_argument("--out", default=None, help="folder for the recordings and logs (default: a temporary one)")


def run(args: argparse.Namespace) -> int:
    r = run_soak(args.duration, args.speed, args.load_agents, args.load_tracks, args.rotate_s, args.sample_s,
                 Path(args.out) if args.out else None, on_sample=lambda s: print(sample_line(s), flush=True),
                 forecaster=args.forecaster)
    if not r.samples:
        print("no samples: a process exited at once (see the logs)")
        return 1
    report(r)
    ok = all(f[2] for f in r.files) and all(c == 0 for c in r.exit_codes.values())
    return 0 if ok else 1
