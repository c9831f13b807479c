"""Cross-camera fusion: other cameras' tracks into the ego ground frame, associated into global tracks.

`observations_from_batch` applies the pose (X_ego = R^T (X_C - t), v_ego = R^T v_C, S_ego = R^T S_C R) and
drops to the ego's ground plane. `TrackFusion.step` associates each tick's observations with global tracks
(persisting (agent, local id) links, gated Hungarian assignment for new ones, the ego's own camera first; a
link outlives its track by RELINK_TICKS, so a track a camera brings back after a short gap under the same local
id is born again with its old global id; a link is broken when its visible observation lies beyond the gate from another camera's visible observation of
the track at the same tick, as when a camera's tracker swapped two people; with `consistency_chi2`, a new
visible observation joins a track another camera sees at the same tick only if the two sightings agree within
their covariances) and keeps one history per global track, preferring the ego's own visible observation, then
another camera's.
A tick is handled as arrays (gating, assignment, the histories' rings, the due windows); the results are those
of the per-observation implementation it replaced (ego/bench/fusion_reference.py), figure for figure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import repeat
from typing import NamedTuple

import msgspec
import numpy as np
from scipy.optimize import linear_sum_assignment

from ego.window_smoother import smooth_states_and_cov
from shared.geometry import level_from_camera
from shared.timegrid import STEP_S
from shared.wire import TrackBatch

# a link (agent, local id) -> gid outlives its track by this many ticks: a camera back after a short pause
# (frozen, restarted its link) with the same local id gets its pedestrian's global id back, not a new one
RELINK_TICKS = 25


class Observation(NamedTuple):
    """One camera's state of one track at one tick, in the ego ground frame (m, m/s, m^2). A named tuple:
    immutable, and thousands are made every tick (a frozen dataclass took 10x as long to make)."""

    agent: str
    local_id: int
    position: np.ndarray  # (2,)
    velocity: np.ndarray  # (2,)
    cov: np.ndarray  # (2, 2)
    visible: bool


@dataclass(frozen=True)
class ObservationSet:
    """A tick's observations as arrays, row i being one `Observation`: what `observations_from_batches` makes
    and `TrackFusion.step` takes (a list of Observation objects is turned into one)."""

    agent: list[str]  # (N,)
    local_id: np.ndarray  # (N,) int64
    position: np.ndarray  # (N, 2) m
    velocity: np.ndarray  # (N, 2) m/s
    cov: np.ndarray  # (N, 2, 2) m^2
    visible: np.ndarray  # (N,) bool

    def __len__(self) -> int:
        return len(self.agent)

    @classmethod
    def of(cls, observations: list[Observation] | ObservationSet) -> ObservationSet:
        """The set of a list of observations (a set as it is)."""
        if isinstance(observations, ObservationSet):
            return observations
        n = len(observations)
        return cls([o.agent for o in observations], np.array([o.local_id for o in observations], np.int64),
                   stacked([o.position for o in observations], (2,)), stacked([o.velocity for o in observations], (2,)),
                   stacked([o.cov for o in observations], (2, 2)),
                   np.array([bool(o.visible) for o in observations], bool).reshape(n))

    def rows(self) -> list[Observation]:
        """The observations one by one."""
        return [Observation(*r) for r in zip(self.agent, self.local_id.tolist(), list(self.position),
                                             list(self.velocity), list(self.cov), self.visible.tolist(), strict=True)]


def observations_from_batch(
    batch: TrackBatch, R: np.ndarray, t: np.ndarray, ground_pitch_down_deg: float = 0.0,
    default_std: float = 0.3, rot_std_deg: float = 0.0, trans_std_m: float = 0.0,
) -> list[Observation]:
    """A TrackBatch of camera C with pose (R, t) of C relative to the ego -> ego ground observations.

    The pose's own uncertainty (1-sigma `rot_std_deg`, `trans_std_m`, as the registry reports it) is added to
    each observation's covariance to first order and isotropically: a rotation error of s rad moves a point
    r metres from the ego camera by about r s, a translation error moves it by s_t, so the ground covariance
    gains (s_t^2 + (r s)^2) I."""
    return observations_from_batches([PlacedBatch(batch, R, t, rot_std_deg, trans_std_m)], ground_pitch_down_deg,
                                     default_std).rows()


class PlacedBatch(NamedTuple):
    """A camera's TrackBatch with the pose that places it: (R, t) of the camera relative to the ego, and the
    pose's 1-sigma uncertainty (`observations_from_batch`)."""

    batch: TrackBatch
    R: np.ndarray
    t: np.ndarray
    rot_std_deg: float = 0.0
    trans_std_m: float = 0.0


def ground_maps(R: np.ndarray, ground_pitch_down_deg: float) -> np.ndarray:
    """(2, 3) map from camera-C coordinates (relative to the ego camera's origin) to the ego's ground plane:
    the rows x and z of level_from_camera(pitch) R^T."""
    return (level_from_camera(ground_pitch_down_deg) @ np.asarray(R, dtype=float).T)[[0, 2]]


def observations_from_batches(placed: list[PlacedBatch], ground_pitch_down_deg: float = 0.0,
                              default_std: float = 0.3) -> ObservationSet:
    """`observations_from_batch` of several batches, in their order, as one set of array operations over all
    their tracks (a tick of a large site has hundreds of batches of a few tracks each, where numpy's cost per
    call was the cost). Each camera's map M (`ground_maps`) takes p to M (p - t), v to M v and S to M S M^T,
    as stacked matrix products over all tracks."""
    placed = [pb for pb in placed if pb.batch.tracks]
    if not placed:
        return ObservationSet([], np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2, 2)),
                              np.zeros(0, bool))
    counts = [len(pb.batch.tracks) for pb in placed]
    tracks = [tr for pb in placed for tr in pb.batch.tracks]
    n = len(tracks)
    default = default_std**2 * np.eye(3)
    p = np.array([tr.p for tr in tracks], dtype=float).reshape(n, 3)
    v = np.array([tr.v for tr in tracks], dtype=float).reshape(n, 3)
    cov = np.array([tr.cov if tr.cov is not None else default for tr in tracks], dtype=float).reshape(n, 3, 3)
    maps = np.repeat(np.array([ground_maps(pb.R, ground_pitch_down_deg) for pb in placed]), counts, axis=0)
    origin = np.repeat(np.array([np.asarray(pb.t, dtype=float).reshape(3) for pb in placed]), counts, axis=0)
    p_e = (maps @ (p - origin)[..., None])[..., 0]
    v_e = (maps @ v[..., None])[..., 0]
    c_e = maps @ cov @ maps.transpose(0, 2, 1)
    rot = np.repeat([pb.rot_std_deg for pb in placed], counts)
    trans = np.repeat([pb.trans_std_m for pb in placed], counts)
    if (rot > 0).any() or (trans > 0).any():
        r = np.linalg.norm(p_e, axis=1)
        extra = trans**2 + (r * np.radians(rot)) ** 2
        c_e = c_e + extra[:, None, None] * np.eye(2)
    senders = [name for pb, c in zip(placed, counts, strict=True) for name in [pb.batch.header.sender] * c]
    return ObservationSet(senders, np.array([tr.id for tr in tracks], np.int64), p_e, v_e, c_e,
                          np.array([bool(tr.visible) for tr in tracks], bool))


class Sample(msgspec.Struct, frozen=True, gc=False):
    """A global track's fused state at one tick (ego ground frame), as its history keeps it. Thousands are
    made every tick and a history keeps each for seconds: a frozen struct outside the garbage collector's
    view (it holds arrays, strings and a tuple of strings, so it can be in no reference cycle), made in a
    fraction of a named tuple's time. As tuples, they were most of the objects each full collection walked."""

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


_NO_TICK = np.iinfo(np.int64).min  # the stamp of a history slot that holds no sample


def distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances of broadcast (..., 2) arrays a - b, m: sqrt of the same dot product as
    np.linalg.norm of one 2-vector, so each figure is bit for bit the per-pair one."""
    d = a - b
    return np.sqrt(np.vecdot(d, d))


def consistency_chi2(probability: float) -> float:
    """The chi-square quantile with 2 degrees of freedom at `probability`, -2 ln(1 - p) (inf at 1: no test):
    the `TrackFusion.consistency_chi2` of a configured `fusion.consistency_probability`."""
    return math.inf if probability >= 1.0 else -2.0 * math.log1p(-probability)


def mahalanobis_2d(d: np.ndarray, C: np.ndarray) -> np.ndarray:
    """d^T C^-1 d of broadcast (..., 2) differences and (..., 2, 2) covariances, by the 2 x 2 inverse written
    out (inf where C is not positive definite)."""
    a, b, c = C[..., 0, 0], C[..., 0, 1], C[..., 1, 1]
    det = a * c - b * b
    q = d[..., 0] ** 2 * c - 2 * d[..., 0] * d[..., 1] * b + d[..., 1] ** 2 * a
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(det > 0, q / np.where(det > 0, det, 1.0), np.inf)


def preference_ranks(visible: np.ndarray, own: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Where each observation stands in the order fusion prefers them, smaller first: by class (0 the ego
    camera's visible, 1 another camera's visible, 2 the ego's coasting, 3 another's coasting), then by the
    trace of cov (N, 2, 2) m^2. (N,) int, equal for equal (class, trace)."""
    cls = 2 * (~visible) + (~own)
    trace = cov[:, 0, 0] + cov[:, 1, 1]
    order = np.lexsort((trace, cls))
    step = np.ones(len(cls), np.int64)
    step[1:] = (cls[order][1:] != cls[order][:-1]) | (trace[order][1:] != trace[order][:-1])
    ranks = np.empty(len(cls), np.int64)
    ranks[order] = np.cumsum(step)
    return ranks


def stacked(arrays: list[np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
    """(N, *shape) float array of N float arrays of `shape`: joined as bytes when they are all float64 (3x
    faster than np.array for thousands of small arrays), the same figures either way."""
    if all(x.dtype == np.float64 and x.shape == shape for x in arrays):
        return np.frombuffer(b"".join([x.tobytes() for x in arrays]), np.float64).reshape(-1, *shape)
    return np.array(arrays, float).reshape(-1, *shape)


def window_rejected(present: np.ndarray, max_gap: int) -> np.ndarray:
    """Tracks whose window cannot be filled: present (P, max_gap + obs_steps) bool, whether each tick from
    max_gap ticks before the window's first to its last has a sample. Rejected (P,) bool: no sample in the
    max_gap + 1 ticks up to the window's first, or a hole of more than max_gap ticks between two samples."""
    col = np.arange(present.shape[1])
    latest = np.maximum.accumulate(np.where(present, col, -1), axis=1)  # last column with a sample, up to j
    before = np.concatenate([np.full((len(present), 1), -1), latest[:, :-1]], axis=1)
    gap = np.where(present & (before >= 0), col - before, 1)
    return ~present[:, : max_gap + 1].any(axis=1) | (gap.max(axis=1, initial=1) - 1 > max_gap)


def filled_windows(ticks: np.ndarray, present: np.ndarray, pos: np.ndarray, vel: np.ndarray, max_gap: int) -> np.ndarray:
    """Windows with holes, filled as np.interp fills them, figure for figure: ticks (P, L) from max_gap ticks
    before each window's first to its last (L = max_gap + obs_steps, max_gap >= 1), present (P, L) bool which
    have a sample, pos, vel (P, L, 2) the samples' positions (m) and velocities (m/s), anything where absent;
    the last tick has one. Returns (P, obs_steps, 4) {x, y, u, v}: positions interpolated linearly between
    the samples around a hole (before the first sample: the first's), velocities the backward differences of
    the filled positions but at a window's first tick with a sample, where they are the sample's."""
    n, width = present.shape
    col = np.arange(width)
    before = np.maximum.accumulate(np.where(present, col, -1), axis=1)
    after = np.minimum.accumulate(np.where(present, col, width)[:, ::-1], axis=1)[:, ::-1]
    lo = np.where(before >= 0, before, after)
    hi = np.where(after < width, after, before)
    rows = np.arange(n)[:, None]
    t = ticks.astype(float)
    t_lo, t_hi = t[rows, lo], t[rows, hi]
    y_lo, y_hi = pos[rows, lo], pos[rows, hi]
    inside = ~present & (before >= 0) & (after < width)
    slope = (y_hi - y_lo) / np.where(inside, t_hi - t_lo, 1.0)[..., None]
    filled = np.where(inside[..., None], slope * (t - t_lo)[..., None] + y_lo, np.where(present[..., None], pos, y_lo))
    at = filled[:, max_gap - 1:]
    v = np.diff(at, axis=1) / STEP_S
    v[:, 0] = np.where(present[:, max_gap, None], vel[:, max_gap], v[:, 0])
    return np.concatenate([at[:, 1:], v], axis=2)


def combined_measurements(pos: np.ndarray, cov: np.ndarray, visible: np.ndarray, track_of: np.ndarray,
                          best: np.ndarray, n_tracks: int) -> tuple[np.ndarray, np.ndarray]:
    """One position measurement per track from a tick's N observations: the covariance-weighted mean of its
    visible ones (each camera's independent measurement; coasting ones are its tracker's predictions, which
    repeat the past), or its best-ranked observation if none is visible. pos (N, 2) m, cov (N, 2, 2) m^2,
    visible (N,), track_of (N,) each observation's track in 0..n_tracks-1, best (n_tracks,) each track's
    best-ranked observation. Returns positions (n_tracks, 2) m and covariances (n_tracks, 2, 2) m^2."""
    n = len(pos)
    has_visible = np.bincount(track_of[visible], minlength=n_tracks) > 0
    use = np.where(has_visible[track_of], visible, np.arange(n) == best[track_of])
    info = np.linalg.inv(cov[use])
    total = np.zeros((n_tracks, 2, 2))
    np.add.at(total, track_of[use], info)
    weighted = np.zeros((n_tracks, 2))
    np.add.at(weighted, track_of[use], np.einsum("nij,nj->ni", info, pos[use]))
    out_cov = np.linalg.inv(total)
    out_cov = 0.5 * (out_cov + out_cov.transpose(0, 2, 1))
    return np.einsum("nij,nj->ni", out_cov, weighted), out_cov


def padded_backward(present: np.ndarray, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """Windows (P, T, 4) {x, y, u, v} from the samples present (P, T) bool (the last column True), positions
    (P, T, 2) m and velocities (P, T, 2) m/s: the run of samples ending at the last column is kept; the steps
    before it are its first sample extrapolated backward at its velocity (constant velocity)."""
    t = present.shape[1]
    col = np.arange(t)
    # first column of the run ending at the last one: one after the last absent column
    gap = np.where(~present, col, -1).max(axis=1) + 1  # (P,)
    rows = np.arange(len(present))
    p0, v0 = pos[rows, gap], vel[rows, gap]
    back = (col[None, :] - gap[:, None]).astype(float)[..., None] * STEP_S  # <= 0 before the run
    inside = (col[None, :] >= gap[:, None])[..., None]
    out_pos = np.where(inside, pos, p0[:, None] + v0[:, None] * back)
    out_vel = np.where(inside, vel, v0[:, None])
    return np.concatenate([out_pos, out_vel], axis=2)


class _TickAssignment:
    """One tick's assignment of observations to global-track rows, built agent by agent.

    Rows are the existing tracks in gid order, then the tracks born this tick (in the order of birth). The
    observations are the tick's, sorted by agent (the ego camera first) then local id; index `n` (-1) is a
    sentinel that ranks after every observation, so "no observation" indexes like one. For each row: its
    best-ranked assigned observation, overall and among the visible ones (-1 none)."""

    def __init__(self, gids: np.ndarray, pred: np.ndarray, pred_ok: np.ndarray, pos: np.ndarray,
                 visible: np.ndarray, ranks: np.ndarray, gate_m: float, cov: np.ndarray,
                 consistency_chi2: float = math.inf) -> None:
        m, n = len(gids), len(visible)
        cap = m + n + 1  # each observation makes at most one row; the last row is a sentinel
        self.rows = m
        self.gids = np.zeros(cap, np.int64)
        self.gids[:m] = gids
        self.pred = np.zeros((cap, 2))  # (cap, 2) m where an unassigned track is predicted at this tick
        self.pred[:m] = pred
        self.pred_ok = np.zeros(cap, bool)  # seen within the age limit: a candidate while unassigned
        self.pred_ok[:m] = pred_ok
        self.best = np.full(cap, -1)
        self.best_vis = np.full(cap, -1)
        self.claim = np.full(cap, -1)  # scratch: which of one agent's observations linked a row first
        self.row_of = np.full(n, -1)  # (n,) each observation's row once assigned
        self.pos = np.concatenate([pos, np.zeros((1, 2))])  # (n + 1, 2) m
        self.cov = cov  # (n, 2, 2) m^2 (no sentinel: only real observations are tested for consistency)
        self.visible = visible
        self.ranks = np.concatenate([ranks, [n + 1]])
        self.gate_m = gate_m
        self.consistency_chi2 = consistency_chi2

    def linked(self, s: int, e: int, rows: np.ndarray) -> np.ndarray:
        """Which of one agent's observations s:e keep the row their link names (rows (e - s,), -1 none):
        not one whose visible position lies beyond the gate from the row's best visible one (two people),
        and of several linked to one row, the first. (e - s,) bool."""
        ref = self.best_vis[rows]
        far = self.visible[s:e] & (ref >= 0) & (distances(self.pos[s:e], self.pos[ref]) > self.gate_m)
        ok = np.flatnonzero((rows >= 0) & ~far)
        self.claim[rows[ok[::-1]]] = ok[::-1]  # the last write wins: the first observation of each row
        keep = np.zeros(e - s, bool)
        keep[ok] = self.claim[rows[ok]] == ok
        return keep

    def associate(self, free: np.ndarray, taken: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gated Hungarian assignment of one agent's unlinked observations (indices `free`, increasing) to
        the rows it has not `taken` by its links: an assigned row is where its best-ranked observation is,
        another where it is predicted; a visible observation and a row another camera sees visibly this tick
        pair only if they pass the consistency test (`consistency_chi2`). Returns (observations, rows) matched."""
        candidate = (self.best[: self.rows] >= 0) | self.pred_ok[: self.rows]
        candidate[taken] = False
        cols = np.flatnonzero(candidate)
        none = np.zeros(0, np.int64), np.zeros(0, np.int64)
        if not len(cols):
            return none
        best = self.best[cols]
        ref = np.where((best >= 0)[:, None], self.pos[best], self.pred[cols])
        cost = distances(self.pos[free][:, None, :], ref[None, :, :])
        within = cost <= self.gate_m
        i, j = np.nonzero(within)
        if math.isfinite(self.consistency_chi2) and len(i):
            # a visible sighting joins a track another camera sees this tick only if the two sightings can be
            # one person (their difference within chi^2_2 under their summed covariances), not merely within
            # the gate: two people walking side by side are well within it (tested on the pairs in the gate)
            o, vis = free[i], self.best_vis[cols[j]]
            test = np.flatnonzero(self.visible[o] & (vis >= 0))
            d2 = mahalanobis_2d(self.pos[o[test]] - self.pos[vis[test]], self.cov[o[test]] + self.cov[vis[test]])
            out = test[d2 > self.consistency_chi2]
            if len(out):
                within[i[out], j[out]] = False
                i, j = np.nonzero(within)
        if len(np.unique(i)) == len(i) and len(np.unique(j)) == len(j):
            # no observation and no track with two pairs within the gate: any assignment that minimises the
            # cost keeps all of them (leaving one out costs 1e6 - its cost), as the Hungarian one would
            return free[i], cols[j]
        i, j = linear_sum_assignment(np.where(within, cost, 1e6))
        keep = within[i, j]
        return free[i[keep]], cols[j[keep]]

    def born(self, gids: np.ndarray) -> np.ndarray:
        """New rows with `gids` (one per new observation, none a row's already); returns the rows."""
        rows = np.arange(self.rows, self.rows + len(gids))
        self.gids[rows] = gids
        self.rows += len(gids)
        return rows

    def commit(self, obs: np.ndarray, rows: np.ndarray) -> None:
        """Assign observations `obs` to `rows` (distinct) and keep each row's best-ranked ones."""
        self.row_of[obs] = rows
        up = self.ranks[obs] < self.ranks[self.best[rows]]
        self.best[rows[up]] = obs[up]
        up = self.visible[obs] & (self.ranks[obs] < self.ranks[self.best_vis[rows]])
        self.best_vis[rows[up]] = obs[up]


class TrackFusion:
    """Keeps global tracks across ticks. Deterministic: same observations in, same tracks out.

    Ticks are stepped in increasing order. Each tick's observations are handled as arrays, agent by agent
    (the ego camera first, then by name), as each agent's links and association depend on those before it.
    Besides the public `tracks` (gid -> GlobalTrack, its `history` tick -> Sample) and `links`, every track
    keeps its retained history in a ring of `keep_ticks + max_age_ticks + 1` ticks (positions, velocities,
    source camera), from which `due` builds the windows and `step` the velocities.

    consistency_chi2: a camera's new (unlinked) visible observation and a track that another camera sees
    visibly at this tick are paired only if d^T (C_o + C_t)^-1 d <= consistency_chi2 for d the two sightings'
    difference and C their covariances (inf: the gate alone, as before). Without it a walker seen only by
    another camera is merged into the ego's track of the person beside them whenever that track is within the
    gate: their histories mix and both forecasts go wrong."""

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
        self._ring = keep_ticks + max_age_ticks + 1  # a history keeps the ticks [last - ring + 1, last]
        self._slot: dict[int, int] = {}  # gid -> its row in the ring arrays
        self._free_slots: list[int] = []
        self._pos = np.zeros((0, self._ring, 2))  # (slots, ring, 2) m
        self._vel = np.zeros((0, self._ring, 2))  # (slots, ring, 2) m/s
        # (slots, ring, 2) m and (slots, ring, 2, 2) m^2: every camera's visible observation of the track at the
        # tick combined by their covariances (the best-ranked one if none is visible), what the smoother measures
        self._zpos = np.zeros((0, self._ring, 2))
        self._zcov = np.zeros((0, self._ring, 2, 2))
        self._stamp = np.zeros((0, self._ring), np.int64)  # (slots, ring) the tick held, _NO_TICK none
        self._source = np.zeros((0, self._ring), np.int64)  # (slots, ring) code of the sample's camera
        self._last = np.zeros(0, np.int64)  # (slots,) last tick with a sample
        self._codes: dict[str, int] = {}  # camera name -> code

    def step(self, tick: int, observations: list[Observation] | ObservationSet) -> None:
        """Associate this tick's observations and append one fused sample per observed global track.

        A camera's local ids are unique within the tick (as TrackBatch validation guarantees)."""
        if len(observations):
            self._fuse(tick, ObservationSet.of(observations))
        horizon = tick - self.max_age_ticks - 1
        old = [g for g, t in self.tracks.items() if t.last_tick < horizon]
        if old:
            for g in old:
                self._free_slots.append(self._slot.pop(g))
            self.tracks = {g: t for g, t in self.tracks.items() if t.last_tick >= horizon}
        relink = tick - self.relink_ticks - 1
        self.links = {k: v for k, v in self.links.items() if v[1] >= relink and (v[1] >= horizon or v[0] not in self.tracks)}

    def _reborn(self, keys: list[tuple[str, int]], reborn: set[int]) -> np.ndarray:
        """Gids for new tracks of the observations of `keys`: the gid an observation's link still names when
        that track has expired (its camera paused, and kept its local id) and is not `reborn` yet this tick
        (the set is updated); else a fresh one."""
        gids = []
        for k in keys:
            old = self.links.get(k, (0, 0))[0]
            if old and old not in self.tracks and old not in reborn:
                reborn.add(old)
                gids.append(old)
            else:
                gids.append(self._next_gid)
                self._next_gid += 1
        return np.array(gids, np.int64)

    def _fuse(self, tick: int, observations: ObservationSet) -> None:
        """Link, gate and assign one tick's (non-empty) observations, agent by agent, then record them."""
        agents = sorted(set(observations.agent), key=lambda a: (a != self.ego_camera, a))
        index = {a: i for i, a in enumerate(agents)}
        of_agent = np.array([index[a] for a in observations.agent])
        order = np.lexsort((observations.local_id, of_agent))
        o = observations
        names = [o.agent[i] for i in order.tolist()]  # by agent, then local id
        obs = ObservationSet(names, o.local_id[order], o.position[order], o.velocity[order], o.cov[order],
                             o.visible[order])
        starts = np.searchsorted(of_agent[order], np.arange(len(agents) + 1)).tolist()
        keys = list(zip(names, obs.local_id.tolist(), strict=True))
        pos = obs.position
        visible = obs.visible
        own = np.zeros(len(obs), bool)
        if agents[0] == self.ego_camera:
            own[: starts[1]] = True
        ranks = preference_ranks(visible, own, obs.cov)

        gids = sorted(self.tracks)
        slots = np.array([self._slot[g] for g in gids], np.int64)
        last = self._last[slots]
        at = last % self._ring
        age = tick - last
        pred = (self._pos[slots, at] + self._vel[slots, at] * age[:, None] * STEP_S).reshape(-1, 2)
        tab = _TickAssignment(np.array(gids, np.int64), pred, (last >= 0) & (age <= self.max_age_ticks),
                              pos, visible, ranks, self.gate_m, obs.cov, self.consistency_chi2)
        row_of = dict(zip(gids, range(len(gids))))
        no_link = (0, 0)  # gid 0 is never given
        reborn: set[int] = set()
        linked = np.array([row_of.get(self.links.get(k, no_link)[0], -1) for k in keys], np.int64)
        for s, e in zip(starts[:-1], starts[1:]):
            rows = linked[s:e]
            keep = tab.linked(s, e, rows)
            kept = s + np.flatnonzero(keep)
            tab.commit(kept, rows[keep])
            if keep.all():
                continue
            free = s + np.flatnonzero(~keep)
            matched, to = tab.associate(free, rows[keep])
            tab.commit(matched, to)
            new = free[~np.isin(free, matched)]
            tab.commit(new, tab.born(self._reborn([keys[i] for i in new.tolist()], reborn)))
        self._record(tick, obs, keys, own & visible, names, tab)

    def _record(self, tick: int, obs: ObservationSet, keys: list[tuple[str, int]], ego_visible: np.ndarray,
                names: list[str], tab: _TickAssignment) -> None:
        """Append each assigned track's fused sample (its best-ranked observation; the velocity a backward
        difference within one camera, else the tick before's) to its history and ring, and renew the links.
        obs, keys, ego_visible (N,), names (each observation's camera): the tick's observations in the
        assignment's order."""
        rows = np.flatnonzero(tab.best[: tab.rows] >= 0)
        gids = tab.gids[rows].tolist()
        slots = np.array([self._slot[g] if g in self._slot else self._new_slot(g) for g in gids], np.int64)
        best = tab.best[rows]
        best_list = best.tolist()
        pos = obs.position
        bpos = pos[best]
        obs_vel = obs.velocity[best]
        source = np.array([self._code(a) for a in names], np.int64)[best]
        prev_at = (tick - 1) % self._ring
        has_prev = (self._stamp[slots, prev_at] == tick - 1) & (self._last[slots] - self._ring + 1 <= tick - 1)
        same = self._source[slots, prev_at] == source
        vel = np.where(~has_prev[:, None], obs_vel,
                       np.where(same[:, None], (bpos - self._pos[slots, prev_at]) / STEP_S, self._vel[slots, prev_at]))
        at = tick % self._ring
        self._pos[slots, at] = bpos
        self._vel[slots, at] = vel
        self._stamp[slots, at] = tick
        self._source[slots, at] = source
        self._last[slots] = tick

        track_of = np.searchsorted(rows, tab.row_of)  # each observation's index among `rows`
        self._zpos[slots, at], self._zcov[slots, at] = combined_measurements(
            pos, obs.cov, tab.visible, track_of, best, len(rows))
        alphabetical = {a: i for i, a in enumerate(sorted(set(names)))}
        by_track = np.lexsort((np.array([alphabetical[a] for a in names]), track_of)).tolist()
        sorted_names = [names[i] for i in by_track]
        bounds = np.searchsorted(track_of[by_track], np.arange(len(rows) + 1)).tolist()
        sees = (np.bincount(track_of[ego_visible], minlength=len(rows)) > 0).tolist()
        cut = tick - self._ring + 1  # the first tick a history keeps
        tracks = self.tracks
        b_pos, b_cov = list(bpos), list(obs.cov[best])
        b_agent = [names[b] for b in best_list]
        b_visible = obs.visible[best].tolist()
        for k, (g, v) in enumerate(zip(gids, vel)):
            tr = tracks.get(g)
            if tr is None:
                tr = tracks[g] = GlobalTrack(g)
            elif tr.last_tick == tick - 1:
                tr.history.pop(cut - 1, None)
            else:
                for old in range(tr.last_tick - self._ring + 1, cut):  # the ticks that fell out of it
                    tr.history.pop(old, None)
            tr.history[tick] = Sample(b_pos[k], v, b_cov[k], b_agent[k], b_visible[k],
                                      tuple(sorted_names[bounds[k]:bounds[k + 1]]), sees[k])
            tr.last_tick = tick
        self.links.update(zip(keys, zip(tab.gids[tab.row_of].tolist(), repeat(tick))))

    def _code(self, name: str) -> int:
        return self._codes.setdefault(name, len(self._codes))

    def _new_slot(self, gid: int) -> int:
        """A ring row for the new track `gid`, empty."""
        if not self._free_slots:
            n = len(self._last)
            grow = max(n, 16)
            self._pos = np.concatenate([self._pos, np.zeros((grow, self._ring, 2))])
            self._vel = np.concatenate([self._vel, np.zeros((grow, self._ring, 2))])
            self._zpos = np.concatenate([self._zpos, np.zeros((grow, self._ring, 2))])
            self._zcov = np.concatenate([self._zcov, np.zeros((grow, self._ring, 2, 2))])
            self._stamp = np.concatenate([self._stamp, np.full((grow, self._ring), _NO_TICK)])
            self._source = np.concatenate([self._source, np.zeros((grow, self._ring), np.int64)])
            self._last = np.concatenate([self._last, np.full(grow, -1)])
            self._free_slots = list(range(n + grow - 1, n - 1, -1))
        s = self._free_slots.pop()
        self._stamp[s] = _NO_TICK
        self._last[s] = -1
        self._slot[gid] = s
        return s

    def scene_rows(self, tick: int, obs_steps: int, exclude: set[int]) -> np.ndarray:
        """Observed-state rows (Q, obs_steps, 4) {x, y, u, v} of the tracks within the age limit that are not
        in `exclude` (the due ones): what a social forecaster needs of the pedestrians not due for a forecast
        themselves (a short or broken history). Each row is the run of consecutive samples ending at the
        track's last tick, padded backward by constant velocity from the run's first sample
        (`padded_backward`)."""
        gids = [g for g in sorted(self.tracks)
                if g not in exclude and tick - self.tracks[g].last_tick <= self.max_age_ticks]
        if not gids:
            return np.zeros((0, obs_steps, 4))
        slots = np.array([self._slot[g] for g in gids], np.int64)
        last = self._last[slots]
        ticks = last[:, None] + np.arange(-obs_steps + 1, 1)
        at = ticks % self._ring
        present = (self._stamp[slots[:, None], at] == ticks) & (ticks >= (last - self._ring + 1)[:, None])
        return padded_backward(present, self._pos[slots[:, None], at], self._vel[slots[:, None], at])

    def due(self, tick: int, obs_steps: int, max_gap: int = 2,
            accel_std: float | None = None,
            maneuver_accel_std: float | None = None) -> list[tuple[GlobalTrack, np.ndarray]]:
        """`due_with_cov`'s windows alone."""
        return self.due_with_cov(tick, obs_steps, max_gap, accel_std, maneuver_accel_std)[0]

    def due_with_cov(self, tick: int, obs_steps: int, max_gap: int = 2, accel_std: float | None = None,
                     maneuver_accel_std: float | None = None
                     ) -> tuple[list[tuple[GlobalTrack, np.ndarray]], np.ndarray | None]:
        """Global tracks seen within the age limit whose last `obs_steps` ticks (ending at their last
        observation) are covered: (track, (obs_steps, 4) array of {x, y, u, v}).

        A tick with no sample (a batch that came late, a tick the ego had to skip) is filled by linear
        interpolation between its neighbours if the hole is at most `max_gap` ticks; velocities are then
        backward differences of the filled positions, as on the wire. With `accel_std` (m/s^2) the window is
        instead the constant-velocity Kalman smoother's states (ego/window_smoother.py) over every tick the
        track keeps up to its last, measured at each by all the cameras that saw it then (`combined_measurements`);
        which windows are due is the same either way. Returns the windows and, with `accel_std`, the covariance
        (len(windows), 4, 4) of each window's last state (`smooth_states_and_cov`; None without)."""
        gids = [g for g in sorted(self.tracks) if tick - self.tracks[g].last_tick <= self.max_age_ticks]
        if not gids:
            return [], (np.zeros((0, 4, 4)) if accel_std is not None else None)
        slots = np.array([self._slot[g] for g in gids], np.int64)
        last = self._last[slots]
        ticks = last[:, None] + np.arange(-(obs_steps + max_gap) + 1, 1)  # (P, max_gap + obs_steps)
        at = ticks % self._ring
        present = (self._stamp[slots[:, None], at] == ticks) & (ticks >= (last - self._ring + 1)[:, None])
        rejected = window_rejected(present, max_gap)
        full = present[:, max_gap:].all(axis=1)
        arrs = np.concatenate([self._pos[slots[:, None], at], self._vel[slots[:, None], at]], axis=2)[:, max_gap:]
        holes = np.flatnonzero(~rejected & ~full)
        state_cov = None
        if accel_std is not None:
            keep = np.flatnonzero(~rejected)
            span = max(self._ring, obs_steps + max_gap)
            kt = last[keep, None] + np.arange(-span + 1, 1)  # (K, span) every tick the ring may hold
            kat = kt % self._ring
            ks = slots[keep, None]
            held = (self._stamp[ks, kat] == kt) & (kt >= (last[keep] - self._ring + 1)[:, None])
            arrs[keep], state_cov = smooth_states_and_cov(self._zpos[ks, kat], self._zcov[ks, kat], held, accel_std,
                                                          last=obs_steps, maneuver_accel_std=maneuver_accel_std)
        elif len(holes):
            arrs[holes] = filled_windows(ticks[holes], present[holes], self._pos[slots[holes, None], at[holes]],
                                         self._vel[slots[holes, None], at[holes]], max_gap)
        return [(self.tracks[gids[k]], arrs[k]) for k in np.flatnonzero(~rejected).tolist()], state_cov
