"""time per tick of the poses from co-observed pedestrians beside the rest of the ego's tick

`coop bench-track-pose [--recording LOG.mcap] [--agents N --tracks M --ticks T]`: `ego.bench.track_pose` on
a recording of the demo site (default tests/fixtures/pre-wire.mcap) and on a synthetic site of N cameras that
all see the same M pedestrians; prints the median, 95th percentile and largest ms per tick of the pose
monitors, of the rest of the tick, and of the tick with the monitors off (the baseline), side by side.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ego.bench.track_pose import DEMO_RECORDING, run_bench


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--recording", type=Path, default=DEMO_RECORDING,
                   help="a recording of the demo site's ego1 (default: %(default)s)")
    p.add_argument("--agents", type=int, default=20, help="cameras of the synthetic site (default %(default)s)")
    p.add_argument("--tracks", type=int, default=20, help="pedestrians every camera sees (default %(default)s)")
    p.add_argument("--ticks", type=int, default=150, help="ticks of the synthetic site (default %(default)s, 60 s)")


def run(args: argparse.Namespace) -> int:
    """Exit status: 0 done, 2 bad input (message on stderr)."""
    return run_bench(args.recording, args.agents, args.tracks, args.ticks)
