"""The ego's configuration: dataclasses loaded once at start-up from YAML (`load_ego_config`) and passed down.

What the agent shares with it (bus, clock, recording) is in shared/config.py; which forecaster kinds are valid
comes from the forecaster registry (ego/forecast/registry.py), so a new kind is added there only.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from ego.forecast.registry import FORECASTERS
from ego.pose.track_config import TrackPoseConfig
from shared.config import (
    DEFAULT_ENDPOINT,
    BusConfig,
    ClockConfig,
    RecordingConfig,
    resolve_bus,
    resolve_path,
)
from shared.config_loader import bounded, load_dataclass, one_of, read_yaml
from shared.errors import ConfigError
from shared.keys import check_name

# An agent's name goes into health counters (the longest: pose_stored_replaced_<agent>, 21 + name), whose keys
# the Health schema bounds at 64 characters; a longer name would make every Health unencodable.
AGENT_NAME_MAX = 40


@dataclass(frozen=True)
class PoseConfig:
    """A surveyed pose of an agent's camera relative to the ego camera: X_agent = R(rpy) X_ego + t."""

    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    t: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ForecasterConfig:
    """Which forecaster the ego runs: `kind`, a name of the registry; `model`, its file (None: the shipped
    one); `n_samples` MC samples per pedestrian and `threads` the cores a call uses (the LSTM: its pedestrians as
    that many parts at once, `ego.forecast.lstm_runtime.LstmForecaster`); `seed` of the
    per-tick sampling seeds."""

    kind: str = one_of("lstm", FORECASTERS)
    model: str | None = None
    n_samples: int = bounded(50, 1, 1000)
    threads: int = bounded(2, 1, 64)
    seed: int = 7
    # the LSTM runs a call's pedestrians as `threads` parts at once, one thread each (false: one call on
    # `threads` torch intra-op threads, the runtime before 2026-12-18)
    parts: bool = True


@dataclass(frozen=True)
class FusionConfig:
    gate_m: float = bounded(1.0, 0.05, 20.0)  # association gate in the ego ground plane
    # a camera's new sighting joins a track another camera sees at the same tick only if the two agree within
    # their covariances at this probability (chi^2 with 2 degrees of freedom; 1.0 = off, the gate alone)
    consistency_probability: float = bounded(0.9999, 0.5, 1.0)
    max_age_s: float = bounded(2.0, 0.0, 60.0)  # forecast tracks last seen at most this long ago
    # add the uncertainty of the fused state (tracker covariance, pose uncertainty) to the forecast covariance
    state_uncertainty: bool = True
    # with state_uncertainty and the "kalman" window, also add the uncertainty of the smoothed window's velocity
    # (and its correlation with the position), propagated by constant velocity to each forecast step: a velocity
    # error of the observed window moves the forecast by k * 0.4 s times itself at step k
    velocity_uncertainty: bool = True
    # the observed window a forecast starts from: "kalman", every state estimated by a constant-velocity Kalman
    # smoother over the track's fused positions and their covariances (ego/window_smoother.py); or
    # "backward_difference", the fused positions as they are with velocities by backward difference
    window: Literal["kalman", "backward_difference"] = "kalman"
    # m/s^2, the "kalman" window's white-acceleration noise, and its manoeuvre noise: a step whose position the
    # prediction does not explain (squared Mahalanobis distance of the innovation beyond chi^2_2(0.99)), on the
    # second step in a row, gets that white acceleration instead (0 = off). Both chosen by `coop fit-window` on
    # the ETH/UCY train split with 0.07 m of white position noise: within 0.5 % of the best constant-velocity ADE
    # and FDE, the lowest jump of the +4.8 s forecast from one step to the next (0.25 without manoeuvres, the
    # earlier default: about the same ADE, 1.5 % worse FDE, a 48 % larger jump)
    window_accel_std: float = bounded(0.125, 0.01, 50.0)
    window_maneuver_accel_std: float = bounded(0.4, 0.0, 50.0)

    @property
    def maneuver_noise(self) -> float | None:
        """`window_maneuver_accel_std` as the smoother takes it: None when off (0)."""
        return self.window_maneuver_accel_std or None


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
class PoseFromTracksConfig:
    """Poses from co-observed pedestrians (ego/track_pose.py, over ego/pose/from_tracks.py): each tick, the
    ego camera's tracks and each other camera's are fed to a monitor of that pair. A camera without a pose
    is placed by it (registry source `tracks`); a camera with one is checked (a disagreement is counted and
    named in the health status); a camera whose pose stops fitting (bumped) has its tracks withheld from
    fusion until a pose fits again.

    On by default: it adds a pose only where there is none (or where a stored one disagrees, or after a
    bump), never over a configured one, and otherwise only reports; its work per tick is bounded
    (`max_chain_pairs`, `max_estimates_per_tick`, the estimator's own bounds)."""

    enabled: bool = True
    # the position sigma of a track whose batch gives no covariance (the wire's `cov: null`), m: the same
    # default as fusion's (ego/fusion.py observations_from_batch)
    default_std_m: float = bounded(0.3, 0.001, 10.0)
    # at most this many extra pairs (a placed camera, a camera without a pose) are watched to chain a camera
    # that shares no pedestrians with the ego camera; 0: no chaining
    max_chain_pairs: int = bounded(8, 0, 1024)
    # the full estimates (the costly part: ~10 ms for a pair of 5 co-observed pedestrians, ~80 ms at 20) run
    # on average at most this many times per tick: each pair's estimate comes every
    # max(estimator.estimate_every_ticks, ceil(pairs / max_estimates_per_tick)) ticks, the pairs' phases spread
    max_estimates_per_tick: int = bounded(1, 1, 64)
    # the estimator and monitor of one pair (ego/pose/from_tracks.py: windows, gates, acceptance bounds)
    estimator: TrackPoseConfig = field(default_factory=TrackPoseConfig)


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
class CalibrationConfig:
    """The forecast regions the ego publishes (ForecastBatch v2: per forecast and step, the Mahalanobis
    radius holding each of `targets`, ego/region_calibration.py) and their online self-calibration.

    The offline radii come from the model's fit (`<model>.regions.json` beside the model file, `coop
    fit-regions`), or, without one, from the Gaussian itself (chi-square radii). With `enabled`, every
    published forecast is checked by where its pedestrian was seen 1..12 ticks later and the radii are scaled
    by adaptive conformal inference (step `gamma` per check, |log scale| at most `max_log_scale`) so that
    the long-run coverage holds under a change of scene. `regions: false` publishes none (ForecastBatch v1)."""

    regions: bool = True
    enabled: bool = True
    gamma: float = bounded(0.02, 1e-5, 0.5)
    targets: tuple[float, ...] = bounded((0.90, 0.95), 0.05, 0.999)
    max_log_scale: float = bounded(2.3, 0.01, 10.0)

    def __post_init__(self) -> None:
        if not 1 <= len(self.targets) <= 4:
            raise ValueError(f"field 'targets': expected 1 to 4 coverages, got {len(self.targets)}")
        if len(set(self.targets)) != len(self.targets):
            raise ValueError(f"field 'targets': expected distinct coverages, got {list(self.targets)}")


@dataclass(frozen=True)
class FrustumConfig:
    """The view drawn for every camera in the scene channels: horizontal and vertical field of view and the
    range it reaches (the defaults are the demo's cameras: 640 x 480 pixels, f = 525 px, 14 m)."""

    hfov_deg: float = bounded(62.7, 1.0, 179.0)
    vfov_deg: float = bounded(49.1, 1.0, 179.0)
    range_m: float = bounded(14.0, 0.1, 1000.0)


@dataclass(frozen=True)
class EgoRecordingConfig(RecordingConfig):
    """The recording (shared/config.py) and, with `scene`, the Foxglove scene channels beside the coop channels
    (ego/scene/): off unless asked for, as they add to the file and to every tick's work, and `coop
    export-scene` builds them from any recording afterwards."""

    scene: bool = False
    frustum: FrustumConfig = field(default_factory=FrustumConfig)
    # on stop, what still waits in the inbox is validated and recorded for at most this long (systemd's
    # TimeoutStopSec for coop-ego is 20 s); what is left then is counted `unrecorded_at_stop`
    stop_drain_s: float = bounded(10.0, 0.0, 600.0)
    # the ego's recordings in `dir` are kept under this total (None: no bound): before a new file opens, the
    # oldest are removed so that they and one full new file (rotate_mb) fit
    max_total_mb: float | None = bounded(None, 0.01, 1.0e9)
    keep_days: float | None = bounded(None, 0.001, 36500.0)  # recordings older than this are removed
    # a recording or pose state file the disk refused (full, read-only) is tried again this often
    retry_s: float = bounded(5.0, 0.1, 3600.0)

    def __post_init__(self) -> None:
        if self.max_total_mb is not None and self.max_total_mb < self.rotate_mb:
            raise ValueError(f"recording.max_total_mb ({self.max_total_mb}) must be at least recording.rotate_mb "
                             f"({self.rotate_mb}): one file grows to rotate_mb before the next opens")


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
    recording: EgoRecordingConfig = field(default_factory=EgoRecordingConfig)
    pose_recovery: PoseRecoveryConfig = field(default_factory=PoseRecoveryConfig)
    pose_from_tracks: PoseFromTracksConfig = field(default_factory=PoseFromTracksConfig)
    max_wait_s: float = bounded(0.25, 0.0, 10.0)  # forecast a tick at most this long after it, late agents or not
    # what the ego subscribes to: "site", everything under coop/<site>/** (unknown senders and other egos'
    # outputs are counted, and those of its `peer_egos` recorded); "agents", only its configured agents' tracks, so that
    # on a site shared by several egos the bus brings each one its neighbourhood and nothing else
    subscribe: Literal["site", "agents"] = "site"
    # other egos of the site whose outputs (forecasts, poses, health) this ego validates and records; those
    # of any other ego are counted (`rejected_unknown_sender`) and dropped unread
    peer_egos: list[str] = field(default_factory=list)
    state_dir: str = "state"
    budget: BudgetConfig = field(default_factory=BudgetConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)

    def __post_init__(self) -> None:
        check_name("site", self.site)
        check_name("ego", self.name)
        for a in self.agents:
            check_name("agent", a)
            if len(a) > AGENT_NAME_MAX:
                raise ValueError(f"field 'agents': agent name {a!r} is {len(a)} characters, at most {AGENT_NAME_MAX}: "
                                 "the health counters named after an agent (e.g. pose_stored_replaced_<agent>) must "
                                 "fit the Health schema's 64-character keys")
        for e in self.peer_egos:
            check_name("ego", e)
            if e == self.name:
                raise ValueError(f"field 'peer_egos': {e!r} is this ego's own name")
        if self.camera not in self.agents:
            raise ValueError(f"field 'camera': {self.camera!r} must be one of agents {self.agents}")
        for a in self.poses:
            if a not in self.agents:
                raise ValueError(f"field 'poses': {a!r} is not one of agents {self.agents}")


def load_ego_config(path: str | Path) -> EgoConfig:
    """The ego's config from a YAML file, its relative paths resolved against the file's folder; ConfigError
    naming the file, the field and the expectation when it is wrong."""
    data = read_yaml(path)
    cfg = load_dataclass(EgoConfig, data, path)
    base = Path(path).resolve().parent
    r = cfg.recording
    forecaster = replace(cfg.forecaster, model=resolve_path(base, cfg.forecaster.model))  # every other field kept
    updates = {
        "poses_from_scenario": resolve_path(base, cfg.poses_from_scenario),
        "recording": replace(r, dir=str(resolve_path(base, r.dir))),
        "state_dir": str(resolve_path(base, cfg.state_dir)),
        "forecaster": forecaster,
        "bus": resolve_bus(base, cfg.bus),
    }
    if forecaster.model is not None and not Path(forecaster.model).exists():
        raise ConfigError(f"{path}: forecaster.model: file {cfg.forecaster.model} does not exist")
    return EgoConfig(**{**cfg.__dict__, **updates})
