"""`coop fit-window`: the window smoother's noises chosen on ETH/UCY with tracker-like noise
(ego/training/window_fit.py), and the chosen setting reaching the ego's observed windows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ego.config import FusionConfig
from ego.fusion import Observation, TrackFusion
from ego.training.window_fit import WindowScore, consecutive, noisy_windows, score_setting, select
from shared.cli import main as coop
from shared.timegrid import STEP_S


def walker_rows(peds: int, frames: int, gap_at: int | None = None) -> np.ndarray:
    """`frame_id, ped_id, x, y` rows of straight walkers at 1 m/s; `gap_at` drops that frame of pedestrian 0."""
    rows = [(f * 10.0, p, 0.4 * f, 2.0 * p) for p in range(peds) for f in range(frames) if not (p == 0 and f == gap_at)]
    return np.array(rows, np.float64)


def test_consecutive_pairs_are_a_pedestrian_s_windows_one_frame_apart() -> None:
    # 30 frames give 11 windows of 20 per pedestrian, 10 consecutive pairs each; a missing frame splits
    # pedestrian 0's windows into runs that never pair across the hole
    clean, noisy = noisy_windows(walker_rows(3, 30), 0.05, np.random.default_rng(0))
    assert clean.shape == noisy.shape == (33, 20, 2)
    assert len(consecutive(noisy[:, :8])) == 30
    clean, noisy = noisy_windows(walker_rows(2, 30, gap_at=25), 0.05, np.random.default_rng(0))
    pairs = consecutive(noisy[:, :8])
    assert len(clean) == 6 + 11 and len(pairs) == 5 + 10
    assert np.all(noisy[pairs + 1, 0] == noisy[pairs, 1])


def test_noise_is_added_once_per_position_so_overlapping_windows_share_it() -> None:
    clean, noisy = noisy_windows(walker_rows(1, 400), 0.07, np.random.default_rng(1))
    d = noisy - clean
    assert np.array_equal(d[1:, :-1], d[:-1, 1:])  # the same position carries the same noise in every window
    assert 0.06 < d[:, 0].std() < 0.08


def test_straight_walkers_are_scored_near_zero_and_the_selection_weighs_accuracy_first() -> None:
    clean, noisy = noisy_windows(walker_rows(4, 60), 0.01, np.random.default_rng(2))
    # 0.01 m of noise still moves a filtered velocity by about 0.03 m/s, 0.13 m at +4.8 s; more smoothing helps
    s, rough = score_setting(clean, noisy, 0.01, 0.1, 0.4), score_setting(clean, noisy, 0.01, 0.25, 0.0)
    assert s.windows == len(clean) and s.pairs == 4 * 40
    assert s.fde < 0.2 and abs(s.motion_median - 0.4) < 1e-9 and abs(s.jump_median - 0.4) < 0.05
    assert s.fde < rough.fde and s.jump_median < rough.jump_median
    grid = [WindowScore(0.1, 0.4, 1, 0.650, 1.300, 1, 0.42, 1.0, 0.2),   # within 0.5 % of both bests
            WindowScore(0.05, 0.0, 1, 0.700, 1.350, 1, 0.30, 0.8, 0.2),  # steadier, but less accurate
            WindowScore(0.15, 0.4, 1, 0.648, 1.296, 1, 0.50, 1.0, 0.2)]  # the most accurate
    assert select(grid, 0.005) is grid[0]
    assert select(grid, 0.0) is grid[2]


def test_fit_window_chooses_the_configured_default_on_real_data(eth_ucy_dir: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    # the shipped fusion.window_* are what the command chooses; it also scores them on the val split
    default = FusionConfig()
    assert coop(["fit-window", "--data", str(eth_ucy_dir), "--accel", "0.1", "0.125", "0.25", "--maneuver", "0", "0.4"]) == 0
    out = capsys.readouterr().out
    print(out)
    assert (f"chosen: window_accel_std {default.window_accel_std:g}, window_maneuver_accel_std "
            f"{default.window_maneuver_accel_std:g}") in out
    train = out.split("val split")[0]
    rows = {tuple(float(x) for x in line.split("|")[1:3]): line for line in train.splitlines()
            if line.startswith("| 0.")}
    assert set(rows) == {(a, m) for a in (0.1, 0.125, 0.25) for m in (0.0, 0.4)}
    assert "chosen configured" in rows[(default.window_accel_std, default.window_maneuver_accel_std)]


def test_the_manoeuvre_noise_reaches_the_fused_track_s_window() -> None:
    # a walker that turns by 90 degrees two ticks before its window ends: the window built with the manoeuvre
    # noise ends on a velocity nearer its new heading than the one built without
    fusion = TrackFusion("ego", gate_m=2.0, max_age_ticks=5)
    for k in range(16):
        p = np.array([0.48 * min(k, 13), 0.48 * max(k - 13, 0)])
        fusion.step(k, [Observation("ego", 1, p, np.zeros(2), 0.03**2 * np.eye(2), True)])
    (_, plain), = fusion.due(15, 8, accel_std=0.1)
    (_, switching), = fusion.due(15, 8, accel_std=0.1, maneuver_accel_std=0.4)
    truth = np.array([0.0, 0.48 / STEP_S])
    assert np.linalg.norm(switching[-1, 2:] - truth) < 0.6 * np.linalg.norm(plain[-1, 2:] - truth)
