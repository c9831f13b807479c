"""The collector waits while a message is encoded or decoded (shared/gc_pause.py, used by every MessageSpec):
no collection starts inside, and the collector's state afterwards is what it was, also after a refusal."""

from __future__ import annotations

import gc
from collections.abc import Iterator

import numpy as np
import pytest

from shared.gc_pause import gc_paused
from shared.wire import Forecast, ForecastBatch, Header, decode, encode
from shared.wire.forecasts import SPEC


def big_batch(n: int = 1000) -> ForecastBatch:
    rng = np.random.default_rng(0)
    covs = np.tile(np.array([[0.5, 0.1], [0.1, 0.7]]), (12, 1, 1))
    fs = [Forecast(i, ["cam1", "cam2"], bool(i % 2), 40, 0.4, rng.normal(size=4), rng.normal(size=(12, 2)), covs)
          for i in range(n)]
    return ForecastBatch(Header("ego", 1, 41, 1.7e9), fs, "lstm", [("cam1", 3), ("cam2", 5)])


@pytest.fixture
def collections() -> Iterator[list[int]]:
    """The generations of the collections that start while the test runs (gc.callbacks)."""
    started: list[int] = []

    def note(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            started.append(info["generation"])

    gc.callbacks.append(note)
    try:
        yield started
    finally:
        gc.callbacks.remove(note)
        gc.enable()


def test_no_collection_starts_while_a_large_batch_is_encoded_and_decoded(collections: list[int]) -> None:
    batch = big_batch()
    gc.collect()
    collections.clear()
    data = encode(batch)  # some 40 000 short-lived lists
    during_encode = len(collections)  # (no allocation here: a collection may start at the next one)
    back = decode(data, ForecastBatch)
    paused = list(collections)
    # the same codec functions, called without the pause
    gc.collect()
    collections.clear()
    again = SPEC.encoder(batch)
    SPEC.decoder(again, None)
    unpaused = list(collections)
    assert again == data and len(back.forecasts) == 1000 and gc.isenabled()
    assert during_encode == 0
    # at most the one young collection that the decoded message's 1000 forecasts start once the decode is over
    assert paused in ([], [0]), paused
    assert len(unpaused) >= 10 and max(unpaused) >= 1, unpaused


def test_the_collector_is_back_after_a_refused_encode_and_a_refused_decode(collections: list[int]) -> None:
    bad = big_batch(3)
    bad.forecasts[1].means = bad.forecasts[1].means + 1e5  # beyond any site: refused
    with pytest.raises(ValueError):
        encode(bad)
    assert gc.isenabled()
    with pytest.raises(Exception, match="malformed|not JSON"):
        decode(b"{" * 10, ForecastBatch)
    assert gc.isenabled()


def test_a_collector_turned_off_by_the_caller_stays_off_and_pauses_nest() -> None:
    try:
        gc.disable()
        encode(big_batch(2))
        assert not gc.isenabled()
    finally:
        gc.enable()
    with gc_paused():
        with gc_paused():
            assert not gc.isenabled()
        assert not gc.isenabled()  # the inner block found it off: the outer one turns it on
    assert gc.isenabled()
