"""The agent's configuration: where its detections come from (`SourceConfig`, with the detector's settings
chosen by `source.detector.kind` from `agent.detect.registry`), its tracker, and the bus and clock
(`shared.config`); loaded once at start-up from YAML (`load_agent_config`) and passed down."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from agent.detect.base import DetectorSettings
from agent.detect.registry import SETTINGS, resolve
from shared.config import DEFAULT_ENDPOINT, DEMO_SCENARIO, BusConfig, ClockConfig, resolve_bus, resolve_path
from shared.config_loader import bounded, load_dataclass, read_yaml, tagged
from shared.features import DEFAULT_N_FEATURES
from shared.keys import check_name


@dataclass(frozen=True)
class TrackerConfig:
    """Constant-velocity Kalman tracker in the camera frame."""

    accel_std: float = bounded(3.0, 0.01, 50.0)  # m/s^2, white-acceleration process noise: people turn
    meas_std: float = bounded(0.15, 0.001, 10.0)  # m, used when a detection has no covariance
    gate_chi2: float = bounded(16.27, 1.0, 1000.0)  # 99.9 % of chi-square with 3 dof
    min_hits: int = bounded(3, 1, 100)
    max_coast_s: float = bounded(1.0, 0.0, 30.0)
    tentative_max_misses: int = bounded(2, 1, 100)
    appearance_weight: float = bounded(0.0, 0.0, 100.0)  # cost of looking different (0: position only)
    appearance_scale: float = bounded(20.0, 0.01, 1000.0)  # descriptor distance that costs one weight
    appearance_memory: float = bounded(0.9, 0.0, 1.0)  # a track's descriptor: running mean, this much old


SourceKind = Literal["simulated", "simulated_images", "video", "images", "tum_rgbd"]
_TIMESTAMP_MODES = {
    "video": ("auto", "container", "fps", "wallclock"),
    "images": ("auto", "names", "fps"),
    "tum_rgbd": ("auto",),
    "simulated": ("auto",),
    "simulated_images": ("auto",),
}


@dataclass(frozen=True)
class SourceConfig:
    """Where an agent's detections come from, and (for image sources) how frames become positions.

    kind: "simulated": the simulator's noisy 3-D detections (no images); "simulated_images": the
      simulator's rendered RGB-D frames through a detector (the whole image pipeline); "video": an OpenCV
      VideoCapture `path` (file, device index "0", stream URL); "images": a folder of images; "tum_rgbd": a
      TUM RGB-D folder (rgb/, depth/, rgb.txt, depth.txt).
    scenario, seed: the simulated scene (simulated kinds).
    path: the video / folder (relative to the config file unless a device index or URL).
    fps: the frame rate for sources without timestamps (images not named by time, videos with
      `timestamps: fps`); timestamps: how frame times are found (see agent/sources.py).
    loop: play a recording again from its start when it ends (else the agent publishes nothing more).
    depth_scale: tum_rgbd depth PNG values per metre (5000 for TUM, 1000 for `coop render-footage`).
    detector: the person detector of image sources and its settings, chosen by its `kind` (the keys of
      `agent.detect.registry.DETECTORS`, or "auto": depth where the source has depth, else background).
    homography, homography_order: a ground-plane homography file (pixels -> ground metres) and the pixel
      order its matrix takes: "uv" (column, row) or "rowcol" (the ETH/UCY H.txt convention).
    anchor: the image point of a blob that is mapped: "foot" (for a homography fit to the ground) or "head"
      (for one fit at head height, as ETH/UCY annotations are), "centroid".
    intrinsics (fx, fy, cx, cy, pixels), distortion (OpenCV k1 k2 p1 p2 [k3]): the camera; with
      camera_height_m (and pitch/roll), pixel rays meet the ground plane in the camera frame.
    frame: what the agent publishes: "camera" (3-D, OpenCV camera frame: from depth, or from the
      calibrated camera over the ground) or "ground" (the homography's plane, Z = 0: colour cameras
      with a homography; simulated_images: the scenario's world ground). Unset: "ground" for a colour
      camera with a homography and no calibration, else "camera".
    position_std_m: std (m) added in every direction to a detection's covariance: where in the body the
      detected point falls. pixel_std_px: the detected point's pixel noise, propagated through the
      mapping. depth_noise_a, depth_noise_b: the depth sensor's sigma = a + b z^2 (m) (simulated_images
      uses its camera's).
    surface_to_centre_m: depth detections see the body's near surface: moved this far away from the
      camera (horizontally) to the body's centre; unset = 0.1 m (simulated_images: its cylinders' 0.22 m).
    foot_to_centre_m: foot points are moved this far away from the camera on the ground, towards the
      body's centre; unset = 0 (the blob's foot point, a mean over its lowest rows, is about central).
    min_separation_m: detections horizontally nearer than this are one person (merged): 0 turns it off.
    orb_features: the most ORB keypoints of the features the agent serves the pose registry (README "Relative
      pose between two cameras": fewer make the pose estimate faster, more help weakly textured views).
    """

    kind: SourceKind = "simulated"
    scenario: str = str(DEMO_SCENARIO)
    seed: int = 1
    path: str | None = None
    fps: float | None = bounded(None, 0.01, 1000.0)
    timestamps: Literal["auto", "container", "fps", "wallclock", "names"] = "auto"
    loop: bool = False
    depth_scale: float = bounded(5000.0, 1.0e-6, 1.0e9)
    detector: DetectorSettings = tagged(SETTINGS, default="auto")
    homography: str | None = None
    homography_order: Literal["uv", "rowcol"] = "uv"
    anchor: Literal["foot", "head", "centroid"] = "foot"
    intrinsics: tuple[float, float, float, float] | None = None
    distortion: list[float] = field(default_factory=list)
    camera_height_m: float | None = bounded(None, 0.01, 1000.0)
    camera_pitch_down_deg: float = bounded(0.0, -89.0, 89.0)
    camera_roll_deg: float = bounded(0.0, -89.0, 89.0)
    frame: Literal["camera", "ground"] | None = None
    position_std_m: float = bounded(0.1, 0.001, 10.0)
    pixel_std_px: float = bounded(2.0, 0.0, 100.0)
    depth_noise_a: float = bounded(0.01, 0.0, 10.0)
    depth_noise_b: float = bounded(0.0015, 0.0, 10.0)
    surface_to_centre_m: float | None = bounded(None, 0.0, 2.0)
    foot_to_centre_m: float | None = bounded(None, 0.0, 2.0)
    min_separation_m: float = bounded(0.4, 0.0, 5.0)
    orb_features: int = bounded(DEFAULT_N_FEATURES, 20, 10_000)

    def __post_init__(self) -> None:
        kind = self.kind
        if kind in ("video", "images", "tum_rgbd") and not self.path:
            raise ValueError(f"field 'path': kind {kind!r} needs the path of its "
                             + ("video (file, device index or URL)" if kind == "video" else "folder"))
        if self.timestamps not in _TIMESTAMP_MODES[kind]:
            raise ValueError(f"field 'timestamps': for kind {kind!r} expected one of "
                             f"{list(_TIMESTAMP_MODES[kind])}, got {self.timestamps!r}")
        if self.timestamps == "fps" and self.fps is None:
            raise ValueError("field 'fps': timestamps 'fps' needs a frame rate")
        if self.intrinsics is not None and not (self.intrinsics[0] > 0 and self.intrinsics[1] > 0):
            raise ValueError(f"field 'intrinsics': expected [fx, fy, cx, cy] with fx, fy > 0, got "
                             f"{list(self.intrinsics)}")
        if self.distortion and len(self.distortion) not in (4, 5, 8, 12, 14):
            raise ValueError(f"field 'distortion': expected 4, 5, 8, 12 or 14 OpenCV coefficients, got "
                             f"{len(self.distortion)}")
        if kind == "simulated":
            return
        det = self.detector_settings
        if det.needs_depth and not self.has_depth:
            raise ValueError(f"field 'detector.kind': {det.kind!r} needs a source with depth (simulated_images, "
                             f"tum_rgbd), not {kind!r}")
        if kind == "tum_rgbd" and self.intrinsics is None and self.uses_depth:
            raise ValueError("field 'intrinsics': a tum_rgbd source placing people by depth needs [fx, fy, cx, cy]")
        det.check_source(renders_background=kind == "simulated_images")
        if self.frame == "ground" and self.homography is None and kind != "simulated_images":
            raise ValueError("field 'frame': 'ground' needs a 'homography' (image -> ground plane)")
        if self.frame == "ground" and self.uses_depth:
            raise ValueError("field 'frame': 'ground' positions come from a homography: use detector.kind "
                             "'background' with it, or publish 'camera' from depth")
        if self.frame == "camera" and not (self.uses_depth or self.calibrated):
            raise ValueError("field 'frame': 'camera' needs depth (simulated_images, tum_rgbd) or a calibrated "
                             "camera over the ground (intrinsics and camera_height_m)")
        if not (self.uses_depth or self.calibrated or self.homography is not None):
            raise ValueError(f"kind {kind!r}: no way to place people in metres: give a 'homography' (publishes "
                             "the ground frame), or intrinsics and camera_height_m (camera frame)")

    @property
    def has_depth(self) -> bool:
        """The source's frames come with depth."""
        return self.kind in ("simulated_images", "tum_rgbd")

    @property
    def detector_settings(self) -> DetectorSettings:
        """The settings of the detector that runs: `detector` with "auto" resolved (depth where the source
        has depth, else background)."""
        return resolve(self.detector, self.has_depth)

    @property
    def detector_kind(self) -> str:
        """The detector that runs ("auto" resolved): a key of `agent.detect.registry.DETECTORS`."""
        return self.detector_settings.kind

    @property
    def uses_depth(self) -> bool:
        """Positions come from depth (depth detector, or DNN boxes with depth) rather than a ground mapping."""
        return self.has_depth and self.detector_settings.places_by_depth

    @property
    def calibrated(self) -> bool:
        """The camera's intrinsics and pose over the ground are known (pixel rays -> ground, camera frame)."""
        return self.kind == "simulated_images" or (self.intrinsics is not None and self.camera_height_m is not None)

    @property
    def published_frame(self) -> Literal["camera", "ground"]:
        """The frame the agent's positions are in (see `frame`)."""
        if self.frame is not None:
            return self.frame
        if self.kind != "simulated" and self.homography is not None and not (self.uses_depth or self.calibrated):
            return "ground"
        return "camera"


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


def load_agent_config(path: str | Path) -> AgentConfig:
    """The agent config of a YAML file, file names in it made absolute (relative to the file's folder; a
    video device index or stream URL stays as it is). Raises ConfigError naming the file and field."""
    data = read_yaml(path)
    cfg = load_dataclass(AgentConfig, data, path)
    base = Path(path).resolve().parent
    src = cfg.source
    given = data.get("source") or {}
    scenario = resolve_path(base, src.scenario) if "scenario" in given else src.scenario
    # a video path may be a device index or a stream URL: only file paths are resolved
    video_spec = src.kind == "video" and src.path is not None and (src.path.strip().isdigit() or "://" in src.path)
    det = src.detector
    paths: dict[str, Any] = {name: resolve_path(base, getattr(det, name)) for name in det.path_fields}
    det = replace(det, **paths)
    src = replace(src, scenario=scenario or src.scenario,
                  path=src.path if video_spec else resolve_path(base, src.path),
                  homography=resolve_path(base, src.homography), detector=det)
    return AgentConfig(**{**cfg.__dict__, "source": src, "bus": resolve_bus(base, cfg.bus)})
