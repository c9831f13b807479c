"""`coop track-eval VIDEO --homography H.txt --gt gt.txt [--fps F] [--json]`: the agent pipeline (background
detector, foot point through the homography, Kalman tracker) on a video or image folder, scored against
MOTChallenge 3-D ground truth on the ground plane (match radius 1 m)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Literal

import cv2

from agent.ground_mapping import HomographyMapping, ground_plane_from_tilt, read_homography
from agent.source_factory import area_limited, build_image_detector
from agent.sources import Frame, ImageFolderSource, TumRgbdSource, VideoSource
from agent.track_eval import MATCH_RADIUS_M, read_mot_gt, score_tracks, track_frames
from shared.config import DetectorSettings, SourceConfig, TrackerConfig
from shared.errors import ConfigError

KEYS = ("mota", "idf1", "precision", "recall", "ground_err_median_m", "ground_err_p90_m", "fps")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("video", type=Path, help="a video file, an image folder, or a TUM-layout folder (rgb.txt)")
    parser.add_argument("--homography", required=True, type=Path, help="3x3 image -> ground-plane homography")
    parser.add_argument("--gt", required=True, type=Path, help="MOTChallenge 3-D ground truth (X, Y on that plane, m)")
    parser.add_argument("--fps", type=float, default=None,
                        help="frame rate, for videos without timestamps or folders not named by time")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--homography-order", choices=["uv", "rowcol"], default="uv",
                        help="pixel order the homography takes (rowcol: ETH/UCY H.txt)")
    parser.add_argument("--anchor", choices=["foot", "head", "centroid"], default="foot",
                        help="blob point mapped by the homography (head: for ETH/UCY annotations)")
    parser.add_argument("--method", choices=["mog2", "knn", "image"], default=None,
                        help="background model (default mog2; image when --background is given)")
    parser.add_argument("--background", type=Path, default=None, help="image of the empty scene (method image)")
    parser.add_argument("--roi", type=Path, default=None, help="mask image: non-zero where people can be")
    parser.add_argument("--area-limit", choices=["auto", "on", "off"], default="auto",
                        help="blob ground-area limit (auto: off when the camera sees the horizon)")
    parser.add_argument("--threshold", type=float, default=50.0,
                        help="method image: grey-level difference that is foreground (default 50)")
    parser.add_argument("--low-threshold", type=float, default=40.0,
                        help="method image: hysteresis low threshold (default 40)")
    parser.add_argument("--scale", type=float, default=1.0, help="compute masks at this image scale")
    parser.add_argument("--foot-to-centre", type=float, default=None,
                        help="move foot points this far (m) away from the camera, to the body's centre (default 0)")
    parser.add_argument("--radius", type=float, default=MATCH_RADIUS_M, help="match radius on the ground, m")
    parser.add_argument("--coasting", action="store_true", help="also score tracks coasting on prediction")
    parser.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1: one core)")


def open_frames(path: Path, fps: float | None) -> Callable[[], Iterator[Frame]]:
    """Frames of a video file, an image folder, or a TUM-layout folder (colour only)."""
    if path.is_dir():
        if (path / "rgb.txt").is_file():
            tum = TumRgbdSource(path)
            return lambda: (Frame(f.t, f.image) for f in _colour_only(tum))
        folder = ImageFolderSource(path, fps=fps)
        return lambda: iter(folder)
    if not path.is_file():
        raise ConfigError(f"VIDEO {path}: no such file or folder")
    return lambda: iter(VideoSource(str(path), timestamps="fps" if fps else "auto", fps=fps))


def _colour_only(tum: TumRgbdSource) -> Iterator[Frame]:
    # colour is all a homography pipeline uses: skip reading the depth PNGs
    for t, rgb_path, _ in tum.entries:
        image = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
        if image is None:
            raise ConfigError(f"{rgb_path}: not a readable image")
        yield Frame(t, image)


def run(args: argparse.Namespace) -> int:
    if args.threads < 1:
        raise ConfigError(f"--threads: expected >= 1, got {args.threads}")
    if not (args.radius > 0):
        raise ConfigError(f"--radius: expected > 0 metres, got {args.radius}")
    if args.fps is not None and not (args.fps > 0):
        raise ConfigError(f"--fps: expected > 0, got {args.fps}")
    cv2.setNumThreads(args.threads)
    gt = read_mot_gt(args.gt)
    h = read_homography(args.homography, args.homography_order)
    method: Literal["mog2", "knn", "image"] = args.method or ("image" if args.background else "mog2")
    if method == "image" and args.background is None:
        raise ConfigError("--method image: needs --background (the empty scene's image)")
    try:
        settings = DetectorSettings(kind="background", method=method,
                                    background=str(args.background) if args.background else None,
                                    roi=str(args.roi) if args.roi else None, scale=args.scale,
                                    threshold=args.threshold, low_threshold=args.low_threshold)
        src = SourceConfig(kind="images", path=str(args.video), homography=str(args.homography),
                           homography_order=args.homography_order, anchor=args.anchor, frame="ground",
                           detector=settings, foot_to_centre_m=args.foot_to_centre)
    except ValueError as e:
        raise ConfigError(f"track-eval: {e}") from None
    frames = open_frames(args.video, args.fps)
    mapping = area_limited(HomographyMapping(h), args.area_limit, next(frames(), None))
    detector = build_image_detector(src, k=None, dist=None, plane=ground_plane_from_tilt(1.0), mapping=mapping)
    tracks, seconds = track_frames(frames(), detector, TrackerConfig(), include_coasting=args.coasting)
    if not tracks:
        raise ConfigError(f"VIDEO {args.video}: no frames")
    scores = score_tracks(gt, tracks, args.radius)
    out = {**scores.summary(), "fps": len(tracks) / seconds if seconds > 0 else None}
    result = {k: out[k] for k in KEYS} | {k: v for k, v in out.items() if k not in KEYS}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"track-eval: {len(tracks)} frames of {args.video}, {method} background, {args.anchor} point through "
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
