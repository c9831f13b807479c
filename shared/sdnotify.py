"""systemd service notifications (`sd_notify(3)`) sent straight to `$NOTIFY_SOCKET`.

The protocol is one AF_UNIX datagram per notification holding newline-separated `KEY=VALUE`
assignments; a socket name starting with '@' is in Linux's abstract namespace. Outside a
`Type=notify` unit `$NOTIFY_SOCKET` is unset and every call here is a no-op returning False, so the
daemons call these unconditionally. A notification that cannot be delivered is never an error: the
daemon goes on and the call returns False.

    notifier = Notifier.from_env()         # once, at start-up
    notifier.ready("tracking 3 pedestrians")
    while running:
        ...; notifier.watchdog()           # at least every notifier.watchdog_interval / 2 seconds
    notifier.stopping()

The module-level `ready()`, `watchdog()`, `stopping()`, `status()` and `watchdog_interval()` do the
same from `os.environ` for callers that do not keep a notifier.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping
from dataclasses import dataclass


def _socket_address(name: str) -> str:
    """`$NOTIFY_SOCKET` value → the address `socket.sendto` takes ('@x' → abstract '\\0x')."""
    return "\0" + name[1:] if name.startswith("@") else name


def _watchdog_seconds(env: Mapping[str, str], pid: int) -> float | None:
    """The watchdog timeout in seconds from `$WATCHDOG_USEC`, or None when it is unset, invalid, zero
    or meant for another process (`$WATCHDOG_PID` names a different pid)."""
    usec = env.get("WATCHDOG_USEC", "")
    if not usec.isdigit() or int(usec) == 0:
        return None
    wd_pid = env.get("WATCHDOG_PID", "")
    if wd_pid and (not wd_pid.isdigit() or int(wd_pid) != pid):
        return None
    return int(usec) / 1e6


@dataclass(frozen=True)
class Notifier:
    """Where notifications go and how often the watchdog wants them.

    socket_name: `$NOTIFY_SOCKET` as systemd set it (a path, or '@name' for the abstract namespace),
        None outside a notify unit.
    watchdog_interval: the unit's `WatchdogSec` in seconds (from `$WATCHDOG_USEC`), None when the
        watchdog is off; `watchdog()` must be called at least every half of it.
    """

    socket_name: str | None = None
    watchdog_interval: float | None = None

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None, pid: int | None = None) -> Notifier:
        """Read `$NOTIFY_SOCKET`, `$WATCHDOG_USEC` and `$WATCHDOG_PID` (default `os.environ`, this pid)."""
        env = os.environ if env is None else env
        name = env.get("NOTIFY_SOCKET") or None
        return cls(name, _watchdog_seconds(env, os.getpid() if pid is None else pid))

    @property
    def enabled(self) -> bool:
        return self.socket_name is not None

    def notify(self, state: str) -> bool:
        """Send `state` (e.g. "READY=1\\nSTATUS=up") as one datagram; True if it was sent."""
        if self.socket_name is None:
            return False
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
                # never block: a reader that stopped reading (a full queue) must not freeze the daemon
                sock.sendto(state.encode("utf-8"), socket.MSG_DONTWAIT, _socket_address(self.socket_name))
        except OSError:
            # systemd gone, socket not reachable (e.g. a sandbox) or its queue full: keep working.
            return False
        return True

    def ready(self, status_text: str | None = None) -> bool:
        """Start-up is complete (`READY=1`), optionally with a status line."""
        return self.notify("READY=1" + ("" if status_text is None else "\nSTATUS=" + _one_line(status_text)))

    def watchdog(self) -> bool:
        """The main loop is alive (`WATCHDOG=1`); sent at most every quarter of the watchdog interval (or once
        a second without one), so a fast loop can call it every iteration."""
        now = time.monotonic()
        period = self.watchdog_interval / 4 if self.watchdog_interval else 1.0
        if now - _last_watchdog.get(self.socket_name, -1e9) < period:
            return False
        _last_watchdog[self.socket_name] = now
        return self.notify("WATCHDOG=1")

    def stopping(self, status_text: str | None = None) -> bool:
        """Shutdown has begun (`STOPPING=1`)."""
        return self.notify("STOPPING=1" + ("" if status_text is None else "\nSTATUS=" + _one_line(status_text)))

    def status(self, text: str) -> bool:
        """Free-form status shown by `systemctl status` (`STATUS=...`, one line)."""
        return self.notify("STATUS=" + _one_line(text))


_last_watchdog: dict[str | None, float] = {}


def _one_line(text: str) -> str:
    # A newline would start a new KEY=VALUE assignment in the datagram.
    return " ".join(text.splitlines())


def ready(status_text: str | None = None) -> bool:
    """`READY=1` to `$NOTIFY_SOCKET` (no-op, False, when unset)."""
    return Notifier.from_env().ready(status_text)


def watchdog() -> bool:
    """`WATCHDOG=1` to `$NOTIFY_SOCKET` (no-op, False, when unset)."""
    return Notifier.from_env().watchdog()


def stopping(status_text: str | None = None) -> bool:
    """`STOPPING=1` to `$NOTIFY_SOCKET` (no-op, False, when unset)."""
    return Notifier.from_env().stopping(status_text)


def status(text: str) -> bool:
    """`STATUS=text` to `$NOTIFY_SOCKET` (no-op, False, when unset)."""
    return Notifier.from_env().status(text)


def watchdog_interval() -> float | None:
    """The unit's watchdog timeout in seconds from `$WATCHDOG_USEC` for this process, or None."""
    return Notifier.from_env().watchdog_interval
