"""The ego's view as a Foxglove 3-D scene: coop messages in, `foxglove.SceneUpdate`/`FrameTransforms` out.

`build_scene` is a pure function of one ego tick's decoded messages (its ForecastBatch, the TrackBatches it
used, the poses known then); `SceneStream` feeds it from a stream of recorded messages, in file order, and is
what both the live ego (each message as it records it) and `coop export-scene` (a recording read back) run,
so the two write the same scene for the same messages.

Frames: `ego_ground` is the root, the ego's ground plane as its forecasts use it (x = the level camera's
right, y = its forward, z up; origin at the ego camera); the ego camera's OpenCV frame hangs under it, and
every other camera under the ego camera by its pose. Tracks, fused tracks and forecasts are drawn in
`ego_ground` at z = 0 (the plane the ego fuses in, through the ego camera); each camera's frustum in its
own frame. Every message is stamped with the log time of the ForecastBatch it comes from.
"""

from __future__ import annotations

import gc
import zlib
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Final

import msgspec
import numpy as np

from ego.config import FrustumConfig
from ego.fusion import observations_from_batch
from ego.scene.schemas import FRAME_TRANSFORMS, SCENE_UPDATE, schema_bytes
from shared import keys
from shared.errors import MessageError
from shared.geometry import level_from_camera
from shared.recording import ChannelSchema
from shared.wire import TRACK_BATCH, ForecastBatch, PoseEstimate, TrackBatch, decode

ROOT_FRAME: Final = "ego_ground"
TF_TOPIC: Final = "/tf"
CAMERAS_TOPIC: Final = "/scene/cameras"
FUSED_TOPIC: Final = "/scene/fused_tracks"
FORECASTS_TOPIC: Final = "/scene/forecast_paths"


def tracks_topic(agent: str) -> str:
    """The topic of one agent's tracks (its leaf is no wire message's: `<agent>_tracks`)."""
    return f"/scene/{agent}_tracks"


# colours (r, g, b): what the ego camera sees, what it does not, and one per camera (its view and tracks)
VISIBLE: Final = (0.18, 0.80, 0.25)
HIDDEN: Final = (1.00, 0.33, 0.10)
# no green, orange or red among the agents' colours: those say seen / hidden
AGENT_PALETTE: Final = ((1.00, 0.55, 0.80), (0.20, 0.85, 0.95), (0.75, 0.40, 1.00), (0.90, 0.90, 0.60),
                        (0.95, 0.85, 0.20), (0.70, 0.70, 0.70), (0.30, 0.55, 1.00), (0.50, 0.35, 0.90))
# per forecast step: the 1-sigma ellipse (Mahalanobis radius 1) as a flat disc, the 2-sigma one as its outline
ONE_SIGMA_ALPHA: Final = 0.22
TWO_SIGMA_ALPHA: Final = 0.55
_LOOP: Final = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)  # the points of an outline

# ground-plane coordinates (x right, y forward, z up) from the level camera frame (x right, y down, z forward)
_GROUND_FROM_LEVEL: Final = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def agent_colour(agent: str) -> tuple[float, float, float]:
    """A colour of AGENT_PALETTE chosen by the agent's name alone (the same in every file and run)."""
    return AGENT_PALETTE[zlib.crc32(agent.encode()) % len(AGENT_PALETTE)]


@dataclass(frozen=True)
class SceneSettings:
    """What the scene needs beyond the messages: the ego camera's downward pitch (as in the ego config) and
    the frustum drawn for every camera."""

    ground_pitch_down_deg: float = 0.0
    frustum: FrustumConfig = field(default_factory=FrustumConfig)


SCENE_UPDATE_SCHEMA: Final = ChannelSchema(SCENE_UPDATE, schema_bytes("SceneUpdate"))
FRAME_TRANSFORMS_SCHEMA: Final = ChannelSchema(FRAME_TRANSFORMS, schema_bytes("FrameTransforms"))


@dataclass(frozen=True)
class SceneMessage:
    """One scene message: its topic, its channel's schema (SceneUpdate or FrameTransforms), JSON bytes and
    log time (ns)."""

    topic: str
    schema: ChannelSchema
    data: bytes
    log_time_ns: int


# --- JSON pieces (floats rounded: 1 mm, 1e-4 of a quaternion, are far below what a viewer shows) ---

def _time(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _vec(x: float, y: float, z: float) -> dict[str, float]:
    return {"x": round(float(x), 3), "y": round(float(y), 3), "z": round(float(z), 3)}


def _quat(q: np.ndarray | tuple[float, float, float, float]) -> dict[str, float]:
    return {"x": round(float(q[0]), 4), "y": round(float(q[1]), 4), "z": round(float(q[2]), 4),
            "w": round(float(q[3]), 4)}


def _yaw(angle: float) -> dict[str, float]:
    return _quat((0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)))


_IDENTITY: Final = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, orientation: dict[str, float] | None = None) -> dict[str, Any]:
    return {"position": _vec(x, y, z), "orientation": orientation or _IDENTITY}


def _colour(rgb: tuple[float, float, float], a: float = 1.0) -> dict[str, float]:
    return {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": a}


def _entity(stamp_ns: int, frame: str, eid: str, metadata: dict[str, str], primitives: dict[str, list[dict[str, Any]]],
            frame_locked: bool = False) -> dict[str, Any]:
    """A SceneEntity with every field the schema requires; `primitives` by field name ({"spheres": [...]})."""
    e: dict[str, Any] = {
        "timestamp": _time(stamp_ns), "frame_id": frame, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": frame_locked, "metadata": [{"key": k, "value": v} for k, v in metadata.items()],
    }
    for name in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        e[name] = primitives.get(name, [])
    return e


def _sphere(x: float, y: float, diameter: float, rgb: tuple[float, float, float], a: float) -> dict[str, Any]:
    return {"pose": _pose(x, y, 0.0), "size": _vec(diameter, diameter, diameter), "color": _colour(rgb, a)}


def _arrow(x: float, y: float, u: float, v: float, seconds: float, rgb: tuple[float, float, float]) -> dict[str, Any]:
    """An arrow from (x, y) along velocity (u, v), as long as the way covered in `seconds`."""
    return {"pose": _pose(x, y, 0.0, _yaw(float(np.arctan2(v, u)))), "shaft_length": round(float(np.hypot(u, v) * seconds), 3),
            "shaft_diameter": 0.04, "head_length": 0.12, "head_diameter": 0.1, "color": _colour(rgb, 0.9)}


def _line(points: list[dict[str, float]], rgb: tuple[float, float, float], kind: int = 0,
          thickness: float = 0.05, a: float = 1.0, pose: dict[str, Any] | None = None) -> dict[str, Any]:
    return {"type": kind, "pose": pose or _pose(), "thickness": thickness, "scale_invariant": False, "points": points,
            "color": _colour(rgb, a), "colors": [], "indices": []}


def _text(x: float, y: float, z: float, text: str, rgb: tuple[float, float, float], size: float = 0.3) -> dict[str, Any]:
    return {"pose": _pose(x, y, z), "billboard": True, "font_size": size, "scale_invariant": False,
            "color": _colour(rgb), "text": text}


def _update(stamp_ns: int, entities: list[dict[str, Any]]) -> dict[str, Any]:
    """A SceneUpdate that replaces everything its topic showed before with `entities`."""
    return {"deletions": [{"timestamp": _time(stamp_ns), "type": 1, "id": ""}], "entities": entities}


# --- geometry ---

def quaternion(R: np.ndarray) -> np.ndarray:
    """A 3 x 3 rotation matrix -> unit quaternion (x, y, z, w), w >= 0."""
    R = np.asarray(R, dtype=float)
    w = np.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2
    y = np.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2
    z = np.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2
    x = np.copysign(x, R[2, 1] - R[1, 2])
    y = np.copysign(y, R[0, 2] - R[2, 0])
    z = np.copysign(z, R[1, 0] - R[0, 1])
    q = np.array([x, y, z, w])
    return q / np.linalg.norm(q)


def ellipses(covs: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The k-sigma ellipses of 2 x 2 covariances (..., 2, 2) m^2: full axis lengths (major, minor) in m and
    the major axis' angle from +x in radians, each of shape (...). From the eigen-decomposition C = V diag(l) V^T:
    the semi-axes are k sqrt(l) along the eigenvectors."""
    vals, vecs = np.linalg.eigh(np.asarray(covs, dtype=float))  # ascending: column 1 is the major axis
    vals = np.clip(vals, 0.0, None)
    major = 2 * k * np.sqrt(vals[..., 1])
    minor = 2 * k * np.sqrt(vals[..., 0])
    angle = np.arctan2(vecs[..., 1, 1], vecs[..., 0, 1])
    return major, minor, angle


def frustum_points(f: FrustumConfig) -> list[dict[str, float]]:
    """The frustum of a camera as a LINE_LIST in its OpenCV frame: 4 rays from the centre and the far
    rectangle at `range_m` along z."""
    hx = f.range_m * np.tan(np.radians(f.hfov_deg) / 2)
    hy = f.range_m * np.tan(np.radians(f.vfov_deg) / 2)
    corners = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
    pts = []
    for cx, cy in corners:
        pts += [_vec(0, 0, 0), _vec(cx, cy, f.range_m)]
    for i in range(4):
        (ax, ay), (bx, by) = corners[i], corners[(i + 1) % 4]
        pts += [_vec(ax, ay, f.range_m), _vec(bx, by, f.range_m)]
    return pts


def _transform(stamp_ns: int, parent: str, child: str, R: np.ndarray, t: np.ndarray) -> dict[str, Any]:
    """FrameTransform: `child`'s axes and origin in `parent` (X_parent = R X_child + t)."""
    return {"timestamp": _time(stamp_ns), "parent_frame_id": parent, "child_frame_id": child,
            "translation": _vec(*t), "rotation": _quat(quaternion(R))}


def encode_scene(obj: dict[str, Any]) -> bytes:
    """A scene message's compact JSON bytes (msgspec: the same bytes for the same dict, every time)."""
    return msgspec.json.encode(obj)



# --- one tick ---

def build_scene(stamp_ns: int, forecast: ForecastBatch, batches: list[TrackBatch], poses: dict[str, PoseEstimate],
                ego_camera: str | None, settings: SceneSettings) -> list[SceneMessage]:
    """The scene of one ego tick as encoded messages (compact JSON); see `scene_dicts`."""
    return [SceneMessage(topic, schema, encode_scene(obj), stamp_ns)
            for topic, schema, obj in scene_dicts(stamp_ns, forecast, batches, poses, ego_camera, settings)]


@contextmanager
def _collector_paused() -> Iterator[None]:
    """A scene is thousands of small dicts without cycles: while they are built, the cyclic garbage collector
    would walk them again and again to free nothing (half the time of a 100-pedestrian tick)."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def scene_dicts(stamp_ns: int, forecast: ForecastBatch, batches: list[TrackBatch], poses: dict[str, PoseEstimate],
                ego_camera: str | None, settings: SceneSettings) -> list[tuple[str, ChannelSchema, dict[str, Any]]]:
    """The scene of one ego tick (see `_scene_dicts`), built with the garbage collector paused."""
    with _collector_paused():
        return _scene_dicts(stamp_ns, forecast, batches, poses, ego_camera, settings)


def _scene_dicts(stamp_ns: int, forecast: ForecastBatch, batches: list[TrackBatch], poses: dict[str, PoseEstimate],
                 ego_camera: str | None, settings: SceneSettings) -> list[tuple[str, ChannelSchema, dict[str, Any]]]:
    """The scene of one ego tick, a pure function of its messages: (topic, schema, message as a dict).

    stamp_ns: the log time of the ForecastBatch (every message and entity is stamped with it); batches: the
    TrackBatches the tick used (the batch's `inputs`); poses: the latest PoseEstimate per camera, X_camera =
    R X_ego + t (the ego camera's own is the identity); ego_camera: its name (None while no pose has told it,
    and then no camera, frame or agent track is drawn). Returns, in this order: /tf, /scene/cameras, one
    /scene/<agent>_tracks per camera with a pose, /scene/fused_tracks, /scene/forecast_paths.
    """
    out: list[tuple[str, ChannelSchema, dict[str, Any]]] = []
    placed = dict(sorted(poses.items()))
    if ego_camera is not None:
        tf = [_transform(stamp_ns, ROOT_FRAME, ego_camera,
                         _GROUND_FROM_LEVEL @ level_from_camera(settings.ground_pitch_down_deg), np.zeros(3))]
        cams = []
        for cam, p in placed.items():
            if cam != ego_camera:
                R = np.asarray(p.R, dtype=float).reshape(3, 3)
                tf.append(_transform(stamp_ns, ego_camera, cam, R.T, -R.T @ np.asarray(p.t, dtype=float)))
            rgb = agent_colour(cam)
            label = f"{cam} (ego)" if cam == ego_camera else cam
            prims = {"lines": [_line(frustum_points(settings.frustum), rgb, kind=2, thickness=0.03, a=0.8)],
                     "texts": [_text(0.0, -0.3, 0.0, label, rgb)]}
            cams.append(_entity(stamp_ns, cam, f"camera/{cam}", {"camera": cam, "pose": p.source}, prims,
                                frame_locked=True))
        out.append((TF_TOPIC, FRAME_TRANSFORMS_SCHEMA, {"transforms": tf}))
        out.append((CAMERAS_TOPIC, SCENE_UPDATE_SCHEMA, _update(stamp_ns, cams)))
        by_agent = {b.header.sender: b for b in batches}
        for cam, p in placed.items():
            entities = []
            b = by_agent.get(cam)
            if b is not None:
                rgb = agent_colour(cam)
                R = np.asarray(p.R, dtype=float).reshape(3, 3)
                for o in observations_from_batch(b, R, np.asarray(p.t, dtype=float), settings.ground_pitch_down_deg):
                    x, y = o.position
                    u, v = o.velocity
                    prims = {"spheres": [_sphere(x, y, 0.25, rgb, 0.9 if o.visible else 0.35)]}
                    if np.hypot(u, v) > 0.05:
                        prims["arrows"] = [_arrow(x, y, u, v, 1.0, rgb)]
                    entities.append(_entity(stamp_ns, ROOT_FRAME, f"{cam}/{o.local_id}",
                                            {"agent": cam, "id": str(o.local_id), "visible": str(o.visible).lower(),
                                             "tick": str(b.header.tick)}, prims))
            out.append((tracks_topic(cam), SCENE_UPDATE_SCHEMA, _update(stamp_ns, entities)))
    fused, paths = [], []
    fs = forecast.forecasts
    if fs:
        # every number of the ellipses at once, rounded as arrays (Python's round() per float is the cost else)
        covs = np.array([f.covs for f in fs], dtype=float)
        major, minor, angle = ellipses(covs, 1.0)  # full 1-sigma axes = the 2-sigma ellipse's semi-axes
        a1, b1 = np.maximum(major, 0.01), np.maximum(minor, 0.01)
        means = np.round(np.array([f.means for f in fs], dtype=float), 3).tolist()
        loops = np.round(np.stack([a1[..., None] * np.cos(_LOOP), b1[..., None] * np.sin(_LOOP)], -1), 3).tolist()
        qz, qw = np.round(np.sin(angle / 2), 4).tolist(), np.round(np.cos(angle / 2), 4).tolist()
        axes = np.round(np.stack([a1, b1], -1), 3).tolist()
    for i, f in enumerate(fs):
        rgb = VISIBLE if f.ego_sees else HIDDEN
        x, y, u, v = (float(c) for c in f.state)
        meta = {"gid": str(f.gid), "sources": ",".join(f.sources), "ego_sees": str(f.ego_sees).lower(),
                "age_s": f"{f.age_s:.1f}", "obs_tick": str(f.obs_tick)}
        fused.append(_entity(stamp_ns, ROOT_FRAME, f"fused/{f.gid}", meta, {
            # translucent, so that the cameras' own tracks show inside it
            "spheres": [_sphere(x, y, 0.4, rgb, 0.6 if f.age_s == 0 else 0.3)],
            "arrows": [_arrow(x, y, u, v, 1.0, rgb)] if np.hypot(u, v) > 0.05 else [],
            "texts": [_text(x, y, 0.45, str(f.gid), rgb, 0.25)]}))
        disc_colour, loop_colour = _colour(rgb, ONE_SIGMA_ALPHA), _colour(rgb, TWO_SIGMA_ALPHA)
        discs, outlines = [], []
        for step, (mx, my) in enumerate(means[i]):
            yaw = {"x": 0.0, "y": 0.0, "z": qz[i][step], "w": qw[i][step]}
            ax, bx = axes[i][step]
            discs.append({"pose": {"position": {"x": mx, "y": my, "z": 0.01}, "orientation": yaw},
                          "size": {"x": ax, "y": bx, "z": 0.01}, "bottom_scale": 1.0, "top_scale": 1.0,
                          "color": disc_colour})
            outlines.append({"type": 1, "pose": {"position": {"x": mx, "y": my, "z": 0.02}, "orientation": yaw},
                             "thickness": 0.02, "scale_invariant": False,
                             "points": [{"x": px, "y": py, "z": 0.0} for px, py in loops[i][step]],
                             "color": loop_colour, "colors": [], "indices": []})
        path = [_vec(x, y, 0.03)] + [{"x": mx, "y": my, "z": 0.03} for mx, my in means[i]]
        paths.append(_entity(stamp_ns, ROOT_FRAME, f"forecast/{f.gid}", meta,
                             {"lines": [_line(path, rgb), *outlines], "cylinders": discs}))
    out.append((FUSED_TOPIC, SCENE_UPDATE_SCHEMA, _update(stamp_ns, fused)))
    out.append((FORECASTS_TOPIC, SCENE_UPDATE_SCHEMA, _update(stamp_ns, paths)))
    return out


# --- a stream of recorded messages ---

class SceneStream:
    """Feeds `build_scene` from recorded messages in file order: keeps the latest pose per camera and the
    recent TrackBatches, and on each ForecastBatch of ego `ego` at `site` returns that tick's scene. The same
    messages give the same scene, live or read back from a file."""

    KEEP_BATCHES = 16  # per agent: a tick's inputs are batches of that tick, received just before it

    def __init__(self, site: str, ego: str, settings: SceneSettings) -> None:
        self.site = site
        self.ego = ego
        self.settings = settings
        self.poses: dict[str, PoseEstimate] = {}
        self.ego_camera: str | None = None
        self.batches: dict[str, deque[TrackBatch]] = {}
        self.forecasts_topic = keys.forecasts(site, ego)
        self.poses_topic = keys.poses(site, ego)
        self.skipped = 0  # messages that did not decode (a recording holds only valid ones, a file may not)

    def feed(self, topic: str, data: bytes, log_time_ns: int) -> list[SceneMessage]:
        """One recorded message; the scene messages it completes (only a ForecastBatch completes any)."""
        try:
            if topic == self.forecasts_topic:
                fb = decode(data, ForecastBatch)
                used = []
                for agent, seq in fb.inputs:
                    # the latest batch of that (agent, seq): a restarted agent counts its seq from 0 again
                    b = next((b for b in reversed(self.batches.get(agent, ())) if b.header.seq == seq), None)
                    if b is not None:
                        used.append(b)
                return build_scene(log_time_ns, fb, used, self.poses, self.ego_camera, self.settings)
            if topic == self.poses_topic:
                p = decode(data, PoseEstimate)
                if self.ego_camera is None:
                    self.ego_camera = p.reference
                if p.reference == self.ego_camera:
                    self.poses[p.camera] = p
                return []
            k = keys.parse(topic)
            if k is not None and k.site == self.site and k.publisher == "agent" and k.leaf == TRACK_BATCH.leaf:
                b = decode(data, TrackBatch)
                if b.header.sender == k.name:
                    self.batches.setdefault(k.name, deque(maxlen=self.KEEP_BATCHES)).append(b)
        except MessageError:
            self.skipped += 1
        return []


def is_scene_topic(topic: str) -> bool:
    """Whether a topic is one of the scene's (the coop channels all start with `coop/`)."""
    return topic == TF_TOPIC or topic.startswith("/scene/")
