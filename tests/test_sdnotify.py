"""sd_notify over real AF_UNIX datagram sockets (filesystem path and abstract namespace)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from shared import sdnotify
from shared.sdnotify import Notifier


@pytest.fixture
def path_socket(tmp_path: Path) -> Iterator[tuple[str, socket.socket]]:
    path = str(tmp_path / "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    yield path, sock
    sock.close()


@pytest.fixture
def abstract_socket() -> Iterator[tuple[str, socket.socket]]:
    name = f"coop-test-notify-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    yield "@" + name, sock
    sock.close()


def _recv(sock: socket.socket) -> str:
    return sock.recv(4096).decode()


def test_path_socket_gets_each_state(path_socket: tuple[str, socket.socket]) -> None:
    name, sock = path_socket
    n = Notifier(name)
    assert n.enabled
    assert n.ready()
    assert _recv(sock) == "READY=1"
    assert n.watchdog()
    assert _recv(sock) == "WATCHDOG=1"
    assert n.status("3 agents fresh")
    assert _recv(sock) == "STATUS=3 agents fresh"
    assert n.stopping("closing recording")
    assert _recv(sock) == "STOPPING=1\nSTATUS=closing recording"


def test_abstract_socket(abstract_socket: tuple[str, socket.socket]) -> None:
    name, sock = abstract_socket
    assert Notifier(name).ready("up")
    assert _recv(sock) == "READY=1\nSTATUS=up"


def test_status_newlines_cannot_inject_assignments(path_socket: tuple[str, socket.socket]) -> None:
    name, sock = path_socket
    Notifier(name).status("line one\nREADY=1")
    assert _recv(sock) == "STATUS=line one READY=1"


def test_module_functions_follow_environment(
    path_socket: tuple[str, socket.socket], monkeypatch: pytest.MonkeyPatch
) -> None:
    name, sock = path_socket
    monkeypatch.setenv("NOTIFY_SOCKET", name)
    assert sdnotify.ready()
    assert _recv(sock) == "READY=1"
    assert sdnotify.watchdog()
    assert _recv(sock) == "WATCHDOG=1"
    assert sdnotify.status("ok")
    assert _recv(sock) == "STATUS=ok"
    assert sdnotify.stopping()
    assert _recv(sock) == "STOPPING=1"


def test_unset_is_a_noop(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert not Notifier.from_env().enabled
    assert sdnotify.ready() is False
    assert sdnotify.watchdog() is False
    assert sdnotify.stopping() is False
    assert sdnotify.status("x") is False


def test_unreachable_socket_returns_false(tmp_path: Path) -> None:
    assert Notifier(str(tmp_path / "nobody-listens")).ready() is False
    assert Notifier("@coop-test-nobody-" + uuid.uuid4().hex).watchdog() is False


def test_watchdog_interval_from_environment() -> None:
    pid = 4242
    assert Notifier.from_env({"WATCHDOG_USEC": "3000000"}, pid).watchdog_interval == 3.0
    assert Notifier.from_env({"WATCHDOG_USEC": "2500000", "WATCHDOG_PID": "4242"}, pid).watchdog_interval == 2.5
    # Meant for another process (e.g. inherited from a parent): ignore it.
    assert Notifier.from_env({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "1"}, pid).watchdog_interval is None
    assert Notifier.from_env({"WATCHDOG_USEC": "0"}, pid).watchdog_interval is None
    assert Notifier.from_env({"WATCHDOG_USEC": "soon"}, pid).watchdog_interval is None
    assert Notifier.from_env({}, pid).watchdog_interval is None


def test_child_process_notifies_through_inherited_environment(
    abstract_socket: tuple[str, socket.socket],
) -> None:
    # What systemd does: the service process finds the socket only through its environment.
    name, sock = abstract_socket
    env = dict(os.environ, NOTIFY_SOCKET=name, WATCHDOG_USEC="4000000")
    code = (
        "from shared import sdnotify; import sys;"
        "sdnotify.ready('child up'); sdnotify.watchdog();"
        "sys.exit(0 if sdnotify.watchdog_interval() == 4.0 else 3)"
    )
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, timeout=30)
    assert done.returncode == 0
    assert _recv(sock) == "READY=1\nSTATUS=child up"
    assert _recv(sock) == "WATCHDOG=1"
