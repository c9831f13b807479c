"""`coop bench-detect`: frames per second of the person detectors on one core, beside a naive baseline.

The frames are made from the real ETH hotel frame: its people (where it differs from the empty scene)
are pasted onto the empty scene shifted a little further every frame, with sensor noise, then resized
to each benchmark size. The naive baseline is the data set README's pipeline: a thresholded difference
to the background, a 5x5 opening, a 9x9 closing and blob centroids through the homography.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from agent.detect_background import BackgroundDetector, BackgroundDetectorConfig
from agent.ground_mapping import HomographyMapping, apply_homography, read_homography
from shared.errors import ConfigError
from shared.paths import default_data_dir


def moving_people_frames(reference: np.ndarray, background: np.ndarray, n: int, step_px: int = 3,
                         noise: float = 2.0, seed: int = 0) -> list[np.ndarray]:
    """n (H, W, 3) uint8 frames: the reference's foreground pasted onto the background, shifted right by
    step_px more each frame (wrapping), plus Gaussian noise of `noise` grey levels."""
    diff = cv2.absdiff(cv2.GaussianBlur(reference, (5, 5), 0), cv2.GaussianBlur(background, (5, 5), 0)).max(axis=2)
    mask = cv2.dilate((diff > 40).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        shift = (i * step_px) % reference.shape[1]
        m = np.roll(mask, shift, axis=1)
        f = background.copy()
        f[m] = np.roll(reference, shift, axis=1)[m]
        noisy = f.astype(np.int16) + rng.normal(0.0, noise, f.shape).astype(np.int16)
        frames.append(np.clip(noisy, 0, 255).astype(np.uint8))
    return frames


def naive_centroids(image: np.ndarray, background_blurred: np.ndarray, h_uv: np.ndarray,
                    row_range: tuple[float, float] | None = None) -> np.ndarray:
    """The README baseline: |blur(image) - blur(bg)| > 50, open 5x5, close 9x9, blob centroids (150-4000 px
    at 720x576, centroid row within row_range if given) through the homography. Returns (M, 2) ground
    positions."""
    diff = cv2.absdiff(cv2.GaussianBlur(image, (5, 5), 0), background_blurred).max(axis=2)
    mask: np.ndarray = (diff > 50).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
    n, _, stats, cents = cv2.connectedComponentsWithStats(mask)
    area_scale = image.shape[0] * image.shape[1] / (720.0 * 576.0)
    area = stats[1:, cv2.CC_STAT_AREA]
    keep = (area >= 150 * area_scale) & (area <= 4000 * area_scale)
    if row_range is not None:
        keep &= (cents[1:, 1] >= row_range[0]) & (cents[1:, 1] <= row_range[1])
    return apply_homography(h_uv, cents[1:][keep])


def naive_mog2(subtractor: cv2.BackgroundSubtractor, image: np.ndarray, h_uv: np.ndarray) -> np.ndarray:
    """MOG2 with OpenCV's defaults, the same clean-up and blob centroids as `naive_centroids`."""
    mask: np.ndarray = (subtractor.apply(image) > 200).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
    n, _, stats, cents = cv2.connectedComponentsWithStats(mask)
    area_scale = image.shape[0] * image.shape[1] / (720.0 * 576.0)
    area = stats[1:, cv2.CC_STAT_AREA]
    keep = (area >= 150 * area_scale) & (area <= 4000 * area_scale)
    return apply_homography(h_uv, cents[1:][keep])


Detect = Callable[[np.ndarray], int]


def time_interleaved(detectors: list[tuple[str, Detect]], frames: list[np.ndarray], warmup: int, count: int,
                     block: int = 10) -> list[tuple[float, float]]:
    """Seconds per frame and mean detections per frame of each detector over `count` frames after
    `warmup` untimed ones. The detectors take turns in blocks of `block` frames, so a load change on a
    shared machine hits them all alike and their ratios stay fair."""
    for _, fn in detectors:
        for i in range(warmup):
            fn(frames[i % len(frames)])
    spent = [0.0] * len(detectors)
    found = [0] * len(detectors)
    done = 0
    while done < count:
        n = min(block, count - done)
        for k, (_, fn) in enumerate(detectors):
            t0 = time.perf_counter()
            for i in range(done, done + n):
                found[k] += fn(frames[(warmup + i) % len(frames)])
            spent[k] += time.perf_counter() - t0
        done += n
    return [(s / count, f / count) for s, f in zip(spent, found, strict=True)]


def _background_detect(det: BackgroundDetector) -> Detect:
    return lambda f: len(det.detect(f))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=default_data_dir("video"),
                        help="the video data folder with eth_hotel_frame/ (default ../shared/data/video)")
    parser.add_argument("--sizes", default="640x480,768x576", help="comma-separated WxH sizes")
    parser.add_argument("--frames", type=int, default=150, help="timed frames per detector and size")
    parser.add_argument("--warmup", type=int, default=30, help="untimed frames first (MOG2/KNN learn)")
    parser.add_argument("--sequence", type=int, default=60, help="distinct generated frames (played in a loop)")
    parser.add_argument("--onnx", type=Path, help="also time a DnnDetector on this ONNX YOLO model")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")


def _sizes(text: str) -> list[tuple[int, int]]:
    out = []
    for part in text.split(","):
        try:
            w, h = (int(x) for x in part.lower().split("x"))
        except ValueError as e:
            raise ConfigError(f"--sizes: expected WxH[,WxH...], got {part!r}") from e
        if w < 64 or h < 64:
            raise ConfigError(f"--sizes: {part!r} is too small (at least 64x64)")
        out.append((w, h))
    return out


def run(args: argparse.Namespace) -> int:
    if args.data is None or not (args.data / "eth_hotel_frame" / "reference.png").is_file():
        raise ConfigError("--data: need the folder holding eth_hotel_frame/ (reference.png, bg.png, H.txt)")
    if args.frames < 1 or args.warmup < 0 or args.sequence < 1:
        raise ConfigError("--frames and --sequence must be >= 1 and --warmup >= 0")
    cv2.setNumThreads(1)  # one core: the figure the issue asks for
    d = args.data / "eth_hotel_frame"
    ref0, bg0 = cv2.imread(str(d / "reference.png")), cv2.imread(str(d / "bg.png"))
    if ref0 is None or bg0 is None:
        raise ConfigError(f"{d}: cannot read reference.png / bg.png")
    h_uv0 = read_homography(d / "H.txt", order="rowcol")
    frames0 = moving_people_frames(ref0, bg0, args.sequence)
    results: list[dict[str, object]] = []
    for w, h in _sizes(args.sizes):
        sx, sy = bg0.shape[1] / w, bg0.shape[0] / h
        h_uv = h_uv0 @ np.diag([sx, sy, 1.0])  # pixel of the resized image -> pixel of the original
        mapping = HomographyMapping(h_uv)
        bg = cv2.resize(bg0, (w, h), interpolation=cv2.INTER_AREA)
        frames = [cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in frames0]
        roi = np.zeros((h, w), np.uint8)
        roi[int(110 / sy):int(501 / sy)] = 1
        bg_blur = cv2.GaussianBlur(bg, (5, 5), 0)
        subtractor = cv2.createBackgroundSubtractorMOG2()

        rows = (110 / sy, 500 / sy)

        def naive(f: np.ndarray, bg_blur: np.ndarray = bg_blur, h_uv: np.ndarray = h_uv,
                  rows: tuple[float, float] = rows) -> int:
            return len(naive_centroids(f, bg_blur, h_uv, rows))

        def naive_m(f: np.ndarray, sub: cv2.BackgroundSubtractor = subtractor, h_uv: np.ndarray = h_uv) -> int:
            return len(naive_mog2(sub, f, h_uv))

        detectors: list[tuple[str, Detect]] = [
            ("naive: diff>50, blob centroids", naive),
            ("naive: MOG2 default, blob centroids", naive_m),
        ]
        for method, scale in (("image", 1.0), ("image", 0.5), ("mog2", 1.0), ("mog2", 0.5), ("knn", 0.5)):
            cfg = BackgroundDetectorConfig(method=method, scale=scale, history=100)  # type: ignore[arg-type]
            det = BackgroundDetector(cfg, mapping, background=bg if method == "image" else None, roi=roi)
            detectors.append((f"{method} scale {scale:g}", _background_detect(det)))
        if args.onnx is not None:
            from agent.detect_dnn import DnnDetector, DnnDetectorConfig

            dnn = DnnDetector(DnnDetectorConfig(model_path=str(args.onnx)), mapping)

            def dnn_detect(f: np.ndarray, dnn: DnnDetector = dnn) -> int:
                return len(dnn.detect(f))

            detectors.append((f"dnn {args.onnx.name}", dnn_detect))
        timed = time_interleaved(detectors, frames, args.warmup, args.frames)
        base_fps = 1.0 / timed[0][0]
        for (name, _), (sec, found) in zip(detectors, timed, strict=True):
            results.append({"size": f"{w}x{h}", "detector": name, "ms": 1e3 * sec, "fps": 1.0 / sec,
                            "vs_naive": 1.0 / sec / base_fps, "detections_per_frame": found})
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
