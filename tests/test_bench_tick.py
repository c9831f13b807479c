"""`coop bench-tick`: one ego tick in-process, stage by stage, on the real pipeline (tiny site)."""

from __future__ import annotations

import pytest

from ego.bench.tick import bench_ticks
from shared.cli import main as coop


def test_every_pedestrian_is_forecast_and_the_stages_add_up() -> None:
    s = bench_ticks(3, 4, "constant_velocity", None, 5, 1, ticks=12, warmup=9)
    assert s.forecasts == 12  # 3 x 4 walkers, all due once 8 ticks are observed, none held back
    assert min(s.decode_ms, s.fuse_ms, s.forecast_ms, s.encode_ms) > 0
    assert s.total_ms >= s.fuse_ms + s.forecast_ms
    assert s.full_collections >= 0 and s.collector_ms >= 0


def test_the_command_prints_a_row_per_setting_and_collector_mode(capsys: pytest.CaptureFixture[str]) -> None:
    assert coop(["bench-tick", "--agents", "2", "--tracks", "3", "--ticks", "10", "--warmup", "8", "--threads", "1",
                 "--samples", "3", "--forecaster", "lstm", "constant_velocity", "--collector", "paused",
                 "running"]) == 0
    rows = [line.split("|")[1:-1] for line in capsys.readouterr().out.splitlines() if line.startswith("| lstm")
            or line.startswith("| constant_velocity")]
    assert [(r[0].split()[0], r[1].strip()) for r in rows] == [
        ("lstm", "paused"), ("lstm", "running"), ("constant_velocity", "paused"), ("constant_velocity", "running")]
    assert all(r[-1].strip() == "6" for r in rows)
    assert coop(["bench-tick", "--ticks", "5", "--warmup", "5"]) == 2
