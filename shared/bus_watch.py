"""What a node tells its log about the bus: the peers and routers it is linked to (as links come and go),
and whether anyone subscribes to what it publishes ("nobody has subscribed to ... for 10 s")."""

from __future__ import annotations

import logging
import threading
from typing import Any

import zenoh


class LinkLog:
    """Logs each link to another node as it opens or closes (Zenoh's transport events, the links open
    at declaration included)."""

    def __init__(self, session: zenoh.Session, log: logging.Logger) -> None:
        self.log = log
        self.listener = session.info.declare_transport_events_listener(self.on_event, history=True)

    def on_event(self, event: Any) -> None:
        t = event.transport
        what = f"{str(t.whatami).lower()} {t.zid}"
        if str(event.kind).endswith("PUT"):
            self.log.info("connected to %s", what)
        else:
            self.log.warning("disconnected from %s", what)

    def close(self) -> None:
        self.listener.undeclare()


class AudienceLog:
    """Logs when a subscriber matches `publisher`'s key, and when nobody has for `quiet_s` wall seconds
    (once per quiet spell: from the start, or from the last subscriber leaving)."""

    def __init__(self, publisher: zenoh.Publisher, log: logging.Logger, quiet_s: float) -> None:
        self.key = str(publisher.key_expr)
        self.log = log
        self.quiet_s = quiet_s
        self.lock = threading.Lock()
        self.matching = False
        self.timer: threading.Timer | None = None
        self._arm()
        self.listener = publisher.declare_matching_listener(self.on_status)

    def on_status(self, status: Any) -> None:
        with self.lock:
            self.matching = bool(status.matching)
        if self.matching:
            self._cancel()
            self.log.info("a subscriber listens to %s", self.key)
        else:
            self.log.info("no subscriber left for %s", self.key)
            self._arm()

    def _arm(self) -> None:
        self._cancel()
        timer = threading.Timer(self.quiet_s, self._quiet)
        timer.daemon = True
        self.timer = timer
        timer.start()

    def _cancel(self) -> None:
        if self.timer is not None:
            self.timer.cancel()

    def _quiet(self) -> None:
        with self.lock:
            if self.matching:
                return
        self.log.warning("nobody has subscribed to %s for %.0f s: is an ego connected?", self.key, self.quiet_s)

    def close(self) -> None:
        self._cancel()
        self.listener.undeclare()
