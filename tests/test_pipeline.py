"""EgoPipeline: one tick from batches to forecasts, with the uncertainty of its inputs carried through."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ego.config import EgoConfig, FusionConfig
from ego.forecast.registry import make_forecaster
from ego.fusion import observations_from_batch
from ego.pipeline import EgoPipeline
from ego.pose_registry import PoseRegistry
from ego.window_smoother import propagated_state_cov, smooth_states_and_cov
from shared.wire import Header, Track, TrackBatch


def batches(k: int, cov: float) -> dict[str, TrackBatch]:
    p = np.array([0.5, 0.2, 4.0 + 0.4 * k])  # walking away along the optical axis at 1 m/s
    return {"cam2": TrackBatch(Header("cam2", k, 100 + k, 1.0), [Track(1, p, np.array([0, 0, 1.0]), cov * np.eye(3), True)])}


def run(state_uncertainty: bool, cov: float = 0.01, velocity_uncertainty: bool = True) -> np.ndarray:
    cfg = EgoConfig(fusion=FusionConfig(state_uncertainty=state_uncertainty, velocity_uncertainty=velocity_uncertainty))
    cfg = replace(cfg, budget=replace(cfg.budget, enabled=False))
    pipe = EgoPipeline(cfg, make_forecaster("constant_velocity", None, 1, 1), PoseRegistry("cam2"))
    for k in range(8):
        result = pipe.process_tick(100 + k, batches(k, cov))
    (f,) = result.batch.forecasts
    return f.covs


def test_forecast_covariance_carries_the_state_covariance() -> None:
    without = run(False)
    anchored = run(True, velocity_uncertainty=False)
    # the ego ground covariance of a level camera's (x, z) block of 0.01 I is 0.01 I at every step
    np.testing.assert_allclose(anchored - without, np.broadcast_to(0.01 * np.eye(2), (12, 2, 2)), atol=1e-6)
    # with the smoothed window's velocity uncertainty, the same track's 8 positions through the smoother: its last
    # state's covariance propagated by constant velocity, on top of the anchor's 0.01 I
    pos = np.array([[[0.5, 4.0 + 0.4 * k] for k in range(8)]])
    fc = FusionConfig()
    _, state_cov = smooth_states_and_cov(pos, np.broadcast_to(0.01 * np.eye(2), (1, 8, 2, 2)), np.ones((1, 8), bool),
                                         fc.window_accel_std, maneuver_accel_std=fc.maneuver_noise)
    added = run(True) - without
    np.testing.assert_allclose(added, propagated_state_cov(state_cov, np.array([0.01 * np.eye(2)]))[0], atol=1e-6)
    grows = np.diff(np.linalg.eigvalsh(added)[:, 0])
    assert np.all(grows > 0) and added[-1, 0, 0] > 2 * added[0, 0, 0]


def test_pose_uncertainty_widens_observations_with_distance() -> None:
    b = TrackBatch(Header("cam1", 0, 1, 1.0), [Track(1, np.array([0.0, 0.0, 10.0]), np.zeros(3), 0.0 * np.eye(3), True),
                                              Track(2, np.array([0.0, 0.0, 2.0]), np.zeros(3), 0.0 * np.eye(3), True)])
    far, near = observations_from_batch(b, np.eye(3), np.zeros(3), rot_std_deg=1.0, trans_std_m=0.02)
    s = np.radians(1.0)
    np.testing.assert_allclose(far.cov, (0.02**2 + (10 * s) ** 2) * np.eye(2), atol=1e-12)
    np.testing.assert_allclose(near.cov, (0.02**2 + (2 * s) ** 2) * np.eye(2), atol=1e-12)
    (exact,) = observations_from_batch(TrackBatch(b.header, b.tracks[:1]), np.eye(3), np.zeros(3))
    np.testing.assert_allclose(exact.cov, 0.0, atol=1e-12)  # no pose uncertainty, nothing added

