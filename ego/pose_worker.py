"""Pose recovery beside the ego's loop: the main thread decides which poses to ask for and applies the
outcomes; a worker thread fetches the cameras' features and estimates (ego/pose_recovery.py), which can
take seconds without holding up a tick.

A camera is asked for when it is live, not the ego's own, has no configured pose, and either has no pose
yet or only one from co-observed pedestrians (source `tracks`, ego/track_pose.py: a features estimate replaces
it), or was asked to refresh (`refresh?camera=<cam>`, at most once per pose_recovery.retry_s), or holds a pose
stored by an earlier run that was not yet checked against what the camera shows now; a refused estimate is
tried again after pose_recovery.retry_s. A stored pose that the new estimate disagrees with is replaced by it.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from collections import Counter
from collections.abc import Callable

import numpy as np

from ego.config import EgoConfig
from ego.pose_recovery import Outcome, recover_pose
from ego.pose_registry import PoseEntry, PoseRegistry, agrees, rotation_angle_deg
from shared.errors import MessageError
from shared.wire import Features

log = logging.getLogger("coop-ego")


class PoseWorker:
    """Pose jobs and their outcomes between the main thread and one worker thread.

    cfg: the ego's config (its camera, agents and pose_recovery settings); registry: the poses, changed only
    on the main thread (`apply_outcomes`); fetch: camera -> its Features, blocking (a query on the bus),
    raising MessageError if there is no valid answer.
    """

    def __init__(self, cfg: EgoConfig, registry: PoseRegistry, fetch: Callable[[str], Features]) -> None:
        self.cfg = cfg
        self.registry = registry
        self.fetch = fetch
        self.counters: Counter[str] = Counter()  # main thread
        self.features: dict[str, Features] = {}  # written by the worker thread
        self.jobs: queue.Queue[str] = queue.Queue()
        self.outcomes: queue.Queue[Outcome] = queue.Queue()
        self.in_flight: set[str] = set()
        self.next_try: dict[str, float] = {}  # camera -> wall clock (s since the epoch) of its next try
        self.refresh: set[str] = set()
        self.checked: set[str] = set()  # cameras whose stored pose was checked against a new estimate
        self.refreshed_at: dict[str, float] = {}  # camera -> monotonic time of its last accepted refresh request
        self.refresh_lock = threading.Lock()  # requests come on the bus's threads

    def request_refresh(self, camera: str, now: float) -> str:
        """Ask for `camera`'s pose to be estimated again at the next chance (any thread; now: a monotonic
        clock, s). Returns 'queued <camera>', or 'refused: …' (and nothing asked) for the ego's own camera,
        one not configured, or a camera asked for less than pose_recovery.retry_s ago: a flood of requests
        must not keep the worker estimating."""
        if camera not in self.cfg.agents or camera == self.cfg.camera:
            return f"refused: {camera[:64]!r} is not a configured agent other than the ego's camera"
        with self.refresh_lock:
            since = now - self.refreshed_at.get(camera, -math.inf)
            if since < self.cfg.pose_recovery.retry_s:
                return f"refused: {camera} was asked for {since:.1f} s ago (at most once per {self.cfg.pose_recovery.retry_s} s)"
            self.refreshed_at[camera] = now
        self.next_try[camera] = 0.0
        self.refresh.add(camera)
        return f"queued {camera}"

    def start(self, stop: threading.Event) -> threading.Thread:
        """Start the worker thread (a daemon thread); it ends within 0.2 s of `stop` being set."""
        worker = threading.Thread(target=self.run, args=(stop,), name="pose-recovery", daemon=True)
        worker.start()
        return worker

    def run(self, stop: threading.Event) -> None:
        """The worker thread: one job at a time until `stop`."""
        while not stop.is_set():
            try:
                camera = self.jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            self.outcomes.put(self.work(camera))

    def work(self, camera: str) -> Outcome:
        """One job: fetch the ego camera's features (once) and `camera`'s (afresh), then try to place it."""
        try:
            for cam in (self.cfg.camera, camera):
                if cam not in self.features or cam == camera:
                    self.features[cam] = self.fetch(cam)
            return recover_pose(self.registry, camera, dict(self.features), self.cfg.pose_recovery)
        except MessageError as exc:
            return Outcome(camera, False, f"features_{exc.reason}")
        except Exception as exc:  # an estimator failure must not kill recovery for everyone
            log.warning("pose recovery of %s failed: %s", camera, exc)
            return Outcome(camera, False, "estimator_error")

    def schedule(self, alive: set[str], now: float, keep: frozenset[str] | set[str] = frozenset()) -> list[str]:
        """Main thread: queue jobs for the poses of live cameras (`alive`) the registry lacks (or that were
        asked to refresh) and whose retry time has come (now: wall clock, s); returns the cameras queued.
        `keep`: cameras whose `tracks` pose no features estimate may replace unless asked to refresh
        (placed again after a change, ego/track_pose.py)."""
        if not self.cfg.pose_recovery.enabled:
            return []
        if self.cfg.camera not in alive and self.cfg.camera not in self.features:
            return []  # our own camera's features are needed too: wait until its agent is up
        queued = []
        for cam in sorted(alive & set(self.cfg.agents)):
            if cam == self.cfg.camera or cam in self.in_flight or self.registry.is_configured(cam):
                continue
            entry = self.registry.get(cam)
            # a pose from co-observed pedestrians is a stand-in: a features estimate, when one comes, replaces it
            replaceable = entry is not None and entry.source == "tracks" and cam not in keep
            if entry is not None and not replaceable and cam not in self.refresh and not self.unchecked(cam):
                continue
            if now < self.next_try.get(cam, 0.0):
                continue
            self.in_flight.add(cam)
            self.jobs.put(cam)
            queued.append(cam)
        return queued

    def unchecked(self, camera: str) -> bool:
        """Whether `camera`'s pose came from the state file and was not yet checked against its view."""
        entry = self.registry.get(camera)
        return entry is not None and entry.source == "stored" and camera not in self.checked

    def apply_check(self, o: Outcome, stored: PoseEntry, now: float) -> None:
        """Main thread: a new estimate `o` of a camera whose pose was `stored` by an earlier run. Agreeing
        (within 3x the quality bounds: `pose_verified_<cam>`), it is kept; disagreeing, the new estimate
        replaces it (`pose_stored_replaced_<cam>`); refused, it is kept and checked again after retry_s."""
        rc = self.cfg.pose_recovery
        if not o.accepted or o.entry is None:
            self.counters[f"pose_check_refused_{o.reason}"] += 1
            self.next_try[o.camera] = now + rc.retry_s
            log.info("stored pose of %s not checked: %s", o.camera, o.reason)
            return
        self.checked.add(o.camera)
        if agrees(stored, o.entry, 3 * rc.max_rotation_sigma_deg, 3 * rc.max_translation_sigma_m):
            self.counters[f"pose_verified_{o.camera}"] += 1
            log.info("stored pose of %s agrees with what it shows now", o.camera)
            return
        self.registry.set(o.camera, o.entry)
        self.counters[f"pose_stored_replaced_{o.camera}"] += 1
        log.warning("stored pose of %s disagrees with what it shows now (%.1f deg, %.2f m apart): replaced by "
                    "the new estimate", o.camera, rotation_angle_deg(stored.R @ o.entry.R.T),
                    float(np.linalg.norm(stored.t - o.entry.t)))

    def apply_outcomes(self, now: float) -> int:
        """Main thread: put the worker's accepted poses into the registry, count each outcome
        (`pose_accepted_<cam>`, `pose_refused_<reason>`) and set a refused camera's retry time from `now`
        (wall clock, s); returns the outcomes applied."""
        n = 0
        while True:
            try:
                o = self.outcomes.get_nowait()
            except queue.Empty:
                return n
            n += 1
            self.in_flight.discard(o.camera)
            check = self.unchecked(o.camera) and o.camera not in self.refresh
            self.refresh.discard(o.camera)
            stored = self.registry.get(o.camera)
            if check and stored is not None:
                self.apply_check(o, stored, now)
            elif o.accepted and o.entry is not None and self.registry.set(o.camera, o.entry):
                self.counters[f"pose_accepted_{o.camera}"] += 1
                log.info("pose of %s %s: %d inliers, rotation sigma %.3f deg", o.camera, o.entry.source,
                         o.entry.inliers, o.entry.rot_std_deg)
            else:
                self.counters[f"pose_refused_{o.reason}"] += 1
                self.next_try[o.camera] = now + self.cfg.pose_recovery.retry_s
                log.info("pose of %s refused: %s", o.camera, o.reason)
