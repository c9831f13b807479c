"""Reading a `coop simulate` recording: per camera its TrackBatches, features and ground truth by tick.

The truth channel (`coop/<site>/<cam>/truth`, `coop.SimTruth`, defined in `shared.wire.sim_truth`) holds
per grid tick every pedestrian present, in that camera's OpenCV frame (m), with `in_view` (inside the image
and range) and `visible` (in view, not behind a wall, not in an occlusion window), and the true relative pose
of every other camera, X_other = R X_this + t.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared import keys
from shared.errors import ConfigError, MessageError
from shared.recording import read_records
from shared.wire import (
    FEATURES,
    SIM_TRUTH,
    TRACK_BATCH,
    Features,
    SimTruth,
    TrackBatch,
    TruthPedestrian,
    decode,
    decode_features,
)


@dataclass
class CameraRecord:
    """One camera's part of a recording."""

    name: str
    batches: dict[int, TrackBatch] = field(default_factory=dict)  # tick -> batch
    truth: dict[int, dict[int, TruthPedestrian]] = field(default_factory=dict)  # tick -> id -> truth
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # other -> (R, t), true
    features: list[Features] = field(default_factory=list)  # in recording order (fresh frames)


@dataclass
class SimRun:
    """A whole recording: site and cameras (in the order they first appear)."""

    path: Path
    site: str
    cameras: dict[str, CameraRecord]

    def ticks(self) -> list[int]:
        """Every tick some camera has a batch for, sorted."""
        return sorted({k for c in self.cameras.values() for k in c.batches})

    def camera(self, name: str) -> CameraRecord:
        if name not in self.cameras:
            raise ConfigError(f"{self.path}: recording has no camera {name!r} (cameras: {list(self.cameras)})")
        return self.cameras[name]


def load_sim_run(path: str | Path) -> SimRun:
    """Read a recording written by `coop simulate`; ConfigError if it is not one."""
    path = Path(path)
    cameras: dict[str, CameraRecord] = {}
    site = ""
    try:
        records = list(read_records(path))
    except (OSError, Exception) as exc:  # the mcap reader raises its own types on a damaged file
        raise ConfigError(f"{path}: not a readable MCAP file ({exc})") from None
    for rec in records:
        parts = rec.topic.split("/")
        agent = keys.agent_of(rec.topic)
        if agent is None:
            continue
        site = parts[1]
        cam = cameras.setdefault(agent, CameraRecord(agent))
        leaf = keys.leaf_of(rec.topic)
        where = f"{path}: {rec.topic}"
        try:
            if leaf == TRACK_BATCH.leaf:
                b = decode(rec.data, TrackBatch)
                cam.batches[b.header.tick] = b
            elif leaf == FEATURES.leaf:
                cam.features.append(decode_features(rec.data))
            elif leaf == SIM_TRUTH.leaf:
                truth = decode(rec.data, SimTruth)
                cam.truth[truth.tick] = {p.id: p for p in truth.pedestrians}
                cam.poses = truth.poses
        except MessageError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    if not cameras:
        raise ConfigError(f"{path}: no camera traffic (coop/<site>/<camera>/...) in this recording")
    return SimRun(path, site, cameras)
