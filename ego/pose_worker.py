"""Pose recovery beside the ego's loop: the main thread decides which poses to ask for and applies the
outcomes; a worker thread fetches the cameras' features and estimates (ego/pose_recovery.py), which can
take seconds without holding up a tick.

A camera is asked for when it is live, not the ego's own, has no configured pose, and either has no pose
yet or was asked to refresh (`?refresh=<cam>` on the ego's poses queryable); a refused estimate is tried
again after pose_recovery.retry_s.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import Counter
from collections.abc import Callable

from ego.config import EgoConfig
from ego.pose_recovery import Outcome, recover_pose
from ego.pose_registry import PoseRegistry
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

    def request_refresh(self, camera: str) -> bool:
        """Ask for `camera`'s pose to be estimated again at the next chance (any thread); False (and
        nothing asked) for the ego's own camera or one not configured."""
        if camera not in self.cfg.agents or camera == self.cfg.camera:
            return False
        self.next_try[camera] = 0.0
        self.refresh.add(camera)
        return True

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

    def schedule(self, alive: set[str], now: float) -> list[str]:
        """Main thread: queue jobs for the poses of live cameras (`alive`) the registry lacks (or that were
        asked to refresh) and whose retry time has come (now: wall clock, s); returns the cameras queued."""
        if not self.cfg.pose_recovery.enabled:
            return []
        if self.cfg.camera not in alive and self.cfg.camera not in self.features:
            return []  # our own camera's features are needed too: wait until its agent is up
        queued = []
        for cam in sorted(alive & set(self.cfg.agents)):
            if cam == self.cfg.camera or cam in self.in_flight or self.registry.is_configured(cam):
                continue
            if self.registry.get(cam) is not None and cam not in self.refresh:
                continue
            if now < self.next_try.get(cam, 0.0):
                continue
            self.in_flight.add(cam)
            self.jobs.put(cam)
            queued.append(cam)
        return queued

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
            self.refresh.discard(o.camera)
            if o.accepted and o.entry is not None and self.registry.set(o.camera, o.entry):
                self.counters[f"pose_accepted_{o.camera}"] += 1
                log.info("pose of %s %s: %d inliers, rotation sigma %.3f deg", o.camera, o.entry.source,
                         o.entry.inliers, o.entry.rot_std_deg)
            else:
                self.counters[f"pose_refused_{o.reason}"] += 1
                self.next_try[o.camera] = now + self.cfg.pose_recovery.retry_s
                log.info("pose of %s refused: %s", o.camera, o.reason)
