"""A running ego fed malformed and hostile payloads over the real bus stays up, counts them, records none."""

from __future__ import annotations

import json
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from shared import keys
from shared.bus import open_session, reliable_publisher
from shared.config import BusConfig
from shared.recording import read_records
from shared.timegrid import STEP_S, Clock, tick_of
from shared.wire import Forecast, ForecastBatch, Header, Health, Track, TrackBatch, decode, encode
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


def test_health_stays_live_after_huge_seqs_and_a_forged_sent_at(free_port: Callable[[], int], tmp_path: Path) -> None:
    """Two batches on cam1's key with seq 2^53 (the schema's limit) push `seq_gap` past what the Health schema
    holds, and one with sent_at 9.9e10 would put cam1's clock 3000 years ahead for CLOCK_WINDOW batches. The
    ego's health still answers, tick after tick (seq_gap saturated at 2^53); the forged timestamp is refused
    (`rejected_sent_at`) and does not blame cam1 (`clock_skewed_cam1`). Before, health froze on an older
    snapshot saying `status: ok`."""
    site = Site(free_port(), tmp_path, speed=2.0)
    site.start_ego()
    site.start_agent("cam1")
    clock = Clock(site.speed, site.epoch)
    tracks = [Track(1, np.array([0.5, 0.0, 4.0]), np.zeros(3), None, True)]
    try:
        with open_session(BusConfig(connect=[site.endpoint])) as s:
            before = health_when(s, lambda h: h.counters.get("tracks_accepted", 0) > 5, 30.0)
            assert before is not None and before.counters.get("tracks_accepted", 0) > 5, before
            pub = reliable_publisher(s, keys.tracks("demo", "cam1"))

            def forged(seq: int, sent_at: float) -> bytes:
                return encode(TrackBatch(Header("cam1", seq, tick_of(clock.now()) + 1, sent_at), tracks))

            for i in range(2):  # the real cam1's next batch restarts its seq books in between
                pub.put(forged(2**53, time.time()))
                health_when(s, lambda h, i=i: h.counters.get("agent_restarted", 0) > i, 10.0)
            pub.put(forged(1, 9.9e10))
            first = health_when(s, lambda h: h.counters.get("seq_gap", 0) >= 2**53, 10.0)
            assert first is not None and first.counters.get("seq_gap", 0) == 2**53, first  # saturated
            later = health_when(s, lambda h: h.header.tick >= first.header.tick + 10, 20.0)
            assert later is not None and later.header.tick >= first.header.tick + 10, "health froze"
            # live and truthful: cam2 is configured but was never started; nothing else is wrong
            assert later.status == "no data from cam2" and later.counters.get("rejected_sent_at", 0) == 1, later
            skewed = later.counters.get("clock_skewed_cam1", 0) - before.counters.get("clock_skewed_cam1", 0)
            assert skewed == 0, later.counters
            assert later.counters.get("health_failed", 0) == 0
            assert site.procs["ego"].poll() is None, site.log("ego")
    finally:
        codes = site.stop()
    assert codes["ego"] == 0, site.log("ego")


LARGE_EGO = """
site: demo
camera: cam2
agents: [cam1, cam2]
forecaster: {kind: constant_velocity}
peer_egos: [ego2]
"""
LARGE_FLOOD_S = 8.0
LARGE_RATE = 25.0  # per key and second
INVENTED = ("evil", "evil2")  # egos nobody configured


def large_forecast_batch(sender: str) -> bytes:
    """A valid ForecastBatch of 1024 forecasts (a quarter of the wire's most), about 740 KB."""
    rng = np.random.default_rng(3)
    a = rng.uniform(0.05, 0.3, (12, 2, 2))
    covs = a @ np.swapaxes(a, 1, 2) + 0.01 * np.eye(2)
    fs = [Forecast(g, ["cam1"], False, 1_000, 0.4, rng.uniform(2, 9, 4), rng.uniform(2, 9, (12, 2)), covs)
          for g in range(1024)]
    return encode(ForecastBatch(Header(sender, 1, 1_000, time.time()), fs, "constant_velocity", [("cam1", 1)]))


def test_large_valid_messages_of_other_egos_do_not_starve_the_agents(free_port: Callable[[], int],
                                                                     tmp_path: Path) -> None:
    """LARGE_RATE valid 740 KB ForecastBatches a second on each of two invented egos' keys and as many on the
    key of a configured peer ego (ego2), for LARGE_FLOOD_S, while cam1 and cam2 run on a real-time clock. The
    invented egos' cost nothing but a count (`rejected_unknown_sender`: none decoded, none recorded); the peer's lane
    goes over its work budget and is served only when the agents' lanes are empty and there is time left. Every
    tick of the flood has its forecast and nearly all of them use both agents' batches. Before, each one was
    decoded on the ego's only thread between the agents' batches."""
    cfg = tmp_path / "ego.yaml"
    cfg.write_text(LARGE_EGO)
    site = Site(free_port(), tmp_path, speed=1.0)
    site.start_ego("--config", str(cfg))
    for cam in ("cam1", "cam2"):
        site.start_agent(cam)
    forecasts: list[tuple[float, ForecastBatch]] = []
    try:
        with open_session(BusConfig(connect=[site.endpoint])) as s:
            s.declare_subscriber(keys.forecasts("demo", "ego1"), lambda sample: forecasts.append(
                (time.monotonic(), decode(sample.payload.to_bytes(), ForecastBatch))))
            wait_until(lambda: any({"cam1", "cam2"} <= {a for a, _ in fb.inputs} for _, fb in forecasts), 30.0,
                       "a forecast from both agents' batches")
            before = query_health(s)
            assert before is not None
            pubs = {who: s.declare_publisher(keys.forecasts("demo", who), congestion_control=zenoh.CongestionControl.BLOCK)
                    for who in (*INVENTED, "ego2")}
            data = {who: large_forecast_batch(who) for who in pubs}
            sent = dict.fromkeys(pubs, 0)
            t0 = time.monotonic()
            while (now := time.monotonic() - t0) < LARGE_FLOOD_S:
                for who, pub in pubs.items():
                    if sent[who] < now * LARGE_RATE:
                        pub.put(data[who])
                        sent[who] += 1
                time.sleep(0.005)
            t1 = time.monotonic()
            invented = sum(sent[who] for who in INVENTED)
            after = health_when(s, lambda h: h.counters.get("rejected_unknown_sender", 0)
                                - before.counters.get("rejected_unknown_sender", 0) >= invented, 20.0)
            assert after is not None
            assert site.procs["ego"].poll() is None, site.log("ego")
    finally:
        codes = site.stop()
    assert codes["ego"] == 0, site.log("ego")
    during = [fb for t, fb in forecasts if t0 + 0.5 <= t <= t1]
    ticks = [fb.header.tick for fb in during]
    both = sum({"cam1", "cam2"} <= {a for a, _ in fb.inputs} for fb in during)
    c0, c1 = before.counters, after.counters
    print(f"\nlarge flood: {sent} in {t1 - t0:.1f} s; {len(ticks)} forecast ticks, {both} with both agents' batches; "
          f"{len(ticks) / (t1 - t0 - 0.5):.2f} forecast batches/s; counters "
          f"{ {k: c1.get(k, 0) - c0.get(k, 0) for k in ('rejected_unknown_sender', 'late', 'dropped_queue_full')} }")
    assert sum(sent.values()) >= len(sent) * LARGE_RATE * LARGE_FLOOD_S * 0.9  # the flood went out
    assert ticks and ticks == list(range(ticks[0], ticks[0] + len(ticks)))  # no tick without its forecast
    assert len(ticks) >= (t1 - t0 - 0.5) / STEP_S - 2
    assert both >= 0.9 * len(ticks), (both, len(ticks))
    assert c1.get("rejected_unknown_sender", 0) - c0.get("rejected_unknown_sender", 0) == invented
    (path,) = site.recordings()
    topics = Counter(r.topic for r in read_records(path))
    assert all(topics[keys.forecasts("demo", who)] == 0 for who in INVENTED)  # the invented egos': not recorded
    assert 0 < topics[keys.forecasts("demo", "ego2")] <= sent["ego2"]  # the peer's: recorded, as far as valid
