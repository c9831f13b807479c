"""The ego's Health message, built from plain figures: counters, staleness, timings and a status line.

Pure functions: the daemon gathers the figures (ego/intake.py's books, the loop's counters and timings)
and encodes the result; nothing here reads a clock or the bus.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import TypeVar

from shared.wire import Header, Health

T = TypeVar("T")
HEALTH_ENTRIES = 256  # the Health schema's limit per map


def health_map(values: Mapping[str, T], agents: frozenset[str] | set[str] = frozenset()) -> dict[str, T]:
    """At most HEALTH_ENTRIES entries (the schema's limit), site-wide ones before those of single agents
    (keys `<name>_<agent>`), each in key order, so a very large site cannot make its own health unencodable."""
    if len(values) <= HEALTH_ENTRIES:
        return dict(values)
    suffixes = tuple(f"_{a}" for a in agents)
    ordered = sorted(values, key=lambda k: (k.endswith(suffixes), k))
    return {k: values[k] for k in ordered[:HEALTH_ENTRIES]}


def clock_timings(offsets_s: Mapping[str, float]) -> dict[str, float]:
    """agent -> clock offset (s, its clock minus ours) as timings: `clock_ahead_ms_<a>` or
    `clock_behind_ms_<a>`, in ms >= 0 (the schema's timings are >= 0: the sign goes into the name)."""
    out = {}
    for a, offset_s in offsets_s.items():
        offset = offset_s * 1e3
        out[f"clock_{'ahead' if offset >= 0 else 'behind'}_ms_{a}"] = abs(offset)
    return out


def health_status(stale: Iterable[str], budget_status: str, suspects: Iterable[str], behind: int = 0,
                  backlog_ms: float = 0.0, faults: Iterable[str] = ()) -> str:
    """The status line: `faults` first (`recording_failed: …`, `state_not_saved: …`), `stale: a,b`, the
    budget's degradation, `behind: …` when `behind` received messages wait (the oldest for `backlog_ms`),
    `suspect: lanes` (lane names without their '~'), joined by '; ', or 'ok' when there is none of them."""
    stale = list(stale)
    names = sorted(s.lstrip("~") for s in suspects)
    parts = [*faults] + ([f"stale: {','.join(stale)}"] if stale else []) + ([budget_status] if budget_status else [])
    if behind:
        parts.append(f"behind: {behind} received messages wait, the oldest {backlog_ms / 1e3:.1f} s")
    parts += [f"suspect: {','.join(names)}"] if names else []
    return "; ".join(parts) or "ok"


def build_health(name: str, tick: int, now: float, counters: Mapping[str, int], staleness_s: Mapping[str, float],
                 timings_ms: Mapping[str, float], status: str, agents: frozenset[str] | set[str]) -> Health:
    """The Health of ego `name` at `tick` (now: wall clock, s since the epoch, its sent_at), each map cut to
    the schema's limit by `health_map` (agents: the configured agents, whose entries go last)."""
    return Health(Header(name, tick, tick, now), health_map(counters, agents), health_map(staleness_s),
                  health_map(timings_ms, agents), status)
