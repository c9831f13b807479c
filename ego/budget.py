"""The ego's time budget per tick: what it gives up, in order, when the due forecasts would not fit.

A tick's work is fusion, then the forecaster over every due track (P tracks x N Monte Carlo samples for a
sampling forecaster), then the output (encoding and publishing one Forecast per track). The budget keeps a
cost model of the last two from measurements (milliseconds per track-sample and per output forecast: the
median of the last COST_WINDOW calls, so one stall of the machine does not degrade the ticks after it) and, when fusion + forecasts + output would exceed `tick_budget_ms` (divided by the clock's speed when a
simulated clock runs faster than real time):

1. lowers the samples per track, down to `min_samples` (the mean stays, the covariance gets noisier);
2. then forecasts only the tracks that matter most: those the ego camera does not see (cooperation is the
   point of the system), nearest to the ego first, then the ones it sees, nearest first. At least
   `min_tracks` are always forecast. The others get no forecast this tick (they are still fused and come
   back as soon as there is time).

The live ego also gives each tick a deadline: its forecasts must be out before the next tick begins, so
time the main thread spent on other work (validating the agents' batches, recording) comes off the budget
and the ego never drifts behind the grid.

The decision of every tick is a `BudgetPlan`; a ForecastBatch names reduced samples in its `model`
("lstm@12"), and `BudgetPlan.from_batch` reads a recorded batch's plan back, so a replay can apply exactly
what the live ego did instead of re-planning on another machine's timings.
"""

from __future__ import annotations

import math
import statistics
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from ego.config import BudgetConfig
from ego.forecast.base import Forecaster
from shared.timegrid import OBS_STEPS, STEP_S
from shared.wire import Forecast, ForecastBatch, Header, encode

PROBE_TRACKS = 16
COST_WINDOW = 9


@dataclass(frozen=True)
class BudgetPlan:
    """What one tick forecasts: `samples` per track (None: the forecaster's own setting) for the tracks
    `gids` (None: every due track)."""

    samples: int | None = None
    gids: frozenset[int] | None = None

    @staticmethod
    def from_batch(batch: ForecastBatch) -> BudgetPlan:
        """The plan a recorded ForecastBatch was made with: its tracks, and the samples its model names."""
        samples = None
        if "@" in batch.model:
            tail = batch.model.rsplit("@", 1)[1]
            samples = int(tail) if tail.isdigit() and int(tail) > 0 else None
        return BudgetPlan(samples, frozenset(f.gid for f in batch.forecasts))


@dataclass(frozen=True)
class BudgetDecision:
    """How one tick was served: `samples` of `full_samples` per track (both 1 for a forecaster without
    samples), `forecast` of `due` tracks, the budget and the cost the plan expected (ms)."""

    samples: int
    full_samples: int
    due: int
    forecast: int
    budget_ms: float
    expected_ms: float

    @property
    def degraded(self) -> bool:
        return self.samples < self.full_samples or self.forecast < self.due

    def describe(self) -> str:
        """One line for the health status, e.g. 'degraded: 10/50 samples, 340/1000 tracks (budget 250 ms)'."""
        return (f"degraded: {self.samples}/{self.full_samples} samples, {self.forecast}/{self.due} tracks "
                f"(budget {self.budget_ms:.0f} ms)")


class ForecastBudget:
    """Cost model (measured) and planner of one ego's ticks; see the module docstring for the policy."""

    def __init__(self, cfg: BudgetConfig, forecaster: Forecaster, clock_speed: float = 1.0) -> None:
        self.cfg = cfg
        self.forecaster = forecaster
        # the budget is wall time at the real clock; a simulated clock k times faster has k times shorter ticks
        self.budget_ms = cfg.tick_budget_ms / clock_speed
        self.full_samples = forecaster.samples  # None: a forecaster without samples
        # recent costs in ms: forecaster per track-sample (per track without samples), output per forecast
        self.unit_costs: deque[float] = deque(maxlen=COST_WINDOW)
        self.output_costs: deque[float] = deque(maxlen=COST_WINDOW)
        if cfg.enabled:
            self.calibrate()

    @property
    def unit_ms(self) -> float:
        return statistics.median(self.unit_costs) if self.unit_costs else 0.0

    @property
    def output_ms(self) -> float:
        return statistics.median(self.output_costs) if self.output_costs else 0.0

    def _units(self, tracks: int, samples: int | None) -> int:
        return tracks * (samples or 1)

    def calibrate(self) -> None:
        """A first cost model from probe calls of PROBE_TRACKS tracks and one probe encode."""
        rng = np.random.default_rng(0)
        obs = np.zeros((PROBE_TRACKS, OBS_STEPS, 4), np.float32)
        obs[:, :, 2] = 1.0 + 0.1 * rng.standard_normal((PROBE_TRACKS, 1))
        obs[:, :, 0] = np.cumsum(obs[:, :, 2], axis=1) * STEP_S
        for _ in range(2):  # warm-up: lazy initialisation, TorchScript's profiling runs
            means, covs = self.forecaster.forecast(obs, seed=0, samples=self.full_samples)
        for _ in range(3):
            t0 = time.perf_counter()
            self.forecaster.forecast(obs, seed=0, samples=self.full_samples)
            self.observe_forecast(PROBE_TRACKS, self.full_samples, (time.perf_counter() - t0) * 1e3)
        probe = ForecastBatch(Header("probe", 0, 1, 0.0), [
            Forecast(i, ["probe"], False, 1, 0.0, obs[i, -1].astype(float), np.asarray(means[i], float),
                     np.asarray(covs[i], float)) for i in range(PROBE_TRACKS)], "probe")
        t1 = time.perf_counter()
        encode(probe)
        self.observe_output(PROBE_TRACKS, (time.perf_counter() - t1) * 1e3)

    def observe_forecast(self, tracks: int, samples: int | None, ms: float) -> None:
        """One forecaster call of `tracks` x `samples` took `ms`. (The per-call overhead is not modelled
        apart: small calls overstate the rate, which errs on the side of keeping the tick.)"""
        if tracks > 0:
            self.unit_costs.append(ms / self._units(tracks, samples))

    def observe_output(self, forecasts: int, ms: float) -> None:
        """Encoding and publishing `forecasts` forecasts took `ms` (the daemon measures it)."""
        if forecasts > 0:
            self.output_costs.append(ms / forecasts)

    def expected_ms(self, tracks: int, samples: int | None) -> float:
        return self.unit_ms * self._units(tracks, samples) + self.output_ms * tracks

    def plan(self, due: int, spent_ms: float, until_deadline_ms: float | None = None) -> tuple[int | None, int]:
        """(samples per track, how many tracks) for `due` tracks with `spent_ms` of the tick already gone,
        and `until_deadline_ms` left before the tick's output must be out (None: no deadline)."""
        full = self.full_samples
        if not self.cfg.enabled or due == 0:
            return full, due
        left = self.budget_ms - spent_ms
        if until_deadline_ms is not None:
            left = min(left, until_deadline_ms)
        if self.expected_ms(due, full) <= left:
            return full, due
        per_track = left / due - self.output_ms
        if full is not None and self.unit_ms > 0:
            n = min(full, math.floor(per_track / self.unit_ms))
            if n >= self.cfg.min_samples:
                return n, due
        samples = None if full is None else min(self.cfg.min_samples, full)
        cost = self.unit_ms * (samples or 1) + self.output_ms
        fit = math.floor(left / cost) if cost > 0 else due
        return samples, max(min(due, self.cfg.min_tracks), min(due, fit))


def priority_order(ego_sees: list[bool], positions: np.ndarray, gids: list[int]) -> list[int]:
    """Indices of tracks, most important first: hidden from the ego before seen by it, then nearest to the
    ego camera (the origin of the ego ground frame), then by gid. positions: (P, 2) metres, ego ground."""
    dist = np.linalg.norm(np.asarray(positions, float).reshape(-1, 2), axis=1) if len(gids) else np.zeros(0)
    return sorted(range(len(gids)), key=lambda i: (ego_sees[i], float(dist[i]), gids[i]))
