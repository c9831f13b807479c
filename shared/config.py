"""Configuration that both daemons share (bus, clock, recording) and where configs live; each side's own
configuration is `agent.config` and `ego.config`, loaded once at start-up from YAML and passed down."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from shared.config_loader import bounded

# configs/ ships in the package as shared/configs (a link to it in the checkout): the defaults need it installed
CONFIG_DIR = (Path(__file__).parent / "configs").resolve()
DEMO_SCENARIO = CONFIG_DIR / "demo_scenario.yaml"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class BusConfig:
    """Zenoh session: peer on loopback by default, multicast scouting off, explicit endpoints.

    `zenoh_config` names a Zenoh JSON5 file (TLS, ACL, router setups in deploy/zenoh/); the explicit fields
    here are applied on top of it when they are non-empty, so one shared file (e.g. client-mtls.json5) serves
    every node and each node's YAML names its own certificate (`tls_certificate`, `tls_private_key`).
    """

    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    zenoh_config: str | None = None
    lease_ms: int = bounded(2000, 200, 60000)
    # This node's TLS files (PEM), written into the Zenoh config's transport.link.tls over the JSON5 file's:
    # the site CA it trusts, and its own certificate and key (presented when it dials, and when it listens on
    # tls/). Whether a certificate is required (mutual TLS) stays the JSON5 file's `enable_mtls`.
    tls_root_ca: str | None = None
    tls_certificate: str | None = None
    tls_private_key: str | None = None

    def __post_init__(self) -> None:
        if (self.tls_certificate is None) != (self.tls_private_key is None):
            raise ValueError("fields 'tls_certificate' and 'tls_private_key': give both or neither")


@dataclass(frozen=True)
class ClockConfig:
    speed: float = bounded(1.0, 0.01, 100.0)
    epoch: float = bounded(0.0, 0.0, 1.0e11)


@dataclass(frozen=True)
class RecordingConfig:
    enabled: bool = True
    dir: str = "recordings"
    rotate_mb: float = bounded(256.0, 0.01, 1.0e6)
    rotate_s: float = bounded(3600.0, 1.0, 1.0e7)
    chunk_kb: int = bounded(256, 1, 1 << 20)
    flush_s: float = bounded(1.0, 0.05, 3600.0)  # a SIGKILL loses at most this much


def resolve_path(base: Path, value: str | None) -> str | None:
    """`value` made absolute: relative paths in a config file are relative to that file's folder `base`."""
    if value is None:
        return None
    p = Path(value)
    return str(p if p.is_absolute() else (base / p).resolve())


def resolve_bus(base: Path, bus: BusConfig) -> BusConfig:
    """The bus's file names (Zenoh config, TLS files) relative to the config file's folder."""
    return replace(bus, zenoh_config=resolve_path(base, bus.zenoh_config), tls_root_ca=resolve_path(base, bus.tls_root_ca),
                   tls_certificate=resolve_path(base, bus.tls_certificate),
                   tls_private_key=resolve_path(base, bus.tls_private_key))
