"""The wire codec's cost on the messages that dominate a site's traffic, beside the standard library's JSON.

`bench_wire` times decode + validate of one TrackBatch of 20 tracks with covariances (what an agent sends
every 0.4 s; the ego takes 50 of them a tick at a large site) and encode of one ForecastBatch of 20 forecasts
(what the ego publishes each tick), each beside the plain parse or dump of the same JSON, the floor any JSON
codec stands on.

`bench_collector` times the encode of one large ForecastBatch (1000 forecasts: a 50-camera site) inside a
heap of many live objects (as a busy ego holds), with the collector paused as every MessageSpec does
(`shared.gc_pause`) and without, alternately; and the same batch's encode as shipped (fields checked on the
arrays) against the check it replaced (the bytes decoded again), alternately, the collector paused in both.
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared.gc_pause import CollectorProbe, gc_paused
from shared.wire.codec import encode_json
from shared.wire.forecasts import _DECODER as FORECAST_DECODER
from shared.wire.forecasts import NAME as FORECAST_NAME
from shared.wire.forecasts import SPEC as FORECASTS
from shared.wire.forecasts import Forecast, ForecastBatch, decode_forecast_batch, encode_forecast_batch
from shared.wire.forecasts import _wire as forecast_wire
from shared.wire.header import Header
from shared.wire.tracks import Track, TrackBatch, decode_track_batch, encode_track_batch

BENCH_TRACKS = 20
BENCH_FORECASTS = 20


def track_batch(n: int = BENCH_TRACKS) -> TrackBatch:
    """n tracks with positions, velocities and (positive definite) covariances, seeded."""
    rng = np.random.default_rng(0)
    tracks = []
    for i in range(n):
        a = rng.normal(size=(3, 3)) * 0.1
        tracks.append(Track(i, rng.normal(size=3) * 5.0, rng.normal(size=3), a @ a.T + 0.01 * np.eye(3), True))
    return TrackBatch(Header("cam1", 1234, 4_280_000_000, 1_712_000_000.123456), tracks)


def forecast_batch(n: int = BENCH_FORECASTS) -> ForecastBatch:
    """n forecasts of 12 steps with covariances, seeded."""
    rng = np.random.default_rng(1)
    fs = []
    for i in range(n):
        a = rng.normal(size=(12, 2, 2)) * 0.3
        fs.append(Forecast(i, ["cam1", "cam2"], bool(i % 2), 4_280_000_000, 0.4 * (i % 3), rng.normal(size=4) * 3,
                           rng.normal(size=(12, 2)).cumsum(axis=0), a @ a.transpose(0, 2, 1)))
    return ForecastBatch(Header("ego1", 99, 4_280_000_001, 1_712_000_000.5), fs, "lstm", [("cam1", 1234)])


def per_call_s(fn: Callable[[], Any], calls: int, rounds: int) -> float:
    """Median over `rounds` of the mean time of one call of `fn` (s), `calls` calls a round."""
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - t0) / calls)
    return float(np.median(times))


@dataclass(frozen=True)
class WireBench:
    """Seconds per call, and the sizes of the two messages in bytes."""

    track_bytes: int
    forecast_bytes: int
    decode_json_s: float  # json.loads of the TrackBatch: the floor
    decode_wire_s: float  # shared.wire: parse, validate, numpy arrays, covariance checks
    encode_json_s: float  # json.dumps of the ForecastBatch's JSON object: the floor
    encode_wire_s: float  # shared.wire: rounding, bytes, validation of the bytes
    decode_forecasts_wire_s: float  # for completeness: the ForecastBatch decoded by shared.wire


def bench_wire(calls: int = 2000, rounds: int = 7) -> WireBench:
    """Time the codec (see the module docstring); every call is checked to give the expected result once."""
    tb, fb = track_batch(), forecast_batch()
    tracks = encode_track_batch(tb)
    forecasts = encode_forecast_batch(fb)
    assert len(decode_track_batch(tracks, {"cam1"}).tracks) == BENCH_TRACKS
    doc = json.loads(forecasts)
    assert json.dumps(doc, separators=(",", ":")).encode() == forecasts
    return WireBench(
        len(tracks), len(forecasts),
        per_call_s(lambda: json.loads(tracks), calls, rounds),
        per_call_s(lambda: decode_track_batch(tracks, {"cam1"}), calls, rounds),
        per_call_s(lambda: json.dumps(doc, separators=(",", ":")), calls, rounds),
        per_call_s(lambda: encode_forecast_batch(fb), calls, rounds),
        per_call_s(lambda: decode_forecast_batch(forecasts), calls, rounds),
    )


@dataclass(frozen=True)
class CollectorBench:
    """Median ms of one encode of a `forecasts`-forecast batch among `heap_objects` live tracked objects, with
    the collector paused (as shipped) and not, and the collections each started (total over all calls)."""

    forecasts: int
    heap_objects: int
    paused_ms: float
    unpaused_ms: float
    paused_collections: int
    unpaused_collections: int


def alternating_ms(fns: list[Callable[[], object]], rounds: int) -> tuple[list[float], list[int]]:
    """Median ms of each of `fns`, called in turn within every round, and the collections started during
    each one's calls (all rounds)."""
    times: list[list[float]] = [[] for _ in fns]
    collections = [0] * len(fns)
    with CollectorProbe() as probe:
        for _ in range(rounds):
            for i, fn in enumerate(fns):
                before = probe.collections
                t0 = time.perf_counter()
                fn()
                times[i].append((time.perf_counter() - t0) * 1e3)
                collections[i] += probe.collections - before
    return [statistics.median(t) for t in times], collections


def bench_collector(forecasts: int = 1000, heap_objects: int = 500_000, rounds: int = 9) -> CollectorBench:
    """See the module docstring; the two alternate within every round."""
    heap = [{"tick": i, "sources": ["cam1"]} for i in range(heap_objects // 2)]  # a dict and a list each
    batch = forecast_batch(forecasts)
    paused, unpaused = (lambda: FORECASTS.encode(batch)), (lambda: FORECASTS.encoder(batch))
    assert paused() == unpaused()
    (paused_ms, unpaused_ms), (paused_n, unpaused_n) = alternating_ms([paused, unpaused], rounds)
    del heap
    return CollectorBench(forecasts, heap_objects, paused_ms, unpaused_ms, paused_n, unpaused_n)


def bench_large_checks(forecasts: int = 1000, rounds: int = 9) -> tuple[float, float]:
    """Median ms of encoding one `forecasts`-forecast batch as shipped and by the check it replaced (encode
    unchecked, then decode the bytes with the receiver's decoder), alternately; both give the same bytes."""
    batch = forecast_batch(forecasts)

    def shipped() -> bytes:
        return FORECASTS.encode(batch)

    def decoded_again() -> bytes:
        with gc_paused():
            return encode_json(forecast_wire(batch, check=False), (batch.model,), FORECAST_DECODER, FORECAST_NAME)

    assert shipped() == decoded_again()
    (arrays_ms, decoded_ms), _ = alternating_ms([shipped, decoded_again], rounds)
    return arrays_ms, decoded_ms
