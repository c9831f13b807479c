"""The ego publishes calibrated regions and checks them against what its tracks did (ego/region_calibration.py
through EgoPipeline), its health carries their coverage, replay repeats them, and the config is validated."""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ego.config import CalibrationConfig, EgoConfig, ForecasterConfig, load_ego_config
from ego.forecast.regions import FIT_COVERAGES, Regions, base_radii, file_sha256, gaussian_radii, regions_path
from ego.forecast.registry import default_model_path, make_forecaster
from ego.health import build_health
from ego.pipeline import EgoPipeline
from ego.pose_registry import PoseRegistry
from shared import wire
from shared.errors import ConfigError
from shared.wire import Header, Track, TrackBatch

START = 100


def batches(k: int, wobble: float) -> dict[str, TrackBatch]:
    """cam2 sees one walker at 1 m/s along its optical axis, swaying sideways by `wobble` m every other tick."""
    p = np.array([0.5 + wobble * (k % 2), 0.2, 4.0 + 0.4 * k])
    return {"cam2": TrackBatch(Header("cam2", k, START + k, 1.0),
                               [Track(1, p, np.array([0, 0, 1.0]), 0.01 * np.eye(3), True)])}


def pipeline(tmp_path: Path | None = None, window: str = "kalman", **calibration: object) -> EgoPipeline:
    cfg = EgoConfig(forecaster=ForecasterConfig(kind="constant_velocity"))
    cfg = replace(cfg, fusion=replace(cfg.fusion, window=window))  # type: ignore[arg-type]
    if tmp_path is not None:  # a copy of the CV fit with a regions fit beside it
        model = tmp_path / "cv.json"
        shutil.copy(default_model_path("constant_velocity"), model)
        radii = gaussian_radii(FIT_COVERAGES) * np.linspace(1.0, 2.0, 12)[:, None]
        Regions(FIT_COVERAGES, radii, file_sha256(model)).save(regions_path(model))
        cfg = replace(cfg, forecaster=replace(cfg.forecaster, model=str(model)))
    cfg = replace(cfg, budget=replace(cfg.budget, enabled=False),
                  calibration=replace(cfg.calibration, **calibration))  # type: ignore[arg-type]
    fc = cfg.forecaster
    return EgoPipeline(cfg, make_forecaster(fc.kind, fc.model, fc.n_samples, fc.threads), PoseRegistry("cam2"))


def run(pipe: EgoPipeline, ticks: int, wobble: float = 0.0) -> list[wire.ForecastBatch]:
    return [pipe.process_tick(START + k, batches(k, wobble)).batch for k in range(ticks)]


def test_pipeline_publishes_the_fitted_radii_then_adapts_them(tmp_path: Path) -> None:
    out = run(pipeline(tmp_path), 40, wobble=0.6)
    first = next(b for b in out if b.forecasts)
    assert first.header.tick == START + 7 and first.regions is not None and first.regions.updates == 0
    want = gaussian_radii((0.9, 0.95)) * np.linspace(1.0, 2.0, 12)[:, None]  # the fit's 90/95 % columns
    np.testing.assert_allclose(first.forecasts[0].radii, want, rtol=1e-6)  # type: ignore[arg-type]
    last = out[-1]
    assert last.regions is not None and last.regions.online
    # tick t checks the forecasts of the min(t - first, 12) ticks before it (one walker)
    assert last.regions.updates == sum(min(k - 7, 12) for k in range(8, 40))
    np.testing.assert_allclose(last.forecasts[0].radii, want * last.regions.scales, rtol=1e-6)  # type: ignore[arg-type]
    assert not np.allclose(last.regions.scales, 1.0)
    # encodes as version 2 and decodes to the same radii
    got = wire.decode(wire.encode(last), wire.ForecastBatch)
    np.testing.assert_allclose(got.forecasts[0].radii, last.forecasts[0].radii, atol=1e-6)  # type: ignore[arg-type]


def test_a_swaying_walker_widens_the_regions_and_a_straight_one_narrows_them() -> None:
    # without a fit the radii start as the Gaussian's; the CV covariance is fitted on ETH/UCY, far wider than
    # this walker's errors when straight, so the checks hit and the scale falls; a large sway misses. Backward-
    # difference windows put every sway into the forecast (a Kalman window averages this 2-tick sway out, and
    # its forecasts hit the walker at every other step)
    straight = run(pipeline(window="backward_difference"), 60)[-1].regions
    sway = run(pipeline(window="backward_difference"), 60, wobble=3.0)[-1].regions
    assert straight is not None and sway is not None
    assert np.all(straight.scales[:4] < 1.0) and np.all(sway.scales[:4] > 1.0)


def test_static_regions_count_checks_without_adapting(tmp_path: Path) -> None:
    pipe = pipeline(tmp_path, enabled=False)
    last = run(pipe, 30, wobble=3.0)[-1]
    assert last.regions is not None and not last.regions.online and np.all(last.regions.scales == 1.0)
    assert pipe.calibration is not None and pipe.calibration.state.checks.sum() == last.regions.updates > 0
    cov = pipe.calibration.coverage_map()
    assert set(cov) == {f"forecast_coverage_{p}_k{k:02d}" for p in ("90", "95") for k in range(1, 13)}
    h = build_health("ego1", 1, 1.0, pipe.calibration.counters(), {}, {}, "ok", set(), cov)
    decoded = wire.decode(wire.encode(h), wire.Health)
    assert decoded.coverage == pytest.approx(cov, abs=1e-6)
    assert decoded.counters["forecast_checks"] == last.regions.updates


def test_no_regions_means_version_1_batches() -> None:
    last = run(pipeline(regions=False), 12)[-1]
    assert last.regions is None and last.forecasts and last.forecasts[0].radii is None
    assert b'"version":1' in wire.encode(last)


def test_the_same_ticks_give_the_same_bytes() -> None:
    a = [wire.encode(b) for b in run(pipeline(), 40, wobble=1.0)]
    b = [wire.encode(b) for b in run(pipeline(), 40, wobble=1.0)]
    strip = [x.split(b'"sent_at"')[0] + x.split(b'"frame"')[1] for x in a]
    assert strip == [x.split(b'"sent_at"')[0] + x.split(b'"frame"')[1] for x in b]


def test_a_fit_of_another_model_file_is_refused(tmp_path: Path) -> None:
    pipeline(tmp_path)
    (tmp_path / "cv.json").write_text((tmp_path / "cv.json").read_text() + "\n")
    with pytest.raises(ConfigError, match="model_sha256"):
        pipeline_cfg = EgoConfig(forecaster=ForecasterConfig(kind="constant_velocity", model=str(tmp_path / "cv.json")))
        EgoPipeline(pipeline_cfg, make_forecaster("constant_velocity", None, 1, 1), PoseRegistry("cam2"))


@pytest.mark.parametrize("text, field, expected", [
    ("gamma: 0", "calibration.gamma", ">= 1e-05"),
    ("targets: [0.9, 1.2]", "calibration.targets[1]", "<= 0.999"),
    ("targets: [0.01, 0.9]", "calibration.targets[0]", ">= 0.05"),
    ("targets: []", "targets", "1 to 4 coverages"),
    ("targets: [0.9, 0.9]", "targets", "distinct"),
    ("enabled: maybe", "calibration.enabled", "true or false"),
    ("max_log_scale: 20", "calibration.max_log_scale", "<= 10.0"),
    ("gama: 0.1", "unknown field 'gama'", "allowed"),
])
def test_calibration_config_errors_name_file_field_and_expectation(tmp_path: Path, text: str, field: str,
                                                                   expected: str) -> None:
    path = tmp_path / "ego.yaml"
    path.write_text(f"calibration:\n  {text}\n")
    with pytest.raises(ConfigError) as e:
        load_ego_config(path)
    assert str(path) in str(e.value) and field in str(e.value) and expected in str(e.value), str(e.value)


def test_the_gaussian_sigma_levels_can_be_published_with_the_fit_s_radii(tmp_path: Path) -> None:
    # the 1- and 2-sigma coverages (to 1e-6 as a user writes them) beside 90 and 95 %: loaded, and radii for all
    # four; where the fit holds a level (1 sigma, 90 %) the base radius is the fit's, elsewhere the Gaussian's
    path = tmp_path / "ego.yaml"
    path.write_text("calibration:\n  targets: [0.393469, 0.864665, 0.9, 0.95]\n")
    cfg = load_ego_config(path)
    assert cfg.calibration.targets == (0.393469, 0.864665, 0.9, 0.95)
    fit = Regions((0.393469340, 0.9), np.tile([0.3, 2.2], (12, 1)), "x")
    base = base_radii(cfg.calibration.targets, fit)
    np.testing.assert_allclose(base[:, [0, 2]], np.tile([0.3, 2.2], (12, 1)))
    np.testing.assert_allclose(base[:, [1, 3]], gaussian_radii((0.864665, 0.95)))


def test_calibration_defaults() -> None:
    c = CalibrationConfig()
    assert (c.regions, c.enabled, c.targets) == (True, True, (0.9, 0.95)) and 0 < c.gamma < 0.1
