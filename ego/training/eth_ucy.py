"""ETH/UCY loader: 20-step windows (8 observed + 12 predicted) per leave-one-scene-out fold and split.

The data folder is `<root>/<fold>/{train,val,test}/*.txt`, tab-separated `frame_id ped_id x y` (metres,
each scene's own world frame). A window is 20 consecutive entries of a file's sorted unique frame ids in
which one pedestrian is annotated in every one, cut with stride 1 (the Social-GAN protocol).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.errors import ConfigError
from shared.timegrid import OBS_STEPS, PRED_STEPS, STEP_S

FOLDS = ("eth", "hotel", "univ", "zara1", "zara2")
SPLITS = ("train", "val", "test")
WINDOW_STEPS = OBS_STEPS + PRED_STEPS


@dataclass(frozen=True)
class Windows:
    """A set of windows. `obs` (W, 8, 4) {x, y, u, v} in m and m/s; `future` (W, 12, 2) m; both in the
    scene's world frame. `source` (W,) the file stem each window came from (e.g. 'students001')."""

    obs: np.ndarray
    future: np.ndarray
    source: np.ndarray

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    def subset(self, index: np.ndarray | slice) -> Windows:
        return Windows(self.obs[index], self.future[index], self.source[index])


def read_annotations(path: Path) -> np.ndarray:
    """Rows (R, 4) float64 `frame_id, ped_id, x, y` of one file (ids parsed as float: '780' and '780.0')."""
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: expected tab-separated 'frame_id ped_id x y' rows ({exc})") from exc
    if rows.shape[1] != 4 or not np.all(np.isfinite(rows)):
        raise ConfigError(f"{path}: expected 4 finite columns 'frame_id ped_id x y', got shape {rows.shape}")
    return rows


def cut_windows(rows: np.ndarray, steps: int = WINDOW_STEPS) -> np.ndarray:
    """Positions (W, steps, 2) m of every pedestrian annotated on `steps` consecutive unique frame ids.

    `rows`: (R, 4) `frame_id, ped_id, x, y`. Windows start at every unique frame (stride 1), ordered by
    pedestrian id, then start frame.
    """
    frames = np.unique(rows[:, 0])
    frame_index = np.searchsorted(frames, rows[:, 0])
    out: list[np.ndarray] = []
    for ped in np.unique(rows[:, 1]):
        mine = rows[:, 1] == ped
        idx = frame_index[mine]
        order = np.argsort(idx, kind="stable")
        idx = idx[order]
        xy = rows[mine][order, 2:4]
        if len(idx) < steps:
            continue
        # a run of `steps` consecutive unique frames: index span equals steps - 1 (no duplicates in a file)
        starts = np.flatnonzero(idx[steps - 1 :] - idx[: len(idx) - steps + 1] == steps - 1)
        if len(starts):
            take = starts[:, None] + np.arange(steps)[None, :]
            out.append(xy[take])
    if not out:
        return np.zeros((0, steps, 2))
    return np.concatenate(out, axis=0)


def backward_velocities(positions: np.ndarray, step_s: float = STEP_S) -> np.ndarray:
    """Velocities (..., T, 2) m/s, v_t = (p_t - p_{t-1}) / step_s; v_0 repeats v_1 (no look-ahead beyond
    the first difference). `positions`: (..., T, 2) m, T >= 2."""
    diff = np.diff(positions, axis=-2) / step_s
    return np.concatenate([diff[..., :1, :], diff], axis=-2)


def windows_from_positions(positions: np.ndarray, source: str | np.ndarray = "") -> Windows:
    """Splits (W, 20, 2) positions into observed states (velocities from the observed part only) and future."""
    obs_xy = positions[:, :OBS_STEPS]
    obs = np.concatenate([obs_xy, backward_velocities(obs_xy)], axis=-1)
    src = np.broadcast_to(np.asarray(source, dtype=object), (positions.shape[0],)).copy()
    return Windows(obs.astype(np.float32), positions[:, OBS_STEPS:].astype(np.float32), src)


def split_files(root: Path, fold: str, split: str) -> list[Path]:
    """The annotation files of one fold's split, sorted by name."""
    if fold not in FOLDS:
        raise ConfigError(f"fold '{fold}': expected one of {', '.join(FOLDS)}")
    if split not in SPLITS:
        raise ConfigError(f"split '{split}': expected one of {', '.join(SPLITS)}")
    folder = Path(root) / fold / split
    files = sorted(folder.glob("*.txt"))
    if not files:
        raise ConfigError(f"{folder}: expected ETH/UCY '*.txt' annotation files, found none")
    return files


def load_split(root: Path, fold: str, split: str) -> Windows:
    """All windows of `<root>/<fold>/<split>/*.txt`, concatenated in file-name order."""
    parts = []
    for path in split_files(root, fold, split):
        stem = path.stem.removesuffix("_train").removesuffix("_val")
        parts.append(windows_from_positions(cut_windows(read_annotations(path)), stem))
    return concat(parts)


def load_folds(root: Path, folds: tuple[str, ...], split: str) -> Windows:
    """The windows of `split` over several folds (e.g. every fold's train split for a model of all scenes)."""
    return concat([load_split(root, fold, split) for fold in folds])


def all_source_files(root: Path, split: str) -> list[Path]:
    """Every source's `split` file once (train or val), in name order: the union over folds, deduplicated by
    file name (each fold holds byte-identical copies of the shared files)."""
    if split not in ("train", "val"):
        raise ConfigError(f"split '{split}': all-sources data exists only for 'train' and 'val'")
    seen: dict[str, Path] = {}
    for fold in FOLDS:
        for path in split_files(root, fold, split):
            seen.setdefault(path.name, path)
    return [seen[name] for name in sorted(seen)]


def load_all_sources(root: Path, split: str) -> Windows:
    """Every source's `split` part once (train or val, `all_source_files`). This is what a model of all
    scenes uses."""
    parts = []
    for path in all_source_files(root, split):
        stem = path.stem.removesuffix("_train").removesuffix("_val")
        parts.append(windows_from_positions(cut_windows(read_annotations(path)), stem))
    return concat(parts)


def concat(parts: list[Windows]) -> Windows:
    """Concatenates window sets."""
    return Windows(
        np.concatenate([p.obs for p in parts], axis=0),
        np.concatenate([p.future for p in parts], axis=0),
        np.concatenate([p.source for p in parts], axis=0),
    )
