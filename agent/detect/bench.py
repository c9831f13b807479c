"""The detector benchmark behind `coop bench-detect`: frames per second of the person detectors on one core,
beside the naive baseline (`agent.detect.naive`).

The frames are made from the real ETH hotel frame: its people (where it differs from the empty scene)
are pasted onto the empty scene shifted a little further every frame, with sensor noise, then resized
to each benchmark size.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from agent.detect.background import BackgroundDetector, BackgroundDetectorConfig
from agent.detect.naive import naive_centroids, naive_mog2
from agent.ground_mapping import HomographyMapping, read_homography
from shared.errors import ConfigError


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


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """"WxH[,WxH...]" -> [(width, height)]; ConfigError (naming --sizes) if malformed or under 64x64."""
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


def bench_detectors(data: Path, sizes: str, count: int, warmup: int, sequence: int,
                    onnx: Path | None = None) -> list[dict[str, object]]:
    """Time every detector on `count` frames (after `warmup`) of `sequence` distinct generated frames at each
    size of `sizes` ("WxH[,WxH...]"), one OpenCV thread. data: the folder holding eth_hotel_frame/ (reference.png,
    bg.png, H.txt). onnx: also time a DnnDetector on this model. Returns one row per size and detector:
    size, detector, ms, fps, vs_naive (fps relative to the first naive baseline), detections_per_frame.
    Raises ConfigError for missing data or bad counts."""
    if not (data / "eth_hotel_frame" / "reference.png").is_file():
        raise ConfigError("--data: need the folder holding eth_hotel_frame/ (reference.png, bg.png, H.txt)")
    if count < 1 or warmup < 0 or sequence < 1:
        raise ConfigError("--frames and --sequence must be >= 1 and --warmup >= 0")
    cv2.setNumThreads(1)  # one core: the figure the issue asks for
    d = data / "eth_hotel_frame"
    ref0, bg0 = cv2.imread(str(d / "reference.png")), cv2.imread(str(d / "bg.png"))
    if ref0 is None or bg0 is None:
        raise ConfigError(f"{d}: cannot read reference.png / bg.png")
    h_uv0 = read_homography(d / "H.txt", order="rowcol")
    frames0 = moving_people_frames(ref0, bg0, sequence)
    results: list[dict[str, object]] = []
    for w, h in parse_sizes(sizes):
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
        if onnx is not None:
            from agent.detect.dnn import DnnDetector, DnnDetectorConfig

            dnn = DnnDetector(DnnDetectorConfig(model_path=str(onnx)), mapping)

            def dnn_detect(f: np.ndarray, dnn: DnnDetector = dnn) -> int:
                return len(dnn.detect(f))

            detectors.append((f"dnn {onnx.name}", dnn_detect))
        timed = time_interleaved(detectors, frames, warmup, count)
        base_fps = 1.0 / timed[0][0]
        for (name, _), (sec, found) in zip(detectors, timed, strict=True):
            results.append({"size": f"{w}x{h}", "detector": name, "ms": 1e3 * sec, "fps": 1.0 / sec,
                            "vs_naive": 1.0 / sec / base_fps, "detections_per_frame": found})
    return results
