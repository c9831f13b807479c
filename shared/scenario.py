"""The simulated world: cameras, occluding walls and pedestrians on a ground plane (a YAML scenario file).

World frame: X, Y on the ground (metres), Z up. A camera's pose is its position (x, y, height) and a yaw
(heading of the optical axis, degrees counter-clockwise from +X) and a downward pitch. Camera frames follow
OpenCV (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from shared.config_loader import bounded, load_file
from shared.errors import ConfigError
from shared.keys import check_name


@dataclass(frozen=True)
class Intrinsics:
    fx: float = bounded(525.0, 1.0, 1.0e5)
    fy: float = bounded(525.0, 1.0, 1.0e5)
    cx: float = 319.5
    cy: float = 239.5
    width: int = bounded(640, 16, 16384)
    height: int = bounded(480, 16, 16384)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Turn:
    """The camera is turned (bumped) at scenario time `at_s`: its yaw grows by `yaw_deg` (counter-clockwise
    seen from above, as `yaw_deg`) and its downward pitch by `pitch_down_deg`, and stays so. Its detections
    follow the new pose; its served features (computed once, at the agent's start) do not."""

    at_s: float = bounded(30.0, 0.0, 1.0e9)
    yaw_deg: float = bounded(0.0, -180.0, 180.0)
    pitch_down_deg: float = bounded(0.0, -89.0, 89.0)


@dataclass(frozen=True)
class SimCamera:
    name: str
    position: tuple[float, float, float]
    yaw_deg: float = 0.0
    pitch_down_deg: float = bounded(0.0, -89.0, 89.0)
    intrinsics: Intrinsics = field(default_factory=Intrinsics)
    max_range_m: float = bounded(12.0, 0.1, 1000.0)
    fps: float = bounded(10.0, 0.5, 120.0)
    depth_noise_a: float = bounded(0.01, 0.0, 10.0)  # sigma_z = a + b z^2 (m), the Kinect-like growth
    depth_noise_b: float = bounded(0.0015, 0.0, 10.0)
    pixel_noise: float = bounded(1.0, 0.0, 100.0)  # px, lateral detection noise
    miss_prob: float = bounded(0.05, 0.0, 1.0)
    false_positive_rate: float = bounded(0.02, 0.0, 100.0)  # expected false detections per frame
    turn: Turn | None = None  # a simulated bump: the camera's pose changes once, mid-run

    def __post_init__(self) -> None:
        check_name("camera", self.name)
        if self.turn is not None and not -89.0 <= self.pitch_down_deg + self.turn.pitch_down_deg <= 89.0:
            raise ValueError(f"field 'turn': pitch_down_deg {self.pitch_down_deg} + turn.pitch_down_deg "
                             f"{self.turn.pitch_down_deg} must stay in [-89, 89]")

    def at(self, t: float) -> SimCamera:
        """The camera as it is at scenario time t (s): turned by `turn` from `turn.at_s` on, else itself."""
        if self.turn is None or t < self.turn.at_s:
            return self
        return replace(self, yaw_deg=self.yaw_deg + self.turn.yaw_deg,
                       pitch_down_deg=self.pitch_down_deg + self.turn.pitch_down_deg, turn=None)


@dataclass(frozen=True)
class Walker:
    """Walks the closed loop through its waypoints (corners rounded) at `speed`, forever, from `start_s`."""

    waypoints: list[tuple[float, float]]
    speed: float = bounded(1.2, 0.05, 5.0)
    start_s: float = 0.0

    def __post_init__(self) -> None:
        if len(self.waypoints) < 2:
            raise ValueError("walker needs at least 2 waypoints")


@dataclass(frozen=True)
class EthUcySource:
    """Pedestrians taken from an ETH/UCY annotation file, placed in the world by a rotation and offset."""

    file: str
    offset: tuple[float, float] = (0.0, 0.0)
    rotation_deg: float = 0.0
    start_frame: float | None = None
    max_pedestrians: int = bounded(20, 1, 10000)


@dataclass(frozen=True)
class Box:
    """Render-only clutter standing on the ground (centre x, y; size along its own axes; yaw): it gives the
    rendered images texture and structure, and is lower than the tracked point, so it hides nobody."""

    center: tuple[float, float]
    size: tuple[float, float, float] = (0.8, 0.8, 0.6)
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class Scenario:
    site: str = "demo"
    cameras: list[SimCamera] = field(default_factory=list)
    walls: list[tuple[float, float, float, float]] = field(default_factory=list)
    wall_height_m: float = bounded(2.2, 0.1, 50.0)
    boxes: list[Box] = field(default_factory=list)
    walkers: list[Walker] = field(default_factory=list)
    eth_ucy: EthUcySource | None = None
    target_height_m: float = bounded(1.0, 0.0, 3.0)  # the tracked point: a person's centre of mass

    def __post_init__(self) -> None:
        names = [c.name for c in self.cameras]
        if len(names) < 2:
            raise ValueError("field 'cameras': a scenario needs at least two cameras")
        if len(set(names)) != len(names):
            raise ValueError("field 'cameras': camera names must be unique")

    def camera(self, name: str) -> SimCamera:
        for c in self.cameras:
            if c.name == name:
                return c
        raise ConfigError(f"scenario has no camera {name!r} (cameras: {[c.name for c in self.cameras]})")


def load_scenario(path: str | Path) -> Scenario:
    scenario = load_file(Scenario, path)
    src = scenario.eth_ucy
    if src is not None and not Path(src.file).is_absolute():
        resolved = str((Path(path).resolve().parent / src.file).resolve())
        scenario = replace(scenario, eth_ucy=replace(src, file=resolved))
    return scenario


def camera_rotation(cam: SimCamera) -> np.ndarray:
    """R_world_camera: columns are the camera's x (right), y (down), z (forward) axes in the world."""
    yaw, pitch = np.radians(cam.yaw_deg), np.radians(cam.pitch_down_deg)
    z = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)])
    x = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def world_to_camera(cam: SimCamera, points: np.ndarray) -> np.ndarray:
    """(N, 3) world points -> (N, 3) camera-frame points."""
    return (np.asarray(points, dtype=float) - np.asarray(cam.position)) @ camera_rotation(cam)


def relative_pose(reference: SimCamera, other: SimCamera) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) with X_other = R X_reference + t: the true pose the registry should recover."""
    R_wr, R_wo = camera_rotation(reference), camera_rotation(other)
    R = R_wo.T @ R_wr
    t = R_wo.T @ (np.asarray(reference.position) - np.asarray(other.position))
    return R, t
