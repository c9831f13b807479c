"""Online self-calibration (ego/forecast/online_calibration.py): ACI on the radius under a shift of scene."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest

from ego.cli.eval import coverage_arg, run_online
from ego.forecast.online_calibration import OnlineCalibration, PendingForecasts, aci_update
from ego.forecast.regions import gaussian_radii
from shared.errors import ConfigError

TARGETS = (0.90, 0.95)


def test_aci_update_moves_the_log_scale_by_gamma_times_miss_minus_alpha_and_clips() -> None:
    s = aci_update(np.zeros((12, 2)), np.array([0, 0, 3]), np.array([[True, False], [True, True], [False, False]]),
                   np.array([0.1, 0.05]), 0.01, 2.0)
    np.testing.assert_allclose(s[0], [0.01 * (0.9 + 0.9), 0.01 * (-0.05 + 0.95)])
    np.testing.assert_allclose(s[3], [-0.001, -0.0005])
    assert np.all(s[[1, 2, *range(4, 12)]] == 0)
    assert aci_update(np.full((12, 2), 1.99), np.array([5]), np.array([[True, True]]), np.array([0.1, 0.05]), 1.0,
                      2.0)[5].tolist() == [2.0, 2.0]


def stream(cal: OnlineCalibration, sigma: np.ndarray, peds: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Feeds `cal` len(sigma) ticks: each tick every pedestrian is forecast (mean off the truth by a
    Gaussian error of sd sigma[t] m, published covariance I) and its truth checks the forecasts before.
    Returns the hits and checks (per step and target) counted over the second half."""
    rng = np.random.default_rng(seed)
    T = len(sigma)
    truth = rng.normal(size=(peds, T + 13, 2)).cumsum(1) * 0.3
    half = None
    for t in range(T):
        if t == T // 2:
            half = (cal.hits.copy(), cal.checks.copy())
        cal.observe(t, {g: truth[g, t] for g in range(peds)}, set(range(peds)))
        for g in range(peds):
            means = truth[g, t + 1: t + 13] + rng.normal(size=(12, 2)) * sigma[t]
            cal.publish(g, t, means, np.tile(np.eye(2), (12, 1, 1)))
    assert half is not None
    return cal.hits - half[0], cal.checks - half[1]


def test_aci_holds_the_target_coverage_after_a_shift_the_static_radii_miss() -> None:
    # the offline radii are right for errors of sd 1 m; after the first 100 ticks the scene shifts to sd 1.8 m
    sigma = np.concatenate([np.full(100, 1.0), np.full(700, 1.8)])
    base = gaussian_radii(TARGETS)
    static_hits, checks = stream(OnlineCalibration(base, TARGETS, adapt=False), sigma, 20, 4)
    online = OnlineCalibration(base, TARGETS, gamma=0.005)
    online_hits, checks2 = stream(online, sigma, 20, 4)
    assert (checks == checks2).all() and checks.min() > 5000
    static_cov = static_hits.sum(0) / checks.sum()
    online_cov = online_hits.sum(0) / checks.sum()
    want = 1 - np.exp(-0.5 * base[0] ** 2 / 1.8**2)  # what the unscaled radii hold of sd 1.8 m errors
    np.testing.assert_allclose(static_cov, want, atol=0.01)
    assert np.all(static_cov < np.array(TARGETS) - 0.15)
    assert np.all(np.abs(online_cov - np.array(TARGETS)) < 0.01), online_cov
    np.testing.assert_allclose(online.scales(), 1.8, rtol=0.2)  # the radii grew as the errors did


def test_same_stream_same_state() -> None:
    sigma = np.full(60, 1.3)
    a, b = OnlineCalibration(gaussian_radii(TARGETS), TARGETS), OnlineCalibration(gaussian_radii(TARGETS), TARGETS)
    stream(a, sigma, 5, 9)
    stream(b, sigma, 5, 9)
    assert a.updates == b.updates > 0 and np.array_equal(a.log_scale, b.log_scale)


def test_pending_forecasts_are_bounded_and_forget_ended_tracks() -> None:
    p = PendingForecasts(limit=30)
    z, c, r = np.zeros((12, 2)), np.tile(np.eye(2), (12, 1, 1)), np.ones((12, 2))
    for t in range(10):
        for g in range(5):
            p.add(g, t, z, c, r)
    # a limit of 30 forecasts keeps 2 tracks' rings of 12 (limit // 12 tracks): a new track pushes out the one
    # whose newest forecast is oldest, so of 5 tracks forecast every tick the last two forecast are left
    assert len(p.rows) == 2 and p.keys() == [(3, 9), (4, 9)]
    p = PendingForecasts(limit=120)
    for t in range(4, 10):
        for g in range(5):
            p.add(g, t, z, c, r)
    p.forget({0, 1})
    assert {k[0] for k in p.keys()} == {0, 1} and len(p.keys()) == 12
    steps, misses = p.check(10, {0: np.array([0.5, 0.0]), 1: np.array([3.0, 0.0])})
    # tick 10 checks the forecasts of ticks 4..9 at steps 6..1 (index 5..0); gid 1's truth is outside radius 1
    assert sorted(steps.tolist()) == sorted([5, 4, 3, 2, 1, 0] * 2)
    assert misses[:6].sum() == 0 and misses[6:].all()
    p.check(4 + 12, {})
    assert min(k[1] for k in p.keys()) == 5  # a forecast whose last step has passed is dropped
    p.check(9 + 12, {})
    assert p.keys() == [] and p.rows == {}  # and a track left without any


def test_streamed_scene_adapts_where_the_static_radii_are_off() -> None:
    """`coop eval --online`'s streaming (ego/training/online_eval.py) on a synthetic scene: walkers whose
    velocity wanders by 0.3 m/s a tick, forecast by constant velocity with a covariance far too small."""
    from ego.forecast.constant_velocity import ConstantVelocityForecaster
    from ego.training.online_eval import stream_scene

    rng = np.random.default_rng(11)
    rows = []
    for ped in range(12):
        start = int(rng.integers(0, 40))
        v = rng.normal(size=2)
        p = rng.normal(size=2) * 5
        for t in range(start, start + 150):
            v = v + rng.normal(size=2) * 0.3
            p = p + v * 0.4
            rows.append((10.0 * t, ped, *p))
    cv = ConstantVelocityForecaster(np.tile(0.01 * np.eye(2), (12, 1, 1)) * np.arange(1, 13)[:, None, None])
    s = stream_scene(cv, np.array(rows), gaussian_radii(TARGETS), TARGETS, 0.02, 2.3, warmup_s=20.0)
    assert s.checks > 5000 and s.windows > 500 and s.ade > 0.3
    assert np.all(s.coverage["static"] < 0.5)  # the covariance is much too small
    assert np.all(np.abs(s.coverage["online"] - np.array(TARGETS)) < 0.03), s.coverage


def test_pending_forecasts_evict_as_their_rule_says_under_churn() -> None:
    # more tracks than rows, forecasts of coasting tracks (older obs_ticks) among them, and checks expiring slots:
    # after every operation the tracks kept are those a plain model of the rule keeps
    rng = np.random.default_rng(5)
    p = PendingForecasts(limit=12 * 16)
    model: dict[int, set[int]] = {}  # gid -> obs_ticks kept
    z, c, r = np.zeros((12, 2)), np.tile(np.eye(2), (12, 1, 1)), np.ones((12, 2))
    for tick in range(3, 43):
        for g in rng.choice(60, 25, replace=False).tolist():
            t = tick - int(rng.integers(0, 3))
            if g not in model and len(model) == 16:
                del model[min(model, key=lambda h: (max(model[h]), h))]
            model.setdefault(g, set()).add(t)
            model[g] = {u for u in model[g] if u % 12 != t % 12 or u == t}  # the ring's slot is overwritten
            p.add(g, t, z, c, r)
            assert set(p.rows) == set(model)
        p.check(tick + 1, {})
        model = {g: {u for u in ts if u + 12 > tick + 1} for g, ts in model.items()}
        model = {g: ts for g, ts in model.items() if ts}
        assert set(p.rows) == set(model) and p.keys() == sorted((g, u) for g, ts in model.items() for u in ts)


def test_eval_online_targets_take_fractions_and_sigma_levels() -> None:
    assert coverage_arg("0.9") == 0.9
    assert math.isclose(coverage_arg("1s"), 0.39346934, abs_tol=1e-8)
    assert math.isclose(coverage_arg("3s"), 0.988891003, abs_tol=1e-8)
    with pytest.raises(argparse.ArgumentTypeError, match="2s"):
        coverage_arg("two")


def test_eval_online_refuses_bad_targets_before_reading_data(tmp_path: Path) -> None:
    args = argparse.Namespace(gamma=0.02, targets=[0.9, 1.5], models_dir=tmp_path, data=tmp_path)
    with pytest.raises(ConfigError, match="--targets 0.9 1.5: expected 1 to 8 different fractions"):
        run_online(args, ["eth"])


def pending_state(p: PendingForecasts) -> tuple[object, ...]:
    return (dict(p.rows), list(p.free), p.obs.tobytes(), p.newest.tobytes(), p.gid.tobytes(), p.means.tobytes(),
            p.covs.tobytes(), p.radii.tobytes(), p.obs.shape)


def test_a_ticks_forecasts_kept_at_once_as_one_by_one() -> None:
    # add_many (one tick's forecasts) leaves every array, the rows and the free list exactly as add in turn:
    # growing from empty, tracks already kept, coasting ones (older obs_ticks), evictions once the rows run out
    # (then it adds one by one), a gid twice
    rng = np.random.default_rng(8)
    together, one_by_one = PendingForecasts(limit=12 * 40), PendingForecasts(limit=12 * 40)
    for tick in range(5, 45):
        n = int(rng.integers(0, 30)) if tick < 30 else int(rng.integers(35, 60))
        gids = rng.choice(200 if tick < 40 else 12, n, replace=tick >= 40).tolist()
        ticks = [tick - int(rng.integers(0, 3)) for _ in gids]
        means, covs = rng.normal(size=(n, 12, 2)), rng.normal(size=(n, 12, 2, 2))
        radii = rng.uniform(1, 3, (12, 2))
        together.add_many(gids, ticks, means, covs, radii)
        for i, (g, t) in enumerate(zip(gids, ticks, strict=True)):
            one_by_one.add(g, t, means[i], covs[i], radii)
        assert pending_state(together) == pending_state(one_by_one), tick
        truths = {g: rng.normal(size=2) for g in rng.choice(200, 50).tolist()}
        a, b = together.check(tick + 1, truths), one_by_one.check(tick + 1, truths)
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert len(one_by_one.obs) == 40  # the rows ran out: evictions were exercised
