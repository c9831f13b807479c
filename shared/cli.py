"""`coop`: the offline tools as subcommands.

Each subcommand lives beside the code it exercises and exposes `add_arguments(parser)` and
`run(args) -> int`. The table maps a name to that module; modules are imported only when their
subcommand runs, so `coop --help` stays fast and the sides stay independent.
"""

from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    # name: (module, one-line help)
    "demo": ("shared.demo_cli", "run two simulated agents and the ego on loopback with a live view"),
    "replay": ("shared.replay_cli", "republish the agents' traffic of an MCAP recording"),
    "fit-cv": ("ego.forecast.fit_cv_cli", "fit the constant-velocity baseline's per-step covariance on ETH/UCY"),
    "train": ("ego.forecast.train_cli", "train the MC-dropout LSTM forecaster on ETH/UCY, export TorchScript"),
    "eval": ("ego.forecast.eval_cli", "per-scene ADE/FDE, NLL and coverage of every fold's forecaster vs CV"),
    "pose": ("ego.pose_cli", "relative pose of two cameras from two images (+ depth): R, t, rpy, quality"),
    "pose-eval": ("ego.pose_cli", "every method on every pair of a pairs.txt folder against ground truth"),
    "bench-pose": ("ego.pose_cli", "per-stage times of the default pose method beside the paper's pipeline"),
    "bench-detect": ("agent.bench_detect_cli", "frames per second of the person detectors on one core, beside a naive baseline"),
    "render-footage": ("agent.footage_cli", "render a simulated camera's RGB-D footage with MOTChallenge 3-D ground truth"),
    "track-eval": ("agent.track_eval_cli", "run the agent pipeline on a video or image folder, score it against MOT 3-D truth"),
    "bench-forecast": ("ego.forecast.bench_cli", "time per tick of the MC-dropout forecaster vs the naive reading"),
    "inspect": ("shared.inspect_cli", "print topics, counts, time span and gaps of an MCAP recording"),
    "bench-ego": ("ego.bench_ego_cli", "measure how many TrackBatches per second a coop-ego process handles"),
    "bench-load": ("ego.bench_load_cli", "a site's traffic (50 agents x 20 tracks) into one real coop-ego: latency, CPU, degradation, largest real-time site"),
    "bench-wire": ("shared.bench_wire_cli", "time decode + validate of a 20-track TrackBatch and encode of a 20-forecast ForecastBatch beside plain JSON"),
    "fuzz": ("shared.fuzz_cli", "fuzz every decoder (messages, features, configs) with mutated inputs: cases/s, rejections by reason"),
    "simulate": ("agent.simulate_cli", "simulate every camera of a scenario offline and write tracks, features and truth to MCAP"),
    "experiments": ("ego.experiments_cli", "the paper's experiments (transform, KL, pose noise, occlusion, cooperation) as a report"),
    "router": ("shared.router_cli", "a Zenoh router (router mode, JSON5 config, systemd notify) for sites without zenohd"),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="coop", description=__doc__.splitlines()[0] if __doc__ else None)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    modules = {}
    argv = sys.argv[1:] if argv is None else argv
    wanted = next((a for a in argv if not a.startswith("-")), None)
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == wanted:  # only the chosen subcommand pays for its imports
            module = importlib.import_module(module_name)
            module.add_arguments(p)
            modules[name] = module
    args = parser.parse_args(argv)
    return int(modules[args.command].run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
