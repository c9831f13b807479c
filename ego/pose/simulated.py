"""Simulated camera pairs with known noise: the ground on which the pose covariance is checked.

Random indoor-like scenes (points 1-8 m in front of camera A), camera B at a random pose, keypoints with
Gaussian noise of `pixel_sigma * scale_factor ** octave` pixels per coordinate (octaves drawn as ORB
distributes its features over the pyramid), depth with Gaussian noise of sigma_z = a + b z^2 (the
simulator's depth model, `shared.scenario`'s defaults), and a share of wrong correspondences. The noise
is exactly what `PoseConfig` models, so a calibrated covariance must cover the errors as it says.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from ego.pose.base import PoseConfig, project, so3_exp
from shared.features import N_LEVELS as LEVELS
from shared.features import SCALE_FACTOR
from shared.wire import Features, Intrinsics

SIM_INTRINSICS = Intrinsics(525.0, 525.0, 319.5, 239.5)  # the demo cameras: 640 x 480, f = 525 px
SIM_SIZE = (640, 480)


@dataclass(frozen=True)
class SimulatedPair:
    """Features of cameras A and B and the truth X_B = R X_A + t (m); `kind`: 'rgbd', 'one_depth' or
    'no_depth' (which images carry depth)."""

    name: str
    a: Features
    b: Features
    R: np.ndarray
    t: np.ndarray
    kind: str


def _octaves(rng: np.random.Generator, n: int) -> np.ndarray:
    """Pyramid levels as ORB spreads its features: level l gets a share proportional to scale_factor^-2l."""
    p = SCALE_FACTOR ** (-2.0 * np.arange(LEVELS))
    return rng.choice(LEVELS, n, p=p / p.sum()).astype(np.uint8)


def random_pose(rng: np.random.Generator, max_rot_deg: float, baseline: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of a camera B whose centre is a random `baseline` (m) from A's, mostly sideways, and whose
    orientation differs by a random rotation of up to `max_rot_deg` per axis (yaw) and a third of it
    (pitch, roll). X_B = R X_A + t."""
    yaw, pitch, roll = np.radians(rng.uniform(-1, 1, 3) * max_rot_deg * np.array([1.0, 1 / 3, 1 / 3]))
    R = so3_exp(np.array([pitch, yaw, roll]))  # camera axes: y is the vertical (yaw), x pitch, z roll
    d = rng.normal(0.0, 1.0, 3) * np.array([1.0, 0.3, 0.6])
    centre = d / np.linalg.norm(d) * rng.uniform(*baseline)
    return R, -R @ centre


def simulated_pair(
    rng: np.random.Generator, kind: str, cfg: PoseConfig, *, n: int = 300, outliers: float = 0.2,
    max_rot_deg: float = 20.0, baseline: tuple[float, float] = (0.1, 1.0), depth_range: tuple[float, float] = (1.0, 8.0),
    noise_factor: float = 1.0, name: str = "",
) -> SimulatedPair:  # fmt: skip
    """One random pair of `kind` (SimulatedPair) with `n` correspondences, a share `outliers` of them wrong;
    keypoint noise `noise_factor` times the model's. Raises ValueError for an unknown kind."""
    if kind not in ("rgbd", "one_depth", "no_depth"):
        raise ValueError(f"kind must be 'rgbd', 'one_depth' or 'no_depth', got {kind!r}")
    K = SIM_INTRINSICS
    w, h = SIM_SIZE
    for _ in range(100):
        R, t = random_pose(rng, max_rot_deg, baseline)
        m = 8 * n
        uv = rng.uniform([0, 0], [w, h], (m, 2))
        z = rng.uniform(*depth_range, m)
        XA = np.column_stack(((uv[:, 0] - K.cx) / K.fx * z, (uv[:, 1] - K.cy) / K.fy * z, z))
        XB = XA @ R.T + t
        ok = XB[:, 2] > 0.3
        ub = np.where(ok[:, None], project(np.where(ok[:, None], XB, 1.0)), -1.0) * [K.fx, K.fy] + [K.cx, K.cy]
        inside = ok & np.all((ub >= 2) & (ub <= [w - 3, h - 3]), axis=1)
        idx = np.nonzero(inside)[0][:n]
        if len(idx) == n:
            break
    else:
        raise ValueError("the random views do not overlap enough for the requested n")
    XA, XB, ua, ub = XA[idx], XB[idx], uv[idx], ub[idx]
    oa, ob = _octaves(rng, n), _octaves(rng, n)
    sa = noise_factor * cfg.pixel_sigma * SCALE_FACTOR ** oa.astype(float)
    sb = noise_factor * cfg.pixel_sigma * SCALE_FACTOR ** ob.astype(float)
    ua = ua + rng.normal(0.0, 1.0, ua.shape) * sa[:, None]
    ub = ub + rng.normal(0.0, 1.0, ub.shape) * sb[:, None]
    ua, ub = np.clip(ua, 0.0, [w - 1, h - 1]), np.clip(ub, 0.0, [w - 1, h - 1])  # rare: noise pushed it out
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    wrong = rng.choice(n, int(outliers * n), replace=False)
    perm = np.arange(n)
    perm[wrong] = perm[rng.permutation(wrong)]  # B's keypoints of the wrong ones swapped among themselves

    def depth(zt: np.ndarray) -> np.ndarray:
        noisy = zt + rng.normal(0.0, 1.0, len(zt)) * (cfg.depth_noise_a + cfg.depth_noise_b * zt * zt)
        return np.maximum(noisy, 0.0).astype(np.float32)

    da = depth(XA[:, 2]) if kind in ("rgbd", "one_depth") else None
    db = depth(XB[:, 2])[perm] if kind == "rgbd" else None
    a = Features(ua.astype(np.float32), oa, desc.copy(), da, K, SIM_SIZE, scale_factor=SCALE_FACTOR)
    b = Features(ub[perm].astype(np.float32), ob[perm], desc.copy(), db, K, SIM_SIZE, scale_factor=SCALE_FACTOR)
    return SimulatedPair(name, a, b, R, t, kind)


def simulated_pairs(count: int, seed: int, cfg: PoseConfig, kinds: tuple[str, ...] = ("rgbd", "one_depth", "no_depth"), **kw: Any) -> Iterator[SimulatedPair]:
    """`count` pairs per kind, seeds seed, seed + 1, ... (each pair its own scene, pose and noise)."""
    for i in range(count):
        for kind in kinds:
            rng = np.random.default_rng([seed + i, len(kind)])
            yield simulated_pair(rng, kind, cfg, name=f"sim {kind} {seed + i}", **kw)


def pose_in_view(R: np.ndarray, t: np.ndarray) -> float:
    """Angle (deg) of the rotation R, for tables."""
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))))
