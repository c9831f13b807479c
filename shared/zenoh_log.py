"""Zenoh's own log (Rust, written to standard output) read back in the process, for `coop router`.

Zenoh reports an access-control denial only as a trace line of its `access_control` interceptor (with the
node's certificate name) and a refused TLS handshake as a warning of its TLS link, both on standard output;
neither reaches Python. `ZenohLogTap` puts a pipe under file descriptor 1, forwards every other line
unchanged, logs the first denial per (node, action, key) and every refused handshake through Python's
logging (standard error), and counts them all.
"""

from __future__ import annotations

import logging
import os
import re
import threading
from collections import Counter
from dataclasses import dataclass
from typing import IO

import zenoh

# Warnings of every Zenoh module, and the access-control decisions (trace) that say who was refused what.
ROUTER_LOG_FILTER = "warn,zenoh::net::routing::interceptor::access_control=trace"

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_DENIED = re.compile(r" on (?P<subject>\S+) is unauthorized to (?P<action>.+?) \(ingress\) on (?P<key>\S+)")
_CERT_NAME = re.compile(r"CertCommonName\((?P<name>[^)]*)\)")
_REFUSED = re.compile(r"zenoh_link_tls\S*: (?P<detail>.*)")
_ACL_TARGET = "zenoh::net::routing::interceptor::access_control"


@dataclass(frozen=True)
class LogEvent:
    """One line of Zenoh's log, as the router reports it: kind is 'denied' (node, action, key set),
    'refused' (a TLS handshake; detail set), 'acl' (another access-control trace: not shown) or 'other'."""

    kind: str
    node: str = ""
    action: str = ""
    key: str = ""
    detail: str = ""


def parse_line(line: str) -> LogEvent:
    """Classify one line of Zenoh's log (colour codes allowed). node: the certificate's common name, else
    the subject Zenoh printed (interface, zid)."""
    text = _ANSI.sub("", line).rstrip("\n")
    m = _DENIED.search(text)
    if m and _ACL_TARGET in text:
        name = _CERT_NAME.search(m["subject"])
        return LogEvent("denied", name["name"] if name else m["subject"], m["action"], m["key"])
    if _ACL_TARGET in text and " TRACE " in text:
        return LogEvent("acl")
    m = _REFUSED.search(text)
    if m and " WARN " in text and "certificate" in m["detail"].lower():
        return LogEvent("refused", detail=m["detail"].split(". Hint:")[0])
    return LogEvent("other")


class ZenohLogTap:
    """Reads what is written to file descriptor 1 (Zenoh's log) on a thread and forwards the lines it does not
    report to the real standard output (`stream`). Its reports go to `log`, which must not write to
    standard output: from the reading thread, that could fill the pipe and block.

    counts: 'denied', 'handshake_refused' and 'denied_<node>'; log: where the reports go."""

    def __init__(self, log: logging.Logger) -> None:
        self.log = log
        self.counts: Counter[str] = Counter()
        self.lock = threading.Lock()
        self.shown: set[tuple[str, str, str]] = set()
        read_fd, write_fd = os.pipe()
        self.stream: IO[str] = os.fdopen(os.dup(1), "w", buffering=1)
        os.dup2(write_fd, 1)
        os.close(write_fd)
        self._reader = os.fdopen(read_fd, "r", errors="replace")
        threading.Thread(target=self._run, name="zenoh-log", daemon=True).start()

    def _run(self) -> None:
        for line in self._reader:
            self.handle(line)

    def handle(self, line: str) -> None:
        """Count, report or forward one line."""
        ev = parse_line(line)
        if ev.kind == "other":
            self.stream.write(line)
        elif ev.kind == "denied":
            with self.lock:
                self.counts["denied"] += 1
                self.counts[f"denied_{ev.node}"] += 1
                first = (ev.node, ev.action, ev.key) not in self.shown
                self.shown.add((ev.node, ev.action, ev.key))
            if first:
                self.log.warning("denied by the ACL: %s may not %s on %s (further ones are counted)",
                                 ev.node, ev.action, ev.key)
        elif ev.kind == "refused":
            with self.lock:
                self.counts["handshake_refused"] += 1
            self.log.warning("TLS handshake refused: %s", ev.detail)

    def summary(self) -> str:
        """'' while nothing was refused, else e.g. '20 denied, 1 handshake refused'."""
        with self.lock:
            denied, refused = self.counts["denied"], self.counts["handshake_refused"]
        if not denied and not refused:
            return ""
        return f"{denied} denied, {refused} handshake{'s' if refused != 1 else ''} refused"


def start_router_log(log: logging.Logger) -> ZenohLogTap:
    """Tap file descriptor 1, then turn on Zenoh's log (ROUTER_LOG_FILTER, or $RUST_LOG when set)."""
    tap = ZenohLogTap(log)
    zenoh.init_log_from_env_or(ROUTER_LOG_FILTER)
    return tap
