"""the paper's experiments (transform, KL, pose noise, occlusion, cooperation) as a report

`coop experiments`: the paper's experiments as one command that writes a report (`ego.experiments`).

    coop experiments --out DIR [--scenario S.yaml ...] [--eth-ucy PATH] [--seed N] [--quick] [--only tracks-pose]

Writes DIR/report.md (tables, PNG figures in DIR/figures), DIR/results.json and DIR/*.csv; the worlds it
simulated (scenario YAML, placed ETH/UCY pedestrians) in DIR/worlds and their recordings in DIR/recordings.
`--only tracks-pose` runs the pose-from-pedestrians section alone (its two worlds, a few minutes).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ego.experiments.report import write_outputs, write_tracks_pose_outputs
from ego.experiments.suite import SuiteConfig, run_suite, run_tracks_pose
from ego.forecast.registry import FORECASTERS, default_model_path, make_forecaster
from shared.errors import CoopError
from shared.paths import default_data_dir


def default_forecaster() -> str:
    """The LSTM when its shipped model file exists, else the constant-velocity baseline."""
    return "lstm" if default_model_path("lstm").is_file() else "constant_velocity"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=Path, help="output folder (report.md, results.json, CSVs, figures)")
    p.add_argument("--scenario", action="append", type=Path, default=[],
                   help="scenario YAML to run instead of the built-in worlds (repeatable): its camera pairs with "
                        "the ego carry the placed ETH/UCY pedestrians for Q1-Q4, the scenario itself is a Q5 layout")
    p.add_argument("--ego", default="cam2", help="the ego camera of --scenario files (default cam2)")
    p.add_argument("--eth-ucy", type=Path, default=default_data_dir("eth_ucy"),
                   help="ETH/UCY folder (default ../shared/data/eth_ucy)")
    p.add_argument("--seed", type=int, default=1, help="seed of the pedestrian choice, placement and noise (default 1)")
    p.add_argument("--quick", action="store_true", help="the reduced run (two placements, five pedestrians, one layout)")
    p.add_argument("--forecaster", choices=list(FORECASTERS), default=None,
                   help="default: lstm if ego/models/default.pt exists, else constant_velocity")
    p.add_argument("--model", default=None, help="forecaster model file (default: the shipped one)")
    p.add_argument("--samples", type=int, default=50, help="MC-dropout samples per pedestrian (lstm; default 50)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (lstm; default 1: the calls are small, and a second thread on a busy machine "
                        "made them 70x slower in a measurement here)")
    p.add_argument("--window", choices=["kalman", "backward_difference"], default="kalman",
                   help="how the ego builds the observed window (fusion.window; default kalman)")
    p.add_argument("--window-accel-std", type=float, default=None, metavar="M_S2",
                   help="the kalman window's white acceleration (fusion.window_accel_std; default the config's)")
    p.add_argument("--window-maneuver-accel-std", type=float, default=None, metavar="M_S2",
                   help="its manoeuvre noise (fusion.window_maneuver_accel_std, 0 = off; default the config's)")
    p.add_argument("--velocity-uncertainty", choices=["on", "off"], default=None,
                   help="add the smoothed window's velocity uncertainty to the forecast covariance "
                        "(fusion.velocity_uncertainty; default the config's, on)")
    p.add_argument("--jobs", type=int, default=2, help="simulations run at the same time (default 2)")
    p.add_argument("--only", choices=["tracks-pose"], default=None,
                   help="run one section alone: tracks-pose (pose from pedestrians, no forecaster needed)")


def run(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    try:
        if args.eth_ucy is None or not Path(args.eth_ucy).is_dir():
            raise CoopError(f"--eth-ucy: ETH/UCY folder not found ({args.eth_ucy}); give the path to shared/data/eth_ucy")
        common = dict(out=Path(args.out), eth_ucy=Path(args.eth_ucy), seed=args.seed, scenarios=tuple(args.scenario),
                      ego=args.ego, jobs=args.jobs, window=args.window, window_accel_std=args.window_accel_std,
                      window_maneuver_accel_std=args.window_maneuver_accel_std,
                      velocity_uncertainty=None if args.velocity_uncertainty is None else args.velocity_uncertainty == "on")
        cfg = SuiteConfig.quick_preset(**common) if args.quick else SuiteConfig(**common)  # type: ignore[arg-type]
        cfg.out.mkdir(parents=True, exist_ok=True)
        if args.only == "tracks-pose":
            results = run_tracks_pose(cfg, log=lambda m: print(m, flush=True))
            results["config"] = {"quick": cfg.quick, "seed": cfg.seed, "eth_ucy": str(cfg.eth_ucy), "command": " ".join(sys.argv)}
            summary = write_tracks_pose_outputs(cfg.out, results)
            print(summary)
            print(f"\nwrote {cfg.out / 'report.md'} and results.json ({time.perf_counter() - started:.0f} s)")
            return 0
        kind = args.forecaster or default_forecaster()
        forecaster = make_forecaster(kind, args.model, args.samples, args.threads)
        results = run_suite(cfg, forecaster, kind, log=lambda m: print(m, flush=True))
        results["config"] = {
            "quick": cfg.quick, "seed": cfg.seed, "forecaster": kind, "model": str(args.model or default_model_path(kind)),
            "samples": args.samples, "threads": args.threads, "eth_ucy": str(cfg.eth_ucy),
            "scenarios": [str(s) for s in cfg.scenarios], "window": cfg.window,
            "window_accel_std": cfg.fusion_window.window_accel_std,
            "window_maneuver_accel_std": cfg.fusion_window.window_maneuver_accel_std,
            "velocity_uncertainty": cfg.fusion_window.velocity_uncertainty, "command": " ".join(sys.argv),
        }
        summary = write_outputs(cfg.out, results)
    except CoopError as exc:
        print(f"coop experiments: {exc}", file=sys.stderr)
        return 2
    print(summary)
    print(f"\nwrote {cfg.out / 'report.md'} and results.json ({time.perf_counter() - started:.0f} s)")
    return 0
