"""ForecastBatch version 2 (calibrated regions) and Health version 2 (running coverage) on the wire."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest

from shared import wire
from shared.errors import MessageError
from shared.wire.forecasts import RegionState


def batch(regions: bool) -> wire.ForecastBatch:
    rng = np.random.default_rng(5)
    fs = []
    for i in range(3):
        a = rng.normal(size=(12, 2, 2))
        f = wire.Forecast(i, ["cam1"], True, 100, 0.0, rng.normal(size=4), rng.normal(size=(12, 2)),
                          a @ a.transpose(0, 2, 1))
        if regions:
            f.radii = 2.0 + rng.random((12, 2))
        fs.append(f)
    state = RegionState((0.9, 0.95), True, 1234, 1.0 + rng.random((12, 2))) if regions else None
    return wire.ForecastBatch(wire.Header("ego1", 3, 100, 5.0), fs, "lstm", [("cam1", 7)], state)


def test_v2_round_trip_and_schema() -> None:
    b = batch(True)
    data = wire.encode(b)
    doc = json.loads(data)
    assert doc["version"] == 2 and doc["regions"]["updates"] == 1234 and len(doc["forecasts"][0]["radii"]) == 12
    jsonschema.Draft202012Validator(wire.FORECAST_BATCH.schema).validate(doc)  # type: ignore[arg-type]
    got = wire.decode(data, wire.ForecastBatch)
    assert got.regions is not None and got.regions.coverages == (0.9, 0.95) and got.regions.online
    np.testing.assert_allclose(got.regions.scales, b.regions.scales, atol=5e-7)  # type: ignore[union-attr]
    for f, g in zip(b.forecasts, got.forecasts):
        np.testing.assert_allclose(g.radii, f.radii, atol=5e-7)  # type: ignore[arg-type]
    assert wire.encode(got) == data  # a decoded copy re-encodes identically


def test_without_regions_the_batch_is_version_1_as_before() -> None:
    data = wire.encode(batch(False))
    doc = json.loads(data)
    assert doc["version"] == 1 and "regions" not in doc and "radii" not in doc["forecasts"][0]
    got = wire.decode(data, wire.ForecastBatch)
    assert got.regions is None and all(f.radii is None for f in got.forecasts)


def reason(doc: dict[str, object]) -> str:
    with pytest.raises(MessageError) as e:
        wire.decode(json.dumps(doc, separators=(",", ":")).encode(), wire.ForecastBatch)
    return e.value.reason


def test_versions_and_regions_must_agree() -> None:
    v2 = json.loads(wire.encode(batch(True)))
    v1 = json.loads(wire.encode(batch(False)))
    assert reason({**v2, "version": 3}) == "version"
    assert reason({**v2, "version": 1}) == "invalid"  # version 1 knows no regions
    assert reason({**v1, "version": 2}) == "invalid"  # version 2 needs them
    no_radii = json.loads(json.dumps(v2))
    del no_radii["forecasts"][1]["radii"]
    assert reason(no_radii) == "invalid"
    short = json.loads(json.dumps(v2))
    short["forecasts"][0]["radii"][4] = [2.0]  # one radius where the batch names two coverages
    assert reason(short) == "invalid"
    bad = json.loads(json.dumps(v2))
    bad["regions"]["coverages"] = [0.9, 1.0]
    assert reason(bad) == "out_of_range"
    neg = json.loads(json.dumps(v2))
    neg["forecasts"][2]["radii"][0][0] = -1.0
    assert reason(neg) == "out_of_range"
    with pytest.raises(ValueError, match="radii"):
        b = batch(True)
        b.forecasts[0].radii = None
        wire.encode(b)


def test_health_v2_carries_coverage() -> None:
    h = wire.Health(wire.Header("ego1", 1, 5, 1.0), {"forecast_checks": 10}, {}, {}, "ok",
                    {"forecast_coverage_90_k01": 0.9123456789, "forecast_coverage_95_k12": 1.0})
    data = wire.encode(h)
    doc = json.loads(data)
    assert doc["version"] == 2 and doc["coverage"]["forecast_coverage_90_k01"] == 0.912346
    jsonschema.Draft202012Validator(wire.HEALTH.schema).validate(doc)  # type: ignore[arg-type]
    assert wire.decode(data, wire.Health).coverage == {"forecast_coverage_90_k01": 0.912346,
                                                        "forecast_coverage_95_k12": 1.0}
    plain = json.loads(wire.encode(wire.Health(h.header, {}, {}, {}, "ok")))
    assert plain["version"] == 1 and "coverage" not in plain
    for broken in ({**doc, "version": 1}, {**plain, "version": 2}, {**doc, "coverage": {"x": 1.5}}):
        with pytest.raises(MessageError):
            wire.decode(json.dumps(broken).encode(), wire.Health)
