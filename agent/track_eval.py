"""Scoring ground-plane tracks against MOTChallenge 3-D ground truth with py-motmetrics, and the run behind
`coop track-eval` (`evaluate_recording`: a recording through the agent's background detector, foot point
through a homography and tracker, scored).

Ground truth rows: `frame, id, bb_left, bb_top, bb_width, bb_height, conf, X, Y, Z` (frames 1-based, X and Y
on the ground plane in metres). Rows with conf 0 are "ignore" entries (people mostly hidden): a track on
one of them is neither a hit nor a false positive, as in the MOTChallenge devkit (hypotheses are first
matched to all of a frame's people, and those matched to ignored people are dropped).

Tracks are matched to people by distance on the ground plane, up to `radius_m` (1 m by default);
MOTA, IDF1, precision, recall are py-motmetrics'; the ground error is the distance of each match.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from agent.config import SourceConfig, TrackerConfig
from agent.detect.background import BackgroundSettings
from agent.detect.naive import PlainPipeline
from agent.ground_mapping import HomographyMapping, ground_plane_from_tilt, read_homography
from agent.image_source import ImageDetector
from agent.source_factory import build_image_detector
from agent.sources import Frame, ImageFolderSource, TumRgbdSource, VideoSource
from agent.tracker import Tracker
from shared.errors import ConfigError

MATCH_RADIUS_M = 1.0
# the leading keys of `evaluate_recording`'s result, in this order
KEYS = ("mota", "idf1", "precision", "recall", "ground_err_median_m", "ground_err_p90_m", "fps")


def read_mot_gt(path: str | Path) -> np.ndarray:
    """(N, 10) float array of a MOTChallenge 3-D ground-truth file (comma- or space-separated).

    Raises ConfigError naming the file and line for a row that is not 10 numbers, a frame < 1, or
    non-finite X, Y."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"{p}: cannot read the ground truth ({e.strerror})") from None
    rows = []
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        try:
            values = [float(x) for x in parts]
        except ValueError:
            raise ConfigError(f"{p}:{n}: expected numbers 'frame, id, bb_left, bb_top, bb_width, bb_height, "
                              f"conf, X, Y, Z', got {line!r}") from None
        if len(values) < 9:
            raise ConfigError(f"{p}:{n}: expected 10 columns (frame, id, bb_left, bb_top, bb_width, bb_height, "
                              f"conf, X, Y, Z), got {len(values)}")
        values = (values + [0.0])[:10]
        if values[0] < 1 or values[0] != int(values[0]):
            raise ConfigError(f"{p}:{n}: frame must be an integer >= 1 (1-based), got {values[0]}")
        if not (np.isfinite(values[7]) and np.isfinite(values[8])):
            raise ConfigError(f"{p}:{n}: X, Y must be finite metres, got {values[7]}, {values[8]}")
        rows.append(values)
    if not rows:
        raise ConfigError(f"{p}: no ground-truth rows")
    return np.array(rows, dtype=np.float64)


@dataclass(frozen=True)
class FrameTracks:
    """The tracks reported for one frame: ids (K,) and ground positions xy (K, 2) metres."""

    frame: int
    ids: np.ndarray
    xy: np.ndarray


@dataclass
class TrackScores:
    """MOT scores of a run; `ground_errors_m` holds the distance of every match (metres)."""

    mota: float
    idf1: float
    precision: float
    recall: float
    id_switches: int
    false_positives: int
    misses: int
    gt_objects: int
    frames: int
    ground_errors_m: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def summary(self) -> dict[str, float | int | None]:
        """The scores as plain numbers; the ground-error median and p90 are None without any match."""
        e = self.ground_errors_m
        return {
            "mota": self.mota, "idf1": self.idf1, "precision": self.precision, "recall": self.recall,
            "ground_err_median_m": float(np.median(e)) if len(e) else None,
            "ground_err_p90_m": float(np.percentile(e, 90)) if len(e) else None,
            "id_switches": self.id_switches, "false_positives": self.false_positives, "misses": self.misses,
            "gt_objects": self.gt_objects, "matches": int(len(e)), "frames": self.frames,
        }


def _drop_ignored(xy: np.ndarray, ignored: np.ndarray, kept: np.ndarray, radius_m: float) -> np.ndarray:
    """bool (K,): hypotheses that stay, after one-to-one matching (within radius_m) to all the frame's
    people and dropping those matched to an ignored one."""
    people = np.r_[kept, ignored]
    keep = np.ones(len(xy), dtype=bool)
    if len(ignored) == 0 or len(xy) == 0:
        return keep
    d = np.linalg.norm(xy[:, None, :] - people[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(np.where(d <= radius_m, d, 1e6))
    for r, c in zip(rows, cols, strict=True):
        if d[r, c] <= radius_m and c >= len(kept):
            keep[r] = False
    return keep


def score_tracks(gt: np.ndarray, tracks: Iterable[FrameTracks], radius_m: float = MATCH_RADIUS_M) -> TrackScores:
    """Score per-frame tracks against ground truth rows (see `read_mot_gt`) over the frames in `tracks`
    (frames of the ground truth that were not processed are left out)."""
    import motmetrics as mm  # a product dependency, imported where it is used (coop --help stays fast)

    acc = mm.MOTAccumulator(auto_id=False)
    by_frame: dict[int, np.ndarray] = {}
    for f in np.unique(gt[:, 0]).astype(int):
        by_frame[int(f)] = gt[gt[:, 0] == f]
    frames = 0
    for ft in tracks:
        frames += 1
        rows = by_frame.get(ft.frame, np.zeros((0, 10)))
        considered = rows[rows[:, 6] > 0]
        ignored = rows[rows[:, 6] <= 0]
        xy = np.asarray(ft.xy, dtype=np.float64).reshape(-1, 2)
        ids = np.asarray(ft.ids).reshape(-1)
        keep = _drop_ignored(xy, ignored[:, 7:9], considered[:, 7:9], radius_m)
        xy, ids = xy[keep], ids[keep]
        dist2 = mm.distances.norm2squared_matrix(considered[:, 7:9], xy, max_d2=radius_m**2)
        acc.update(considered[:, 1].astype(int).tolist(), ids.astype(int).tolist(), dist2, frameid=ft.frame)
    mh = mm.metrics.create()
    names = ["mota", "idf1", "precision", "recall", "num_switches", "num_false_positives", "num_misses",
             "num_objects"]
    summary = mh.compute(acc, metrics=names, name="run")
    ev = acc.mot_events
    matched = ev[ev["Type"].isin(["MATCH", "SWITCH"])]
    errors = np.sqrt(matched["D"].to_numpy(dtype=np.float64)) if len(matched) else np.zeros(0)

    def num(name: str) -> float:
        v = float(summary[name].iloc[0])
        return v if np.isfinite(v) else 0.0

    return TrackScores(mota=num("mota"), idf1=num("idf1"), precision=num("precision"), recall=num("recall"),
                       id_switches=int(num("num_switches")), false_positives=int(num("num_false_positives")),
                       misses=int(num("num_misses")), gt_objects=int(num("num_objects")), frames=frames,
                       ground_errors_m=errors)



def track_frames(frames: Iterable[Frame], detector: ImageDetector, tracker: TrackerConfig,
                 include_coasting: bool = False) -> tuple[list[FrameTracks], float]:
    """Run detector and tracker over frames in order: the agent pipeline before its 0.4 s resampling.

    Returns the confirmed tracks of every frame (frame n = the n-th, 1-based), as ground positions (the
    first two coordinates of the detector's frame), and the seconds spent reading, detecting and
    tracking. include_coasting: also report tracks not updated by this frame's detections (predictions).
    """
    trk = Tracker(tracker)
    out: list[FrameTracks] = []
    it = iter(frames)
    start = time.perf_counter()
    n = 0
    while True:
        frame = next(it, None)
        if frame is None:
            break
        n += 1
        det = detector.detect(frame)
        confirmed = trk.update(frame.t, det.positions, det.covs)
        shown = [tr for tr in confirmed if include_coasting or tr.updated]
        out.append(FrameTracks(n, np.array([tr.id for tr in shown], dtype=np.int64),
                               np.array([tr.position[:2] for tr in shown], dtype=np.float64).reshape(-1, 2)))
    return out, time.perf_counter() - start


# ----------------------------------------------------------------------------------------------------------
# coop track-eval: a recording through the agent pipeline, scored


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


@dataclass(frozen=True)
class TrackEvalResult:
    """`evaluate_recording`'s outcome: the background method used, the frames processed, and the scores
    (`KEYS` first, then the rest of `TrackScores.summary`; fps: frames per second of reading, detecting
    and tracking, None if unmeasurable)."""

    method: str
    frames: int
    scores: dict[str, float | int | None]


def evaluate_recording(
    video: Path, homography: Path, gt_path: Path, *, fps: float | None = None,
    homography_order: Literal["uv", "rowcol"] = "uv", anchor: Literal["foot", "head", "centroid"] = "foot",
    method: Literal["mog2", "knn", "image"] | None = None, background: Path | None = None, roi: Path | None = None,
    area_limit: Literal["auto", "on", "off"] = "auto", threshold: float = 50.0, low_threshold: float = 40.0,
    scale: float = 1.0, foot_to_centre_m: float | None = None, radius_m: float = MATCH_RADIUS_M,
    include_coasting: bool = False, max_frames: int | None = None,
) -> TrackEvalResult:
    """The agent pipeline (background detector, `anchor` point through the homography, Kalman tracker) on a
    video, image folder or TUM folder (`open_frames`), scored against the MOTChallenge 3-D ground truth at
    `gt_path` (`score_tracks`, match radius `radius_m`). method: the background model (default mog2, or
    image when `background` is given); the other settings are the background detector's
    (`BackgroundSettings`) and the source's (`SourceConfig`). max_frames: only the first so many frames (the
    ground truth is scored on the processed frames only). Raises ConfigError for bad inputs."""
    gt = read_mot_gt(gt_path)
    h = read_homography(homography, homography_order)
    chosen: Literal["mog2", "knn", "image"] = method or ("image" if background else "mog2")
    if chosen == "image" and background is None:
        raise ConfigError("--method image: needs --background (the empty scene's image)")
    try:
        settings = BackgroundSettings(method=chosen, background=str(background) if background else None,
                                      roi=str(roi) if roi else None, scale=scale, threshold=threshold,
                                      low_threshold=low_threshold, area_limit=area_limit)
        src = SourceConfig(kind="images", path=str(video), homography=str(homography),
                           homography_order=homography_order, anchor=anchor, frame="ground",
                           detector=settings, foot_to_centre_m=foot_to_centre_m)
    except ValueError as e:
        raise ConfigError(f"track-eval: {e}") from None
    frames = open_frames(video, fps)
    detector = build_image_detector(src, k=None, plane=ground_plane_from_tilt(1.0), mapping=HomographyMapping(h),
                                    first_frame=lambda: next(frames(), None))
    tracks, seconds = track_frames(islice(frames(), max_frames), detector, TrackerConfig(),
                                   include_coasting=include_coasting)
    if not tracks:
        raise ConfigError(f"VIDEO {video}: no frames")
    scores = score_tracks(gt, tracks, radius_m)
    out = {**scores.summary(), "fps": len(tracks) / seconds if seconds > 0 else None}
    result = {k: out[k] for k in KEYS} | {k: v for k, v in out.items() if k not in KEYS}
    return TrackEvalResult(chosen, len(tracks), result)


def evaluate_plain(
    video: Path, homography: Path, gt_path: Path, *, fps: float | None = None,
    homography_order: Literal["uv", "rowcol"] = "uv", radius_m: float = MATCH_RADIUS_M,
    max_frames: int | None = None,
) -> TrackEvalResult:
    """The plain pipeline (`agent.detect.naive.PlainPipeline`: MOG2 blobs, bottom-centre through the
    homography, nearest-blob ids) on the same inputs as `evaluate_recording`, scored the same way: method
    "plain", fps of reading, detecting and tracking. max_frames: only the first so many frames (the ground
    truth is scored on the processed frames only). Raises ConfigError for bad inputs."""
    gt = read_mot_gt(gt_path)
    pipeline = PlainPipeline(read_homography(homography, homography_order))
    tracks: list[FrameTracks] = []
    start = time.perf_counter()
    for n, frame in enumerate(islice(open_frames(video, fps)(), max_frames), start=1):
        ids, xy = pipeline.step(frame.image)
        tracks.append(FrameTracks(n, ids, xy))
    seconds = time.perf_counter() - start
    if not tracks:
        raise ConfigError(f"VIDEO {video}: no frames")
    return _result("plain", tracks, seconds, score_tracks(gt, tracks, radius_m))


def _result(method: str, tracks: list[FrameTracks], seconds: float, scores: TrackScores) -> TrackEvalResult:
    """A run's scores as `TrackEvalResult` (KEYS first, then the rest of `TrackScores.summary`)."""
    out = {**scores.summary(), "fps": len(tracks) / seconds if seconds > 0 else None}
    result = {k: out[k] for k in KEYS} | {k: v for k, v in out.items() if k not in KEYS}
    return TrackEvalResult(method, len(tracks), result)
