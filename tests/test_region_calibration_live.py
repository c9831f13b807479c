"""coop-ego as a real process with calibration on (the default): its ForecastBatches carry regions that the
checks move, its health carries their coverage, and a replay of its recording repeats them byte for byte."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from shared import keys
from shared.bus import open_session
from shared.config import BusConfig
from shared.recording import read_records
from shared.wire import ForecastBatch, decode
from tests.daemons import Site, health_when, replay_forecasts

pytestmark = pytest.mark.slow


def test_live_ego_calibrates_reports_coverage_and_replays_exactly(free_port: Callable[[], int],
                                                                 tmp_path: Path) -> None:
    site = Site(free_port(), tmp_path, speed=3.0)
    try:
        site.start_ego()
        site.start_agent("cam1")
        site.start_agent("cam2")
        with open_session(BusConfig(connect=[site.endpoint])) as s:
            h = health_when(s, lambda h: h.counters.get("forecast_checks", 0) >= 60, 60.0)
            assert h is not None, site.log("ego")[-3000:]
    finally:
        codes = site.stop()
    assert codes == {"ego": 0, "cam1": 0, "cam2": 0}, {k: site.log(k)[-2000:] for k in codes}
    assert any(k.startswith("forecast_coverage_90_k01") for k in h.coverage), h.coverage
    assert all(0.0 <= v <= 1.0 for v in h.coverage.values())
    assert h.counters["forecast_checks"] == sum(h.counters.get(f"forecast_checks_k{k:02d}", 0) for k in range(1, 13))
    (path,) = site.recordings()
    topic = keys.forecasts("demo", "ego1")
    batches = [decode(r.data, ForecastBatch) for r in read_records(path) if r.topic == topic]
    with_forecasts = [b for b in batches if b.forecasts]
    assert with_forecasts and all(b.regions is not None for b in batches)
    last = with_forecasts[-1]
    assert last.regions is not None and last.regions.online and last.regions.updates > 0
    assert not np.allclose(last.regions.scales, 1.0)  # the checks moved the state
    assert all(f.radii is not None and f.radii.shape == (12, 2) for f in last.forecasts)
    live, replayed = replay_forecasts(path, tmp_path / "replayed.mcap", timeout=120)
    assert len(live) == len(replayed) and sum(b'"radii"' in x for x in live) >= 5
    first_diff = next((i for i, (a, b) in enumerate(zip(live, replayed)) if a != b), None)
    assert first_diff is None, (live[first_diff][-400:], replayed[first_diff][-400:])  # type: ignore[index]
