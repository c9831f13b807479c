"""deploy/install.sh and uninstall.sh, run for real into a staging root; systemd-analyze on the result.

install.sh builds the package from this checkout into a real venv under the staging root (offline:
the venv sees this interpreter's packages, so nothing is downloaded), copies configs and units, and
the installed programs are then run from there. The tests of this module share one staged install;
the last one re-installs and uninstalls it.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import stat
import subprocess
import sys
import uuid
from collections.abc import Callable
from pathlib import Path

import pytest

from agent.config import load_agent_config
from ego.config import load_ego_config
from shared.paths import PROJECT_ROOT

DEPLOY = PROJECT_ROOT / "deploy"
UNIT_NAMES = ["coop-agent@.service", "coop-ego.service", "coop-router.service"]


def _install(root: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    cmd = ["sh", str(DEPLOY / "install.sh"), "--destdir", str(root), "--python", sys.executable,
           "--system-site-packages", "--offline", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def staged(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("stage")
    before = _build_leftovers()
    done = _install(root)
    assert done.returncode == 0, done.stdout + done.stderr
    # The checkout stays clean: the build ran in a temp copy (no build/, no egg-info, no root-owned files).
    assert _build_leftovers() == before
    return root


def _build_leftovers() -> set[Path]:
    return {*PROJECT_ROOT.glob("*.egg-info"), *PROJECT_ROOT.glob("build")}


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_layout_and_permissions(staged: Path) -> None:
    venv_bin = staged / "opt/coop/venv/bin"
    for prog in ["coop", "coop-agent", "coop-ego"]:
        assert os.access(venv_bin / prog, os.X_OK), prog
    etc = staged / "etc/coop"
    assert _mode(etc) == 0o750 and _mode(etc / "tls") == 0o750 and _mode(etc / "zenoh") == 0o750
    shipped_yaml = sorted(p.name for p in (DEPLOY / "config").glob("*.yaml")) + ["demo_scenario.yaml"]
    assert sorted(p.name for p in etc.glob("*.yaml")) == sorted(shipped_yaml)
    assert sorted(p.name for p in (etc / "zenoh").iterdir()) == sorted(p.name for p in (DEPLOY / "zenoh").iterdir())
    for f in [*etc.glob("*.yaml"), *(etc / "zenoh").iterdir()]:
        assert _mode(f) == 0o640, f  # group coop reads; others nothing (keys and ACLs live here)
    for name in UNIT_NAMES:
        unit = staged / "etc/systemd/system" / name
        assert unit.read_text() == (DEPLOY / "systemd" / name).read_text() and _mode(unit) == 0o644
    assert os.access(staged / "opt/coop/share/coop/make-certs.sh", os.X_OK)
    assert (staged / "opt/coop/share/doc/coop/README.md").read_text() == (DEPLOY / "README.md").read_text()


def test_installed_package_runs_from_the_venv(staged: Path) -> None:
    py = staged / "opt/coop/venv/bin/python"
    where = subprocess.run([str(py), "-c", "import shared.cli.router as m; print(m.__file__)"],
                           cwd=staged, capture_output=True, text=True, timeout=60)
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()).is_relative_to(staged / "opt/coop/venv")


def test_installed_agent_runs_on_the_builtin_defaults(staged: Path, tmp_path: Path,
                                                     free_port: Callable[[], int]) -> None:
    """Issue 15 item 25: the wheel lacked configs/demo_scenario.yaml, which the built-in defaults name, so
    `coop-agent --camera cam1` failed from an install. Run from an empty folder, nothing of the checkout
    in reach; it dials a loopback port nobody listens on."""
    venv = staged / "opt/coop/venv"
    done = subprocess.run([str(venv / "bin/coop-agent"), "--camera", "cam1", "--duration", "3",
                           "--connect", f"tcp/127.0.0.1:{free_port()}"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "agent cam1 up" in done.stderr and "batches published" in done.stderr, done.stderr
    shipped = subprocess.run([str(venv / "bin/python"), "-c", "from shared.config import DEMO_SCENARIO as s; print(s)"],
                             cwd=tmp_path, capture_output=True, text=True, timeout=60)
    scenario = Path(shipped.stdout.strip())
    assert scenario.is_relative_to(venv) and scenario.read_text() == (PROJECT_ROOT / "configs/demo_scenario.yaml").read_text()


def test_installed_router_serves_as_the_unit_would_start_it(staged: Path, free_port: Callable[[], int]) -> None:
    # The unit's ExecStart, with the staging root in front of its paths and a loopback listener.
    name = f"coop-test-install-{uuid.uuid4().hex}"
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind("\0" + name)
    notify.settimeout(30.0)
    cmd = [str(staged / "opt/coop/venv/bin/coop"), "router", "--config", str(staged / "etc/coop/zenoh/router.json5"),
           "--listen", f"tcp/127.0.0.1:{free_port()}"]
    proc = subprocess.Popen(cmd, cwd=staged, env=dict(os.environ, NOTIFY_SOCKET="@" + name, WATCHDOG_USEC="10000000"))
    try:
        assert notify.recv(4096).startswith(b"READY=1\nSTATUS=router ")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        notify.close()


def test_installed_configs_agree_with_the_units(staged: Path) -> None:
    etc = staged / "etc/coop"
    ego = load_ego_config(etc / "ego.yaml")
    # coop-ego.service: StateDirectory=coop coop/recordings; nothing else is writable under ProtectSystem=strict.
    assert ego.state_dir == "/var/lib/coop"
    assert ego.recording.dir == "/var/lib/coop/recordings"
    for camera in ego.agents:
        # coop-agent@<camera> reads /etc/coop/agent-<camera>.yaml
        agent = load_agent_config(etc / f"agent-{camera}.yaml")
        assert agent.camera == camera and agent.site == ego.site
        assert agent.bus.zenoh_config is not None and agent.bus.zenoh_config.startswith("/etc/coop/zenoh/")
        assert (staged / agent.bus.zenoh_config.lstrip("/")).is_file()
        assert Path(agent.source.scenario) == etc / "demo_scenario.yaml"
    assert ego.bus.zenoh_config is not None and (staged / ego.bus.zenoh_config.lstrip("/")).is_file()


def _verify_root(staged: Path) -> Path:
    """systemd-analyze --root needs the system's own units (sysinit.target, ...) inside the root."""
    system = Path("/usr/lib/systemd/system")
    if not system.is_dir():
        pytest.skip("no /usr/lib/systemd/system to verify against")
    if not (staged / "usr/lib/systemd/system").exists():
        shutil.copytree(system, staged / "usr/lib/systemd/system", symlinks=True)
    return staged


needs_analyze = pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")


@needs_analyze
@pytest.mark.parametrize("unit", ["coop-ego.service", "coop-router.service", "coop-agent@cam1.service",
                                  "coop-agent@cam2.service"])
def test_systemd_analyze_verify_passes(staged: Path, unit: str) -> None:
    root = _verify_root(staged)
    done = subprocess.run(["systemd-analyze", "verify", f"--root={root}", unit],
                          capture_output=True, text=True, timeout=60)
    # Unknown keys and bad values are only warnings (exit 0): a clean unit prints nothing at all.
    assert done.returncode == 0 and done.stderr == "" and done.stdout == "", done.stdout + done.stderr


@needs_analyze
def test_systemd_analyze_verify_catches_a_broken_unit(staged: Path) -> None:
    # Control for the test above: the same check flags a misspelt key and a missing program.
    root = _verify_root(staged)
    units = root / "etc/systemd/system"
    text = (units / "coop-ego.service").read_text()
    (units / "coop-broken.service").write_text(
        text.replace("NoNewPrivileges=yes", "NoNewPrivilege=yes").replace("/bin/coop-ego", "/bin/coop-nothing"))
    try:
        done = subprocess.run(["systemd-analyze", "verify", f"--root={root}", "coop-broken.service"],
                              capture_output=True, text=True, timeout=60)
    finally:
        (units / "coop-broken.service").unlink()
    assert "NoNewPrivilege" in done.stderr and "coop-nothing" in done.stderr


def _exposure(root: Path, unit: str) -> float:
    done = subprocess.run(["systemd-analyze", "security", "--offline=true", f"--root={root}", unit],
                          capture_output=True, text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d)", done.stdout + done.stderr)
    assert m, done.stdout + done.stderr
    return float(m.group(1))


@needs_analyze
def test_units_are_hardened(staged: Path) -> None:
    root = _verify_root(staged)
    units = root / "etc/systemd/system"
    # Side by side: the same program started by a unit with no hardening at all.
    (units / "coop-bare.service").write_text(
        "[Service]\nType=notify\nExecStart=/opt/coop/venv/bin/coop-ego --config /etc/coop/ego.yaml\n")
    try:
        bare = _exposure(root, "coop-bare.service")
        scores = {u: _exposure(root, u) for u in ["coop-agent@cam1.service", "coop-ego.service", "coop-router.service"]}
    finally:
        (units / "coop-bare.service").unlink()
    print("\nsystemd-analyze security exposure (0 best, 10 worst): "
          + ", ".join(f"{u} {s:.1f}" for u, s in scores.items()) + f"; unhardened unit {bare:.1f}")
    for u, s in scores.items():
        assert s <= 2.0, f"{u}: exposure {s}"
    assert bare > 9.0


def test_reinstall_keeps_local_config_and_uninstall_keeps_data_unless_purged(staged: Path) -> None:
    etc = staged / "etc/coop"
    units = staged / "etc/systemd/system"
    ego_yaml = etc / "ego.yaml"
    mine = ego_yaml.read_text().replace("n_samples: 50", "n_samples: 80")
    ego_yaml.write_text(mine)
    (units / "coop-ego.service").write_text("[Service]\nExecStart=/bin/false\n")  # edited in place: replaced
    again = _install(staged)
    assert again.returncode == 0, again.stdout + again.stderr
    assert ego_yaml.read_text() == mine
    assert (etc / "ego.yaml.dist").read_text() == (DEPLOY / "config" / "ego.yaml").read_text()
    assert not (etc / "agent-cam1.yaml.dist").exists()  # unchanged files get no .dist
    assert (units / "coop-ego.service").read_text() == (DEPLOY / "systemd" / "coop-ego.service").read_text()

    # Enabled instances (what `systemctl enable coop-agent@cam1` leaves) and a drop-in go with the units.
    wants = units / "multi-user.target.wants"
    wants.mkdir(exist_ok=True)
    (wants / "coop-agent@cam1.service").symlink_to("../coop-agent@.service")
    (units / "coop-ego.service.d").mkdir()
    (units / "coop-ego.service.d" / "override.conf").write_text("[Service]\nWatchdogSec=20\n")
    (staged / "var/lib/coop/recordings").mkdir(parents=True)
    (staged / "var/lib/coop/recordings/site-ego-x.mcap").write_bytes(b"\x89MCAP0\r\n")

    done = subprocess.run(["sh", str(DEPLOY / "uninstall.sh"), "--destdir", str(staged)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    assert not (staged / "opt/coop").exists()
    assert not any((units / n).exists() for n in UNIT_NAMES)
    assert not (wants / "coop-agent@cam1.service").is_symlink() and not (units / "coop-ego.service.d").exists()
    assert ego_yaml.read_text() == mine and (staged / "var/lib/coop/recordings/site-ego-x.mcap").exists()

    purged = subprocess.run(["sh", str(DEPLOY / "uninstall.sh"), "--destdir", str(staged), "--purge"],
                            capture_output=True, text=True, timeout=60)
    assert purged.returncode == 0, purged.stdout + purged.stderr
    assert not (staged / "etc/coop").exists() and not (staged / "var/lib/coop").exists()


def test_scripts_pass_shellcheck() -> None:
    if shutil.which("shellcheck") is None:
        if os.environ.get("COOP_REQUIRE_DATA") == "1":
            pytest.fail("shellcheck not installed (COOP_REQUIRE_DATA=1: .ci/run installs it)")
        pytest.skip("shellcheck not installed (Debian package shellcheck)")
    scripts = sorted([*DEPLOY.glob("*.sh"), *DEPLOY.glob("tls/*.sh")])
    assert {p.name for p in scripts} >= {"install.sh", "uninstall.sh", "make-certs.sh"}
    done = subprocess.run(["shellcheck", "--shell=sh", *map(str, scripts)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout
    ci = subprocess.run(["shellcheck", str(PROJECT_ROOT / ".ci" / "run")], capture_output=True, text=True, timeout=60)
    assert ci.returncode == 0, ci.stdout  # bash, from its #! line
