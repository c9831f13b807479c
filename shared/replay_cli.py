"""`coop replay LOG.mcap`: republish the agents' traffic of a recording with its original timing.

By default ticks are shifted so the first recorded tick becomes the current one (a live ego accepts them as
fresh); `--raw` sends the recorded bytes unchanged.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

from shared import keys
from shared.bus import open_session, reliable_publisher
from shared.config import DEFAULT_ENDPOINT, BusConfig
from shared.errors import MessageError
from shared.messages import TrackBatch, decode, encode
from shared.recording import read_records
from shared.timegrid import tick_of


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", help="MCAP file")
    p.add_argument("--speed", type=float, default=1.0, help="timing factor (2 = twice as fast)")
    p.add_argument("--connect", action="append", default=None, help=f"Zenoh endpoint (default {DEFAULT_ENDPOINT})")
    p.add_argument("--raw", action="store_true", help="send recorded bytes as they are (no retiming)")


def run(args: argparse.Namespace) -> int:
    records = [r for r in read_records(Path(args.log), recover=True) if keys.leaf_of(r.topic) == "tracks"]
    if not records:
        print(f"{args.log}: no agent tracks to replay")
        return 1
    records.sort(key=lambda r: r.log_time_ns)
    shift = 0
    if not args.raw:
        first = decode(records[0].data, TrackBatch)
        shift = tick_of(time.time()) + 1 - first.header.tick
    bus = BusConfig(connect=args.connect or [DEFAULT_ENDPOINT])
    sent = bad = 0
    with open_session(bus) as session:
        pubs = {}
        tokens = {}
        for topic in sorted({r.topic for r in records}):
            pubs[topic] = reliable_publisher(session, topic)
            agent = keys.agent_of(topic)
            site = topic.split("/")[1]
            if agent:
                tokens[agent] = session.liveliness().declare_token(keys.alive(site, agent))
        time.sleep(0.5)  # let subscribers see the publishers and liveliness tokens
        t0_log = records[0].log_time_ns
        t0 = time.monotonic()
        for r in records:
            delay = (r.log_time_ns - t0_log) / 1e9 / args.speed - (time.monotonic() - t0)
            if delay > 0:
                time.sleep(delay)
            data = r.data
            if shift:
                try:
                    b = decode(r.data, TrackBatch)
                except MessageError:
                    bad += 1
                    continue
                data = encode(replace(b, header=replace(b.header, tick=b.header.tick + shift, sent_at=time.time())))
            pubs[r.topic].put(data)
            sent += 1
        for tok in tokens.values():
            tok.undeclare()
    print(f"replayed {sent} track batches from {args.log}" + (f" ({bad} invalid skipped)" if bad else ""))
    return 0
