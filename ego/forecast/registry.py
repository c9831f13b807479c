"""Builds the forecaster coop-ego asks for by name."""

from __future__ import annotations

from pathlib import Path

from ego.forecast.base import Forecaster
from shared.errors import ConfigError

MODELS_DIR = Path(__file__).resolve().parents[1] / "models"
KINDS = ("constant_velocity", "lstm")


def default_model_path(kind: str) -> Path:
    """The shipped file for `kind`: ego/models/cv_default.json or ego/models/default.pt."""
    return MODELS_DIR / ("cv_default.json" if kind == "constant_velocity" else "default.pt")


def make_forecaster(kind: str, model_path: str | None, n_samples: int, threads: int) -> Forecaster:
    """A forecaster of `kind` ('constant_velocity' or 'lstm').

    `model_path`: the CV fit JSON or the TorchScript file; None takes the shipped default.
    `n_samples`: MC-dropout samples per pedestrian (lstm only); `threads`: torch intra-op threads (lstm).
    """
    if kind not in KINDS:
        raise ConfigError(f"forecaster.kind '{kind}': expected one of {', '.join(KINDS)}")
    path = Path(model_path) if model_path else default_model_path(kind)
    if not path.is_file():
        raise ConfigError(f"forecaster.model_path '{path}': file not found (kind '{kind}')")
    if kind == "constant_velocity":
        from ego.forecast.constant_velocity import ConstantVelocityForecaster

        return ConstantVelocityForecaster.load(path)
    if n_samples < 1:
        raise ConfigError(f"forecaster.n_samples {n_samples}: expected an integer >= 1")
    if threads < 1:
        raise ConfigError(f"forecaster.threads {threads}: expected an integer >= 1")
    from ego.forecast.lstm_runtime import LstmForecaster

    return LstmForecaster(path, n_samples=n_samples, threads=threads)
