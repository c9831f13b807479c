"""The ego's tick budget: fewer MC samples first, then hidden and near pedestrians first, with the real
TorchScript LSTM in EgoPipeline.process_tick; its plan read back from the batch replays the tick exactly.
(A live coop-ego reporting its degradation in health: tests/test_faults.py, the skewed-clocks test.)"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from ego.budget import BudgetPlan, ForecastBudget, priority_order
from ego.config import BudgetConfig, EgoConfig, ForecasterConfig
from ego.forecast.lstm_runtime import LstmForecaster
from ego.forecast.registry import MODELS_DIR
from ego.inbox import FairInbox
from ego.pipeline import EgoPipeline, TickResult
from ego.pose_registry import PoseEntry, PoseRegistry
from shared.wire import Header, Track, TrackBatch

MODEL = MODELS_DIR / "default.pt" if (MODELS_DIR / "default.pt").is_file() else MODELS_DIR / "zara1.pt"


def planner(unit_ms: float, output_ms: float, budget_ms: float = 100.0, **kw: int) -> ForecastBudget:
    """The planner of a 50-sample LSTM with its measured costs replaced by round figures."""
    b = ForecastBudget(BudgetConfig(enabled=False), LstmForecaster(MODEL, n_samples=50, threads=1))
    b.cfg = BudgetConfig(True, budget_ms, kw.get("min_samples", 10), kw.get("min_tracks", 4))
    b.budget_ms = budget_ms
    b.unit_costs.append(unit_ms)
    b.output_costs.append(output_ms)
    return b


def test_plan_keeps_everything_that_fits() -> None:
    assert planner(0.01, 0.1).plan(10, spent_ms=5.0) == (50, 10)  # 10 x (50 x 0.01 + 0.1) = 6 ms


def test_plan_lowers_samples_first() -> None:
    samples, tracks = planner(0.01, 0.1).plan(200, spent_ms=0.0)  # full would be 200 x 0.6 = 120 ms
    assert samples is not None and tracks == 200 and 10 <= samples < 50
    assert 200 * (samples * 0.01 + 0.1) <= 100.0


def test_plan_then_drops_tracks_down_to_min_tracks() -> None:
    assert planner(0.01, 0.1).plan(1000, spent_ms=0.0) == (10, 500)  # 1000 x 0.2 ms > 100 ms at min samples
    assert planner(0.01, 0.1).plan(1000, spent_ms=0.0, until_deadline_ms=20.0) == (10, 100)
    assert planner(0.01, 0.1, min_tracks=4).plan(1000, spent_ms=150.0) == (10, 4)  # nothing left: the floor


def test_priority_hidden_then_near() -> None:
    ego_sees = [True, False, False, True, False]
    pos = np.array([[1.0, 0.0], [9.0, 0.0], [2.0, 0.0], [0.5, 0.0], [2.0, 0.0]])
    assert priority_order(ego_sees, pos, [10, 11, 12, 13, 14]) == [2, 4, 1, 3, 0]


def walking_batches(agent: str, n: int, tick: int, offset: float) -> TrackBatch:
    tracks = [Track(i, np.array([offset + 1.5 * i, 0.0, 2.0 + 0.5 * i + 0.4 * tick * 0.3]),
                    np.array([0.0, 0.0, 0.3]), None, True) for i in range(n)]
    return TrackBatch(Header(agent, tick, tick, 0.0), tracks)


def pipeline(budget: BudgetConfig, samples: int = 50) -> EgoPipeline:
    cfg = replace(EgoConfig(), budget=budget, forecaster=ForecasterConfig("lstm", str(MODEL), samples, 1))
    reg = PoseRegistry("cam2")
    reg.set("cam1", PoseEntry(np.eye(3), np.array([-30.0, 0.0, 0.0]), "configured"), persist=False)
    return EgoPipeline(cfg, LstmForecaster(MODEL, n_samples=samples, threads=1), reg)


def run_ticks(p: EgoPipeline, n_ego: int, n_other: int, ticks: int = 9, **kw: object) -> TickResult:
    result = None
    for k in range(ticks):
        batches = {"cam2": walking_batches("cam2", n_ego, k, 0.0), "cam1": walking_batches("cam1", n_other, k, 0.0)}
        result = p.process_tick(k, batches, **kw)  # type: ignore[arg-type]
    assert result is not None
    return result


def test_generous_budget_forecasts_everything_with_every_sample() -> None:
    r = run_ticks(pipeline(BudgetConfig(tick_budget_ms=60000.0)), 5, 5)
    assert r.budget is not None and not r.budget.degraded
    assert len(r.batch.forecasts) == 10 and r.batch.model == "lstm"


def test_tight_budget_degrades_samples_then_keeps_hidden_near_tracks() -> None:
    p = pipeline(BudgetConfig(tick_budget_ms=1.0, min_samples=5, min_tracks=6))
    r = run_ticks(p, 20, 20)
    d = r.budget
    assert d is not None and d.degraded and d.samples == 5 and d.due == 40 and d.forecast == 6
    assert r.batch.model == "lstm@5"
    kept = r.batch.forecasts
    assert all(not f.ego_sees for f in kept)  # cam1's pedestrians are hidden from the ego: they go first
    hidden = [(tr, arr) for tr, arr in p.observed_windows(8) if not tr.history[tr.last_tick].ego_sees]
    hidden.sort(key=lambda d: float(np.linalg.norm(d[1][-1, :2])))  # nearest by where the forecasts start from
    # a published state holds the fused position the cameras saw (the window's last position may lag it)
    nearest = sorted(float(np.linalg.norm(tr.history[tr.last_tick].position)) for tr, _ in hidden[:6])
    assert sorted(float(np.linalg.norm(f.state[:2])) for f in kept) == pytest.approx(nearest)
    assert "5/50 samples, 6/40 tracks" in d.describe()


def test_recorded_plan_replays_the_degraded_tick_exactly() -> None:
    live = pipeline(BudgetConfig(tick_budget_ms=1.0, min_samples=5, min_tracks=6))
    r = run_ticks(live, 20, 20)
    plan = BudgetPlan.from_batch(r.batch)
    assert plan.samples == 5 and plan.gids == {f.gid for f in r.batch.forecasts}
    again = pipeline(BudgetConfig(tick_budget_ms=60000.0))  # another machine: it would not degrade
    for k in range(8):
        again.process_tick(k, {"cam2": walking_batches("cam2", 20, k, 0.0), "cam1": walking_batches("cam1", 20, k, 0.0)})
    r2 = again.process_tick(8, {"cam2": walking_batches("cam2", 20, 8, 0.0),
                                "cam1": walking_batches("cam1", 20, 8, 0.0)}, plan=plan)
    assert r2.batch.model == r.batch.model
    assert [f.gid for f in r2.batch.forecasts] == [f.gid for f in r.batch.forecasts]
    for a, b in zip(r.batch.forecasts, r2.batch.forecasts):
        np.testing.assert_array_equal(a.means, b.means)
        np.testing.assert_array_equal(a.covs, b.covs)


def test_deadline_in_the_past_keeps_min_tracks() -> None:
    r = run_ticks(pipeline(BudgetConfig(tick_budget_ms=60000.0, min_tracks=3)), 10, 10,
                  deadline=time.perf_counter() - 1.0)
    assert r.budget is not None and r.budget.forecast == 3


def test_fair_inbox_serves_lanes_in_turn_and_bounds_each() -> None:
    box: FairInbox[int] = FairInbox(["cam1", "cam2", "other"], capacity=100, capacity_bytes=1000)
    for i in range(500):
        box.put("other", i, 5)  # a flood: only its own lane overflows
    box.put("cam1", 1001, 10)
    box.put("cam2", 2001, 10)
    order = [box.get(0.1) for _ in range(4)]
    assert {x for x in order[:3] if x} >= {("cam1", 1001), ("cam2", 2001)}
    assert box.dropped["other"] == 400 and not box.dropped["cam1"]
    assert box.backlog()["other"] == 98
    assert not box.put("cam1", 1, 2000)  # larger than a lane: refused, counted
    assert box.get(0.01) is not None
    assert FairInbox(["a"], 1).get(0.01) is None
    box2: FairInbox[int] = FairInbox(["cam1", "junk"], capacity=100)
    for i in range(5):
        box2.put("junk", i)
    box2.put("cam1", 7)
    assert box2.get(0.1, demoted={"junk"}) == ("cam1", 7)  # a demoted lane waits for the others
    assert box2.get(0.1, demoted={"junk"}) == ("junk", 0)  # ... and takes what time is left
    assert box2.clear("junk") == 4 and len(box2) == 0
