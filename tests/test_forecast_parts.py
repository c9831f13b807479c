"""A call's pedestrians run as parts in parallel threads (`LstmForecaster(threads=k)`): each part gets the masks
the one call gives its rows, the result is that of one call up to float rounding, and it is repeatable."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from ego.config import load_ego_config
from ego.forecast.lstm_runtime import LstmForecaster, SocialForecaster
from ego.forecast.registry import MODELS_DIR, make_forecaster
from ego.training.lstm_model import LstmEncoderDecoder, dropout_masks
from shared.errors import ConfigError


def _walks(p: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    obs = np.zeros((p, 8, 4))
    v = rng.normal(0.0, 1.0, (p, 1, 2))
    obs[:, :, 0:2] = rng.normal(0.0, 5.0, (p, 1, 2)) + v * 0.4 * np.arange(8).reshape(1, 8, 1)
    obs[:, :, 2:4] = v
    return obs


def _scripted(layers: int) -> torch.jit.ScriptModule:
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.script(LstmEncoderDecoder(hidden=8, embed=6, layers=layers))


@pytest.mark.parametrize("layers", [1, 2])
def test_uniform_rows_gives_a_part_the_masks_of_its_rows(layers: int) -> None:
    m = _scripted(layers)
    rows, r0, r1 = 12, 5, 9
    u = torch.rand(m.uniform_size(rows))
    hidden_masks = 2 * layers
    whole = dropout_masks(rows, 6, 8, 0.1, torch.float32, torch.device("cpu"), hidden_masks, u)
    part = dropout_masks(r1 - r0, 6, 8, 0.1, torch.float32, torch.device("cpu"), hidden_masks,
                         m.uniform_rows(u, rows, r0, r1))
    ne, npart = rows * 6, (r1 - r0) * 6
    assert torch.equal(part[:npart].view(-1, 6), whole[:ne].view(rows, 6)[r0:r1])
    assert torch.equal(part[npart:].view(hidden_masks, -1, 8), whole[ne:].view(hidden_masks, rows, 8)[:, r0:r1])
    with pytest.raises(Exception, match="uniform draw"):
        m.predictive_drawn(torch.zeros(2, 8, 4), 3, False, u)  # a draw of 12 passes for a call of 6


def test_a_given_draw_is_the_draw_predictive_makes() -> None:
    m = _scripted(2)
    obs = torch.as_tensor(_walks(5), dtype=torch.float32)
    torch.manual_seed(3)
    drawn_inside = m.predictive(obs, 7, False)
    torch.manual_seed(3)
    given = m.predictive_drawn(obs, 7, False, torch.rand(m.uniform_size(35)))
    assert torch.equal(drawn_inside, given)


def test_parts_give_one_calls_forecast_and_repeat_it() -> None:
    path = MODELS_DIR / "default.pt"
    one = LstmForecaster(path, n_samples=20, threads=2, split=False)
    split = LstmForecaster(path, n_samples=20, threads=2)
    assert split.parts == 2 and one.parts == 1
    obs = _walks(57)
    m1, c1 = one.forecast(obs, seed=4)
    m2, c2 = split.forecast(obs, seed=4)
    m3, c3 = split.forecast(obs, seed=4)
    assert np.array_equal(m2, m3) and np.array_equal(c2, c3)  # repeatable, to the bit
    # the same masks: equal up to float32 rounding of the parts' sums ...
    np.testing.assert_allclose(m2, m1, rtol=0, atol=1e-5)
    np.testing.assert_allclose(c2, c1, rtol=1e-4, atol=1e-7)
    # ... where other masks move the means by centimetres
    m4, _ = split.forecast(obs, seed=5)
    assert np.abs(m4 - m1).max() > 1e-2
    # one pedestrian runs as one call, a part per pedestrian at most
    assert np.array_equal(split.forecast(obs[:1], seed=4)[0], one.forecast(obs[:1], seed=4)[0])


def test_files_without_a_given_draw_and_the_social_model_run_as_one_call() -> None:
    old = LstmForecaster(MODELS_DIR / "obs_noise" / "default.pt", n_samples=5, threads=2)
    assert not hasattr(old.module, "predictive_drawn") and old.parts == 1
    social = SocialForecaster(MODELS_DIR / "social_zara1.pt", n_samples=5, threads=2)
    assert social.parts == 1  # its rows are one scene: a part would lose its neighbours


def test_forecaster_parts_in_the_config_reaches_the_runtime(tmp_path: Path) -> None:
    cfg = tmp_path / "ego.yaml"
    cfg.write_text("forecaster:\n  kind: lstm\n  threads: 2\n  parts: false\n")
    fc = load_ego_config(cfg).forecaster
    assert fc.parts is False
    assert make_forecaster(fc.kind, fc.model, 5, fc.threads, fc.parts).parts == 1  # type: ignore[attr-defined]
    assert make_forecaster("lstm", None, 5, 2).parts == 2  # type: ignore[attr-defined]
    cfg.write_text("forecaster:\n  parts: 3\n")
    with pytest.raises(ConfigError, match="parts"):
        load_ego_config(cfg)
