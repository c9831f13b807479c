"""The ego's garbage-collector policy (ego/gc_policy.py)."""

import gc

from ego.gc_policy import MIDDLE_EVERY, OLD_EVERY, YOUNG_ALLOCATIONS, quiet_gc


def test_quiet_gc_freezes_what_is_alive_and_collects_less_often() -> None:
    kept = [[i] for i in range(1000)]  # alive at the call: frozen, never scanned again
    before = gc.get_threshold()
    frozen = gc.get_freeze_count()
    try:
        assert quiet_gc() == before
        assert gc.get_threshold() == (YOUNG_ALLOCATIONS, MIDDLE_EVERY, OLD_EVERY)
        assert gc.get_freeze_count() >= frozen + len(kept)
        cycle: list[object] = []
        cycle.append(cycle)  # garbage made afterwards is still collected
        del cycle
        assert gc.collect() >= 1
    finally:
        gc.unfreeze()
        gc.set_threshold(*before)
