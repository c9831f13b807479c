"""The systemd units: required settings, and `coop router` running under the units' sandbox.

`systemd-analyze verify` and `security` run on a real staged install in test_deploy_install.py (they
need the programs the units start). Here the units are parsed, and the router is run under the same
kernel filters the units ask systemd for (NoNewPrivileges and RestrictAddressFamilies, applied with
prctl/seccomp exactly as systemd applies them), since no systemd runs in the test environment.
"""

from __future__ import annotations

import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import threading
import uuid
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from shared.paths import PROJECT_ROOT

UNITS = PROJECT_ROOT / "deploy" / "systemd"
ZENOH = PROJECT_ROOT / "deploy" / "zenoh"


def parse_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """section → key → every value in file order (systemd keys may repeat; an empty value resets)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            out.setdefault(section, {})
            continue
        key, _, value = line.partition("=")
        out[section].setdefault(key.strip(), []).append(value.strip())
    return out


def one(unit: dict[str, dict[str, list[str]]], section: str, key: str) -> str:
    values = unit[section][key]
    assert len(values) == 1, f"{key} set {len(values)} times"
    return values[0]


ALL = ["coop-agent@.service", "coop-ego.service", "coop-router.service"]


@pytest.mark.parametrize("name", ALL)
def test_unit_has_the_required_service_settings(name: str) -> None:
    unit = parse_unit(UNITS / name)
    svc = unit["Service"]
    assert one(unit, "Service", "Type") == "notify"
    assert float(one(unit, "Service", "WatchdogSec")) >= 2
    assert one(unit, "Service", "Restart") == "on-failure"
    assert one(unit, "Service", "User") == "coop"
    assert one(unit, "Service", "NoNewPrivileges") == "yes"
    assert one(unit, "Service", "ProtectSystem") == "strict"
    assert one(unit, "Service", "ProtectHome") == "yes"
    assert one(unit, "Service", "PrivateTmp") == "yes"
    assert one(unit, "Service", "CapabilityBoundingSet") == ""
    assert one(unit, "Service", "RestrictAddressFamilies").split() == ["AF_UNIX", "AF_INET", "AF_INET6"]
    assert svc["ExecStart"][0].startswith("/opt/coop/venv/bin/")
    assert unit["Install"]["WantedBy"] == ["multi-user.target"]


def test_exec_lines_are_the_documented_commands() -> None:
    agent = one(parse_unit(UNITS / "coop-agent@.service"), "Service", "ExecStart")
    ego = one(parse_unit(UNITS / "coop-ego.service"), "Service", "ExecStart")
    router = one(parse_unit(UNITS / "coop-router.service"), "Service", "ExecStart")
    assert agent == "/opt/coop/venv/bin/coop-agent --camera %i --config /etc/coop/agent-%i.yaml"
    assert ego == "/opt/coop/venv/bin/coop-ego --config /etc/coop/ego.yaml"
    # The unit runs the secure configuration (mutual TLS and the ACL), not the plain-TCP router.json5.
    assert router == "/opt/coop/venv/bin/coop router --config /etc/coop/zenoh/router-acl.json5"
    assert (PROJECT_ROOT / "deploy" / "zenoh" / "router-acl.json5").is_file()


def test_ego_owns_state_and_recordings_and_the_agent_writes_nothing() -> None:
    ego = parse_unit(UNITS / "coop-ego.service")
    assert one(ego, "Service", "StateDirectory").split() == ["coop", "coop/recordings"]
    agent = parse_unit(UNITS / "coop-agent@.service")
    assert "StateDirectory" not in agent["Service"] and "ReadWritePaths" not in agent["Service"]
    # The camera is the only device class an agent may open.
    assert one(agent, "Service", "DevicePolicy") == "closed"
    assert agent["Service"]["DeviceAllow"] == ["char-video4linux rw", "char-usb_device rw"]


# --- the sandbox, for real ------------------------------------------------------------------------

# (AUDIT_ARCH, socket syscall number) per machine: the seccomp filter checks both, as systemd's does.
_SECCOMP_ARCH = {"x86_64": (0xC000003E, 41), "aarch64": (0xC00000B7, 198)}

# Runs argv[2:] with no_new_privs and a seccomp filter that fails socket(2) with EAFNOSUPPORT for every
# address family not in argv[1]: what systemd sets up for NoNewPrivileges= and RestrictAddressFamilies=.
_SANDBOX = r"""
import ctypes, os, struct, sys
arch, nr = int(sys.argv[1]), int(sys.argv[2])
families = [int(f) for f in sys.argv[3].split(",")]
def ins(code, jt, jf, k):
    return struct.pack("HBBI", code, jt, jf, k)
LD, JEQ, RET = 0x20, 0x15, 0x06
n = len(families)
allow = 6 + n                       # index of the final RET ALLOW
prog = [ins(LD, 0, 0, 4), ins(JEQ, 0, allow - 2, arch),      # other ABIs: not filtered here
        ins(LD, 0, 0, 0), ins(JEQ, 0, allow - 4, nr),        # other syscalls: allowed
        ins(LD, 0, 0, 16)]                                    # socket(family, ...)
prog += [ins(JEQ, allow - (5 + i) - 1, 0, f) for i, f in enumerate(families)]
prog += [ins(RET, 0, 0, 0x00050000 | 97), ins(RET, 0, 0, 0x7FFF0000)]  # ERRNO(EAFNOSUPPORT), ALLOW
buf = ctypes.create_string_buffer(b"".join(prog))
class Prog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_void_p)]
fprog = Prog(len(prog), ctypes.cast(buf, ctypes.c_void_p))
libc = ctypes.CDLL(None, use_errno=True)
if libc.prctl(38, 1, 0, 0, 0) != 0:                          # PR_SET_NO_NEW_PRIVS
    raise OSError(ctypes.get_errno(), "PR_SET_NO_NEW_PRIVS")
if libc.prctl(22, 2, ctypes.byref(fprog), 0, 0) != 0:       # PR_SET_SECCOMP, SECCOMP_MODE_FILTER
    raise OSError(ctypes.get_errno(), "PR_SET_SECCOMP")
os.execv(sys.argv[4], sys.argv[4:])
"""


def _sandboxed(argv: list[str], unit: str) -> list[str]:
    if platform.machine() not in _SECCOMP_ARCH:
        pytest.skip(f"seccomp filter written for {sorted(_SECCOMP_ARCH)} only")
    arch, nr = _SECCOMP_ARCH[platform.machine()]
    names = one(parse_unit(UNITS / unit), "Service", "RestrictAddressFamilies").split()
    families = ",".join(str(int(getattr(socket, n))) for n in names)
    return [sys.executable, "-c", _SANDBOX, str(arch), str(nr), families, *argv]


def test_sandbox_is_effective() -> None:
    # Control: the filter really refuses a family the units leave out, and keeps the ones they name.
    probe = (
        "import socket, sys\n"
        "socket.socket(socket.AF_INET, socket.SOCK_STREAM).close()\n"
        "socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM).close()\n"
        "try:\n"
        "    socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, 0)\n"
        "except OSError as e:\n"
        "    sys.exit(0 if e.errno == 97 else 3)\n"
        "sys.exit(4)\n"
    )
    done = subprocess.run(_sandboxed([sys.executable, "-c", probe], "coop-router.service"), timeout=30)
    assert done.returncode == 0


def test_coop_router_works_inside_the_units_sandbox(free_port: Callable[[], int], tmp_path: Path) -> None:
    """The unit's own config (router-acl.json5, certificates from make-certs.sh) under the unit's filters:
    an ego's subscriber hears an agent's declared publisher through it."""
    from shared.bus import zenoh_config
    from shared.config import BusConfig

    if shutil.which("openssl") is None:
        pytest.skip("openssl CLI not installed")
    pki = tmp_path / "pki"
    subprocess.run(["sh", str(PROJECT_ROOT / "deploy" / "tls" / "make-certs.sh"), "-d", str(pki),
                    "router-a=DNS:localhost,IP:127.0.0.1", "cam1", "ego1"], check=True, capture_output=True, timeout=60)
    config = tmp_path / "router-acl.json5"
    config.write_text((ZENOH / "router-acl.json5").read_text().replace("/etc/coop/tls/", f"{pki}/"))
    ep = f"tls/127.0.0.1:{free_port()}"
    name = f"coop-test-sandbox-{uuid.uuid4().hex}"
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind("\0" + name)
    notify.settimeout(30.0)
    cmd = _sandboxed([sys.executable, "-m", "shared.cli", "router", "--config", str(config), "--listen", ep],
                     "coop-router.service")
    proc = subprocess.Popen(cmd, cwd=PROJECT_ROOT, env=dict(os.environ, NOTIFY_SOCKET="@" + name))

    def client(node: str) -> zenoh.Config:
        return zenoh_config(BusConfig(mode="client", connect=[ep], zenoh_config=str(ZENOH / "client-mtls.json5"),
                                      tls_root_ca=str(pki / "ca.crt"), tls_certificate=str(pki / f"{node}.crt"),
                                      tls_private_key=str(pki / f"{node}.key")))
    try:
        assert notify.recv(4096).startswith(b"READY=1")  # sd_notify over AF_UNIX passed the filter
        got = threading.Event()
        with zenoh.open(client("cam1")) as a, zenoh.open(client("ego1")) as b:
            b.declare_subscriber("coop/lab/**", lambda s: got.set())
            pub = a.declare_publisher("coop/lab/cam1/tracks")
            for _ in range(50):
                pub.put(b"inside the sandbox")
                if got.wait(0.1):
                    break
            assert got.is_set()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        notify.close()
