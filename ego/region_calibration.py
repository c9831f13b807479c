"""The ego's forecast regions, glued to its ticks: offline radii (the model's fit, or the Gaussian's own)
scaled online by the checks the fused tracks make (ego/forecast/online_calibration.py).

Per tick, after the forecasts are made: the truths of this tick (the fused position of every track an agent
saw at this tick, not one coasting on prediction) check the forecasts published 1..12 ticks before, the
adaptive state moves, tracks that ended are forgotten, and every new forecast gets the radii of the state now.
Everything comes from the tick's inputs in order, so a replay of the same ticks publishes the same radii.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ego.config import CalibrationConfig, EgoConfig
from ego.forecast.online_calibration import OnlineCalibration
from ego.forecast.regions import Regions, base_radii, regions_for_model
from ego.forecast.registry import default_model_path
from ego.fusion import TrackFusion
from shared.timegrid import PRED_STEPS
from shared.wire import Forecast
from shared.wire.forecasts import RegionState


def model_file(cfg: EgoConfig) -> Path:
    """The forecaster's model file: the configured one or the kind's shipped default."""
    return Path(cfg.forecaster.model) if cfg.forecaster.model else default_model_path(cfg.forecaster.kind)


class RegionCalibration:
    """The regions state of one ego: `cfg` its calibration section, `regions` the model's offline fit (None:
    the Gaussian's radii)."""

    def __init__(self, cfg: CalibrationConfig, regions: Regions | None) -> None:
        self.cfg = cfg
        self.fitted = regions is not None
        self.state = OnlineCalibration(base_radii(cfg.targets, regions), cfg.targets, cfg.gamma, cfg.max_log_scale,
                                       adapt=cfg.enabled)

    @classmethod
    def for_ego(cls, cfg: EgoConfig) -> RegionCalibration | None:
        """The ego's calibration, None if `calibration.regions` is off. ConfigError if the model's fit is
        broken or of another file."""
        if not cfg.calibration.regions:
            return None
        return cls(cfg.calibration, regions_for_model(model_file(cfg)))

    def step(self, tick: int, fusion: TrackFusion, forecasts: list[Forecast]) -> RegionState:
        """Checks this tick's truths, then sets each forecast's `radii` (12, C); returns the state they used."""
        truths = {g: tr.history[tick].position[:2] for g, tr in fusion.tracks.items()
                  if tr.last_tick == tick and tr.history[tick].visible}
        self.state.observe(tick, truths, set(fusion.tracks))
        scales = self.state.scales()
        if forecasts:
            radii = self.state.publish_many([f.gid for f in forecasts], [f.obs_tick for f in forecasts],
                                            np.array([f.means for f in forecasts], np.float64),
                                            np.array([f.covs for f in forecasts], np.float64))
            for f, r in zip(forecasts, radii, strict=True):
                f.radii = r
        return RegionState(self.cfg.targets, self.cfg.enabled, self.state.updates, scales)

    def coverage_map(self) -> dict[str, float]:
        """Running coverage per target and step for the health: `forecast_coverage_<pct>_k<step>` (steps
        1..12 with at least one check)."""
        cov = self.state.coverage()
        out = {}
        for j, p in enumerate(self.cfg.targets):
            for k in range(PRED_STEPS):
                if np.isfinite(cov[k, j]):
                    out[f"forecast_coverage_{_pct(p)}_k{k + 1:02d}"] = float(cov[k, j])
        return out

    def counters(self) -> dict[str, int]:
        """Checks per step (`forecast_checks_k<step>`) and in all (`forecast_checks`)."""
        out = {f"forecast_checks_k{k + 1:02d}": int(n) for k, n in enumerate(self.state.checks)}
        out["forecast_checks"] = int(self.state.checks.sum())
        return out


def _pct(p: float) -> str:
    """0.9 -> '90', 0.95 -> '95', 0.975 -> '97.5'."""
    return f"{100 * p:.1f}".rstrip("0").rstrip(".")
