"""Training and scoring with the agents' observation noise (ego/training/obs_noise.py, noise_eval.py,
`coop train --obs-noise`, `coop eval --obs-noise`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ego.training.eth_ucy import Windows, windows_from_positions
from ego.training.obs_noise import noisy_states, trained_obs_noise, with_noise
from ego.training.runs import training_tensors
from ego.training.train import TrainConfig
from shared.cli import main as coop
from shared.timegrid import STEP_S


def straight_walkers(n: int) -> Windows:
    """n windows of pedestrians walking straight at 1.2 m/s in different directions."""
    t = np.arange(20) * STEP_S
    heading = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    d = np.stack([np.cos(heading), np.sin(heading)], -1)
    positions = 3.0 * d[:, None] + 1.2 * t[None, :, None] * d[:, None]
    return windows_from_positions(positions)


def test_noisy_states_are_smoothed_and_much_steadier_than_backward_differences() -> None:
    w = straight_walkers(400)
    states = noisy_states(w.obs[:, :, 0:2], 0.07, np.random.default_rng(0))
    assert states.shape == (400, 8, 4) and states.dtype == np.float32
    assert np.array_equal(states, noisy_states(w.obs[:, :, 0:2], 0.07, np.random.default_rng(0)))
    pos_err = states[:, -1, 0:2] - w.obs[:, -1, 0:2]
    vel_err = states[:, -1, 2:4] - w.obs[:, -1, 2:4]
    assert 0.02 < pos_err.std() < 0.07  # the smoother reduces the noise of the last position, and it is there
    # a backward difference of two positions with 0.07 m of noise has sqrt(2) * 0.07 / 0.4 = 0.25 m/s of it
    assert vel_err.std() < 0.5 * np.sqrt(2) * 0.07 / STEP_S
    assert abs(vel_err.mean()) < 0.02
    with pytest.raises(ValueError, match="noise_m must be > 0"):
        noisy_states(w.obs[:, :, 0:2], 0.0, np.random.default_rng(0))
    assert with_noise(w, 0.0, 3) is w
    noisy = with_noise(w, 0.07, 3)
    assert np.array_equal(noisy.future, w.future) and not np.array_equal(noisy.obs, w.obs)


def test_training_draws_fresh_noise_each_epoch_and_the_same_draws_again() -> None:
    tr, va = straight_walkers(64), straight_walkers(16)
    clean_train, clean_val, none = training_tensors(tr, va, TrainConfig())
    assert none is None
    cfg = TrainConfig(obs_noise=0.07)
    train_xy, val_xy, inputs = training_tensors(tr, va, cfg)
    assert inputs is not None
    x0, y0 = inputs(0)
    x1, _ = inputs(1)
    assert torch.equal(x0, train_xy[0]) and torch.equal(y0, train_xy[1])  # epoch 0 is the first draw
    assert not torch.equal(x0, x1)  # a fresh draw each epoch
    assert torch.equal(inputs(1)[0], x1)  # and the same one again: a resumed run trains on what it would have
    assert not torch.equal(val_xy[0], clean_val[0])  # validation is on noisy windows too, one fixed draw
    assert torch.equal(training_tensors(tr, va, cfg)[1][0], val_xy[0])
    assert not torch.equal(x0, clean_train[0])


@pytest.mark.slow
def test_train_fit_regions_and_eval_with_observation_noise(eth_ucy_dir: Path, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    assert coop(["train", "--data", str(eth_ucy_dir), "--fold", "zara1", "--epochs", "1", "--max-windows", "300",
                 "--hidden", "16", "--embed", "16", "--calibration-samples", "5", "--obs-noise", "0.05",
                 "--out-dir", str(tmp_path), "--checkpoint-dir", str(tmp_path / "ck")]) == 0
    card = json.loads((tmp_path / "zara1.card.json").read_text())
    assert card["config"]["obs_noise"] == 0.05 and trained_obs_noise(tmp_path / "zara1.pt") == (0.05, False)
    assert coop(["fit-regions", "--data", str(eth_ucy_dir), "--fold", "zara1", "--models-dir", str(tmp_path),
                 "--samples", "5", "--max-windows", "200", "--threads", "1"]) == 0
    meta = json.loads((tmp_path / "zara1.regions.json").read_text())["meta"]
    assert meta["obs_noise"] == 0.05  # fitted on the inputs the model was trained for
    capsys.readouterr()
    assert coop(["eval", "--data", str(eth_ucy_dir), "--fold", "zara1", "--obs-noise", "0.07",
                 "--versus", str(tmp_path), "--samples", "5", "--max-windows", "60", "--threads", "1",
                 "--out-dir", str(tmp_path / "eval")]) == 0
    out = capsys.readouterr().out
    assert "zara1: 60 windows" in out
    table = (tmp_path / "eval" / "EVAL_obs_noise.md").read_text()
    assert table in out and f"| {tmp_path.name} ADE/FDE |" in table and "| models ADE/FDE |" in table
    rows = {line.split(" | ")[1]: line for line in table.splitlines() if line.startswith("| zara1 |")}
    assert set(rows) == {"clean", "noisy"}
    cv_ade = {k: float(v.split(" | ")[2].split("/")[0]) for k, v in rows.items()}
    assert cv_ade["noisy"] > cv_ade["clean"]  # 0.07 m of noise costs constant velocity accuracy
    assert coop(["eval", "--data", str(eth_ucy_dir), "--obs-noise", "0"]) == 2
    assert "--obs-noise 0.0: expected a noise in (0, 1] m" in capsys.readouterr().err
