"""The social forecaster: scene windows from annotation files, neighbour dependence of the model (and the
plain LSTM's independence), TorchScript round trip, the runtime kind, and the ego's scene batch."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import TypeVar

import numpy as np
import pytest
import torch

from ego.config import EgoConfig, FusionConfig
from ego.forecast.registry import make_forecaster
from ego.fusion import padded_backward
from ego.pipeline import EgoPipeline, tick_seed
from ego.pose_registry import PoseRegistry
from ego.training.eth_ucy import cut_windows, read_annotations, windows_from_positions
from ego.training.fold_eval import markdown_table
from ego.training.lstm_model import LstmEncoderDecoder
from ego.training.scene_windows import cut_scene_windows
from ego.training.social_model import SocialEncoderDecoder
from ego.training.train import export_torchscript
from shared.wire import Header, Track, TrackBatch


def walkers(frames: int = 30, n: int = 4, spacing: float = 1.0) -> np.ndarray:
    """(R, 4) rows `frame_id ped_id x y`: `n` pedestrians walking along +x, `spacing` m apart in y."""
    rows = []
    for p in range(n):
        for f in range(frames):
            rows.append((10.0 * f, p + 1.0, 0.5 * f + 0.1 * p, spacing * p))
    return np.array(rows)


def write_rows(path: Path, rows: np.ndarray) -> Path:
    np.savetxt(path, rows, fmt="%.3f", delimiter="\t")
    return path


def scene(p: int = 3, gap: float = 1.0) -> torch.Tensor:
    """(P, 8, 4) states of `p` pedestrians walking along +x at 1.25 m/s, `gap` m apart in y."""
    t = torch.arange(8, dtype=torch.float32) * 0.4
    rows = []
    for i in range(p):
        x = 1.25 * t + 0.3 * i
        y = torch.full_like(t, gap * i) + 0.05 * t * i
        rows.append(torch.stack([x, y, torch.full_like(t, 1.25), torch.full_like(t, 0.05 * i)], -1))
    return torch.stack(rows)


M = TypeVar("M", LstmEncoderDecoder, SocialEncoderDecoder)


def trained_like(model: M) -> M:
    """Weights drawn so that the social path is not silent (gate open, non-trivial attention)."""
    torch.manual_seed(1)
    with torch.no_grad():
        for prm in model.parameters():
            prm.copy_(torch.randn_like(prm) * 0.3)
        if isinstance(model, SocialEncoderDecoder):
            model.gate.fill_(2.0)
            if model.future:
                model.f_gate.fill_(2.0)
    return model.eval()


def test_scene_windows_match_cut_windows_and_mask_missing_steps(tmp_path: Path) -> None:
    rows = walkers(frames=30, n=3)
    # ped 4 appears at frames 5 and 6 only, then at 20..29; ped 5 once, at frame 12 (no velocity: no step)
    extra = [(10.0 * f, 4.0, 0.5 * f, 5.0) for f in (5, 6, *range(20, 30))] + [(120.0, 5.0, 3.0, 3.0)]
    rows = np.vstack([rows, np.array(extra)])
    path = write_rows(tmp_path / "scene.txt", rows)
    ann = read_annotations(path)
    sw = cut_scene_windows(ann, max_neighbours=4)
    plain = windows_from_positions(cut_windows(ann))
    assert len(sw) == len(plain) == 3 * 11  # peds 1-3: 30 frames -> 11 windows each; ped 4: no 20-run
    np.testing.assert_array_equal(sw.windows.obs, plain.obs)
    np.testing.assert_array_equal(sw.windows.future, plain.future)
    assert sw.neighbours.shape == (33, 4, 8, 4) and sw.mask.shape == (33, 4, 8)
    # window of ped 1 starting at frame 0 (row 0): peds 2, 3 fully observed, nearest first; ped 4 at frames
    # 5 and 6: step 5 has no velocity (frame 4 missing), step 6 has one
    m = sw.mask[0]
    assert m[0].all() and m[1].all()
    np.testing.assert_array_equal(m[2], [False] * 6 + [True, False])
    np.testing.assert_allclose(sw.neighbours[0, 2, 6], [3.0, 5.0, 1.25, 0.0], atol=1e-5)
    assert not m[3].any() and not sw.neighbours[0, 3].any()  # nobody else: padded
    np.testing.assert_allclose(sw.neighbours[0, 0, :, 1], 1.0, atol=1e-5)  # ped 2, 1 m away, nearest
    # window starting at frame 5 (row 5): ped 5's single annotation (frame 12) gives no valid step
    assert sw.mask[5].any(-1).sum() == 3


def test_scene_windows_take_neighbours_from_observed_frames_only(tmp_path: Path) -> None:
    rows = walkers(frames=20, n=2)
    ann = read_annotations(write_rows(tmp_path / "a.txt", rows))
    before = cut_scene_windows(ann, 4)
    # move ped 2 everywhere after the 8 observed frames: ped 1's neighbour states must not change
    moved = rows.copy()
    late = (moved[:, 1] == 2.0) & (moved[:, 0] >= 80.0)
    moved[late, 3] += 3.0
    after = cut_scene_windows(read_annotations(write_rows(tmp_path / "b.txt", moved)), 4)
    np.testing.assert_array_equal(before.neighbours[0], after.neighbours[0])
    np.testing.assert_array_equal(before.mask[0], after.mask[0])
    assert not np.array_equal(before.windows.future[1], after.windows.future[1])  # the move was real


def test_plain_lstm_row_does_not_depend_on_the_batch() -> None:
    model = trained_like(LstmEncoderDecoder(hidden=16, embed=16))
    obs = scene(3)
    alone = model.deterministic(obs[:1])
    moved = obs.clone()
    moved[1, :, 1] -= 0.8
    with_others = model.deterministic(moved)
    torch.testing.assert_close(with_others[0], alone[0], rtol=1e-5, atol=1e-5)


def test_social_row_depends_on_near_neighbours_only() -> None:
    model = trained_like(SocialEncoderDecoder(hidden=16, embed=16, social=8, radius=4.0))
    obs = scene(3, gap=1.0)
    far = torch.cat([obs, obs[1:2] + torch.tensor([0.0, 50.0, 0.0, 0.0])])  # a fourth, 50 m away
    base = model.deterministic(far)[0]
    near_moved = far.clone()
    near_moved[1, :, 1] -= 0.5  # neighbour at 1 m comes 0.5 m closer
    assert (model.deterministic(near_moved)[0] - base).abs().max() > 1e-4
    far_moved = far.clone()
    far_moved[3, :, 0] += 7.0  # the far one moves, still far outside the radius
    torch.testing.assert_close(model.deterministic(far_moved)[0], base, rtol=0, atol=1e-6)
    alone = model.deterministic(far[:1])[0]
    assert (alone - base).abs().max() > 1e-4  # and nobody around is not the same as two near neighbours


def test_future_attention_sees_where_a_neighbour_is_heading() -> None:
    plain = SocialEncoderDecoder(hidden=16, embed=16, social=8)
    model = trained_like(SocialEncoderDecoder(hidden=16, embed=16, social=8, future=True))
    assert set(model.state_dict()) - set(plain.state_dict()) == {
        f"f_{n}" for n in ("mlp.weight", "mlp.bias", "key.weight", "key.bias", "value.weight", "value.bias",
                           "query.weight", "query.bias", "nobody", "out.weight", "out.bias", "gate")}
    obs = scene(3, gap=1.0)
    base = model.deterministic(obs)[0]
    # neighbour 1 keeps every position but its last velocity turns it towards row 0: only the constant-velocity
    # extrapolation of the future attention changes (the observed-step attention sees the velocity too, so
    # compare with the future gate shut)
    turned = obs.clone()
    turned[1, -1, 3] = -1.0
    assert (model.deterministic(turned)[0] - base).abs().max() > 1e-4
    with torch.no_grad():
        model.f_gate.fill_(-1e4)  # sigmoid 0: no future context
    shut = model.deterministic(obs)[0]
    shut_turned = model.deterministic(turned)[0]
    with torch.no_grad():
        model.f_gate.fill_(2.0)
    assert (model.deterministic(turned)[0] - base - (shut_turned - shut)).abs().max() > 1e-4
    far = torch.cat([obs, obs[1:2] + torch.tensor([0.0, 50.0, 0.0, 0.0])])
    far_turned = far.clone()
    far_turned[3, -1, 3] = -1.0  # a neighbour outside the radius heads this way: ignored
    torch.testing.assert_close(model.deterministic(far_turned)[0], model.deterministic(far)[0], rtol=0, atol=1e-6)


@pytest.mark.parametrize("future", [False, True])
def test_social_torchscript_round_trip_and_runtime(tmp_path: Path, future: bool) -> None:
    model = trained_like(SocialEncoderDecoder(hidden=16, embed=16, social=8, future=future))
    model.get_buffer("cov_scale").fill_(1.5)
    path = tmp_path / "social_x.pt"
    export_torchscript(model, path)
    loaded = torch.jit.load(str(path))
    obs = scene(4)
    torch.testing.assert_close(loaded.deterministic(obs), model.deterministic(obs))
    torch.manual_seed(3)
    a = loaded(obs, 5)
    torch.manual_seed(3)
    b = model(obs, 5)
    assert a.shape == (4, 5, 12, 5)
    torch.testing.assert_close(a, b)
    torch.manual_seed(3)
    c = loaded.predictive(obs, 5, False)
    torch.manual_seed(3)
    torch.testing.assert_close(c, model.predictive(obs, 5, False))
    # explicit neighbours: the scene's other rows as (W, K, 8, 4) with full masks give the scene's output
    nb = torch.stack([obs[[j for j in range(4) if j != i]] for i in range(4)])
    mask = torch.ones(4, 3, 8, dtype=torch.bool)
    torch.testing.assert_close(loaded.scene_samples(obs, nb, mask, 1, False), loaded.deterministic(obs),
                               rtol=1e-5, atol=1e-5)
    fc = make_forecaster("social", str(path), n_samples=8, threads=1)
    assert fc.name == "social"
    means, covs = fc.forecast(obs.numpy(), seed=2)
    assert means.shape == (4, 12, 2) and covs.shape == (4, 12, 2, 2)
    np.testing.assert_array_equal(fc.forecast(obs.numpy(), seed=2)[0], means)


def test_social_kind_rejects_bad_values(tmp_path: Path) -> None:
    from shared.errors import ConfigError

    with pytest.raises(ConfigError, match="n_samples"):
        make_forecaster("social", __file__, n_samples=0, threads=1)
    with pytest.raises(ConfigError, match="not a loadable TorchScript"):
        make_forecaster("social", __file__, n_samples=4, threads=1)


def test_padded_backward_extends_the_last_run_at_constant_velocity() -> None:
    present = np.array([[True, False, False, True, True], [True] * 5])
    pos = np.arange(5.0)[None, :, None] * np.array([1.0, 0.5])[None, None] + np.zeros((2, 1, 1))
    vel = np.broadcast_to(np.array([2.0, 1.0]), (2, 5, 2)).copy()
    out = padded_backward(present, pos, vel)
    # row 0: the run is columns 3-4; columns 0-2 go back from column 3 at (2, 1) m/s, 0.4 s a step
    np.testing.assert_allclose(out[0, :3, 0:2], [[3.0 - 3 * 0.8, 1.5 - 3 * 0.4], [3.0 - 2 * 0.8, 1.5 - 0.8],
                                                 [3.0 - 0.8, 1.5 - 0.4]])
    np.testing.assert_allclose(out[0, 3:, 0:2], pos[0, 3:])
    np.testing.assert_allclose(out[1, :, 0:2], pos[1])  # a full run is kept as it is


def _batch(k: int, with_second: bool) -> dict[str, TrackBatch]:
    tracks = [Track(1, np.array([0.5, 0.2, 4.0 + 0.4 * k]), np.array([0, 0, 1.0]), 0.01 * np.eye(3), True)]
    if with_second and k >= 5:  # a second pedestrian, 1 m beside the first, seen for 3 ticks: not due
        tracks.append(Track(2, np.array([1.5, 0.2, 4.2 + 0.4 * k]), np.array([0, 0, 1.0]), 0.01 * np.eye(3), True))
    return {"cam2": TrackBatch(Header("cam2", k, 100 + k, 1.0), tracks)}


def test_pipeline_puts_pedestrians_not_due_in_a_social_batch(tmp_path: Path) -> None:
    model = trained_like(SocialEncoderDecoder(hidden=16, embed=16, social=8))
    path = tmp_path / "social_x.pt"
    export_torchscript(model, path)
    cfg = EgoConfig(fusion=FusionConfig(state_uncertainty=False))
    cfg = replace(cfg, budget=replace(cfg.budget, enabled=False))
    means = {}
    for second in (False, True):
        fc = make_forecaster("social", str(path), n_samples=4, threads=1)
        pipe = EgoPipeline(cfg, fc, PoseRegistry("cam2"))
        for k in range(8):
            result = pipe.process_tick(100 + k, _batch(k, second))
        (f,) = result.batch.forecasts  # only the due pedestrian is published
        assert f.gid == 1 or not second
        means[second] = f.means
        if second:
            # what the model got: the due row and the other pedestrian's 3 samples padded backward
            due = np.stack([arr for _, arr in pipe.observed_windows(107)])
            extra = pipe.fusion.scene_rows(107, 8, {1})
            assert len(due) == 1 and extra.shape == (1, 8, 4)
            expect, _ = fc.forecast(np.concatenate([due, extra]).astype(np.float32),
                                    seed=tick_seed(cfg.forecaster.seed, 107), samples=4)
            np.testing.assert_allclose(f.means, expect[0], rtol=1e-6, atol=1e-6)
    assert np.abs(means[True] - means[False]).max() > 1e-4  # the neighbour not due changed the forecast


def test_eval_table_has_social_columns_only_when_every_fold_has_them() -> None:
    def scores(ade: float) -> dict[str, dict[str, float]]:
        g = {"ade": ade, "fde": 2 * ade, "nll": 0.5, "cov1": 0.4, "cov2": 0.86}
        return {"calibrated": g, "raw": g, "spread_only": g, "constant_velocity": g}

    plain = {"zara1": {"windows": 10, "scores": scores(0.4)}, "hotel": {"windows": 5, "scores": scores(0.3)}}
    social = {k: {**v, "social": scores(0.2)} for k, v in plain.items()}
    table = markdown_table(plain, 20)
    assert "Social" not in table
    mixed = markdown_table({"zara1": social["zara1"], "hotel": plain["hotel"]}, 20)
    assert mixed == table  # one fold without its social file: today's table
    rows = markdown_table(social, 20).splitlines()
    head = next(r for r in rows if r.startswith("| scene"))
    avg = next(r for r in rows if r.startswith("| **avg**"))
    assert head.count("|") == avg.count("|") == table.splitlines()[2].count("|") + 4
    assert avg.split("|")[12].strip() == "0.200/0.400"  # the social ADE/FDE averaged over the two folds
