"""Scene windows: every Social-GAN window of a pedestrian (as `eth_ucy.cut_windows` cuts them, same order and
count) with the observed states of the other pedestrians of its scene over the same 8 frames.

A neighbour is any other pedestrian of the file annotated at one or more of the window's 8 observed frames.
Its states {x, y, u, v} (m, m/s, the scene's world frame) are backward differences as in `eth_ucy`
(v_t = (p_t - p_{t-1}) / 0.4 s, v_0 repeats v_1), taken from those 8 frames only (no look-ahead): a step is
valid (mask True) when its velocity exists, i.e. the neighbour is annotated at that frame and at the one
before it (step 0: at frames 0 and 1). A neighbour with no valid step is not a neighbour. At most K are kept
(DEFAULT_MAX_NEIGHBOURS = 16), the nearest by the smallest distance to the pedestrian over their common valid
steps, nearest first; missing ones are zero-padded with mask False.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ego.training.eth_ucy import (
    WINDOW_STEPS,
    Windows,
    read_annotations,
    split_files,
    windows_from_positions,
)
from shared.timegrid import OBS_STEPS, STEP_S

DEFAULT_MAX_NEIGHBOURS = 16


@dataclass(frozen=True)
class SceneWindows:
    """Windows (as `eth_ucy.Windows`) plus their neighbours: `neighbours` (W, K, 8, 4) float32 {x, y, u, v}
    m and m/s in the scene's world frame over the window's observed frames, `mask` (W, K, 8) bool (True: the
    step is observed), neighbours nearest first."""

    windows: Windows
    neighbours: np.ndarray
    mask: np.ndarray

    def __len__(self) -> int:
        return len(self.windows)

    def subset(self, index: np.ndarray | slice) -> SceneWindows:
        return SceneWindows(self.windows.subset(index), self.neighbours[index], self.mask[index])


def window_starts(rows: np.ndarray, steps: int = WINDOW_STEPS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The windows of `eth_ucy.cut_windows` as indices: (ped (W,) index into np.unique(ped ids), start (W,)
    index into the file's sorted unique frames), in its order; and the dense grid (F, N, 2) of positions
    (NaN where a pedestrian is not annotated)."""
    frames = np.unique(rows[:, 0])
    peds = np.unique(rows[:, 1])
    fi = np.searchsorted(frames, rows[:, 0])
    pi = np.searchsorted(peds, rows[:, 1])
    grid = np.full((len(frames), len(peds), 2), np.nan)
    grid[fi, pi] = rows[:, 2:4]
    present = ~np.isnan(grid[..., 0])  # (F, N)
    # a window starts at frame s for ped n when it is annotated at s .. s + steps - 1
    run = np.cumsum(np.vstack([np.zeros((1, len(peds)), int), present.astype(int)]), axis=0)
    full = (run[steps:] - run[:-steps]) == steps  # (F - steps + 1, N)
    ped_idx, start = np.nonzero(full.T)  # ped-major, then start ascending: cut_windows' order
    return ped_idx, start, grid


def backward_states(pos: np.ndarray, step_s: float = STEP_S) -> tuple[np.ndarray, np.ndarray]:
    """States (..., T, 4) and validity (..., T) from positions (..., T, 2) with NaN where unobserved:
    v_t = (p_t - p_{t-1}) / step_s, v_0 = v_1; invalid steps (no velocity) are zero."""
    vel = np.empty_like(pos)
    vel[..., 1:, :] = np.diff(pos, axis=-2) / step_s
    vel[..., 0, :] = vel[..., 1, :]
    states = np.concatenate([pos, vel], axis=-1)
    valid = np.all(np.isfinite(states), axis=-1)
    return np.where(valid[..., None], states, 0.0), valid


def cut_scene_windows(rows: np.ndarray, max_neighbours: int = DEFAULT_MAX_NEIGHBOURS,
                      source: str = "") -> SceneWindows:
    """Scene windows of one annotation file (`rows` (R, 4) `frame_id, ped_id, x, y`); `max_neighbours` K."""
    if max_neighbours < 0:
        raise ValueError(f"max_neighbours {max_neighbours}: expected >= 0")
    ped_idx, start, grid = window_starts(rows)
    w = len(ped_idx)
    take = start[:, None] + np.arange(WINDOW_STEPS)[None, :]
    windows = windows_from_positions(grid[take, ped_idx[:, None]], source)
    k = max_neighbours
    nb = np.zeros((w, k, OBS_STEPS, 4), np.float32)
    mask = np.zeros((w, k, OBS_STEPS), bool)
    for s in np.unique(start):
        mine = np.flatnonzero(start == s)
        block = np.transpose(grid[s : s + OBS_STEPS], (1, 0, 2))  # (N, 8, 2)
        states, valid = backward_states(block)
        cand = np.flatnonzero(valid.any(1))
        ego_pos = windows.obs[mine, :, 0:2].astype(np.float64)  # (M, 8, 2)
        d = np.linalg.norm(block[cand][None] - ego_pos[:, None], axis=-1)  # (M, C, 8)
        d = np.where(valid[cand][None], d, np.inf).min(-1)
        d[cand[None, :] == ped_idx[mine][:, None]] = np.inf  # not one's own neighbour
        order = np.argsort(d, axis=1, kind="stable")[:, :k]
        dist = np.take_along_axis(d, order, axis=1)
        keep = np.isfinite(dist)  # (M, k')
        chosen = cand[order]
        kk = chosen.shape[1]
        nb[mine, :kk] = np.where(keep[..., None, None], states[chosen], 0.0)
        mask[mine, :kk] = valid[chosen] & keep[..., None]
    return SceneWindows(windows, nb, mask)


def load_scene_split(root: Path, fold: str, split: str,
                     max_neighbours: int = DEFAULT_MAX_NEIGHBOURS) -> SceneWindows:
    """All scene windows of `<root>/<fold>/<split>/*.txt`, concatenated in file-name order (the windows of
    `eth_ucy.load_split`, same order)."""
    parts = []
    for path in split_files(root, fold, split):
        stem = path.stem.removesuffix("_train").removesuffix("_val")
        parts.append(cut_scene_windows(read_annotations(path), max_neighbours, stem))
    return concat_scenes(parts)


def concat_scenes(parts: list[SceneWindows]) -> SceneWindows:
    """Concatenates scene-window sets (same K)."""
    w = parts[0].windows
    return SceneWindows(
        Windows(np.concatenate([p.windows.obs for p in parts]), np.concatenate([p.windows.future for p in parts]),
                np.concatenate([p.windows.source for p in parts])) if len(parts) > 1 else w,
        np.concatenate([p.neighbours for p in parts]), np.concatenate([p.mask for p in parts]))
