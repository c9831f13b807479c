"""The real ego pipeline over a recording, for a chosen set of cameras, and its forecasts matched to the truth.

`run_ego` feeds each tick's batches of the cameras in `feed` through `EgoPipeline.process_tick` (pose
registry -> transform -> association -> forecaster), exactly as coop-ego does live, and keeps every
forecast with the 8 fused input states it was made from (read back from the pipeline's fusion state) and
the camera each of those states came from. `match_forecasts` says which pedestrian each forecast is about.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import linear_sum_assignment

from ego.config import (
    BudgetConfig,
    EgoConfig,
    EgoRecordingConfig,
    ForecasterConfig,
    FusionConfig,
    PoseFromTracksConfig,
)
from ego.experiments.sim_recording import SimRun
from ego.forecast.base import Forecaster
from ego.pipeline import EgoPipeline
from ego.pose_registry import PoseEntry, PoseRegistry
from shared.timegrid import OBS_STEPS
from shared.wire import Forecast


@dataclass
class ForecastRecord:
    """One forecast of one global track at one tick, ego ground frame.

    history (8, 4) {x, y, u, v} the fused input; sources (8,) the camera of each input state ("" where the
    fusion filled a missing tick by interpolation); means
    (12, 2) m and covs (12, 2, 2) m^2 for ticks obs_tick + 1 ... obs_tick + 12; age_ticks = tick - obs_tick.
    """

    tick: int
    forecast: Forecast
    history: np.ndarray
    sources: list[str]

    @property
    def age_ticks(self) -> int:
        return self.tick - self.forecast.obs_tick


def ego_config(site: str, ego: str, agents: list[str], forecaster: str, pitch_down_deg: float = 0.0,
               max_age_s: float = 2.0, seed: int = 7, fusion_window: FusionConfig | None = None) -> EgoConfig:
    """An EgoConfig for offline runs: no bus, no recording, no tick budget (which would trade samples and
    tracks for wall time, and make the results depend on the machine's load), and no poses from co-observed
    pedestrians (the runs are given their poses, and the report's own section measures those from tracks);
    `forecaster` is the kind (the instance is passed); `fusion_window` the FusionConfig the observed windows
    are built with (`SuiteConfig.fusion_window`; None: the defaults), `max_age_s` put on it."""
    fusion = replace(fusion_window or FusionConfig(), max_age_s=max_age_s)
    return EgoConfig(
        site=site, name="ego", camera=ego, agents=sorted(set(agents) | {ego}), ground_pitch_down_deg=pitch_down_deg,
        forecaster=ForecasterConfig(kind="lstm" if forecaster == "lstm" else "constant_velocity", seed=seed),
        fusion=fusion, recording=EgoRecordingConfig(enabled=False),
        budget=BudgetConfig(enabled=False), pose_from_tracks=PoseFromTracksConfig(enabled=False),
    )


def run_ego(
    run: SimRun, ego: str, feed: list[str], poses: dict[str, PoseEntry], forecaster: Forecaster, kind: str,
    pitch_down_deg: float = 0.0, seed: int = 7, fusion_window: FusionConfig | None = None,
) -> list[ForecastRecord]:
    """Every tick of `run` through an EgoPipeline with ego camera `ego`, fed the batches of `feed` only.

    `poses`: camera -> its pose relative to the ego (X_C = R X_ego + t); a fed camera without one is
    skipped by the pipeline, as live; `fusion_window` as in `ego_config`. Returns every forecast, tick by tick."""
    registry = PoseRegistry(ego)
    for cam, entry in poses.items():
        if cam != ego:
            registry.set(cam, entry)
    pipeline = EgoPipeline(ego_config(run.site, ego, list(feed), kind, pitch_down_deg, seed=seed, fusion_window=fusion_window), forecaster, registry)
    out: list[ForecastRecord] = []
    for tick in run.ticks():
        batches = {c: run.cameras[c].batches[tick] for c in feed if tick in run.cameras[c].batches}
        result = pipeline.process_tick(tick, batches)
        inputs = {tr.gid: (tr, arr) for tr, arr in pipeline.observed_windows(tick)}
        for f in result.batch.forecasts:
            tr, arr = inputs[f.gid]
            window = range(tr.last_tick - OBS_STEPS + 1, tr.last_tick + 1)
            out.append(ForecastRecord(tick, f, np.asarray(arr, dtype=float), [tr.history[k].agent if k in tr.history else "" for k in window]))
    return out


def match_forecasts(
    records: list[ForecastRecord], truth: dict[int, dict[int, np.ndarray]], gate_m: float = 1.0
) -> dict[tuple[int, int], ForecastRecord]:
    """(tick, truth id) -> the forecast about that pedestrian at that tick.

    At each tick, each forecast's fused state (its position at obs_tick) is assigned to the truth positions
    at obs_tick (gated Hungarian assignment, one forecast per pedestrian)."""
    by_tick: dict[int, list[ForecastRecord]] = {}
    for r in records:
        by_tick.setdefault(r.tick, []).append(r)
    out: dict[tuple[int, int], ForecastRecord] = {}
    for tick, recs in by_tick.items():
        pids = sorted({p for r in recs for p in truth.get(r.forecast.obs_tick, {})})
        if not pids:
            continue
        big = 1e6
        cost = np.full((len(recs), len(pids)), big)
        for i, r in enumerate(recs):
            here = truth.get(r.forecast.obs_tick, {})
            for j, pid in enumerate(pids):
                if pid in here:
                    cost[i, j] = float(np.linalg.norm(np.asarray(r.forecast.state[:2]) - here[pid]))
        rows, cols = linear_sum_assignment(np.where(cost <= gate_m, cost, big))
        for i, j in zip(rows, cols):
            if cost[i, j] <= gate_m:
                out[(tick, pids[j])] = recs[i]
    return out
