"""coop-ego: pose registry, cross-camera fusion and forecasting on the 0.4 s grid, with MCAP recording.

Live: subscribes to every agent's tracks, forecasts each tick once every live agent has delivered it or
`max_wait_s` after the tick, whichever comes first, and publishes a ForecastBatch. Everything under
coop/<site>/** that passes validation is recorded, with the ego's own outputs. `--replay LOG --out OUT`
runs the same pipeline on a recording, offline.

Receiving: the Zenoh callback sorts each sample into a lane (one per configured agent, one for anything
else worth a look) of a fair inbox (ego/inbox.py) and does nothing else; tracks of an unknown agent and
oversized payloads are dropped right there. The main thread serves the lanes round-robin, so a flood on one
key cannot delay a real agent's batch by more than one item per lane. A lane that brings more than
SUSPECT_REJECTS refusals within a second (a real agent sends 2.5 batches a second) is suspect for SUSPECT_S:
its backlog is dropped, the callback drops what comes on it without a look (`dropped_suspect`), and the ego
does not wait for its agent at a tick. Junk on one key then costs the other agents next to nothing; the
batches of an agent whose key is flooded are lost with the junk (only the router's ACL, router-acl.json5,
keeps an impersonator off an agent's key), and health names the lane.

Alignment is by grid tick: a batch more than FUTURE_TICKS ahead counts `from_future`, one for a tick
already processed `late`, a second one for the same (agent, tick) `duplicate`; a batch whose seq is below
the highest seen from its agent (but whose tick is still open) counts `reordered`, seq numbers that never
arrive count `seq_gap`. Each agent's clock offset is estimated from its `sent_at` against the
arrival time (the largest difference of the last CLOCK_WINDOW batches: the one with the least delay);
batches of an agent off by more than CLOCK_TOLERANCE_S count `clock_skewed`. An agent is stale when its
liveliness token is gone or its last batch is more than STALE_TICKS old: health lists it.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TypeVar

from ego.budget import BudgetDecision
from ego.forecast.factory import make_forecaster
from ego.inbox import FairInbox
from ego.pipeline import EgoPipeline
from ego.pose_recovery import Outcome, recover_pose
from ego.pose_registry import registry_from_config
from shared import keys, sdnotify, wire
from shared.bus import open_session, reliable_publisher
from shared.config import ClockConfig, EgoConfig, load_ego_config
from shared.errors import CoopError, MessageError
from shared.recording import Recorder
from shared.timegrid import STEP_S, Clock, tick_of, time_of
from shared.wire import Features, Header, Health, TrackBatch, decode, decode_features, encode

log = logging.getLogger("coop-ego")
T = TypeVar("T")
LANE_ITEMS = 4096  # per inbox lane: a real agent sends 2.5 batches a second
LANE_BYTES = 8 << 20
OTHER = "~other"  # the inbox lane of other egos' outputs (agent names cannot contain '~')
FUTURE_TICKS = 2  # a batch more than this far ahead of the ego's clock is a clock fault
SUSPECT_REJECTS = 500  # a short burst of junk is still counted reason by reason (tests/test_hostile.py)
SUSPECT_S = 2.0  # then its items are taken again: SUSPECT_REJECTS more refusals and it is suspect again
STALE_TICKS = 3  # an agent without a batch for this many ticks is stale (even if its token is still there)
CLOCK_WINDOW = 16
SEQ_WINDOW = 8  # a seq number missing while this many newer ones arrived is lost
CLOCK_TOLERANCE_S = 0.1
HEALTH_ENTRIES = 256  # the Health schema's limit per map
OTHER_SCHEMAS = wire.published_by("ego")  # leaf -> spec of the messages other egos publish


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="coop-ego", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--config", default=None, help="ego YAML (default: the built-in demo ego on camera cam2)")
    p.add_argument("--listen", action="append", default=None, help="Zenoh endpoint to listen on (repeatable)")
    p.add_argument("--connect", action="append", default=None, help="Zenoh endpoint to connect to (repeatable)")
    p.add_argument("--record-dir", default=None, help="where MCAP files go (overrides recording.dir)")
    p.add_argument("--state-dir", default=None, help="where the pose registry keeps its state (overrides state_dir)")
    p.add_argument("--clock-speed", type=float, default=None)
    p.add_argument("--clock-epoch", type=float, default=None)
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds of wall time")
    p.add_argument("--forecaster", choices=["constant_velocity", "lstm"], default=None, help="override forecaster.kind")
    p.add_argument("--replay", default=None, metavar="LOG.mcap", help="run offline on a recording")
    p.add_argument("--out", default=None, metavar="OUT.mcap", help="with --replay: where forecasts go")
    p.add_argument("--log-level", default="INFO")
    return p.parse_args(argv)


def build_config(args: argparse.Namespace) -> EgoConfig:
    from shared.config import RecordingConfig

    cfg = load_ego_config(args.config) if args.config else EgoConfig()
    if args.state_dir:
        cfg = replace(cfg, state_dir=args.state_dir)
    if args.listen is not None or args.connect is not None:
        cfg = replace(cfg, bus=replace(cfg.bus, listen=args.listen or [], connect=args.connect or []))
    if args.clock_speed is not None or args.clock_epoch is not None:
        c = cfg.clock
        cfg = replace(cfg, clock=ClockConfig(
            args.clock_speed if args.clock_speed is not None else c.speed,
            args.clock_epoch if args.clock_epoch is not None else c.epoch,
        ))
    if args.forecaster:
        cfg = replace(cfg, forecaster=replace(cfg.forecaster, kind=args.forecaster, model=None))
    if args.record_dir:
        r = cfg.recording
        cfg = replace(cfg, recording=RecordingConfig(r.enabled, args.record_dir, r.rotate_mb, r.rotate_s, r.chunk_kb, r.flush_s))
    return cfg


@dataclass
class SeqState:
    """An agent's sequence numbers since it (re)started: the highest, the newest tick, those seen lately."""

    hi: int
    tick: int
    seen: set[int]
    first: int = -1

    def __post_init__(self) -> None:
        self.first = self.hi


class EgoDaemon:
    """The live shell around EgoPipeline: bus in, forecasts out, everything recorded, counters kept."""

    def __init__(self, cfg: EgoConfig) -> None:
        self.cfg = cfg
        self.clock = Clock(cfg.clock.speed, cfg.clock.epoch)
        self.registry = registry_from_config(cfg, load_state=True)
        fc = cfg.forecaster
        forecaster = make_forecaster(fc.kind, fc.model, fc.n_samples, fc.threads)
        self.pipeline = EgoPipeline(cfg, forecaster, self.registry)
        self.agent_set = set(cfg.agents)
        self.inbox: FairInbox[tuple[str, bytes, int]] = FairInbox([*cfg.agents, OTHER], LANE_ITEMS, LANE_BYTES)
        self.counters: Counter[str] = Counter()
        self.bus_counters: Counter[str] = Counter()  # counted in the Zenoh callback, under bus_lock
        self.bus_lock = threading.Lock()
        self.pending: dict[int, dict[str, TrackBatch]] = {}
        self.last_seen: dict[str, float] = {}
        self.last_seq: dict[str, SeqState] = {}
        self.clock_offsets: dict[str, deque[float]] = {}
        self.alive: set[str] = set()
        self.stale: set[str] = set()
        self.rejects: dict[str, tuple[float, int]] = {}  # lane -> (start of its one-second window, refusals)
        self.suspect_until: dict[str, float] = {}
        self.suspects: set[str] = set()
        self.timings: dict[str, float] = {}
        self.budget_status = ""
        self.health_bytes = b""
        self.poses_bytes: list[bytes] = []
        # pose recovery: the main thread decides what to ask; a worker thread fetches and estimates
        self.features: dict[str, Features] = {}
        self.pose_jobs: queue.Queue[str] = queue.Queue()
        self.pose_outcomes: queue.Queue[Outcome] = queue.Queue()
        self.pose_in_flight: set[str] = set()
        self.pose_next_try: dict[str, float] = {}
        self.session: object = None
        self.refresh: set[str] = set()
        self.recorder: Recorder | None = None
        if cfg.recording.enabled:
            r = cfg.recording
            self.recorder = Recorder(
                r.dir, f"{cfg.site}-{cfg.name}", r.rotate_mb * 1e6, r.rotate_s, r.chunk_kb * 1024, r.flush_s
            )

    # --- bus callbacks (Zenoh threads): sort into a lane, nothing else ---
    def lane_of(self, key: str) -> tuple[str | None, str]:
        """(inbox lane, or None to drop the sample; the counter to count a drop under)."""
        k = keys.parse(key)
        if k is not None and k.publisher == "agent":
            if k.leaf != wire.TRACK_BATCH.leaf:
                return None, "ignored_keys"
            return (k.name, "") if k.name in self.agent_set else (None, "rejected_unknown_sender")
        if k is not None and k.publisher == "ego" and k.leaf in OTHER_SCHEMAS:
            # our own outputs are recorded where we publish them; on our keys, the bus brings only echoes
            # or someone else's forgeries
            return (None, "") if k.name == self.cfg.name else (OTHER, "")
        return None, "ignored_keys"

    def on_sample(self, sample: object) -> None:
        key = str(sample.key_expr)  # type: ignore[attr-defined]
        lane, reason = self.lane_of(key)
        if lane is not None and lane in self.suspects:  # a set read is atomic; the main thread replaces it
            reason = "dropped_suspect"
        elif lane is not None:
            data = sample.payload.to_bytes()  # type: ignore[attr-defined]
            limit = (wire.TRACK_BATCH if lane != OTHER else wire.FORECAST_BATCH).max_bytes
            if len(data) > limit:
                reason = "rejected_too_large"
            else:
                self.inbox.put(lane, (key, data, time.time_ns()), len(data))
                return
        if reason:
            with self.bus_lock:
                self.bus_counters[reason] += 1

    def on_alive(self, sample: object) -> None:
        agent = keys.agent_of(str(sample.key_expr))  # type: ignore[attr-defined]
        if agent is None or agent not in self.agent_set:
            return
        if str(sample.kind).endswith("PUT"):  # type: ignore[attr-defined]
            self.alive.add(agent)
        else:
            self.alive.discard(agent)
            self.counters[f"agent_lost_{agent}"] += 1

    def on_health_query(self, query: object) -> None:
        query.reply(keys.health(self.cfg.site, self.cfg.name), self.health_bytes)  # type: ignore[attr-defined]

    def on_poses_query(self, query: object) -> None:
        """Replies with every current pose; `?refresh=cam1` asks for cam1's pose to be estimated again."""
        params = str(query.selector.parameters)  # type: ignore[attr-defined]
        for part in params.split(";"):
            if part.startswith("refresh="):
                cam = part.split("=", 1)[1]
                if cam in self.cfg.agents and cam != self.cfg.camera:
                    self.pose_next_try[cam] = 0.0
                    self.refresh.add(cam)
        for data in list(self.poses_bytes):
            query.reply(keys.poses(self.cfg.site, self.cfg.name), data)  # type: ignore[attr-defined]

    # --- pose recovery ---
    def fetch_features(self, camera: str) -> Features:
        """Ask an agent for its features (blocking, worker thread); MessageError if none or malformed."""
        key = keys.features(self.cfg.site, camera)
        replies = list(self.session.get(key, timeout=self.cfg.pose_recovery.query_timeout_s))  # type: ignore[attr-defined]
        for r in replies:
            if r.ok is not None:
                f = decode_features(r.ok.payload.to_bytes())
                if f.sender and f.sender != camera:
                    raise MessageError("sender_mismatch", f"features of {f.sender} served on {key}")
                return f
        raise MessageError("no_reply", f"no features from {key}")

    def pose_worker(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                camera = self.pose_jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                for cam in (self.cfg.camera, camera):
                    if cam not in self.features or cam == camera:
                        self.features[cam] = self.fetch_features(cam)
                outcome = recover_pose(self.registry, camera, dict(self.features), self.cfg.pose_recovery)
            except MessageError as exc:
                outcome = Outcome(camera, False, f"features_{exc.reason}")
            except Exception as exc:  # an estimator failure must not kill recovery for everyone
                log.warning("pose recovery of %s failed: %s", camera, exc)
                outcome = Outcome(camera, False, "estimator_error")
            self.pose_outcomes.put(outcome)

    def schedule_pose_jobs(self) -> None:
        """Main thread: ask for the poses of live cameras the registry lacks (or that were asked to refresh)."""
        if not self.cfg.pose_recovery.enabled:
            return
        if self.cfg.camera not in self.alive and self.cfg.camera not in self.features:
            return  # our own camera's features are needed too: wait until its agent is up
        now = time.time()
        for cam in sorted(self.alive & set(self.cfg.agents)):
            if cam == self.cfg.camera or cam in self.pose_in_flight or self.registry.is_configured(cam):
                continue
            if self.registry.get(cam) is not None and cam not in self.refresh:
                continue
            if now < self.pose_next_try.get(cam, 0.0):
                continue
            self.pose_in_flight.add(cam)
            self.pose_jobs.put(cam)

    def apply_pose_outcomes(self) -> None:
        while True:
            try:
                o = self.pose_outcomes.get_nowait()
            except queue.Empty:
                return
            self.pose_in_flight.discard(o.camera)
            self.refresh.discard(o.camera)
            if o.accepted and o.entry is not None and self.registry.set(o.camera, o.entry):
                self.counters[f"pose_accepted_{o.camera}"] += 1
                log.info("pose of %s %s: %d inliers, rotation sigma %.3f deg", o.camera, o.entry.source,
                         o.entry.inliers, o.entry.rot_std_deg)
            else:
                self.counters[f"pose_refused_{o.reason}"] += 1
                self.pose_next_try[o.camera] = time.time() + self.cfg.pose_recovery.retry_s
                log.info("pose of %s refused: %s", o.camera, o.reason)

    # --- main thread ---
    def handle(self, lane: str, key: str, data: bytes, recv_ns: int, current_tick: int) -> None:
        """Validate one sample of `lane`; record it if valid, and buffer it if it is an agent's batch."""
        if lane == OTHER:  # another ego's output: kept in the record if valid, used for nothing
            try:
                OTHER_SCHEMAS[keys.leaf_of(key)].decode(data)
            except MessageError as exc:
                self.counters[f"rejected_{exc.reason}"] += 1
                self.note_reject(lane)
                return
            if self.recorder is not None:
                self.recorder.write(key, data, recv_ns)
            return
        try:
            batch = decode(data, TrackBatch, self.agent_set)
            if batch.header.sender != lane:
                raise MessageError("sender_mismatch", f"{batch.header.sender} published on {key}")
        except MessageError as exc:
            self.counters[f"rejected_{exc.reason}"] += 1
            self.note_reject(lane)
            return  # never recorded: a record only holds messages that passed validation
        if self.recorder is not None:
            self.recorder.write(key, data, recv_ns)
        h = batch.header
        self.last_seen[lane] = time.time()  # heard from, whether in time or not
        self.observe_clock(lane, h.sent_at, recv_ns)
        # Alignment is by grid tick, not by sequence number: a sender's bogus huge seq cannot lock out
        # the real agent, and reordered batches within the wait window are still used.
        if h.tick > current_tick + FUTURE_TICKS:
            self.counters["from_future"] += 1
            return
        newest = self.observe_seq(lane, h.seq, h.tick)
        if h.tick < current_tick:
            self.counters["late"] += 1
            return
        slot = self.pending.setdefault(h.tick, {})
        if lane in slot:
            self.counters["duplicate"] += 1
            return
        if h.tick < newest:
            self.counters["reordered"] += 1  # overtaken by a newer batch, still in time
        slot[lane] = batch
        self.counters["tracks_accepted"] += 1

    def observe_seq(self, agent: str, seq: int, tick: int) -> int:
        """Follow the agent's sequence numbers; returns the newest tick seen from it before this batch.

        A seq number counts as lost (`seq_gap`) once SEQ_WINDOW newer ones have arrived without it, so a batch
        overtaken on the way is not miscounted; seq going back while the tick moves on is a restart."""
        st = self.last_seq.get(agent)
        if st is None or (tick > st.tick and seq < st.hi - SEQ_WINDOW):
            if st is not None:
                self.counters["agent_restarted"] += 1
            self.last_seq[agent] = SeqState(seq, tick, {seq})
            return tick if st is None else st.tick
        newest = st.tick
        if seq > st.hi:
            # the seqs that leave the window [hi - W + 1, hi] now: those never seen are lost
            leaving = range(st.hi - SEQ_WINDOW + 1, min(st.hi, seq - SEQ_WINDOW) + 1)
            lost = sum(1 for s in leaving if s >= st.first and s not in st.seen)
            lost += max(0, seq - SEQ_WINDOW - st.hi)  # jumped over entirely
            if lost:
                self.counters["seq_gap"] += lost
            st.hi = seq
            st.seen = {s for s in st.seen if s > seq - SEQ_WINDOW}
        st.seen.add(seq)
        st.tick = max(st.tick, tick)
        return newest

    def observe_clock(self, agent: str, sent_at: float, recv_ns: int) -> None:
        """Track the agent's clock offset (its sent_at minus our arrival time) and count skewed batches."""
        window = self.clock_offsets.setdefault(agent, deque(maxlen=CLOCK_WINDOW))
        window.append(sent_at - recv_ns * 1e-9)
        if abs(max(window)) > CLOCK_TOLERANCE_S:
            self.counters["clock_skewed"] += 1
            self.counters[f"clock_skewed_{agent}"] += 1

    def note_reject(self, lane: str) -> None:
        """Count a refusal from `lane`; too many within a second make it suspect (see the module docstring)."""
        now = time.monotonic()
        start, n = self.rejects.get(lane, (now, 0))
        if now - start > 1.0:
            start, n = now, 0
        self.rejects[lane] = (start, n + 1)
        if n + 1 > SUSPECT_REJECTS and lane not in self.suspects:
            self.counters["lane_suspected"] += 1
            self.counters["dropped_suspect"] += self.inbox.clear(lane)
            log.warning("inbox lane %s is suspect: %d refusals in a second", lane, n + 1)
            self.suspect_until[lane] = now + SUSPECT_S
            self.suspects = self.suspects | {lane}

    def current_suspects(self) -> set[str]:
        now = time.monotonic()
        if any(self.suspect_until[lane] <= now for lane in self.suspects):
            self.suspects = {lane for lane in self.suspects if self.suspect_until[lane] > now}
            self.rejects.clear()  # a fresh look at the lanes let in again
        return self.suspects

    def drain(self, until_wall: float, tick: int) -> None:
        """Handle inbox items until `until_wall`, or earlier once every live agent (but suspect ones) has
        delivered `tick`."""
        while True:
            suspects = self.current_suspects()
            expected = (self.alive & self.agent_set) - suspects
            have = self.pending.get(tick, {})
            if expected and all(a in have for a in expected):
                return
            timeout = until_wall - time.time()
            if timeout <= 0:
                return
            got = self.inbox.get(timeout=min(timeout, 0.05), demoted=suspects)
            if got is None:
                continue
            lane, (key, data, recv_ns) = got
            self.handle(lane, key, data, recv_ns, tick)

    def run(self, stop: threading.Event, duration: float | None = None) -> int:
        cfg = self.cfg
        started = time.monotonic()
        with open_session(cfg.bus) as session:
            self.session = session
            worker = threading.Thread(target=self.pose_worker, args=(stop,), name="pose-recovery", daemon=True)
            worker.start()
            sub = session.declare_subscriber(keys.everything(cfg.site), self.on_sample)
            live = session.liveliness().declare_subscriber(keys.all_alive(cfg.site), self.on_alive, history=True)
            health_q = session.declare_queryable(keys.health(cfg.site, cfg.name), self.on_health_query)
            poses_q = session.declare_queryable(keys.poses(cfg.site, cfg.name), self.on_poses_query)
            fpub = reliable_publisher(session, keys.forecasts(cfg.site, cfg.name))
            ppub = reliable_publisher(session, keys.poses(cfg.site, cfg.name))
            hpub = reliable_publisher(session, keys.health(cfg.site, cfg.name))
            tick = tick_of(self.clock.now())
            pose_version = -1
            pose_seq = 0
            log.info("ego %s up on camera %s, forecaster %s", cfg.name, cfg.camera, self.pipeline.forecaster.name)
            sdnotify.ready(f"ego {cfg.name}: subscribed to {keys.everything(cfg.site)}")
            while not stop.is_set():
                if duration is not None and time.monotonic() - started >= duration:
                    break
                self.drain(self.clock.wall_of(time_of(tick) + cfg.max_wait_s), tick)
                batches = self.pending.pop(tick, {})
                try:
                    # the forecasts of this tick are out before the next tick begins (less a tenth of a tick)
                    deadline = time.perf_counter() + self.clock.wall_of(time_of(tick) + 0.9 * STEP_S) - time.time()
                    result = self.pipeline.process_tick(tick, batches, deadline=deadline)
                    t_out = time.perf_counter()
                    self.publish(fpub, encode(result.batch))
                    out_ms = (time.perf_counter() - t_out) * 1e3
                    self.pipeline.budget.observe_output(len(result.batch.forecasts), out_ms)
                except (ValueError, CoopError) as exc:  # a forecast out of the wire's range: skip the tick
                    self.counters["tick_failed"] += 1
                    log.warning("tick %d failed: %s", tick, exc)
                    result = None
                if result is not None:
                    self.timings = {**result.timings_ms, "output_ms": out_ms}
                    self.counters["ticks"] += 1
                    self.counters["forecasts"] += len(result.batch.forecasts)
                    for a in result.unknown_pose:
                        self.counters[f"no_pose_{a}"] += 1
                    for a in result.restarted:
                        self.counters[f"agent_restarted_{a}"] += 1
                    self.note_budget(result.budget)
                self.apply_pose_outcomes()
                self.schedule_pose_jobs()
                if self.registry.version != pose_version:
                    self.poses_bytes = [encode(m) for m in self.registry.to_messages(cfg.name, pose_seq, tick)]
                    for data in self.poses_bytes:
                        self.publish(ppub, data)
                    pose_seq += len(self.poses_bytes)
                    pose_version = self.registry.version
                for old in [k for k in self.pending if k <= tick]:
                    del self.pending[old]
                self.update_health(tick)
                if tick % 5 == 0:
                    self.publish(hpub, self.health_bytes)
                if self.recorder is not None:
                    self.recorder.maybe_flush()
                sdnotify.watchdog()
                tick += 1
                behind = tick_of(self.clock.now()) - tick
                if behind > 2:  # we fell behind: skip ahead instead of forecasting the past
                    self.counters["ticks_skipped"] += behind
                    tick += behind
            sdnotify.stopping("finishing the tick and closing the recording")
            self.drain(time.time() + 0.2, tick)  # record what the agents sent for the tick we stopped in
            for ent in (sub, live, health_q, poses_q, fpub, ppub, hpub):
                ent.undeclare()
        if self.recorder is not None:
            self.recorder.close()
            log.info("recorded %d messages to %s", self.recorder.messages, self.recorder.path)
        log.info("ego stopped: %s", json.dumps(dict(self.all_counters()), sort_keys=True))
        return 0

    def publish(self, pub: object, data: bytes) -> None:
        """Put one of our outputs on the bus and into the record."""
        pub.put(data)  # type: ignore[attr-defined]
        if self.recorder is not None:
            self.recorder.write(str(pub.key_expr), data)  # type: ignore[attr-defined]

    def note_budget(self, decision: BudgetDecision | None) -> None:
        """Count a tick the budget degraded; keep its description for the health status."""
        if decision is None or not decision.degraded:
            self.budget_status = ""
            return
        self.budget_status = decision.describe()
        self.counters["budget_degraded_ticks"] += 1
        if decision.samples < decision.full_samples:
            self.counters["budget_samples_reduced_ticks"] += 1
        self.counters["budget_tracks_deferred"] += decision.due - decision.forecast

    def all_counters(self) -> Counter[str]:
        """The main thread's counters with those of the bus callbacks and the inbox's drops."""
        with self.bus_lock:
            counters = Counter(self.counters) + self.bus_counters
        dropped = sum(self.inbox.dropped.values())
        if dropped:
            counters["dropped_queue_full"] = dropped
        return counters

    def stale_agents(self, now: float) -> list[str]:
        """Configured agents that are gone (no liveliness) or silent for STALE_TICKS, once heard from."""
        silent_s = STALE_TICKS * STEP_S / self.cfg.clock.speed
        return sorted(a for a, t in self.last_seen.items() if a not in self.alive or now - t > silent_s)

    def update_health(self, tick: int) -> None:
        now = time.time()
        staleness = {a: now - t for a, t in sorted(self.last_seen.items())}
        stale = self.stale_agents(now)
        for a in set(stale) - self.stale:
            self.counters["agent_stale"] += 1
            log.warning("agent %s is stale (%s)", a, "liveliness lost" if a not in self.alive else "silent")
        for a in self.stale - set(stale):
            log.info("agent %s is back", a)
        self.stale = set(stale)
        counters = self.all_counters()
        timings = dict(self.timings)
        for a, window in sorted(self.clock_offsets.items()):
            offset = max(window) * 1e3  # the schema's timings are >= 0: the sign goes into the name
            timings[f"clock_{'ahead' if offset >= 0 else 'behind'}_ms_{a}"] = abs(offset)
        suspects = sorted(s.lstrip("~") for s in self.current_suspects())
        parts = ([f"stale: {','.join(stale)}"] if stale else []) + ([self.budget_status] if self.budget_status else [])
        parts += [f"suspect: {','.join(suspects)}"] if suspects else []
        try:
            self.health_bytes = encode(Health(Header(self.cfg.name, tick, tick, now), health_map(counters, self.agent_set),
                                              health_map(staleness), health_map(timings, self.agent_set),
                                              "; ".join(parts) or "ok"))
        except ValueError as exc:  # a figure out of the schema's range must not stop the ego
            self.counters["health_failed"] += 1
            log.warning("health not encodable: %s", exc)


def health_map(values: Mapping[str, T], agents: frozenset[str] | set[str] = frozenset()) -> dict[str, T]:
    """At most HEALTH_ENTRIES entries (the schema's limit), site-wide ones before those of single agents
    (keys `<name>_<agent>`), each in key order, so a very large site cannot make its own health unencodable."""
    if len(values) <= HEALTH_ENTRIES:
        return dict(values)
    suffixes = tuple(f"_{a}" for a in agents)
    ordered = sorted(values, key=lambda k: (k.endswith(suffixes), k))
    return {k: values[k] for k in ordered[:HEALTH_ENTRIES]}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cfg = build_config(args)
        if args.replay:
            from ego.replay import replay_file

            if not args.out:
                raise CoopError("--replay needs --out OUT.mcap")
            n = replay_file(cfg, Path(args.replay), Path(args.out))
            print(f"replayed {n} ticks from {args.replay} -> {args.out}")
            return 0
        daemon = EgoDaemon(cfg)
    except CoopError as exc:
        log.error("%s", exc)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    return daemon.run(stop, args.duration)


if __name__ == "__main__":
    sys.exit(main())
