"""ETH/UCY windows and the constant-velocity baseline against the published anchor."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ego.forecast.constant_velocity import ConstantVelocityForecaster, constant_velocity_means
from ego.forecast.registry import make_forecaster
from ego.training.eth_ucy import backward_velocities, cut_windows, load_split
from shared.errors import ConfigError

# constant velocity on all 20-frame windows of these files (ADE/FDE, metres), as published with the data
CV_ANCHOR = {"eth": (1.08, 2.28), "hotel": (0.32, 0.61), "univ": (0.52, 1.17),
             "zara1": (0.43, 0.95), "zara2": (0.32, 0.72)}


def test_cut_windows_needs_twenty_consecutive_unique_frames() -> None:
    # ped 1 on frames 0..20 (21 frames -> 2 windows); ped 2 misses frame 50 (no window); frame ids mixed int/float
    frames = np.arange(0, 220, 10, dtype=float)
    rows = [[f, 1.0, f / 10, 0.0] for f in frames[:21]]
    rows += [[f, 2.0, 0.0, f / 10] for f in frames if f != 50.0]
    win = cut_windows(np.array(sorted(rows)))
    assert win.shape == (2, 20, 2)
    np.testing.assert_allclose(win[0, :, 0], np.arange(20))
    np.testing.assert_allclose(win[1, :, 0], np.arange(1, 21))


def test_backward_velocities_do_not_look_ahead() -> None:
    pos = np.array([[[0.0, 0.0], [0.4, 0.0], [1.2, 0.0], [1.2, 0.8]]])
    vel = backward_velocities(pos)
    np.testing.assert_allclose(vel[0], [[1, 0], [1, 0], [2, 0], [0, 2]])


@pytest.mark.parametrize("fold", sorted(CV_ANCHOR))
def test_constant_velocity_reproduces_anchor(eth_ucy_dir: Path, fold: str) -> None:
    test = load_split(eth_ucy_dir, fold, "test")
    # the anchor extrapolates the last observed displacement p8 - p7
    pos = test.obs[:, :, :2].astype(np.float64)
    k = np.arange(1, 13)[None, :, None]
    pred = pos[:, -1, None] + k * (pos[:, -1] - pos[:, -2])[:, None]
    err = np.linalg.norm(pred - test.future, axis=-1)
    ade, fde = CV_ANCHOR[fold]
    assert abs(err.mean() - ade) <= 0.01
    assert abs(err[:, -1].mean() - fde) <= 0.01
    # the forecaster (velocity input * 0.4 s) gives the same means
    np.testing.assert_allclose(constant_velocity_means(test.obs), pred, atol=1e-4)


def test_cv_forecaster_covariance_rotates_with_the_frame(eth_ucy_dir: Path) -> None:
    cv = make_forecaster("constant_velocity", None, n_samples=1, threads=1)
    obs = load_split(eth_ucy_dir, "zara1", "test").obs[:50].astype(np.float64)
    a = 0.7
    r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    moved = np.concatenate([obs[..., :2] @ r.T + [3.0, -2.0], obs[..., 2:] @ r.T], axis=-1)
    m0, c0 = cv.forecast(obs)
    m1, c1 = cv.forecast(moved)
    np.testing.assert_allclose(m1, m0 @ r.T + [3.0, -2.0], atol=1e-9)
    np.testing.assert_allclose(c1, r @ c0 @ r.T, atol=1e-9)
    assert np.all(np.diff(np.trace(c0, axis1=-2, axis2=-1), axis=1) > 0)  # grows with the horizon


def test_cv_fit_rejects_bad_file(tmp_path: Path) -> None:
    bad = tmp_path / "cv.json"
    bad.write_text('{"schema": "other"}')
    with pytest.raises(ConfigError, match="schema"):
        ConstantVelocityForecaster.load(bad)
    with pytest.raises(ConfigError, match="forecaster.kind"):
        make_forecaster("kalman", None, 1, 1)
