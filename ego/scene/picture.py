"""One moment of the scene channels drawn top-down to an image, as a 3-D viewer looking straight down shows it.

`scene_frames` groups a recording's scene messages by the tick they belong to (their log time); `draw_frame`
renders one such frame: it resolves every entity's frame through the `/tf` transforms to `ego_ground`, and
draws the primitives the scene uses (lines, spheres, cylinders as ellipses, arrows, texts) with their
colours and opacity, seen from above (x to the right, y up the image), with a 1 m grid.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ego.scene.build import FORECASTS_TOPIC, ROOT_FRAME, TF_TOPIC, SceneSettings, SceneStream, is_scene_topic
from ego.scene.export import choose_ego
from shared.recording import read_records


@dataclass
class Frame:
    """The scene at one tick: the log time (ns) and each scene topic's decoded message."""

    log_time_ns: int
    messages: dict[str, dict[str, Any]]

    def forecasts(self) -> list[dict[str, Any]]:
        return self.messages.get(FORECASTS_TOPIC, {}).get("entities", [])


def scene_frames(path: Path, settings: SceneSettings) -> list[Frame]:
    """The scene of every tick of a recording, in order: its own scene channels, or, when it has none, the
    scene `SceneStream` builds from its messages (as `coop export-scene` would)."""
    recorded: dict[int, dict[str, dict[str, Any]]] = {}
    for rec in read_records(path, recover=True):
        if is_scene_topic(rec.topic):
            recorded.setdefault(rec.log_time_ns, {})[rec.topic] = json.loads(rec.data)
    if not recorded:
        site, ego = choose_ego(path, None, None)
        stream = SceneStream(site, ego, settings)
        for rec in read_records(path, recover=True):
            for m in stream.feed(rec.topic, rec.data, rec.log_time_ns):
                recorded.setdefault(m.log_time_ns, {})[m.topic] = json.loads(m.data)
    return [Frame(t, msgs) for t, msgs in sorted(recorded.items())]


def busiest(frames: list[Frame]) -> Frame:
    """The first frame with the most forecasts among those that show pedestrians both seen by the ego camera
    and hidden from it (else among all): the moment that shows what the cooperation is for."""
    def score(f: Frame) -> tuple[bool, int, int]:
        fs = f.forecasts()
        hidden = sum(1 for e in fs if {m["key"]: m["value"] for m in e["metadata"]}.get("ego_sees") == "false")
        return 0 < hidden < len(fs), len(fs), hidden
    return max(frames, key=score)


def _rotation(q: dict[str, float]) -> np.ndarray:
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    n = np.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _rigid(pose_or_tf: dict[str, Any], position: str, orientation: str) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rotation(pose_or_tf[orientation])
    p = pose_or_tf[position]
    T[:3, 3] = (p["x"], p["y"], p["z"])
    return T


def frames_to_root(tf: dict[str, Any] | None) -> dict[str, np.ndarray]:
    """frame id -> 4 x 4 transform into ROOT_FRAME, from a FrameTransforms message (X_parent = R X_child + t)."""
    parent = {t["child_frame_id"]: (t["parent_frame_id"], _rigid(t, "translation", "rotation"))
              for t in (tf or {}).get("transforms", [])}
    out = {ROOT_FRAME: np.eye(4)}

    def resolve(frame: str, depth: int = 0) -> np.ndarray | None:
        if frame in out:
            return out[frame]
        if frame not in parent or depth > 32:
            return None
        p, T = parent[frame]
        up = resolve(p, depth + 1)
        if up is None:
            return None
        out[frame] = up @ T
        return out[frame]

    for f in parent:
        resolve(f)
    return out


class TopDown:
    """Draws into a BGR image of `size` pixels showing [x0, x1] x [y0, y1] metres of the ground plane."""

    def __init__(self, bounds: tuple[float, float, float, float], width: int) -> None:
        self.x0, self.x1, self.y0, self.y1 = bounds
        self.scale = width / (self.x1 - self.x0)
        self.size = (int(round((self.y1 - self.y0) * self.scale)), width)
        self.img = np.full((*self.size, 3), 28, np.uint8)

    def px(self, x: float, y: float) -> tuple[int, int]:
        return int(round((x - self.x0) * self.scale)), int(round((self.y1 - y) * self.scale))

    def blend(self, a: float, draw: Any) -> None:
        """Run `draw(image)` on a copy and blend it in with opacity `a` (how a viewer shows colour.a)."""
        if a >= 0.999:
            draw(self.img)
            return
        layer = self.img.copy()
        draw(layer)
        cv2.addWeighted(layer, a, self.img, 1 - a, 0, dst=self.img)

    def grid(self) -> None:
        for x in range(int(np.floor(self.x0)), int(np.ceil(self.x1)) + 1):
            cv2.line(self.img, self.px(x, self.y0), self.px(x, self.y1), (60, 60, 60) if x else (95, 95, 95), 1)
        for y in range(int(np.floor(self.y0)), int(np.ceil(self.y1)) + 1):
            cv2.line(self.img, self.px(self.x0, y), self.px(self.x1, y), (60, 60, 60) if y else (95, 95, 95), 1)


def _bgr(c: dict[str, float]) -> tuple[int, int, int]:
    return int(c["b"] * 255), int(c["g"] * 255), int(c["r"] * 255)


def _points(T: np.ndarray, pts: Iterable[dict[str, float]]) -> np.ndarray:
    P = np.array([[p["x"], p["y"], p["z"], 1.0] for p in pts]).reshape(-1, 4)
    return (P @ T.T)[:, :3]


def draw_entity(view: TopDown, e: dict[str, Any], to_root: dict[str, np.ndarray]) -> None:
    """Draw one SceneEntity (the primitives the scene uses) seen from above."""
    F = to_root.get(e["frame_id"])
    if F is None:
        return  # a frame the transforms do not reach: a viewer would not draw it either
    for c in e["cylinders"]:
        T = F @ _rigid(c["pose"], "position", "orientation")
        centre = view.px(*T[:2, 3])
        angle = float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))
        axes = (max(1, int(c["size"]["x"] / 2 * view.scale)), max(1, int(c["size"]["y"] / 2 * view.scale)))
        # image y runs down, so an angle counter-clockwise on the ground is clockwise in the image
        view.blend(c["color"]["a"], lambda im, c=c, centre=centre, axes=axes, angle=angle: cv2.ellipse(
            im, centre, axes, -angle, 0, 360, _bgr(c["color"]), -1, cv2.LINE_AA))
    for ln in e["lines"]:
        pts = _points(F @ _rigid(ln["pose"], "position", "orientation"), ln["points"])
        px = [view.px(x, y) for x, y, _ in pts]
        thick = max(1, int(round(ln["thickness"] * view.scale)))
        segs = (list(zip(px[0::2], px[1::2])) if ln["type"] == 2
                else list(zip(px, px[1:])) + ([(px[-1], px[0])] if ln["type"] == 1 and px else []))
        view.blend(ln["color"]["a"], lambda im, ln=ln, segs=segs, thick=thick: [
            cv2.line(im, a, b, _bgr(ln["color"]), thick, cv2.LINE_AA) for a, b in segs])
    for s in e["spheres"]:
        T = F @ _rigid(s["pose"], "position", "orientation")
        r = max(2, int(s["size"]["x"] / 2 * view.scale))
        view.blend(s["color"]["a"], lambda im, s=s, T=T, r=r: cv2.circle(
            im, view.px(*T[:2, 3]), r, _bgr(s["color"]), -1, cv2.LINE_AA))
    for a in e["arrows"]:
        T = F @ _rigid(a["pose"], "position", "orientation")
        tip = T @ np.array([a["shaft_length"] + a["head_length"], 0.0, 0.0, 1.0])
        view.blend(a["color"]["a"], lambda im, a=a, T=T, tip=tip: cv2.arrowedLine(
            im, view.px(*T[:2, 3]), view.px(*tip[:2]), _bgr(a["color"]), 2, cv2.LINE_AA, tipLength=0.3))
    for t in e["texts"]:
        T = F @ _rigid(t["pose"], "position", "orientation")
        u, v = view.px(*T[:2, 3])
        cv2.putText(view.img, t["text"], (u + 6, v - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, _bgr(t["color"]), 1,
                    cv2.LINE_AA)


def draw_frame(frame: Frame, width: int = 900, bounds: tuple[float, float, float, float] | None = None) -> np.ndarray:
    """The frame drawn top-down as a BGR image `width` pixels wide; `bounds` (x0, x1, y0, y1) in metres of
    `ego_ground`, or the extent of what is drawn."""
    to_root = frames_to_root(frame.messages.get(TF_TOPIC))
    entities = [e for topic, m in sorted(frame.messages.items()) if topic != TF_TOPIC for e in m["entities"]]
    if bounds is None:
        pts = [T[:2, 3] for T in to_root.values()]
        for e in entities:
            F = to_root.get(e["frame_id"])
            if F is not None:
                for ln in e["lines"]:
                    pts += list(_points(F @ _rigid(ln["pose"], "position", "orientation"), ln["points"])[:, :2])
        xy = np.array(pts).reshape(-1, 2)
        lo, hi = xy.min(axis=0) - 1.0, xy.max(axis=0) + 1.0
        bounds = (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
    view = TopDown(bounds, width)
    view.grid()
    # what lies underneath first: the cameras, the forecasts' ellipses and paths, the fused tracks, then the
    # cameras' own tracks (which a 3-D view shows inside the translucent fused ones)
    order = {"camera": 0, "forecast": 1, "fused": 2}
    for e in sorted(entities, key=lambda e: order.get(e["id"].split("/", 1)[0], 3)):
        draw_entity(view, e, to_root)
    return view.img


def legend(img: np.ndarray, lines: list[tuple[str, tuple[int, int, int]]]) -> np.ndarray:
    """`img` with a strip of text lines (text, BGR colour) below it."""
    strip = np.full((22 * len(lines) + 10, img.shape[1], 3), 18, np.uint8)
    for i, (text, bgr) in enumerate(lines):
        cv2.putText(strip, text, (10, 22 * (i + 1)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, bgr, 1, cv2.LINE_AA)
    return np.vstack([img, strip])
