"""Rendering a scenario from a simulated camera: an RGB image and a z-depth map, by ray casting.

The scene is made of textured planar rectangles: the ground, every wall (as tall as `wall_height_m`), the
faces of the boxes, and (optionally) the pedestrians as upright coloured cylinders. Textures are anchored to
the surfaces in world coordinates, so two cameras see the same features: that is what lets the pose
registry recover their relative pose from the images. Pure functions of (scenario, camera, time).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from shared.scenario import Scenario, SimCamera, camera_rotation

PX_PER_M = 60.0  # texture resolution on the surfaces
PERSON_RADIUS_M = 0.25
PERSON_HEIGHT_M = 1.75


@dataclass(frozen=True)
class Surface:
    """A rectangle origin + s * a + r * b, 0 <= s <= la, 0 <= r <= lb, with texture `texture_seed`."""

    origin: np.ndarray
    a: np.ndarray
    b: np.ndarray
    la: float
    lb: float
    texture_seed: int
    brightness: float = 1.0


def _texture(seed: int, width: int, height: int) -> np.ndarray:
    """A random, corner-rich grey texture: blurred noise under random rectangles and discs."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.uniform(60, 190, (height, width)).astype(np.float32), (0, 0), 3.0)
    n = int(width * height / 900)
    for _ in range(n):
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        w, h = int(rng.integers(4, 40)), int(rng.integers(4, 40))
        g = float(rng.uniform(0, 255))
        if rng.random() < 0.6:
            cv2.rectangle(tex, (x, y), (x + w, y + h), g, -1)
        else:
            cv2.circle(tex, (x, y), max(w // 2, 2), g, -1)
    return np.clip(tex, 0, 255).astype(np.uint8)


@lru_cache(maxsize=64)
def surface_texture(seed: int, la: float, lb: float) -> np.ndarray:
    w = int(min(max(la * PX_PER_M, 8), 4096))
    h = int(min(max(lb * PX_PER_M, 8), 4096))
    return _texture(seed, w, h)


def scene_surfaces(scenario: Scenario) -> list[Surface]:
    """The static scene: ground around the cameras, walls and box faces."""
    xs = [c.position[0] for c in scenario.cameras] + [w[i] for w in scenario.walls for i in (0, 2)]
    ys = [c.position[1] for c in scenario.cameras] + [w[i] for w in scenario.walls for i in (1, 3)]
    x0, x1 = min(xs) - 6.0, max(xs) + 16.0
    y0, y1 = min(ys) - 12.0, max(ys) + 12.0
    ex, ey, ez = np.eye(3)
    out = [Surface(np.array([x0, y0, 0.0]), ex, ey, x1 - x0, y1 - y0, 1, 0.9)]
    h = scenario.wall_height_m
    for i, (ax, ay, bx, by) in enumerate(scenario.walls):
        d = np.array([bx - ax, by - ay, 0.0])
        length = float(np.linalg.norm(d))
        if length > 1e-6:
            out.append(Surface(np.array([ax, ay, 0.0]), d / length, ez, length, h, 100 + i, 1.0))
    for j, box in enumerate(scenario.boxes):
        c, s = np.cos(np.radians(box.yaw_deg)), np.sin(np.radians(box.yaw_deg))
        u, v = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
        sx, sy, sz = box.size
        base = np.array([box.center[0], box.center[1], 0.0]) - u * sx / 2 - v * sy / 2
        corners = [base, base + u * sx, base + u * sx + v * sy, base + v * sy]
        for k in range(4):
            p, q = corners[k], corners[(k + 1) % 4]
            d = q - p
            out.append(Surface(p, d / np.linalg.norm(d), ez, float(np.linalg.norm(d)), sz, 200 + 10 * j + k, 0.95))
        out.append(Surface(base + ez * sz, u, v, sx, sy, 200 + 10 * j + 9, 1.1))
    return out


def person_hits(c: np.ndarray, d: np.ndarray, base: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays from `c` (3,) along `d` (..., 3) against a person standing at `base` (2,): a vertical cylinder of
    radius PERSON_RADIUS_M and height PERSON_HEIGHT_M. Returns ray parameter t, hit height z and the hit mask,
    each (...,): the nearer intersection of |(c + t d - base)_xy| = R, in front of the camera and on the body."""
    oc = c[:2] - base
    a2 = d[..., 0] ** 2 + d[..., 1] ** 2
    b2 = 2 * (d[..., 0] * oc[0] + d[..., 1] * oc[1])
    c2 = oc @ oc - PERSON_RADIUS_M**2
    disc = b2 * b2 - 4 * a2 * c2
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b2 - np.sqrt(disc)) / (2 * a2)
    z = c[2] + t * d[..., 2]
    return t, z, (disc > 0) & (t > 0.05) & (z >= 0) & (z <= PERSON_HEIGHT_M)


def _rays(cam: SimCamera) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel: the camera-frame ray with z = 1 (H, W, 3) and its world direction (H, W, 3)."""
    k = cam.intrinsics
    u, v = np.meshgrid(np.arange(k.width, dtype=np.float64), np.arange(k.height, dtype=np.float64))
    ray_c = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], axis=-1)
    return ray_c, ray_c @ camera_rotation(cam).T


def render(
    scenario: Scenario,
    cam: SimCamera,
    people: dict[int, np.ndarray] | None = None,
    noise_seed: int | None = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render camera `cam`. `people`: id -> (2,) ground position of pedestrians to draw (None: empty scene).

    Returns image (H, W, 3) BGR uint8, depth (H, W) float32 z-depth in metres (0 where nothing is hit),
    and labels (H, W) int32: the pedestrian id seen at each pixel, -1 elsewhere.
    """
    ray_c, d = _rays(cam)
    c = np.asarray(cam.position, dtype=np.float64)
    H, W = d.shape[:2]
    depth = np.full((H, W), np.inf)
    grey = np.zeros((H, W), dtype=np.float32)
    labels = np.full((H, W), -1, dtype=np.int32)
    colour = np.zeros((H, W, 3), dtype=np.float32)
    is_person = np.zeros((H, W), dtype=bool)
    for surf in scene_surfaces(scenario):
        n = np.cross(surf.a, surf.b)
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((surf.origin - c) @ n) / denom
        ok = np.isfinite(t) & (t > 0.05) & (t < depth)
        if not ok.any():
            continue
        p = c + t[..., None] * d
        s = (p - surf.origin) @ surf.a
        r = (p - surf.origin) @ surf.b
        ok &= (s >= 0) & (s <= surf.la) & (r >= 0) & (r <= surf.lb)
        if not ok.any():
            continue
        tex = surface_texture(surf.texture_seed, surf.la, surf.lb)
        ti = np.clip((r[ok] * PX_PER_M).astype(np.int64), 0, tex.shape[0] - 1)
        tj = np.clip((s[ok] * PX_PER_M).astype(np.int64), 0, tex.shape[1] - 1)
        depth[ok] = t[ok]
        grey[ok] = tex[ti, tj] * surf.brightness
        is_person[ok] = False
        labels[ok] = -1
    for pid, xy in sorted((people or {}).items()):
        base = np.array([xy[0], xy[1]])
        t, z, hit = person_hits(c, d, base)
        ok = hit & (t < depth)
        if not ok.any():
            continue
        depth[ok] = t[ok]
        rng = np.random.default_rng(1000 + pid)
        shirt = rng.uniform(40, 230, 3)
        trousers = rng.uniform(20, 120, 3)
        col = np.where((z[ok] > 0.9)[:, None], shirt, trousers)
        hn = (c[:2] + t[ok, None] * d[ok][:, :2] - base) / PERSON_RADIUS_M  # outward normal for shading
        shade = 0.6 + 0.4 * np.clip(hn @ np.array([0.6, 0.8]), 0, 1)
        colour[ok] = col * shade[:, None]
        is_person[ok] = True
        labels[ok] = pid
    hit = np.isfinite(depth)
    img = np.repeat(grey[..., None], 3, axis=-1)
    img[is_person] = colour[is_person]
    img[~hit] = (200.0, 180.0, 160.0)  # sky
    if noise_seed is not None:
        img += np.random.default_rng(noise_seed).normal(0, 2.0, img.shape)
    z_depth = np.where(hit, depth * ray_c[..., 2], 0.0).astype(np.float32)  # ray z = 1: t is z-depth
    return np.clip(img, 0, 255).astype(np.uint8), z_depth, labels
