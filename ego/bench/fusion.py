"""Time per tick of cross-camera fusion, vectorised vs per observation (`coop bench-fusion`).

A synthetic site (`synthetic_site`): groups of walkers far apart from each other, each camera seeing two
neighbouring groups, so every walker is seen by two cameras with their own noise; walkers cross inside a
group, coast (visible False, drifting), leave and are replaced; cameras' trackers swap two ids, cameras drop
out for a while and come back with new ids, and whole ticks are lost. `bench_sites` times `step` + `due`
per tick of `ego.fusion.TrackFusion` and of the per-observation reference (`ego.bench.fusion_reference`) on
the same ticks, and checks that both give the same due windows.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ego.bench.fusion_reference import TrackFusion as ReferenceFusion
from ego.bench.smoother_reference import smooth_states_stacked
from ego.config import FusionConfig
from ego.fusion import Observation, TrackFusion, consistency_chi2
from ego.window_smoother import smooth_states
from shared.timegrid import OBS_STEPS, STEP_S

GROUP_SPACING_M = 40.0  # groups this far apart never come within a gate of each other
GROUP_RADIUS_M = 6.0  # walkers of a group stay this close to its centre (they reflect at the edge)
TRACE_LEVELS = np.array([0.01, 0.02, 0.04])  # m^2 per axis: few distinct traces, so ranks tie often


@dataclass(frozen=True)
class SiteSpec:
    """A synthetic site: `agents` cameras (`ego` the ego camera's index), each with `tracks` local tracks."""

    agents: int
    tracks: int = 20
    ego: int = 1
    swap_p: float = 0.01  # per camera and tick: its tracker swaps two of its ids
    coast_p: float = 0.05  # per observation: visible False, the position drifting from the truth
    leave_p: float = 0.01  # per walker and tick: leaves, a new walker (new ids) takes its place
    dropout_p: float = 0.005  # per camera and tick: its batches stop for 1-6 ticks, ids renewed after
    lost_tick_p: float = 0.02  # per tick: no batch reaches the ego at all
    noise_m: float = 0.08  # 1-sigma position noise of a camera's observation


def camera_names(agents: int) -> list[str]:
    return [f"cam{i:03d}" for i in range(agents)]


def synthetic_site(spec: SiteSpec, ticks: int, seed: int = 0) -> Iterator[list[Observation]]:
    """The observations of each of `ticks` ticks (an empty list: a lost tick), ego ground frame (m, m/s).

    Camera c sees groups c and c + 1 (mod agents) of tracks // 2 walkers each."""
    rng = np.random.default_rng(seed)
    names = camera_names(spec.agents)
    per_group = spec.tracks // 2
    centres = np.stack([np.arange(spec.agents) * GROUP_SPACING_M, np.zeros(spec.agents)], axis=1)
    walkers = spec.agents * per_group
    group = np.repeat(np.arange(spec.agents), per_group)
    pos = centres[group] + rng.uniform(-GROUP_RADIUS_M, GROUP_RADIUS_M, (walkers, 2)) / np.sqrt(2)
    vel = rng.normal(0.0, 1.0, (walkers, 2))
    sees = [np.flatnonzero((group == c) | (group == (c + 1) % spec.agents)) for c in range(spec.agents)]
    ids = [rng.permutation(1000)[: len(w)] for w in sees]  # camera c's local id of its k-th walker
    next_id = 1000
    drift = np.zeros((spec.agents, walkers, 2))
    away = np.zeros(spec.agents, int)  # ticks a camera is still out
    for _ in range(ticks):
        vel += rng.normal(0.0, 0.15, vel.shape)
        pos += vel * STEP_S
        off = pos - centres[group]
        out = np.linalg.norm(off, axis=1) > GROUP_RADIUS_M
        vel[out] = -vel[out]  # walk back in: walkers keep crossing each other
        for w in np.flatnonzero(rng.random(walkers) < spec.leave_p):
            pos[w] = centres[group[w]] + rng.uniform(-1.0, 1.0, 2)
            for c in range(spec.agents):
                k = np.flatnonzero(sees[c] == w)
                if len(k):
                    ids[c][k[0]], next_id = next_id, next_id + 1
        lost = rng.random() < spec.lost_tick_p
        obs: list[Observation] = []
        for c in range(spec.agents):
            if away[c] > 0:
                away[c] -= 1
                if away[c] == 0:  # back, restarted: new ids
                    ids[c] = next_id + np.arange(len(sees[c]))
                    next_id += len(sees[c])
                continue
            if rng.random() < spec.dropout_p:
                away[c] = rng.integers(1, 7)
                continue
            if rng.random() < spec.swap_p:
                a, b = rng.choice(len(sees[c]), 2, replace=False)
                ids[c][a], ids[c][b] = ids[c][b], ids[c][a]
            seen = sees[c]
            coast = rng.random(len(seen)) < spec.coast_p
            drift[c, seen] = np.where(coast[:, None], drift[c, seen] + rng.normal(0.0, 0.3, (len(seen), 2)), 0.0)
            p = pos[seen] + rng.normal(0.0, spec.noise_m, (len(seen), 2)) + drift[c, seen]
            v = vel[seen] + rng.normal(0.0, 0.2, (len(seen), 2))
            var = rng.choice(TRACE_LEVELS, len(seen))
            if lost:
                continue
            obs += [Observation(names[c], int(ids[c][k]), p[k], v[k], var[k] * np.eye(2), not bool(coast[k]))
                    for k in range(len(seen))]
        yield obs


@dataclass(frozen=True)
class FusionTiming:
    agents: int
    tracks: int
    observations: float  # median observations per tick
    reference_ms: float  # median per tick, step + due
    vectorised_ms: float
    same: bool  # every tick's due windows identical (gids, arrays)
    kalman_ms: float = float("nan")  # the vectorised one building Kalman-smoothed windows (fusion.window: kalman,
    # with the configured noises, manoeuvres included)


def _time_tick(f: TrackFusion | ReferenceFusion, tick: int, obs: list[Observation],
               window: FusionConfig | None = None) -> tuple[float, list]:
    t0 = time.perf_counter()
    f.step(tick, obs)
    if window is None:
        due = f.due(tick, OBS_STEPS)
    else:
        due = f.due(tick, OBS_STEPS, accel_std=window.window_accel_std,  # type: ignore[call-arg]
                    maneuver_accel_std=window.maneuver_noise)
    return (time.perf_counter() - t0) * 1e3, [(tr.gid, arr) for tr, arr in due]


def bench_site(spec: SiteSpec, ticks: int, warmup: int, seed: int = 0, gate_m: float = 1.0,
               max_age_ticks: int = 5) -> FusionTiming:
    """Both implementations over the same `ticks` ticks; medians of the ticks after `warmup` (the first
    association of everyone and the filling of the histories are not the steady state)."""
    ego = camera_names(spec.agents)[spec.ego]
    chi2 = consistency_chi2(FusionConfig().consistency_probability)  # as shipped
    ref = ReferenceFusion(ego, gate_m, max_age_ticks, consistency_chi2=chi2)
    vec, kal = (TrackFusion(ego, gate_m, max_age_ticks, consistency_chi2=chi2) for _ in range(2))
    t_ref, t_vec, t_kal, n_obs, same = [], [], [], [], True
    for tick, obs in enumerate(synthetic_site(spec, ticks, seed)):
        a, due_ref = _time_tick(ref, tick, obs)
        b, due_vec = _time_tick(vec, tick, obs)
        c, _ = _time_tick(kal, tick, obs, FusionConfig())
        same &= len(due_ref) == len(due_vec) and all(
            g == h and np.array_equal(x, y) for (g, x), (h, y) in zip(due_ref, due_vec))
        if tick >= warmup:
            t_ref.append(a)
            t_vec.append(b)
            t_kal.append(c)
            n_obs.append(len(obs))
    return FusionTiming(spec.agents, spec.tracks, statistics.median(n_obs), statistics.median(t_ref),
                        statistics.median(t_vec), same, statistics.median(t_kal))


@dataclass(frozen=True)
class SmootherTiming:
    tracks: int
    ticks: int
    elementwise_ms: float  # median per call, ego.window_smoother.smooth_states
    stacked_ms: float  # ego.bench.smoother_reference.smooth_states_stacked
    max_diff: float  # largest |difference| of the states the two give, m or m/s
    maneuver_ms: float = float("nan")  # smooth_states with the configured manoeuvre noise (the shipped default)


def bench_smoother(tracks: int, ticks: int = 14, last: int = OBS_STEPS, reps: int = 7, seed: int = 0) -> SmootherTiming:
    """Both smoothers on the same `tracks` random walks of `ticks` ticks (a fusion ring's width at the default
    max_age_s; every seventh track starts 3 ticks late, correlated covariances), returning the window's `last`
    states; medians of `reps` calls each, interleaved. Both without manoeuvres (the reference has none), and
    the element-wise one again with the configured manoeuvre noise."""
    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.normal(0.4, 0.2, (tracks, ticks, 2)), axis=1)
    L = rng.normal(0.0, 0.1, (tracks, ticks, 2, 2))
    cov = L @ L.transpose(0, 1, 3, 2) + 0.01 * np.eye(2)
    present = np.ones((tracks, ticks), bool)
    present[::7, :3] = False
    cfg = FusionConfig()
    accel = cfg.window_accel_std
    a, b, m = [], [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        x = smooth_states(pos, cov, present, accel, last=last)
        t1 = time.perf_counter()
        y = smooth_states_stacked(pos, cov, present, accel, last=last)
        t2 = time.perf_counter()
        smooth_states(pos, cov, present, accel, last=last, maneuver_accel_std=cfg.maneuver_noise)
        a.append((t1 - t0) * 1e3)
        b.append((t2 - t1) * 1e3)
        m.append((time.perf_counter() - t2) * 1e3)
    return SmootherTiming(tracks, ticks, statistics.median(a), statistics.median(b), float(np.nanmax(np.abs(x - y))),
                          statistics.median(m))
