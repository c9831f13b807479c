"""Poses from co-observed pedestrians, live: one PoseMonitor (ego/pose/from_tracks.py) per camera pair, fed
with the pair's TrackBatches of every tick, and what the ego does with their verdicts.

Runs inside the tick (EgoPipeline.process_tick, before fusion), not in a thread: the same batches in the same
order give the same verdicts, so a replay of a recording reproduces the live ticks exactly.

Pairs: (ego camera, C) for every other camera C whose batch and the ego's are both in the tick; and, for a
camera C without any pose whose direct monitor has none yet, (B, C) for cameras B with a pose (at most
`max_chain_pairs` of them, in name order), so that C is placed through B (chained) when it shares pedestrians
with B but not with the ego. Snapshots hold a batch's visible tracks only: a coasting track's position is
the tracker's extrapolation, not a sighting. Work per tick: every pair's monitor steps each tick (its
change test), its full estimate comes once a `period` (max(estimator.estimate_every_ticks, ceil(pairs /
max_estimates_per_tick)) ticks), and a pair starts at a tick of its own phase so that the estimates of
different pairs fall on different ticks; a registry pose is checked against a pair's co-observations once a
period too. A pair is planar (rotation about the ground normal, translation
in the plane) when both batches are in the "ground" frame; mixed frames ("ground" and "camera") get the
general 3-D fit: the registry's pose of such a camera is a rigid 3-D transform between the frames all the
same, and the ground frame's points (Z = 0) and the camera's are both sightings of the same people.

What the verdicts do (C a camera, monitor of the pair (ego, C) unless said otherwise):

* accepted, C has no pose: C gets the pose as registry source `tracks`, with its sigmas (persisted in the
  state file like the others, loaded as `stored` on restart, published on `poses`). Through a chain pair
  (B, C): the composition with B's pose, `via` B, sigmas combined.
* accepted, C has a stored pose: it is replaced if it disagrees (beyond 3 sigma of the two) - a stored pose
  is the weakest evidence, from an earlier run, and the camera may have moved since; else kept.
* accepted, C has a features pose (estimated, chained): kept (ORB's is the more precise), unless C's
  change was noticed (below): then it is stale and the new pose replaces it. A later features estimate
  replaces a `tracks` pose (the pose worker keeps asking for one, ego/pose_worker.py), except one placed
  after a change: the agent's features date from its start, before the change (`replaced_after_change`).
* refined (a sharper estimate consistent with the accepted one): it replaces the monitor's own pose in the
  registry when its rotation sigma has shrunk to REFINE_RATIO of it.
* a configured pose is never replaced.
* `reference_agrees` False: C's registry pose does not fit the co-observations:
  `pose_tracks_disagree_<C>` counts each time it turns so, the health status names C while it lasts;
  True: `pose_tracks_agree_<C>` counts each time it turns so (the check ran and confirmed the pose).
* "changed": C's accepted pose stopped fitting (the camera was bumped?): the monitor's own tests (ego/pose/
  track_monitor.py: the associated pairs' residuals over a short and a long window, and, once a turned camera's
  tracker has dropped all its tracks, a new estimate from the pedestrians seen since). `pose_tracks_changed_<C>`,
  and C's tracks are withheld from fusion (`tracks_withheld_<C>` per batch) until a new pose is accepted and in
  the registry (for a configured camera: until its configured pose fits again).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field, replace

import numpy as np

from ego.config import PoseFromTracksConfig
from ego.pose.from_tracks import MonitorStatus, PoseMonitor, TrackPose, TrackSnapshot
from ego.pose.track_estimator import sanitized_rows
from ego.pose_registry import PoseEntry, PoseRegistry, agrees, compose, rotation_angle_deg
from shared.timegrid import time_of
from shared.wire import TrackBatch

log = logging.getLogger("coop-ego.track_pose")

FEATURES_SOURCES = ("estimated", "chained")
REFINE_RATIO = 0.7  # a refined pose replaces the registry's when its rotation sigma is at most this share of it


def snapshot_of(batch: TrackBatch, default_std_m: float) -> TrackSnapshot:
    """The visible tracks of `batch` as a TrackSnapshot in the batch's own frame: ids (n,), positions (n, 3) m,
    covariances (n, 3, 3) m^2, `default_std_m`^2 I where the batch gives none; sanitized (once per camera and
    tick, however many pairs it is in)."""
    tracks = [t for t in batch.tracks if t.visible]
    if not tracks:
        return TrackSnapshot.empty()
    n = len(tracks)
    default = default_std_m**2 * np.eye(3)
    return TrackSnapshot.sanitized(
        np.array([t.id for t in tracks], dtype=np.int64),
        np.array([t.p for t in tracks], dtype=float).reshape(n, 3),
        np.array([default if t.cov is None else t.cov for t in tracks], dtype=float).reshape(n, 3, 3),
    )


def snapshots_of(batches: dict[str, TrackBatch], default_std_m: float) -> dict[str, TrackSnapshot]:
    """`snapshot_of` of every batch (camera -> its batch), array for array, sanitized in one pass over all the
    tick's visible tracks (`sanitized_rows`) instead of one per camera (numpy's per-call overhead is the cost
    of 20 tracks). Batches as the wire decodes them take that pass (integer ids, which `sanitized` reads as
    floats, exact below 2^53; positions of 3 and covariances of 3 x 3 numbers, or None); a tick with any
    other sends every camera through `snapshot_of`."""
    cams = sorted(batches)
    out = {cam: TrackSnapshot.empty() for cam in cams}
    tracks = [(k, t) for k, cam in enumerate(cams) for t in batches[cam].tracks if t.visible]
    if not tracks:
        return out
    n = len(tracks)
    default = default_std_m**2 * np.eye(3)
    try:
        ids = np.array([t.id for _, t in tracks])
        pos = np.array([t.p for _, t in tracks], dtype=float)
        cov = np.array([default if t.cov is None else t.cov for _, t in tracks], dtype=float)
        usual = (ids.dtype == np.int64 and pos.shape == (n, 3) and cov.shape == (n, 3, 3)
                 and bool((np.abs(ids) < 2**53).all()))
    except (TypeError, ValueError, OverflowError):
        usual = False
    if not usual:
        return {cam: snapshot_of(batches[cam], default_std_m) for cam in cams}
    cam, ids, pos, cov = sanitized_rows(np.array([k for k, _ in tracks], np.int64), ids, pos, cov)
    bounds = np.searchsorted(cam, np.arange(len(cams) + 1)).tolist()
    for k in sorted({k for k, _ in tracks}):  # a camera with visible tracks, even if none was usable
        s, e = bounds[k], bounds[k + 1]
        out[cams[k]] = TrackSnapshot(ids[s:e], pos[s:e], cov[s:e], True)
    return out


def entry_of(pose: TrackPose, tick: int) -> PoseEntry:
    """A registry entry (source `tracks`) of an accepted TrackPose found at `tick`."""
    assert pose.R is not None and pose.t is not None
    return PoseEntry(np.array(pose.R, dtype=float), np.array(pose.t, dtype=float), "tracks",
                     float(pose.rotation_sigma_deg), float(pose.translation_sigma_m), int(pose.associations),
                     float(pose.residual_m), time_of(tick))


def chained_entry(outer: PoseEntry, inner: PoseEntry, via: str) -> PoseEntry:
    """C's pose relative to the ego from `outer` (C relative to B) and `inner` (B relative to the ego), source
    `tracks` via B. Sigmas to first order: rotations add in quadrature; the translation's gains B's and
    B's rotation error swinging C's offset (|t_outer| * rotation sigma of B)."""
    R, t = compose(outer, inner)
    rot = math.hypot(outer.rot_std_deg, inner.rot_std_deg)
    swing = float(np.linalg.norm(outer.t)) * math.radians(inner.rot_std_deg)
    trans = math.sqrt(outer.trans_std_m**2 + inner.trans_std_m**2 + swing**2)
    return PoseEntry(R, t, "tracks", rot, trans, outer.inliers, outer.residual, outer.estimated_at, via)


def disagree(a: PoseEntry, b: PoseEntry) -> bool:
    """Whether two poses of a camera are further apart than 3 sigma of their combined uncertainty (the same
    3x as the pose worker's check of a stored pose)."""
    return not agrees(a, b, 3 * math.hypot(a.rot_std_deg, b.rot_std_deg), 3 * math.hypot(a.trans_std_m, b.trans_std_m))


@dataclass
class TrackPoseTick:
    """What the from-tracks poses decided at one tick: `withheld`, cameras whose tracks stay out of this
    tick's fusion; `placed`, cameras given a `tracks` pose; `ms`, the wall time it took."""

    withheld: list[str] = field(default_factory=list)
    placed: list[str] = field(default_factory=list)
    ms: float = 0.0


class TrackPoses:
    """The monitors of an ego's camera pairs and their verdicts over time (see the module's docstring).

    cfg: the ego's `pose_from_tracks` section; ego_camera: the reference of every registry pose. A pose it
    sets is saved in the registry's state file if the registry has one (live, not in replay)."""

    def __init__(self, cfg: PoseFromTracksConfig, ego_camera: str, agents: list[str]) -> None:
        self.cfg = cfg
        self.ego_camera = ego_camera
        self.slots = {a: i for i, a in enumerate(sorted(agents))}
        pairs = max(len(agents) - 1, 1)
        self.period = max(cfg.estimator.estimate_every_ticks, math.ceil(pairs / cfg.max_estimates_per_tick))
        self.estimator = replace(cfg.estimator, estimate_every_ticks=self.period)
        self.monitors: dict[tuple[str, str], tuple[bool, PoseMonitor]] = {}  # (a, b) -> (planar, monitor)
        self.changed: set[str] = set()  # cameras whose change was noticed and whose pose is not back yet
        self.disagreeing: set[str] = set()  # cameras whose registry pose the co-observations contradict
        self.agreeing: set[str] = set()  # cameras whose registry pose they confirmed at the last check
        # cameras placed again after a change: their agents' features date from before it (an agent extracts
        # them once, at its start), so a features estimate must not put the old pose back (ego/pose_worker.py)
        self.replaced_after_change: set[str] = set()
        self.counters: Counter[str] = Counter()

    def monitor(self, tick: int, a: str, b: str, planar: bool) -> PoseMonitor | None:
        """The monitor of pair (a, b), made anew if the pair's frames changed (an agent restarted otherwise).
        A new one starts only at a tick of its phase (`tick % period`, from the pair's cameras): monitors
        estimate on their first step and every `period` ticks after, so their estimates fall on different
        ticks; None before that."""
        got = self.monitors.get((a, b))
        if got is None or got[0] != planar:
            slot = self.slots.get(b, 0) + (0 if a == self.ego_camera else len(self.slots) * (1 + self.slots.get(a, 0)))
            if tick % self.period != slot % self.period:
                return None
            got = (planar, PoseMonitor(self.estimator, planar=planar))
            self.monitors[(a, b)] = got
        return got[1]

    def step(self, tick: int, batches: dict[str, TrackBatch], registry: PoseRegistry) -> TrackPoseTick:
        """Feed the monitors with this tick's batches (agent -> its batch), act on their verdicts (set poses in
        `registry`, note disagreements and changes); returns which cameras to withhold this tick."""
        out = TrackPoseTick()
        ego = batches.get(self.ego_camera)
        if ego is None:
            return self.withhold(out, batches)
        snaps = snapshots_of(batches, self.cfg.default_std_m)
        for cam in sorted(batches):
            if cam == self.ego_camera:
                continue
            planar = ego.frame == batches[cam].frame == "ground"
            current = registry.get(cam)
            # the registry's pose is checked once a period (its cost is the monitor's window, each time), at
            # the pair's own phase, and not when it is this monitor's own (it fits by construction)
            own = current is not None and current.source == "tracks" and not current.via
            checked = current is not None and not own and tick % self.period == self.slots.get(cam, 0) % self.period
            reference = (current.R, current.t) if checked and current is not None else None
            monitor = self.monitor(tick, self.ego_camera, cam, planar)
            if monitor is not None:
                status = monitor.step(tick, snaps[self.ego_camera], snaps[cam], reference)
                self.direct(tick, cam, status, registry, out)
        self.chains(tick, batches, snaps, registry, out)
        return self.withhold(out, batches)

    def withhold(self, out: TrackPoseTick, batches: dict[str, TrackBatch]) -> TrackPoseTick:
        out.withheld = sorted(c for c in self.changed if c in batches)
        for c in out.withheld:
            self.counters[f"tracks_withheld_{c}"] += 1
        return out

    def direct(self, tick: int, cam: str, status: MonitorStatus, registry: PoseRegistry, out: TrackPoseTick) -> None:
        """Act on the verdict of the (ego, cam) monitor."""
        if status.state == "changed" and cam not in self.changed:
            self.changed.add(cam)
            self.counters[f"pose_tracks_changed_{cam}"] += 1
            log.warning("tick %d: pose of %s no longer fits the pedestrians both cameras see (bumped?): its tracks "
                        "are withheld until a pose fits again (%s)", tick, cam, status.detail)
        placed = False
        if status.accepted_now and status.pose is not None and status.pose.status == "ok":
            placed = self.accept(tick, cam, entry_of(status.pose, tick), registry, out)
        elif status.refined_now and status.pose is not None and status.pose.status == "ok":
            self.refine(tick, cam, entry_of(status.pose, tick), registry)
        current = registry.get(cam)
        # the reference was the pose before this step: one just replaced, or one of a camera noticed to have
        # changed (that is reported as such), is no disagreement
        if status.reference_agrees is False and not placed and cam not in self.changed and cam not in self.disagreeing:
            self.disagreeing.add(cam)
            self.agreeing.discard(cam)
            self.counters[f"pose_tracks_disagree_{cam}"] += 1
            log.warning("the %s pose of %s disagrees with the pedestrians both cameras see (%s)",
                        current.source if current else "missing", cam, status.detail)
        elif status.reference_agrees:
            if cam not in self.agreeing:
                self.agreeing.add(cam)
                self.counters[f"pose_tracks_agree_{cam}"] += 1
            self.disagreeing.discard(cam)
            if cam in self.changed and current is not None and current.source == "configured":
                self.changed.discard(cam)  # the configured pose fits again: the camera is back
                log.info("configured pose of %s fits the pedestrians again: its tracks are used again", cam)

    def accept(self, tick: int, cam: str, entry: PoseEntry, registry: PoseRegistry, out: TrackPoseTick) -> bool:
        """A pose of `cam` (relative to the ego) accepted from tracks: into the registry or not (see the
        module's docstring); returns whether it went in."""
        current = registry.get(cam)
        bumped = cam in self.changed
        if current is None or current.source == "tracks":
            why = "placed"
        elif current.source == "stored" and (bumped or disagree(current, entry)):
            why = "replaced the stored pose"
            self.counters[f"pose_tracks_replaced_{cam}"] += 1
            if not bumped:  # found disagreeing with the pedestrians, as a reference check would have
                self.counters[f"pose_tracks_disagree_{cam}"] += 1
                log.warning("the stored pose of %s disagrees with the pedestrians both cameras see (%.1f deg, "
                            "%.2f m from their pose): replaced", cam, rotation_angle_deg(current.R @ entry.R.T),
                            float(np.linalg.norm(current.t - entry.t)))
        elif current.source in FEATURES_SOURCES and bumped:
            why = f"replaced the {current.source} pose"
            self.counters[f"pose_tracks_replaced_{cam}"] += 1
        else:
            if current.source == "stored":
                self.counters[f"pose_tracks_verified_{cam}"] += 1
            return False
        registry.set(cam, entry)
        if bumped:
            self.replaced_after_change.add(cam)
        self.changed.discard(cam)
        self.disagreeing.discard(cam)
        self.counters[f"pose_tracks_accepted_{cam}"] += 1
        out.placed.append(cam)
        log.info("tick %d: pose of %s from co-observed pedestrians (%s%s): %d associations, rotation sigma %.2f "
                 "deg, translation sigma %.3f m", tick, cam, why, f", via {entry.via}" if entry.via else "", entry.inliers,
                 entry.rot_std_deg, entry.trans_std_m)
        return True

    def refine(self, tick: int, cam: str, entry: PoseEntry, registry: PoseRegistry) -> None:
        """A sharper estimate consistent with the accepted pose: it replaces this monitor's own pose in the
        registry once its rotation sigma is at most REFINE_RATIO of the registry's (so the pose sharpens as
        evidence accumulates, with a bounded number of updates, saves and publications)."""
        current = registry.get(cam)
        if (current is not None and current.source == "tracks" and not current.via
                and entry.rot_std_deg <= REFINE_RATIO * current.rot_std_deg):
            registry.set(cam, entry)
            self.counters[f"pose_tracks_refined_{cam}"] += 1
            log.info("pose of %s from co-observed pedestrians refined: rotation sigma %.2f -> %.2f deg", cam,
                     current.rot_std_deg, entry.rot_std_deg)

    def chains(self, tick: int, batches: dict[str, TrackBatch], snaps: dict[str, TrackSnapshot],
               registry: PoseRegistry, out: TrackPoseTick) -> None:
        """Watch (B, C) pairs for cameras C without a pose and without a direct one in sight, B placed cameras;
        drop the pairs of cameras that got a pose."""
        for pair in [p for p in self.monitors if p[0] != self.ego_camera]:
            if registry.get(pair[1]) is not None or pair[0] in self.changed:
                del self.monitors[pair]  # placed meanwhile, or its reference moved
        homeless = [c for c in sorted(batches) if c != self.ego_camera and registry.get(c) is None]
        placed = [b for b in sorted(batches) if b != self.ego_camera and registry.get(b) is not None
                  and b not in self.changed]
        counted = {p for p in self.monitors if p[0] != self.ego_camera}
        watched = len(counted)
        for b, c in [(b, c) for c in homeless for b in placed]:
            if (b, c) not in self.monitors and watched >= self.cfg.max_chain_pairs:
                continue
            planar = batches[b].frame == batches[c].frame == "ground"
            monitor = self.monitor(tick, b, c, planar)
            if monitor is None:
                continue
            watched += (b, c) not in counted
            status = monitor.step(tick, snaps[b], snaps[c], None)
            inner = registry.get(b)
            if (status.accepted_now and status.pose is not None and status.pose.status == "ok"
                    and inner is not None and registry.get(c) is None):
                self.accept(tick, c, chained_entry(entry_of(status.pose, tick), inner, b), registry, out)

    def status_parts(self) -> list[str]:
        """The health status parts: cameras withheld after a change, cameras whose pose disagrees."""
        parts = []
        if self.changed:
            parts.append(f"pose changed, tracks withheld: {','.join(sorted(self.changed))}")
        if self.disagreeing - self.changed:
            parts.append(f"pose disagrees with co-observed pedestrians: {','.join(sorted(self.disagreeing - self.changed))}")
        return parts
