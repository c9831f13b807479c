"""`coop bench-ego`: how many TrackBatches per second a real coop-ego process validates, buffers and records.

Starts coop-ego (constant-velocity forecaster, recording on) on a free loopback port, then publishes batches
of `--tracks` tracks from `--agents` agent names as fast as congestion control BLOCK allows, and reads the
ego's own health counters until it has handled them all. Prints the sustained rate beside the publisher's
rate, measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from shared import keys
from shared.bus import free_loopback_port, open_session, reliable_publisher
from shared.config import BusConfig
from shared.timegrid import tick_of
from shared.wire import Header, Health, Track, TrackBatch, decode, encode

HANDLED = ("tracks_accepted", "duplicate", "late", "from_future")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--agents", type=int, default=50)
    p.add_argument("--tracks", type=int, default=20, help="tracks per batch")
    p.add_argument("--messages", type=int, default=20000)


def run(args: argparse.Namespace) -> int:
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    names = [f"a{i:03d}" for i in range(args.agents)]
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
            tracks = [Track(i, rng.normal(size=3), rng.normal(size=3), None, True) for i in range(args.tracks)]
            payloads = []
            base = tick_of(time.time())
            for i in range(args.messages):
                n = i % args.agents
                tick = base + i // args.agents  # each agent advances one tick per batch
                payloads.append((n, encode(TrackBatch(Header(names[n], i, tick, time.time()), tracks))))
            t0 = time.perf_counter()
            for n, data in payloads:
                pubs[n].put(data)
            t_pub = time.perf_counter() - t0
            handled = 0
            while time.perf_counter() - t0 < 120:
                replies = list(session.get(keys.health("bench", "ego1"), timeout=2.0))
                if replies and replies[0].ok is not None:
                    h = decode(replies[0].ok.payload.to_bytes(), Health)
                    handled = sum(h.counters.get(k, 0) for k in HANDLED)
                    if handled >= args.messages:
                        break
                time.sleep(0.05)
            t_ego = time.perf_counter() - t0
    finally:
        ego.terminate()
        ego.wait(timeout=30)
    size = len(payloads[0][1])
    print(f"{args.messages} TrackBatches of {args.tracks} tracks ({size} bytes) from {args.agents} agents")
    print(f"  publisher: {args.messages / t_pub:9.0f} msg/s")
    print(f"  coop-ego : {handled / t_ego:9.0f} msg/s validated, buffered and recorded ({handled} handled)")
    print(f"  ratio ego/publisher: {(handled / t_ego) / (args.messages / t_pub):.2f}")
    return 0 if handled >= args.messages else 1
