"""What a recording holds: topics, counts, schemas, time span, gaps, the agent -> forecast latency and how much
the forecasts jump from tick to tick (shared/forecast_jump.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shared import keys
from shared.errors import MessageError
from shared.forecast_jump import forecast_jump
from shared.recording import Damage, check_mcap, read_records
from shared.wire import FORECAST_BATCH, TRACK_BATCH, ForecastBatch, TrackBatch, decode


def summarize(path: Path, gap_factor: float = 2.5) -> dict[str, object]:
    """Per topic: count, schema, first/last log time (s), median interval and gaps; `truncated` the offset
    where a torn tail begins (a crash before the summary was written) or None, `damaged_chunks` the offsets
    of chunks left out, `damage` both in one line. Raises RecordingError (a CoopError) if the file cannot be
    read or is not an MCAP file."""
    check_mcap(path)
    times: dict[str, list[int]] = {}
    sizes: dict[str, int] = {}
    schema_of: dict[str, str] = {}
    damage = Damage()
    for rec in read_records(path, recover=True, damage=damage):
        times.setdefault(rec.topic, []).append(rec.log_time_ns)
        sizes[rec.topic] = sizes.get(rec.topic, 0) + len(rec.data)
        schema_of[rec.topic] = rec.schema
    latency = forecast_latency(path)
    jump = recording_jump(path)
    topics = {}
    all_t = [t for ts in times.values() for t in ts]
    for topic, ts in sorted(times.items()):
        arr = np.sort(np.array(ts, dtype=np.int64)) / 1e9
        d = np.diff(arr)
        med = float(np.median(d)) if len(d) else 0.0
        gaps = [
            {"after_s": round(float(arr[i] - arr[0]), 3), "length_s": round(float(d[i]), 3)}
            for i in np.nonzero(d > gap_factor * med)[0]
        ] if med > 0 else []
        topics[topic] = {
            "schema": schema_of[topic], "count": len(ts), "bytes": sizes[topic],
            "first_s": float(arr[0]), "last_s": float(arr[-1]), "median_interval_s": round(med, 4), "gaps": gaps,
        }
    span = (max(all_t) - min(all_t)) / 1e9 if all_t else 0.0
    return {
        "file": str(path), "bytes": path.stat().st_size, "messages": len(all_t), "span_s": round(span, 3),
        "truncated": damage.torn_at, "damaged_chunks": damage.chunks, "damage": damage.describe(), "topics": topics, "latency_ms": latency,
        "bytes_per_minute": round(path.stat().st_size / span * 60.0) if span > 0 else None,
        "forecast_jump": jump,
    }


def forecast_latency(path: Path) -> dict[str, float] | None:
    """Agent publish -> ego forecast publish, from the messages' own `sent_at` stamps: for each ForecastBatch,
    its sent_at minus the latest sent_at of the TrackBatches it was computed from. p50/p99/max in ms."""
    sent: dict[tuple[str, int], float] = {}
    lat = []
    for rec in read_records(path, recover=True):
        try:
            if keys.leaf_of(rec.topic) == TRACK_BATCH.leaf:
                b = decode(rec.data, TrackBatch)
                sent[(b.header.sender, b.header.seq)] = b.header.sent_at
            elif keys.leaf_of(rec.topic) == FORECAST_BATCH.leaf:
                f = decode(rec.data, ForecastBatch)
                inputs = [sent[i] for i in f.inputs if i in sent]
                if inputs:
                    lat.append((f.header.sent_at - max(inputs)) * 1e3)
        except MessageError:
            continue
    if not lat:
        return None
    a = np.array(lat)
    return {"n": len(a), "p50": round(float(np.percentile(a, 50)), 2), "p99": round(float(np.percentile(a, 99)), 2),
            "max": round(float(a.max()), 2)}


def recording_jump(path: Path) -> dict[str, object] | None:
    """`forecast_jump` of every ForecastBatch in the file (JumpStats.as_dict), None if no gid was forecast from
    two consecutive observation ticks."""
    batches = []
    for rec in read_records(path, recover=True):
        if keys.leaf_of(rec.topic) == FORECAST_BATCH.leaf:
            try:
                batches.append(decode(rec.data, ForecastBatch))
            except MessageError:
                continue
    stats = forecast_jump(batches)
    return stats.as_dict() if stats.pairs else None
