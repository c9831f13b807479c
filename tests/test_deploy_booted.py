"""The units under a real systemd: a throw-away container boots, deploy/install.sh installs coop in it as on
a node, and systemd itself starts, watches, restarts and stops the daemons.

`systemd-nspawn --volatile=yes -D /` boots this machine's own /usr with a tmpfs for /, /etc and /var, on the
host's network (so the host reaches the booted ego on loopback); the host's files are left alone. Inside,
`install.sh` runs as root without --destdir, exactly as `sudo deploy/install.sh` on a node: it creates the
`coop` user, the venv in /opt/coop, the configs (root:coop 0640) in /etc/coop, the units, and reloads
systemd. (A --destdir stage bound in cannot run under the units: its venv's scripts name the staging path,
which PrivateTmp= hides when it is under /tmp, and its configs are root-owned 0640, unreadable to User=coop.)

The venv's interpreter is this test's own (the dependencies come with --system-site-packages --offline, as
in test_deploy_install.py). When it lives outside /usr (pyenv: /root/.pyenv/...), ProtectHome= would hide
it from the services, so it is bound read-only at /opt/python, as a node would have a Python installed
there, and its lib/ is registered with ldconfig (the interpreter's RUNPATH names the hidden home).

The only site-specific change is the Zenoh port: the shipped configs use 7447, the test a free port. The
units are the shipped ones, unchanged, with no drop-in.

Runs as root with systemd-nspawn (Debian package systemd-container); skipped otherwise, and fails instead
under COOP_REQUIRE_DATA=1 (set by .ci/run: CI must run it).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from shared import keys
from shared.bus import free_loopback_port, zenoh_config
from shared.config import BusConfig
from shared.paths import PROJECT_ROOT
from shared.recording import read_records
from shared.wire import ForecastBatch, decode

pytestmark = pytest.mark.slow

SRC = "/mnt/coop-src"  # the checkout, read-only, inside the container
PYTHON_HOME = "/opt/python"  # where the interpreter is bound when it lives outside /usr
UNITS = ["coop-ego.service", "coop-agent@cam1.service", "coop-agent@cam2.service"]
PATH = "PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"


def _cannot_boot() -> str | None:
    if os.geteuid() != 0:
        return "systemd-nspawn needs root"
    if shutil.which("systemd-nspawn") is None:
        return "systemd-nspawn not installed (Debian package systemd-container)"
    if shutil.which("nsenter") is None or shutil.which("setpriv") is None:
        return "nsenter or setpriv missing (util-linux)"
    if not Path("/usr/lib/systemd/systemd").exists():
        return "no systemd in /usr/lib/systemd to boot"
    return None


@dataclass
class Container:
    """A booted systemd-nspawn container; `run` executes a command inside it (all its namespaces)."""

    machine: str
    proc: subprocess.Popen[bytes]
    leader: int = 0  # the container's PID 1 (systemd), as the host numbers it
    pid_ns: str = ""
    log: Path = field(default_factory=Path)

    def run(self, *argv: str, check: bool = True, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
        cmd = ["nsenter", "-t", str(self.leader), "-a", "env", "-i", PATH, "LANG=C.UTF-8", "SYSTEMD_COLORS=0",
               *argv]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        if check and done.returncode != 0:
            raise AssertionError(f"{' '.join(argv)} exited {done.returncode}:\n{done.stdout}{done.stderr}")
        return done

    def show(self, unit: str, *props: str) -> dict[str, str]:
        out = self.run("systemctl", "show", unit, "-p", ",".join(props)).stdout
        return dict(line.split("=", 1) for line in out.splitlines() if "=" in line)

    def path(self, inside: str) -> Path:
        """A path of the container's file system, from the host."""
        return Path(f"/proc/{self.leader}/root") / inside.lstrip("/")

    def journal(self, *args: str) -> list[dict[str, str]]:
        out = self.run("journalctl", "--no-pager", "-o", "json", *args).stdout
        return [json.loads(line) for line in out.splitlines() if line.strip()]

    def processes(self) -> list[int]:
        """Host pids of every process still in the container's PID namespace."""
        left = []
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                try:
                    if os.readlink(d / "ns/pid") == self.pid_ns:
                        left.append(int(d.name))
                except OSError:
                    pass  # gone meanwhile
        return left


def _boot(machine: str, binds: list[str], log: Path) -> Container:
    # setpriv: should pytest die without tearing down, nspawn gets SIGTERM (a clean power-off)
    cmd = ["setpriv", "--pdeathsig", "TERM",
           "systemd-nspawn", "--quiet", "--volatile=yes", "--directory=/", "--boot", f"--machine={machine}",
           # no systemd-machined on a host whose PID 1 is not systemd: run in our own cgroup, unregistered
           "--register=no", "--keep-unit", "--console=passive",
           # nspawn's own seccomp filter refuses mlock() unless the container holds CAP_IPC_LOCK; a node's
           # services may mlock within LimitMEMLOCK (8 MiB), and Zenoh locks its shared-memory segment
           "--system-call-filter=@memlock",
           *binds,
           # the init's own arguments: no first-boot questions on the console, no graphical target
           "systemd.firstboot=off", "systemd.unit=multi-user.target"]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log.open("wb"), stderr=subprocess.STDOUT)
    box = Container(machine, proc, log=log)
    try:
        deadline = time.monotonic() + 30
        while not box.leader:
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            for child in Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split():
                try:  # nspawn's short-lived helpers can exit between the listing and the read
                    comm = Path(f"/proc/{child}/comm").read_text().strip()
                except OSError:
                    continue
                if comm == "systemd":
                    box.leader = int(child)
            time.sleep(0.05)
        box.pid_ns = os.readlink(f"/proc/{box.leader}/ns/pid")
        while True:  # until systemd answers and the boot is done
            state = box.run("systemctl", "is-system-running", "--wait", check=False).stdout.strip()
            if state in ("running", "degraded"):
                return box
            assert proc.poll() is None and time.monotonic() < deadline, f"{state}\n{log.read_text()}"
            time.sleep(0.1)
    except BaseException:
        _power_off(box)
        raise


def _power_off(box: Container) -> None:
    """SIGTERM to systemd-nspawn powers the container off; SIGKILL it (its PID 1 with it) if that hangs."""
    if box.proc.poll() is None:
        box.proc.send_signal(signal.SIGTERM)
        try:
            box.proc.wait(30)
        except subprocess.TimeoutExpired:
            box.proc.kill()
            box.proc.wait(10)
    deadline = time.monotonic() + 10
    while box.pid_ns and box.processes() and time.monotonic() < deadline:
        time.sleep(0.1)


@dataclass
class Started:
    """What the module's fixture saw while systemd started the units."""

    box: Container
    port: int
    seconds_to_active: dict[str, float]
    states: dict[str, list[tuple[str, str, str]]]  # unit -> distinct (ActiveState, SubState, MainPID != 0)


@pytest.fixture(scope="module")
def node(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Container]:
    why = _cannot_boot()
    if why is not None:
        if os.environ.get("COOP_REQUIRE_DATA") == "1":
            pytest.fail(why + " (COOP_REQUIRE_DATA=1: CI must boot the units)")
        pytest.skip(why)
    base = Path(sys.base_prefix)
    binds = [f"--bind-ro={PROJECT_ROOT}:{SRC}"]
    python = Path(sys._base_executable)  # type: ignore[attr-defined]
    if not base.is_relative_to("/usr"):
        binds.append(f"--bind-ro={base}:{PYTHON_HOME}")
        python = Path(PYTHON_HOME) / python.relative_to(base)
    t0 = time.monotonic()
    box = _boot(f"coop-boot-{uuid.uuid4().hex[:12]}", binds, tmp_path_factory.mktemp("boot") / "nspawn.log")
    try:
        print(f"\nbooted {box.machine} in {time.monotonic() - t0:.1f} s")
        if not base.is_relative_to("/usr"):
            box.path("/etc/ld.so.conf").write_text(f"{PYTHON_HOME}/lib\n")
            box.run("ldconfig")
        t1 = time.monotonic()
        box.run("sh", f"{SRC}/deploy/install.sh", "--python", str(python), "--system-site-packages", "--offline",
                timeout=300)
        print(f"install.sh in {time.monotonic() - t1:.1f} s")
        yield box
    finally:
        _power_off(box)
        left = box.processes()
        for pid in left:  # never leave anything running, even when the assertion below fails
            os.kill(pid, signal.SIGKILL)
        assert box.proc.returncode is not None and not left, f"left running: {left}"


@pytest.fixture(scope="module")
def started(node: Container) -> Started:
    """The shipped demo site on a free port: coop-ego and both agents, started by systemd."""
    port = free_loopback_port()
    for name in ("ego.yaml", "agent-cam1.yaml", "agent-cam2.yaml"):
        conf = node.path(f"/etc/coop/{name}")
        text = conf.read_text()
        assert "127.0.0.1:7447" in text
        conf.write_text(text.replace("127.0.0.1:7447", f"127.0.0.1:{port}"))
    t0 = time.monotonic()
    node.run("systemctl", "start", "--no-block", *UNITS)
    states: dict[str, list[tuple[str, str, str]]] = {u: [] for u in UNITS}
    active: dict[str, float] = {}
    while len(active) < len(UNITS):
        for unit in UNITS:
            s = node.show(unit, "ActiveState", "SubState", "MainPID")
            seen = (s["ActiveState"], s["SubState"], "pid" if s["MainPID"] != "0" else "no pid")
            if not states[unit] or states[unit][-1] != seen:
                states[unit].append(seen)
            if s["ActiveState"] == "active":
                active.setdefault(unit, time.monotonic() - t0)
            assert s["ActiveState"] in ("activating", "active"), (unit, s, _unit_log(node, unit))
        assert time.monotonic() - t0 < 90, (states, active)  # TimeoutStartSec=90
        time.sleep(0.05)
    print("active after " + ", ".join(f"{u} {t:.1f} s" for u, t in active.items()))
    return Started(node, port, active, states)


def _unit_log(box: Container, unit: str) -> str:
    return box.run("journalctl", "--no-pager", "-u", unit, check=False).stdout[-3000:]


def _logged_at(line: str) -> float:
    """Wall time of a daemon's own log line ('2026-12-16 10:37:09,589 coop-ego INFO ...'), local time as the
    container's (nspawn gives it the host's time zone)."""
    return datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()


@pytest.mark.parametrize(("unit", "up_line"), [("coop-ego.service", "ego ego1 up on camera cam2"),
                                               ("coop-agent@cam1.service", "agent cam1 up: site demo")])
def test_units_are_active_only_after_ready(started: Started, unit: str, up_line: str) -> None:
    box = started.box
    # Seen while starting: the process ran for a while with the unit still 'activating', then 'active'.
    assert ("activating", "start", "pid") in started.states[unit], started.states[unit]
    assert started.states[unit][-1] == ("active", "running", "pid"), started.states[unit]
    s = box.show(unit, "ExecMainStartTimestampMonotonic", "ActiveEnterTimestampMonotonic", "StatusText", "Type",
                 "NRestarts", "MainPID")
    assert s["Type"] == "notify" and s["NRestarts"] == "0"
    # STATUS= came in READY's own datagram: systemd read READY from this daemon.
    ready_status = {"coop-ego.service": "ego ego1: subscribed to coop/demo/**",
                    "coop-agent@cam1.service": "agent cam1: publishing on coop/demo/cam1/tracks"}
    assert s["StatusText"] == ready_status[unit]
    # The daemon logs `up_line` just before it sends READY: systemd turned the unit active after that, not
    # when it started the process (as it would for Type=simple). The line's own time stamp (wall clock, ms)
    # is put on the monotonic clock of systemd's time stamps (one kernel: the same clocks inside and out).
    (up,) = [e for e in box.journal("-u", unit, "_PID=" + s["MainPID"]) if up_line in e["MESSAGE"]]
    logged_wall = _logged_at(up["MESSAGE"])
    assert abs(logged_wall - int(up["__REALTIME_TIMESTAMP"]) / 1e6) < 5, "time zones differ?"  # journald's own
    logged = logged_wall - (time.time() - time.monotonic())
    exec_start = int(s["ExecMainStartTimestampMonotonic"]) / 1e6
    active = int(s["ActiveEnterTimestampMonotonic"]) / 1e6
    assert exec_start - 0.002 <= logged <= active + 0.002, (exec_start, logged, active)
    print(f"\n{unit}: process started -> active (READY) {active - exec_start:.2f} s; '{up_line}' logged "
          f"{active - logged:.3f} s before active")


def test_logs_are_in_the_journal(started: Started) -> None:
    box = started.box
    coop = box.run("id", "-u", "coop").stdout.strip()
    for unit, ident, line in [("coop-ego.service", "coop-ego", "ego ego1 up on camera cam2"),
                              ("coop-agent@cam1.service", "coop-agent-cam1", "agent cam1 up: site demo")]:
        pid = box.show(unit, "MainPID")["MainPID"]
        entries = [e for e in box.journal("-u", unit) if e.get("_PID") == pid]
        assert any(line in e["MESSAGE"] for e in entries), unit
        # the daemon's own output, as the unit's SyslogIdentifier, from the service user
        assert {(e["SYSLOG_IDENTIFIER"], e["_SYSTEMD_UNIT"], e["_UID"]) for e in entries} == {(ident, unit, coop)}
        assert line in box.run("journalctl", "--no-pager", "-t", ident).stdout


def _forecasts_on_the_host(port: int, timeout: float) -> tuple[float, list[ForecastBatch]]:
    """Subscribe from the host to the booted ego's forecasts until one holds a forecast; (seconds it took,
    every batch received)."""
    got: list[ForecastBatch] = []
    some = threading.Event()

    def on_forecast(sample: zenoh.Sample) -> None:
        batch = decode(sample.payload.to_bytes(), ForecastBatch)
        got.append(batch)
        if batch.forecasts:
            some.set()

    t0 = time.monotonic()
    conf = zenoh_config(BusConfig(mode="peer", connect=[f"tcp/127.0.0.1:{port}"]))
    with zenoh.open(conf) as session:
        session.declare_subscriber(keys.forecasts("demo", "ego1"), on_forecast)
        assert some.wait(timeout), f"no forecast in {timeout} s: {len(got)} empty batches"
    return time.monotonic() - t0, got


def test_a_forecast_reaches_a_subscriber_on_the_host(started: Started) -> None:
    took, got = _forecasts_on_the_host(started.port, timeout=30)
    assert {b.header.sender for b in got} == {"ego1"}
    assert {s for b in got for f in b.forecasts for s in f.sources} <= {"cam1", "cam2"}
    print(f"\nfirst forecast on the host {took:.2f} s after subscribing; {len(got[-1].forecasts)} pedestrians")


# Run by root inside a daemon's own mount namespace (nsenter -m): root passes every permission check, so
# what fails here is the sandbox's read-only mounts. Prints {dir: errno name or "written"}; leaves its file
# in /tmp and /var/tmp (to show they are the daemon's own).
_WRITE_PROBE = r"""
import errno, json, os, sys
out = {}
for d in sys.argv[1:]:
    p = os.path.join(d, ".coop-write-probe")
    try:
        os.close(os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except OSError as e:
        out[d] = errno.errorcode[e.errno]
    else:
        out[d] = "written"
        if d not in ("/tmp", "/var/tmp"):
            os.unlink(p)
print(json.dumps(out))
"""
_PROBED = ["/", "/etc", "/etc/coop", "/opt/coop/venv/bin", "/var", "/var/lib", "/var/lib/coop",
           "/var/lib/coop/recordings", "/var/log", "/run", "/run/lock", "/root", "/dev/mqueue", "/dev/shm",
           "/tmp", "/var/tmp"]
_PRIVATE = ["/tmp", "/var/tmp"]  # PrivateTmp=: writable, but the daemon's own


def _probe_writes(box: Container, python: str, pid: str | None) -> dict[str, str]:
    enter = [] if pid is None else ["nsenter", "-t", pid, "-m", "--"]
    seen: dict[str, str] = json.loads(box.run(*enter, python, "-c", _WRITE_PROBE, *_PROBED).stdout)
    return seen


@pytest.mark.parametrize(("unit", "writable"), [
    ("coop-ego.service", {"/var/lib/coop", "/var/lib/coop/recordings"}),
    ("coop-agent@cam1.service", set()),
])
def test_a_daemon_can_write_only_its_state_directories(started: Started, unit: str, writable: set[str]) -> None:
    box = started.box
    python = os.readlink(box.path("/opt/coop/venv/bin/python"))
    # Control: outside the sandbox, in the container itself, root writes every one of these directories.
    assert set(_probe_writes(box, python, None).values()) == {"written"}
    box.run("rm", "-f", *(f"{d}/.coop-write-probe" for d in _PRIVATE))
    pid = box.show(unit, "MainPID")["MainPID"]
    seen = _probe_writes(box, python, pid)
    for d in _PRIVATE:
        assert seen.pop(d) == "written" and not box.path(f"{d}/.coop-write-probe").exists(), d
    # /dev/shm stays writable (tmpfs, memory only): Zenoh maps its shared-memory segments there.
    assert seen.pop("/dev/shm") == "written"
    assert {d for d, r in seen.items() if r == "written"} == writable
    assert {r for d, r in seen.items() if d not in writable} == {"EROFS"}, seen
    # And the process itself: the service user, no capabilities, no new privileges, a seccomp filter.
    status = dict(line.split(":\t", 1) for line in box.path(f"/proc/{pid}/status").read_text().splitlines()
                  if ":\t" in line)
    coop = box.run("id", "-u", "coop").stdout.strip()
    assert status["Uid"].split() == [coop] * 4
    assert int(status["CapEff"], 16) == 0 and int(status["CapBnd"], 16) == 0
    assert status["NoNewPrivs"] == "1" and status["Seccomp"] == "2"


def _wait_restarted(box: Container, unit: str, restarts: int, old_pid: str, timeout: float) -> set[str]:
    """Poll until `unit` was restarted (NRestarts > restarts) and is active on a new pid; the Result
    values seen on the way."""
    results: set[str] = set()
    deadline = time.monotonic() + timeout
    while True:
        s = box.show(unit, "NRestarts", "ActiveState", "MainPID", "Result")
        results.add(s["Result"])
        if int(s["NRestarts"]) > restarts and s["ActiveState"] == "active" and s["MainPID"] not in ("0", old_pid):
            return results
        assert time.monotonic() < deadline, (s, _unit_log(box, unit))
        time.sleep(0.1)


def _systemd_says(box: Container, unit: str, since_usec: int) -> list[tuple[float, str]]:
    """(monotonic s, message) of systemd's own journal lines about `unit` since CLOCK_MONOTONIC `since_usec`."""
    return [(int(e["__MONOTONIC_TIMESTAMP"]) / 1e6, e["MESSAGE"]) for e in box.journal("-u", unit, "_PID=1")
            if int(e["__MONOTONIC_TIMESTAMP"]) >= since_usec]


def test_a_killed_agent_is_restarted(started: Started) -> None:
    box, unit = started.box, "coop-agent@cam1.service"
    s = box.show(unit, "NRestarts", "MainPID")
    t0 = time.monotonic()
    box.run("systemctl", "kill", "--kill-whom=main", "--signal=SIGKILL", unit)
    results = _wait_restarted(box, unit, int(s["NRestarts"]), s["MainPID"], timeout=60)
    back = time.monotonic() - t0
    said = [m for _, m in _systemd_says(box, unit, int(t0 * 1e6))]
    assert f"{unit}: Main process exited, code=killed, status=9/KILL" in said
    assert f"{unit}: Failed with result 'signal'." in said and "signal" in results
    assert int(box.show(unit, "NRestarts")["NRestarts"]) == int(s["NRestarts"]) + 1
    print(f"\nSIGKILL -> {unit} active again (RestartSec=2, then READY) in {back:.1f} s")


def test_a_frozen_ego_is_restarted_by_the_watchdog(started: Started) -> None:
    box, unit = started.box, "coop-ego.service"
    s = box.show(unit, "NRestarts", "MainPID", "WatchdogUSec")
    assert s["WatchdogUSec"] == "10s"
    t0 = time.monotonic()
    box.run("systemctl", "kill", "--kill-whom=main", "--signal=SIGSTOP", unit)
    results = _wait_restarted(box, unit, int(s["NRestarts"]), s["MainPID"], timeout=60)
    back = time.monotonic() - t0
    said = _systemd_says(box, unit, int(t0 * 1e6))
    (timeout_at,) = [t for t, m in said if m.startswith(f"{unit}: Watchdog timeout")]
    assert f"{unit}: Failed with result 'watchdog'." in [m for _, m in said] and "watchdog" in results
    assert int(box.show(unit, "NRestarts")["NRestarts"]) == int(s["NRestarts"]) + 1
    # The daemon pings at least every half WatchdogSec (5 s; in fact every 2.5 s), so the timeout comes 5-10 s
    # after the SIGSTOP (12: slack for a loaded machine's journal).
    assert 5.0 <= timeout_at - t0 <= 12.0, timeout_at - t0
    # and the new ego is linked to the agents again: its forecasts reach the host
    traffic, _ = _forecasts_on_the_host(started.port, timeout=30)
    print(f"\nSIGSTOP -> watchdog timeout after {timeout_at - t0:.1f} s -> {unit} active again after {back:.1f} s; "
          f"forecasts on the host {traffic:.1f} s later")


def test_the_router_unit_serves_and_reports_its_clients(started: Started, tmp_path: Path) -> None:
    box, unit = started.box, "coop-router.service"
    # The unit runs router-acl.json5 (mutual TLS): the site's certificates made apart, as deploy/README.md
    # says, and the router's copied in.
    made = tmp_path / "pki"
    subprocess.run(["sh", str(PROJECT_ROOT / "deploy" / "tls" / "make-certs.sh"), "-d", str(made),
                    "router-a=DNS:localhost,IP:127.0.0.1", "ego1"], check=True, capture_output=True, timeout=60)
    tls = "/etc/coop/tls"
    for name in ("ca.crt", "router-a.crt", "router-a.key"):
        shutil.copy(made / name, box.path(f"{tls}/{name}"))
    box.run("sh", "-c", f"chown root:coop {tls}/* && chmod 0640 {tls}/*")
    port = free_loopback_port()  # the shipped router-acl.json5 listens on tls/[::]:7447
    conf = box.path("/etc/coop/zenoh/router-acl.json5")
    conf.write_text(conf.read_text().replace('"tls/[::]:7447"', f'"tls/127.0.0.1:{port}"'))
    box.run("systemctl", "start", unit)  # returns once systemd has READY (Type=notify)
    s = box.show(unit, "ActiveState", "StatusText")
    assert s["ActiveState"] == "active" and s["StatusText"].endswith(": 0 routers, 0 peers, 0 clients"), s
    client = zenoh_config(BusConfig(mode="client", connect=[f"tls/127.0.0.1:{port}"],
                                    zenoh_config=str(PROJECT_ROOT / "deploy" / "zenoh" / "client-mtls.json5"),
                                    tls_root_ca=str(made / "ca.crt"), tls_certificate=str(made / "ego1.crt"),
                                    tls_private_key=str(made / "ego1.key")))
    with zenoh.open(client):
        deadline = time.monotonic() + 15
        while not box.show(unit, "StatusText")["StatusText"].endswith(", 1 clients"):  # STATUS= every second
            assert time.monotonic() < deadline, box.show(unit, "StatusText")
            time.sleep(0.2)
    box.run("systemctl", "stop", unit)
    assert box.show(unit, "ActiveState", "Result") == {"ActiveState": "inactive", "Result": "success"}


def test_stop_closes_the_recording(started: Started) -> None:
    box, unit = started.box, "coop-ego.service"
    invocation = box.show(unit, "InvocationID")["InvocationID"]
    t0 = time.monotonic()
    box.run("systemctl", "stop", unit)
    stop_s = time.monotonic() - t0
    assert box.show(unit, "ActiveState", "Result") == {"ActiveState": "inactive", "Result": "success"}
    # this run's lines: the daemon's (_SYSTEMD_INVOCATION_ID) and systemd's about it (INVOCATION_ID)
    lines = [e["MESSAGE"] for e in box.journal("-u", unit)
             if invocation in (e.get("_SYSTEMD_INVOCATION_ID"), e.get("INVOCATION_ID"))]
    # The daemon finished by itself within TimeoutStopSec: its last line is there, and systemd killed nothing.
    assert any(" ego stopped: " in line for line in lines)
    assert f"{unit}: Deactivated successfully." in lines
    assert not [line for line in lines if "timed out" in line or "Killing" in line]
    (recorded,) = [line for line in lines if " recorded " in line]
    count, where = recorded.split(" recorded ")[1].split(" messages to ")
    assert where.startswith("/var/lib/coop/recordings/demo-ego1-")
    path = box.path(where)
    # Readable as it is, with its summary and footer: the MCAP reader finds the file's own statistics, and
    # a plain read (no recovery) yields every message the daemon says it recorded.
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    records = list(read_records(path))
    assert len(records) == summary.statistics.message_count == int(count) > 0
    assert path.read_bytes().endswith(b"\x89MCAP0\r\n")
    topics = {r.topic for r in records}
    assert {"coop/demo/cam1/tracks", "coop/demo/ego/ego1/forecasts"} <= topics
    print(f"\nsystemctl stop {unit}: {stop_s:.2f} s; {where}: {count} messages, summary and footer present")
