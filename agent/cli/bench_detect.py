"""frames per second of the person detectors on one core, beside a naive baseline

`coop bench-detect`: the detectors of `agent.detect` and the naive baseline (`agent.detect.naive`) timed
on frames made from the real ETH hotel frame (`agent.detect.bench`), one OpenCV thread.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from agent.detect.bench import bench_detectors
from shared.errors import ConfigError
from shared.paths import default_data_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=default_data_dir("video"),
                        help="the video data folder with eth_hotel_frame/ (default ../shared/data/video)")
    parser.add_argument("--sizes", default="640x480,768x576", help="comma-separated WxH sizes")
    parser.add_argument("--frames", type=int, default=150, help="timed frames per detector and size")
    parser.add_argument("--warmup", type=int, default=30, help="untimed frames first (MOG2/KNN learn)")
    parser.add_argument("--sequence", type=int, default=60, help="distinct generated frames (played in a loop)")
    parser.add_argument("--onnx", type=Path, help="also time a DnnDetector on this ONNX YOLO model")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")


def run(args: argparse.Namespace) -> int:
    if args.data is None:
        raise ConfigError("--data: need the folder holding eth_hotel_frame/ (reference.png, bg.png, H.txt)")
    results = bench_detectors(args.data, args.sizes, args.frames, args.warmup, args.sequence, args.onnx)
    if args.json:
        print(json.dumps({"threads": 1, "frames": args.frames, "results": results}))
        return 0
    print(f"bench-detect: one core (cv2.setNumThreads(1)), {args.frames} timed frames after {args.warmup} "
          "warm-up, moving people from the real ETH hotel frame; detectors interleaved in blocks of 10")
    print("x naive: frames per second relative to the static-background naive baseline of the same size")
    print(f"{'size':>8}  {'detector':<36} {'ms/frame':>9} {'fps':>8} {'x naive':>8} {'det/frame':>10}")
    for r in results:
        print(f"{r['size']:>8}  {r['detector']:<36} {r['ms']:9.2f} {r['fps']:8.1f} {r['vs_naive']:8.2f} "
              f"{r['detections_per_frame']:10.1f}")
    return 0
