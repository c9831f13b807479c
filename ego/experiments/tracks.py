"""Per-pedestrian series from a recording: which camera track is which pedestrian, and in which frame.

A camera's tracks carry its own local ids; the evaluation needs the pedestrian each sample belongs to. At
every tick the camera's tracks are matched to the ground-truth pedestrians of that camera's truth message
(Hungarian assignment on the 3-D distance in the camera frame, gated), the way multi-object tracking is
scored. Frames: camera samples are OpenCV camera frame (m); ground positions are the ego camera's ground
plane (x right, z forward of the level frame, `shared.geometry.camera_to_ground`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from ego.experiments.sim_recording import CameraRecord
from shared.geometry import (
    camera_cov_to_ground,
    camera_to_ground,
    into_reference,
    rotate_covariances_into_reference,
    rotate_vectors_into_reference,
)

MATCH_GATE_M = 1.0  # a track more than this far from every pedestrian is a false or confused track


@dataclass
class PedTrack:
    """One camera's samples of one pedestrian: ticks (T,), p and v (T, 3) camera frame (m, m/s), cov (T, 3, 3)
    m^2 (the tracker's, NaN-free), visible (T,) (updated by a detection at the tick, not coasting)."""

    ticks: np.ndarray
    p: np.ndarray
    v: np.ndarray
    cov: np.ndarray
    visible: np.ndarray

    def at(self, ticks: np.ndarray) -> np.ndarray:
        """Indices of `ticks` (all of which must be present) in this series."""
        index = {int(k): i for i, k in enumerate(self.ticks)}
        return np.array([index[int(k)] for k in ticks], dtype=int)


def match_ids(points: np.ndarray, truth: np.ndarray, gate_m: float = MATCH_GATE_M) -> list[tuple[int, int]]:
    """(row in points, row in truth) pairs of the gated minimum-distance assignment; points (N, d), truth (M, d)."""
    if len(points) == 0 or len(truth) == 0:
        return []
    cost = np.linalg.norm(points[:, None, :] - truth[None, :, :], axis=-1)
    rows, cols = linear_sum_assignment(np.where(cost <= gate_m, cost, 1e6))
    return [(int(i), int(j)) for i, j in zip(rows, cols) if cost[i, j] <= gate_m]


def pedestrian_tracks(cam: CameraRecord, gate_m: float = MATCH_GATE_M) -> dict[int, PedTrack]:
    """Truth id -> that pedestrian's samples in camera `cam`'s tracks (matched per tick, see module)."""
    rows: dict[int, list[tuple[int, np.ndarray, np.ndarray, np.ndarray, bool]]] = {}
    for tick in sorted(cam.batches):
        batch = cam.batches[tick]
        truth = cam.truth.get(tick, {})
        if not batch.tracks or not truth:
            continue
        ids = sorted(truth)
        pts = np.array([tr.p for tr in batch.tracks])
        for i, j in match_ids(pts, np.array([truth[k].p for k in ids]), gate_m):
            tr = batch.tracks[i]
            cov = tr.cov if tr.cov is not None else 0.3**2 * np.eye(3)
            rows.setdefault(ids[j], []).append((tick, tr.p, tr.v, cov, tr.visible))
    out = {}
    for pid, r in rows.items():
        out[pid] = PedTrack(np.array([x[0] for x in r]), np.array([x[1] for x in r], dtype=float),
                            np.array([x[2] for x in r], dtype=float), np.array([x[3] for x in r], dtype=float),
                            np.array([x[4] for x in r], dtype=bool))
    return out


def to_ego_ground(R: np.ndarray, t: np.ndarray, p: np.ndarray, pitch_down_deg: float = 0.0) -> np.ndarray:
    """Camera-C points (N, 3) -> ego ground (N, 2) m with C's pose X_C = R X_ego + t."""
    return camera_to_ground(into_reference(R, t, p), pitch_down_deg)


def states_in_ego(track: PedTrack, R: np.ndarray, t: np.ndarray, pitch_down_deg: float = 0.0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """A track's {x, y, u, v} (T, 4) in the ego ground frame (m, m/s) and its position covariance (T, 2, 2) m^2."""
    pos = to_ego_ground(R, t, track.p, pitch_down_deg)
    vel = camera_to_ground(rotate_vectors_into_reference(R, track.v), pitch_down_deg)
    cov = camera_cov_to_ground(rotate_covariances_into_reference(R, track.cov), pitch_down_deg)
    return np.concatenate([pos, vel], axis=1), cov


def truth_ground(cam: CameraRecord, pitch_down_deg: float = 0.0) -> dict[int, dict[int, np.ndarray]]:
    """tick -> truth id -> (2,) ground position (m) in camera `cam`'s ground frame (every pedestrian present)."""
    out = {}
    for tick, peds in cam.truth.items():
        if peds:
            ids = sorted(peds)
            g = camera_to_ground(np.array([peds[i].p for i in ids]), pitch_down_deg)
            out[tick] = {i: g[n] for n, i in enumerate(ids)}
        else:
            out[tick] = {}
    return out


def truth_future(truth: dict[int, dict[int, np.ndarray]], pid: int, tick: int, steps: int) -> np.ndarray | None:
    """(steps, 2) truth positions of `pid` at ticks tick+1 ... tick+steps, or None if any is missing."""
    out = []
    for k in range(tick + 1, tick + steps + 1):
        p = truth.get(k, {}).get(pid)
        if p is None:
            return None
        out.append(p)
    return np.array(out)
