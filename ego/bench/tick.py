"""One ego tick in-process, stage by stage: what a site of `agents` cameras x `tracks` pedestrians costs the ego's
main thread, without the bus.

Each tick, every simulated agent's TrackBatch (the walkers of `coop bench-load`, `ego.bench.load.walkers`) is
encoded as the agent would, then decoded and validated as the ego's intake does; `EgoPipeline.process_tick`
fuses them, builds the due windows, forecasts every due pedestrian and steps the online calibration; the
ForecastBatch is encoded. The budget is set to its maximum, so every pedestrian is forecast with every
sample: the figures are the work a tick asks for, not what the budget would let through. The collector's
time and its full (generation 2) collections are counted by `gc.callbacks`.
"""

from __future__ import annotations

import dataclasses
import gc
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import shared.gc_pause
from ego.bench.load import agent_names, ego_config, forecaster_settings, walkers
from ego.config import BudgetConfig, load_ego_config
from ego.forecast.registry import default_model_path, make_forecaster
from ego.pipeline import EgoPipeline
from ego.pose_registry import registry_from_config
from shared.gc_pause import CollectorProbe
from shared.timegrid import time_of
from shared.wire import Header, Track, TrackBatch, decode, encode

# the config's upper bound of tick_budget_ms: no tick is degraded
MAX_BUDGET_MS = next(f.metadata["hi"] for f in dataclasses.fields(BudgetConfig) if f.name == "tick_budget_ms")
FIRST_TICK = 100_000


@dataclass(frozen=True)
class TickStages:
    """Median ms per tick of each stage over the timed ticks, the collector's ms and full collections per
    tick (means), and the forecasts per tick."""

    decode_ms: float
    fuse_ms: float
    forecast_ms: float  # due windows, the forecaster, the online calibration (EgoPipeline's forecast_ms)
    encode_ms: float
    total_ms: float  # median of the per-tick sums
    collector_ms: float
    full_collections: float
    forecasts: float


def bench_ticks(agents: int, tracks: int, kind: str, model: str | None, samples: int, threads: int, ticks: int,
                warmup: int, collector_paused: bool = True) -> TickStages:
    """Steps `ticks` ticks of the site and returns the medians over those after `warmup` (histories filling).
    `collector_paused`: as shipped (`shared.gc_pause`); False measures the codecs with the collector running."""
    names = agent_names(agents)
    cov = np.diag([0.02, 0.02, 0.05])
    rows: list[tuple[float, float, float, float, float, float, int, int]] = []
    before = shared.gc_pause.ENABLED
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "ego.json"
        ego_config(path, names, "tcp/127.0.0.1:7447", Path(tmp) / "rec", forecaster_settings(kind, model, samples, threads),
                   MAX_BUDGET_MS)
        cfg = load_ego_config(path)
        fc = cfg.forecaster
        pipeline = EgoPipeline(cfg, make_forecaster(fc.kind, fc.model, fc.n_samples, fc.threads, fc.parts),
                               registry_from_config(cfg))
        shared.gc_pause.ENABLED = collector_paused
        gc.collect()
        try:
            with CollectorProbe() as probe:
                for k in range(ticks):
                    tick = FIRST_TICK + k
                    payloads = []
                    for i, name in enumerate(names):
                        p, v = walkers(i, tracks, time_of(tick))
                        payloads.append(encode(TrackBatch(Header(name, k, tick, time.time()),
                                                          [Track(j, p[j], v[j], cov, True) for j in range(tracks)])))
                    gc_s, full = probe.seconds, probe.started[2]
                    t0 = time.perf_counter()
                    batches = {b.header.sender: b for b in (decode(x, TrackBatch) for x in payloads)}
                    t1 = time.perf_counter()
                    result = pipeline.process_tick(tick, batches)
                    t2 = time.perf_counter()
                    encode(result.batch)
                    t3 = time.perf_counter()
                    rows.append(((t1 - t0) * 1e3, result.timings_ms["fuse_ms"], result.timings_ms["forecast_ms"],
                                 (t3 - t2) * 1e3, (t3 - t0) * 1e3, (probe.seconds - gc_s) * 1e3,
                                 probe.started[2] - full, len(result.batch.forecasts)))
        finally:
            shared.gc_pause.ENABLED = before
    timed = rows[warmup:]
    med = [statistics.median(r[i] for r in timed) for i in range(5)]
    return TickStages(med[0], med[1], med[2], med[3], med[4], float(np.mean([r[5] for r in timed])),
                      float(np.mean([r[6] for r in timed])), float(np.mean([r[7] for r in timed])))


def describe(kind: str, model: str | None) -> str:
    """A table's name for a forecaster setting: its kind and, for a model file (None: the shipped one), its
    folder, name and hidden size."""
    if kind not in ("lstm", "social"):
        return kind
    from ego.bench.forecast import model_label  # torch and the training code: only for a model file

    return f"{kind} {model_label(Path(model) if model else default_model_path(kind))}"
