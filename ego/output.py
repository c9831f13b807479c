"""The ego's ForecastBatch on the wire, encoded in a fraction of `shared.messages.encode`'s time.

`encode` walks every number of a message through the generic schema validator: for a batch of 1000
forecasts (64 000 numbers) that is about 0.25 ms per forecast, more than the rest of a tick. Here the first
forecast goes through the full validator (the types and shapes of every field: all forecasts are built by
the same code), and the numbers of all of them are checked at once with numpy against the bounds read
from the same JSON Schema. The bytes are exactly `encode`'s; a batch `encode` refuses is refused here too
(ValueError), so a diverging forecaster still cannot put an out-of-range number on the bus.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from shared.errors import MessageError
from shared.jsonschema_lite import validate
from shared.messages import FORECAST_BATCH_SCHEMA, MAX_FORECASTS, ForecastBatch, to_dict

_ITEM = FORECAST_BATCH_SCHEMA["properties"]["forecasts"]["items"]["properties"]


def _bounds(schema: dict[str, Any]) -> tuple[float, float]:
    """(minimum, maximum) of the numbers inside an array schema (nested arrays followed down)."""
    while schema.get("type") == "array":
        schema = schema["items"]
    return float(schema["minimum"]), float(schema["maximum"])


BOUNDS = {name: _bounds(_ITEM[name]) for name in ("state", "means", "covs", "age_s", "obs_tick", "gid")}


def _check(name: str, values: np.ndarray) -> None:
    lo, hi = BOUNDS[name]
    if values.size and not (np.all(np.isfinite(values)) and values.min() >= lo and values.max() <= hi):
        bad = values[~(np.isfinite(values) & (values >= lo) & (values <= hi))]
        raise ValueError(f"refusing to encode an invalid coop.ForecastBatch: $.forecasts[*].{name}: "
                         f"{bad.ravel()[0]} outside [{lo}, {hi}]")


def encode_forecast_batch(batch: ForecastBatch) -> bytes:
    """Compact JSON bytes of `batch`, identical to `shared.messages.encode(batch)`; ValueError if invalid."""
    if len(batch.forecasts) > MAX_FORECASTS:
        raise ValueError(f"refusing to encode an invalid coop.ForecastBatch: {len(batch.forecasts)} forecasts "
                         f"> {MAX_FORECASTS}")
    d = to_dict(batch)
    try:
        validate({**d, "forecasts": d["forecasts"][:1]}, FORECAST_BATCH_SCHEMA)
    except MessageError as exc:
        raise ValueError(f"refusing to encode an invalid coop.ForecastBatch: {exc}") from exc
    fs = d["forecasts"]
    if fs:
        _check("state", np.array([f["state"] for f in fs], float))
        _check("means", np.array([f["means"] for f in fs], float))
        _check("covs", np.array([f["covs"] for f in fs], float))
        _check("age_s", np.array([f["age_s"] for f in fs], float))
        _check("obs_tick", np.array([f["obs_tick"] for f in fs], float))
        _check("gid", np.array([f["gid"] for f in fs], float))
        for i, f in enumerate(fs):  # the few non-numeric fields: cheap, and a wrong one must not pass
            if not (isinstance(f["ego_sees"], bool) and len(f["sources"]) <= 64
                    and all(isinstance(s, str) for s in f["sources"])):
                raise ValueError(f"refusing to encode an invalid coop.ForecastBatch: $.forecasts[{i}]")
    return json.dumps(d, separators=(",", ":"), allow_nan=False).encode()
