"""coop-agent: one camera's detections -> tracks -> 0.4 s state vectors on the Zenoh bus."""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

from agent.config import AgentConfig, load_agent_config
from agent.pipeline import AgentPipeline
from agent.source_factory import build_source
from shared import keys, sdnotify
from shared.bus import endpoints_text, open_session, reliable_publisher
from shared.bus_watch import AudienceLog, LinkLog
from shared.cli import LOG_LEVELS, package_version
from shared.config import ClockConfig
from shared.errors import ConfigError, CoopError
from shared.keys import check_name
from shared.timegrid import STEP_S, Clock, tick_of
from shared.wire import encode, encode_features

log = logging.getLogger("coop-agent")
NOBODY_SUBSCRIBED_S = 10.0  # wall seconds without a subscriber before the agent says so


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="coop-agent", description=__doc__)
    p.add_argument("--camera", default=None, help="camera name (default: the config's, else cam1)")
    p.add_argument("--config", default=None, help="agent YAML; without it, the built-in demo scenario")
    p.add_argument("--scenario", default=None, help="scenario YAML for the simulated source")
    p.add_argument("--site", default=None, help="site name, the bus's coop/<site>/ prefix (default: the config's, else demo)")
    p.add_argument("--connect", action="append", default=None, help="Zenoh endpoint to connect to (repeatable)")
    p.add_argument("--listen", action="append", default=None, help="Zenoh endpoint to listen on (repeatable)")
    p.add_argument("--clock-speed", type=float, default=None, help="simulated time runs this many times faster")
    p.add_argument("--clock-epoch", type=float, default=None, help="shared epoch of the simulated clock (s)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds of wall time")
    p.add_argument("--log-level", type=str.upper, choices=LOG_LEVELS, default="INFO", help="log verbosity")
    p.add_argument("--version", action="version", version=f"coop-agent {package_version()}")
    return p.parse_args(argv)


def name_arg(option: str, kind: str, value: str | None) -> str | None:
    """A name given on the command line (None: not given), checked as the config's names are."""
    if value is None:
        return None
    try:
        return check_name(kind, value)
    except ValueError as exc:
        raise ConfigError(f"{option}: {exc}") from None


def build_config(args: argparse.Namespace) -> AgentConfig:
    cfg = load_agent_config(args.config) if args.config else AgentConfig()
    bus = cfg.bus
    if args.connect is not None or args.listen is not None:
        bus = replace(bus, listen=args.listen or [], connect=args.connect or [])
    clock = ClockConfig(
        args.clock_speed if args.clock_speed is not None else cfg.clock.speed,
        args.clock_epoch if args.clock_epoch is not None else cfg.clock.epoch,
    )
    source = cfg.source
    if args.scenario:
        source = replace(source, scenario=str(Path(args.scenario).resolve()))
    site = name_arg("--site", "site", args.site) or cfg.site
    camera = name_arg("--camera", "camera", args.camera) or cfg.camera
    return AgentConfig(
        site, camera, bus, clock, source, cfg.tracker, cfg.publish_coasting_s
    )


def run(cfg: AgentConfig, stop: threading.Event, duration: float | None = None) -> int:
    source = build_source(cfg)
    if source.frame == "ground":
        log.info("agent %s publishes ground-frame positions (X, Y, 0 on its homography's plane): the ego needs a "
                 "configured pose of that plane", cfg.camera)
    clock = Clock(cfg.clock.speed, cfg.clock.epoch)
    frame_dt = 1.0 / source.fps
    # the pose registry asks for these once per agent: a static camera's view does not change
    features_bytes = encode_features(source.features(cfg.camera, time.time(), cfg.source.orb_features))
    t0 = clock.now()
    pipeline = AgentPipeline(cfg.camera, cfg.tracker, cfg.publish_coasting_s, tick_of(t0) + 1, source.frame)
    started = time.monotonic()
    skipped = published = stale_ticks = 0
    with open_session(cfg.bus) as session:
        token = session.liveliness().declare_token(keys.alive(cfg.site, cfg.camera))
        pub = reliable_publisher(session, keys.tracks(cfg.site, cfg.camera))
        fkey = keys.features(cfg.site, cfg.camera)
        queryable = session.declare_queryable(fkey, lambda q: q.reply(fkey, features_bytes))
        log.info("agent %s up: site %s, %.0f fps, clock x%.2f, %d-byte features; %s", cfg.camera, cfg.site,
                 source.fps, cfg.clock.speed, len(features_bytes), endpoints_text(cfg.bus))
        links = LinkLog(session, log)
        audience = AudienceLog(pub, log, NOBODY_SUBSCRIBED_S)
        next_frame = math.ceil(t0 / frame_dt) * frame_dt
        first_frame = True
        while not stop.is_set():
            if duration is not None and time.monotonic() - started >= duration:
                break
            clock.sleep_until(next_frame)
            stalled = clock.now() - next_frame
            if stalled > STEP_S:  # resumed after a stall (SIGSTOP, a suspended host): the missed ticks are stale
                n = math.floor(stalled / frame_dt)
                next_frame += n * frame_dt
                skipped += n
                stale = pipeline.skip_to(tick_of(next_frame))
                stale_ticks += stale
                log.warning("agent %s resumed %.1f s late: %d stale ticks not published", cfg.camera, stalled, stale)
            t = next_frame
            next_frame += frame_dt
            behind = clock.now() - next_frame
            if behind > frame_dt:  # fell behind real time: drop frames rather than lag
                n = math.ceil(behind / frame_dt)
                next_frame += n * frame_dt
                skipped += n
            positions, covs = source.detections(t)
            for batch in pipeline.add_frame(t, positions, covs, source.appearance()):
                pub.put(encode(batch))
                published += 1
            if first_frame:  # READY once the session is open and the first frame went through
                sdnotify.ready(f"agent {cfg.camera}: publishing on {keys.tracks(cfg.site, cfg.camera)}")
                first_frame = False
            sdnotify.watchdog()
        sdnotify.stopping()
        audience.close()
        links.close()
        queryable.undeclare()
        pub.undeclare()
        token.undeclare()
    log.info("agent %s stopped: %d batches published, %d frames skipped, %d stale ticks not published", cfg.camera,
             published, skipped, stale_ticks)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        return run(build_config(args), stop, args.duration)
    except CoopError as exc:
        log.error("%s", exc)
        return 2


if __name__ == "__main__":
    sys.exit(main())
