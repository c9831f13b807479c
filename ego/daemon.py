"""coop-ego: pose registry, cross-camera fusion and forecasting on the 0.4 s grid, with MCAP recording.

Live: subscribes to every key of its site (or, with `subscribe: agents`, to its agents' tracks only),
forecasts each tick once every live agent has delivered it or `max_wait_s` after the tick, whichever comes
first, and publishes a ForecastBatch. Everything it receives that passes validation is recorded, with the
ego's own outputs; a valid batch it does not use (late, duplicate, from the future) under
`coop/<site>/<agent>/unused/tracks`, so that replay uses exactly what the live ego used. `--replay LOG --out OUT`
runs the same pipeline on a recording, offline.

This module is the loop and its wiring to the bus (subscribers, queryables, liveliness, publishers). What
comes in is sorted, validated and booked by ego/intake.py (lanes, seq gaps, clock offsets, suspect lanes,
late/duplicate/from_future batches, staleness); poses are recovered beside the loop by ego/pose_worker.py;
the Health message is built by ego/health.py; a tick's fusion and forecasts are ego/pipeline.py's, the same
live and in replay.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh

from ego.budget import BudgetDecision
from ego.config import EgoConfig, load_ego_config
from ego.forecast.registry import FORECASTERS, make_forecaster
from ego.health import build_health, clock_timings, encode_health_or_failure, health_status
from ego.intake import Intake
from ego.pipeline import EgoPipeline
from ego.pose_registry import registry_from_config
from ego.pose_worker import PoseWorker
from shared import keys, sdnotify
from shared.bus import endpoints_text, open_session, reliable_publisher
from shared.cli import LOG_LEVELS, package_version
from shared.config import ClockConfig
from shared.errors import ConfigError, CoopError, MessageError
from shared.path_args import folder, input_file, output_file
from shared.recording import BackgroundRecorder, Recorder, RetryingRecorder
from shared.timegrid import STEP_S, Clock, tick_of, time_of
from shared.wire import Features, decode_features, encode

if TYPE_CHECKING:
    from ego.scene.build import SceneStream

log = logging.getLogger("coop-ego")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="coop-ego", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--config", default=None, help="ego YAML (default: the built-in demo ego on camera cam2)")
    p.add_argument("--listen", action="append", default=None, help="Zenoh endpoint to listen on (repeatable)")
    p.add_argument("--connect", action="append", default=None, help="Zenoh endpoint to connect to (repeatable)")
    p.add_argument("--record-dir", default=None, help="where MCAP files go (overrides recording.dir)")
    p.add_argument("--state-dir", default=None, help="where the pose registry keeps its state (overrides state_dir)")
    p.add_argument("--clock-speed", type=float, default=None,
                   help="simulated time runs this many times faster (overrides clock.speed; agents must match)")
    p.add_argument("--clock-epoch", type=float, default=None,
                   help="shared epoch of the simulated clock, s (overrides clock.epoch; agents must match)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds of wall time")
    p.add_argument("--forecaster", choices=list(FORECASTERS), default=None, help="override forecaster.kind")
    p.add_argument("--model", default=None, metavar="FILE.pt",
                   help="override forecaster.model: the TorchScript file of the lstm or social kind (e.g. "
                        "ego/models/fast/default.pt, or the model a recording was made with)")
    p.add_argument("--window", choices=["kalman", "backward_difference"], default=None,
                   help="override fusion.window: how the observed window is built (backward_difference: as before "
                        "the Kalman smoother, e.g. to replay a recording made then)")
    p.add_argument("--replay", default=None, metavar="LOG.mcap", help="run offline on a recording")
    p.add_argument("--out", default=None, metavar="OUT.mcap", help="with --replay: where forecasts go")
    p.add_argument("--force", action="store_true", help="with --replay: replace an existing --out file")
    p.add_argument("--log-level", type=str.upper, choices=LOG_LEVELS, default="INFO", help="log verbosity")
    p.add_argument("--version", action="version", version=f"coop-ego {package_version()}")
    return p.parse_args(argv)


def build_config(args: argparse.Namespace) -> EgoConfig:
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
    if args.model:
        if cfg.forecaster.kind not in ("lstm", "social"):
            raise ConfigError(f"--model {args.model}: forecaster.kind is {cfg.forecaster.kind}, which takes no model "
                              "file (give --forecaster lstm)")
        if not Path(args.model).is_file():
            raise ConfigError(f"--model {args.model}: no such file")
        cfg = replace(cfg, forecaster=replace(cfg.forecaster, model=str(Path(args.model).resolve())))
    if args.window:
        cfg = replace(cfg, fusion=replace(cfg.fusion, window=args.window))
    if args.record_dir:
        cfg = replace(cfg, recording=replace(cfg.recording, dir=args.record_dir))
    return cfg


def subscriptions(cfg: EgoConfig) -> list[str]:
    """The key expressions the ego subscribes to (EgoConfig.subscribe)."""
    if cfg.subscribe == "site":
        return [keys.everything(cfg.site)]
    return [keys.tracks(cfg.site, a) for a in cfg.agents]


class EgoDaemon:
    """The live shell around EgoPipeline: bus in, forecasts out, everything recorded, counters kept."""

    def __init__(self, cfg: EgoConfig) -> None:
        self.cfg = cfg
        self.clock = Clock(cfg.clock.speed, cfg.clock.epoch)
        self.registry = registry_from_config(cfg, load_state=True)
        fc = cfg.forecaster
        forecaster = make_forecaster(fc.kind, fc.model, fc.n_samples, fc.threads, fc.parts)
        self.pipeline = EgoPipeline(cfg, forecaster, self.registry)
        self.intake = Intake(cfg.name, cfg.agents, wall=time.time, monotonic=time.monotonic,
                             clock_speed=cfg.clock.speed, peers=cfg.peer_egos)
        # pose recovery: the main thread decides what to ask; a worker thread fetches and estimates
        self.pose = PoseWorker(cfg, self.registry, self.fetch_features)
        self.counters: Counter[str] = Counter()  # the loop's own (ticks, forecasts, budget, health)
        self.timings: dict[str, float] = {}
        self.budget_status = ""
        self.health_bytes = b""
        self.poses_bytes: list[tuple[str, bytes]] = []  # (camera, encoded PoseEstimate) of every current pose
        self.session: object = None
        self.recorder: BackgroundRecorder | None = None
        self.state_failed: str | None = None  # the state file's fault as last logged
        self.state_retry_at = 0.0
        if cfg.recording.enabled:
            r = cfg.recording
            inf = float("inf")
            rec = Recorder(r.dir, f"{cfg.site}-{cfg.name}", r.rotate_mb * 1e6, r.rotate_s, r.chunk_kb * 1024,
                           r.flush_s, max_total_bytes=inf if r.max_total_mb is None else r.max_total_mb * 1e6,
                           keep_s=inf if r.keep_days is None else r.keep_days * 86400.0, lock=True,
                           live=True)  # log times are receipt times: flush_s counts from receipt
            try:
                rec.lock()  # RecordingError (exit 2) if another ego records under this name here
            except OSError:  # a disk fault, not another ego: the first write reports it and retries
                pass
            # written by a thread of its own: the chunks' compression is off the tick's thread
            self.recorder = BackgroundRecorder(RetryingRecorder(rec, r.retry_s))
        self.scene: SceneStream | None = None
        if cfg.recording.enabled and cfg.recording.scene:
            from ego.scene.build import SceneSettings, SceneStream

            self.scene = SceneStream(cfg.site, cfg.name, SceneSettings(cfg.ground_pitch_down_deg, cfg.recording.frustum))

    # --- bus callbacks (Zenoh threads): hand over to the intake, nothing else ---
    def on_sample(self, sample: object) -> None:
        key = str(sample.key_expr)  # type: ignore[attr-defined]
        lane = self.intake.admit(key)
        if lane is not None:  # only then is the payload copied out of Zenoh
            self.intake.offer(lane, key, sample.payload.to_bytes(), time.time_ns())  # type: ignore[attr-defined]

    def on_alive(self, sample: object) -> None:
        self.intake.liveliness(str(sample.key_expr), str(sample.kind).endswith("PUT"))  # type: ignore[attr-defined]

    def on_alive_reply(self, reply: object) -> None:
        """A reply to the liveliness query of `resync_liveliness`: a token that exists now."""
        sample = getattr(reply, "ok", None)
        if sample is not None:
            self.intake.liveliness(str(sample.key_expr), True)

    def resync_liveliness(self, session: object, now: float) -> None:
        """Ask for the agents' tokens again when an agent's batches arrive but its token is not known (a
        missed PUT would otherwise keep it stale, and its batches late, for as long as it runs)."""
        missing = self.intake.heard_but_not_alive(now)
        if missing:
            self.counters["liveliness_queries"] += 1
            log.info("batches of %s arrive without a liveliness token: asking for the tokens", ",".join(missing))
            session.liveliness().get(keys.all_alive(self.cfg.site), self.on_alive_reply, timeout=1.0)  # type: ignore[attr-defined]

    def on_health_query(self, query: object) -> None:
        if self.health_bytes:  # none before the first tick: an empty payload is no Health
            query.reply(keys.health(self.cfg.site, self.cfg.name), self.health_bytes)  # type: ignore[attr-defined]

    def on_poses_query(self, query: object) -> None:
        """Replies with every current pose on `poses` (all on one key: a client sees them all only with
        ConsolidationMode.NONE, since Zenoh keeps one reply per key by default)."""
        for _, data in list(self.poses_bytes):
            query.reply(keys.poses(self.cfg.site, self.cfg.name), data)  # type: ignore[attr-defined]

    def on_poses_each_query(self, query: object) -> None:
        """Replies to `poses/*` with every current pose on its camera's own key, `poses/<camera>`: distinct
        keys, so a client with Zenoh's default consolidation receives every one."""
        for camera, data in list(self.poses_bytes):
            query.reply(keys.pose_of(self.cfg.site, self.cfg.name, camera), data)  # type: ignore[attr-defined]

    def on_refresh_query(self, query: object) -> None:
        """`refresh?camera=cam1` asks for cam1's pose to be estimated again; the reply says whether it was
        queued or why not (text)."""
        params = str(query.selector.parameters)  # type: ignore[attr-defined]
        cameras = [p.split("=", 1)[1] for p in params.split(";") if p.startswith("camera=")]
        answer = self.pose.request_refresh(cameras[0], time.monotonic()) if cameras else "refused: no camera= given"
        query.reply(keys.refresh(self.cfg.site, self.cfg.name), answer.encode())  # type: ignore[attr-defined]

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

    # --- main thread ---
    def drain(self, until_wall: float, tick: int) -> None:
        """Handle inbox items until `until_wall`, or earlier once every live agent (but suspect ones) has
        delivered `tick`; every item that passes validation is recorded."""
        intake = self.intake
        while not intake.complete(tick):
            timeout = until_wall - time.time()
            if timeout <= 0:
                return
            # lanes over their work budget go last, and one whose items take longer than is left waits
            got = intake.inbox.get(timeout=min(timeout, 0.05), demoted=intake.suspects | intake.over_budget(),
                                   skip=intake.too_costly(timeout))
            if got is not None:
                self.take(got, tick)

    def take(self, got: tuple[str, tuple[str, bytes, int]], tick: int) -> None:
        """Validate one inbox item while working on `tick`; record it if it passes, under the topic that says
        whether this tick's forecast uses it (Intake.handle)."""
        lane, (key, data, recv_ns) = got
        topic = self.intake.handle(lane, key, data, recv_ns, tick)
        if topic is not None:
            self.record(topic, data, recv_ns)

    def run(self, session: zenoh.Session, stop: threading.Event, duration: float | None = None) -> int:
        """The loop on an open `session` (opened by the caller, before the forecaster is loaded, so a bad
        endpoint fails fast); closes the session and the recording when `stop` is set or after `duration`."""
        cfg = self.cfg
        started = time.monotonic()
        with session:
            self.session = session
            self.pose.start(stop)
            subs = [session.declare_subscriber(k, self.on_sample) for k in subscriptions(cfg)]
            live = session.liveliness().declare_subscriber(keys.all_alive(cfg.site), self.on_alive, history=True)
            health_q = session.declare_queryable(keys.health(cfg.site, cfg.name), self.on_health_query)
            poses_q = session.declare_queryable(keys.poses(cfg.site, cfg.name), self.on_poses_query)
            each_q = session.declare_queryable(keys.pose_of(cfg.site, cfg.name, "*"), self.on_poses_each_query)
            refresh_q = session.declare_queryable(keys.refresh(cfg.site, cfg.name), self.on_refresh_query)
            fpub = reliable_publisher(session, keys.forecasts(cfg.site, cfg.name))
            ppub = reliable_publisher(session, keys.poses(cfg.site, cfg.name))
            hpub = reliable_publisher(session, keys.health(cfg.site, cfg.name))
            tick = tick_of(self.clock.now())
            pose_version = -1
            pose_seq = 0
            last_pose_checks: list[str] = []  # the health status parts of the pose checks, as last published
            log.info("ego %s up on camera %s, forecaster %s; %s; recording %s", cfg.name, cfg.camera,
                     self.pipeline.forecaster.name, endpoints_text(cfg.bus), self.recording_files())
            sdnotify.ready(f"ego {cfg.name}: subscribed to {keys.everything(cfg.site)}")
            while not stop.is_set():
                if duration is not None and time.monotonic() - started >= duration:
                    break
                self.drain(self.clock.wall_of(time_of(tick) + cfg.max_wait_s), tick)
                batches = self.intake.take(tick)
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
                    if result.withheld:
                        self.counters["ticks_tracks_withheld"] += 1
                    self.note_budget(result.budget)
                self.pose.apply_outcomes(time.time())
                tp = self.pipeline.track_poses
                self.pose.schedule(self.intake.alive, time.time(), tp.replaced_after_change if tp is not None else set())
                if self.registry.version != pose_version:
                    self.poses_bytes = [(m.camera, encode(m))
                                        for m in self.registry.to_messages(cfg.name, pose_seq, tick)]
                    for _, data in self.poses_bytes:
                        self.publish(ppub, data)
                    pose_seq += len(self.poses_bytes)
                    pose_version = self.registry.version
                self.update_health(tick)
                pose_checks = tp.status_parts() if tp is not None else []
                if tick % 5 == 0:
                    self.publish(hpub, self.health_bytes)
                    self.resync_liveliness(session, time.time())
                elif pose_checks != last_pose_checks:  # a camera withheld, used again, found disagreeing: at once
                    self.publish(hpub, self.health_bytes)
                last_pose_checks = pose_checks
                self.retry_state(time.monotonic())
                sdnotify.watchdog()
                tick += 1
                behind = tick_of(self.clock.now()) - tick
                if behind > 2:  # we fell behind: skip ahead instead of forecasting the past
                    self.counters["ticks_skipped"] += behind
                    tick += behind
            sdnotify.stopping("finishing the tick and closing the recording")
            self.drain(time.time() + 0.2, tick)  # record what the agents sent for the tick we stopped in
            self.drain_backlog(time.time() + cfg.recording.stop_drain_s, tick)
            for sub in subs:
                sub.undeclare()
            for ent in (live, health_q, poses_q, each_q, refresh_q, fpub, ppub, hpub):
                ent.undeclare()
        if self.recorder is not None:
            self.recorder.close()
            self.counters["recorded"] = self.recorder.messages
            log.info("recorded %d messages to %s", self.recorder.messages, self.recorder.path)
        log.info("ego stopped: %s", json.dumps(dict(self.all_counters()), sort_keys=True))
        return 0

    def recording_files(self) -> str:
        """Where the recording goes, for the start-up line: the folder and the files' name pattern."""
        if self.recorder is None:
            return "off"
        return str(Path(self.cfg.recording.dir).resolve() / f"{self.recorder.recorder.prefix}-<UTC time>-<n>.mcap")

    def publish(self, pub: object, data: bytes) -> None:
        """Put one of our outputs on the bus and into the record."""
        pub.put(data)  # type: ignore[attr-defined]
        self.record(str(pub.key_expr), data)  # type: ignore[attr-defined]

    def drain_backlog(self, until_wall: float, tick: int) -> None:
        """On stop: validate and record everything still waiting in the inbox (an overloaded ego may hold
        many ticks of batches), until it is empty or `until_wall`; what is left is counted and logged."""
        intake = self.intake
        while time.time() < until_wall:
            got = intake.inbox.get(timeout=0.0)
            if got is None:
                break
            self.take(got, tick)
        left = len(intake.inbox)
        if left:
            self.counters["unrecorded_at_stop"] += left
            log.warning("stopping with %d received messages not recorded (recording.stop_drain_s %.1f s)",
                        left, self.cfg.recording.stop_drain_s)

    def record(self, key: str, data: bytes, log_time_ns: int | None = None) -> None:
        """Write one message to the recording and, with `recording.scene`, the scene messages it completes
        (ego/scene/build.py: a ForecastBatch completes its tick's scene), at the same log time."""
        if self.recorder is None:
            return
        now = time.time_ns() if log_time_ns is None else log_time_ns
        self.recorder.write(key, data, now)
        if self.scene is None:
            return
        try:
            for m in self.scene.feed(key, data, now):
                self.recorder.write(m.topic, m.data, m.log_time_ns, schema=m.schema)
        except Exception as exc:  # the scene is a viewer's aid: no fault in it may stop the ego or its record
            self.counters["scene_failed"] += 1
            log.warning("scene of %s not built: %s", key, exc)

    def retry_state(self, now: float) -> None:
        """While the disk refuses the pose state file, log it once and save again every recording.retry_s
        (monotonic `now`, s); log when it is saved again."""
        reg, retry_s = self.registry, self.cfg.recording.retry_s
        if reg.save_error is None:
            if self.state_failed is not None:
                log.warning("state saved again to %s", reg.state_path)
                self.state_failed = None
            return
        if self.state_failed is None:
            self.counters["state_not_saved"] += 1
            log.error("state_not_saved: %s: %s; the poses are kept in memory, saving again every %.0f s",
                      reg.state_path, reg.save_error, retry_s)
            self.state_failed, self.state_retry_at = reg.save_error, now + retry_s
        elif now >= self.state_retry_at:
            self.state_retry_at = now + retry_s
            reg.save()

    def disk_faults(self) -> list[str]:
        """The status parts of a recording or a state file the disk refuses."""
        out = []
        if self.recorder is not None and self.recorder.failed is not None:
            out.append(f"recording_failed: {self.recorder.failed}")
        if self.registry.save_error is not None:
            out.append(f"state_not_saved: {self.registry.save_error}")
        return out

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
        """Every counter of the ego: the intake's (bus callbacks and inbox drops included), the pose
        worker's, the loop's, the recording's and the from-tracks poses'."""
        disk = self.recorder.counters if self.recorder is not None else Counter()
        tracks = self.pipeline.track_poses.counters if self.pipeline.track_poses is not None else Counter()
        cal = self.pipeline.calibration
        checks = Counter(cal.counters()) if cal is not None else Counter()
        return self.intake.all_counters() + self.pose.counters + self.counters + disk + tracks + checks

    def update_health(self, tick: int) -> None:
        """Build this tick's Health into `health_bytes` (served on query, published every 5th tick)."""
        now = time.time()
        stale = self.intake.update_stale(now)
        backlog_ms = self.intake.backlog_ms(time.time_ns())
        timings = {**self.timings, "backlog_ms": backlog_ms, **clock_timings(self.intake.clock_offset_s())}
        behind = len(self.intake.inbox) if backlog_ms > STEP_S * 1e3 else 0
        silent = self.intake.agent_set - self.intake.last_seen.keys()  # configured, never heard from
        tp = self.pipeline.track_poses
        status = health_status(stale, self.budget_status, self.intake.current_suspects(), behind, backlog_ms, silent,
                               self.disk_faults(), tp.status_parts() if tp is not None else ())
        cal = self.pipeline.calibration
        health = build_health(self.cfg.name, tick, now, self.all_counters(), self.intake.staleness_s(now), timings,
                              status, self.intake.agent_set, cal.coverage_map() if cal is not None else {})
        # what cannot be encoded is served as such, never an older snapshot instead
        self.health_bytes, failure = encode_health_or_failure(health, self.counters["health_failed"] + 1)
        if failure:
            self.counters["health_failed"] += 1
            if self.counters["health_failed"] % 100 == 1:  # each tick would flood the log
                log.warning("%s (%d times)", failure, self.counters["health_failed"])


def main(argv: list[str] | None = None) -> int:
    """Exit status: 0 done, 2 bad input (configuration, files, bus), logged in one line."""
    args = parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        cfg = build_config(args)
        if args.replay:
            return replay(cfg, args.replay, args.out, args.force)
        if cfg.recording.enabled:
            folder(cfg.recording.dir, "recording.dir")
        folder(cfg.state_dir, "state_dir")
        session = open_session(cfg.bus)  # before the forecaster loads torch: a bad endpoint fails in a second
        try:
            daemon = EgoDaemon(cfg)
        except BaseException:
            session.close()
            raise
        return daemon.run(session, stop, args.duration)
    except CoopError as exc:
        log.error("%s", exc)
        return 2


def replay(cfg: EgoConfig, log_path: str, out: str | None, force: bool = False) -> int:
    """`--replay LOG --out OUT`: the pipeline on a recording, offline; prints what it did."""
    from ego.replay import replay_file

    if not out:
        raise CoopError("--replay needs --out OUT.mcap")
    n = replay_file(cfg, input_file(log_path, "--replay"), output_file(out, "--out"), force)
    print(f"replayed {n} ticks from {log_path} -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
