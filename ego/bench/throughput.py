"""How many TrackBatches per second a real coop-ego process validates, buffers and records (`coop bench-ego`).

Starts coop-ego (constant-velocity forecaster, recording on) on a free loopback port, then publishes batches
of `tracks` tracks from `agents` agent names as fast as congestion control BLOCK allows, and reads the ego's
own health counters until it has handled them all: the sustained rate beside the publisher's, one run.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared import keys
from shared.bus import free_loopback_port, open_session, reliable_publisher
from shared.config import BusConfig
from shared.timegrid import tick_of
from shared.wire import Header, Health, Track, TrackBatch, decode, encode

HANDLED = ("tracks_accepted", "duplicate", "late", "from_future")


@dataclass(frozen=True)
class Throughput:
    """`messages` batches of `batch_bytes` each sent in `publish_s` seconds; the ego had handled `handled` of
    them (its counters in HANDLED) `ego_s` seconds after the first was sent."""

    messages: int
    batch_bytes: int
    publish_s: float
    handled: int
    ego_s: float

    @property
    def publisher_rate(self) -> float:
        """Batches per second the publisher put."""
        return self.messages / self.publish_s

    @property
    def ego_rate(self) -> float:
        """Batches per second the ego handled."""
        return self.handled / self.ego_s


def measure_throughput(agents: int, tracks: int, messages: int, timeout_s: float = 120.0) -> Throughput:
    """Runs one coop-ego and floods it with `messages` TrackBatches of `tracks` tracks, round-robin over
    `agents` agents (each one tick further per batch); waits at most `timeout_s` for the ego to handle them."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    names = [f"a{i:03d}" for i in range(agents)]
    tmp = Path(tempfile.mkdtemp(prefix="coop-bench-"))
    cfg = tmp / "ego.yaml"
    cfg.write_text(json.dumps({"site": "bench", "camera": names[0], "agents": names,
                               "recording": {"dir": str(tmp)}, "bus": {"listen": [endpoint]}}))
    ego = subprocess.Popen([sys.executable, "-m", "ego.daemon", "--config", str(cfg)], stderr=subprocess.DEVNULL)
    rng = np.random.default_rng(0)
    try:
        with open_session(BusConfig(connect=[endpoint])) as session:
            # publish only once the ego answers: it subscribes before it declares its health queryable
            t_up = time.perf_counter()
            while not any(r.ok is not None for r in session.get(keys.health("bench", "ego1"), timeout=1.0)):
                if time.perf_counter() - t_up > 60 or ego.poll() is not None:
                    raise RuntimeError("coop-ego did not come up")
                time.sleep(0.2)
            pubs = [reliable_publisher(session, keys.tracks("bench", n)) for n in names]
            batch = [Track(i, rng.normal(size=3), rng.normal(size=3), None, True) for i in range(tracks)]
            payloads = []
            base = tick_of(time.time())
            for i in range(messages):
                n = i % agents
                tick = base + i // agents  # each agent advances one tick per batch
                payloads.append((n, encode(TrackBatch(Header(names[n], i, tick, time.time()), batch))))
            t0 = time.perf_counter()
            for n, data in payloads:
                pubs[n].put(data)
            t_pub = time.perf_counter() - t0
            handled = 0
            while time.perf_counter() - t0 < timeout_s:
                replies = list(session.get(keys.health("bench", "ego1"), timeout=2.0))
                if replies and replies[0].ok is not None:
                    h = decode(replies[0].ok.payload.to_bytes(), Health)
                    handled = sum(h.counters.get(k, 0) for k in HANDLED)
                    if handled >= messages:
                        break
                time.sleep(0.05)
            t_ego = time.perf_counter() - t0
    finally:
        ego.terminate()
        ego.wait(timeout=30)
    return Throughput(messages, len(payloads[0][1]), t_pub, handled, t_ego)
