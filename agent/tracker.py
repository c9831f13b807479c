"""Multi-object tracker: constant-velocity Kalman filters, gated assignment, birth and death.

State per track: [x, y, z, vx, vy, vz] in the camera frame (m, m/s). Detections are associated by the
Hungarian method on Mahalanobis distances, gated at a chi-square bound; unmatched detections start
tentative tracks, confirmed after `min_hits` updates; confirmed tracks coast on prediction and die after
`max_coast_s` without an update. Where detections come with an appearance descriptor (colour of coat and
trousers), a track keeps a running mean of its own and a gated pair costs also
`appearance_weight * min(|a_track - a_det|^2 / appearance_scale^2, 25)`: two people who pass close keep
their identities by what they look like (off by default: weight 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from agent.config import TrackerConfig


@dataclass
class Track:
    id: int
    x: np.ndarray  # (6,) state
    P: np.ndarray  # (6, 6) covariance
    t: float  # time of the state (s)
    last_update: float
    hits: int = 1
    misses: int = 0
    confirmed: bool = False
    updated: bool = True  # updated by a detection in the latest frame
    history: list[tuple[float, np.ndarray]] = field(default_factory=list)  # (t, position) after each frame
    appearance: np.ndarray | None = None  # running mean of its detections' appearance descriptors

    @property
    def position(self) -> np.ndarray:
        return self.x[:3]

    @property
    def velocity(self) -> np.ndarray:
        return self.x[3:]


def _transition(dt: float, accel_std: float) -> tuple[np.ndarray, np.ndarray]:
    F = np.eye(6)
    F[:3, 3:] = dt * np.eye(3)
    q = accel_std**2
    Q = np.zeros((6, 6))
    Q[:3, :3] = q * dt**4 / 4 * np.eye(3)
    Q[:3, 3:] = Q[3:, :3] = q * dt**3 / 2 * np.eye(3)
    Q[3:, 3:] = q * dt**2 * np.eye(3)
    return F, Q


H = np.hstack([np.eye(3), np.zeros((3, 3))])


class Tracker:
    """Feed it one frame at a time with `update`; it returns the confirmed tracks after that frame."""

    def __init__(self, config: TrackerConfig) -> None:
        self.config = config
        self.tracks: list[Track] = []
        self._next_id = 1

    def _predict(self, track: Track, t: float) -> None:
        dt = t - track.t
        if dt <= 0:
            return
        F, Q = _transition(dt, self.config.accel_std)
        track.x = F @ track.x
        track.P = F @ track.P @ F.T + Q
        track.t = t

    def update(self, t: float, positions: np.ndarray, covs: np.ndarray | None = None,
               appearance: np.ndarray | None = None) -> list[Track]:
        """One frame at time t (s): detections `positions` (M, 3) with optional covariances (M, 3, 3) and
        appearance descriptors (M, D)."""
        cfg = self.config
        positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        looks = None
        if appearance is not None and cfg.appearance_weight > 0:
            looks = np.asarray(appearance, dtype=float).reshape(len(positions), -1)
        R_default = cfg.meas_std**2 * np.eye(3)
        Rs = np.asarray(covs, dtype=float) if covs is not None else np.broadcast_to(R_default, (len(positions), 3, 3))
        for tr in self.tracks:
            self._predict(tr, t)
            tr.updated = False
        matches: list[tuple[int, int]] = []
        if self.tracks and len(positions):
            # every (track, detection) pair at once: innovation covariance S, squared Mahalanobis distance m
            pos_cov = np.array([tr.P[:3, :3] for tr in self.tracks])
            pred = np.array([tr.position for tr in self.tracks])
            S = pos_cov[:, None, :, :] + Rs[None, :, :, :]
            d = positions[None, :, :] - pred[:, None, :]
            m = np.einsum("tmi,tmi->tm", d, np.linalg.solve(S, d[..., None])[..., 0])
            # prefer confirmed tracks over tentative ones at equal distance
            cost = m + np.array([0.0 if tr.confirmed else 1.0 for tr in self.tracks])[:, None]
            if looks is not None:
                for i, tr in enumerate(self.tracks):
                    if tr.appearance is not None:
                        a = np.sum((tr.appearance[None, :] - looks) ** 2, axis=1) / cfg.appearance_scale**2
                        cost[i] += cfg.appearance_weight * np.minimum(a, 25.0)
            cost = np.where(m <= cfg.gate_chi2, cost, 1e9)
            rows, cols = linear_sum_assignment(cost)
            matches = [(int(i), int(j)) for i, j in zip(rows, cols) if cost[i, j] < 1e9]
        matched_dets = {j for _, j in matches}
        for i, j in matches:
            tr = self.tracks[i]
            S = H @ tr.P @ H.T + Rs[j]
            K = tr.P @ H.T @ np.linalg.inv(S)
            tr.x = tr.x + K @ (positions[j] - tr.position)
            tr.P = (np.eye(6) - K @ H) @ tr.P
            tr.hits += 1
            tr.misses = 0
            tr.updated = True
            tr.last_update = t
            if looks is not None:
                keep = cfg.appearance_memory
                tr.appearance = looks[j].copy() if tr.appearance is None else keep * tr.appearance + (1 - keep) * looks[j]
            if tr.hits >= cfg.min_hits:
                tr.confirmed = True
        survivors = []
        for tr in self.tracks:
            if not tr.updated:
                tr.misses += 1
            dead = (
                (not tr.confirmed and tr.misses >= cfg.tentative_max_misses)
                or (tr.confirmed and t - tr.last_update > cfg.max_coast_s)
            )
            if not dead:
                survivors.append(tr)
        self.tracks = survivors
        for j, z in enumerate(positions):
            if j in matched_dets:
                continue
            P0 = np.zeros((6, 6))
            P0[:3, :3] = Rs[j]
            P0[3:, 3:] = 1.5**2 * np.eye(3)  # walking speed is unknown at birth: about 1.5 m/s either way
            self.tracks.append(Track(self._next_id, np.concatenate([z, np.zeros(3)]), P0, t, t,
                                     confirmed=cfg.min_hits <= 1,
                                     appearance=None if looks is None else looks[j].copy()))
            self._next_id += 1
        for tr in self.tracks:
            tr.history.append((t, tr.position.copy()))
            del tr.history[:-2]
        return [tr for tr in self.tracks if tr.confirmed]
