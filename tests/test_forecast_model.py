"""The LSTM forecaster: MC dropout, batching, TorchScript across processes, invariance, runtime, training."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.stats import ks_2samp

from ego.bench.forecast import OneBatchModel, script
from ego.forecast.lstm_runtime import LstmForecaster, load_torchscript
from ego.forecast.registry import make_forecaster
from ego.training.eth_ucy import load_split
from ego.training.evaluate import predictive_from_samples
from ego.training.lstm_model import LstmEncoderDecoder
from ego.training.train import (
    TrainConfig,
    canonical_tensors,
    evaluate_loss,
    evaluate_val,
    export_torchscript,
    gaussian_nll,
    source_weights,
    train,
    training_loss,
)
from shared.cli import main as coop
from shared.errors import ConfigError
from shared.paths import PROJECT_ROOT

torch.set_num_threads(1)


def walks(count: int, seed: int = 0) -> np.ndarray:
    """Observed states (count, 8, 4) of noisy straight walks in random directions, backward velocities."""
    rng = np.random.default_rng(seed)
    heading = rng.uniform(-np.pi, np.pi, count)
    step = 0.4 * 1.3 * np.stack([np.cos(heading), np.sin(heading)], -1)
    pos = np.cumsum(step[:, None] + 0.03 * rng.standard_normal((count, 8, 2)), axis=1) + rng.normal(0, 5, (count, 1, 2))
    vel = np.diff(pos, axis=1, prepend=pos[:, :1] - (pos[:, 1:2] - pos[:, :1])) / 0.4
    return np.concatenate([pos, vel], -1).astype(np.float32)


@pytest.fixture(scope="module")
def model_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    model = LstmEncoderDecoder(hidden=16, embed=16, dropout=0.3)
    model.get_buffer("cov_scale").copy_(torch.linspace(0.5, 1.5, 12))
    path = tmp_path_factory.mktemp("model") / "tiny.pt"
    export_torchscript(model, path)
    return path


@pytest.fixture(scope="module")
def module(model_file: Path) -> torch.jit.ScriptModule:
    return load_torchscript(model_file)


@torch.no_grad()
def test_mc_dropout_samples_differ_and_dropout_off_repeats(module: torch.jit.ScriptModule) -> None:
    obs = torch.as_tensor(walks(3))
    s = module(obs, 20)
    assert s.shape == (3, 20, 12, 5)
    spread = s[..., 0:2].std(dim=1)
    assert float(spread.min()) > 1e-4  # every pedestrian, step and axis varies between samples
    d1, d2 = module.deterministic(obs), module.deterministic(obs)
    assert d1.shape == (3, 1, 12, 5)
    assert torch.equal(d1, d2)


def test_blocked_module_equals_the_one_batch_formulation() -> None:
    # the blocks (here 2 windows x 3 samples, the last block 1 window), the time-major LSTMs and the single
    # torch.rand draw change neither the function nor the random stream: same seed, same samples as the
    # formulation shipped before; embed != hidden checks the layout of the masks in the one draw
    torch.manual_seed(0)
    new = LstmEncoderDecoder(hidden=16, embed=24, dropout=0.3, chunk_rows=7)
    new.get_buffer("cov_scale").copy_(torch.linspace(0.5, 1.5, 12))
    old = OneBatchModel(hidden=16, embed=24, dropout=0.3)
    old.load_state_dict(new.state_dict())
    s_new, s_old = script(new), script(old)
    obs = torch.as_tensor(walks(5, seed=3))
    with torch.no_grad():
        torch.testing.assert_close(s_new.deterministic(obs), s_old.deterministic(obs), rtol=1e-5, atol=1e-5)
        for method in ("forward", "predictive"):
            torch.manual_seed(7)
            a = getattr(s_new, method)(obs, 3)
            torch.manual_seed(7)
            b = getattr(s_old, method)(obs, 3)
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
        torch.manual_seed(8)
        other = s_new.predictive(obs, 3)
    assert float((other - a).abs().max()) > 1e-3  # another seed, other masks: the comparison can fail
    # training runs the same code with autograd (one block): the gradient reaches the first layer
    torch.manual_seed(7)
    x, _ = canonical_tensors(walks(4), np.zeros((4, 12, 2), np.float32))
    new.train()
    new.core(x, 2, True)[..., 0:2].sum().backward()
    weight = new.get_parameter("embed.weight")
    assert weight.grad is not None and float(weight.grad.abs().sum()) > 0


@torch.no_grad()
def test_batched_samples_have_the_distribution_of_separate_passes(module: torch.jit.ScriptModule) -> None:
    obs = torch.as_tensor(walks(1, seed=4))
    torch.manual_seed(1)
    batched = module(obs, 400)[0]
    torch.manual_seed(2)
    separate = torch.cat([module(obs, 1)[0] for _ in range(400)], 0)
    for step in (0, 5, 11):
        for col in (0, 1, 2):
            p = ks_2samp(batched[:, step, col].numpy(), separate[:, step, col].numpy()).pvalue
            assert p > 1e-3, (step, col, p)


def test_torchscript_file_gives_same_samples_in_another_process(tmp_path: Path) -> None:
    obs = walks(4, seed=2)
    np.save(tmp_path / "obs.npy", obs)
    script = textwrap.dedent(f"""
        import numpy as np, torch
        from ego.training.lstm_model import LstmEncoderDecoder
        from ego.training.train import export_torchscript
        torch.set_num_threads(1)
        torch.manual_seed(5)
        export_torchscript(LstmEncoderDecoder(16, 16, 0.2), {str(tmp_path / "m.pt")!r})
        torch.manual_seed(11)
        obs = torch.as_tensor(np.load({str(tmp_path / "obs.npy")!r}))
        with torch.no_grad():
            np.save({str(tmp_path / "out.npy")!r}, torch.jit.load({str(tmp_path / "m.pt")!r})(obs, 7).numpy())
    """)
    subprocess.run([sys.executable, "-W", "ignore", "-c", script], check=True, cwd=PROJECT_ROOT, timeout=120)
    loaded = load_torchscript(tmp_path / "m.pt")
    torch.manual_seed(11)
    with torch.no_grad():
        here = loaded(torch.as_tensor(obs), 7).numpy()
    np.testing.assert_array_equal(here, np.load(tmp_path / "out.npy"))


@torch.no_grad()
@pytest.mark.parametrize("angle", [0.9, -2.5])
def test_forecast_rotates_and_translates_with_the_input(module: torch.jit.ScriptModule, angle: float) -> None:
    obs = walks(6, seed=3)
    r = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]], dtype=np.float32)
    shift = np.array([40.0, -25.0], dtype=np.float32)
    moved = np.concatenate([obs[..., :2] @ r.T + shift, obs[..., 2:] @ r.T], -1)
    torch.manual_seed(3)
    a = module.predictive(torch.as_tensor(obs), 10, False).numpy().astype(np.float64)
    torch.manual_seed(3)
    b = module.predictive(torch.as_tensor(moved), 10, False).numpy().astype(np.float64)
    np.testing.assert_allclose(b[..., :2], a[..., :2] @ r.T + shift, atol=2e-4)
    cov = lambda p: np.stack([p[..., 2], p[..., 3], p[..., 3], p[..., 4]], -1).reshape(p.shape[:-1] + (2, 2))  # noqa: E731
    np.testing.assert_allclose(cov(b), r @ cov(a) @ r.T, atol=1e-4)


@torch.no_grad()
def test_predictive_is_law_of_total_variance_with_calibration(module: torch.jit.ScriptModule) -> None:
    obs = torch.as_tensor(walks(5, seed=5))
    torch.manual_seed(9)
    samples = module(obs, 30).numpy().astype(np.float64)
    scale = module.cov_scale.numpy()
    for spread_only in (False, True):
        torch.manual_seed(9)
        pred = module.predictive(obs, 30, spread_only).numpy()
        means, covs = predictive_from_samples(samples, spread_only, scale)
        np.testing.assert_allclose(pred[..., :2], means, atol=1e-4)
        np.testing.assert_allclose(pred[..., 2], covs[..., 0, 0], rtol=1e-3, atol=1e-7)
        np.testing.assert_allclose(pred[..., 3], covs[..., 0, 1], rtol=1e-3, atol=1e-7)
        np.testing.assert_allclose(pred[..., 4], covs[..., 1, 1], rtol=1e-3, atol=1e-7)
    # total variance exceeds the spread of the sample means by the mean predicted covariance
    assert np.all(predictive_from_samples(samples, False)[1][..., 0, 0] > predictive_from_samples(samples, True)[1][..., 0, 0])


def test_runtime_repeats_per_seed_and_checks_its_file(model_file: Path, tmp_path: Path) -> None:
    fc = make_forecaster("lstm", str(model_file), n_samples=16, threads=1)
    obs = walks(7, seed=6)
    m1, c1 = fc.forecast(obs, seed=4)
    m2, c2 = fc.forecast(obs, seed=4)
    m3, _ = fc.forecast(obs, seed=5)
    assert m1.shape == (7, 12, 2) and c1.shape == (7, 12, 2, 2)
    np.testing.assert_array_equal(m1, m2)
    np.testing.assert_array_equal(c1, c2)
    assert not np.array_equal(m1, m3)
    assert np.all(np.linalg.eigvalsh(c1) > 0)
    off = LstmForecaster(model_file, n_samples=16, threads=1, mc_dropout=False)
    np.testing.assert_array_equal(off.forecast(obs, seed=1)[0], off.forecast(obs, seed=2)[0])
    assert fc.forecast(np.zeros((0, 8, 4)), seed=0)[0].shape == (0, 12, 2)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torchscript file")
    with pytest.raises(ConfigError, match="model_path"):
        make_forecaster("lstm", str(bad), 16, 1)


def test_short_training_lowers_the_loss_and_resume_continues_exactly(eth_ucy_dir: Path, tmp_path: Path) -> None:
    tr = load_split(eth_ucy_dir, "zara1", "train").subset(slice(0, 12000, 4))
    va = load_split(eth_ucy_dir, "zara1", "val").subset(slice(0, 3000, 6))
    train_xy, val_xy = canonical_tensors(tr.obs, tr.future), canonical_tensors(va.obs, va.future)
    cfg = TrainConfig(epochs=2, batch=32, hidden=16, embed=16, seed=1)

    def fresh() -> LstmEncoderDecoder:
        torch.manual_seed(cfg.seed)
        return LstmEncoderDecoder(cfg.hidden, cfg.embed, cfg.dropout)

    before = evaluate_loss(fresh(), *val_xy)
    straight = fresh()
    state = train(straight, train_xy, val_xy, cfg, tmp_path / "a", log=lambda s: None)
    assert state.best_val < before - 0.5, (before, state.best_val)
    assert len(state.history) == 2

    # one epoch, then resume to two: the same weights as two epochs straight
    first = fresh()
    train(first, train_xy, val_xy, TrainConfig(**{**cfg.__dict__, "epochs": 1}), tmp_path / "b", log=lambda s: None)
    resumed = fresh()
    st = train(resumed, train_xy, val_xy, cfg, tmp_path / "b", resume=True, log=lambda s: None)
    assert st.epoch == 2
    last_straight = torch.load(tmp_path / "a" / "last.pt", weights_only=False)["model"]
    last_resumed = torch.load(tmp_path / "b" / "last.pt", weights_only=False)["model"]
    for k, v in last_straight.items():
        assert torch.equal(v, last_resumed[k]), k


def test_training_loss_adds_the_squared_error_of_the_mean() -> None:
    gen = torch.Generator().manual_seed(3)
    params = torch.cat([torch.randn(4, 12, 2, generator=gen), torch.tensor([0.5, 0.1, 0.4]).expand(4, 12, 3)], -1)
    target = torch.randn(4, 12, 2, generator=gen)
    sq = ((params[..., 0:2] - target) ** 2).sum(-1).mean()
    nll = gaussian_nll(params, target).mean()
    assert torch.allclose(training_loss(params, target, 0.0), nll)
    assert torch.allclose(training_loss(params, target, 0.0, 2.0), nll + 2.0 * sq)
    assert torch.allclose(training_loss(params, target, 0.0, 2.0, mse_only=True), sq)


def test_mse_warmup_and_weight_average_train_select_and_resume(eth_ucy_dir: Path, tmp_path: Path) -> None:
    tr = load_split(eth_ucy_dir, "zara1", "train").subset(slice(0, 6000, 4))
    va = load_split(eth_ucy_dir, "zara1", "val").subset(slice(0, 3000, 6))
    train_xy, val_xy = canonical_tensors(tr.obs, tr.future), canonical_tensors(va.obs, va.future)
    cfg = TrainConfig(epochs=3, batch=32, hidden=16, embed=16, seed=1, mse_weight=1.0, mse_warmup=1, ema=0.99)

    def fresh() -> LstmEncoderDecoder:
        torch.manual_seed(cfg.seed)
        return LstmEncoderDecoder(cfg.hidden, cfg.embed, cfg.dropout)

    before = evaluate_loss(fresh(), *val_xy)
    straight = fresh()
    state = train(straight, train_xy, val_xy, cfg, tmp_path / "a", log=lambda s: None)
    assert state.best_epoch >= 1  # a warm-up epoch (covariance untrained) is never kept
    assert state.best_val < before - 0.2, (before, state.best_val)
    assert abs(evaluate_loss(straight, *val_xy) - state.best_val) < 1e-5  # the kept weights are the validated ones
    assert all("val_ade" in h and "val_fde" in h for h in state.history)

    first = fresh()
    train(first, train_xy, val_xy, TrainConfig(**{**cfg.__dict__, "epochs": 1}), tmp_path / "b", log=lambda s: None)
    resumed = fresh()
    train(resumed, train_xy, val_xy, cfg, tmp_path / "b", resume=True, log=lambda s: None)
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=False)
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=False)
    for part in ("model", "ema"):
        for k, v in a[part].items():
            assert torch.equal(v, b[part][k]), (part, k)


def test_source_weights_balance_the_sources() -> None:
    sources = np.array(["a"] * 6 + ["b"] * 2 + ["c"])
    assert torch.equal(source_weights(sources, 0.0), torch.ones(9, dtype=torch.float64))
    w = source_weights(sources, 1.0)
    assert [float(w[sources == s].sum()) for s in "abc"] == pytest.approx([1.0, 1.0, 1.0])
    half = source_weights(sources, 0.5)
    assert float(half[0]) == pytest.approx(6 ** -0.5) and float(half[-1]) == 1.0


def test_balanced_training_never_draws_or_validates_a_window_of_weight_zero(tmp_path: Path) -> None:
    obs = walks(256, seed=2)
    future = obs[:, -1:, :2] + 0.52 * np.arange(1, 13)[None, :, None] * obs[:, -1:, 2:] / 1.3
    x, y = canonical_tensors(obs, future.astype(np.float32))
    poisoned = torch.arange(256) % 4 == 0
    y[poisoned] = float("nan")  # a window drawn or validated would make the loss NaN
    weights = torch.where(poisoned, 0.0, 1.0).double()
    cfg = TrainConfig(epochs=2, batch=32, hidden=8, embed=8, seed=3, balance=1.0)
    torch.manual_seed(cfg.seed)
    model = LstmEncoderDecoder(cfg.hidden, cfg.embed, cfg.dropout)
    state = train(model, (x, y), (x, y), cfg, tmp_path, log=lambda s: None, weights=(weights, weights))
    assert all(np.isfinite(h["train_nll"]) and np.isfinite(h["val_nll"]) for h in state.history)
    assert state.best_epoch >= 0
    ones = torch.ones(256, dtype=torch.float64)
    clean = ~poisoned
    assert evaluate_val(model, x[clean], y[clean]) == pytest.approx(evaluate_val(model, x[clean], y[clean], weights=ones[clean]))
    assert evaluate_val(model, x, y, weights=weights) == pytest.approx(evaluate_val(model, x[clean], y[clean]))


def test_train_refuses_a_balance_outside_0_to_1_and_for_the_social_kind(eth_ucy_dir: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    assert coop(["train", "--data", str(eth_ucy_dir), "--fold", "zara1", "--balance", "1.5"]) == 2
    assert "coop train --balance: expected 0 to 1, got 1.5" in capsys.readouterr().err
    assert coop(["train", "--data", str(eth_ucy_dir), "--fold", "zara1", "--kind", "social", "--balance", "0.5"]) == 2
    assert "--balance is for the LSTM" in capsys.readouterr().err
