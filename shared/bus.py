"""Opening a Zenoh session from a BusConfig (one place, shared by daemons, tools and tests)."""

from __future__ import annotations

import json
from pathlib import Path

import zenoh

from shared.config import BusConfig
from shared.errors import ConfigError


def zenoh_config(bus: BusConfig) -> zenoh.Config:
    """A zenoh.Config: the optional JSON5 file first, then mode, endpoints, scouting off and the lease."""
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
    if bus.listen:
        conf.insert_json5("listen/endpoints", json.dumps(bus.listen))
    if bus.connect:
        conf.insert_json5("connect/endpoints", json.dumps(bus.connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if not bus.zenoh_config:
        # A frozen peer is noticed within about one lease; keep-alives are sent 4 times a lease.
        conf.insert_json5("transport/link/tx/lease", str(bus.lease_ms))
        conf.insert_json5("transport/link/tx/keep_alive", "4")
    return conf


def open_session(bus: BusConfig) -> zenoh.Session:
    """Open the session (use it as a context manager: `with open_session(cfg) as s:`)."""
    try:
        return zenoh.open(zenoh_config(bus))
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"bus: cannot open Zenoh session ({exc})") from None


def reliable_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher that blocks instead of dropping under congestion: state vectors must not be lost."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
