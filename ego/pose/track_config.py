"""The bounds of the pose-from-tracks estimator and monitor (`pose_from_tracks` in the ego's config): a
module of its own, so the config loads without the algorithm."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from shared.config_loader import bounded
from shared.errors import ConfigError


@dataclass(frozen=True)
class TrackPoseConfig:
    """Bounds of the pose-from-tracks estimator and monitor. Ticks are 0.4 s grid steps.

    window_ticks: the association window (10 s): long enough for a walker to cover several metres.
    fit_ticks: the history the refinement uses for the associated tracks (30 s): evidence accumulates.
    min_common_ticks: ticks a track pair must be co-visible in the window to be a candidate (2 s).
    min_associations: associated pairs needed to accept: the minimal fit's two plus one that confirms it.
    min_points: co-observed positions in the fit needed to accept.
    estimate_every_ticks: how often the monitor runs a full estimate (bounded work per tick).
    gate_probability: the chi-square gates (shape, distance, residual) pass a true pair with this probability.
    ambiguity_ratio: refuse when a conflicting association explains at least this share of the best's pairs.
    max_rotation_sigma_deg, max_translation_sigma_m: 1-sigma bounds (largest direction) to accept; 1 degree
      moves a pedestrian 10 m away by 0.17 m, about what the tracks' own noise is there.
    max_candidates, max_hypotheses, score_ticks: work bounds (candidate pairs kept, RANSAC hypotheses scored,
      ticks sampled from the window when scoring).
    refine_iterations: Gauss-Newton / re-association rounds at most.
    false_alarm_rate: the monitor's probability per tick of declaring "changed" on a steady pose.
    monitor_ticks: the window of the monitor's chi-square test (2 s).
    accumulate_ticks: the longer window of its second, accumulating test (10 s): a small shift of every pair,
      within the noise of one tick, adds up over it.
    seed: of the hypothesis sample when there are more than max_hypotheses (determinism).
    """

    window_ticks: int = bounded(25, 4, 500)
    fit_ticks: int = bounded(75, 4, 2000)
    min_common_ticks: int = bounded(5, 2, 500)
    min_associations: int = bounded(3, 2, 100)
    min_points: int = bounded(15, 3, 100000)
    estimate_every_ticks: int = bounded(5, 1, 1000)
    gate_probability: float = bounded(0.999, 0.5, 0.999999)
    ambiguity_ratio: float = bounded(0.75, 0.1, 1.0)
    max_rotation_sigma_deg: float = bounded(1.0, 0.001, 90.0)
    max_translation_sigma_m: float = bounded(0.15, 0.001, 100.0)
    max_candidates: int = bounded(256, 2, 10000)
    max_hypotheses: int = bounded(64, 1, 100000)
    score_ticks: int = bounded(8, 2, 500)
    refine_iterations: int = bounded(4, 1, 50)
    false_alarm_rate: float = bounded(1e-4, 1e-12, 0.5)
    monitor_ticks: int = bounded(5, 1, 500)
    accumulate_ticks: int = bounded(25, 1, 2000)
    seed: int = bounded(0, 0, 2**31 - 1)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            lo, hi = f.metadata.get("lo"), f.metadata.get("hi")
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise ConfigError(f"TrackPoseConfig.{f.name}: expected a finite number, got {v!r}")
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                raise ConfigError(f"TrackPoseConfig.{f.name}: expected a value in [{lo}, {hi}], got {v}")
        if self.fit_ticks < self.window_ticks:
            raise ConfigError(f"TrackPoseConfig.fit_ticks: expected >= window_ticks ({self.window_ticks}), got {self.fit_ticks}")
        if self.accumulate_ticks < self.monitor_ticks:
            raise ConfigError(f"TrackPoseConfig.accumulate_ticks: expected >= monitor_ticks ({self.monitor_ticks}), "
                              f"got {self.accumulate_ticks}")
        if self.min_common_ticks > self.window_ticks:
            raise ConfigError(f"TrackPoseConfig.min_common_ticks: expected <= window_ticks ({self.window_ticks}), "
                              f"got {self.min_common_ticks}")
