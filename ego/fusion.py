"""Cross-camera fusion: other cameras' tracks into the ego ground frame, associated into global tracks.

`observations_from_batch` applies the pose (X_ego = R^T (X_C - t), v_ego = R^T v_C, S_ego = R^T S_C R) and
drops to the ego's ground plane. `TrackFusion.step` associates each tick's observations with global tracks
(persisting (agent, local id) links, gated Hungarian assignment for new ones, the ego's own camera first; a
link is broken when its visible observation lies beyond the gate from another camera's visible observation of
the track at the same tick, as when a camera's tracker swapped two people) and
keeps one history per global track, preferring the ego's own visible observation, then another camera's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from shared.geometry import (
    camera_cov_to_ground,
    camera_to_ground,
    into_reference,
    rotate_covariances_into_reference,
    rotate_vectors_into_reference,
)
from shared.timegrid import STEP_S
from shared.wire import TrackBatch


@dataclass(frozen=True)
class Observation:
    """One camera's state of one track at one tick, in the ego ground frame (m, m/s, m^2)."""

    agent: str
    local_id: int
    position: np.ndarray  # (2,)
    velocity: np.ndarray  # (2,)
    cov: np.ndarray  # (2, 2)
    visible: bool


def observations_from_batch(
    batch: TrackBatch, R: np.ndarray, t: np.ndarray, ground_pitch_down_deg: float = 0.0,
    default_std: float = 0.3, rot_std_deg: float = 0.0, trans_std_m: float = 0.0,
) -> list[Observation]:
    """A TrackBatch of camera C with pose (R, t) of C relative to the ego -> ego ground observations.

    The pose's own uncertainty (1-sigma `rot_std_deg`, `trans_std_m`, as the registry reports it) is added to
    each observation's covariance to first order and isotropically: a rotation error of s rad moves a point
    r metres from the ego camera by about r s, a translation error moves it by s_t, so the ground covariance
    gains (s_t^2 + (r s)^2) I."""
    if not batch.tracks:
        return []
    p = np.array([tr.p for tr in batch.tracks])
    v = np.array([tr.v for tr in batch.tracks])
    cov = np.array([tr.cov if tr.cov is not None else default_std**2 * np.eye(3) for tr in batch.tracks])
    p_e = camera_to_ground(into_reference(R, t, p), ground_pitch_down_deg)
    v_e = camera_to_ground(rotate_vectors_into_reference(R, v), ground_pitch_down_deg)
    c_e = camera_cov_to_ground(rotate_covariances_into_reference(R, cov), ground_pitch_down_deg)
    if rot_std_deg > 0 or trans_std_m > 0:
        r = np.linalg.norm(p_e, axis=1)
        extra = trans_std_m**2 + (r * np.radians(rot_std_deg)) ** 2
        c_e = c_e + extra[:, None, None] * np.eye(2)
    return [
        Observation(batch.header.sender, tr.id, p_e[i], v_e[i], c_e[i], tr.visible)
        for i, tr in enumerate(batch.tracks)
    ]


@dataclass
class Sample:
    position: np.ndarray
    velocity: np.ndarray
    cov: np.ndarray
    agent: str
    visible: bool
    sources: tuple[str, ...]
    ego_sees: bool


@dataclass
class GlobalTrack:
    gid: int
    history: dict[int, Sample] = field(default_factory=dict)
    last_tick: int = -1

    def predicted(self, tick: int) -> np.ndarray:
        s = self.history[self.last_tick]
        return s.position + s.velocity * (tick - self.last_tick) * STEP_S


class TrackFusion:
    """Keeps global tracks across ticks. Deterministic: same observations in, same tracks out."""

    def __init__(self, ego_camera: str, gate_m: float, max_age_ticks: int, keep_ticks: int = 8) -> None:
        self.ego_camera = ego_camera
        self.gate_m = gate_m
        self.max_age_ticks = max_age_ticks
        self.keep_ticks = keep_ticks
        self.tracks: dict[int, GlobalTrack] = {}
        self.links: dict[tuple[str, int], tuple[int, int]] = {}  # (agent, local id) -> (gid, last tick seen)
        self._next_gid = 1

    def _rank(self, o: Observation) -> tuple[int, float]:
        own = o.agent == self.ego_camera
        order = {(True, True): 0, (False, True): 1, (True, False): 2, (False, False): 3}[(own, o.visible)]
        return order, float(np.trace(o.cov))

    def _contradicts(self, o: Observation, others: list[Observation]) -> bool:
        """Whether a visible observation lies beyond the gate from another camera's visible one of the same
        global track and tick: two measurements that cannot be one person. (A coasting observation is a
        camera's guess and may drift; it never breaks a link.)"""
        seen = [a for a in others if a.visible]
        return o.visible and bool(seen) and bool(np.linalg.norm(o.position - min(seen, key=self._rank).position) > self.gate_m)

    def step(self, tick: int, observations: list[Observation]) -> None:
        """Associate this tick's observations and append one fused sample per observed global track."""
        agents = sorted({o.agent for o in observations}, key=lambda a: (a != self.ego_camera, a))
        assigned: dict[int, list[Observation]] = {}
        for agent in agents:
            obs = sorted((o for o in observations if o.agent == agent), key=lambda o: o.local_id)
            free: list[Observation] = []
            for o in obs:
                link = self.links.get((agent, o.local_id))
                if link is not None and link[0] in self.tracks and link[0] not in assigned:
                    assigned.setdefault(link[0], []).append(o)
                elif (link is not None and link[0] in assigned and all(a.agent != agent for a in assigned[link[0]])
                      and not self._contradicts(o, assigned[link[0]])):
                    assigned[link[0]].append(o)
                else:
                    free.append(o)
            if free:
                self._associate(tick, agent, free, assigned)
        for gid, obs in assigned.items():
            for o in obs:
                self.links[(o.agent, o.local_id)] = (gid, tick)
            best = min(obs, key=self._rank)
            tr = self.tracks[gid]
            prev = tr.history.get(tick - 1)
            # Backward difference within one camera only: across a switch of cameras the difference would
            # measure the two cameras' disagreement (pose and detection error), not motion; and the new
            # camera's own velocity may be a newborn track's guess. A person does not change pace because
            # another camera took over, so a switch keeps the fused velocity of the tick before.
            if prev is None:
                vel = best.velocity
            elif prev.agent == best.agent:
                vel = (best.position - prev.position) / STEP_S
            else:
                vel = prev.velocity
            tr.history[tick] = Sample(
                best.position, vel, best.cov, best.agent, best.visible,
                tuple(sorted({o.agent for o in obs})),
                any(o.agent == self.ego_camera and o.visible for o in obs),
            )
            tr.last_tick = tick
            for old in [k for k in tr.history if k < tick - self.keep_ticks - self.max_age_ticks]:
                del tr.history[old]
        horizon = tick - self.max_age_ticks - 1
        self.tracks = {g: t for g, t in self.tracks.items() if t.last_tick >= horizon}
        self.links = {k: v for k, v in self.links.items() if v[1] >= horizon and v[0] in self.tracks}

    def _associate(self, tick: int, agent: str, free: list[Observation], assigned: dict[int, list[Observation]]) -> None:
        candidates = []
        for gid, tr in sorted(self.tracks.items()):
            if any(o.agent == agent for o in assigned.get(gid, [])):
                continue  # one camera cannot see one pedestrian twice
            if gid in assigned:
                ref = min(assigned[gid], key=self._rank).position
            elif tr.last_tick >= 0 and tick - tr.last_tick <= self.max_age_ticks:
                ref = tr.predicted(tick)
            else:
                continue
            candidates.append((gid, ref))
        taken: set[int] = set()
        if candidates:
            cost = np.array([[np.linalg.norm(o.position - ref) for _, ref in candidates] for o in free])
            rows, cols = linear_sum_assignment(np.where(cost <= self.gate_m, cost, 1e6))
            for i, j in zip(rows, cols):
                if cost[i, j] <= self.gate_m:
                    assigned.setdefault(candidates[j][0], []).append(free[i])
                    taken.add(i)
        for i, o in enumerate(free):
            if i not in taken:
                gid = self._next_gid
                self._next_gid += 1
                self.tracks[gid] = GlobalTrack(gid)
                assigned[gid] = [o]

    def due(self, tick: int, obs_steps: int, max_gap: int = 2) -> list[tuple[GlobalTrack, np.ndarray]]:
        """Global tracks seen within the age limit whose last `obs_steps` ticks (ending at their last
        observation) are covered: (track, (obs_steps, 4) array of {x, y, u, v}).

        A tick with no sample (a batch that came late, a tick the ego had to skip) is filled by linear
        interpolation between its neighbours if the hole is at most `max_gap` ticks; velocities are then
        backward differences of the filled positions, as on the wire."""
        out = []
        for gid in sorted(self.tracks):
            tr = self.tracks[gid]
            if tick - tr.last_tick > self.max_age_ticks:
                continue
            ticks = list(range(tr.last_tick - obs_steps + 1, tr.last_tick + 1))
            # samples of the window and, for a hole at its start, up to max_gap ticks before it
            have = [k for k in range(ticks[0] - max_gap, tr.last_tick + 1) if k in tr.history]
            if have[0] > ticks[0] or np.max(np.diff(have), initial=1) - 1 > max_gap:
                continue
            if all(k in tr.history for k in ticks):
                arr = np.array([np.concatenate([tr.history[k].position, tr.history[k].velocity]) for k in ticks])
            else:
                known = np.array([tr.history[k].position for k in have])
                at = [ticks[0] - 1, *ticks]
                pos = np.stack([np.interp(at, have, known[:, i]) for i in range(2)], axis=1)
                vel = np.diff(pos, axis=0) / STEP_S
                if ticks[0] in tr.history:
                    vel[0] = tr.history[ticks[0]].velocity
                arr = np.concatenate([pos[1:], vel], axis=1)
            out.append((tr, arr))
        return out
