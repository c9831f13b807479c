"""per-stage times of the default pose method beside the paper's pipeline

`coop bench-pose [--pair CAMERA RGB_A RGB_B DEPTH_A DEPTH_B | --simulated SEED] [--threads N]`:
`ego.bench.pose.bench_pose` on one pair (default: a TUM fr1/xyz RGB-D pair of ../shared/data/multiview), or
`bench_simulated` on a depth-less simulated pair (the path through the rival-minimum search), medians printed
per stage, on one OpenCV thread unless --threads says otherwise.
"""

from __future__ import annotations

import argparse
import os
import statistics
from pathlib import Path

import cv2

from ego.bench.pose import bench_pose, bench_simulated, default_bench_pair
from ego.cli.pose import add_estimator_arguments, exit_2_on_bad_input, fmt
from ego.pose.base import PoseConfig
from ego.pose.datasets import read_image
from ego.pose.estimate import DEFAULT_METHOD, METHODS
from shared.errors import ConfigError
from shared.paths import default_data_dir

# ORB on 2000 features takes about this long (ms) on an idle machine of the class this was developed on;
# absolute times move several-fold with the load of a shared machine, so it is printed for orientation only.
IDLE_ORB_2000_MS = 9.0
# issue 11's speed goals on one core: features -> pose, and the whole pair with two extractions (ms)
GOAL_ESTIMATE_MS = 10.0
GOAL_PAIR_MS = 30.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--pair", nargs=5, metavar=("CAMERA", "RGB_A", "RGB_B", "DEPTH_A", "DEPTH_B"),
        help="camera file, two images and two depth PNGs ('-' for none); default: the TUM fr1/xyz RGB-D pair "
        "175304/275326 of ../shared/data/multiview",
    )  # fmt: skip
    p.add_argument(
        "--simulated", type=int, metavar="SEED",
        help="instead of images, the depth-less simulated pair of this seed (as pose-eval --simulated draws it), "
        "whose estimate goes through the search for a rival minimum (no image pair here does)",
    )  # fmt: skip
    p.add_argument(
        "--repeat", type=int, default=30, help="timed runs per method (median reported, default %(default)s)"
    )
    p.add_argument(
        "--threads", type=int, default=1,
        help="OpenCV threads (default %(default)s: the one-core figure; 0 = OpenCV's default)",
    )  # fmt: skip
    p.add_argument(
        "--method",
        choices=[m for m in METHODS if m != "paper"],
        default=DEFAULT_METHOD,
        help="the method set beside the paper's",
    )
    p.add_argument(
        "--floor", action="store_true",
        help="also time OpenCV alone in the same runs: ORB on one image, and the kNN of all descriptors by "
        "FLANN-LSH and by brute force, with nothing else (the least an estimate and a pair can take)",
    )  # fmt: skip
    add_estimator_arguments(p)


def run(args: argparse.Namespace) -> int:
    """Exit status: 0 done, 2 bad input (message on stderr)."""
    return exit_2_on_bad_input(_run, args)


def _run(args: argparse.Namespace) -> int:
    if args.threads < 0:
        raise ConfigError(f"--threads must be >= 0, got {args.threads}")
    if args.simulated is not None and args.pair:
        raise ConfigError("give --pair or --simulated, not both")
    if args.simulated is not None and args.floor:
        raise ConfigError("--floor times OpenCV on images: give --pair (or nothing), not --simulated")
    cv2.setNumThreads(args.threads if args.threads > 0 else -1)
    methods = [args.method, "paper"]
    cfg = PoseConfig(matcher=args.matcher)
    med = statistics.median
    if args.simulated is not None:
        root = default_data_dir("multiview")
        ref = default_bench_pair()[1] if root is not None else None
        b = bench_simulated(args.simulated, methods, cfg, args.repeat, read_image(Path(ref)) if ref else None)
        print(f"bench-pose: simulated depth-less pair, seed {args.simulated} (300 correspondences, 20 % wrong), "
              f"{args.repeat} runs, median ms (cv2 threads {cv2.getNumThreads()}, load {os.getloadavg()[0]:.2f})")  # fmt: skip
    else:
        pair = args.pair or default_bench_pair()
        b = bench_pose(pair, methods, cfg, args.n_features, args.repeat, args.floor)
        (w, h), n, rgb_a, rgb_b = b.size, args.n_features, pair[1], pair[2]
        print(f"bench-pose: {w}x{h} pair {Path(rgb_a).name} -> {Path(rgb_b).name}, ORB {n} features, {args.repeat} runs, "
              f"median ms (cv2 threads {cv2.getNumThreads()}, load {os.getloadavg()[0]:.2f})")  # fmt: skip
    stage_ms, totals, last = b.stage_ms, b.totals, b.last
    chosen = last[args.method].method
    label = chosen if chosen == args.method else f"{args.method}:{chosen}"
    print(f"{'stage':16s} {label:>14s} {'paper':>10s}")
    ex = med(b.extract_ms) if b.extract_ms else 0.0
    if b.extract_ms:
        print(
            f"{'extract (1 img)':16s} {ex:14.2f} {ex:10.2f}   ORB + depth sampling, once per image (on the agent)"
        )
    stages = list(dict.fromkeys([*stage_ms[args.method], *stage_ms["paper"]]))
    for s in stages:
        a = stage_ms[args.method].get(s)
        p = stage_ms["paper"].get(s)
        print(f"{s:16s} {fmt(med(a) if a else None):>14s} {fmt(med(p) if p else None):>10s}")
    ta, tp = med(totals[args.method]), med(totals["paper"])
    print(f"{'estimate':16s} {ta:14.2f} {tp:10.2f}   features -> pose; ratio {label}/paper = {ta / tp:.2f}")
    if b.extract_ms:
        print(
            f"{'pair total':16s} {ta + 2 * ex:14.2f} {tp + 2 * ex:10.2f}   2 extractions + estimate; ratio = {(ta + 2 * ex) / (tp + 2 * ex):.2f}"
        )
    if b.orb_reference_ms:
        orb_ref = med(b.orb_reference_ms)
        print(
            f"orientation: ORB 2000 features {orb_ref:.2f} ms in this run (about {IDLE_ORB_2000_MS:.0f} ms measured once on an idle 2-core machine of this class)"
        )
    ps = stage_ms["paper"]
    if all(k in ps for k in ("match", "undistort", "essential")):
        to_e = med([sum(v) for v in zip(ps["match"], ps["undistort"], ps["essential"], strict=True)])
        print(f"paper: matching to essential matrix {to_e:.2f} ms (the paper reports 87 ms on its machine)")
    if b.floor is not None:
        f, r = b.floor, last["paper"]
        print(f"floor (OpenCV alone, same runs): ORB {args.n_features} on one image {med(f.orb_ms):.2f} ms; kNN "
              f"(k = 2) of {r.features_a} x {r.features_b} descriptors: FLANN-LSH {med(f.flann_ms):.2f} ms "
              f"(index built), brute force {med(f.bf_ms):.2f} ms")  # fmt: skip
        print(f"floor of the estimate (fastest matcher alone) {f.estimate_ms():.2f} ms, goal {GOAL_ESTIMATE_MS:g} ms; "
              f"of the pair (2 ORB + fastest matcher) {f.pair_ms():.2f} ms, goal {GOAL_PAIR_MS:g} ms")  # fmt: skip
    for m in methods:
        r = last[m]
        print(f"  {m:10s} {r.method:9s} {r.status:8s} matches {r.matches} inliers {r.inliers} {r.reason}")
    return 0
