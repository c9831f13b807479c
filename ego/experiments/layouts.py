"""The experiments' simulated worlds: camera placements and occlusion layouts with real ETH/UCY motion.

World frame as in `shared.scenario`: X, Y on the ground (m), Z up, yaw counter-clockwise from +X.

Pedestrian motion comes from the held-out part of the ETH/UCY test scenes: the frames of each test file
from the first frame of its `*_val.txt` part on (the last ~20 % by time), which the shipped forecasters,
fitted on every source's train split, were not fitted on (the default LSTM used the val part for early stopping
and covariance calibration). Two uses:

* `Segment`s: one pedestrian's `steps` consecutive annotations, placed one after the other in time (a slot
  each) and, by a rotation and a shift, where two cameras both see its first `view_steps` steps;
* crowd slices (`crowd_source`): a time window of a whole scene, every pedestrian in it, placed in front of
  the cameras of an occlusion layout.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ego.training.eth_ucy import FOLDS, read_annotations
from shared.errors import ConfigError
from shared.scenario import Box, EthUcySource, Intrinsics, Scenario, SimCamera, world_to_camera

TEST_FILES = {
    "eth": ("biwi_eth",),
    "hotel": ("biwi_hotel",),
    "univ": ("students001", "students003"),
    "zara1": ("crowds_zara01",),
    "zara2": ("crowds_zara02",),
}
FRAMES_PER_STEP = 10.0  # ETH/UCY: 10 frame ids are one 0.4 s step
# A depth camera of the RealSense D435 class: 640x480, about 70 degrees horizontal field of view.
WIDE = Intrinsics(fx=460.0, fy=460.0, cx=319.5, cy=239.5, width=640, height=480)
CAMERA_HEIGHT_M = 1.5


@dataclass(frozen=True)
class Segment:
    """`positions` (steps, 2) m of one pedestrian in its scene's own frame, every 0.4 s."""

    scene: str
    source: str
    ped_id: int
    first_frame: float
    positions: np.ndarray


def held_out_rows(root: Path, scene: str) -> list[tuple[str, np.ndarray]]:
    """(source stem, rows `frame ped x y`) of the held-out part of each test file of `scene`."""
    out = []
    for stem in TEST_FILES[scene]:
        rows = read_annotations(root / scene / "test" / f"{stem}.txt")
        val = next((root / f / "val" / f"{stem}_val.txt" for f in FOLDS if (root / f / "val" / f"{stem}_val.txt").is_file()), None)
        if val is None:
            raise ConfigError(f"{root}: no '{stem}_val.txt' in any fold's val folder (needed to find the held-out part)")
        first = float(read_annotations(val)[:, 0].min())
        out.append((stem, rows[rows[:, 0] >= first]))
    return out


def select_segments(
    root: Path, n: int, steps: int, seed: int, view_steps: int = 12, min_path_m: float = 1.5, max_path_m: float = 8.0
) -> list[Segment]:
    """`n` segments of `steps` annotations, taken in turn from eth, hotel, univ, zara1, zara2 (seeded).

    A pedestrian qualifies if it is annotated on `steps` consecutive steps and walks between `min_path_m`
    and `max_path_m` during the first `view_steps` (it moves, and stays in a camera's view)."""
    rng = np.random.default_rng(seed)
    pools: dict[str, list[Segment]] = {}
    for scene in TEST_FILES:
        pool = []
        for stem, rows in held_out_rows(root, scene):
            for pid in np.unique(rows[:, 1]):
                r = rows[rows[:, 1] == pid]
                r = r[np.argsort(r[:, 0])]
                if len(r) < steps or not np.allclose(np.diff(r[:steps, 0]), FRAMES_PER_STEP):
                    continue
                xy = r[:steps, 2:4]
                path = float(np.linalg.norm(np.diff(xy[:view_steps], axis=0), axis=1).sum())
                if min_path_m <= path <= max_path_m:
                    pool.append(Segment(scene, stem, int(pid), float(r[0, 0]), xy.copy()))
        pools[scene] = [pool[i] for i in rng.permutation(len(pool))]
    out: list[Segment] = []
    while len(out) < n and any(pools.values()):
        for scene in TEST_FILES:
            if pools[scene] and len(out) < n:
                out.append(pools[scene].pop())
    if len(out) < n:
        raise ConfigError(f"{root}: only {len(out)} ETH/UCY test pedestrians qualify, {n} requested")
    return out


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def blocked(scenario: Scenario, cam: SimCamera, xy: np.ndarray) -> bool:
    """Whether a wall crosses the ground line from the camera to `xy` (2,) m."""
    c = np.asarray(cam.position[:2], dtype=float)
    for w in scenario.walls:
        a, b = np.array(w[:2]), np.array(w[2:])
        if _cross(a, b, c) * _cross(a, b, xy) < 0 and _cross(c, xy, a) * _cross(c, xy, b) < 0:
            return True
    return False


def sees(scenario: Scenario, cam: SimCamera, xy: np.ndarray, margin_px: float = 30.0, range_frac: float = 0.85) -> np.ndarray:
    """(N,) whether camera `cam` sees the tracked point of pedestrians at ground positions `xy` (N, 2) m:
    inside the image by `margin_px`, within `range_frac` of its range, no wall in between."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    world = np.column_stack([xy, np.full(len(xy), scenario.target_height_m)])
    X = world_to_camera(cam, world)
    k = cam.intrinsics
    z = np.maximum(X[:, 2], 1e-6)
    u, v = k.fx * X[:, 0] / z + k.cx, k.fy * X[:, 1] / z + k.cy
    ok = (X[:, 2] > 0.5) & (np.linalg.norm(X, axis=1) <= range_frac * cam.max_range_m)
    ok &= (u >= margin_px) & (u < k.width - margin_px) & (v >= margin_px) & (v < k.height - margin_px)
    return ok & np.array([not blocked(scenario, cam, p) for p in xy])


def overlap_point(scenario: Scenario, a: SimCamera, b: SimCamera) -> np.ndarray:
    """A ground point (2,) m both cameras see, on the bisector of their viewing directions, 4-9 m out."""
    mid = (np.asarray(a.position[:2]) + np.asarray(b.position[:2])) / 2
    d = np.sum([[np.cos(np.radians(c.yaw_deg)), np.sin(np.radians(c.yaw_deg))] for c in (a, b)], axis=0)
    d = d / max(float(np.linalg.norm(d)), 1e-9)
    for dist in (6.0, 5.0, 7.0, 4.0, 8.0, 9.0, 3.0):
        p = mid + dist * d
        if sees(scenario, a, p)[0] and sees(scenario, b, p)[0]:
            return p
    raise ConfigError(f"cameras {a.name} and {b.name} share no view 3-9 m in front of them")


def place_segments(
    scenario: Scenario, a: SimCamera, b: SimCamera, segments: list[Segment], seed: int, view_steps: int = 12,
    lead_steps: int = 2, gap_steps: int = 5,
) -> list[tuple[int, np.ndarray]]:
    """Each segment rotated and shifted so cameras `a` and `b` both see its first `view_steps` steps, and
    given its own time slot. Returns (first step index on the 0.4 s grid, world positions (steps, 2) m)."""
    rng = np.random.default_rng(seed)
    centre = overlap_point(scenario, a, b)
    out = []
    start = lead_steps
    for seg in segments:
        placed = None
        for _ in range(400):
            ang = rng.uniform(0, 2 * np.pi)
            c, s = np.cos(ang), np.sin(ang)
            xy = (seg.positions - seg.positions[:view_steps].mean(axis=0)) @ np.array([[c, s], [-s, c]])
            xy = xy + centre + rng.uniform(-1.0, 1.0, 2)
            if sees(scenario, a, xy[:view_steps]).all() and sees(scenario, b, xy[:view_steps]).all():
                placed = xy
                break
        if placed is None:
            raise ConfigError(f"could not place {seg.source} pedestrian {seg.ped_id} where {a.name} and {b.name} both see it")
        out.append((start, placed))
        start += len(seg.positions) + gap_steps
    return out


def write_annotations(path: Path, placed: list[tuple[int, np.ndarray]]) -> None:
    """The placed segments as an ETH/UCY-format file (frame ped x y), pedestrian i + 1 for segment i, frame
    10 per 0.4 s step from 0, so a scenario with `start_frame: 0` replays them on the grid from t = 0."""
    lines = []
    for i, (start, xy) in enumerate(placed):
        for k, (x, y) in enumerate(xy):
            lines.append((start + k, i + 1, x, y))
    lines.sort()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{FRAMES_PER_STEP * s:.1f}\t{p:.1f}\t{x:.6f}\t{y:.6f}\n" for s, p, x, y in lines))


def duration_of(placed: list[tuple[int, np.ndarray]], tail_s: float = 1.2) -> float:
    """Simulated seconds that cover every placed segment."""
    return max(start + len(xy) for start, xy in placed) * 0.4 + tail_s


def camera(name: str, x: float, y: float, yaw_deg: float, template: SimCamera | None = None) -> SimCamera:
    """A level camera of the built-in layouts at (x, y, 1.5 m), with `template`'s sensor if given."""
    base = template or SimCamera(name, (0.0, 0.0, CAMERA_HEIGHT_M), intrinsics=WIDE, max_range_m=14.0)
    return replace(base, name=name, position=(x, y, base.position[2] if template else CAMERA_HEIGHT_M), yaw_deg=yaw_deg)


FACADE = (16.0, -12.0, 16.0, 12.0)  # a building front behind the scene: texture for pose recovery, hides nobody
BOXES = [
    Box((12.5, -5.0), (1.0, 1.2, 0.9), 20.0), Box((13.0, 0.5), (1.5, 0.8, 0.7), -10.0),
    Box((12.0, 5.0), (0.9, 0.9, 0.9), 35.0), Box((10.0, -8.5), (1.2, 0.7, 0.6), 0.0),
    Box((10.5, 8.0), (1.0, 1.0, 0.6), 10.0),
]


def pair_scenario(name: str, relative_yaw_deg: float, baseline_m: float) -> Scenario:
    """Two converging level cameras `baseline_m` apart across the view, `relative_yaw_deg` between their
    optical axes: cam2 (the ego) on the left, cam1 on the right; no pedestrians yet (`with_segments`)."""
    half = relative_yaw_deg / 2
    cams = [camera("cam1", 0.0, -baseline_m / 2, half), camera("cam2", 0.0, baseline_m / 2, -half)]
    return Scenario(site=name, cameras=cams, walls=[FACADE], boxes=list(BOXES))


def with_segments(scenario: Scenario, annotations: Path) -> Scenario:
    """A user's scenario with its own pedestrians replaced by the placed segments in `annotations`."""
    return replace(scenario, walkers=[], eth_ucy=EthUcySource(str(annotations), start_frame=0.0, max_pedestrians=10000))


@dataclass(frozen=True)
class Layout:
    """An occlusion layout of the cooperation experiment: cameras (the ego first), walls, a crowd slice."""

    name: str
    cameras: list[SimCamera]
    walls: list[tuple[float, float, float, float]]
    scene: str
    centre: tuple[float, float]  # where the crowd's centre goes (m, world)
    rotation_deg: float  # rotation of the scene's frame into the world


BUILTIN_LAYOUTS = [
    # a wall close in front of the ego hides the left of the walkway from it; a second one hides a patch
    # from both cameras
    Layout("wall", [camera("cam2", 0.0, 1.0, -15.0), camera("cam1", 0.0, -1.0, 10.0)],
           [(3.5, 0.8, 3.5, 2.2), (7.0, -1.6, 7.0, -0.4), FACADE], "zara2", (9.0, 0.0), 90.0),
    # three cameras; parked vehicles and a kiosk break the ego's view into sectors
    Layout("pillars", [camera("cam2", 0.0, 0.0, 0.0), camera("cam1", 0.5, -2.5, 20.0), camera("cam3", 0.5, 2.5, -20.0)],
           [(4.0, -2.2, 4.0, -0.9), (4.0, 0.9, 4.0, 2.2), (8.0, -0.6, 8.0, 0.6), FACADE], "hotel", (8.5, 0.0), 0.0),
    # a screen 5 m ahead of the ego in a dense crowd: the other camera, 2 m to the side, sees behind it
    Layout("screen", [camera("cam2", 0.0, 0.5, 0.0), camera("cam1", 0.0, -1.5, 15.0)],
           [(5.0, -0.5, 5.0, 1.5), FACADE], "univ", (9.0, 0.0), 90.0),
]


def crowd_source(root: Path, scene: str, duration_s: float, centre: tuple[float, float], rotation_deg: float,
                 ) -> tuple[EthUcySource, int]:
    """A crowd slice: the `duration_s` window of `scene`'s held-out part with the most pedestrians, rotated
    by `rotation_deg` and shifted so the mean position of its people lands on `centre`. Returns the source
    and how many pedestrians the window has."""
    stem, rows = held_out_rows(root, scene)[0]
    frames = np.unique(rows[:, 0])
    span = duration_s / 0.4 * FRAMES_PER_STEP
    best, best_n = float(frames[0]), -1
    for f0 in frames[:: max(1, len(frames) // 200)]:
        n = len(np.unique(rows[(rows[:, 0] >= f0) & (rows[:, 0] < f0 + span), 1]))
        if n > best_n:
            best, best_n = float(f0), n
    window = rows[(rows[:, 0] >= best) & (rows[:, 0] < best + span)]
    c, s = np.cos(np.radians(rotation_deg)), np.sin(np.radians(rotation_deg))
    mean = window[:, 2:4].mean(axis=0) @ np.array([[c, -s], [s, c]]).T
    offset = (float(centre[0] - mean[0]), float(centre[1] - mean[1]))
    path = root / scene / "test" / f"{stem}.txt"
    return EthUcySource(str(path), offset, rotation_deg, best, max_pedestrians=10000), best_n


def layout_scenario(layout: Layout, source: EthUcySource) -> Scenario:
    return Scenario(site=layout.name, cameras=list(layout.cameras), walls=list(layout.walls), boxes=list(BOXES),
                    eth_ucy=source)


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.floating | np.integer):
        return value.item()
    return value


def write_scenario(scenario: Scenario, path: Path) -> Path:
    """The scenario as a YAML file `coop simulate --scenario` reads (absolute paths inside)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(_plain(scenario), sort_keys=False))
    return path
