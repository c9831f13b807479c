"""The shipped deploy/zenoh configs and `coop router`, for real on 127.0.0.1.

Routers run as `python -m shared.cli router` subprocesses with a real `$NOTIFY_SOCKET`; agents and egos
are sessions built the way the daemons build theirs (`shared.bus`: the JSON5 file, then mode and
endpoints), with the files' host names replaced by loopback endpoints on free ports.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh

from shared.bus import zenoh_config
from shared.config import BusConfig
from shared.paths import PROJECT_ROOT

ZENOH_DIR = PROJECT_ROOT / "deploy" / "zenoh"
FILES = sorted(p.name for p in ZENOH_DIR.glob("*.json5"))
LEASE_S = 2.0


def _json(conf: zenoh.Config, key: str) -> Any:
    return json.loads(conf.get_json(key))


@pytest.mark.parametrize("name", FILES)
def test_shipped_config_parses_and_holds_the_site_rules(name: str) -> None:
    conf = zenoh.Config.from_file(str(ZENOH_DIR / name))  # Zenoh's own parser: unknown fields are errors
    mode = _json(conf, "mode")
    assert mode == name.split("-")[0].split(".")[0] or (mode, name) == ("peer", "peer-loopback.json5")
    assert _json(conf, "transport/link/tx/lease") == int(LEASE_S * 1000)
    assert _json(conf, "transport/link/tx/keep_alive") == 4
    assert _json(conf, "transport/unicast/open_timeout") == 1000  # a frozen endpoint must not hold a dialler 10 s
    assert _json(conf, "scouting/multicast/enabled") is False
    listen = _json(conf, "listen/endpoints")
    if mode == "router":
        assert listen and all(ep.endswith(":7447") for ep in listen)
    else:
        assert listen == []  # agents and egos open no port unless their YAML asks for one
    if "tls" in name or "acl" in name:
        assert _json(conf, "transport/link/protocols") == ["tls"]
        assert all(ep.startswith("tls/") for ep in listen + _json(conf, "connect/endpoints"))


def test_shipped_set_is_complete() -> None:
    assert set(FILES) >= {
        "peer-loopback.json5", "router.json5", "client.json5", "router-a.json5", "router-b.json5",
        "client-redundant.json5", "router-tls.json5", "client-tls.json5", "router-mtls.json5",
        "client-mtls.json5", "router-acl.json5",
    }


def _config(file: str, mode: str, listen: list[str] | None = None, connect: list[str] | None = None) -> zenoh.Config:
    return zenoh_config(BusConfig(mode=mode, listen=listen or [], connect=connect or [],  # type: ignore[arg-type]
                                  zenoh_config=str(ZENOH_DIR / file)))


class Inbox:
    """Samples (key, payload, arrival time) a subscriber got, with a wait for a predicate."""

    def __init__(self) -> None:
        self.got: list[tuple[str, bytes, float]] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.got.append((f"{str(sample.kind).rsplit('.', 1)[-1]}:{sample.key_expr}", sample.payload.to_bytes(), time.monotonic()))
            self._cond.notify_all()

    def wait(self, pred: Callable[[list[tuple[str, bytes, float]]], bool], timeout: float = 5.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: pred(self.got), timeout)


def _put_until(put: Callable[[], object], inbox: Inbox, count: int, timeout: float = 5.0) -> bool:
    """Call `put` every 0.05 s until `inbox` holds `count` samples: declarations take a moment to travel."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        put()
        if inbox.wait(lambda g: len(g) >= count, 0.05):
            return True
    return False


def test_peer_loopback_ego_and_agent_exchange(free_port: Callable[[], int]) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    inbox = Inbox()
    with zenoh.open(_config("peer-loopback.json5", "peer", listen=[ep])) as ego:
        ego.declare_subscriber("coop/demo/*/tracks", inbox)
        with zenoh.open(_config("peer-loopback.json5", "peer", connect=[ep])) as agent:
            assert [str(z) for z in agent.info.peers_zid()] == [str(ego.info.zid())]
            agent.put("coop/demo/cam1/tracks", b"batch")
            assert inbox.wait(lambda g: [k for k, _, _ in g] == ["PUT:coop/demo/cam1/tracks"])


@dataclass
class RouterProc:
    proc: subprocess.Popen[bytes]
    notify: socket.socket
    endpoint: str
    zid: str

    def recv(self, timeout: float = 10.0) -> str:
        self.notify.settimeout(timeout)
        return self.notify.recv(4096).decode()

    def recv_until(self, prefix: str, timeout: float = 10.0) -> str:
        deadline = time.monotonic() + timeout
        while True:
            msg = self.recv(max(0.01, deadline - time.monotonic()))
            if msg.startswith(prefix):
                return msg


@contextmanager
def coop_router(file: str, listen: str, connect: list[str] | None = None) -> Iterator[RouterProc]:
    """`coop router --config deploy/zenoh/<file>` as a subprocess; yields once it sent READY=1."""
    name = f"coop-test-router-{uuid.uuid4().hex}"
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind("\0" + name)
    cmd = [sys.executable, "-m", "shared.cli", "router", "--config", str(ZENOH_DIR / file), "--listen", listen,
           "--status-period", "0.2"]
    for ep in connect or []:
        cmd += ["--connect", ep]
    env = dict(os.environ, NOTIFY_SOCKET="@" + name, WATCHDOG_USEC="2000000")
    proc = subprocess.Popen(cmd, cwd=PROJECT_ROOT, env=env, stderr=subprocess.PIPE)
    try:
        notify.settimeout(30.0)
        ready = notify.recv(4096).decode()
        assert ready.startswith("READY=1\nSTATUS=router "), ready
        yield RouterProc(proc, notify, listen, ready.split("STATUS=router ")[1].split(":")[0])
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
        notify.close()


def test_coop_router_serves_clients_and_reports_to_systemd(free_port: Callable[[], int]) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    inbox = Inbox()
    with coop_router("router.json5", ep) as router:
        with zenoh.open(_config("client.json5", "client", connect=[ep])) as ego, \
                zenoh.open(_config("client.json5", "client", connect=[ep])) as agent:
            assert [str(z) for z in agent.info.routers_zid()] == [router.zid]
            ego.declare_subscriber("coop/lab/*/tracks", inbox)
            assert _put_until(lambda: agent.put("coop/lab/cam1/tracks", b"through the router"), inbox, 1)
            assert router.recv_until(f"STATUS=router {router.zid}: 0 routers, 0 peers, 2 clients")
            assert router.recv_until("WATCHDOG=1")
        router.proc.send_signal(signal.SIGTERM)
        assert router.recv_until("STOPPING=1").startswith("STOPPING=1")
        assert router.proc.wait(10) == 0


def test_coop_router_whose_session_close_hangs_exits_with_every_thread_s_traceback() -> None:
    """The shutdown deadline: `serve` stands in for a Zenoh close that never returns once stopped (seen once in
    CI); SIGTERM then ends the process with status 1 after STOP_DEADLINE_S (here 1 s), the tracebacks on stderr."""
    code = (
        "import os, signal, threading, time, types\n"
        "import shared.cli.router as r\n"
        "r.STOP_DEADLINE_S = 1.0\n"
        "def serve(bus, stop, notifier, period, tap):\n"
        "    threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGTERM)).start()\n"
        "    stop.wait()\n"
        "    time.sleep(60)  # the close that hangs\n"
        "    return 0\n"
        "r.serve = serve\n"
        "raise SystemExit(r.run(types.SimpleNamespace(log_level='INFO', listen=None, connect=None, config=None,\n"
        "                                             status_period=1.0)))\n"
    )
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-c", code], cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=30)
    assert done.returncode == 1, done.stderr[-2000:]
    assert time.monotonic() - t0 < 20
    assert "Timeout" in done.stderr and "in serve" in done.stderr  # faulthandler's dump names the hung frame


def test_coop_router_bad_config_exits_with_config_status(tmp_path: Path) -> None:
    bad = tmp_path / "router.json5"
    bad.write_text('{ mode: "router", transport: { link: { tx: { leese: 2000 } } } }')
    done = subprocess.run([sys.executable, "-m", "shared.cli", "router", "--config", str(bad)],
                          cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert str(bad) in done.stderr and "leese" in done.stderr


def _client_proc(file: str, connect: list[str], token: str) -> subprocess.Popen[str]:
    """An agent-like client in its own process holding a liveliness token (so it can be frozen)."""
    code = (
        "import sys, time\n"
        "from shared.bus import open_session\n"
        "from shared.config import BusConfig\n"
        "with open_session(BusConfig(mode='client', connect=sys.argv[3:], zenoh_config=sys.argv[1])) as s:\n"
        "    t = s.liveliness().declare_token(sys.argv[2])\n"
        "    print('up', flush=True)\n"
        "    time.sleep(600)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(ZENOH_DIR / file), token, *connect],
                            cwd=PROJECT_ROOT, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "up"
    return proc


def test_frozen_agent_noticed_within_the_lease(free_port: Callable[[], int]) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    alive = Inbox()
    with coop_router("router.json5", ep), zenoh.open(_config("client.json5", "client", connect=[ep])) as ego:
        ego.liveliness().declare_subscriber("coop/lab/*/alive", alive)
        agent = _client_proc("client.json5", [ep], "coop/lab/cam1/alive")
        try:
            assert alive.wait(lambda g: [k for k, _, _ in g] == ["PUT:coop/lab/cam1/alive"])
            os.kill(agent.pid, signal.SIGSTOP)  # frozen: the socket stays open, only keep-alives stop
            frozen = time.monotonic()
            assert alive.wait(lambda g: len(g) == 2, timeout=15.0)
        finally:
            agent.kill()
            agent.wait(10)
        key, _, at = alive.got[1]
        noticed = at - frozen
        print(f"\nfrozen agent's liveliness token withdrawn after {noticed:.2f} s (lease {LEASE_S:.1f} s; "
              f"Zenoh's default lease is 10 s)")
        assert key == "DELETE:coop/lab/cam1/alive"
        assert noticed <= 2 * LEASE_S


def test_redundant_routers_route_between_them_and_survive_a_frozen_router(free_port: Callable[[], int]) -> None:
    ep_a, ep_b = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    inbox = Inbox()
    with ExitStack() as stack:
        a = stack.enter_context(coop_router("router-a.json5", ep_a, connect=[ep_b]))
        b = stack.enter_context(coop_router("router-b.json5", ep_b, connect=[ep_a]))
        assert a.recv_until(f"STATUS=router {a.zid}: 1 routers")
        # One client on each router: the two routers carry the traffic between them.
        only_a = stack.enter_context(zenoh.open(_config("client.json5", "client", connect=[ep_a])))
        only_b = stack.enter_context(zenoh.open(_config("client.json5", "client", connect=[ep_b])))
        only_b.declare_subscriber("coop/lab/**", inbox)
        assert _put_until(lambda: only_a.put("coop/lab/cam1/tracks", b"a to b"), inbox, 1)
        only_a.close()
        only_b.close()

        # Agent and ego list both routers and start on A (the first); then A freezes.
        ego = stack.enter_context(zenoh.open(_config("client-redundant.json5", "client", connect=[ep_a, ep_b])))
        agent = stack.enter_context(zenoh.open(_config("client-redundant.json5", "client", connect=[ep_a, ep_b])))
        assert [str(z) for z in ego.info.routers_zid()] == [a.zid]
        assert [str(z) for z in agent.info.routers_zid()] == [a.zid]
        got = Inbox()
        ego.declare_subscriber("coop/lab/*/tracks", got)
        pub = agent.declare_publisher("coop/lab/cam1/tracks")
        assert _put_until(lambda: pub.put(b"before"), got, 1)
        os.kill(a.proc.pid, signal.SIGSTOP)
        frozen = time.monotonic()
        n = 0

        def after_the_freeze(g: list[tuple[str, bytes, float]]) -> list[float]:
            return [t for _, payload, t in g if payload != b"before"]  # (a late warm-up sample is no resumption)

        # The agent keeps publishing every 0.1 s; traffic resumes once both clients moved to B.
        while time.monotonic() - frozen < 15.0 and not got.wait(after_the_freeze, timeout=0.1):
            n += 1
            pub.put(str(n).encode())
        os.kill(a.proc.pid, signal.SIGKILL)
        arrived = after_the_freeze(got.got)
        assert arrived, "traffic never resumed through router B"
        resumed = arrived[0] - frozen
        print(f"\nrouter A frozen: traffic resumed through router B after {resumed:.2f} s "
              f"(lease {LEASE_S:.1f} s + reconnection)")
        assert [str(z) for z in ego.info.routers_zid()] == [b.zid]
        assert resumed <= 3 * LEASE_S
