"""Forecast regions calibrated in shape: per horizon step, the Mahalanobis radius that holds a given share
of the truth, fitted on held-out windows.

A forecaster's Gaussian (mean, covariance) keeps its meaning (a second moment); the region a user should draw
for coverage p at step k is the ellipse {x : d²(x) <= r[k, p]²}, d² the squared Mahalanobis distance under
that step's Gaussian. For a true Gaussian r is the chi-square radius sqrt(-2 ln(1 - p)) (`gaussian_radii`);
for a forecaster whose errors are not Gaussian in shape (too wide in the core, too narrow in the tails), the
empirical quantiles of its d² on validation windows (`fit_radii`) are what holds p.

Pure functions of arrays, plus the sidecar file (`<model>.regions.json` beside the model file) that carries a
fit with the model; nothing here knows the bus, the config or the ego.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.errors import ConfigError
from shared.timegrid import PRED_STEPS

REGIONS_SCHEMA = "coop.forecast_regions/1"
# the coverages a fit holds: 1, 2 and 3 sigma of a 2-D Gaussian, and the two the wire publishes
SIGMA_COVERAGES = (1.0 - math.exp(-0.5), 1.0 - math.exp(-2.0), 1.0 - math.exp(-4.5))
PUBLISHED_COVERAGES = (0.90, 0.95)
FIT_COVERAGES = (*SIGMA_COVERAGES, *PUBLISHED_COVERAGES)
# what a fit stores: those, and a grid fine enough for the density the radii imply (`region_nll`)
STORED_COVERAGES = tuple(sorted({*FIT_COVERAGES, *(round(0.05 * i, 2) for i in range(1, 20)), 0.975, 0.99, 0.995}))


def mahalanobis_sq(means: np.ndarray, covs: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances (...,) of `truth` (..., 2) m under Gaussians `means` (..., 2) m,
    `covs` (..., 2, 2) m² (a determinant below 1e-12 m⁴ is taken as 1e-12)."""
    r = np.asarray(truth, np.float64) - np.asarray(means, np.float64)
    c = np.asarray(covs, np.float64)
    a, b, d = c[..., 0, 0], c[..., 0, 1], c[..., 1, 1]
    det = np.maximum(a * d - b * b, 1e-12)
    return (d * r[..., 0] ** 2 - 2 * b * r[..., 0] * r[..., 1] + a * r[..., 1] ** 2) / det


def gaussian_radii(coverages: tuple[float, ...] | np.ndarray, steps: int = PRED_STEPS) -> np.ndarray:
    """(steps, C) Mahalanobis radii of a 2-D Gaussian for `coverages` (fractions in (0, 1)): sqrt(-2 ln(1-p))."""
    p = _checked_coverages(coverages)
    return np.broadcast_to(np.sqrt(-2.0 * np.log1p(-p)), (steps, len(p))).copy()


def fit_radii(d2: np.ndarray, coverages: tuple[float, ...] | np.ndarray = FIT_COVERAGES) -> np.ndarray:
    """Radii (K, C): per step k (column of `d2`, (W, K) squared Mahalanobis distances of W held-out windows)
    the square root of the empirical p-quantile of d² for each p in `coverages` (numpy's 'higher' quantile:
    the smallest observed d² with at least a share p of the windows at or below it). ValueError if `d2` is not
    (W, K) with W >= 1, or holds a negative or non-finite value."""
    d2 = np.asarray(d2, np.float64)
    if d2.ndim != 2 or d2.shape[0] < 1:
        raise ValueError(f"d2: expected shape (W, K) with W >= 1, got {d2.shape}")
    if not np.all(np.isfinite(d2)) or np.any(d2 < 0):
        raise ValueError("d2: expected finite squared distances >= 0")
    p = _checked_coverages(coverages)
    q = np.quantile(d2, p, axis=0, method="higher")  # (C, K)
    return np.sqrt(q.T)


def region_coverage(d2: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Shares (K, C) of the windows of `d2` (W, K) inside each step's region of radius `radii`: one per step and
    coverage (K, C), or one per window too (W, K, C)."""
    d2 = np.asarray(d2, np.float64)
    r = np.asarray(radii, np.float64)
    return np.mean(d2[:, :, None] <= np.broadcast_to(r, (*d2.shape, r.shape[-1])) ** 2, axis=0)


def _checked_coverages(coverages: tuple[float, ...] | np.ndarray) -> np.ndarray:
    p = np.asarray(coverages, np.float64).reshape(-1)
    if len(p) == 0 or not np.all((p > 0) & (p < 1)):
        raise ValueError(f"coverages: expected fractions strictly between 0 and 1, got {p.tolist()}")
    return p


@dataclass(frozen=True)
class Regions:
    """A fit: `coverages` (C,) fractions and `radii` (12, C) Mahalanobis radii (dimensionless) per horizon
    step; `model_sha256` the hash of the model file it was fitted for; `meta` what it was fitted on."""

    coverages: tuple[float, ...]
    radii: np.ndarray
    model_sha256: str = ""
    meta: dict[str, object] | None = None

    def radii_for(self, coverages: tuple[float, ...]) -> np.ndarray:
        """(12, len(coverages)) radii for coverages the fit holds (matched to 1e-9); ValueError otherwise."""
        cols = []
        for p in coverages:
            hit = [i for i, q in enumerate(self.coverages) if abs(q - p) < 1e-9]
            if not hit:
                raise ValueError(f"coverage {p}: not in the fit ({', '.join(f'{q:.4f}' for q in self.coverages)})")
            cols.append(hit[0])
        return self.radii[:, cols].copy()

    def save(self, path: Path) -> None:
        """Writes the fit as JSON (schema, coverages, radii rounded to 1e-6, the model's hash, meta)."""
        doc = {"schema": REGIONS_SCHEMA, "coverages": [round(p, 9) for p in self.coverages],
               "radii": np.round(self.radii, 6).tolist(), "model_sha256": self.model_sha256, "meta": self.meta or {}}
        Path(path).write_text(json.dumps(doc, indent=1) + "\n")


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def regions_path(model_path: Path) -> Path:
    """The sidecar of a model file: `ego/models/eth.pt` -> `ego/models/eth.regions.json`."""
    p = Path(model_path)
    return p.with_name(p.stem + ".regions.json")


def load_regions(path: Path, model_path: Path | None = None) -> Regions:
    """Reads a fit written by `Regions.save`; with `model_path`, checks it was fitted for that file's bytes.
    ConfigError naming the file and field otherwise."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: expected a forecast-regions JSON ({exc})") from exc
    if not isinstance(doc, dict) or doc.get("schema") != REGIONS_SCHEMA:
        raise ConfigError(f"{path}: field 'schema' must be '{REGIONS_SCHEMA}'")
    try:
        cov = tuple(float(p) for p in doc["coverages"])
        radii = np.asarray(doc["radii"], np.float64)
        _checked_coverages(cov)
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{path}: fields 'coverages' (fractions in (0, 1)) and 'radii' (12 x C) expected ({exc})") from exc
    if radii.shape != (PRED_STEPS, len(cov)) or not np.all(np.isfinite(radii)) or np.any(radii <= 0):
        raise ConfigError(f"{path}: field 'radii': expected {PRED_STEPS} x {len(cov)} positive numbers, "
                          f"got shape {radii.shape}")
    sha = str(doc.get("model_sha256", ""))
    if model_path is not None and sha != file_sha256(model_path):
        raise ConfigError(f"{path}: field 'model_sha256' does not match {model_path}: the fit is of another model "
                          "file (run `coop fit-regions` again)")
    meta = doc.get("meta")
    return Regions(cov, radii, sha, meta if isinstance(meta, dict) else None)


def regions_for_model(model_path: Path) -> Regions | None:
    """The fit beside `model_path` (its `regions_path`), None if there is none; ConfigError if it is broken or
    fitted for another file."""
    side = regions_path(model_path)
    if not side.is_file():
        return None
    return load_regions(side, model_path)


def base_radii(targets: tuple[float, ...], regions: Regions | None) -> np.ndarray:
    """(12, C) offline radii for `targets`: the fit's where it holds that coverage (to 1e-6, so 0.393469 finds
    the 1-sigma level 0.39346934), the Gaussian's otherwise."""
    out = gaussian_radii(targets, PRED_STEPS)
    if regions is not None:
        for j, p in enumerate(targets):
            near = [q for q in regions.coverages if abs(p - q) < 1e-6]
            if near:
                out[:, j] = regions.radii_for((near[0],))[:, 0]
    return out


def region_nll(d2: np.ndarray, covs: np.ndarray, coverages: tuple[float, ...] | np.ndarray,
               radii: np.ndarray) -> float:
    """Mean negative log-likelihood (nats per step) of the elliptical density the regions imply.

    The density keeps each step's Gaussian ellipses as its contours and puts, between consecutive fitted
    radii, the share of mass the fit says lies there, spread evenly over that ring's area (a 2-D ellipse of
    squared radius t has area pi t sqrt(det cov)); beyond the largest radius, the remaining mass falls off as
    exp(-(t - t_max) / beta) in t = d², with beta = 2 t_max / chi²(p_max) (as heavy as the fit's outer
    radius says: 2 for a Gaussian). `d2` (W, K) squared distances, `covs` (W, K, 2, 2) m², `coverages` (C,),
    `radii` (K, C)."""
    d2 = np.asarray(d2, np.float64)
    p = np.asarray(coverages, np.float64)
    order = np.argsort(p)
    p = p[order]
    t = np.asarray(radii, np.float64)[:, order] ** 2  # (K, C)
    t = np.maximum.accumulate(t, axis=1)
    knots_t = np.concatenate([np.zeros((t.shape[0], 1)), t], axis=1)  # (K, C + 1)
    knots_p = np.concatenate([[0.0], p])
    width = np.maximum(np.diff(knots_t, axis=1), 1e-9)
    ring = np.diff(knots_p)[None] / width  # (K, C) density in t on each ring
    beta = 2.0 * t[:, -1] / (-2.0 * np.log1p(-p[-1]))  # (K,)
    g = np.empty_like(d2)
    for k in range(d2.shape[1]):
        idx = np.searchsorted(knots_t[k, 1:], d2[:, k], side="left")
        inside = idx < t.shape[1]
        g[:, k] = np.where(inside, ring[k, np.minimum(idx, t.shape[1] - 1)],
                           (1 - p[-1]) / beta[k] * np.exp(-(d2[:, k] - t[k, -1]) / beta[k]))
    c = np.asarray(covs, np.float64)
    det = np.maximum(c[..., 0, 0] * c[..., 1, 1] - c[..., 0, 1] ** 2, 1e-12)
    return float(np.mean(-np.log(np.maximum(g, 1e-300)) + math.log(math.pi) + 0.5 * np.log(det)))
