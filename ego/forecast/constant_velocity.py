"""Constant-velocity baseline with a per-step Gaussian fitted on training windows in the canonical frame.

Mean: last position + last velocity * k * 0.4 s. Covariance: for each horizon step k, the second moment of
the baseline's residuals on training windows, in the canonical frame (x along the observed heading, y
across), rotated into the input frame at run time.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ego.forecast.canonical import canonical_pose, from_canonical, positions_to_canonical
from shared.errors import ConfigError
from shared.timegrid import PRED_STEPS, STEP_S

CV_SCHEMA = "coop.cv_covariance/1"


def constant_velocity_means(obs: np.ndarray, steps: int = PRED_STEPS) -> np.ndarray:
    """Means (P, steps, 2) m from `obs` (P, T, 4): last position plus last velocity times k * 0.4 s."""
    k = np.arange(1, steps + 1, dtype=np.float64)[None, :, None] * STEP_S
    return obs[:, -1, None, :2].astype(np.float64) + k * obs[:, -1, None, 2:4].astype(np.float64)


def fit_canonical_covariance(obs: np.ndarray, future: np.ndarray) -> np.ndarray:
    """Per-step residual second moment (12, 2, 2) m^2 in the canonical frame.

    `obs` (W, 8, 4) and `future` (W, 12, 2) in any common frame.
    """
    if len(obs) == 0:
        raise ConfigError("fit-cv: no training windows to fit the covariance on")
    origin, rot = canonical_pose(obs)
    resid = positions_to_canonical(future.astype(np.float64), origin, rot) - positions_to_canonical(
        constant_velocity_means(obs), origin, rot
    )
    return np.einsum("wki,wkj->kij", resid, resid) / len(obs)


class ConstantVelocityForecaster:
    """Forecaster protocol implementation; `canonical_covs` (12, 2, 2) m^2 in the canonical frame."""

    name = "constant_velocity"

    def __init__(self, canonical_covs: np.ndarray) -> None:
        covs = np.asarray(canonical_covs, dtype=np.float64)
        if covs.shape != (PRED_STEPS, 2, 2):
            raise ConfigError(f"constant-velocity covariance: expected shape (12, 2, 2), got {covs.shape}")
        self.canonical_covs = covs

    def forecast(self, obs: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """`obs` (P, 8, 4) -> means (P, 12, 2) m, covs (P, 12, 2, 2) m^2, frame of `obs`; `seed` unused."""
        obs = np.asarray(obs, dtype=np.float64)
        origin, rot = canonical_pose(obs)
        means = constant_velocity_means(obs)
        covs = np.broadcast_to(self.canonical_covs, (obs.shape[0], PRED_STEPS, 2, 2))
        _, covs_out = from_canonical(np.zeros_like(means), covs, origin, rot)
        return means, covs_out

    def save(self, path: Path, meta: dict[str, object] | None = None) -> None:
        """Writes the fit as JSON: schema, per-step covariances in m^2 (canonical frame) and `meta`."""
        doc = {"schema": CV_SCHEMA, "frame": "canonical (x along observed heading)",
               "step_s": STEP_S, "covs_m2": self.canonical_covs.round(6).tolist(), "meta": meta or {}}
        Path(path).write_text(json.dumps(doc, indent=1) + "\n")

    @classmethod
    def load(cls, path: Path) -> ConstantVelocityForecaster:
        """Reads a fit written by `save` (or `coop fit-cv`)."""
        try:
            doc = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{path}: expected a constant-velocity fit JSON ({exc})") from exc
        if not isinstance(doc, dict) or doc.get("schema") != CV_SCHEMA or "covs_m2" not in doc:
            raise ConfigError(f"{path}: field 'schema' must be '{CV_SCHEMA}' with 'covs_m2' (12x2x2)")
        return cls(np.asarray(doc["covs_m2"], dtype=np.float64))
