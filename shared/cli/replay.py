"""`coop replay LOG.mcap`: republish the agents' traffic of a recording with its original timing.

By default ticks are shifted so the first recorded tick becomes the next one on the target's clock, and each
batch is sent just after its (shifted) tick on that clock, so a live ego takes them as fresh: give the same
`--clock-speed`/`--clock-epoch` as the ego runs with. `--raw` sends the recorded bytes unchanged, paced by
their recorded log times divided by `--speed`.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Mapping
from dataclasses import replace

import zenoh

from shared import keys
from shared.bus import open_session, reliable_publisher
from shared.config import DEFAULT_ENDPOINT, BusConfig
from shared.errors import CoopError, MessageError
from shared.path_args import input_file
from shared.recording import read_records
from shared.timegrid import Clock, tick_of, time_of
from shared.wire import TRACK_BATCH, TrackBatch, decode, encode


class Progress:
    """When to say how far a run of `total` items is: every tenth of it and at least every 5 s."""

    def __init__(self, total: int, every_s: float = 5.0) -> None:
        self.total = total
        self.every_s = every_s
        self.last_tenth = 0
        self.last_t = time.monotonic()

    def due(self, done: int) -> bool:
        tenth = done * 10 // max(self.total, 1)
        now = time.monotonic()
        if tenth > self.last_tenth or now - self.last_t >= self.every_s:
            self.last_tenth, self.last_t = tenth, now
            return True
        return False


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", help="MCAP file")
    p.add_argument("--speed", type=float, default=None,
                   help="with --raw only: timing factor (2 = twice as fast; default 1); retimed batches follow "
                        "--clock-speed")
    p.add_argument("--clock-speed", type=float, default=1.0, help="the target ego's simulated clock speed")
    p.add_argument("--clock-epoch", type=float, default=0.0, help="the target ego's simulated clock epoch")
    p.add_argument("--connect", action="append", default=None, help=f"Zenoh endpoint (default {DEFAULT_ENDPOINT})")
    p.add_argument("--raw", action="store_true", help="send recorded bytes as they are (no retiming)")
    p.add_argument("--wait", type=float, default=5.0,
                   help="seconds to wait for a subscriber of the tracks before giving up (exit 1)")


def has_subscriber(pub: zenoh.Publisher) -> bool:
    """Whether a subscriber on the bus matches the publisher's key now."""
    status = pub.matching_status  # a MatchingStatus at run time, a bool in zenoh's stubs
    return bool(getattr(status, "matching", status))


def matched(pubs: Mapping[str, zenoh.Publisher]) -> bool:
    """Whether any of the publishers has a matching subscriber now."""
    return any(has_subscriber(pub) for pub in pubs.values())


def check_speed(speed: float | None, raw: bool) -> float:
    """The --raw timing factor; CoopError when given without --raw (it would be ignored) or not > 0."""
    if speed is None:
        return 1.0
    if not raw:
        raise CoopError("--speed: only with --raw; retimed batches follow the target's clock (--clock-speed)")
    if not (math.isfinite(speed) and speed > 0):
        raise CoopError(f"--speed: expected a factor > 0, got {speed}")
    return speed


def run(args: argparse.Namespace) -> int:
    speed = check_speed(args.speed, args.raw)
    log_path = input_file(args.log, "LOG")
    records = [r for r in read_records(log_path, recover=True) if keys.leaf_of(r.topic) == TRACK_BATCH.leaf]
    if not records:
        print(f"{args.log}: no agent tracks to replay")
        return 1
    records.sort(key=lambda r: r.log_time_ns)
    clock = Clock(args.clock_speed, args.clock_epoch)
    shift = 0
    if not args.raw:
        first = min(decode(r.data, TrackBatch).header.tick for r in records)
        shift = tick_of(clock.now()) + 2 - first
    bus = BusConfig(connect=args.connect or [DEFAULT_ENDPOINT])
    sent = bad = unheard = 0
    with open_session(bus) as session:
        pubs = {}
        tokens = {}
        # a batch the recording ego did not use (keys.unused) was agent traffic too: sent on the agent's key
        for key in sorted({keys.key_of_topic(r.topic) for r in records}):
            pubs[key] = reliable_publisher(session, key)
            agent = keys.agent_of(key)
            site = key.split("/")[1]
            if agent and agent not in tokens:
                tokens[agent] = session.liveliness().declare_token(keys.alive(site, agent))
        deadline = time.monotonic() + args.wait
        while not matched(pubs) and time.monotonic() < deadline:
            time.sleep(0.05)
        if not matched(pubs):
            print(f"error: nobody subscribes to {', '.join(sorted(pubs))} on {', '.join(bus.connect)} "
                  f"(waited {args.wait:g} s): nothing replayed", file=sys.stderr)
            for tok in tokens.values():
                tok.undeclare()
            return 1
        time.sleep(0.5)  # let subscribers see the publishers and liveliness tokens
        progress = Progress(len(records))
        t0_log = records[0].log_time_ns
        t0 = time.monotonic()
        for r in records:
            data = r.data
            if args.raw:
                delay = (r.log_time_ns - t0_log) / 1e9 / speed - (time.monotonic() - t0)
                if delay > 0:
                    time.sleep(delay)
            else:
                try:
                    b = decode(r.data, TrackBatch)
                except MessageError:
                    bad += 1
                    continue
                tick = b.header.tick + shift
                clock.sleep_until(time_of(tick) + 0.02)  # just after its tick, as a live agent would send it
                data = encode(replace(b, header=replace(b.header, tick=tick, sent_at=time.time())))
            pubs[keys.key_of_topic(r.topic)].put(data)
            sent += 1
            if progress.due(sent):
                print(f"replay: {sent} of {len(records)} track batches sent", file=sys.stderr, flush=True)
            unheard += not has_subscriber(pubs[keys.key_of_topic(r.topic)])
        for tok in tokens.values():
            tok.undeclare()
    print(f"replayed {sent} track batches from {args.log}" + (f" ({bad} invalid skipped)" if bad else "")
          + (f"; {unheard} of them with no subscriber (it left)" if unheard else ""))
    return 0 if unheard < sent else 1
