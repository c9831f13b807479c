"""`coop inspect LOG.mcap`: topics, message counts, schemas, time span and gaps of a recording, and how much its
forecasts jump from tick to tick (jump: the same horizon's mean of consecutive forecasts; revision: the
forecasts of the same instant; shared/forecast_jump.py)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from shared.errors import CoopError
from shared.recording_summary import summarize


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", help="MCAP file")
    p.add_argument("--gap-factor", type=float, default=2.5,
                   help="report a gap where messages on a topic pause longer than this many median intervals")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    """Exit status: 0 done (a truncated or damaged file too: it says what was left out), 2 a file that cannot
    be read or is no MCAP file."""
    try:
        s = summarize(Path(args.log), args.gap_factor)
    except CoopError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    print(f"{s['file']}: {s['messages']} messages, {s['bytes']} bytes, span {s['span_s']} s"
          + (f"  ({s['damage']}: every intact chunk read)" if s["damage"] else ""))
    if s["latency_ms"]:
        lt = s["latency_ms"]
        print(f"  agent publish -> forecast: p50 {lt['p50']} ms, p99 {lt['p99']} ms, max {lt['max']} ms "  # type: ignore[index]
              f"over {lt['n']} ticks; {s['bytes_per_minute']} bytes per minute")  # type: ignore[index]
    if s["forecast_jump"]:
        print_jump(s["forecast_jump"])  # type: ignore[arg-type]
    topics = s["topics"]
    assert isinstance(topics, dict)
    tw = max((len(topic) for topic in topics), default=0)
    sw = max((len(t["schema"]) for t in topics.values()), default=0)
    for topic, t in topics.items():
        print(f"  {topic:{tw}s}  {t['schema']:{sw}s} {t['count']:7d} msgs  every {t['median_interval_s']:.3f} s  "
              f"{len(t['gaps'])} gaps")
        for g in t["gaps"][:5]:
            print(f"      gap of {g['length_s']} s at +{g['after_s']} s")
    return 0


def print_jump(j: dict[str, Any]) -> None:
    """The forecast jump table (shared/forecast_jump.py): per horizon, median and p90 in m."""
    mo = j["motion_m"]
    print(f"  forecast jump over {j['pairs']} pairs of consecutive forecasts (the fused position moves median "
          f"{mo['median']} m, p90 {mo['p90']} m per tick); m:")
    hs = j["horizons"]
    print("    horizon s        " + "".join(f"{h['horizon_s']:6.1f}" for h in hs))
    for name, field, stat in (("jump median", "jump_m", "median"), ("jump p90", "jump_m", "p90"),
                              ("jump max", "jump_m", "max"), ("revision median", "revision_m", "median"),
                              ("revision p90", "revision_m", "p90")):
        print(f"    {name:17s}" + "".join(f"{h[field][stat]:6.2f}" for h in hs))
