"""A simulated RGB-D camera: who each camera sees in a scenario, and its noisy 3-D detections.

Pure functions of the scenario and time: the same (scenario, t, seed) gives the same detections, so every
process and test can recompute the ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.scenario import Scenario, SimCamera, Walker, world_to_camera


def smooth_loop(waypoints: np.ndarray, iterations: int = 3) -> np.ndarray:
    """Chaikin corner cutting of a closed polygon: people round corners instead of turning on the spot."""
    pts = np.asarray(waypoints, dtype=float)
    for _ in range(iterations):
        nxt = np.roll(pts, -1, axis=0)
        pts = np.stack([0.75 * pts + 0.25 * nxt, 0.25 * pts + 0.75 * nxt], axis=1).reshape(-1, 2)
    return pts


def walker_position(w: Walker, t: float) -> np.ndarray:
    """(2,) ground position (m) of a walker at scenario time t (s): it walks the closed, corner-rounded
    loop through its waypoints at constant speed, forever."""
    pts = smooth_loop(np.asarray(w.waypoints, dtype=float))
    loop = np.vstack([pts, pts[:1]])
    seg = np.linalg.norm(np.diff(loop, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = (max(t - w.start_s, 0.0) * w.speed) % cum[-1]
    i = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1))
    frac = (s - cum[i]) / seg[i] if seg[i] > 0 else 0.0
    return loop[i] + frac * (loop[i + 1] - loop[i])


@dataclass(frozen=True)
class EthUcyTracks:
    """Annotated trajectories placed in the world: per pedestrian, times (s) and positions (T, 2)."""

    ids: list[int]
    times: list[np.ndarray]
    positions: list[np.ndarray]


def load_eth_ucy_tracks(scenario: Scenario) -> EthUcyTracks | None:
    """The scenario's ETH/UCY pedestrians, in world coordinates, time 0 at `start_frame` (0.4 s per 10 frames)."""
    src = scenario.eth_ucy
    if src is None:
        return None
    rows = np.loadtxt(src.file, dtype=float, ndmin=2)
    start = float(rows[:, 0].min()) if src.start_frame is None else src.start_frame
    c, s = np.cos(np.radians(src.rotation_deg)), np.sin(np.radians(src.rotation_deg))
    rot = np.array([[c, -s], [s, c]])
    ids, times, positions = [], [], []
    for pid in np.unique(rows[:, 1]):
        r = rows[rows[:, 1] == pid]
        if r[:, 0].max() < start:
            continue
        ids.append(int(pid))
        times.append((r[:, 0] - start) / 10.0 * 0.4)
        positions.append(r[:, 2:4] @ rot.T + np.asarray(src.offset))
        if len(ids) >= src.max_pedestrians:
            break
    return EthUcyTracks(ids, times, positions)


ETH_ID_BASE = 1000  # ground-truth ids of ETH/UCY pedestrians start here, walkers count from 0


def pedestrian_positions(scenario: Scenario, t: float, eth: EthUcyTracks | None = None) -> dict[int, np.ndarray]:
    """Ground-truth id -> (2,) world ground position of every pedestrian present at time t."""
    out = {i: walker_position(w, t) for i, w in enumerate(scenario.walkers)}
    if eth is not None:
        for pid, ts, ps in zip(eth.ids, eth.times, eth.positions):
            if ts[0] <= t <= ts[-1]:
                out[ETH_ID_BASE + pid] = np.array([np.interp(t, ts, ps[:, 0]), np.interp(t, ts, ps[:, 1])])
    return out


def _segments_intersect(p: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether segment p-q properly crosses segment a-b (2-D)."""

    def cross(o: np.ndarray, u: np.ndarray, v: np.ndarray) -> float:
        return float((u[0] - o[0]) * (v[1] - o[1]) - (u[1] - o[1]) * (v[0] - o[0]))

    d1, d2 = cross(a, b, p), cross(a, b, q)
    d3, d4 = cross(p, q, a), cross(p, q, b)
    return (d1 * d2 < 0) and (d3 * d4 < 0)


def line_of_sight(scenario: Scenario, cam: SimCamera, ground_xy: np.ndarray) -> bool:
    """True if no wall segment blocks the ground-plane line from the camera to the point."""
    c = np.asarray(cam.position[:2], dtype=float)
    return not any(
        _segments_intersect(c, ground_xy, np.array(w[:2]), np.array(w[2:])) for w in scenario.walls
    )


def project(cam: SimCamera, X_cam: np.ndarray) -> np.ndarray:
    """(N, 3) camera points -> (N, 2) pixel (u, v); points behind the camera give NaN."""
    X = np.asarray(X_cam, dtype=float).reshape(-1, 3)
    k = cam.intrinsics
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(X[:, 2] > 1e-6, X[:, 2], np.nan)
        return np.stack([k.fx * X[:, 0] / z + k.cx, k.fy * X[:, 1] / z + k.cy], axis=1)


def visible(scenario: Scenario, cam: SimCamera, world_xyz: np.ndarray) -> bool:
    """In the image, in range, and not behind a wall."""
    X = world_to_camera(cam, world_xyz[None])[0]
    if X[2] <= 0.1 or np.linalg.norm(X) > cam.max_range_m:
        return False
    u, v = project(cam, X)[0]
    k = cam.intrinsics
    if not (0 <= u < k.width and 0 <= v < k.height):
        return False
    return line_of_sight(scenario, cam, world_xyz[:2])


def depth_sigma(cam: SimCamera, z: float) -> float:
    return cam.depth_noise_a + cam.depth_noise_b * z * z


def noisy_point(cam: SimCamera, X: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A camera-frame point as the sensor reports it: depth noise along z, pixel noise across."""
    u, v = project(cam, X)[0]
    z = X[2] + rng.normal(0.0, depth_sigma(cam, X[2]))
    u, v = u + rng.normal(0.0, cam.pixel_noise), v + rng.normal(0.0, cam.pixel_noise)
    k = cam.intrinsics
    return np.array([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z])


def detection_covariance(cam: SimCamera, X: np.ndarray) -> np.ndarray:
    """(3, 3) camera-frame covariance of a detection at X under the noise model (first order)."""
    z = max(float(X[2]), 0.1)
    sz = depth_sigma(cam, z)
    sx = cam.pixel_noise * z / cam.intrinsics.fx
    sy = cam.pixel_noise * z / cam.intrinsics.fy
    # x = (u - cx) z / fx: depth noise moves x and y along the viewing ray
    J = np.array([[sx, 0.0, X[0] / z * sz], [0.0, sy, X[1] / z * sz], [0.0, 0.0, sz]])
    return J @ J.T


@dataclass(frozen=True)
class Detections:
    """One frame's detections of one camera: positions (M, 3) camera frame, m; truth id or -1 if false."""

    t: float
    positions: np.ndarray
    truth_ids: np.ndarray


def detect(
    scenario: Scenario, cam: SimCamera, t: float, rng: np.random.Generator, eth: EthUcyTracks | None = None
) -> Detections:
    """The camera's detections at scenario time t: visible pedestrians with noise and misses, plus
    occasional false positives somewhere in its field of view."""
    pts, ids = [], []
    for pid, xy in sorted(pedestrian_positions(scenario, t, eth).items()):
        world = np.array([xy[0], xy[1], scenario.target_height_m])
        if not visible(scenario, cam, world) or rng.random() < cam.miss_prob:
            continue
        pts.append(noisy_point(cam, world_to_camera(cam, world[None])[0], rng))
        ids.append(pid)
    for _ in range(rng.poisson(cam.false_positive_rate)):
        k = cam.intrinsics
        z = rng.uniform(1.0, cam.max_range_m)
        u, v = rng.uniform(0, k.width), rng.uniform(0, k.height)
        pts.append(np.array([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z]))
        ids.append(-1)
    positions = np.array(pts, dtype=float).reshape(-1, 3)
    return Detections(t, positions, np.array(ids, dtype=int))


def truth_in_camera(scenario: Scenario, cam: SimCamera, t: float, eth: EthUcyTracks | None = None) -> dict[int, np.ndarray]:
    """Ground-truth id -> (3,) camera-frame position of every pedestrian present at t (visible or not)."""
    out = {}
    for pid, xy in pedestrian_positions(scenario, t, eth).items():
        world = np.array([xy[0], xy[1], scenario.target_height_m])
        out[pid] = world_to_camera(cam, world[None])[0]
    return out


