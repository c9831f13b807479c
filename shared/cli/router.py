"""`coop router`: a Zenoh router in a Python session, for sites without the `zenohd` binary.

It loads a Zenoh JSON5 config (deploy/zenoh/router*.json5), forces router mode with multicast
scouting off (through `shared.bus`, like every other session of the project), and runs until SIGTERM
or SIGINT. Under systemd (`Type=notify`) it sends READY once the listeners are open, WATCHDOG every
loop, a STATUS line with the connected routers/peers/clients, and STOPPING on shutdown. Connections
and disconnections are logged (journald under systemd), and so are Zenoh's warnings, refused TLS
handshakes and access-control denials (the node's certificate name, the action, the key: the first of
each, the rest counted in the STATUS line; shared/zenoh_log.py). Where `zenohd` is installed it can run the
same JSON5 files instead: `zenohd -c /etc/coop/zenoh/router.json5`.
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import signal
import threading
from collections import Counter
from collections.abc import Iterable

from shared.bus import open_session
from shared.config import BusConfig
from shared.errors import CoopError
from shared.sdnotify import Notifier
from shared.zenoh_log import ZenohLogTap, start_router_log

log = logging.getLogger("coop-router")

# A config error is final: systemd should not restart-loop on it (see deploy/systemd, exit status 2).
EXIT_CONFIG = 2
# s from SIGTERM/SIGINT to a forced exit (status 1, every thread's traceback on stderr) if closing the Zenoh
# session hangs (a hang seen once in CI, 2026-12-18, not reproduced); under systemd's TimeoutStopSec=10, so
# the journal gets the traceback before systemd's SIGKILL would come
STOP_DEADLINE_S = 8.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None, help="Zenoh JSON5 config file (e.g. /etc/coop/zenoh/router.json5)")
    parser.add_argument(
        "--listen", action="append", default=None, metavar="ENDPOINT",
        help="listen endpoint, replaces the file's (repeatable), e.g. tls/0.0.0.0:7447",
    )
    parser.add_argument(
        "--connect", action="append", default=None, metavar="ENDPOINT",
        help="another router to link with, replaces the file's (repeatable)",
    )
    parser.add_argument("--status-period", type=float, default=1.0, help="seconds between status updates")
    parser.add_argument("--log-level", default="INFO", help="log verbosity (DEBUG, INFO, WARNING, ERROR)")


def status_line(zid: str, kinds: Iterable[str]) -> str:
    """One line for `systemctl status`: the router's id and how many of each kind of node it serves.

    kinds: the `WhatAmI` of each open transport, as 'router', 'peer' or 'client'.
    """
    n = Counter(kinds)
    return f"router {zid}: {n['router']} routers, {n['peer']} peers, {n['client']} clients"


def _transports(session: object) -> dict[str, str]:
    """zid → kind of every node with an open transport to this router."""
    return {str(t.zid): str(t.whatami).lower() for t in session.info.transports()}  # type: ignore[attr-defined]


def serve(bus: BusConfig, stop: threading.Event, notifier: Notifier, status_period: float = 1.0,
          tap: ZenohLogTap | None = None) -> int:
    """Run the router until `stop` is set; returns the process exit status. tap: Zenoh's log, whose
    refusals the STATUS line counts."""

    def status(kinds: Iterable[str]) -> str:
        refused = tap.summary() if tap is not None else ""
        return status_line(zid, kinds) + (f"; {refused}" if refused else "")

    period = status_period
    if notifier.watchdog_interval is not None:
        # systemd wants a ping at least every half watchdog interval; a quarter leaves slack for a busy host.
        period = min(period, notifier.watchdog_interval / 4)
    with open_session(bus) as session:
        zid = str(session.info.zid())
        seen = _transports(session)
        notifier.ready(status(seen.values()))
        log.info("router %s up: listen %s, connect %s", zid, bus.listen or "(from config)", bus.connect or "(from config)")
        while not stop.wait(period):
            now = _transports(session)
            for z in now.keys() - seen.keys():
                log.info("%s %s connected", now[z], z)
            for z in seen.keys() - now.keys():
                log.info("%s %s disconnected", seen[z], z)
            seen = now
            notifier.watchdog()
            notifier.status(status(now.values()))
        notifier.stopping(f"router {zid}: stopping")
        log.info("router %s: closing its Zenoh session", zid)
    log.info("router %s stopped%s", zid, f"; {tap.summary()}: {dict(tap.counts)}" if tap is not None and tap.summary() else "")
    return 0


def run(args: argparse.Namespace) -> int:
    tap = start_router_log(log)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stop = threading.Event()

    def on_signal(*_: object) -> None:
        if not stop.is_set():
            # faulthandler's watchdog is a C thread: it fires even if the close below never returns
            faulthandler.dump_traceback_later(STOP_DEADLINE_S, exit=True)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    bus = BusConfig(mode="router", listen=args.listen or [], connect=args.connect or [], zenoh_config=args.config)
    try:
        return serve(bus, stop, Notifier.from_env(), args.status_period, tap)
    except CoopError as exc:
        log.error("%s", exc)
        return EXIT_CONFIG
    finally:
        faulthandler.cancel_dump_traceback_later()
