"""render a simulated camera's RGB-D footage with MOTChallenge 3-D ground truth

`coop render-footage`: a scenario camera's frames rendered by `agent.sim.footage.write_footage` in the TUM
RGB-D layout, with its ground truth, homography and intrinsics; prints a summary (or info.json).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from agent.sim.footage import write_footage
from shared.config import DEMO_SCENARIO
from shared.scenario import load_scenario


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default=str(DEMO_SCENARIO), help="scenario YAML (default: the demo's)")
    parser.add_argument("--camera", default="cam1", help="which of its cameras (default cam1)")
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of footage (default 20)")
    parser.add_argument("--start", type=float, default=0.0, help="scenario time of the first frame, s")
    parser.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    parser.add_argument("--video", action="store_true", help="also write video.avi (FFV1 lossless, else MJPG)")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--json", action="store_true", help="print info.json instead of a summary")


def run(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    t0 = time.perf_counter()
    info = write_footage(scenario, args.camera, args.duration, args.out, start_s=args.start, seed=args.seed,
                         video=args.video, scenario_path=str(Path(args.scenario).resolve()))
    spent = time.perf_counter() - t0
    if args.json:
        print(json.dumps(info))
        return 0
    gt_lines = (args.out / "gt.txt").read_text().count("\n")
    print(f"render-footage: {info['frames']} frames of {args.camera} ({info['width']}x{info['height']}, "
          f"{info['fps']:g} fps) in {spent:.1f} s ({float(info['frames']) / spent:.1f} frames/s incl. PNG writing)")  # type: ignore[arg-type]
    print(f"  {args.out}/rgb/, depth/ (uint16 mm), rgb.txt, depth.txt  (TUM RGB-D layout)")
    print(f"  {args.out}/gt.txt  {gt_lines} MOTChallenge 3-D rows; X, Y on the scenario's world ground plane (m)")
    print(f"  {args.out}/H.txt   (u, v, 1) -> world ground (X, Y, W);  K.txt intrinsics;  background.png;  info.json")
    return 0
