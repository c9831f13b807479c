"""relative pose of two cameras from two images (+ depth): R, t, rpy, quality

`coop pose A.png B.png --intrinsics fx,fy,cx,cy [--depth-a ...]`: features of both images
(`shared.features.extract_features`), then `ego.pose.estimate.estimate_pose`. Exit status 0 when the pose is
accepted, 1 when refused, 2 for bad input (message on stderr).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ego.pose.base import MATCHERS, PoseConfig, PoseResult, body_rpy_deg
from ego.pose.datasets import DEFAULT_N_FEATURES, PairSpec, pair_features, parse_intrinsics
from ego.pose.estimate import DEFAULT_METHOD, METHODS, estimate_pose
from shared.errors import ConfigError, CoopError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("image_a", type=Path, help="image of camera A (the reference; t maps A to B)")
    p.add_argument("image_b", type=Path, help="image of camera B")
    p.add_argument(
        "--intrinsics", required=True, help="camera A (and B unless --intrinsics-b): fx,fy,cx,cy or a file"
    )
    p.add_argument("--intrinsics-b", help="camera B's intrinsics when they differ: fx,fy,cx,cy or a file")
    p.add_argument(
        "--dist",
        help="distortion k1,k2,p1,p2[,k3] of camera A (and of B when B shares --intrinsics), overriding the file",
    )
    p.add_argument("--dist-b", help="distortion of camera B")
    p.add_argument("--depth-a", type=Path, help="depth PNG registered to image A")
    p.add_argument("--depth-b", type=Path, help="depth PNG registered to image B")
    p.add_argument(
        "--depth-scale",
        type=float,
        help="depth units per metre (5000 for TUM PNGs, 1000 for millimetres); default: the intrinsics file's",
    )
    p.add_argument(
        "--method", choices=METHODS, default=DEFAULT_METHOD, help="estimator (default %(default)s)"
    )
    add_estimator_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def add_estimator_arguments(p: argparse.ArgumentParser) -> None:
    """--matcher and --n-features, shared by `coop pose`, `coop pose-eval` and `coop bench-pose`."""
    p.add_argument(
        "--matcher", choices=MATCHERS, default=PoseConfig().matcher,
        help="flann (LSH) or bf (brute-force Hamming); default %(default)s (the paper method always uses bf)",
    )
    p.add_argument(
        "--n-features",
        type=int,
        default=DEFAULT_N_FEATURES,
        help="ORB features per image (default %(default)s)",
    )


def exit_2_on_bad_input(body: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """`body(args)`, or 2 with the error on stderr when the input is bad (a CoopError): the exit status of
    the pose commands."""
    try:
        return body(args)
    except CoopError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def fmt(x: float | None, scale: float = 1.0, digits: int = 2) -> str:
    """A table cell: `x * scale` with `digits` decimals, "-" where there is no finite value."""
    return "-" if x is None or not math.isfinite(x) else f"{x * scale:.{digits}f}"


def run(args: argparse.Namespace) -> int:
    """Exit status: 0 pose accepted, 1 pose refused, 2 bad input (message on stderr)."""
    return exit_2_on_bad_input(_run, args)


def _run(args: argparse.Namespace) -> int:
    cam_a = parse_intrinsics(args.intrinsics, args.dist)
    cam_b = parse_intrinsics(args.intrinsics_b, args.dist_b) if args.intrinsics_b else (
        parse_intrinsics(args.intrinsics, args.dist_b) if args.dist_b else cam_a
    )  # fmt: skip
    spec = PairSpec("cli", args.image_a, args.image_b, args.depth_a, args.depth_b, cam_a, cam_b, np.eye(4))
    if args.depth_scale is not None and not (math.isfinite(args.depth_scale) and args.depth_scale > 0):
        raise ConfigError(f"--depth-scale must be > 0 depth units per metre, got {args.depth_scale}")
    for depth, cam, opt in ((args.depth_a, cam_a, "--depth-a"), (args.depth_b, cam_b, "--depth-b")):
        if depth is not None and args.depth_scale is None and cam.depth_scale is None:
            raise ConfigError(f"{opt} given but no --depth-scale (depth units per metre: 5000 TUM, 1000 mm)")
    if args.n_features < 10 or args.n_features > 10_000:
        raise ConfigError(f"--n-features must be in 10..10000, got {args.n_features}")
    fa, fb, ta, tb = pair_features(spec, args.n_features, args.depth_scale)
    result = estimate_pose(fa, fb, args.method, PoseConfig(matcher=args.matcher))
    total = ta + tb + result.time_ms
    if args.json:
        d = result.to_dict()
        d.update(method=result.method, requested_method=args.method, time_ms=round(total, 3))
        d["extract_ms"] = [round(ta, 3), round(tb, 3)]
        d["estimate_ms"] = round(result.time_ms, 3)
        print(json.dumps(d))
    else:
        print(_format_result(result, args.method, ta, tb))
    return 0 if result.ok else 1


def _format_result(r: PoseResult, requested: str, ta: float, tb: float) -> str:
    chosen = r.method if r.method == requested else f"{r.method} (chosen by {requested})"
    lines = [
        f"method        {chosen}",
        f"status        {r.status}" + (f": {r.reason}: {r.detail}" if r.reason else ""),
    ]
    if r.R is not None and r.t is not None and r.rpy_deg is not None:
        np.set_printoptions(precision=6, suppress=True)
        lines += [f"R             {row}" if i == 0 else f"              {row}" for i, row in enumerate(r.R)]
        unit = "m" if r.scale_known else "(unit direction, scale unknown)"
        lines.append(f"t             {r.t} {unit}")
        roll, pitch, yaw = r.rpy_deg
        lines.append(
            f"rpy_deg       roll {roll:.3f}  pitch {pitch:.3f}  yaw {yaw:.3f}  (R = Rz Ry Rx, camera axes, as in the config)"
        )
        roll, pitch, yaw = body_rpy_deg(r.R)
        lines.append(
            f"body rpy      roll {roll:.3f}  pitch {pitch:.3f}  yaw {yaw:.3f}  (B relative to A: x forward, y left, z up)"
        )
    lines.append(f"features      {r.features_a} / {r.features_b}   matches {r.matches}   inliers {r.inliers}")
    if math.isfinite(r.residual_px):
        lines.append(f"residual      {r.residual_px:.3f} px RMS   parallax {r.parallax_deg:.2f} deg")
    if math.isfinite(r.rotation_sigma_deg):
        trans = f"{100 * r.translation_sigma_m:.2f} cm" if math.isfinite(r.translation_sigma_m) else "n/a"
        lines.append(
            f"uncertainty   rotation {r.rotation_sigma_deg:.3f} deg   translation {trans}   direction {r.translation_dir_sigma_deg:.2f} deg (1 sigma)"
        )
    stages = "  ".join(f"{k} {v:.1f}" for k, v in r.stage_ms.items())
    lines.append(
        f"time          {ta + tb + r.time_ms:.1f} ms = extract {ta:.1f} + {tb:.1f} + estimate {r.time_ms:.1f} ({stages})"
    )
    return "\n".join(lines)
