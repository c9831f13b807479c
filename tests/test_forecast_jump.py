"""The forecast jump (shared/forecast_jump.py) on synthetic forecasts whose answer is known, and in coop inspect."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from shared import keys
from shared.forecast_jump import consecutive_pairs, forecast_jump, pair_displacements
from shared.recording import Recorder
from shared.timegrid import PRED_STEPS, STEP_S
from shared.wire import Forecast, ForecastBatch, Header, encode

K = np.arange(1, PRED_STEPS + 1)[:, None] * STEP_S  # (12, 1) s ahead


def cv_forecast(gid: int, obs_tick: int, p: np.ndarray, v: np.ndarray) -> Forecast:
    """A constant-velocity forecast from position p (2,) m and velocity v (2,) m/s."""
    return Forecast(gid, ["cam1"], True, obs_tick, 0.0, np.concatenate([p, v]), p + K * v,
                    np.broadcast_to(0.1 * np.eye(2), (PRED_STEPS, 2, 2)).copy())


def batch(tick: int, forecasts: list[Forecast], sender: str = "ego1") -> ForecastBatch:
    return ForecastBatch(Header(sender, tick, tick, 0.0), forecasts, "constant_velocity")


def test_a_steady_walker_forecast_jumps_by_its_own_motion_and_is_never_revised() -> None:
    v = np.array([1.0, 0.5])
    bs = [batch(t, [cv_forecast(1, t, v * t * STEP_S, v)]) for t in range(10)]
    s = forecast_jump(bs)
    step = float(np.linalg.norm(v)) * STEP_S
    assert s.pairs == 9
    np.testing.assert_allclose(s.jump, step, atol=1e-12)  # every horizon, median/p90/max
    np.testing.assert_allclose(s.motion, step, atol=1e-12)
    np.testing.assert_allclose(s.revision, 0.0, atol=1e-12)


def test_a_velocity_that_flips_moves_the_far_horizon_most() -> None:
    # the velocity estimate alternates between +0.2 and -0.2 m/s across a standing pedestrian: the mean at
    # +k * 0.4 s moves by 0.4 m/s * k * 0.4 s, the same instant's forecast is revised by as much
    bs = [batch(t, [cv_forecast(3, t, np.zeros(2), np.array([0.2 if t % 2 else -0.2, 0.0]))]) for t in range(6)]
    s = forecast_jump(bs)
    np.testing.assert_allclose(s.jump[:, 0], 0.4 * K[:, 0], atol=1e-12)
    np.testing.assert_allclose(s.motion, 0.0, atol=1e-12)
    # revision of tick t + k: |v1 (k - 1) - v0 k| * 0.4 = 0.2 * (2k - 1) * 0.4 for alternating signs
    np.testing.assert_allclose(s.revision[:, 0], 0.2 * (2 * np.arange(1, 13) - 1) * STEP_S, atol=1e-12)


def test_pairs_need_consecutive_obs_ticks_of_one_gid_and_sender_and_count_each_obs_tick_once() -> None:
    v = np.array([1.0, 0.0])
    f = {t: cv_forecast(1, t, v * t * STEP_S, v) for t in range(6)}
    items = [
        ("ego1", 0, f[0]), ("ego1", 1, f[1]),
        ("ego1", 2, cv_forecast(1, 1, np.array([50.0, 0.0]), v)),  # a stale re-forecast from obs_tick 1: ignored
        ("ego1", 4, f[3]),  # obs_tick 2 missing: no pair (1, 3)
        ("ego1", 5, f[4]),
        ("ego2", 5, cv_forecast(1, 5, np.array([9.0, 9.0]), v)),  # another ego's gid 1 is another track
        ("ego1", 1, cv_forecast(2, 1, np.zeros(2), v)),  # gid 2 has one forecast only
    ]
    m0, m1, s0, s1 = consecutive_pairs(items)
    assert len(m0) == 2
    jump, revision, motion = pair_displacements(m0, m1, s0, s1)
    np.testing.assert_allclose(jump, STEP_S, atol=1e-12)
    np.testing.assert_allclose(motion, STEP_S, atol=1e-12)


def test_no_pairs_give_nan_and_inspect_reports_none() -> None:
    s = forecast_jump([batch(0, [cv_forecast(1, 0, np.zeros(2), np.ones(2))])])
    assert s.pairs == 0 and np.isnan(s.jump).all() and s.as_dict()["motion_m"] == {"median": None, "p90": None, "max": None}


def test_inspect_prints_the_jump_of_a_recording(tmp_path: Path) -> None:
    v = np.array([0.0, 1.5])
    rec = Recorder(tmp_path, prefix="jump")
    topic = keys.forecasts("site", "ego1")
    for t in range(5):
        rec.write(topic, encode(batch(t, [cv_forecast(4, t, v * t * STEP_S, v)])), log_time_ns=t * 400_000_000)
    rec.close()
    assert rec.path is not None
    out = subprocess.run([sys.executable, "-m", "shared.cli", "inspect", str(rec.path), "--json"],
                         capture_output=True, text=True, check=True).stdout
    j = json.loads(out)["forecast_jump"]
    assert j["pairs"] == 4 and j["horizons"][-1]["horizon_s"] == 4.8
    assert j["horizons"][-1]["jump_m"]["median"] == 0.6 and j["horizons"][-1]["revision_m"]["p90"] == 0.0
    text = subprocess.run([sys.executable, "-m", "shared.cli", "inspect", str(rec.path)],
                          capture_output=True, text=True, check=True).stdout
    assert "forecast jump over 4 pairs" in text and "jump median" in text
