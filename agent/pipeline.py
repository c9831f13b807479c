"""Detections -> tracker -> grid resampling -> TrackBatch: the path every source goes through."""

from __future__ import annotations

import time

import numpy as np

from agent.config import TrackerConfig
from agent.resample import GridResampler
from agent.tracker import Tracker
from shared.timegrid import time_of
from shared.wire import Header, Track, TrackBatch


class AgentPipeline:
    """Feed frames with `add_frame`; `due_batches` yields one TrackBatch per grid tick passed."""

    def __init__(
        self, camera: str, tracker: TrackerConfig, publish_coasting_s: float, first_tick: int, frame: str = "camera"
    ) -> None:
        """`frame`: what the positions are in: "camera" (3-D, OpenCV axes) or "ground" (X, Y, 0 on the
        camera's ground plane, for a camera with only a homography)."""
        self.camera = camera
        self.frame = frame
        self.tracker = Tracker(tracker)
        self.resampler = GridResampler()
        self.publish_coasting_s = publish_coasting_s
        self.next_tick = first_tick
        self.seq = 0
        self.last_frame_t: float | None = None

    def skip_to(self, tick: int) -> int:
        """Publish nothing for the ticks before `tick` not yet published (they are stale: the agent was
        stopped or starved past them); returns how many were skipped. The seq numbers go on without a hole
        (nothing was lost on the way), and the tracker keeps its ids."""
        skipped = max(0, tick - self.next_tick)
        self.next_tick += skipped
        return skipped

    def add_frame(self, t: float, positions: np.ndarray, covs: np.ndarray | None = None,
                  appearance: np.ndarray | None = None) -> list[TrackBatch]:
        """One frame at time t (s since the epoch), its detections with covariances and (where the detector
        describes them) appearance descriptors; returns the batches of every tick now in the past."""
        confirmed = self.tracker.update(t, positions, covs, appearance)
        self.last_frame_t = t
        out = []
        while time_of(self.next_tick) <= t:
            tick = self.next_tick
            t_tick = time_of(tick)
            rows = [
                (tr.id, tr.history, tr.velocity, tr.P[:3, :3].copy(), bool(tr.updated))
                for tr in confirmed
                if t - tr.last_update <= self.publish_coasting_s
            ]
            samples = self.resampler.sample(tick, t_tick, rows)
            tracks = [Track(s.track_id, s.position, s.velocity, s.covariance, s.visible) for s in samples]
            out.append(TrackBatch(Header(self.camera, self.seq, tick, time.time()), tracks, self.frame))
            self.seq += 1
            self.next_tick += 1
        return out
