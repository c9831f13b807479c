"""An overloaded ego never loses recorded data silently: a real coop-ego flooded with valid TrackBatches faster
than it handles them, stopped (SIGTERM) while its inbox still holds thousands, records every one it received
(recording.stop_drain_s), or, when it may not wait, counts exactly those it did not record
(`unrecorded_at_stop`, in its last log line); while it is behind, health says so."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from shared import keys
from shared.bus import free_loopback_port, open_session, reliable_publisher
from shared.config import BusConfig
from shared.programs import program_argv
from shared.recording import read_records
from shared.timegrid import tick_of
from shared.wire import Header, Track, TrackBatch, encode
from tests.daemons import query_health, wait_until

pytestmark = pytest.mark.slow
AGENTS = [f"a{i:02d}" for i in range(20)]
MESSAGES = 5000
TRACKS = 256  # per batch: a batch takes the ego far longer to validate than the publisher to put it
COV = np.diag([0.01, 0.01, 0.04])  # on every track: its check is most of a batch's validation (28 kB a batch)


def flood_and_stop(tmp_path: Path, stop_drain_s: float) -> tuple[dict[str, int], int]:
    """Floods a fresh coop-ego with MESSAGES valid batches, SIGTERMs it as soon as the last is out; returns
    its final counters (its 'ego stopped' log line) and the track batches in its recording. Before the stop,
    its health must say that it is behind."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    cfg = tmp_path / "ego.yaml"
    cfg.write_text(json.dumps({"site": "ov", "camera": AGENTS[0], "agents": AGENTS,
                               "forecaster": {"kind": "constant_velocity"}, "bus": {"listen": [endpoint]},
                               "recording": {"dir": str(tmp_path / "rec"), "stop_drain_s": stop_drain_s}}))
    log = tmp_path / "ego.log"
    with log.open("wb") as out:
        ego = subprocess.Popen([*program_argv("coop-ego"), "--config", str(cfg)], stdout=out, stderr=out)
    statuses = []
    try:
        # the health queries go on a link of their own: on the flooding session they would queue behind
        # megabytes of batches and reach the ego only once it has caught up
        with open_session(BusConfig(connect=[endpoint])) as s, open_session(BusConfig(connect=[endpoint])) as q:
            wait_until(lambda: query_health(q, "ov") is not None, 60.0, "the ego's health queryable")
            pubs = [reliable_publisher(s, keys.tracks("ov", a)) for a in AGENTS]
            tracks = [Track(i, np.array([0.1 * i, 0.0, 5.0]), np.zeros(3), COV, True) for i in range(TRACKS)]
            base = tick_of(time.time())
            payloads = [encode(TrackBatch(Header(AGENTS[i % len(AGENTS)], i // len(AGENTS), base + i // len(AGENTS),
                                                 time.time()), tracks)) for i in range(MESSAGES)]
            for i, data in enumerate(payloads):  # encoded beforehand: put as fast as BLOCK lets them go
                pubs[i % len(AGENTS)].put(data)

            def behind() -> bool:
                h = query_health(q, "ov")
                statuses.append(f"queued {h.counters.get('queued', 0)}: {h.status}" if h else "no answer")
                # every batch has arrived (queued) and the ego is still working through them
                return h is not None and h.counters.get("queued", 0) == MESSAGES and "behind: " in h.status

            # the 5000 batches are about 140 MB; on a busy machine their receipt alone may take over 10 s
            try:
                wait_until(behind, 30.0, "a health status saying the ego is behind, with every batch received")
            except AssertionError as exc:
                raise AssertionError(f"{exc}; the last health answers: {statuses[-3:]}") from None
            for p in pubs:
                p.undeclare()
        ego.send_signal(signal.SIGTERM)
        assert ego.wait(timeout=60) == 0, log.read_text()[-3000:]
    finally:
        if ego.poll() is None:
            ego.kill()
    text = log.read_text()
    counters = json.loads(re.findall(r"ego stopped: (\{.*\})$", text, re.M)[-1])
    recorded = sum(1 for f in sorted((tmp_path / "rec").glob("*.mcap")) for r in read_records(f)
                   if r.topic.endswith("/tracks"))
    return counters, recorded


def test_a_stopped_ego_records_everything_it_received(tmp_path: Path) -> None:
    counters, recorded = flood_and_stop(tmp_path, stop_drain_s=30.0)
    assert counters["queued"] == MESSAGES  # every batch reached the ego (congestion control BLOCK)
    assert "dropped_queue_full" not in counters, counters  # the flood fits the inbox (LANE_ITEMS, LANE_BYTES)
    assert recorded == MESSAGES and "unrecorded_at_stop" not in counters, counters


def test_an_ego_that_may_not_wait_counts_what_it_did_not_record(tmp_path: Path) -> None:
    counters, recorded = flood_and_stop(tmp_path, stop_drain_s=0.0)
    left = counters.get("unrecorded_at_stop", 0)
    assert left > 0, counters  # the flood outran the ego: without a drain at stop, these were lost unsaid
    assert recorded + left == counters["queued"] == MESSAGES, (recorded, left, counters)
