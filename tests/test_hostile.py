"""A running ego fed malformed and hostile payloads over the real bus stays up, counts them, records none."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from shared.bus import open_session
from shared.config import BusConfig
from shared.recording import read_records
from shared.wire import ForecastBatch, Header, Health, Track, TrackBatch, decode, encode
from tests.daemons import Site, health_when, query_health, wait_until

pytestmark = pytest.mark.slow


def hostile_payloads() -> list[tuple[str, bytes]]:
    good = json.loads(encode(TrackBatch(Header("cam1", 10**9, 1, 1.0), [Track(1, np.ones(3), np.zeros(3), None, True)])))
    out: list[tuple[str, bytes]] = []
    key = "coop/demo/cam1/tracks"
    out += [(key, b"")] * 50 + [(key, b"\x00\xff" * 100)] * 50 + [(key, b"{" * 5000)] * 20
    out += [(key, b"[" * 200_000)] * 5  # deep nesting
    out += [(key, b'{"a":"' + b"x" * 400_000 + b'"}')] * 5  # oversized
    out += [(key, json.dumps(dict(good, version=99)).encode())] * 50
    nan = json.dumps(good, separators=(",", ":")).replace('"p":[1.0', '"p":[NaN').encode()
    assert b"NaN" in nan
    out += [(key, nan)] * 50
    out += [(key, json.dumps(dict(good, tracks=[dict(good["tracks"][0], v=[1e6, 0, 0])])).encode())] * 50
    # a well-formed batch from a sender nobody configured, and one claiming another agent's name
    out += [("coop/demo/cam9/tracks", json.dumps(dict(good, sender="cam9")).encode())] * 50
    out += [(key, json.dumps(dict(good, sender="cam2")).encode())] * 50
    return out


EXPECTED = {"rejected_malformed": 100, "rejected_too_large": 5, "rejected_version": 50, "rejected_non_finite": 50,
            "rejected_out_of_range": 50, "rejected_unknown_sender": 50, "rejected_sender_mismatch": 50}


def test_ego_survives_hostile_stream(free_port: Callable[[], int], tmp_path: Path) -> None:
    site = Site(free_port(), tmp_path, speed=2.0)
    site.start_ego()
    site.start_agent("cam1")
    try:
        with open_session(BusConfig(connect=[site.endpoint])) as s:
            # the ego answers: its subscriber (declared before its queryables) is known to this session
            wait_until(lambda: query_health(s), 20.0, "the ego's health")
            payloads = hostile_payloads()
            pubs = {k: s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in {k for k, _ in payloads}}
            for k, data in payloads:
                pubs[k].put(data)

            def all_counted(h: Health) -> bool:
                c = h.counters
                return all(c.get(k, 0) >= n for k, n in EXPECTED.items()) and c.get("ticks", 0) > 10 \
                    and c.get("tracks_accepted", 0) > 5

            health = health_when(s, all_counted, 30.0)  # (each counted once: checked below)
            assert site.procs["ego"].poll() is None, site.log("ego")
        assert health is not None
        c = health.counters
        assert c.get("rejected_malformed", 0) >= 100
        assert c.get("rejected_too_large", 0) >= 5
        assert c.get("rejected_version", 0) == 50
        assert c.get("rejected_non_finite", 0) == 50
        assert c.get("rejected_out_of_range", 0) == 50
        assert c.get("rejected_unknown_sender", 0) == 50
        assert c.get("rejected_sender_mismatch", 0) == 50
        assert c.get("tracks_accepted", 0) > 5  # the real agent still gets through
        assert c.get("ticks", 0) > 10
    finally:
        codes = site.stop()
    assert codes["ego"] == 0, site.log("ego")
    (path,) = site.recordings()
    recs = list(read_records(path))
    for r in recs:  # the record holds only valid messages
        if r.topic.endswith("/tracks"):
            assert decode(r.data, TrackBatch, {"cam1", "cam2"}).header.sender == "cam1"
    forecasts = [decode(r.data, ForecastBatch) for r in recs if r.topic.endswith("/forecasts")]
    ticks = [f.header.tick for f in forecasts]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))  # it kept forecasting through the flood
