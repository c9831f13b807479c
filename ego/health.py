"""The ego's Health message, built from plain figures: counters, staleness, timings and a status line.

Pure functions: the daemon gathers the figures (ego/intake.py's books, the loop's counters and timings)
and encodes the result; nothing here reads a clock or the bus.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import TypeVar

from shared.wire import Header, Health, encode

T = TypeVar("T")
N = TypeVar("N", int, float)
HEALTH_ENTRIES = 256  # the Health schema's limit per map
COUNT_MAX = 2**53  # the schema's limits of a counter, a staleness (s) and a timing (ms)
STALENESS_MAX_S = 1.0e11
TIMING_MAX_MS = 1.0e9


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
                  backlog_ms: float = 0.0, silent: Iterable[str] = (), faults: Iterable[str] = (),
                  poses: Iterable[str] = ()) -> str:
    """The status line: `faults` first (`recording_failed: …`, `state_not_saved: …`), then `no data from a,b`
    for configured agents never heard from (`silent`), `stale: a,b`, the budget's degradation, `behind: …`
    when `behind` received messages wait (the oldest for `backlog_ms`), `suspect: lanes` (lane names without
    their '~'), then the pose checks' parts (`poses`: `pose changed, tracks withheld: a`, `pose disagrees
    with co-observed pedestrians: b`), joined by '; ', or 'ok' when there is none of them."""
    stale, silent = list(stale), sorted(silent)
    names = sorted(s.lstrip("~") for s in suspects)
    parts = [*faults] + ([f"no data from {','.join(silent)}"] if silent else [])
    parts += ([f"stale: {','.join(stale)}"] if stale else []) + ([budget_status] if budget_status else [])
    if behind:
        parts.append(f"behind: {behind} received messages wait, the oldest {backlog_ms / 1e3:.1f} s")
    parts += [f"suspect: {','.join(names)}"] if names else []
    parts += list(poses)
    return "; ".join(parts) or "ok"


def saturated(values: Mapping[str, N], top: N) -> dict[str, N]:
    """`values` with every value above `top` (the schema's limit) set to `top`: a counter pushed past the
    limit by hostile input reads as the limit instead of making the whole Health unencodable."""
    return {k: min(v, top) for k, v in values.items()}


def build_health(name: str, tick: int, now: float, counters: Mapping[str, int], staleness_s: Mapping[str, float],
                 timings_ms: Mapping[str, float], status: str, agents: frozenset[str] | set[str],
                 coverage: Mapping[str, float] | None = None) -> Health:
    """The Health of ego `name` at `tick` (now: wall clock, s since the epoch, its sent_at), each map cut to
    the schema's limit by `health_map` (agents: the configured agents, whose entries go last) and its values
    saturated at the schema's limits (COUNT_MAX, STALENESS_MAX_S, TIMING_MAX_MS). `coverage`: running shares
    in [0, 1] (the forecast regions' coverage per step, ego/region_calibration.py); a Health with any is
    version 2."""
    return Health(Header(name, tick, tick, now), health_map(saturated(counters, COUNT_MAX), agents),
                  health_map(saturated(staleness_s, STALENESS_MAX_S)),
                  health_map(saturated(timings_ms, TIMING_MAX_MS), agents), status,
                  health_map({k: min(max(v, 0.0), 1.0) for k, v in (coverage or {}).items()}))


def encode_health_or_failure(health: Health, failures: int) -> tuple[bytes, str]:
    """(wire bytes, "") of `health`; if it cannot be encoded (ValueError), the bytes of a Health of the same
    header whose status says so and why, with only the `health_failed` counter (`failures`, this one
    included), and that status: a reader then sees that health is broken, never an older snapshot that may
    say 'ok'."""
    try:
        return encode(health), ""
    except ValueError as exc:
        status = f"health not encodable: {exc}"
        return encode(Health(health.header, {"health_failed": min(failures, COUNT_MAX)}, {}, {}, status)), status
