"""The pose registry: where every other camera sits relative to the ego camera.

A pose (R, t) of camera C maps ego-camera points to C's: X_C = R X_ego + t, so C's observations come into
the ego frame as X_ego = R^T (X_C - t). The ego's own camera has the identity. Sources, strongest first:
configured (surveyed) poses, never overwritten; poses estimated from shared features (directly with the
ego, or chained through a camera that sees both); poses from pedestrians both cameras track (`tracks`,
ego/track_pose.py: where features give none, replaced by a features estimate when one comes); poses stored
in the state file by an earlier run. The
registry persists itself atomically (write, fsync, rename) so a restart needs no other camera.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ego.config import EgoConfig
from shared.errors import ConfigError
from shared.geometry import euler_to_matrix, is_rotation
from shared.keys import check_name
from shared.scenario import load_scenario, relative_pose
from shared.wire import Header, PoseEstimate
from shared.wire.poses import MAXIMA

log = logging.getLogger("coop-ego.registry")
STATE_SCHEMA = "coop.pose_registry/1"


@dataclass
class PoseEntry:
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,) m
    source: str  # configured | estimated | chained | tracks | stored
    rot_std_deg: float = 0.0
    trans_std_m: float = 0.0
    inliers: int = 0
    residual: float = 0.0
    estimated_at: float = 0.0
    via: str = ""  # for a chained pose: the camera it was chained through


# Two distinct cameras cannot sit within a centimetre of each other looking the same way: such a pose is
# another camera's view relabelled (an impostor serving the ego camera's features as its own).
SAME_PLACE_M = 0.01
SAME_PLACE_DEG = 0.1


def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle of rotation R (3, 3), degrees in [0, 180]."""
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def same_place(R: np.ndarray, t: np.ndarray) -> bool:
    """Whether pose (R, t) puts the camera where the reference camera is (identity, zero translation)."""
    return float(np.linalg.norm(t)) < SAME_PLACE_M and rotation_angle_deg(R) < SAME_PLACE_DEG


def agrees(a: PoseEntry, b: PoseEntry, rot_deg: float, trans_m: float) -> bool:
    """Whether poses `a` and `b` of one camera differ by at most `rot_deg` degrees and `trans_m` metres."""
    return rotation_angle_deg(a.R @ b.R.T) <= rot_deg and float(np.linalg.norm(a.t - b.t)) <= trans_m


def compose(outer: PoseEntry, inner: PoseEntry) -> tuple[np.ndarray, np.ndarray]:
    """Chain poses: inner = (R1, t1) maps ego -> B, outer = (R2, t2) maps B -> C; returns ego -> C."""
    return outer.R @ inner.R, outer.R @ inner.t + outer.t


class PoseRegistry:
    def __init__(self, ego_camera: str, state_path: str | Path | None = None) -> None:
        self.ego_camera = ego_camera
        self.state_path = Path(state_path) if state_path else None
        self.entries: dict[str, PoseEntry] = {ego_camera: PoseEntry(np.eye(3), np.zeros(3), "configured")}
        self.version = 0  # bumped on every change, so the daemon knows when to publish
        self.save_error: str | None = None  # why the state file could not be written last time (None: saved)

    def get(self, camera: str) -> PoseEntry | None:
        return self.entries.get(camera)

    def is_configured(self, camera: str) -> bool:
        e = self.entries.get(camera)
        return e is not None and e.source == "configured"

    def set(self, camera: str, entry: PoseEntry, persist: bool = True) -> bool:
        """Store a pose; a configured pose is never replaced by another kind. Returns whether it changed."""
        if self.is_configured(camera) and entry.source != "configured":
            return False
        self.entries[camera] = entry
        self.version += 1
        if persist and entry.source != "configured":
            self.save()
        return True

    def save(self) -> bool:
        """Write the non-configured poses to the state file atomically (a crash leaves old or new, never half);
        False, with the reason in `save_error` (the OS's words), if the disk refuses (read-only, full): the poses stay in memory."""
        if self.state_path is None:
            return True
        data = {
            "schema": STATE_SCHEMA,
            "ego_camera": self.ego_camera,
            "poses": {
                cam: {**{k: v for k, v in asdict(e).items() if k not in ("R", "t")},
                      "R": e.R.reshape(9).tolist(), "t": e.t.reshape(3).tolist()}
                for cam, e in sorted(self.entries.items())
                if e.source != "configured"
            },
        }
        tmp = self.state_path.with_suffix(self.state_path.suffix + ".tmp")
        try:
            self.state_path.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "w") as f:
                json.dump(data, f, indent=1)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.state_path)
        except OSError as exc:
            self.save_error = exc.strerror or str(exc)
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)
            return False
        self.save_error = None
        return True

    def load(self) -> int:
        """Load stored poses (source 'stored') for cameras without a configured pose; returns how many.
        A damaged or foreign state file raises ConfigError naming it."""
        if self.state_path is None or not self.state_path.exists():
            return 0
        where = str(self.state_path)
        try:
            data = json.loads(self.state_path.read_text())
        except (OSError, ValueError, RecursionError) as exc:  # RecursionError: deep nesting (tests/test_fuzz.py)
            raise ConfigError(f"{where}: pose registry state is not readable JSON ({str(exc)[:120]})") from None
        if not isinstance(data, dict) or data.get("schema") != STATE_SCHEMA:
            raise ConfigError(f"{where}: expected a {STATE_SCHEMA} state file")
        if data.get("ego_camera") != self.ego_camera:
            raise ConfigError(f"{where}: state of ego camera {data.get('ego_camera')!r}, not {self.ego_camera!r}")
        n = 0
        poses = data.get("poses", {})
        if not isinstance(poses, dict):
            raise ConfigError(f"{where}: poses: expected a mapping of camera names, got {type(poses).__name__}")
        for cam, p in poses.items():
            try:
                check_name("camera", cam)
                R = np.array(p["R"], dtype=float).reshape(3, 3)
                t = np.array(p["t"], dtype=float).reshape(3)
                # the wire's bound on positions: a pose beyond it could not even be published
                if not (is_rotation(R, 1e-5) and np.all(np.isfinite(t)) and np.abs(t).max() <= 1e4):
                    raise ValueError("not a rigid transform")
                names = ("rot_std_deg", "trans_std_m", "residual", "estimated_at", "inliers")
                figures = [float(p.get(k, 0.0)) for k in names]
                # the PoseEstimate schema's ranges: a stored pose must be publishable
                limits = [MAXIMA[k] for k in names]
                if not all(math.isfinite(x) and 0 <= x <= hi for x, hi in zip(figures, limits)):
                    raise ValueError(f"{', '.join(names)} must be finite and in [0, {limits}], got {figures}")
                entry = PoseEntry(R, t, "stored", figures[0], figures[1], int(figures[4]), figures[2], figures[3],
                                  str(p.get("via", "")))
            except (KeyError, TypeError, ValueError, OverflowError) as exc:
                raise ConfigError(f"{where}: poses.{str(cam)[:64]}: {exc}") from None
            if cam != self.ego_camera and same_place(entry.R, entry.t):
                log.warning("%s: stored pose of %s is the ego camera's own (identity, zero translation): "
                            "suspect, not used; it is estimated again", where, cam)
                continue
            if self.set(cam, entry, persist=False):
                n += 1
        return n

    def to_messages(self, sender: str, seq0: int, tick: int) -> list[PoseEstimate]:
        return [
            PoseEstimate(
                Header(sender, seq0 + i, tick, time.time()), cam, self.ego_camera, e.R, e.t, e.source, True,
                e.rot_std_deg, e.trans_std_m, e.inliers, e.residual, e.estimated_at,
            )
            for i, (cam, e) in enumerate(sorted(self.entries.items()))
        ]


def registry_from_config(cfg: EgoConfig, load_state: bool = False) -> PoseRegistry:
    """Scenario-derived and configured (surveyed) poses, which override everything; then, with
    `load_state`, the poses an earlier run stored, and poses set later are saved there. Without it (replay,
    tools) the registry neither reads nor writes the state file: a replay must not change the live ego's."""
    state = Path(cfg.state_dir) / f"pose_registry-{cfg.name}.json" if load_state else None
    reg = PoseRegistry(cfg.camera, state)
    if cfg.poses_from_scenario:
        scenario = load_scenario(cfg.poses_from_scenario)
        ego_cam = scenario.camera(cfg.camera)
        for name in cfg.agents:
            if name != cfg.camera:
                R, t = relative_pose(ego_cam, scenario.camera(name))
                reg.set(name, PoseEntry(R, t, "configured"), persist=False)
    for name, pose in cfg.poses.items():
        R = euler_to_matrix(list(pose.rpy_deg))
        reg.set(name, PoseEntry(R, np.asarray(pose.t, dtype=float), "configured"), persist=False)
    if load_state:
        n = reg.load()
        if n:
            log.info("loaded %d stored poses from %s", n, reg.state_path)
    return reg
