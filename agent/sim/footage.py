"""Rendered footage of a simulated camera: RGB and depth frames with the pedestrians in them, fast enough
for video, and its ground truth in the MOTChallenge 3-D format.

Speed: the static scene (ground, walls, boxes) does not change, so it is ray-cast once (`agent.sim.render`);
every frame then ray-casts only the pedestrians, each inside its own image bounding box, z-tested against
the static scene and the pedestrians drawn before it. The result is the same image, depth and labels as
`agent.sim.render.render(scenario, cam, people, noise_seed=None)` (the test checks it pixel for pixel), plus
per-frame sensor noise.

Ground frame of the ground truth and of the homography: the scenario's **world ground plane**: X, Y in
metres as the scenario file writes them (Z up, Z = 0 on the ground). A pedestrian's ground position is
the axis of its cylinder (where the simulator says it is), not the point of its feet nearest the camera.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from agent.sim.render import PERSON_HEIGHT_M, PERSON_RADIUS_M, _rays, person_hits, render
from agent.sim.simulator import EthUcyTracks, load_eth_ucy_tracks, pedestrian_positions
from shared.errors import ConfigError
from shared.scenario import Scenario, SimCamera, camera_rotation, world_to_camera

DEPTH_SCALE = 1000.0  # depth PNG values per metre in written footage (mm: up to 65 m, TUM uses 5000)
MIN_VISIBILITY = 0.3  # ground-truth rows below this visible share are written with conf 0 (ignored)
MIN_VISIBLE_PX = 40  # ... and so are people with fewer visible pixels than this


@dataclass(frozen=True)
class PersonView:
    """One pedestrian in one rendered frame.

    box: (x, y, w, h) pixels of its visible pixels (its unoccluded pixels where none are visible);
    visible_px: pixels where it is seen; full_px: pixels it would cover with no occluder (inside the image);
    ground_xy: (2,) world ground position of its axis, metres.
    """

    pid: int
    box: tuple[int, int, int, int]
    visible_px: int
    full_px: int
    ground_xy: tuple[float, float]

    @property
    def visibility(self) -> float:
        return self.visible_px / self.full_px if self.full_px else 0.0


@dataclass(frozen=True)
class RenderedFrame:
    """image: (H, W, 3) BGR uint8; depth: (H, W) float32 z-depth in metres, 0 where there is no
    measurement (nothing hit, or beyond the camera's range when range-limited); labels: (H, W) int32
    pedestrian id per pixel, -1 elsewhere; people: every pedestrian that projects into the image."""

    image: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    people: list[PersonView]


def ground_homography(cam: SimCamera) -> np.ndarray:
    """(3, 3) H taking pixel (u, v, 1) -> world ground (X, Y, W), metres after dividing by W.

    A ground point P = (X, Y, 0) projects to K R^T (P - C) = K R^T [e_x e_y -C] (X, Y, 1): that 3x3 maps
    ground -> pixels, and its inverse pixels -> ground. Pixels at or above the horizon have no ground point
    (W <= 0 there: callers must only map pixels below it, e.g. feet).
    """
    r = camera_rotation(cam)  # columns: camera axes in the world
    c = np.asarray(cam.position, dtype=np.float64)
    g = cam.intrinsics.matrix() @ r.T @ np.c_[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], -c]
    h = np.linalg.inv(g)
    return h / h[2, 2] if abs(h[2, 2]) > 1e-12 else h


def _person_colours(pid: int) -> tuple[np.ndarray, np.ndarray]:
    # the same draws as agent.sim.render, so both renderers dress everyone alike
    rng = np.random.default_rng(1000 + pid)
    shirt = rng.uniform(40, 230, 3)
    trousers = rng.uniform(20, 120, 3)
    return shirt, trousers


class SceneRenderer:
    """Frames of camera `cam` of `scenario` with pedestrians at given ground positions.

    image_noise: std of the per-frame Gaussian image noise, grey levels (0: none).
    depth_noise: add the camera's depth noise sigma = a + b z^2 (metres) per pixel to the depth frames.
    range_limit: depth beyond the camera's `max_range_m` reads 0 (no return), as a depth sensor's would.
    seed: noise of frame n is drawn from seed and n, so footage is repeatable.
    """

    def __init__(self, scenario: Scenario, cam: SimCamera, *, image_noise: float = 2.0, depth_noise: bool = True,
                 range_limit: bool = True, seed: int = 0) -> None:
        self.scenario = scenario
        self.cam = cam
        self.image_noise = float(image_noise)
        self.depth_noise = depth_noise
        self.range_limit = range_limit
        self.seed = int(seed)
        image, zdepth, _ = render(scenario, cam, None, noise_seed=None)
        self.background = image  # the empty scene, noise-free
        self._ray_c, self._dirs = _rays(cam)
        # the ray-cast renderer's depth buffer: ray parameter along a z = 1 ray, i.e. z-depth; inf = nothing
        # (kept float64: the z-test must compare exactly as agent.sim.render does)
        self._scene_t = np.where(zdepth > 0, zdepth.astype(np.float64), np.inf)
        self.background_depth = zdepth
        self._centre = np.asarray(cam.position, dtype=np.float64)
        k = cam.intrinsics
        self.size = (k.width, k.height)
        # a 16-gon around the cylinder's circle (circumscribed): its projection bounds the silhouette
        ang = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
        rr = PERSON_RADIUS_M / np.cos(np.pi / 16)
        self._ring = np.c_[rr * np.cos(ang), rr * np.sin(ang)]

    def bounding_box(self, xy: np.ndarray) -> tuple[int, int, int, int] | None:
        """(x0, y0, x1, y1) pixel bounds (exclusive ends, inside the image) of a pedestrian at world ground
        position xy, or None if it is wholly outside the image or behind the camera."""
        ring = self._ring + np.asarray(xy, dtype=np.float64)[:2]
        pts = np.r_[np.c_[ring, np.zeros(16)], np.c_[ring, np.full(16, PERSON_HEIGHT_M)]]
        xc = world_to_camera(self.cam, pts)
        w, h = self.size
        if np.all(xc[:, 2] <= 0.05):
            return None
        if np.any(xc[:, 2] <= 0.05):  # straddles the camera plane: search the whole image
            return 0, 0, w, h
        k = self.cam.intrinsics
        u = k.fx * xc[:, 0] / xc[:, 2] + k.cx
        v = k.fy * xc[:, 1] / xc[:, 2] + k.cy
        # pixel centres are at integer coordinates: a pixel is inside if its centre may hit
        x0, x1 = int(np.floor(u.min())) - 1, int(np.ceil(u.max())) + 2
        y0, y1 = int(np.floor(v.min())) - 1, int(np.ceil(v.max())) + 2
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x0 >= x1 or y0 >= y1:
            return None
        return x0, y0, x1, y1

    def render(self, people: dict[int, np.ndarray], frame_index: int = 0) -> RenderedFrame:
        """One frame with `people`: id -> (2,) world ground position (m). frame_index seeds the noise."""
        image = self.background.copy()
        t_buf = self._scene_t.copy()
        labels = np.full(t_buf.shape, -1, dtype=np.int32)
        c = self._centre
        views: list[PersonView] = []
        boxes: dict[int, tuple[int, int, int, int]] = {}
        full: dict[int, int] = {}
        for pid, xy in sorted(people.items()):
            bb = self.bounding_box(np.asarray(xy))
            if bb is None:
                continue
            x0, y0, x1, y1 = bb
            d = self._dirs[y0:y1, x0:x1]
            base = np.array([xy[0], xy[1]], dtype=np.float64)
            t, z, hit = person_hits(c, d, base)  # exactly as agent.sim.render does
            n_full = int(np.count_nonzero(hit))
            if n_full == 0:
                continue
            sub_t = t_buf[y0:y1, x0:x1]
            ok = hit & (t < sub_t)
            full[pid] = n_full
            boxes[pid] = bb
            if not ok.any():
                continue
            sub_t[ok] = t[ok]
            labels[y0:y1, x0:x1][ok] = pid
            shirt, trousers = _person_colours(pid)
            col = np.where((z[ok] > 0.9)[:, None], shirt, trousers)
            hn = (c[:2] + t[ok, None] * d[ok][:, :2] - base) / PERSON_RADIUS_M  # outward normal for shading
            shade = 0.6 + 0.4 * np.clip(hn @ np.array([0.6, 0.8]), 0, 1)
            image[y0:y1, x0:x1][ok] = np.clip(col * shade[:, None], 0, 255).astype(np.uint8)
        # visible boxes from the final labels (a later, nearer person may hide an earlier one)
        for pid, (x0, y0, x1, y1) in boxes.items():
            sub = labels[y0:y1, x0:x1] == pid
            n_vis = int(np.count_nonzero(sub))
            if n_vis:
                ys, xs = np.nonzero(sub)
                box = (x0 + int(xs.min()), y0 + int(ys.min()), int(xs.max() - xs.min()) + 1,
                       int(ys.max() - ys.min()) + 1)
            else:
                box = (x0, y0, x1 - x0, y1 - y0)
            xy = people[pid]
            views.append(PersonView(pid, box, n_vis, full[pid], (float(xy[0]), float(xy[1]))))
        hit_any = np.isfinite(t_buf)
        depth = np.where(hit_any, t_buf, 0.0).astype(np.float32)  # z = 1 rays: t is z-depth
        rng_seed = (self.seed * 1_000_003 + frame_index) % (2**31 - 1)
        if self.image_noise > 0:
            cv2.setRNGSeed(rng_seed)
            noise = np.empty(image.shape, dtype=np.int16)
            cv2.randn(noise, np.zeros(3), np.full(3, self.image_noise))
            image = cv2.add(image, noise, dtype=cv2.CV_8U)
        if self.depth_noise:
            cv2.setRNGSeed(rng_seed + 1)
            unit = np.empty(depth.shape, dtype=np.float32)
            cv2.randn(unit, np.zeros(1), np.ones(1))
            sigma = self.cam.depth_noise_a + self.cam.depth_noise_b * depth * depth
            depth = np.where(depth > 0, np.maximum(depth + unit * sigma, 0.01), 0.0).astype(np.float32)
        if self.range_limit:
            depth[depth > self.cam.max_range_m] = 0.0
        return RenderedFrame(image, depth, labels, views)


# ----------------------------------------------------------------------------------------------------------
# Footage: frames of a time span, and its ground truth


def frame_times(fps: float, duration_s: float, start_s: float = 0.0) -> np.ndarray:
    """Scenario times (s) of the frames of `duration_s` seconds at `fps`, from `start_s`."""
    n = int(np.floor(duration_s * fps + 1e-9))
    return start_s + np.arange(n) / fps


def gt_rows(frame_number: int, frame: RenderedFrame, min_visibility: float = MIN_VISIBILITY,
            min_visible_px: int = MIN_VISIBLE_PX) -> list[tuple[float, ...]]:
    """MOTChallenge 3-D rows `frame, id, bb_left, bb_top, bb_width, bb_height, conf, X, Y, Z` of one frame
    (frame 1-based; X, Y world ground metres; Z = 0). conf is 1 for people seen well enough to be detected
    and 0 (ignored by `coop track-eval`) for those mostly hidden; people wholly hidden are left out."""
    rows: list[tuple[float, ...]] = []
    for p in frame.people:
        if p.visible_px == 0:
            continue
        conf = 1.0 if (p.visibility >= min_visibility and p.visible_px >= min_visible_px) else 0.0
        x, y, w, h = p.box
        rows.append((float(frame_number), float(p.pid), float(x), float(y), float(w), float(h), conf,
                     p.ground_xy[0], p.ground_xy[1], 0.0))
    return rows


def iter_footage(scenario: Scenario, camera: str, duration_s: float, start_s: float = 0.0, seed: int = 0,
                 eth: EthUcyTracks | None = None) -> Iterator[tuple[float, RenderedFrame]]:
    """(scenario time s, frame) for every frame of camera `camera` over the span, at the camera's fps."""
    cam = scenario.camera(camera)
    renderer = SceneRenderer(scenario, cam, seed=seed)
    eth = eth if eth is not None else load_eth_ucy_tracks(scenario)
    for n, t in enumerate(frame_times(cam.fps, duration_s, start_s)):
        yield float(t), renderer.render(pedestrian_positions(scenario, float(t), eth), n)


def _stamp(t: float) -> str:
    return f"{t:.6f}"


def write_footage(scenario: Scenario, camera: str, duration_s: float, out: str | Path, *, start_s: float = 0.0,
                  seed: int = 0, video: bool = False, scenario_path: str | None = None) -> dict[str, object]:
    """Render camera `camera` for `duration_s` seconds and write it to folder `out`:

    rgb/<t>.png, depth/<t>.png (uint16, DEPTH_SCALE per metre, 0 = no return), rgb.txt, depth.txt: the TUM
      RGB-D layout, file names = scenario time in seconds;
    gt.txt: MOTChallenge 3-D ground truth (see `gt_rows`), frame n = the n-th frame in time order;
    H.txt: the ground homography, taking (u, v, 1) pixels -> world ground (X, Y, W);
    K.txt: the 3x3 intrinsics; background.png: the empty scene; info.json: all of the above described;
    video.avi (with `video`): the colour frames as a lossless (FFV1) or else MJPG video.
    Returns the info dictionary.
    """
    cam = scenario.camera(camera)
    if not (duration_s > 0 and duration_s * cam.fps >= 1):
        raise ConfigError(f"--duration: need at least one frame at {cam.fps:g} fps, got {duration_s} s")
    root = Path(out)
    try:
        (root / "rgb").mkdir(parents=True, exist_ok=True)
        (root / "depth").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"--out {root}: cannot create the folder ({e})") from e
    k = cam.intrinsics
    writer: cv2.VideoWriter | None = None
    codec = ""
    if video:
        for fourcc in ("FFV1", "MJPG"):
            writer = cv2.VideoWriter(str(root / "video.avi"), cv2.VideoWriter.fourcc(*fourcc), cam.fps,
                                     (k.width, k.height))
            if writer.isOpened():
                codec = fourcc
                break
            writer.release()
            writer = None
        if writer is None:
            raise ConfigError(f"{root / 'video.avi'}: OpenCV can write neither FFV1 nor MJPG video here")
    rgb_lines, depth_lines, gt = [], [], []
    n_frames = 0
    for n, (t, frame) in enumerate(iter_footage(scenario, camera, duration_s, start_s, seed)):
        name = _stamp(t)
        cv2.imwrite(str(root / "rgb" / f"{name}.png"), frame.image)
        raw = np.clip(np.round(frame.depth * DEPTH_SCALE), 0, 65535).astype(np.uint16)
        cv2.imwrite(str(root / "depth" / f"{name}.png"), raw)
        rgb_lines.append(f"{name} rgb/{name}.png")
        depth_lines.append(f"{name} depth/{name}.png")
        gt.extend(gt_rows(n + 1, frame))
        if writer is not None:
            writer.write(frame.image)
        n_frames += 1
    if writer is not None:
        writer.release()
    cv2.imwrite(str(root / "background.png"), render(scenario, cam, None, noise_seed=None)[0])
    header = "# timestamp filename (scenario time, s)\n"
    (root / "rgb.txt").write_text(header + "\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text(header + "\n".join(depth_lines) + "\n")
    with open(root / "gt.txt", "w") as f:
        for r in gt:
            f.write(f"{int(r[0])},{int(r[1])},{int(r[2])},{int(r[3])},{int(r[4])},{int(r[5])},{int(r[6])},"
                    f"{r[7]:.4f},{r[8]:.4f},{r[9]:.1f}\n")
    h = ground_homography(cam)
    np.savetxt(root / "H.txt", h, fmt="%.10e")
    np.savetxt(root / "K.txt", k.matrix(), fmt="%.6f")
    info: dict[str, object] = {
        "scenario": scenario_path, "camera": camera, "fps": cam.fps, "start_s": start_s, "duration_s": duration_s,
        "frames": n_frames, "width": k.width, "height": k.height,
        "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
        "camera_pose": {"position": list(cam.position), "yaw_deg": cam.yaw_deg, "pitch_down_deg": cam.pitch_down_deg},
        "depth_scale": DEPTH_SCALE, "depth_noise": {"a": cam.depth_noise_a, "b": cam.depth_noise_b},
        "max_range_m": cam.max_range_m,
        "homography": {"file": "H.txt", "order": "uv", "maps": "pixel (u, v, 1) -> world ground (X, Y, W)"},
        "ground_frame": "the scenario's world ground plane: X, Y metres as in the scenario file, Z up, Z = 0",
        "gt": {"file": "gt.txt", "format": "frame,id,bb_left,bb_top,bb_width,bb_height,conf,X,Y,Z (MOTChallenge "
               "3-D; frame 1-based; X, Y: the pedestrian's axis on the ground; box: its visible pixels)",
               "conf": f"1 if visible share >= {MIN_VISIBILITY} and >= {MIN_VISIBLE_PX} px, else 0 (ignore)"},
        "person": {"shape": "upright cylinder", "radius_m": PERSON_RADIUS_M, "height_m": PERSON_HEIGHT_M},
        "video": {"file": "video.avi", "codec": codec} if video else None,
        "seed": seed,
    }
    (root / "info.json").write_text(json.dumps(info, indent=2) + "\n")
    return info

