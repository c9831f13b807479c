"""Where the daemons listen (README: everything on loopback): the TCP sockets a real coop-ego, coop-agent and
`coop demo` hold in LISTEN state, read from /proc. Zenoh's own default for a peer would be tcp/[::]:0, every
interface on a random port, so a node without `bus.listen` must listen nowhere."""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

import pytest

from shared.bus import free_loopback_port
from shared.programs import program_argv
from tests.daemons import ROOT, Site, wait_until

pytestmark = pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc/net/tcp")

LISTEN = "0A"


def listening(pid: int) -> set[tuple[str, int]]:
    """(address, port) of every TCP socket in LISTEN state that process `pid` holds."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = set()
    for table, width in (("tcp", 8), ("tcp6", 32)):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == LISTEN and f[9] in inodes:
                addr, port = f[1].split(":")
                out.add((_address(addr, width), int(port, 16)))
    return out


def _address(hex_addr: str, width: int) -> str:
    raw = bytes.fromhex(hex_addr)
    # /proc prints each 32-bit word in host (little-endian) order
    words = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    if width == 8:
        return ".".join(str(b) for b in words)
    return "::" if not any(words) else words.hex()


def test_agent_without_listen_listens_nowhere_and_ego_only_on_loopback(tmp_path: Path) -> None:
    site = Site(free_loopback_port(), tmp_path)
    try:
        ego = site.start_ego()
        agent = site.start_agent("cam1")  # built-in cam1 config: connects, no bus.listen
        assert listening(agent.pid) == set()
        assert listening(ego.pid) == {("127.0.0.1", int(site.endpoint.rsplit(":", 1)[1]))}
    finally:
        site.stop()


def test_demo_listens_on_loopback_only(tmp_path: Path) -> None:
    proc = subprocess.Popen([*program_argv("coop"), "demo", "--duration", "60", "--no-view", "--record-dir",
                             str(tmp_path / "rec")], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    try:
        out = proc.stdout
        assert out is not None
        wait_until(lambda: "forecasts" in out.readline(), 120, "the demo's first status line")

        def family() -> list[int]:
            kids = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
            return [proc.pid, *map(int, kids)]

        wait_until(lambda: len(family()) == 4, 60, "the ego and both agents started")
        sockets = {pid: listening(pid) for pid in family()}
        assert all(addr == "127.0.0.1" for s in sockets.values() for addr, _ in s), sockets
        assert sum(len(s) for s in sockets.values()) == 2, sockets  # the ego's port and the view's
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)
