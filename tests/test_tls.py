"""TLS, mutual TLS and access control of the shipped deploy/zenoh configs, for real on 127.0.0.1.

Certificates come from deploy/tls/make-certs.sh (openssl) into a temp dir: a site CA with per-node
certificates, plus a rogue CA with a certificate claiming to be cam1, and a router certificate for the
wrong host name. Every session is built the way the daemons build theirs (`shared.bus.zenoh_config`:
the shipped JSON5 file, then mode/endpoints/scouting), with only the certificate paths and the
loopback endpoints replaced.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import pytest
import zenoh

from shared.bus import zenoh_config
from shared.config import BusConfig
from shared.paths import PROJECT_ROOT
from tests.daemons import wait_until

ZENOH_DIR = PROJECT_ROOT / "deploy" / "zenoh"
MAKE_CERTS = PROJECT_ROOT / "deploy" / "tls" / "make-certs.sh"

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl CLI not installed")


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Site CA + nodes in `site/`, a rogue CA in `rogue/`; returns the two folders."""
    root = tmp_path_factory.mktemp("pki")
    site, rogue = root / "site", root / "rogue"
    nodes = ["router-a=DNS:localhost,IP:127.0.0.1", "wrong-host=DNS:elsewhere.coop.lan",
             "cam1", "cam2", "cam3", "ego1", "viewer", "operator"]
    subprocess.run(["sh", str(MAKE_CERTS), "-d", str(site), *nodes], check=True, capture_output=True, timeout=60)
    subprocess.run(["sh", str(MAKE_CERTS), "-d", str(rogue), "cam1"], check=True, capture_output=True, timeout=60)
    return {"site": site, "rogue": rogue}


def _session_config(file: str, mode: str, tls: dict[str, Any], listen: list[str] | None = None,
                    connect: list[str] | None = None, extra: dict[str, Any] | None = None) -> zenoh.Config:
    conf = zenoh_config(BusConfig(mode=mode, listen=listen or [], connect=connect or [],  # type: ignore[arg-type]
                                  zenoh_config=str(ZENOH_DIR / file)))
    for key, value in tls.items():
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    for key, value in (extra or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def _router_tls(d: Path, name: str = "router-a") -> dict[str, Any]:
    return {"root_ca_certificate": str(d / "ca.crt"), "listen_private_key": str(d / f"{name}.key"),
            "listen_certificate": str(d / f"{name}.crt"), "connect_private_key": str(d / f"{name}.key"),
            "connect_certificate": str(d / f"{name}.crt")}


def _node_tls(ca: Path, cert_dir: Path | None, node: str | None) -> dict[str, Any]:
    tls: dict[str, Any] = {"root_ca_certificate": str(ca / "ca.crt")}
    if cert_dir is not None and node is not None:
        tls["connect_private_key"] = str(cert_dir / f"{node}.key")
        tls["connect_certificate"] = str(cert_dir / f"{node}.crt")
    return tls


# A refused client must fail fast instead of dialling forever as the shipped files (timeout_ms -1) do.
NO_RETRY = {"connect/timeout_ms": 0}


class Inbox:
    """Keys of the samples a subscriber got, with a wait for one key."""

    def __init__(self) -> None:
        self.keys: list[str] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.keys.append(f"{str(sample.kind).rsplit('.', 1)[-1]}:{sample.key_expr}" if sample.kind != zenoh.SampleKind.PUT
                             else str(sample.key_expr))
            self._cond.notify_all()

    def wait_for(self, key: str, timeout: float = 5.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: key in self.keys, timeout)


@pytest.fixture
def stack() -> Iterator[ExitStack]:
    # Sessions close in reverse order, router last; an unclosed router session hangs interpreter exit.
    with ExitStack() as s:
        yield s


def _open(stack: ExitStack, conf: zenoh.Config) -> zenoh.Session:
    return stack.enter_context(zenoh.open(conf))


def test_tls_client_exchanges_put_with_router(pki: dict[str, Path], free_port: Callable[[], int],
                                              stack: ExitStack) -> None:
    site = pki["site"]
    ep = f"tls/127.0.0.1:{free_port()}"
    router = _open(stack, _session_config("router-tls.json5", "router", _router_tls(site), listen=[ep]))
    inbox = Inbox()
    router.declare_subscriber("coop/**", inbox)
    client = _open(stack, _session_config("client-tls.json5", "client", _node_tls(site, None, None), connect=[ep]))
    assert [str(z) for z in client.info.routers_zid()] == [str(router.info.zid())]
    client.put("coop/lab/cam1/tracks", b"over tls")
    assert inbox.wait_for("coop/lab/cam1/tracks")


def test_tls_port_refuses_plain_tcp(pki: dict[str, Path], free_port: Callable[[], int], stack: ExitStack) -> None:
    port = free_port()
    _open(stack, _session_config("router-tls.json5", "router", _router_tls(pki["site"]), listen=[f"tls/127.0.0.1:{port}"]))
    conf = zenoh_config(BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"], zenoh_config=str(ZENOH_DIR / "client.json5")))
    conf.insert_json5("connect/timeout_ms", "500")
    with pytest.raises(zenoh.ZError):
        _open(stack, conf)


def test_tls_client_refuses_router_of_another_ca(pki: dict[str, Path], free_port: Callable[[], int],
                                                 stack: ExitStack) -> None:
    ep = f"tls/127.0.0.1:{free_port()}"
    _open(stack, _session_config("router-tls.json5", "router", _router_tls(pki["site"]), listen=[ep]))
    with pytest.raises(zenoh.ZError):
        _open(stack, _session_config("client-tls.json5", "client", _node_tls(pki["rogue"], None, None),
                                   connect=[ep], extra=NO_RETRY))


def test_tls_client_refuses_router_certificate_for_another_host(pki: dict[str, Path], free_port: Callable[[], int],
                                                                stack: ExitStack) -> None:
    # Signed by the site CA, but for elsewhere.coop.lan, not the 127.0.0.1 the client dials.
    ep = f"tls/127.0.0.1:{free_port()}"
    _open(stack, _session_config("router-tls.json5", "router", _router_tls(pki["site"], "wrong-host"), listen=[ep]))
    with pytest.raises(zenoh.ZError):
        _open(stack, _session_config("client-tls.json5", "client", _node_tls(pki["site"], None, None),
                                   connect=[ep], extra=NO_RETRY))


def test_mtls_client_with_node_certificate_exchanges_put(pki: dict[str, Path], free_port: Callable[[], int],
                                                         stack: ExitStack) -> None:
    site = pki["site"]
    ep = f"tls/127.0.0.1:{free_port()}"
    router = _open(stack, _session_config("router-mtls.json5", "router", _router_tls(site), listen=[ep]))
    inbox = Inbox()
    router.declare_subscriber("coop/**", inbox)
    cam1 = _open(stack, _session_config("client-mtls.json5", "client", _node_tls(site, site, "cam1"), connect=[ep]))
    cam1.put("coop/lab/cam1/tracks", b"over mtls")
    assert inbox.wait_for("coop/lab/cam1/tracks")


@pytest.mark.parametrize("who", ["no certificate", "certificate of another CA"])
def test_mtls_refuses_client_without_valid_certificate(who: str, pki: dict[str, Path], free_port: Callable[[], int],
                                                       stack: ExitStack) -> None:
    site = pki["site"]
    ep = f"tls/127.0.0.1:{free_port()}"
    router = _open(stack, _session_config("router-mtls.json5", "router", _router_tls(site), listen=[ep]))
    inbox = Inbox()
    router.declare_subscriber("coop/**", inbox)
    # The intruder trusts the real CA (it knows whom it talks to) but cannot prove who it is: a plain
    # TLS client, or an mTLS client whose certificate another CA signed.
    if who == "no certificate":
        file, tls = "client-tls.json5", _node_tls(site, None, None)
    else:
        file, tls = "client-mtls.json5", _node_tls(site, pki["rogue"], "cam1")
    with pytest.raises(zenoh.ZError):
        _open(stack, _session_config(file, "client", tls, connect=[ep], extra=NO_RETRY))
    # As a peer its session opens and keeps dialling in the background: still no link, no message.
    rogue = _open(stack, _session_config(file, "peer", tls, connect=[ep]))
    for i in range(5):
        rogue.put("coop/lab/cam1/tracks", f"forged {i}".encode())
        time.sleep(0.1)
    assert rogue.info.routers_zid() == [] and rogue.info.peers_zid() == []
    # Positive control: the router still takes a real node's message, and the intruder's never came.
    cam1 = _open(stack, _session_config("client-mtls.json5", "client", _node_tls(site, site, "cam1"), connect=[ep]))
    cam1.put("coop/lab/cam1/alive-check", b"real")
    assert inbox.wait_for("coop/lab/cam1/alive-check")
    assert inbox.keys == ["coop/lab/cam1/alive-check"]


class AclSite:
    """The router of router-acl.json5 on loopback and one mTLS client session per node name."""

    def __init__(self, stack: ExitStack, pki: dict[str, Path], port: int) -> None:
        self.stack, self.site, self.ep = stack, pki["site"], f"tls/127.0.0.1:{port}"
        self.router = _open(stack, _session_config("router-acl.json5", "router", _router_tls(self.site), listen=[self.ep]))
        self.nodes: dict[str, zenoh.Session] = {}

    def __getitem__(self, node: str) -> zenoh.Session:
        if node not in self.nodes:
            conf = _session_config("client-mtls.json5", "client", _node_tls(self.site, self.site, node), connect=[self.ep])
            self.nodes[node] = _open(self.stack, conf)
        return self.nodes[node]


@pytest.fixture
def acl_site(pki: dict[str, Path], free_port: Callable[[], int], stack: ExitStack) -> AclSite:
    return AclSite(stack, pki, free_port())


def _settle() -> None:
    # Declarations (subscribers, queryables, tokens) travel through the router before data can match them.
    time.sleep(0.3)


def _heard(sender: zenoh.Session, key: str, inbox: Inbox, timeout: float = 5.0) -> bool:
    """Put `key` until `inbox` has it: the route sender -> router -> subscriber is then in place."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sender.put(key, b"warm-up")
        if inbox.wait_for(key, 0.05):
            return True
    return False


def test_acl_agent_publishes_only_its_own_keys(acl_site: AclSite) -> None:
    inbox = Inbox()
    acl_site["ego1"].declare_subscriber("coop/lab/**", inbox)
    cam1 = acl_site["cam1"]
    assert _heard(cam1, "coop/lab/cam1/warm-up", inbox)
    cam1.put("coop/lab/cam2/tracks", b"forged: another agent's key")
    cam1.put("coop/lab/ego/ego1/forecasts", b"forged: the ego's key")
    cam1.put("coop/lab/cam1/tracks", b"own key")  # sent last on the same link: a sentinel
    assert inbox.wait_for("coop/lab/cam1/tracks")
    assert set(inbox.keys) == {"coop/lab/cam1/warm-up", "coop/lab/cam1/tracks"}


def test_acl_only_the_ego_publishes_ego_keys(acl_site: AclSite) -> None:
    viewer_inbox, ego_inbox = Inbox(), Inbox()
    acl_site["viewer"].declare_subscriber("coop/lab/ego/**", viewer_inbox)
    acl_site["ego1"].declare_subscriber("coop/lab/**", ego_inbox)
    assert _heard(acl_site["ego1"], "coop/lab/ego/ego1/forecasts", viewer_inbox)  # the ego publishes
    assert _heard(acl_site["cam2"], "coop/lab/cam2/warm-up", ego_inbox)
    acl_site["viewer"].put("coop/lab/ego/ego1/poses", b"forged by the viewer")
    acl_site["cam2"].put("coop/lab/ego/ego1/health", b"forged by an agent")
    time.sleep(0.5)
    acl_site["cam2"].put("coop/lab/cam2/tracks", b"sentinel")
    assert ego_inbox.wait_for("coop/lab/cam2/tracks")
    # (The viewer's own subscriber sees its forgery: a session delivers to itself without the router.)
    assert "coop/lab/ego/ego1/health" not in viewer_inbox.keys
    assert "coop/lab/ego/ego1/poses" not in ego_inbox.keys and "coop/lab/ego/ego1/health" not in ego_inbox.keys


@pytest.mark.parametrize("who", ["cam3", "router-a"])
def test_acl_unlisted_certificate_can_do_nothing(acl_site: AclSite, who: str) -> None:
    # cam3 holds a certificate of the site CA, but the ACL does not name it; nor does it name the router,
    # so a client holding the router's certificate is no skeleton key.
    inbox = Inbox()
    acl_site["ego1"].declare_subscriber("coop/lab/**", inbox)
    viewer_inbox = Inbox()
    acl_site["viewer"].declare_subscriber("coop/lab/ego/**", viewer_inbox)
    intruder_inbox = Inbox()
    acl_site[who].declare_subscriber("coop/lab/**", intruder_inbox)
    assert _heard(acl_site["cam1"], "coop/lab/cam1/warm-up", inbox)
    forged = {"coop/lab/cam3/tracks", "coop/lab/cam1/tracks", "coop/lab/ego/ego1/forecasts"}
    for key in sorted(forged):
        acl_site[who].put(key, b"forged")
    time.sleep(0.5)
    acl_site["cam1"].put("coop/lab/cam1/features-changed", b"sentinel")
    assert inbox.wait_for("coop/lab/cam1/features-changed")
    assert set(inbox.keys) == {"coop/lab/cam1/warm-up", "coop/lab/cam1/features-changed"}
    assert "coop/lab/ego/ego1/forecasts" not in viewer_inbox.keys
    time.sleep(0.2)
    # Nor may it listen: it hears only its own puts, which a session delivers to itself.
    assert set(intruder_inbox.keys) <= forged


def test_acl_queries_and_liveliness_follow_the_design(acl_site: AclSite) -> None:
    ego, cam1, cam2 = acl_site["ego1"], acl_site["cam1"], acl_site["cam2"]
    cam1.declare_queryable("coop/lab/cam1/features", lambda q: q.reply("coop/lab/cam1/features", b"keypoints"))
    alive = Inbox()
    ego.liveliness().declare_subscriber("coop/lab/*/alive", alive)
    _settle()
    # The ego may ask an agent for its features; another agent may not.
    ego_replies: list[bytes] = []
    for _ in range(10):  # until the queryable's declaration has reached the router
        ego_replies = [r.ok.payload.to_bytes() for r in ego.get("coop/lab/cam1/features", timeout=3.0) if r.ok]
        if ego_replies:
            break
        time.sleep(0.1)
    assert ego_replies == [b"keypoints"]
    spy_replies = [r for r in cam2.get("coop/lab/cam1/features", timeout=1.0) if r.ok]
    assert spy_replies == []
    # An agent holds its own liveliness token, not another's.
    forged = cam1.liveliness().declare_token("coop/lab/cam2/alive")
    own = cam1.liveliness().declare_token("coop/lab/cam1/alive")
    assert alive.wait_for("coop/lab/cam1/alive")
    time.sleep(0.3)
    assert alive.keys == ["coop/lab/cam1/alive"]
    own.undeclare()
    forged.undeclare()


@pytest.mark.parametrize("impostor", ["cam2", "viewer", "cam3", "router-a"])
def test_acl_only_cam1_holds_its_token_and_answers_for_its_features(acl_site: AclSite, impostor: str) -> None:
    """Pose poisoning needs cam1's liveliness token and its features queryable: under the ACL another agent,
    the viewer, an unlisted certificate and the router's own certificate used by a client get neither."""
    ego, cam1, spy = acl_site["ego1"], acl_site["cam1"], acl_site[impostor]
    alive = Inbox()
    ego.liveliness().declare_subscriber("coop/lab/**", alive)
    key = "coop/lab/cam1/features"
    spy.declare_queryable(key, lambda q: q.reply(key, b"forged by " + impostor.encode()))
    forged = spy.liveliness().declare_token("coop/lab/cam1/alive")
    _settle()
    cam1.declare_queryable(key, lambda q: q.reply(key, b"cam1's own"))
    sentinel = cam1.liveliness().declare_token("coop/lab/cam1/sentinel")  # sent after the spy's declarations
    assert alive.wait_for("coop/lab/cam1/sentinel")
    replies: list[bytes] = []
    for _ in range(20):  # until cam1's queryable has reached the router
        replies = [r.ok.payload.to_bytes() for r in ego.get(key, timeout=2.0, consolidation=zenoh.ConsolidationMode.NONE)
                   if r.ok]
        if replies:
            break
        time.sleep(0.1)
    time.sleep(0.3)
    assert replies == [b"cam1's own"]
    assert alive.keys == ["coop/lab/cam1/sentinel"]
    sentinel.undeclare()
    forged.undeclare()


def test_acl_only_the_operator_may_ask_for_a_pose_estimate(acl_site: AclSite) -> None:
    """The ego's refresh queryable (coop/lab/ego/ego1/refresh) answers the operator; the viewer, who may query
    the ego's poses and health, and an agent cannot even reach it."""
    asked: list[str] = []
    ego = acl_site["ego1"]
    refresh, poses = "coop/lab/ego/ego1/refresh", "coop/lab/ego/ego1/poses"
    ego.declare_queryable(refresh, lambda q: (asked.append(str(q.selector.parameters)), q.reply(refresh, b"queued")))
    ego.declare_queryable(poses, lambda q: q.reply(poses, b"pose"))

    def answers(node: str, key: str) -> list[bytes]:
        return [r.ok.payload.to_bytes() for r in acl_site[node].get(key, timeout=1.0) if r.ok]

    assert wait_until(lambda: answers("operator", refresh + "?camera=cam1"), 10.0, "the operator's refresh") == [b"queued"]
    assert wait_until(lambda: answers("viewer", poses), 10.0, "the viewer's poses") == [b"pose"]
    assert answers("viewer", refresh + "?camera=cam1") == [] and answers("cam2", refresh + "?camera=cam1") == []
    assert asked == ["camera=cam1"]  # the operator's alone


# --- a node's certificate named in its YAML (BusConfig.tls_*), over the shared JSON5 files ---
def _bus(file: str, mode: str, d: Path | None, node: str | None, ca: Path, listen: list[str] | None = None,
         connect: list[str] | None = None) -> BusConfig:
    return BusConfig(mode=mode, listen=listen or [], connect=connect or [],  # type: ignore[arg-type]
                     zenoh_config=str(ZENOH_DIR / file), tls_root_ca=str(ca / "ca.crt"),
                     tls_certificate=None if d is None else str(d / f"{node}.crt"),
                     tls_private_key=None if d is None else str(d / f"{node}.key"))


def test_bus_config_names_the_node_certificate_for_mtls(pki: dict[str, Path], free_port: Callable[[], int],
                                                        stack: ExitStack) -> None:
    """router-mtls.json5 and client-mtls.json5 as shipped (the client's still says NODE): the router's and
    cam1's certificates come from BusConfig fields alone, and mutual TLS admits cam1 but not a rogue."""
    site, rogue = pki["site"], pki["rogue"]
    ep = f"tls/127.0.0.1:{free_port()}"
    router = _open(stack, zenoh_config(_bus("router-mtls.json5", "router", site, "router-a", site, listen=[ep])))
    inbox = Inbox()
    router.declare_subscriber("coop/**", inbox)
    cam1 = _open(stack, zenoh_config(_bus("client-mtls.json5", "client", site, "cam1", site, connect=[ep])))
    cam1.put("coop/lab/cam1/tracks", b"certificate from the YAML")
    assert inbox.wait_for("coop/lab/cam1/tracks")
    bad = zenoh_config(_bus("client-mtls.json5", "client", rogue, "cam1", site, connect=[ep]))
    bad.insert_json5("connect/timeout_ms", "0")
    with pytest.raises(zenoh.ZError):
        _open(stack, bad)


def test_bus_config_tls_files_are_checked(tmp_path: Path, pki: dict[str, Path]) -> None:
    from shared.errors import ConfigError

    with pytest.raises(ConfigError, match="bus.tls_certificate: file .*nowhere.crt does not exist"):
        zenoh_config(BusConfig(tls_certificate=str(tmp_path / "nowhere.crt"), tls_private_key=str(tmp_path / "k")))
    with pytest.raises(ValueError, match="give both or neither"):
        BusConfig(tls_certificate="a.crt")
    # in a daemon's YAML, relative paths are relative to the file, and one without the other is refused
    from agent.config import load_agent_config

    (tmp_path / "tls").mkdir()
    for name in ("ca.crt", "cam1.crt", "cam1.key"):
        shutil.copy(pki["site"] / name, tmp_path / "tls" / name)
    cfg = tmp_path / "agent.yaml"
    cfg.write_text("camera: cam1\nbus: {mode: client, tls_root_ca: tls/ca.crt, tls_certificate: tls/cam1.crt, "
                   "tls_private_key: tls/cam1.key}\n")
    bus = load_agent_config(cfg).bus
    assert bus.tls_certificate == str(tmp_path / "tls" / "cam1.crt") and bus.tls_root_ca == str(tmp_path / "tls" / "ca.crt")
    cfg.write_text("camera: cam1\nbus: {tls_certificate: tls/cam1.crt}\n")
    with pytest.raises(ConfigError, match="give both or neither"):
        load_agent_config(cfg)


@pytest.mark.slow
def test_agent_daemon_with_its_certificate_in_yaml_reaches_an_mtls_router(
        pki: dict[str, Path], free_port: Callable[[], int], stack: ExitStack, tmp_path: Path) -> None:
    """coop-agent as an mTLS client whose YAML names its key and certificate; the router only admits nodes
    with a certificate of the site CA, and it hears the agent's TrackBatches."""
    import sys

    site = pki["site"]
    ep = f"tls/127.0.0.1:{free_port()}"
    router = _open(stack, zenoh_config(_bus("router-mtls.json5", "router", site, "router-a", site, listen=[ep])))
    inbox = Inbox()
    router.declare_subscriber("coop/demo/cam1/tracks", inbox)
    (tmp_path / "tls").mkdir()
    for name in ("ca.crt", "cam1.crt", "cam1.key"):
        shutil.copy(site / name, tmp_path / "tls" / name)
    cfg = tmp_path / "agent-cam1.yaml"
    cfg.write_text(f"site: demo\ncamera: cam1\nbus:\n  mode: client\n  zenoh_config: {ZENOH_DIR / 'client-mtls.json5'}\n"
                   f"  connect: ['{ep}']\n  tls_root_ca: tls/ca.crt\n  tls_certificate: tls/cam1.crt\n"
                   f"  tls_private_key: tls/cam1.key\nsource: {{kind: simulated, scenario: "
                   f"{PROJECT_ROOT / 'configs' / 'demo_scenario.yaml'}}}\n")
    log = tmp_path / "cam1.log"
    agent = subprocess.Popen([sys.executable, "-m", "agent.daemon", "--config", str(cfg)], cwd=PROJECT_ROOT,
                             stdout=log.open("wb"), stderr=subprocess.STDOUT)
    try:
        assert inbox.wait_for("coop/demo/cam1/tracks", timeout=30.0), log.read_text()
    finally:
        agent.terminate()
        assert agent.wait(20) == 0


# --- the secure site as deploy/README.md sets it up: coop router with the ACL, the daemons as its clients ---
def _secure_router_config(pki_dir: Path, out: Path) -> Path:
    """router-acl.json5 as shipped, with its /etc/coop/tls/ files taken from `pki_dir`."""
    out.write_text((ZENOH_DIR / "router-acl.json5").read_text().replace("/etc/coop/tls/", f"{pki_dir}/"))
    return out


def _client_yaml(pki_dir: Path, node: str, ep: str) -> str:
    return (f"bus:\n  mode: client\n  zenoh_config: {ZENOH_DIR / 'client-mtls.json5'}\n  connect: ['{ep}']\n"
            f"  tls_root_ca: {pki_dir / 'ca.crt'}\n  tls_certificate: {pki_dir / f'{node}.crt'}\n"
            f"  tls_private_key: {pki_dir / f'{node}.key'}\n")


@pytest.mark.slow
def test_secure_site_carries_forecasts_from_real_daemons_to_the_viewer(
        pki: dict[str, Path], free_port: Callable[[], int], stack: ExitStack, tmp_path: Path) -> None:
    """`coop router` on router-acl.json5, coop-ego (ego1) and coop-agent (cam1) as its mTLS clients, site lab:
    the agents' declared publishers need the ego's subscriber declaration forwarded to them, the ego's
    publisher the viewer's. The viewer hears forecasts of cam1's pedestrians; the ego's health names cam2,
    configured but never started, as `no data from cam2`; the recording holds cam1's batches."""
    from shared.recording import read_records
    from shared.wire import ForecastBatch, Health, decode
    from tests.daemons import notifications_until, spawn_notified, wait_until

    site = pki["site"]
    ep = f"tls/127.0.0.1:{free_port()}"
    scenario = PROJECT_ROOT / "configs" / "demo_scenario.yaml"
    clock = ["--clock-speed", "2.0", "--clock-epoch", repr(time.time())]
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logs = {name: tmp_path / f"{name}.log" for name in ("router", "ego", "cam1")}
    (tmp_path / "ego.yaml").write_text(
        f"site: lab\nname: ego1\ncamera: cam2\nagents: [cam1, cam2]\nposes_from_scenario: {scenario}\n"
        f"forecaster: {{kind: constant_velocity}}\nrecording: {{dir: {tmp_path / 'rec'}}}\n"
        f"state_dir: {tmp_path / 'state'}\n" + _client_yaml(site, "ego1", ep))
    (tmp_path / "cam1.yaml").write_text(f"site: lab\ncamera: cam1\nsource: {{kind: simulated, scenario: {scenario}}}\n"
                                        + _client_yaml(site, "cam1", ep))
    router_conf = _secure_router_config(site, tmp_path / "router.json5")

    def start(name: str, args: list[str]) -> None:
        procs[name], sock = spawn_notified(args, logs[name])
        try:
            notifications_until(sock, "READY=1", 60.0)
        except AssertionError as exc:
            raise AssertionError(f"{name} not ready:\n{logs[name].read_text()[-3000:]}") from exc

    forecasts: list[ForecastBatch] = []
    try:
        start("router", ["-m", "shared.cli", "router", "--config", str(router_conf), "--listen", ep])
        start("ego", ["-m", "ego.daemon", "--config", str(tmp_path / "ego.yaml"), *clock])
        start("cam1", ["-m", "agent.daemon", "--config", str(tmp_path / "cam1.yaml"), *clock])
        viewer = _open(stack, zenoh_config(_bus("client-mtls.json5", "client", site, "viewer", site, connect=[ep])))
        viewer.declare_subscriber("coop/lab/ego/ego1/forecasts",
                                  lambda s: forecasts.append(decode(s.payload.to_bytes(), ForecastBatch)))
        t0 = time.monotonic()
        wait_until(lambda: any(f.forecasts for f in forecasts), 60.0, "a forecast of cam1's pedestrians at the viewer")
        first_s = time.monotonic() - t0

        def health() -> Health | None:
            for r in viewer.get("coop/lab/ego/ego1/health", timeout=2.0):
                if r.ok is not None:
                    return decode(r.ok.payload.to_bytes(), Health)
            return None

        h = wait_until(lambda: (x := health()) is not None and x.counters.get("tracks_accepted", 0) >= 5 and x,
                       30.0, "the ego's health, with cam1's batches taken")
        assert "no data from cam2" in h.status and "cam1" not in h.status, h.status
        print(f"\nsecure site: first forecast at the viewer {first_s:.1f} s after it subscribed; "
              f"{len(forecasts)} forecast batches ({sum(len(f.forecasts) for f in forecasts)} forecasts) heard; "
              f"ego: {h.counters.get('tracks_accepted', 0)} batches of cam1 taken, status '{h.status}'")
    finally:
        for name in ("cam1", "ego", "router"):  # clients first, the router last
            if name in procs:
                procs[name].terminate()
                procs[name].wait(20)
    assert {n: p.returncode for n, p in procs.items()} == {"router": 0, "ego": 0, "cam1": 0}, \
        {n: logs[n].read_text()[-2000:] for n in procs}
    topics = [r.topic for path in (tmp_path / "rec").glob("*.mcap") for r in read_records(path, recover=True)]
    assert topics.count("coop/lab/cam1/tracks") >= 5, sorted(set(topics))


def test_coop_router_logs_and_counts_denials_and_refused_handshakes(
        pki: dict[str, Path], free_port: Callable[[], int], stack: ExitStack, tmp_path: Path) -> None:
    """`coop router` on the ACL: a client of another CA is refused at the handshake, cam2 putting on cam1's key
    is denied; the router's log names both (cam2 by its certificate) and its STATUS line counts them."""
    from tests.daemons import spawn_notified, wait_until

    site = pki["site"]
    ep = f"tls/127.0.0.1:{free_port()}"
    log = tmp_path / "router.log"
    proc, sock = spawn_notified(["-m", "shared.cli", "router", "--config",
                                 str(_secure_router_config(site, tmp_path / "router.json5")), "--listen", ep], log)
    statuses: list[str] = []

    def status_says(text: str) -> bool:
        sock.settimeout(0.2)
        try:
            statuses.append(sock.recv(4096).decode())
        except TimeoutError:
            pass
        return any(text in s for s in statuses)

    try:
        wait_until(lambda: status_says("READY=1"), 30.0, "the router's READY")
        with pytest.raises(zenoh.ZError):
            _open(stack, _session_config("client-mtls.json5", "client", _node_tls(site, pki["rogue"], "cam1"),
                                         connect=[ep], extra=NO_RETRY))
        cam2 = _open(stack, _session_config("client-mtls.json5", "client", _node_tls(site, site, "cam2"), connect=[ep]))
        for _ in range(20):
            cam2.put("coop/lab/cam1/tracks", b"forged")
        wait_until(lambda: status_says("20 denied, 1 handshake refused"), 30.0,
                   f"the router's STATUS counting them (log: {log.read_text()[-2000:]})")
    finally:
        proc.terminate()
        assert proc.wait(20) == 0
    text = log.read_text()
    print("\n" + next(s for s in reversed(statuses) if "denied" in s).replace("\n", " "))
    assert text.count("denied by the ACL: cam2 may not Put on coop/lab/cam1/tracks") == 1, text[-3000:]
    assert "TLS handshake refused: invalid peer certificate" in text, text[-3000:]
    assert "'denied_cam2': 20" in text  # the totals on stop


def test_make_certs_keeps_the_ca_key_out_of_the_node_directory(tmp_path: Path) -> None:
    """The CA key signs every certificate of the site: it stays in a directory of its own (0700), so that
    `chmod 0640 DIR/*.key` or copying DIR to a node never hands it to the daemons; re-runs reuse the CA."""
    nodes, cadir = tmp_path / "tls", tmp_path / "tls" / "ca"
    for node in ("cam1", "cam2"):
        subprocess.run(["sh", str(MAKE_CERTS), "-d", str(nodes), node], check=True, capture_output=True, timeout=60)
    assert sorted(p.name for p in nodes.glob("*.key")) == ["cam1.key", "cam2.key"]
    assert (cadir / "ca.key").is_file() and (cadir.stat().st_mode & 0o777) == 0o700
    assert (nodes / "ca.crt").read_bytes() == (cadir / "ca.crt").read_bytes()
    done = subprocess.run(["openssl", "verify", "-CAfile", str(nodes / "ca.crt"), str(nodes / "cam1.crt"),
                           str(nodes / "cam2.crt")], capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stdout + done.stderr
    other = tmp_path / "offline-ca"  # -ca: the CA anywhere else, e.g. an offline machine's folder
    subprocess.run(["sh", str(MAKE_CERTS), "-d", str(tmp_path / "n2"), "-ca", str(other), "cam3"], check=True,
                   capture_output=True, timeout=60)
    assert (other / "ca.key").is_file() and not list((tmp_path / "n2").glob("ca.key"))
