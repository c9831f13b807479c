"""Calibrated forecast regions (ego/forecast/regions.py): radii fitted on synthetic errors of known law."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from ego.forecast.regions import (
    FIT_COVERAGES,
    STORED_COVERAGES,
    Regions,
    fit_radii,
    gaussian_radii,
    load_regions,
    mahalanobis_sq,
    region_coverage,
    region_nll,
    regions_for_model,
    regions_path,
)
from ego.training.metrics import gaussian_nll
from shared.errors import ConfigError

W = 40_000


def correlated(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Covariances (n, 12, 2, 2) that differ per window and step, and their Cholesky factors."""
    a = rng.normal(size=(n, 12, 2, 2)) * 0.5 + 1.5 * np.eye(2)
    covs = a @ np.swapaxes(a, -1, -2)
    return covs, np.linalg.cholesky(covs)


def student_t_radius(p: float, nu: float) -> float:
    """The Mahalanobis radius holding share p of a bivariate Student t with nu degrees of freedom: its d²
    under the scale matrix is 2 F(2, nu), so P(d² <= r²) = 1 - (1 + r²/nu)^(-nu/2)."""
    return math.sqrt(nu * ((1 - p) ** (-2 / nu) - 1))


def test_fit_on_gaussian_errors_finds_the_chi_square_radii() -> None:
    rng = np.random.default_rng(1)
    covs, chol = correlated(rng, W)
    truth = np.einsum("wkij,wkj->wki", chol, rng.normal(size=(W, 12, 2)))
    d2 = mahalanobis_sq(np.zeros((W, 12, 2)), covs, truth)
    radii = fit_radii(d2, FIT_COVERAGES)
    assert radii.shape == (12, 5)
    np.testing.assert_allclose(radii, gaussian_radii(FIT_COVERAGES), rtol=0.03)
    np.testing.assert_allclose(gaussian_radii(FIT_COVERAGES)[0, :3], [1.0, 2.0, 3.0], rtol=1e-12)


def test_fit_on_student_t_errors_finds_their_radii_and_holds_on_fresh_windows() -> None:
    rng = np.random.default_rng(2)
    nu = 3.0
    covs, chol = correlated(rng, 2 * W)
    z = rng.normal(size=(2 * W, 12, 2)) / np.sqrt(rng.chisquare(nu, size=(2 * W, 12, 1)) / nu)
    d2 = mahalanobis_sq(np.zeros((2 * W, 12, 2)), covs, np.einsum("wkij,wkj->wki", chol, z))
    radii = fit_radii(d2[:W], FIT_COVERAGES)
    want = np.array([student_t_radius(p, nu) for p in FIT_COVERAGES])
    np.testing.assert_allclose(radii, np.broadcast_to(want, (12, 5)), rtol=0.06)
    # the Gaussian's own ellipses are wrong here (a t's d² under its scale matrix: 1 - (1 + r²/3)^-1.5 inside
    # radius r, 35.0 % at 1, 87.5 % at 3)
    gauss = region_coverage(d2[W:], gaussian_radii(FIT_COVERAGES)).mean(0)
    np.testing.assert_allclose(gauss[[0, 2]], [0.350, 0.875], atol=0.01)
    fresh = region_coverage(d2[W:], radii)
    assert np.all(np.abs(fresh - np.array(FIT_COVERAGES)) < 0.015)


def test_region_density_matches_a_gaussian_and_beats_it_on_heavy_tails() -> None:
    rng = np.random.default_rng(3)
    covs, chol = correlated(rng, W)
    x = np.einsum("wkij,wkj->wki", chol, rng.normal(size=(W, 12, 2)))
    d2 = mahalanobis_sq(np.zeros((W, 12, 2)), covs, x)
    nll = region_nll(d2, covs, STORED_COVERAGES, fit_radii(d2, STORED_COVERAGES))
    assert abs(nll - gaussian_nll(np.zeros((W, 12, 2)), covs, x)) < 0.02
    t = x / np.sqrt(rng.chisquare(3.0, size=(W, 12, 1)) / 3.0)
    # the Gaussian with the t's own second moment (3 x the scale matrix) against the regions of that Gaussian
    d2t = mahalanobis_sq(np.zeros((W, 12, 2)), 3 * covs, t)
    assert region_nll(d2t, 3 * covs, STORED_COVERAGES, fit_radii(d2t, STORED_COVERAGES)) < \
        gaussian_nll(np.zeros((W, 12, 2)), 3 * covs, t) - 0.1


def test_fit_refuses_bad_distances_and_coverages() -> None:
    with pytest.raises(ValueError, match="d2"):
        fit_radii(np.zeros((0, 12)))
    with pytest.raises(ValueError, match="d2"):
        fit_radii(np.full((3, 12), np.nan))
    with pytest.raises(ValueError, match="coverages"):
        fit_radii(np.ones((3, 12)), (0.5, 1.0))


def test_sidecar_round_trip_and_refusals(tmp_path: Path) -> None:
    model = tmp_path / "m.pt"
    model.write_bytes(b"model bytes")
    radii = gaussian_radii(FIT_COVERAGES) * 1.1
    from ego.forecast.regions import file_sha256

    Regions(FIT_COVERAGES, radii, file_sha256(model), {"fitted_on": "x"}).save(regions_path(model))
    assert regions_path(model).name == "m.regions.json"
    got = regions_for_model(model)
    assert got is not None and got.meta == {"fitted_on": "x"}
    np.testing.assert_allclose(got.radii_for((0.95, 0.90)), radii[:, [4, 3]], atol=1e-6)
    with pytest.raises(ValueError, match="not in the fit"):
        got.radii_for((0.8,))
    model.write_bytes(b"another model")  # the fit no longer belongs to the file
    with pytest.raises(ConfigError, match="model_sha256"):
        regions_for_model(model)
    doc = json.loads(regions_path(model).read_text())
    doc["radii"] = doc["radii"][:5]
    regions_path(model).write_text(json.dumps(doc))
    with pytest.raises(ConfigError, match="field 'radii'"):
        load_regions(regions_path(model))
    regions_path(model).write_text("{")
    with pytest.raises(ConfigError, match="m.regions.json"):
        load_regions(regions_path(model))
    assert regions_for_model(tmp_path / "other.pt") is None


def test_coverage_by_observed_speed_counts_each_bin_on_its_own() -> None:
    """`coop eval`'s table by speed: standing windows whose errors are a tenth of their covariance's and walking
    ones whose errors are twice it show as over- and under-covered, where the pooled coverage looks right."""
    from ego.forecast.regions import Regions, gaussian_radii
    from ego.training.fold_eval import SIGMA_COVERAGES, region_scores, speed_bin_labels, speed_table

    rng = np.random.default_rng(0)
    w = 4000
    speeds = np.where(np.arange(w) < w // 2, 0.05, 1.0)  # half standing, half walking at 1 m/s
    scale = np.where(speeds < 0.1, 0.1, 2.0)[:, None, None]
    means = np.zeros((w, 12, 2))
    covs = np.broadcast_to(np.eye(2), (w, 12, 2, 2)).copy()
    truth = rng.normal(0.0, 1.0, (w, 12, 2)) * scale
    coverages = tuple(sorted({*SIGMA_COVERAGES, 0.9, 0.95}))
    regions = Regions(coverages, gaussian_radii(coverages))
    by = region_scores(means, covs, truth, regions, speeds)["by_speed"]
    assert set(by) == {speed_bin_labels()[0], "0.8-1.2"}  # bins without windows are left out
    standing, walking = by["< 0.1"], by["0.8-1.2"]
    assert standing["windows"] == walking["windows"] == w // 2
    one_sigma = f"{SIGMA_COVERAGES[0]:.4f}"
    assert standing["coverage"][one_sigma] > 0.99  # 1-sigma radius 1 against errors of sigma 0.1
    assert abs(walking["coverage"][one_sigma] - (1 - math.exp(-1 / 8))) < 0.02  # errors of sigma 2
    table = speed_table({"hotel": {"scores": {"regions": {"by_speed": by}}}})
    row = next(line for line in table.splitlines() if line.startswith("| hotel |"))
    assert row.count("(2000)") == 2 and row.count("–") == 3
    assert speed_table({"hotel": {"scores": {}}}) == ""
