"""Wall-clock timing of a call for the benchmarks: median (and minimum) milliseconds over repetitions."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def median_ms(fn: Callable[[], object], reps: int, warmup: int = 2) -> float:
    """Median wall time of `fn` in milliseconds."""
    return timings_ms(fn, reps, warmup)[0]


def timings_ms(fn: Callable[[], object], reps: int, warmup: int = 2) -> tuple[float, float]:
    """Median and minimum wall time of `fn` in milliseconds (the minimum is least disturbed by other load)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000.0)
    return statistics.median(times), min(times)


def alternating_ms(fns: list[Callable[[], object]], reps: int, warmup: int = 2) -> list[tuple[float, float]]:
    """Median and minimum ms of each of `fns`, timed in turn within every repetition (one after the other,
    `reps` rounds), so that load from elsewhere falls on all of them alike."""
    for fn in fns:
        for _ in range(warmup):
            fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(reps):
        for fn, t in zip(fns, times, strict=True):
            t0 = time.perf_counter()
            fn()
            t.append((time.perf_counter() - t0) * 1000.0)
    return [(statistics.median(t), min(t)) for t in times]
