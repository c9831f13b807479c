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
from dataclasses import dataclass, field, replace
from itertools import islice
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from agent.config import SourceConfig, TrackerConfig
from agent.detect.background import BackgroundSettings
from agent.detect.naive import PlainPipeline
from agent.detect.silhouette import SilhouetteSettings
from agent.ground_mapping import HomographyMapping, ground_plane_from_tilt, read_homography
from agent.image_source import ImageDetector
from agent.source_factory import build_image_detector
from agent.sources import Frame, ImageFolderSource, TumRgbdSource, VideoSource
from agent.tracker import Track, Tracker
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


def from_frame(gt: np.ndarray, start: int) -> np.ndarray:
    """Ground-truth rows of a recording whose first `start` frames are skipped, renumbered so that the first
    frame processed is frame 1."""
    if start < 0:
        raise ConfigError(f"--start: expected >= 0 frames, got {start}")
    kept = gt[gt[:, 0] > start].copy()
    kept[:, 0] -= start
    return kept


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



@dataclass
class StageTracks:
    """What each stage of the image pipeline reported, frame by frame (frame n = the n-th, 1-based).

    blobs: the foreground blobs' bottom-centre points (detectors that expose them; else empty), and
    detections: the detector's people, each a fresh id per frame (scored for placement, not identity);
    tracked: confirmed tracks updated by this frame's detections (what the product reports); coasting:
    confirmed tracks updated or coasting on prediction for at most the reporting window.
    """

    blobs: list[FrameTracks] = field(default_factory=list)
    detections: list[FrameTracks] = field(default_factory=list)
    tracked: list[FrameTracks] = field(default_factory=list)
    coasting: list[FrameTracks] = field(default_factory=list)


def _fresh(n: int, xy: np.ndarray, first_id: int) -> FrameTracks:
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return FrameTracks(n, np.arange(first_id, first_id + len(xy), dtype=np.int64), xy)


def _shown(n: int, tracks: list[Track]) -> FrameTracks:
    return FrameTracks(n, np.array([tr.id for tr in tracks], dtype=np.int64),
                       np.array([tr.position[:2] for tr in tracks], dtype=np.float64).reshape(-1, 2))


def track_frames(frames: Iterable[Frame], detector: ImageDetector, tracker: TrackerConfig,
                 coasting_s: float = 0.0, blobs: bool = False) -> tuple[StageTracks, float]:
    """Run detector and tracker over frames in order: the agent pipeline before its 0.4 s resampling.

    Returns every stage's output (`StageTracks`; positions are the first two coordinates of the detector's
    frame) and the seconds spent reading, detecting and tracking. coasting_s: the reporting window of
    tracks not updated by the latest frame (s; `inf` reports every confirmed track). blobs: also collect
    the foreground blobs of detectors that expose them (`last_blobs_px`; timed with the rest)."""
    trk = Tracker(tracker)
    out = StageTracks()
    mapping = detector.mapping
    next_id = 1
    it = iter(frames)
    start = time.perf_counter()
    n = 0
    while True:
        frame = next(it, None)
        if frame is None:
            break
        n += 1
        det = detector.detect(frame)
        confirmed = trk.update(frame.t, det.positions, det.covs, det.appearance)
        bottoms = getattr(detector.detector, "last_blobs_px", None) if blobs else None
        blob_xy = np.zeros((0, 2))
        if bottoms is not None and len(bottoms) and mapping is not None:
            blob_xy = mapping.to_position(bottoms)[:, :2]
        out.blobs.append(_fresh(n, blob_xy, next_id))
        next_id += len(blob_xy)
        out.detections.append(_fresh(n, det.positions[:, :2], next_id))
        next_id += len(det)
        out.tracked.append(_shown(n, [tr for tr in confirmed if tr.updated]))
        out.coasting.append(_shown(n, [tr for tr in confirmed
                                        if tr.updated or frame.t - tr.last_update <= coasting_s + 1e-9]))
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
    """`evaluate_recording`'s outcome: the detector (and background method) used, the frames processed, and
    the scores of what the product reports (`KEYS` first, then the rest of `TrackScores.summary`; fps:
    frames per second of reading, detecting and tracking, None if unmeasurable). stages: the scores of each
    stage of the pipeline (`StageTracks`' fields, in order), when asked for."""

    method: str
    frames: int
    scores: dict[str, float | int | None]
    stages: dict[str, dict[str, float | int | None]] = field(default_factory=dict)


# The tracker and noise model of ground-plane tracking of walkers (silhouette detector): people accelerate
# about 1 m/s^2, a foot point is good to about 2.5 px plus 0.2 m of where in the body it falls, identities
# are kept through 2 s of occlusion and by what people wear (appearance weight 1 per 20 Lab units). The
# stage "coasting" reports tracks coasting for up to 0.3 s (two frames at 7 fps) beside those updated.
GROUND_TRACKER = TrackerConfig(accel_std=1.0, max_coast_s=2.0, appearance_weight=1.0)
GROUND_PIXEL_STD_PX = 2.5
GROUND_POSITION_STD_M = 0.2
GROUND_COASTING_S = 0.3


def evaluate_recording(
    video: Path, homography: Path, gt_path: Path, *, fps: float | None = None,
    homography_order: Literal["uv", "rowcol"] = "uv", anchor: Literal["foot", "head", "centroid"] = "foot",
    detector: Literal["silhouette", "background"] | None = None,
    method: Literal["mog2", "knn", "image"] | None = None, background: Path | None = None, roi: Path | None = None,
    area_limit: Literal["auto", "on", "off"] = "auto", threshold: float = 50.0, low_threshold: float = 40.0,
    scale: float | None = None, foot_to_centre_m: float | None = None, radius_m: float = MATCH_RADIUS_M,
    include_coasting: bool = False, max_frames: int | None = None, stages: bool = False, start: int = 0,
) -> TrackEvalResult:
    """The agent pipeline (detector, foot point through the homography, Kalman tracker on the ground) on a
    video, image folder or TUM folder (`open_frames`), scored against the MOTChallenge 3-D ground truth at
    `gt_path` (`score_tracks`, match radius `radius_m`).

    detector: "silhouette" (`agent.detect.silhouette`, with `GROUND_TRACKER`) or "background" (blobs,
    `agent.detect.background`, with the default tracker); None picks silhouette unless a background-only
    setting (method, background image, region of interest, a head or centroid anchor) asks for the blob detector. method: the
    background model of the blob detector (default mog2, or image when `background` is given); the other
    settings are that detector's (`BackgroundSettings`) and the source's (`SourceConfig`).
    The product reports the confirmed tracks a detection updated in that frame (what an agent marks
    `visible`); include_coasting: every confirmed track, also those coasting on prediction (the stage
    "coasting" shows a window of `GROUND_COASTING_S`). max_frames: only the first so many frames (the ground
    truth is scored on the processed frames only); start: skip the recording's first so many frames (the
    pipeline starts cold there, with people in view). stages: also score every stage (`StageTracks`).
    Raises ConfigError for bad inputs."""
    gt = from_frame(read_mot_gt(gt_path), start)
    h = read_homography(homography, homography_order)
    wants_blobs = method is not None or background is not None or roi is not None or anchor != "foot"
    kind = detector or ("background" if wants_blobs else "silhouette")
    if kind == "silhouette" and wants_blobs:
        raise ConfigError("track-eval: --method, --background, --roi and --anchor head/centroid are settings of "
                          "--detector background")
    chosen: Literal["mog2", "knn", "image"] = method or ("image" if background else "mog2")
    if chosen == "image" and background is None:
        raise ConfigError("--method image: needs --background (the empty scene's image)")
    try:
        if kind == "silhouette":
            settings: SilhouetteSettings | BackgroundSettings = (
                SilhouetteSettings() if scale is None else SilhouetteSettings(scale=scale))
            pixel_std, position_std = GROUND_PIXEL_STD_PX, GROUND_POSITION_STD_M
        else:
            settings = BackgroundSettings(method=chosen, background=str(background) if background else None,
                                          roi=str(roi) if roi else None, scale=1.0 if scale is None else scale,
                                          threshold=threshold, low_threshold=low_threshold, area_limit=area_limit)
            default = SourceConfig()
            pixel_std, position_std = default.pixel_std_px, default.position_std_m
        src = SourceConfig(kind="images", path=str(video), homography=str(homography),
                           homography_order=homography_order, anchor=anchor, frame="ground",
                           detector=settings, foot_to_centre_m=foot_to_centre_m, pixel_std_px=pixel_std,
                           position_std_m=position_std)
    except ValueError as e:
        raise ConfigError(f"track-eval: {e}") from None
    frames = open_frames(video, fps)
    image_detector = build_image_detector(src, k=None, plane=ground_plane_from_tilt(1.0),
                                          mapping=HomographyMapping(h), first_frame=lambda: next(frames(), None))
    tracker = GROUND_TRACKER if kind == "silhouette" else TrackerConfig()
    played = _skipped(frames(), start)
    out, seconds = track_frames(islice(played, max_frames), image_detector, tracker,
                                coasting_s=float("inf") if include_coasting else GROUND_COASTING_S, blobs=stages)
    if not out.tracked:
        raise ConfigError(f"VIDEO {video}: no frames")
    label = "silhouette" if kind == "silhouette" else f"{chosen} background"
    reported = out.coasting if include_coasting else out.tracked
    result = _result(label, reported, seconds, score_tracks(gt, reported, radius_m))
    if not stages:
        return result
    scored = {name: score_tracks(gt, getattr(out, name), radius_m).summary()
              for name in ("blobs", "detections", "tracked", "coasting")}
    return replace(result, stages=scored)


def evaluate_plain(
    video: Path, homography: Path, gt_path: Path, *, fps: float | None = None,
    homography_order: Literal["uv", "rowcol"] = "uv", radius_m: float = MATCH_RADIUS_M,
    max_frames: int | None = None, start: int = 0,
) -> TrackEvalResult:
    """The plain pipeline (`agent.detect.naive.PlainPipeline`: MOG2 blobs, bottom-centre through the
    homography, nearest-blob ids) on the same inputs as `evaluate_recording`, scored the same way: method
    "plain", fps of reading, detecting and tracking. max_frames: only the first so many frames (the ground
    truth is scored on the processed frames only); start: skip the first so many frames. Raises ConfigError
    for bad inputs."""
    gt = from_frame(read_mot_gt(gt_path), start)
    pipeline = PlainPipeline(read_homography(homography, homography_order))
    tracks: list[FrameTracks] = []
    played = _skipped(open_frames(video, fps)(), start)
    began = time.perf_counter()
    for n, frame in enumerate(islice(played, max_frames), start=1):
        ids, xy = pipeline.step(frame.image)
        tracks.append(FrameTracks(n, ids, xy))
    seconds = time.perf_counter() - began
    if not tracks:
        raise ConfigError(f"VIDEO {video}: no frames")
    return _result("plain", tracks, seconds, score_tracks(gt, tracks, radius_m))


def _skipped(frames: Iterator[Frame], n: int) -> Iterator[Frame]:
    """`frames` after its first n (read before any timing starts)."""
    for _ in range(n):
        if next(frames, None) is None:
            break
    return frames


def _result(method: str, tracks: list[FrameTracks], seconds: float, scores: TrackScores) -> TrackEvalResult:
    """A run's scores as `TrackEvalResult` (KEYS first, then the rest of `TrackScores.summary`)."""
    out = {**scores.summary(), "fps": len(tracks) / seconds if seconds > 0 else None}
    result = {k: out[k] for k in KEYS} | {k: v for k, v in out.items() if k not in KEYS}
    return TrackEvalResult(method, len(tracks), result)
