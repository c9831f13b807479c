"""run the agent pipeline on a video or image folder, score it against MOT 3-D truth

`coop track-eval VIDEO --homography H.txt --gt gt.txt [--fps F] [--frames N] [--baseline] [--stages] [--json]`:
the agent pipeline (silhouette detector, or `--detector background` blobs; foot point through the homography;
Kalman tracker on the ground) on a video or image folder, scored against MOTChallenge 3-D ground truth on the
ground plane (match radius 1 m), by `agent.track_eval.evaluate_recording`; `--stages` adds a row per stage
(foreground blobs, person detections, tracked, tracked with coasting) and `--baseline` the plain pipeline
(`agent.track_eval.evaluate_plain`) on the same frames in the same run, all rows in one table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2

from agent.track_eval import (
    GROUND_COASTING_S,
    MATCH_RADIUS_M,
    TrackEvalResult,
    evaluate_plain,
    evaluate_recording,
)
from shared.errors import ConfigError
from shared.path_args import input_file


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("video", type=Path, help="a video file, an image folder, or a TUM-layout folder (rgb.txt)")
    parser.add_argument("--homography", required=True, type=Path, help="3x3 image -> ground-plane homography")
    parser.add_argument("--gt", required=True, type=Path, help="MOTChallenge 3-D ground truth (X, Y on that plane, m)")
    parser.add_argument("--fps", type=float, default=None,
                        help="frame rate, for videos without timestamps or folders not named by time")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--homography-order", choices=["uv", "rowcol"], default="uv",
                        help="pixel order the homography takes (rowcol: ETH/UCY H.txt)")
    parser.add_argument("--detector", choices=["silhouette", "background"], default=None,
                        help="silhouette (default: person boxes through the camera the homography implies) or "
                             "background (blobs; implied by --method, --background and --anchor head/centroid)")
    parser.add_argument("--anchor", choices=["foot", "head", "centroid"], default="foot",
                        help="blob point mapped by the homography (head: for ETH/UCY annotations)")
    parser.add_argument("--method", choices=["mog2", "knn", "image"], default=None,
                        help="background detector's model (default mog2; image when --background is given)")
    parser.add_argument("--background", type=Path, default=None, help="image of the empty scene (method image)")
    parser.add_argument("--roi", type=Path, default=None, help="mask image: non-zero where people can be")
    parser.add_argument("--area-limit", choices=["auto", "on", "off"], default="auto",
                        help="blob ground-area limit (auto: off when the camera sees the horizon)")
    parser.add_argument("--threshold", type=float, default=50.0,
                        help="method image: grey-level difference that is foreground (default 50)")
    parser.add_argument("--low-threshold", type=float, default=40.0,
                        help="method image: hysteresis low threshold (default 40)")
    parser.add_argument("--scale", type=float, default=None,
                        help="compute masks at this image scale (default: silhouette 0.5, background 1)")
    parser.add_argument("--foot-to-centre", type=float, default=None,
                        help="move foot points this far (m) away from the camera, to the body's centre (default 0)")
    parser.add_argument("--radius", type=float, default=MATCH_RADIUS_M, help="match radius on the ground, m")
    parser.add_argument("--coasting", action="store_true",
                        help="also score every track coasting on prediction (default: tracks updated by the frame)")
    parser.add_argument("--stages", action="store_true",
                        help="also score each stage: foreground blobs, person detections, tracked, with coasting")
    parser.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1: one core)")
    parser.add_argument("--frames", type=int, default=None, metavar="N",
                        help="process only the first N frames (scored against the ground truth of those frames)")
    parser.add_argument("--start", type=int, default=0, metavar="N",
                        help="skip the first N frames: start cold with people in view (truth renumbered)")
    parser.add_argument("--baseline", action="store_true",
                        help="also run the plain pipeline (MOG2 blobs, bottom-centre, nearest-blob ids) on the "
                             "same frames and print both rows")


def run(args: argparse.Namespace) -> int:
    if args.threads < 1:
        raise ConfigError(f"--threads: expected >= 1, got {args.threads}")
    if not (args.radius > 0):
        raise ConfigError(f"--radius: expected > 0 metres, got {args.radius}")
    if args.fps is not None and not (args.fps > 0):
        raise ConfigError(f"--fps: expected > 0, got {args.fps}")
    if args.frames is not None and args.frames < 1:
        raise ConfigError(f"--frames: expected >= 1, got {args.frames}")
    if args.scale is not None and not (0.05 <= args.scale <= 1):
        raise ConfigError(f"--scale: expected an image scale in [0.05, 1], got {args.scale}")
    if args.foot_to_centre is not None and not (0 <= args.foot_to_centre <= 2):
        raise ConfigError(f"--foot-to-centre: expected 0 to 2 m, got {args.foot_to_centre}")
    for option, level in (("--threshold", args.threshold), ("--low-threshold", args.low_threshold)):
        if not (0 <= level <= 255):
            raise ConfigError(f"{option}: expected a grey level 0 to 255, got {level}")
    if not args.video.exists():
        raise ConfigError(f"VIDEO {args.video}: no such file or folder")
    input_file(args.homography, "--homography")
    input_file(args.gt, "--gt")
    for option, path in (("--background", args.background), ("--roi", args.roi)):
        if path is not None:
            input_file(path, option)
    cv2.setNumThreads(args.threads)
    evaluated = evaluate_recording(
        args.video, args.homography, args.gt, fps=args.fps, homography_order=args.homography_order,
        anchor=args.anchor, detector=args.detector, method=args.method, background=args.background, roi=args.roi,
        area_limit=args.area_limit, threshold=args.threshold, low_threshold=args.low_threshold, scale=args.scale,
        foot_to_centre_m=args.foot_to_centre, radius_m=args.radius, include_coasting=args.coasting,
        max_frames=args.frames, stages=args.stages, start=args.start)
    # (name, result) of every pipeline scored in this run, the product first, then its stages, the baseline
    rows: list[tuple[str, TrackEvalResult]] = [("product", evaluated)]
    for stage, scores in evaluated.stages.items():
        rows.append((stage, TrackEvalResult(evaluated.method, evaluated.frames, {**scores, "fps": None})))
    if args.baseline:
        rows.append(("baseline", evaluate_plain(args.video, args.homography, args.gt, fps=args.fps,
                                                homography_order=args.homography_order, radius_m=args.radius,
                                                max_frames=args.frames, start=args.start)))
    result = evaluated.scores
    if args.json:
        print(json.dumps(result if len(rows) == 1 else {name: r.scores for name, r in rows}))
        return 0
    if len(rows) > 1:
        _print_table(args, rows)
        return 0
    print(f"track-eval: {evaluated.frames} frames of {args.video}, {evaluated.method} background, {args.anchor} point through "
          f"{args.homography.name}, match radius {args.radius:g} m on the ground plane")

    def fmt(v: object, unit: str = "") -> str:
        return "n/a" if v is None else f"{v:.3f}{unit}"  # type: ignore[str-format]

    print(f"  MOTA {fmt(result['mota'])}  IDF1 {fmt(result['idf1'])}  precision {fmt(result['precision'])}  "
          f"recall {fmt(result['recall'])}")
    print(f"  ground error of matches: median {fmt(result['ground_err_median_m'], ' m')}, "
          f"p90 {fmt(result['ground_err_p90_m'], ' m')}  ({result['matches']} matches)")
    print(f"  {result['gt_objects']} ground-truth objects, {result['misses']} missed, {result['false_positives']} "
          f"false positives, {result['id_switches']} identity switches")
    print(f"  {fmt(result['fps'])} frames per second (reading, detection and tracking; {args.threads} OpenCV thread)")
    return 0


def _print_table(args: argparse.Namespace, rows: list[tuple[str, TrackEvalResult]]) -> None:
    """One line per pipeline: MOTA, IDF1, precision, recall, ground error median / p90, fps."""
    print(f"track-eval: {rows[0][1].frames} frames of {args.video}, match radius {args.radius:g} m on the ground "
          f"plane, {args.threads} OpenCV thread")
    labels = {"product": f"product ({rows[0][1].method}, {args.anchor} point, Kalman tracker)",
              "blobs": "  stage 1: foreground blobs, bottom-centre",
              "detections": "  stage 2: person detections",
              "tracked": "  stage 3: tracks updated by the frame",
              "coasting": f"  stage 4: and tracks coasting <= {'inf' if args.coasting else f'{GROUND_COASTING_S:g}'} s",
              "baseline": "baseline (plain: MOG2 blobs, bottom-centre, nearest-blob ids)"}
    names = [labels.get(name, name) for name, _ in rows]
    width = max(len("pipeline"), *(len(n) for n in names))

    def num(v: object, digits: int = 3) -> str:
        return "n/a" if v is None else f"{v:.{digits}f}"  # type: ignore[str-format]

    print(f"  {'pipeline':<{width}}  {'MOTA':>6}  {'IDF1':>6}  {'prec':>6}  {'recall':>6}  "
          f"{'ground err med / p90 m':>22}  {'fps':>5}")
    for name, (_, r) in zip(names, rows, strict=True):
        s = r.scores
        err = f"{num(s['ground_err_median_m'])} / {num(s['ground_err_p90_m'])}"
        print(f"  {name:<{width}}  {num(s['mota']):>6}  {num(s['idf1']):>6}  {num(s['precision']):>6}  "
              f"{num(s['recall']):>6}  {err:>22}  {num(s['fps'], 1):>5}")
