"""Scoring ground-plane tracks against MOTChallenge 3-D ground truth with py-motmetrics.

Ground truth rows: `frame, id, bb_left, bb_top, bb_width, bb_height, conf, X, Y, Z` (frames 1-based, X and Y
on the ground plane in metres). Rows with conf 0 are "ignore" entries (people mostly hidden): a track on
one of them is neither a hit nor a false positive, as in the MOTChallenge devkit (hypotheses are first
matched to all of a frame's people, and those matched to ignored people are dropped).

Tracks are matched to people by distance on the ground plane, up to `radius_m` (1 m by default);
MOTA, IDF1, precision, recall are py-motmetrics'; the ground error is the distance of each match.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from agent.image_source import ImageDetector
from agent.sources import Frame
from agent.tracker import Tracker
from shared.config import TrackerConfig
from shared.errors import ConfigError

MATCH_RADIUS_M = 1.0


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
