"""The offline regions' shift diagnostic (ego/training/region_shift.py, `coop region-shift`): fits conditioned on a
window's features recover nominal coverage where the mix of windows changes and the law given the features does
not, and the command runs on the shipped fold models."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from ego.forecast.regions import SIGMA_COVERAGES, fit_radii, region_coverage
from ego.training.region_shift import (
    nearest_radii,
    shift_scores,
    shift_table,
    speed_bin_radii,
    window_features,
)
from shared.cli import main as coop

K = 12


def two_populations(rng: np.random.Generator, n: int, share_walking: float) -> tuple[np.ndarray, np.ndarray]:
    """d² (n, K) and features (n, 4): standing windows (speed 0) with d² of a 2-D Gaussian scaled by 0.25,
    walking ones (1.5 m/s) scaled by 4; the other features are noise."""
    walking = rng.random(n) < share_walking
    d2 = rng.chisquare(2, size=(n, K)) * np.where(walking, 4.0, 0.25)[:, None]
    feats = rng.normal(size=(n, 4))
    feats[:, 0] = np.log(np.where(walking, 1.5, 0.0) + 0.05)
    return d2, feats


def test_window_features_of_a_straight_walk_with_neighbours() -> None:
    t = np.arange(8) * 0.4
    obs = np.zeros((1, 8, 4))
    obs[0, :, 0], obs[0, :, 2] = 1.2 * t, 1.2  # 1.2 m/s along x, no curvature
    nb = np.zeros((1, 4, 8, 4))
    nb[0, :, -1, :2] = obs[0, -1, :2] + np.array([[1.0, 0.0], [0.0, 3.0], [5.0, 0.0], [0.5, 0.0]])
    mask = np.ones((1, 4, 8), bool)
    mask[0, 3, -1] = False  # the closest one is not seen at the last step
    f = window_features(obs, nb, mask)[0]
    assert f[0] == pytest.approx(math.log(1.25))
    assert f[1] == pytest.approx(math.log(0.005))
    assert f[2] == pytest.approx(math.log(3.0))  # 1 m and 3 m are within 4 m; 5 m is not
    assert f[3] == pytest.approx(math.log(1.1))
    alone = window_features(obs, nb[:, :0], mask[:, :0])[0]
    assert alone[2] == 0.0 and alone[3] == pytest.approx(math.log(10.1))


def test_conditioned_fits_hold_nominal_where_the_mix_shifts_and_the_pooled_fit_does_not() -> None:
    rng = np.random.default_rng(3)
    d2_fit, f_fit = two_populations(rng, 6000, 0.5)
    d2_test, f_test = two_populations(rng, 6000, 0.1)
    p = np.asarray(SIGMA_COVERAGES)
    pooled = region_coverage(d2_test, fit_radii(d2_fit, SIGMA_COVERAGES)).mean(0)
    assert abs(pooled[0] - p[0]) > 0.15  # the pooled 1-sigma radius is set by the walking half of the fit
    speed = np.exp(f_fit[:, 0]) - 0.05, np.exp(f_test[:, 0]) - 0.05  # 0 or 1.5 m/s
    by_speed = region_coverage(d2_test, speed_bin_radii(d2_fit, speed[0], speed[1], SIGMA_COVERAGES)).mean(0)
    near = region_coverage(d2_test, nearest_radii(d2_fit, f_fit[:, :1], f_test[:, :1], 300, SIGMA_COVERAGES)).mean(0)
    assert np.all(np.abs(by_speed - p) < 0.015)
    assert np.all(np.abs(near - p) < 0.03)
    scores = shift_scores(d2_fit, f_fit[:, :1], speed[0], d2_test, f_test[:, :1], speed[1],
                          fit_radii(d2_fit, SIGMA_COVERAGES), 300)
    assert scores["shipped"] == pytest.approx(pooled.tolist())
    assert scores["by_speed"] == pytest.approx(by_speed.tolist())
    assert scores["nearest"] == pytest.approx(near.tolist())


def test_nearest_radii_over_every_window_are_the_pooled_radii_and_k_is_checked() -> None:
    rng = np.random.default_rng(4)
    d2, feats = two_populations(rng, 200, 0.5)
    every = nearest_radii(d2, feats, feats[:7], 200, SIGMA_COVERAGES)
    assert np.array_equal(every, np.broadcast_to(fit_radii(d2, SIGMA_COVERAGES), every.shape))
    for k in (0, 201):
        with pytest.raises(ValueError, match="expected 1 <= k <= 200"):
            nearest_radii(d2, feats, feats, k, SIGMA_COVERAGES)


def test_own_ratio_is_the_scale_between_the_scenes() -> None:
    rng = np.random.default_rng(5)
    d2, feats = two_populations(rng, 500, 0.3)
    speed = np.exp(feats[:, 0]) - 0.05
    scores = shift_scores(d2, feats, speed, 4.0 * d2, feats, speed, fit_radii(d2, SIGMA_COVERAGES), 50)
    assert scores["own_ratio"] == pytest.approx([2.0, 2.0, 2.0])
    row = shift_table({"x": {**scores, "val_windows": 500, "test_windows": 500}}).splitlines()[-1]
    assert row.startswith("| x | 500 / 500 | ") and row.endswith(" | 2.00 / 2.00 / 2.00 |")


@pytest.mark.slow
def test_region_shift_command_on_a_shipped_fold(eth_ucy_dir: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    out, figures = tmp_path / "shift.md", tmp_path / "shift.json"
    assert coop(["region-shift", "--data", str(eth_ucy_dir), "--fold", "zara1", "--samples", "5", "--k", "40",
                 "--max-windows", "200", "--threads", "1", "--out", str(out), "--json", str(figures)]) == 0
    printed = capsys.readouterr().out
    assert "zara1: 200 val / 200 test windows" in printed and out.read_text() in printed + "\n"
    result = json.loads(figures.read_text())["zara1"]
    assert result["k"] == 40 and result["val_windows"] == 200
    for method in ("shipped", "by_speed", "nearest"):
        assert len(result[method]) == 3 and all(0.0 <= c <= 1.0 for c in result[method])
    assert result["shipped"][0] < result["shipped"][1] < result["shipped"][2]
    assert coop(["region-shift", "--data", str(eth_ucy_dir), "--k", "0"]) == 2
    assert "--k 0: expected an integer >= 1" in capsys.readouterr().err
    assert coop(["region-shift", "--data", str(eth_ucy_dir), "--fold", "eth", "--models-dir", str(tmp_path)]) == 2
    assert "eth.pt: missing, or without its regions fit" in capsys.readouterr().err
