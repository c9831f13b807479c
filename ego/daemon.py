"""coop-ego: pose registry, cross-camera fusion and forecasting on the 0.4 s grid, with MCAP recording.

Live: subscribes to every agent's tracks, forecasts each tick once every live agent has delivered it or
`max_wait_s` after the tick, whichever comes first, and publishes a ForecastBatch. Everything under
coop/<site>/** is recorded. `--replay LOG --out OUT` runs the same pipeline on a recording, offline.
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
from collections import Counter
from pathlib import Path

from ego.forecast.factory import make_forecaster
from ego.pipeline import EgoPipeline
from ego.pose_recovery import Outcome, recover_pose
from ego.pose_registry import registry_from_config
from shared import keys, sdnotify
from shared.bus import open_session, reliable_publisher
from shared.config import BusConfig, ClockConfig, EgoConfig, load_ego_config
from shared.errors import CoopError, MessageError
from shared.features import Features, decode_features
from shared.messages import Header, Health, TrackBatch, decode, encode
from shared.recording import Recorder
from shared.timegrid import Clock, tick_of, time_of

log = logging.getLogger("coop-ego")
MAX_QUEUE = 100_000
FUTURE_TICKS = 2  # a batch more than this far ahead of the ego's clock is a clock fault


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
    from dataclasses import replace

    from shared.config import RecordingConfig

    cfg = load_ego_config(args.config) if args.config else EgoConfig()
    if args.state_dir:
        cfg = replace(cfg, state_dir=args.state_dir)
    if args.listen is not None or args.connect is not None:
        b = cfg.bus
        cfg = replace(cfg, bus=BusConfig(b.mode, args.listen or [], args.connect or [], b.zenoh_config, b.lease_ms))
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


class EgoDaemon:
    """The live shell around EgoPipeline: bus in, forecasts out, everything recorded, counters kept."""

    def __init__(self, cfg: EgoConfig) -> None:
        self.cfg = cfg
        self.clock = Clock(cfg.clock.speed, cfg.clock.epoch)
        self.registry = registry_from_config(cfg, load_state=True)
        fc = cfg.forecaster
        self.pipeline = EgoPipeline(cfg, make_forecaster(fc.kind, fc.model, fc.n_samples, fc.threads), self.registry)
        self.inbox: queue.Queue[tuple[str, bytes, int]] = queue.Queue(MAX_QUEUE)
        self.counters: Counter[str] = Counter()
        self.pending: dict[int, dict[str, TrackBatch]] = {}
        self.last_seen: dict[str, float] = {}
        self.alive: set[str] = set()
        self.timings: dict[str, float] = {}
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

    # --- bus callbacks (Zenoh threads): only enqueue ---
    def on_sample(self, sample: object) -> None:
        try:
            item = (str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())  # type: ignore[attr-defined]
            self.inbox.put_nowait(item)
        except queue.Full:
            self.counters["dropped_queue_full"] += 1

    def on_alive(self, sample: object) -> None:
        agent = keys.agent_of(str(sample.key_expr))  # type: ignore[attr-defined]
        if agent is None:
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
    def handle(self, key: str, data: bytes, recv_ns: int, current_tick: int) -> None:
        """Record one sample, and if it is an agent's tracks, validate and buffer it."""
        if keys.leaf_of(key) == "tracks" and keys.agent_of(key) is not None:
            try:
                batch = decode(data, TrackBatch, set(self.cfg.agents))
                if batch.header.sender != keys.agent_of(key):
                    raise MessageError("sender_mismatch", f"{batch.header.sender} published on {key}")
            except MessageError as exc:
                self.counters[f"rejected_{exc.reason}"] += 1
                return  # never recorded: a record only holds messages that passed validation
            if self.recorder is not None:
                self.recorder.write(key, data, recv_ns)
            agent = batch.header.sender
            # Alignment is by grid tick, not by sequence number: a sender's bogus huge seq cannot lock out
            # the real agent, and reordered batches within the wait window are still used.
            if batch.header.tick < current_tick:
                self.counters["late"] += 1
                return
            if batch.header.tick > current_tick + FUTURE_TICKS:
                self.counters["from_future"] += 1
                return
            slot = self.pending.setdefault(batch.header.tick, {})
            if agent in slot:
                self.counters["duplicate"] += 1
                return
            slot[agent] = batch
            self.last_seen[agent] = time.time()
            self.counters["tracks_accepted"] += 1
        elif self.recorder is not None and key.startswith(f"coop/{self.cfg.site}/ego/"):
            self.recorder.write(key, data, recv_ns)  # our own (and other egos') outputs
        else:
            self.counters["ignored_keys"] += 1

    def drain(self, until_wall: float, tick: int) -> None:
        """Handle inbox items until `until_wall`, or earlier once every live agent has delivered `tick`."""
        while True:
            expected = self.alive & set(self.cfg.agents)
            have = set(self.pending.get(tick, {}))
            if expected and expected <= have:
                return
            timeout = until_wall - time.time()
            if timeout <= 0:
                return
            try:
                key, data, recv_ns = self.inbox.get(timeout=min(timeout, 0.05))
            except queue.Empty:
                continue
            self.handle(key, data, recv_ns, tick)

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
                    result = self.pipeline.process_tick(tick, batches)
                    fpub.put(encode(result.batch))
                except (ValueError, CoopError) as exc:  # a forecast out of the wire's range: skip the tick
                    self.counters["tick_failed"] += 1
                    log.warning("tick %d failed: %s", tick, exc)
                    result = None
                if result is not None:
                    self.timings = result.timings_ms
                    self.counters["ticks"] += 1
                    self.counters["forecasts"] += len(result.batch.forecasts)
                    for a in result.unknown_pose:
                        self.counters[f"no_pose_{a}"] += 1
                self.apply_pose_outcomes()
                self.schedule_pose_jobs()
                if self.registry.version != pose_version:
                    self.poses_bytes = [encode(m) for m in self.registry.to_messages(cfg.name, pose_seq, tick)]
                    for data in self.poses_bytes:
                        ppub.put(data)
                    pose_seq += len(self.poses_bytes)
                    pose_version = self.registry.version
                for old in [k for k in self.pending if k <= tick]:
                    del self.pending[old]
                self.update_health(tick)
                if tick % 5 == 0:
                    hpub.put(self.health_bytes)
                if self.recorder is not None:
                    self.recorder.maybe_flush()
                sdnotify.watchdog()
                tick += 1
                behind = tick_of(self.clock.now()) - tick
                if behind > 2:  # we fell behind: skip ahead instead of forecasting the past
                    self.counters["ticks_skipped"] += behind
                    tick += behind
            sdnotify.stopping("finishing the tick and closing the recording")
            self.drain(time.time() + 0.2, tick)  # let our last outputs reach the recorder
            for ent in (sub, live, health_q, poses_q, fpub, ppub, hpub):
                ent.undeclare()
        if self.recorder is not None:
            self.recorder.close()
            log.info("recorded %d messages to %s", self.recorder.messages, self.recorder.path)
        log.info("ego stopped: %s", json.dumps(dict(self.counters), sort_keys=True))
        return 0

    def update_health(self, tick: int) -> None:
        now = time.time()
        stale = {a: now - t for a, t in self.last_seen.items()}
        status = "ok"
        self.health_bytes = encode(
            Health(Header(self.cfg.name, tick, tick, now), dict(self.counters), stale, self.timings, status)
        )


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
