"""The cyclic garbage collector held off while a message is encoded or decoded, and while the ego processes a
tick (`EgoPipeline.process_tick`), whose temporaries are freed by their counts as well.

Encoding a ForecastBatch of 1000 forecasts builds some 40 000 short-lived lists (the JSON's nested arrays,
then the receiver's check of the bytes). Those allocations start collections in the middle of the encode,
the ones still alive are promoted, and about once per such encode a full collection follows, which scans
the whole heap of the ego (hundreds of milliseconds on a busy node). None of these temporaries can be in a
reference cycle (lists of numbers, freed by their reference counts as the encode returns), so the encode
loses nothing when the collector waits until it has returned. Outside these sections the collector runs
as CPython's default; nothing is frozen and no threshold changes. `ENABLED = False` turns the pause off, for
benchmarks that measure what it saves (`coop bench-tick --collector running`); `CollectorProbe` is what they
measure it with.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Iterator
from contextlib import contextmanager

ENABLED = True


@contextmanager
def gc_paused() -> Iterator[None]:
    """No automatic collection inside the block; the collector is back to its previous state after it, also
    when the block raises. Re-entrant and safe across threads: a block entered while another thread holds the
    collector off leaves it to that thread to turn it on again."""
    was_enabled = gc.isenabled() and ENABLED
    if was_enabled:
        gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


class CollectorProbe:
    """Time spent in the collector and the collections started per generation, while registered in
    `gc.callbacks` (as a context manager)."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self.started = [0, 0, 0]
        self._t0 = 0.0

    @property
    def collections(self) -> int:
        return sum(self.started)

    def __call__(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            self.started[info["generation"]] += 1
        else:
            self.seconds += time.perf_counter() - self._t0

    def __enter__(self) -> CollectorProbe:
        gc.callbacks.append(self)
        return self

    def __exit__(self, *exc: object) -> None:
        gc.callbacks.remove(self)
