"""What every person detector shares: the `Detections` it returns, the `Detector` protocol the image
pipeline calls, the settings every detector's config has (`DetectorSettings`), and what a factory is given
(`DetectorContext`).

A detector is one module of agent/detect/ holding its settings (a frozen dataclass deriving from
`DetectorSettings`, whose `kind` is a one-value Literal: the name in the YAML's `source.detector.kind`) and
a factory `build(settings, context) -> Detector`; one line in `agent.detect.registry.DETECTORS` makes the
config load, validate and build it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar, Generic, Literal, Protocol, TypeVar

import numpy as np

from agent.ground_mapping import GroundMapping, GroundPlane, PositionFrame
from agent.sources import Frame
from shared.config_loader import bounded
from shared.errors import ConfigError

Anchor = Literal["foot", "head", "centroid"]  # the blob point a mapped detector places


@dataclass(frozen=True)
class Detections:
    """Detections in one frame.

    positions: (M, 3) metres in `frame` ("ground": plane X, Y and 0; "camera": camera-frame x, y, z).
    confidence: (M,) in (0, 1].
    boxes_px: (M, 4) x, y, w, h of each detection's box in full-resolution pixels.
    anchors_px: (M, 2) the (u, v) pixel that was mapped to the position (NaN for depth detections).
    height_m, width_m: (M,) measured person size (NaN where the mapping cannot measure it).
    from_depth: the positions were measured by depth (camera frame), not through a ground mapping: their
      uncertainty is the depth sensor's (see `agent.image_source.depth_covariances`).
    appearance: (M, D) what each person looks like, for telling people apart when they pass close (the
      tracker compares it along a track), or (0, 0) from detectors that do not describe it.
    """

    positions: np.ndarray
    confidence: np.ndarray
    frame: PositionFrame
    boxes_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    anchors_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    height_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    width_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    from_depth: bool = False
    appearance: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    def __len__(self) -> int:
        return int(len(self.positions))

    @staticmethod
    def empty(frame: PositionFrame) -> Detections:
        return Detections(np.zeros((0, 3)), np.zeros(0), frame)


@dataclass(frozen=True)
class PersonSizeLimits:
    """Plausible size of one person, metres; a limit is skipped where the mapping cannot measure it.

    height: head to foot (calibrated camera or depth); width: across the image vertical at the foot;
    area: the blob's area on the ground plane (homography only: the person's image footprint mapped flat).
    """

    min_height_m: float = 1.0
    max_height_m: float = 2.3
    min_width_m: float = 0.2
    max_width_m: float = 1.2
    min_area_m2: float = 0.08
    max_area_m2: float = 2.5

    def __post_init__(self) -> None:
        for lo, hi in (("min_height_m", "max_height_m"), ("min_width_m", "max_width_m"),
                       ("min_area_m2", "max_area_m2")):
            a, b = getattr(self, lo), getattr(self, hi)
            if not (np.isfinite(a) and np.isfinite(b) and 0 <= a < b):
                raise ConfigError(f"person size: need 0 <= {lo} < {hi}, got {lo}={a}, {hi}={b}")

    def accepts(self, height_m: np.ndarray, width_m: np.ndarray, area_m2: np.ndarray) -> np.ndarray:
        """(N,) bool: every measured (non-NaN) size lies within its limits."""
        def within(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
            return np.isnan(x) | ((x >= lo) & (x <= hi))

        return (within(height_m, self.min_height_m, self.max_height_m)
                & within(width_m, self.min_width_m, self.max_width_m)
                & within(area_m2, self.min_area_m2, self.max_area_m2))


class Detector(Protocol):
    """A person detector as the image pipeline uses it: one frame in, its detections out."""

    @property
    def frame(self) -> PositionFrame:
        """The frame of the positions it returns: "ground" (a plane's X, Y, 0) or "camera" (3-D)."""
        ...

    def detect_frame(self, frame: Frame) -> Detections:
        """The people of one frame (colour BGR uint8; depth in metres, NaN = none, where the source has it),
        frames given in time order (detectors may learn their background from them)."""
        ...


@dataclass(frozen=True)
class DetectorSettings:
    """The settings every detector's config has: its `kind` and the person size limits (metres), as
    `source.detector` of an agent's YAML gives them. Each detector's settings derive from this one.

    Class-level facts the source config and factory read (override them in a detector's settings):
    path_fields: the fields naming files, resolved relative to the config file. needs_depth: only sources
    with depth can feed it. places_by_depth: with depth, its positions come from depth (camera frame)
    rather than through a ground mapping.
    """

    kind: str = ""
    min_height_m: float = bounded(1.0, 0.0, 10.0)  # person size limits (metres), where measurable
    max_height_m: float = bounded(2.3, 0.0, 10.0)
    min_width_m: float = bounded(0.2, 0.0, 10.0)
    max_width_m: float = bounded(1.2, 0.0, 10.0)
    min_area_m2: float = bounded(0.08, 0.0, 100.0)
    max_area_m2: float = bounded(2.5, 0.0, 100.0)

    path_fields: ClassVar[tuple[str, ...]] = ()
    needs_depth: ClassVar[bool] = False
    places_by_depth: ClassVar[bool] = False

    def __post_init__(self) -> None:
        for lo, hi in (("min_height_m", "max_height_m"), ("min_width_m", "max_width_m"),
                       ("min_area_m2", "max_area_m2")):
            if not getattr(self, lo) < getattr(self, hi):
                raise ValueError(f"field '{lo}': expected < {hi} ({getattr(self, hi)}), got {getattr(self, lo)}")

    def size_limits(self) -> PersonSizeLimits:
        """The person size limits as the detectors take them."""
        return PersonSizeLimits(self.min_height_m, self.max_height_m, self.min_width_m, self.max_width_m,
                                self.min_area_m2, self.max_area_m2)

    def check_source(self, *, renders_background: bool) -> None:
        """Raise ValueError ("field 'detector.<name>': ...", as the config loader reports it) when a source
        cannot feed this detector as configured. renders_background: the source renders its own empty
        scene (simulated). The base has nothing to check."""


@dataclass(frozen=True)
class DetectorContext:
    """What a detector factory knows of the camera and its source.

    k: (3, 3) intrinsics, or None when unknown. has_depth: frames come with depth registered to colour.
    plane: the ground plane in the camera frame (its `up` orients heights). mapping: pixels -> positions
    on the ground (None when the camera cannot be mapped). anchor: the blob point a mapped detector places
    ("foot", "head", "centroid"). background_image, background_depth: the empty scene where the source
    knows it (simulated sources), else None. first_frame: a frame of the source's view, or None (live
    sources); called at most once, and only by detectors that judge the view.
    """

    plane: GroundPlane
    k: np.ndarray | None = None
    has_depth: bool = False
    mapping: GroundMapping | None = None
    anchor: Anchor = "foot"
    background_image: np.ndarray | None = None
    background_depth: np.ndarray | None = None
    first_frame: Callable[[], Frame | None] = lambda: None


S = TypeVar("S", bound=DetectorSettings)


@dataclass(frozen=True)
class DetectorKind(Generic[S]):
    """One row of the detector registry: the settings type the YAML is loaded into, and the factory."""

    settings: type[S]
    build: Callable[[S, DetectorContext], Detector]
