"""Every forecaster coop-ego can run, by the name `forecaster.kind` gives it, and the factory that builds one.

FORECASTERS is the one table the config (ego/config.py: which kinds are valid), `make_forecaster` and
`coop-ego --forecaster` read. A new forecaster is a class following `ego.forecast.base.Forecaster`, its
model file in ego/models/, and one entry here: the file it runs by default and a function building it. The
build functions import their module when called, so a process loads only the kind it runs (torch only for
the LSTM).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ego.forecast.base import Forecaster
from shared.errors import ConfigError

MODELS_DIR = Path(__file__).resolve().parents[1] / "models"


@dataclass(frozen=True)
class ForecasterKind:
    """One kind of forecaster: `default_model`, its shipped file in ego/models/; `build(path, samples,
    threads, parts)`, the forecaster of model file `path` drawing `samples` per pedestrian on `threads` cores,
    with `parts` a call's pedestrians as that many parts at once (a kind uses what applies to it; ConfigError
    for a bad value or file)."""

    default_model: str
    build: Callable[[Path, int, int, bool], Forecaster]


def _constant_velocity(path: Path, samples: int, threads: int, parts: bool) -> Forecaster:
    from ego.forecast.constant_velocity import ConstantVelocityForecaster

    return ConstantVelocityForecaster.load(path)


def _check_sampling(samples: int, threads: int) -> None:
    """ConfigError for a sampling forecaster's bad `samples` or `threads`."""
    if samples < 1:
        raise ConfigError(f"forecaster.n_samples {samples}: expected an integer >= 1")
    if threads < 1:
        raise ConfigError(f"forecaster.threads {threads}: expected an integer >= 1")


def _lstm(path: Path, samples: int, threads: int, parts: bool) -> Forecaster:
    _check_sampling(samples, threads)
    from ego.forecast.lstm_runtime import LstmForecaster

    return LstmForecaster(path, n_samples=samples, threads=threads, split=parts)


def _social(path: Path, samples: int, threads: int, parts: bool) -> Forecaster:  # one scene: never in parts
    _check_sampling(samples, threads)
    from ego.forecast.lstm_runtime import SocialForecaster

    return SocialForecaster(path, n_samples=samples, threads=threads)


FORECASTERS: dict[str, ForecasterKind] = {
    "constant_velocity": ForecasterKind("cv_default.json", _constant_velocity),
    "lstm": ForecasterKind("default.pt", _lstm),
    "social": ForecasterKind("social_default.pt", _social),
}


def default_model_path(kind: str) -> Path:
    """The shipped file for `kind` (e.g. ego/models/cv_default.json, ego/models/default.pt; the social kind's
    social_default.pt is not shipped yet: its config names a fold file, e.g. ego/models/social_zara1.pt)."""
    return MODELS_DIR / FORECASTERS[kind].default_model


def make_forecaster(kind: str, model_path: str | None, n_samples: int, threads: int,
                    parts: bool = True) -> Forecaster:
    """A forecaster of `kind` (a name in FORECASTERS).

    `model_path`: its model file (the CV fit JSON, the TorchScript file); None takes the shipped default.
    `n_samples`: MC-dropout samples per pedestrian (lstm, social); `threads`: the cores a call uses (lstm,
    social); `parts`: the LSTM runs a call's pedestrians as `threads` parts at once (else one call on
    `threads` torch intra-op threads).
    """
    if kind not in FORECASTERS:
        raise ConfigError(f"forecaster.kind '{kind}': expected one of {', '.join(FORECASTERS)}")
    path = Path(model_path) if model_path else default_model_path(kind)
    if not path.is_file():
        raise ConfigError(f"forecaster.model_path '{path}': file not found (kind '{kind}')")
    return FORECASTERS[kind].build(path, n_samples, threads, parts)
