"""One ego tick, the same live and in replay: batches -> ego-frame observations -> fusion -> forecasts."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ego.forecast.base import OBS_STEPS, Forecaster
from ego.fusion import Observation, TrackFusion, observations_from_batch
from ego.pose_registry import PoseRegistry
from shared.config import EgoConfig
from shared.messages import Forecast, ForecastBatch, Header, TrackBatch
from shared.timegrid import STEP_S


def tick_seed(seed: int, tick: int) -> int:
    """The forecaster's seed for one tick: repeatable in replay, different from tick to tick."""
    return (seed * 1_000_003 + tick) % (2**31 - 1)


@dataclass
class TickResult:
    batch: ForecastBatch
    observations: list[Observation]
    timings_ms: dict[str, float] = field(default_factory=dict)
    unknown_pose: list[str] = field(default_factory=list)


class EgoPipeline:
    def __init__(self, cfg: EgoConfig, forecaster: Forecaster, registry: PoseRegistry) -> None:
        self.cfg = cfg
        self.forecaster = forecaster
        self.registry = registry
        max_age_ticks = int(round(cfg.fusion.max_age_s / STEP_S))
        self.fusion = TrackFusion(cfg.camera, cfg.fusion.gate_m, max_age_ticks)
        self.seq = 0

    def process_tick(self, tick: int, batches: dict[str, TrackBatch]) -> TickResult:
        """Fuse the batches of one tick (agent -> its batch for `tick`) and forecast every due track."""
        t0 = time.perf_counter()
        observations: list[Observation] = []
        unknown = []
        for agent in sorted(batches):
            pose = self.registry.get(agent)
            if pose is None:
                unknown.append(agent)  # no pose yet: cannot place its tracks
                continue
            observations += observations_from_batch(batches[agent], pose.R, pose.t, self.cfg.ground_pitch_down_deg)
        self.fusion.step(tick, observations)
        t1 = time.perf_counter()
        due = self.fusion.due(tick, OBS_STEPS)
        forecasts = []
        if due:
            obs = np.stack([arr for _, arr in due]).astype(np.float32)
            means, covs = self.forecaster.forecast(obs, seed=tick_seed(self.cfg.forecaster.seed, tick))
            for (tr, arr), m, c in zip(due, means, covs):
                last = tr.history[tr.last_tick]
                forecasts.append(
                    Forecast(
                        tr.gid, list(last.sources), last.ego_sees and tr.last_tick == tick, tr.last_tick,
                        (tick - tr.last_tick) * STEP_S, arr[-1].astype(float), np.asarray(m, float),
                        np.asarray(c, float),
                    )
                )
        t2 = time.perf_counter()
        inputs = sorted((a, b.header.seq) for a, b in batches.items())
        batch = ForecastBatch(Header(self.cfg.name, self.seq, tick, time.time()), forecasts, self.forecaster.name, inputs)
        self.seq += 1
        return TickResult(batch, observations, {"fuse_ms": (t1 - t0) * 1e3, "forecast_ms": (t2 - t1) * 1e3}, unknown)
