"""Starting the real daemons as processes on loopback, for integration tests."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import zenoh

from shared import keys
from shared.wire import Health, decode

ROOT = Path(__file__).resolve().parents[1]
T = TypeVar("T")


def wait_until(condition: Callable[[], T], timeout: float, what: str, period: float = 0.05) -> T:
    """The first truthy value of `condition()`, polled every `period` s: a test waits on what it needs instead
    of sleeping a fixed time. AssertionError naming `what` (and the last value) after `timeout` s."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout} s (last: {value!r})")
        time.sleep(period)


def query_health(session: zenoh.Session, site: str = "demo", ego: str = "ego1") -> Health | None:
    """The ego's Health from its queryable, or None if it did not answer within a second."""
    for r in session.get(keys.health(site, ego), timeout=1.0):
        if r.ok is not None:
            return decode(r.ok.payload.to_bytes(), Health)
    return None


def health_when(session: zenoh.Session, pred: Callable[[Health], bool], timeout: float, site: str = "demo",
                ego: str = "ego1") -> Health | None:
    """The first Health of the ego that satisfies `pred` (polled every 50 ms), or the last one it gave after
    `timeout` s (None if it never answered): the test's assertions then say what is wrong with it."""
    deadline = time.monotonic() + timeout
    last = None
    while True:
        h = query_health(session, site, ego)
        last = h or last
        if (h is not None and pred(h)) or time.monotonic() > deadline:
            return last
        time.sleep(0.05)


def spawn_notified(args: list[str], log: Path) -> tuple[subprocess.Popen[bytes], socket.socket]:
    """A Python child with its own $NOTIFY_SOCKET (abstract datagram socket), as systemd would start it."""
    name = f"coop-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    env = {**os.environ, "NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "1000000"}
    proc = subprocess.Popen([sys.executable, *args], cwd=ROOT, env=env, stdout=log.open("wb"), stderr=subprocess.STDOUT)
    return proc, sock


def notifications_until(sock: socket.socket, wanted: str, timeout: float) -> list[str]:
    """Datagrams received until one holds the assignment `wanted` (e.g. 'READY=1'); fails after `timeout`."""
    got: list[str] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            msg = sock.recv(4096).decode()
        except TimeoutError:
            break
        got.append(msg)
        if wanted in msg.split("\n"):
            return got
    raise AssertionError(f"no {wanted} within {timeout} s; got {got}")


class Site:
    """An ego and its agents as child processes, on one free port, with a shared simulated clock."""

    def __init__(self, port: int, record_dir: Path, speed: float = 3.0, epoch: float | None = None) -> None:
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.record_dir = record_dir
        self.speed = speed
        self.epoch = time.time() if epoch is None else epoch
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.logs: dict[str, Path] = {}
        self.notify: dict[str, socket.socket] = {}

    def _clock(self) -> list[str]:
        return ["--clock-speed", str(self.speed), "--clock-epoch", repr(self.epoch)]

    def _spawn(self, name: str, args: list[str]) -> subprocess.Popen[bytes]:
        log = self.record_dir / f"{name}.log"
        self.logs[name] = log
        p, self.notify[name] = spawn_notified(args, log)
        self.procs[name] = p
        return p

    def wait_ready(self, name: str, timeout: float = 60.0) -> None:
        """Block until daemon `name` sends READY=1 (or fail with its log)."""
        try:
            notifications_until(self.notify[name], "READY=1", timeout)
        except AssertionError as exc:
            raise AssertionError(f"{name} not ready after {timeout} s:\n{self.log(name)[-3000:]}") from exc

    def start_ego(self, *extra: str, wait: bool = True) -> subprocess.Popen[bytes]:
        """Start coop-ego; with `wait`, return once it is READY (subscribed, forecaster warmed up)."""
        p = self._spawn("ego", ["-m", "ego.daemon", "--listen", self.endpoint, "--record-dir",
                                   str(self.record_dir), "--state-dir", str(self.record_dir / "state"),
                                   *self._clock(), *extra])
        if wait:
            self.wait_ready("ego")
        return p

    def start_agent(self, camera: str, *extra: str, wait: bool = True) -> subprocess.Popen[bytes]:
        """Start coop-agent; with `wait`, return once its first frame went through."""
        p = self._spawn(camera, ["-m", "agent.daemon", "--camera", camera, "--connect", self.endpoint,
                                 *self._clock(), *extra])
        if wait:
            self.wait_ready(camera)
        return p

    def stop(self, timeout: float = 20.0) -> dict[str, int]:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        codes = {}
        for name, p in self.procs.items():
            try:
                codes[name] = p.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = -9
        return codes

    def log(self, name: str) -> str:
        return self.logs[name].read_text(errors="replace")

    def recordings(self) -> list[Path]:
        return sorted(self.record_dir.glob("demo-ego1-*.mcap"))


def replay_forecasts(recording: Path, out: Path, timeout: float, *extra: str) -> tuple[list[bytes], list[bytes]]:
    """`coop-ego --replay recording --out out *extra` (the demo site's ego1); the ForecastBatches as recorded
    and as replayed, each as its wire bytes less the header's sent_at (`ego.replay.unstamped`)."""
    from ego.replay import unstamped
    from shared.recording import read_records

    r = subprocess.run([sys.executable, "-m", "ego.daemon", "--replay", str(recording), "--out", str(out), *extra],
                       cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr
    topic = keys.forecasts("demo", "ego1")
    return ([unstamped(x.data) for x in read_records(recording) if x.topic == topic],
            [unstamped(x.data) for x in read_records(out) if x.topic == topic])

