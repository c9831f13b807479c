"""Opening a Zenoh session from a BusConfig (one place, shared by daemons, tools and tests)."""

from __future__ import annotations

import json
import re
import socket
from pathlib import Path

import zenoh

from shared.config import BusConfig
from shared.errors import ConfigError


def zenoh_config(bus: BusConfig) -> zenoh.Config:
    """A zenoh.Config: the optional JSON5 file first, then mode, endpoints (none to listen on unless given),
    scouting off and the lease."""
    if bus.zenoh_config:
        path = Path(bus.zenoh_config)
        if not path.is_file():
            raise ConfigError(f"bus.zenoh_config: file {path} does not exist")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own ZError with the parser's text
            raise ConfigError(f"{path}: not a valid Zenoh config: {exc}") from None
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(bus.mode))
    if bus.listen or not bus.zenoh_config:
        # Without a JSON5 file a node listens only where its YAML says: Zenoh's own default would be
        # tcp/[::]:0 for a peer (every interface, a random port) and tcp/[::]:7447 for a router.
        conf.insert_json5("listen/endpoints", json.dumps(bus.listen))
    if bus.connect:
        conf.insert_json5("connect/endpoints", json.dumps(bus.connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    for key, value in tls_settings(bus).items():
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    if not bus.zenoh_config:
        # A frozen peer is noticed within about one lease; keep-alives are sent 4 times a lease.
        conf.insert_json5("transport/link/tx/lease", str(bus.lease_ms))
        conf.insert_json5("transport/link/tx/keep_alive", "4")
    return conf


def tls_settings(bus: BusConfig) -> dict[str, str]:
    """Zenoh `transport.link.tls` entries for the node's TLS files named in `bus`; ConfigError if one is
    missing. The certificate serves both directions: presented when dialling and when listening on tls/."""
    files = {"tls_root_ca": bus.tls_root_ca, "tls_certificate": bus.tls_certificate,
             "tls_private_key": bus.tls_private_key}
    for name, value in files.items():
        if value is not None and not Path(value).is_file():
            raise ConfigError(f"bus.{name}: file {value} does not exist")
    out: dict[str, str] = {}
    if bus.tls_root_ca is not None:
        out["root_ca_certificate"] = bus.tls_root_ca
    if bus.tls_certificate is not None and bus.tls_private_key is not None:
        for side in ("connect", "listen"):
            out[f"{side}_certificate"] = bus.tls_certificate
            out[f"{side}_private_key"] = bus.tls_private_key
    return out


def configured_endpoints(bus: BusConfig) -> tuple[list[str], list[str]]:
    """(listen, connect): the endpoints the session of `bus` will use, from its Zenoh config (JSON5 file
    included; a per-mode table gives this node's mode's list)."""
    conf = zenoh_config(bus)
    out = []
    for key in ("listen/endpoints", "connect/endpoints"):
        value = json.loads(conf.get_json(key))
        out.append(list(value.get(bus.mode, [])) if isinstance(value, dict) else list(value))
    return out[0], out[1]


def endpoints_text(bus: BusConfig) -> str:
    """A log line's part saying where the node listens and what it dials: "listens on tcp/127.0.0.1:7447,
    connects to nothing"."""
    listen, connect = configured_endpoints(bus)
    return f"listens on {', '.join(listen) or 'nothing'}, connects to {', '.join(connect) or 'nothing'}"


def open_session(bus: BusConfig) -> zenoh.Session:
    """Open the session (use it as a context manager: `with open_session(cfg) as s:`)."""
    try:
        return zenoh.open(zenoh_config(bus))
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"bus: cannot open Zenoh session ({zenoh_error_text(exc)})") from None


def zenoh_error_text(exc: BaseException) -> str:
    """Zenoh's error text without the Rust source locations it appends (" at /root/.cargo/...rs:62.")."""
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(exc)).strip()


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (for demos, benchmarks and tests on loopback)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def reliable_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher that blocks instead of dropping under congestion: state vectors must not be lost."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
