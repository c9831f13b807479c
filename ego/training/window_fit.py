"""Choosing the observed window's smoother settings on ETH/UCY, not on the demo.

The ego's forecasts start from the window smoother's last state (ego/window_smoother.py). Its white
acceleration `accel_std` and its manoeuvre noise `maneuver_accel_std` trade two things: how much a forecast
moves from one tick to the next on a straight walk (a low noise smooths the velocity), and how fast it
follows a turn (a low noise lags). Both are scored here on real pedestrians with tracker-like noise: every
annotated position of a file gets independent Gaussian noise of `noise_m` per axis (once, so that the
overlapping windows of one pedestrian see the same noisy positions, as consecutive ticks of the ego do), the
smoother runs over each window's noisy observed steps, and a constant-velocity forecast from its last state
is scored against the clean future. The jump is the ego's figure (shared/forecast_jump.py): how far the
+4.8 s mean moves between the windows of one pedestrian that end on consecutive frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ego.forecast.base import Forecaster
from ego.training.eth_ucy import all_source_files, cut_windows, read_annotations, split_files
from ego.window_smoother import smooth_states_and_cov
from shared.timegrid import OBS_STEPS, PRED_STEPS, STEP_S


@dataclass(frozen=True)
class WindowScore:
    """One setting's scores over `windows` windows: ADE/FDE (m) of the constant-velocity forecast from the
    smoothed last state, and over `pairs` consecutive windows the +4.8 s jump (median, p90, m) beside the
    pedestrian's own motion per tick (median, m)."""

    accel_std: float
    maneuver_accel_std: float
    windows: int
    ade: float
    fde: float
    pairs: int
    jump_median: float
    jump_p90: float
    motion_median: float


def noisy_windows(rows: np.ndarray, noise_m: float, rng: np.random.Generator,
                  history: int = OBS_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """(clean, noisy) positions (W, history + 12, 2) of one file's `frame_id, ped_id, x, y` rows: the same
    windows, the noisy ones cut from positions with N(0, noise_m^2) added once per annotated position."""
    noisy = rows.copy()
    noisy[:, 2:4] += rng.normal(0.0, noise_m, size=(len(rows), 2))
    return cut_windows(rows, history + PRED_STEPS), cut_windows(noisy, history + PRED_STEPS)


def consecutive(obs: np.ndarray) -> np.ndarray:
    """Indices i where window i + 1 is window i one frame later (its observed steps `obs` (W, H, 2) shifted by
    one): the windows of one pedestrian are cut in start order, so equal overlapping positions mark the pair."""
    if len(obs) < 2:
        return np.zeros(0, int)
    same = np.all(obs[1:, :-1] == obs[:-1, 1:], axis=(1, 2))
    return np.flatnonzero(same)


def smoothed_positions(obs: np.ndarray, noise_m: float | np.ndarray, accel_std: float, maneuver_accel_std: float,
                       last: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The smoother's states (W, last or H, 4) over observed positions `obs` (W, H, 2), each measured with
    `noise_m` per axis (one value, or one per window (W,)), and the covariance (W, 4, 4) of each window's
    last state; maneuver 0 = off."""
    w, h = obs.shape[:2]
    sigma = np.broadcast_to(np.asarray(noise_m, np.float64), (w,))
    cov = np.eye(2)[None, None] * (sigma**2)[:, None, None, None] * np.ones((1, h, 1, 1))
    return smooth_states_and_cov(obs, cov, np.ones((w, h), bool), accel_std, last=last,
                                 maneuver_accel_std=maneuver_accel_std or None)


def smoothed(noisy: np.ndarray, noise_m: float, accel_std: float, maneuver_accel_std: float,
             last: int) -> tuple[np.ndarray, np.ndarray]:
    """(observed steps (W, H, 2), the smoother's last `last` states (W, last, 4)) of windows `noisy`
    (W, H + 12, 2), every position measured with `noise_m` per axis; maneuver 0 = off."""
    obs = noisy[:, : noisy.shape[1] - PRED_STEPS]
    return obs, smoothed_positions(obs, noise_m, accel_std, maneuver_accel_std, last)[0]


def score_setting(clean: np.ndarray, noisy: np.ndarray, noise_m: float, accel_std: float,
                  maneuver_accel_std: float) -> WindowScore:
    """Scores of one smoother setting on windows `clean` / `noisy` (W, H + 12, 2), the smoother run over the H
    observed steps; maneuver 0 = off."""
    obs, states = smoothed(noisy, noise_m, accel_std, maneuver_accel_std, 1)
    h, w, last = obs.shape[1], len(obs), states[:, -1]
    k = np.arange(1, PRED_STEPS + 1)[None, :, None] * STEP_S
    forecast = last[:, None, 0:2] + k * last[:, None, 2:4]  # (W, 12, 2)
    err = np.linalg.norm(forecast - clean[:, h:], axis=-1)
    pairs = consecutive(obs)
    jump = np.linalg.norm(forecast[pairs + 1, -1] - forecast[pairs, -1], axis=-1)
    motion = np.linalg.norm(clean[pairs + 1, h - 1] - clean[pairs, h - 1], axis=-1)
    return WindowScore(accel_std, maneuver_accel_std, w, float(err.mean()), float(err[:, -1].mean()), len(pairs),
                       float(np.median(jump)), float(np.percentile(jump, 90)), float(np.median(motion)))


def forecast_scores(clean: np.ndarray, noisy: np.ndarray, noise_m: float, accel_std: float,
                    maneuver_accel_std: float, forecaster: Forecaster) -> tuple[float, float, float]:
    """ADE, FDE and median +4.8 s jump (m) of `forecaster`'s mean fed the smoothed observed window (its last 8
    states, as the ego feeds it) of every noisy window (W, H + 12, 2); maneuver 0 = off."""
    obs, states = smoothed(noisy, noise_m, accel_std, maneuver_accel_std, OBS_STEPS)
    means, _ = forecaster.forecast(states.astype(np.float32), seed=0)
    err = np.linalg.norm(means - clean[:, obs.shape[1]:], axis=-1)
    pairs = consecutive(obs)
    jump = np.linalg.norm(means[pairs + 1, -1] - means[pairs, -1], axis=-1)
    return float(err.mean()), float(err[:, -1].mean()), float(np.median(jump))


def load_scene(root: Path, fold: str, noise_m: float, seed: int,
               history: int = OBS_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """(clean, noisy) windows of one fold's test scene, one noise stream seeded `seed`."""
    rng = np.random.default_rng(seed)
    parts = [noisy_windows(read_annotations(path), noise_m, rng, history) for path in split_files(root, fold, "test")]
    return np.concatenate([c for c, _ in parts]), np.concatenate([n for _, n in parts])


def load_noisy(root: Path, split: str, noise_m: float, seed: int,
               history: int = OBS_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """(clean, noisy) windows of every source's `split` part once (train or val, `all_source_files`), one
    noise stream seeded `seed`."""
    rng = np.random.default_rng(seed)
    parts = [noisy_windows(read_annotations(path), noise_m, rng, history) for path in all_source_files(root, split)]
    return np.concatenate([c for c, _ in parts]), np.concatenate([n for _, n in parts])


def score_grid(clean: np.ndarray, noisy: np.ndarray, noise_m: float, accels: list[float],
               maneuvers: list[float]) -> list[WindowScore]:
    """`score_setting` for every (accel_std, maneuver_accel_std); a manoeuvre noise not above the
    acceleration noise is skipped (it would lower the noise where the prediction fails), except 0 (off)."""
    return [score_setting(clean, noisy, noise_m, a, m) for a in accels for m in maneuvers if m == 0 or m > a]


def select(scores: list[WindowScore], tolerance: float) -> WindowScore:
    """The setting to ship: accuracy first, then steadiness. Among the settings whose ADE and FDE are both
    within `tolerance` (a fraction) of the best ADE and the best FDE of the grid, the one with the lowest
    median jump (ties: the lower noises)."""
    best_ade = min(s.ade for s in scores)
    best_fde = min(s.fde for s in scores)
    close = [s for s in scores if s.ade <= best_ade * (1 + tolerance) and s.fde <= best_fde * (1 + tolerance)]
    if not close:  # the best ADE and the best FDE may be two settings, neither within the other's tolerance
        close = [min(scores, key=lambda s: s.ade + s.fde)]
    return min(close, key=lambda s: (s.jump_median, s.accel_std, s.maneuver_accel_std))
