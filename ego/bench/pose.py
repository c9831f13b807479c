"""Per-stage times of a pose method beside the paper's pipeline on one image pair (`coop bench-pose`)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ego.pose.base import PoseConfig, PoseResult, lsh_matcher
from ego.pose.datasets import parse_intrinsics, read_depth, read_image
from ego.pose.estimate import estimate_pose
from ego.pose.simulated import simulated_pair
from shared.errors import ConfigError
from shared.features import extract_features, orb_detector
from shared.paths import default_data_dir
from shared.wire import Features


@dataclass
class PoseBench:
    """`repeat` interleaved runs on one pair, times in ms: ORB extraction of one image (`extract_ms`), each
    method's stages (`stage_ms[method][stage]`) and total from features to pose (`totals[method]`), the last
    result of each method, and ORB on 2000 features of image A (`orb_reference_ms`, for orientation).
    `size`: (width, height) of image A."""

    size: tuple[int, int]
    extract_ms: list[float]
    stage_ms: dict[str, dict[str, list[float]]]
    totals: dict[str, list[float]]
    last: dict[str, PoseResult]
    orb_reference_ms: list[float]
    floor: PoseFloor | None = None


@dataclass
class PoseFloor:
    """What OpenCV alone takes for the pair's two costliest steps, ms per run, timed in the same runs as the
    pipeline: ORB (`orb_detector`, the agents' settings) on the grey image A with nothing else (no depth, no
    conversion to the wire message), and the k = 2 nearest neighbours of A's descriptors among B's with
    nothing after them (no ratio test), by FLANN-LSH (`lsh_matcher`, its index built in the time) and by
    brute-force Hamming. No estimate that matches every keypoint of A against B, and no pair that also
    extracts both images, can take less with these OpenCV calls."""

    orb_ms: list[float]
    flann_ms: list[float]
    bf_ms: list[float]

    def estimate_ms(self) -> float:
        """The fastest matcher alone (median)."""
        return min(statistics.median(self.flann_ms), statistics.median(self.bf_ms))

    def pair_ms(self) -> float:
        """Two ORB extractions and the fastest matcher alone (medians)."""
        return 2 * statistics.median(self.orb_ms) + self.estimate_ms()


def default_bench_pair() -> list[str]:
    """Camera file, two images and two depth PNGs of the TUM fr1/xyz RGB-D pair 175304/275326 of
    ../shared/data/multiview; ConfigError when that folder is absent."""
    root = default_data_dir("multiview")
    if root is None:
        raise ConfigError("no --pair given and ../shared/data/multiview not found")
    d = root / "tum_fr1_xyz"
    return [str(d / "camera.txt"), str(d / "rgb/1305031102.175304.png"), str(d / "rgb/1305031102.275326.png"),
            str(d / "depth/1305031102.160407.png"), str(d / "depth/1305031102.262886.png")]  # fmt: skip


def bench_pose(
    pair: list[str], methods: list[str], config: PoseConfig, n_features: int, repeat: int, floor: bool = False
) -> PoseBench:
    """Times `methods` on `pair` ([camera file, rgb A, rgb B, depth A or '-', depth B or '-']), `repeat` runs.

    The features are extracted once for the estimates; each run times one more extraction of image A, then
    every method in turn, then (with `floor`) the `PoseFloor` steps: interleaved, so changes of the machine's
    load hit them alike."""
    cam_file, rgb_a, rgb_b, dep_a, dep_b = pair
    if repeat < 1:
        raise ConfigError(f"--repeat must be >= 1, got {repeat}")
    cam = parse_intrinsics(cam_file)
    imgs = [read_image(Path(rgb_a)), read_image(Path(rgb_b))]
    scale = cam.depth_scale
    depths = [
        read_depth(Path(p), scale) if p != "-" and scale is not None else None
        for p in (dep_a, dep_b)
    ]
    h, w = imgs[0].shape[:2]

    def extract(i: int) -> Features:
        return extract_features(imgs[i], cam.intrinsics, depths[i], n_features=n_features)

    fa, fb = extract(0), extract(1)
    steps: dict[str, Callable[[], object]] = {}
    if floor:
        grey = cv2.cvtColor(imgs[0], cv2.COLOR_BGR2GRAY) if imgs[0].ndim == 3 else imgs[0]
        orb, bf = orb_detector(n_features), cv2.BFMatcher(cv2.NORM_HAMMING)
        steps = {"orb": lambda: orb.detectAndCompute(grey, None),
                 "flann": lambda: lsh_matcher(config.seed).knnMatch(fa.descriptors, fb.descriptors, k=2),
                 "bf": lambda: bf.knnMatch(fa.descriptors, fb.descriptors, k=2)}  # fmt: skip
    floor_ms: dict[str, list[float]] = {k: [] for k in steps}
    extract_ms: list[float] = []
    stage_ms: dict[str, dict[str, list[float]]] = {m: {} for m in methods}
    totals: dict[str, list[float]] = {m: [] for m in methods}
    last: dict[str, PoseResult] = {}
    for _ in range(repeat):
        t0 = time.perf_counter()
        extract(0)
        extract_ms.append(1e3 * (time.perf_counter() - t0))
        for m in methods:
            r = estimate_pose(fa, fb, m, config)
            last[m] = r
            totals[m].append(r.time_ms)
            for k, v in r.stage_ms.items():
                stage_ms[m].setdefault(k, []).append(v)
        for k, step in steps.items():
            t0 = time.perf_counter()
            step()
            floor_ms[k].append(1e3 * (time.perf_counter() - t0))
    lower = PoseFloor(floor_ms["orb"], floor_ms["flann"], floor_ms["bf"]) if floor else None
    return PoseBench((w, h), extract_ms, stage_ms, totals, last, time_orb_reference(imgs[0], repeat), lower)


def bench_simulated(
    seed: int, methods: list[str], config: PoseConfig, repeat: int, orb_image: np.ndarray | None = None
) -> PoseBench:
    """Times `methods` on the depth-less simulated pair of `seed` (`ego.pose.simulated`, as `coop pose-eval
    --simulated` draws it: 300 correspondences, 20 % wrong), the one kind whose estimate reaches the search
    for a rival minimum; `repeat` interleaved runs. No extraction (extract_ms empty); the ORB reference on
    `orb_image` when given (else empty)."""
    if repeat < 1:
        raise ConfigError(f"--repeat must be >= 1, got {repeat}")
    p = simulated_pair(np.random.default_rng([seed, len("no_depth")]), "no_depth", config, name=f"sim no_depth {seed}")
    stage_ms: dict[str, dict[str, list[float]]] = {m: {} for m in methods}
    totals: dict[str, list[float]] = {m: [] for m in methods}
    last: dict[str, PoseResult] = {}
    for _ in range(repeat):
        for m in methods:
            r = estimate_pose(p.a, p.b, m, config)
            last[m] = r
            totals[m].append(r.time_ms)
            for k, v in r.stage_ms.items():
                stage_ms[m].setdefault(k, []).append(v)
    orb = time_orb_reference(orb_image, repeat) if orb_image is not None else []
    return PoseBench(p.a.image_size, [], stage_ms, totals, last, orb)


def time_orb_reference(image: np.ndarray, repeat: int) -> list[float]:
    """Times (ms) of OpenCV ORB with 2000 features on `image`, max(repeat, 3) runs: a figure that shows how
    loaded the machine is, beside the known time of an idle one."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    orb = cv2.ORB.create(nfeatures=2000)
    times = []
    for _ in range(max(repeat, 3)):
        t0 = time.perf_counter()
        orb.detectAndCompute(grey, None)
        times.append(1e3 * (time.perf_counter() - t0))
    return times
