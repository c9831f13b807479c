"""The per-observation implementation of ego/fusion.py as of commit 1e4deec, kept to check the vectorised one
against (tests/test_fusion_vectorised.py) and to time it beside it (`coop bench-fusion`).

Verbatim but for this docstring, the imports and links that outlive their track by `relink_ticks` (a track
a camera brings back under the same local id after a short gap is born again with its old gid; added to both
implementations with issue 15's item 26), the consistency test of a new visible observation against a
track another camera sees at the same tick (`consistency_chi2`, added to both implementations; inf by
default, the test off), and a tick's observations taken as the array set the pipeline
gives too (`ObservationSet`, turned into the list this code reads): `observations_from_batch`, `Observation`, `Sample` and
`GlobalTrack` are ego/fusion.py's own, so both implementations take and give the same objects.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linear_sum_assignment

from ego.fusion import RELINK_TICKS, GlobalTrack, Observation, ObservationSet, Sample
from shared.timegrid import STEP_S


class TrackFusion:
    """Keeps global tracks across ticks. Deterministic: same observations in, same tracks out."""

    def __init__(self, ego_camera: str, gate_m: float, max_age_ticks: int, keep_ticks: int = 8,
                 relink_ticks: int = RELINK_TICKS, consistency_chi2: float = math.inf) -> None:
        self.ego_camera = ego_camera
        self.gate_m = gate_m
        self.consistency_chi2 = consistency_chi2
        self.max_age_ticks = max_age_ticks
        self.keep_ticks = keep_ticks
        self.relink_ticks = max(relink_ticks, max_age_ticks)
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

    def _inconsistent(self, o: Observation, seen: Observation | None) -> bool:
        """Whether a visible observation cannot be the same person as another camera's visible one of a track
        at this tick: their difference beyond `consistency_chi2` under their summed covariances."""
        if not (o.visible and seen is not None and math.isfinite(self.consistency_chi2)):
            return False
        d = o.position - seen.position
        C = o.cov + seen.cov
        det = C[0, 0] * C[1, 1] - C[0, 1] * C[0, 1]
        if not det > 0:
            return True
        q = d[0] ** 2 * C[1, 1] - 2 * d[0] * d[1] * C[0, 1] + d[1] ** 2 * C[0, 0]
        return bool(q / det > self.consistency_chi2)

    def step(self, tick: int, observations: list[Observation] | ObservationSet) -> None:
        """Associate this tick's observations and append one fused sample per observed global track."""
        if isinstance(observations, ObservationSet):  # as the pipeline gives them (not in 1e4deec)
            observations = observations.rows()
        agents = sorted({o.agent for o in observations}, key=lambda a: (a != self.ego_camera, a))
        assigned: dict[int, list[Observation]] = {}
        alive = set(self.tracks)  # a link to a track expired before this tick only gives its gid back at birth
        for agent in agents:
            obs = sorted((o for o in observations if o.agent == agent), key=lambda o: o.local_id)
            free: list[Observation] = []
            for o in obs:
                link = self.links.get((agent, o.local_id))
                if link is not None and link[0] in alive and link[0] not in assigned:
                    assigned.setdefault(link[0], []).append(o)
                elif (link is not None and link[0] in alive and link[0] in assigned
                      and all(a.agent != agent for a in assigned[link[0]])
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
        relink = tick - self.relink_ticks - 1  # links to expired tracks are kept this long
        self.links = {k: v for k, v in self.links.items()
                      if (v[1] >= horizon and v[0] in self.tracks) or (v[1] >= relink and v[0] not in self.tracks)}

    def _associate(self, tick: int, agent: str, free: list[Observation], assigned: dict[int, list[Observation]]) -> None:
        candidates: list[tuple[int, np.ndarray, Observation | None]] = []
        for gid, tr in sorted(self.tracks.items()):
            if any(o.agent == agent for o in assigned.get(gid, [])):
                continue  # one camera cannot see one pedestrian twice
            if gid in assigned:
                ref = min(assigned[gid], key=self._rank).position
                seen = [a for a in assigned[gid] if a.visible]
                if seen:
                    vis = min(seen, key=self._rank)
                    candidates.append((gid, ref, vis))
                    continue
            elif tr.last_tick >= 0 and tick - tr.last_tick <= self.max_age_ticks:
                ref = tr.predicted(tick)
            else:
                continue
            candidates.append((gid, ref, None))
        taken: set[int] = set()
        if candidates:
            cost = np.array([[np.inf if self._inconsistent(o, vis) else np.linalg.norm(o.position - ref)
                              for _, ref, vis in candidates] for o in free])
            rows, cols = linear_sum_assignment(np.where(cost <= self.gate_m, cost, 1e6))
            for i, j in zip(rows, cols):
                if cost[i, j] <= self.gate_m:
                    assigned.setdefault(candidates[j][0], []).append(free[i])
                    taken.add(i)
        for i, o in enumerate(free):
            if i not in taken:
                old = self.links.get((o.agent, o.local_id), (0, 0))[0]
                if old and old not in self.tracks:  # its track expired: born again under its gid
                    gid = old
                else:
                    gid = self._next_gid
                    self._next_gid += 1
                self.tracks[gid] = GlobalTrack(gid)
                assigned[gid] = [o]

    def due_with_cov(self, tick: int, obs_steps: int, max_gap: int = 2
                     ) -> tuple[list[tuple[GlobalTrack, np.ndarray]], None]:
        """`due`, in the shape of `TrackFusion.due_with_cov` for plain windows (no state covariance)."""
        return self.due(tick, obs_steps, max_gap), None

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
