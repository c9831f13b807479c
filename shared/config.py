"""Configuration dataclasses of the daemons; loaded once at start-up from YAML and passed down."""

from __future__ import annotations

from dataclasses import dataclass, field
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
    here are applied on top of it when they are non-empty.
    """

    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    zenoh_config: str | None = None
    lease_ms: int = bounded(2000, 200, 60000)


@dataclass(frozen=True)
class ClockConfig:
    speed: float = bounded(1.0, 0.01, 100.0)
    epoch: float = bounded(0.0, 0.0, 1.0e11)


@dataclass(frozen=True)
class TrackerConfig:
    """Constant-velocity Kalman tracker in the camera frame."""

    accel_std: float = bounded(3.0, 0.01, 50.0)  # m/s^2, white-acceleration process noise: people turn
    meas_std: float = bounded(0.15, 0.001, 10.0)  # m, used when a detection has no covariance
    gate_chi2: float = bounded(16.27, 1.0, 1000.0)  # 99.9 % of chi-square with 3 dof
    min_hits: int = bounded(3, 1, 100)
    max_coast_s: float = bounded(1.0, 0.0, 30.0)
    tentative_max_misses: int = bounded(2, 1, 100)


@dataclass(frozen=True)
class SourceConfig:
    kind: Literal["simulated"] = "simulated"
    scenario: str = str(DEMO_SCENARIO)
    seed: int = 1


@dataclass(frozen=True)
class AgentConfig:
    site: str = "demo"
    camera: str = "cam1"
    bus: BusConfig = field(default_factory=lambda: BusConfig(connect=[DEFAULT_ENDPOINT]))
    clock: ClockConfig = field(default_factory=ClockConfig)
    source: SourceConfig = field(default_factory=SourceConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    publish_coasting_s: float = bounded(0.8, 0.0, 30.0)

    def __post_init__(self) -> None:
        check_name("site", self.site)
        check_name("camera", self.camera)


@dataclass(frozen=True)
class PoseConfig:
    """A surveyed pose of an agent's camera relative to the ego camera: X_agent = R(rpy) X_ego + t."""

    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    t: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ForecasterConfig:
    kind: Literal["constant_velocity", "lstm"] = "constant_velocity"
    model: str | None = None
    n_samples: int = bounded(50, 1, 1000)
    threads: int = bounded(2, 1, 64)
    seed: int = 7


@dataclass(frozen=True)
class FusionConfig:
    gate_m: float = bounded(1.0, 0.05, 20.0)  # association gate in the ego ground plane
    max_age_s: float = bounded(2.0, 0.0, 60.0)  # forecast tracks last seen at most this long ago


@dataclass(frozen=True)
class RecordingConfig:
    enabled: bool = True
    dir: str = "recordings"
    rotate_mb: float = bounded(256.0, 0.01, 1.0e6)
    rotate_s: float = bounded(3600.0, 1.0, 1.0e7)
    chunk_kb: int = bounded(256, 1, 1 << 20)
    flush_s: float = bounded(1.0, 0.05, 3600.0)  # a SIGKILL loses at most this much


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
    max_wait_s: float = bounded(0.25, 0.0, 10.0)  # forecast a tick at most this long after it, late agents or not
    state_dir: str = "state"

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


def _resolve(base: Path, value: str | None) -> str | None:
    """Relative paths in a config file are relative to that file's folder."""
    if value is None:
        return None
    p = Path(value)
    return str(p if p.is_absolute() else (base / p).resolve())


def load_agent_config(path: str | Path) -> AgentConfig:
    data = read_yaml(path)
    cfg = load_dataclass(AgentConfig, data, path)
    base = Path(path).resolve().parent
    src = cfg.source
    scenario = _resolve(base, src.scenario) if "source" in data and "scenario" in data["source"] else src.scenario
    return AgentConfig(**{**cfg.__dict__, "source": SourceConfig(src.kind, scenario or src.scenario, src.seed)})


def load_ego_config(path: str | Path) -> EgoConfig:
    data = read_yaml(path)
    cfg = load_dataclass(EgoConfig, data, path)
    base = Path(path).resolve().parent
    f = cfg.forecaster
    r = cfg.recording
    updates = {
        "poses_from_scenario": _resolve(base, cfg.poses_from_scenario),
        "recording": RecordingConfig(r.enabled, str(_resolve(base, r.dir)), r.rotate_mb, r.rotate_s, r.chunk_kb, r.flush_s),
        "state_dir": str(_resolve(base, cfg.state_dir)),
        "forecaster": ForecasterConfig(f.kind, _resolve(base, f.model), f.n_samples, f.threads, f.seed),
    }
    if cfg.forecaster.kind == "lstm" and f.model is not None and not Path(str(updates["forecaster"].model)).exists():  # type: ignore[union-attr]
        raise ConfigError(f"{path}: forecaster.model: file {f.model} does not exist")
    return EgoConfig(**{**cfg.__dict__, **updates})
