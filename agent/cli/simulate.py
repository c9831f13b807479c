"""simulate every camera of a scenario offline and write tracks, features and truth to MCAP

    coop simulate --scenario S.yaml --duration 60 --seed 1 --out run.mcap [--occlusion cam2:1:3]

Every camera of the scenario simulated as fast as possible (`agent.sim.simulate`): each camera's
TrackBatches, features and ground truth written to one MCAP file, and a summary printed.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from agent.sim.simulate import Occlusion, simulate, write_recording
from shared.config import DEMO_SCENARIO
from shared.errors import CoopError
from shared.scenario import load_scenario


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default=str(DEMO_SCENARIO), help="scenario YAML (default: the built-in demo)")
    p.add_argument("--duration", type=float, default=60.0, help="simulated seconds (default 60)")
    p.add_argument("--seed", type=int, default=1, help="seed of the detectors' noise (default 1)")
    p.add_argument("--out", required=True, help="MCAP file to write")
    p.add_argument("--occlusion", action="append", default=[], metavar="CAM:START:END",
                   help="hide every pedestrian from camera CAM from START to END seconds after it appears "
                        "(END may be inf); repeatable")
    p.add_argument("--features-every", type=float, default=10.0, metavar="S",
                   help="record a features message (fresh frame) every S seconds, from t = 0 (default 10; 0 = once)")
    p.add_argument("--no-depth-noise", action="store_true",
                   help="features from the noise-free rendered depth instead of the camera's depth noise model")


def run(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    try:
        scenario = load_scenario(args.scenario)
        occlusions = [Occlusion.parse(o) for o in args.occlusion]
        if not args.features_every >= 0:
            raise CoopError(f"--features-every: expected seconds >= 0, got {args.features_every}")
        records = simulate(scenario, args.duration, args.seed, occlusions, depth_noise=not args.no_depth_noise,
                           features_every_s=args.features_every)
    except CoopError as exc:
        print(f"coop simulate: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    write_recording(records, out)
    counts: dict[str, int] = {}
    for _, key, _ in records:
        leaf = key.rsplit("/", 1)[-1]
        counts[leaf] = counts.get(leaf, 0) + 1
    print(f"{out}: {len(scenario.cameras)} cameras, {args.duration:g} s, seed {args.seed}: "
          + ", ".join(f"{n} {leaf}" for leaf, n in sorted(counts.items()))
          + f" ({time.perf_counter() - started:.1f} s)")
    return 0
