"""One ego tick, the same live and in replay: batches -> poses from co-observed pedestrians (ego/track_pose.py)
-> ego-frame observations -> fusion -> forecasts."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ego.budget import BudgetDecision, BudgetPlan, ForecastBudget, priority_order
from ego.config import EgoConfig
from ego.forecast.base import Forecaster
from ego.fusion import (
    GlobalTrack,
    ObservationSet,
    PlacedBatch,
    TrackFusion,
    consistency_chi2,
    observations_from_batches,
)
from ego.pose_registry import PoseRegistry
from ego.region_calibration import RegionCalibration
from ego.track_pose import TrackPoses
from ego.window_smoother import propagated_state_cov
from shared.gc_pause import gc_paused
from shared.timegrid import OBS_STEPS, STEP_S
from shared.wire import MAX_FORECASTS, Forecast, ForecastBatch, Header, TrackBatch


def tick_seed(seed: int, tick: int) -> int:
    """The forecaster's seed for one tick: repeatable in replay, different from tick to tick."""
    return (seed * 1_000_003 + tick) % (2**31 - 1)


@dataclass
class TickResult:
    batch: ForecastBatch
    observations: ObservationSet
    timings_ms: dict[str, float] = field(default_factory=dict)
    unknown_pose: list[str] = field(default_factory=list)
    budget: BudgetDecision | None = None  # how the due tracks were served (None: nothing was due)
    restarted: list[str] = field(default_factory=list)  # agents whose seq went back: their old ids were dropped
    withheld: list[str] = field(default_factory=list)  # agents whose pose changed (ego/track_pose.py): not fused


class EgoPipeline:
    """cfg: the ego's config; registry: the poses, which the from-tracks poses (ego/track_pose.py) add to."""

    def __init__(self, cfg: EgoConfig, forecaster: Forecaster, registry: PoseRegistry) -> None:
        self.cfg = cfg
        self.forecaster = forecaster
        self.registry = registry
        max_age_ticks = int(round(cfg.fusion.max_age_s / STEP_S))
        self.fusion = TrackFusion(cfg.camera, cfg.fusion.gate_m, max_age_ticks,
                                  consistency_chi2=consistency_chi2(cfg.fusion.consistency_probability))
        self.seq = 0
        self.budget = ForecastBudget(cfg.budget, forecaster, cfg.clock.speed)
        self.last_seq: dict[str, int] = {}
        tp = cfg.pose_from_tracks
        self.track_poses = TrackPoses(tp, cfg.camera, cfg.agents) if tp.enabled else None
        self.calibration = RegionCalibration.for_ego(cfg)  # None: no regions published

    def observed_windows(self, tick: int) -> list[tuple[GlobalTrack, np.ndarray]]:
        """The tracks due for a forecast at `tick` and their observed windows (OBS_STEPS, 4) {x, y, u, v}, built
        as cfg.fusion.window says (after this tick's `process_tick` has fused its batches)."""
        return self.observed_windows_with_cov(tick)[0]

    def observed_windows_with_cov(self, tick: int) -> tuple[list[tuple[GlobalTrack, np.ndarray]], np.ndarray | None]:
        """`observed_windows` and, for the "kalman" window, the covariance (len, 4, 4) of each window's last
        state (None for backward differences)."""
        fc = self.cfg.fusion
        if fc.window == "kalman":
            return self.fusion.due_with_cov(tick, OBS_STEPS, accel_std=fc.window_accel_std,
                                            maneuver_accel_std=fc.maneuver_noise)
        return self.fusion.due_with_cov(tick, OBS_STEPS)

    def process_tick(self, tick: int, batches: dict[str, TrackBatch], plan: BudgetPlan | None = None,
                     deadline: float | None = None) -> TickResult:
        """Fuse the batches of one tick (agent -> its batch for `tick`) and forecast the due tracks.

        Every due track is forecast with the forecaster's samples unless the tick budget (cfg.budget,
        ego/budget.py) says otherwise: `deadline` (a time.perf_counter() value) is when the tick's output
        must be out at the latest; `plan` imposes a recorded tick's decision instead (replay).

        The automatic garbage collector waits until the tick is done (`shared.gc_pause`): the tick's
        temporaries are freed by their reference counts, and what it keeps is tracked from then on."""
        with gc_paused():
            return self._process_tick(tick, batches, plan, deadline)

    def _process_tick(self, tick: int, batches: dict[str, TrackBatch], plan: BudgetPlan | None,
                      deadline: float | None) -> TickResult:
        tp0 = time.perf_counter()
        withheld: list[str] = []
        if self.track_poses is not None:
            withheld = self.track_poses.step(tick, batches, self.registry).withheld
        t0 = time.perf_counter()
        placed: list[PlacedBatch] = []
        with_pose = self.cfg.fusion.state_uncertainty  # the pose's own uncertainty joins each observation's
        unknown = []
        restarted = []
        for agent in sorted(batches):
            seq = batches[agent].header.seq
            if seq < self.last_seq.get(agent, -1):
                # a restarted agent counts from 0 again and its track ids are new people: drop the old links
                restarted.append(agent)
                self.fusion.links = {k: v for k, v in self.fusion.links.items() if k[0] != agent}
            self.last_seq[agent] = seq
            if agent in withheld:
                continue  # its pose no longer fits: its tracks would be misplaced
            pose = self.registry.get(agent)
            if pose is None:
                unknown.append(agent)  # no pose yet: cannot place its tracks
                continue
            placed.append(PlacedBatch(batches[agent], pose.R, pose.t, pose.rot_std_deg if with_pose else 0.0,
                                      pose.trans_std_m if with_pose else 0.0))
        observations = observations_from_batches(placed, self.cfg.ground_pitch_down_deg)
        self.fusion.step(tick, observations)
        t1 = time.perf_counter()
        due, window_cov = self.observed_windows_with_cov(tick)
        fc = self.cfg.fusion
        # each due window's last-state covariance, by its index in `due` (`picked`: those the budget serves)
        state_cov = window_cov if fc.state_uncertainty and fc.velocity_uncertainty else None
        picked = np.arange(len(due))
        forecasts = []
        decision = None
        model = self.forecaster.name
        full = samples = self.budget.full_samples
        if due:
            if plan is not None:
                samples = plan.samples if plan.samples is not None else full
                if plan.gids is not None:
                    picked = np.array([i for i, d in enumerate(due) if d[0].gid in plan.gids], np.intp)
            else:
                left = None if deadline is None else (deadline - time.perf_counter()) * 1e3
                samples, keep = self.budget.plan(len(due), (t1 - t0) * 1e3, left)
                keep = min(keep, MAX_FORECASTS)  # what one ForecastBatch may carry
                if keep < len(due):
                    order = priority_order(
                        [tr.history[tr.last_tick].ego_sees and tr.last_tick == tick for tr, _ in due],
                        np.array([arr[-1, :2] for _, arr in due]), [tr.gid for tr, _ in due])
                    picked = np.sort(np.asarray(order[:keep], np.intp))  # the kept, in due's order
            chosen = [due[i] for i in picked.tolist()]
            if full is not None and samples is not None and samples != full:
                model = f"{model}@{samples}"
            decision = BudgetDecision(samples or 1, full or 1, len(due), len(chosen), self.budget.budget_ms,
                                      (t1 - t0) * 1e3 + self.budget.expected_ms(len(chosen), samples))
            due = chosen
        if due:
            # np.array, not np.stack, of thousands of small arrays: the same array, 2-4x faster
            obs = np.array([arr for _, arr in due]).astype(np.float32)
            if getattr(self.forecaster, "scene_batch", False):
                # a social forecaster sees the batch as the scene: the pedestrians not due (short history)
                # join it as extra rows, padded backward by constant velocity; their forecasts are dropped
                extra = self.fusion.scene_rows(tick, OBS_STEPS, {tr.gid for tr, _ in due})
                obs = np.concatenate([obs, extra.astype(np.float32)])
            tf = time.perf_counter()
            means, covs = self.forecaster.forecast(obs, seed=tick_seed(self.cfg.forecaster.seed, tick),
                                                   samples=samples)
            means, covs = means[: len(due)], covs[: len(due)]
            self.budget.observe_forecast(len(due), samples, (time.perf_counter() - tf) * 1e3)
            lasts = [tr.history[tr.last_tick] for tr, _ in due]
            covs = np.asarray(covs, float)
            if self.cfg.fusion.state_uncertainty:
                # the forecast is anchored at the last fused position: an error there (tracker noise, pose
                # uncertainty) moves every future step with it, so its covariance adds to each step
                anchor = np.array([last.cov for last in lasts])
                if state_cov is not None:
                    # and so does the error of the smoothed window's velocity, growing with the horizon
                    covs = covs + propagated_state_cov(state_cov[picked], anchor)
                else:
                    covs = covs + anchor[:, None]
            # the published state: where the cameras saw it at obs_tick (the fused position) and the window's
            # velocity; a smoothed window's last position (where the forecast starts) lags it at a turn
            states = np.concatenate([np.array([last.position for last in lasts]),
                                     np.array([arr[-1, 2:4] for _, arr in due])], axis=1).astype(float)
            means = np.asarray(means, float)
            forecasts = [
                Forecast(tr.gid, list(last.sources), last.ego_sees and tr.last_tick == tick, tr.last_tick,
                         (tick - tr.last_tick) * STEP_S, states[i], means[i], covs[i])
                for i, ((tr, _), last) in enumerate(zip(due, lasts, strict=True))
            ]
        # every tick, forecasts or not: this tick's truths check the forecasts published before it
        regions = None if self.calibration is None else self.calibration.step(tick, self.fusion, forecasts)
        t2 = time.perf_counter()
        inputs = sorted((a, b.header.seq) for a, b in batches.items())
        batch = ForecastBatch(Header(self.cfg.name, self.seq, tick, time.time()), forecasts, model, inputs, regions)
        self.seq += 1
        timings = {"fuse_ms": (t1 - t0) * 1e3, "forecast_ms": (t2 - t1) * 1e3}
        if self.track_poses is not None:
            timings["pose_tracks_ms"] = (t0 - tp0) * 1e3
        return TickResult(batch, observations, timings, unknown, decision, restarted, withheld)
