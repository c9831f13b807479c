"""The forecaster registry (one table the config, the factory and the pipeline read) and the sample count as
an explicit part of the forecaster protocol."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ego.budget import ForecastBudget
from ego.config import BudgetConfig, load_ego_config
from ego.forecast.lstm_runtime import LstmForecaster
from ego.forecast.registry import FORECASTERS, ForecasterKind, make_forecaster
from ego.pipeline import EgoPipeline
from ego.pose_registry import PoseRegistry
from ego.training.lstm_model import LstmEncoderDecoder
from ego.training.train import export_torchscript
from shared.errors import ConfigError
from shared.wire import Header, Track, TrackBatch


class StandStill:
    """A forecaster for the test: everyone stays where last seen, with `cov_m2` * I at every step."""

    name = "stand_still"
    samples: int | None = None

    def __init__(self, cov_m2: float) -> None:
        self.cov_m2 = cov_m2

    def forecast(self, obs: np.ndarray, seed: int = 0, samples: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        means = np.repeat(np.asarray(obs, float)[:, -1:, :2], 12, axis=1)
        return means, np.broadcast_to(self.cov_m2 * np.eye(2), (len(obs), 12, 2, 2)).copy()


def walking_batch(k: int) -> dict[str, TrackBatch]:
    """The ego camera's batch of tick 100 + k: one person walking away along its optical axis at 1 m/s."""
    p = np.array([0.5, 0.2, 4.0 + 0.4 * k])
    return {"cam2": TrackBatch(Header("cam2", k, 100 + k, 1.0), [Track(1, p, np.array([0, 0, 1.0]), None, True)])}


def test_a_kind_added_to_the_table_is_configured_built_and_run(tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "still.json").write_text(json.dumps({"cov_m2": 0.25}))
    monkeypatch.setitem(FORECASTERS, "stand_still", ForecasterKind(
        "still.json", lambda path, samples, threads, parts: StandStill(json.loads(path.read_text())["cov_m2"])))
    cfg_file = tmp_path / "ego.yaml"
    cfg_file.write_text("forecaster: {kind: stand_still, model: still.json}\n"
                        "fusion: {state_uncertainty: false}\nbudget: {enabled: false}\n")
    cfg = load_ego_config(cfg_file)
    fc = cfg.forecaster
    assert fc.kind == "stand_still" and fc.model == str(tmp_path / "still.json")
    pipe = EgoPipeline(cfg, make_forecaster(fc.kind, fc.model, fc.n_samples, fc.threads), PoseRegistry("cam2"))
    for k in range(8):
        result = pipe.process_tick(100 + k, walking_batch(k))
    (f,) = result.batch.forecasts
    assert result.batch.model == "stand_still"
    ((_, window),) = pipe.observed_windows(107)
    # it stands still where its observed window ends (the smoothed position, a few mm from the fused one)
    np.testing.assert_allclose(f.means, np.repeat(window[None, -1, :2], 12, axis=0))
    np.testing.assert_allclose(f.covs, np.broadcast_to(0.25 * np.eye(2), (12, 2, 2)))
    # without its entry the same file is refused, and the message lists what the table holds
    monkeypatch.delitem(FORECASTERS, "stand_still")
    with pytest.raises(ConfigError, match=r"forecaster\.kind: expected one of \['constant_velocity', 'lstm', 'social'\], "
                                          r"got 'stand_still'"):
        load_ego_config(cfg_file)
    with pytest.raises(ConfigError, match="forecaster.kind 'stand_still': expected one of constant_velocity, lstm, social"):
        make_forecaster("stand_still", fc.model, 1, 1)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("model") / "tiny.pt"
    export_torchscript(LstmEncoderDecoder(hidden=16, embed=16, dropout=0.3), path)
    return path


def test_the_sample_count_is_an_argument_of_the_call(tiny_model: Path) -> None:
    rng = np.random.default_rng(2)
    pos = np.cumsum(0.5 + 0.05 * rng.standard_normal((5, 8, 2)), axis=1)
    obs = np.concatenate([pos, np.gradient(pos, 0.4, axis=1)], -1).astype(np.float32)
    fifty = LstmForecaster(tiny_model, n_samples=50, threads=1)
    eight = LstmForecaster(tiny_model, n_samples=8, threads=1)
    assert fifty.samples == 50 and eight.samples == 8
    m8, c8 = eight.forecast(obs, seed=3)
    m, c = fifty.forecast(obs, seed=3, samples=8)
    np.testing.assert_array_equal(m, m8)
    np.testing.assert_array_equal(c, c8)
    # the call's count does not stick: the next call draws the forecaster's own 50 again
    assert fifty.samples == 50
    m50, c50 = fifty.forecast(obs, seed=3)
    assert not np.array_equal(c50, c8)
    np.testing.assert_array_equal(c50, fifty.forecast(obs, seed=3, samples=50)[1])
    # the budget reads the count from the protocol, not from an attribute it guesses
    assert ForecastBudget(BudgetConfig(enabled=False), fifty).full_samples == 50
    # forecasters that draw no samples say so, and ignore the argument
    off = LstmForecaster(tiny_model, n_samples=8, threads=1, mc_dropout=False)
    cv = make_forecaster("constant_velocity", None, 1, 1)
    for fc in (off, cv):
        assert fc.samples is None and ForecastBudget(BudgetConfig(enabled=False), fc).full_samples is None
        np.testing.assert_array_equal(fc.forecast(obs, seed=1, samples=3)[1], fc.forecast(obs, seed=1)[1])
