"""How the ego's Python garbage collector runs: less often, and never over what it loaded at start.

CPython collects its youngest generation every 700 container allocations, and the whole heap whenever enough
objects have survived. A tick at site scale allocates hundreds of thousands of short-lived lists (a
ForecastBatch of thousands of forecasts is built as lists before it is written as JSON) and keeps the fusion's
histories alive across ticks, so full collections, each scanning the torch modules, the configuration and
every track, came several times a tick. Measured in-process on a 200 cameras x 20 pedestrians site with
constant velocity: a ForecastBatch of 1024 forecasts took 190 ms to encode with the default collector and 65 ms
without it.

`quiet_gc` runs once, after start-up: it collects, then moves everything alive into the permanent generation
(`gc.freeze`: never scanned again, as nothing loaded at start becomes garbage), and sets the thresholds so that
the youngest generation is collected every YOUNG_ALLOCATIONS allocations instead. Reference cycles are still
collected; only the rhythm changes.
"""

from __future__ import annotations

import gc

YOUNG_ALLOCATIONS = 20_000  # net container allocations between collections of generation 0 (CPython: 700)
MIDDLE_EVERY = 20  # generation-0 collections per generation-1 collection (CPython: 10)
OLD_EVERY = 10  # generation-1 collections per full collection, besides CPython's own 25 % rule (CPython: 10)


def quiet_gc() -> tuple[int, int, int]:
    """Collect, freeze what is alive, and set the ego's thresholds; returns the thresholds it replaced."""
    before = gc.get_threshold()
    gc.collect()
    gc.freeze()
    gc.set_threshold(YOUNG_ALLOCATIONS, MIDDLE_EVERY, OLD_EVERY)
    return before
