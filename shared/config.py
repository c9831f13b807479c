"""Configuration shared by the daemons (bus, clock) and the ego's configuration; loaded once at start-up
from YAML and passed down. The agent's own configuration is `agent.config`."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from shared.config_loader import bounded, load_dataclass, read_yaml
from shared.errors import ConfigError
from shared.keys import check_name
from shared.paths import PROJECT_ROOT

CONFIG_DIR = PROJECT_ROOT / "configs"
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
class PoseConfig:
    """A surveyed pose of an agent's camera relative to the ego camera: X_agent = R(rpy) X_ego + t."""

    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    t: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ForecasterConfig:
    kind: Literal["constant_velocity", "lstm"] = "lstm"
    model: str | None = None
    n_samples: int = bounded(50, 1, 1000)
    threads: int = bounded(2, 1, 64)
    seed: int = 7


@dataclass(frozen=True)
class FusionConfig:
    gate_m: float = bounded(1.0, 0.05, 20.0)  # association gate in the ego ground plane
    max_age_s: float = bounded(2.0, 0.0, 60.0)  # forecast tracks last seen at most this long ago
    # add the uncertainty of the fused state (tracker covariance, pose uncertainty) to the forecast covariance
    state_uncertainty: bool = True


@dataclass(frozen=True)
class PoseRecoveryConfig:
    """Recovering other cameras' poses from shared features, and the bounds an estimate must pass."""

    enabled: bool = True
    method: Literal["auto", "rigid3d", "pnp", "essential", "paper"] = "auto"
    min_inliers: int = bounded(15, 3, 100000)
    max_rotation_sigma_deg: float = bounded(1.0, 0.001, 90.0)
    max_translation_sigma_m: float = bounded(0.10, 0.0001, 100.0)
    require_metric: bool = True  # a pose without metric scale cannot place a pedestrian
    retry_s: float = bounded(5.0, 0.1, 3600.0)
    query_timeout_s: float = bounded(3.0, 0.1, 60.0)


@dataclass(frozen=True)
class RecordingConfig:
    enabled: bool = True
    dir: str = "recordings"
    rotate_mb: float = bounded(256.0, 0.01, 1.0e6)
    rotate_s: float = bounded(3600.0, 1.0, 1.0e7)
    chunk_kb: int = bounded(256, 1, 1 << 20)
    flush_s: float = bounded(1.0, 0.05, 3600.0)  # a SIGKILL loses at most this much


@dataclass(frozen=True)
class BudgetConfig:
    """The ego's time budget per tick (ego/budget.py). When fusion, the forecasts and their output would take
    longer than `tick_budget_ms` (wall time), the ego first lowers the MC samples per pedestrian down to
    `min_samples`, then forecasts only the pedestrians hidden from the ego camera and nearest to it first
    (at least `min_tracks`), and says so in its health, instead of falling behind the 0.4 s grid."""

    enabled: bool = True
    tick_budget_ms: float = bounded(250.0, 1.0, 60000.0)
    min_samples: int = bounded(10, 1, 1000)
    min_tracks: int = bounded(8, 0, 1024)


@dataclass(frozen=True)
class EgoConfig:
    site: str = "demo"
    name: str = "ego1"
    camera: str = "cam2"
    agents: list[str] = field(default_factory=lambda: ["cam1", "cam2"])
    poses: dict[str, PoseConfig] = field(default_factory=dict)
    poses_from_scenario: str | None = None
    ground_pitch_down_deg: float = bounded(0.0, -89.0, 89.0)
    bus: BusConfig = field(default_factory=lambda: BusConfig(listen=[DEFAULT_ENDPOINT]))
    clock: ClockConfig = field(default_factory=ClockConfig)
    forecaster: ForecasterConfig = field(default_factory=ForecasterConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    pose_recovery: PoseRecoveryConfig = field(default_factory=PoseRecoveryConfig)
    max_wait_s: float = bounded(0.25, 0.0, 10.0)  # forecast a tick at most this long after it, late agents or not
    state_dir: str = "state"
    budget: BudgetConfig = field(default_factory=BudgetConfig)

    def __post_init__(self) -> None:
        check_name("site", self.site)
        check_name("ego", self.name)
        for a in self.agents:
            check_name("agent", a)
        if self.camera not in self.agents:
            raise ValueError(f"field 'camera': {self.camera!r} must be one of agents {self.agents}")
        for a in self.poses:
            if a not in self.agents:
                raise ValueError(f"field 'poses': {a!r} is not one of agents {self.agents}")


def resolve_path(base: Path, value: str | None) -> str | None:
    """Relative paths in a config file are relative to that file's folder."""
    if value is None:
        return None
    p = Path(value)
    return str(p if p.is_absolute() else (base / p).resolve())


def resolve_bus(base: Path, bus: BusConfig) -> BusConfig:
    """The bus's file names (Zenoh config, TLS files) relative to the config file's folder."""
    return replace(bus, zenoh_config=resolve_path(base, bus.zenoh_config), tls_root_ca=resolve_path(base, bus.tls_root_ca),
                   tls_certificate=resolve_path(base, bus.tls_certificate),
                   tls_private_key=resolve_path(base, bus.tls_private_key))


def load_ego_config(path: str | Path) -> EgoConfig:
    data = read_yaml(path)
    cfg = load_dataclass(EgoConfig, data, path)
    base = Path(path).resolve().parent
    f = cfg.forecaster
    r = cfg.recording
    updates = {
        "poses_from_scenario": resolve_path(base, cfg.poses_from_scenario),
        "recording": RecordingConfig(r.enabled, str(resolve_path(base, r.dir)), r.rotate_mb, r.rotate_s, r.chunk_kb, r.flush_s),
        "state_dir": str(resolve_path(base, cfg.state_dir)),
        "forecaster": ForecasterConfig(f.kind, resolve_path(base, f.model), f.n_samples, f.threads, f.seed),
        "bus": resolve_bus(base, cfg.bus),
    }
    if cfg.forecaster.kind == "lstm" and f.model is not None and not Path(str(updates["forecaster"].model)).exists():  # type: ignore[union-attr]
        raise ConfigError(f"{path}: forecaster.model: file {f.model} does not exist")
    return EgoConfig(**{**cfg.__dict__, **updates})
