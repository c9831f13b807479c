"""Resampling tracks onto the shared 0.4 s grid, with velocities by backward difference.

A camera's frames fall anywhere in time; the wire carries each track's state at grid ticks k * 0.4 s.
The position at a tick is interpolated between the filtered positions of the frames before and after it.
The velocity is the backward difference (p_k - p_{k-1}) / 0.4 of grid positions, never a central one (that
would look into the future); a track's first sample uses its filter velocity.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shared.timegrid import STEP_S


def interpolate_at(history: list[tuple[float, np.ndarray]], t: float) -> np.ndarray | None:
    """Position at time t from the (time, position) samples bracketing it; None if t is outside them
    (beyond the newest sample by more than one step is not extrapolated)."""
    if not history:
        return None
    if len(history) == 1 or t >= history[-1][0]:
        return history[-1][1].copy() if abs(t - history[-1][0]) <= STEP_S else None
    (t0, p0), (t1, p1) = history[-2], history[-1]
    if t < t0:
        return None
    a = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
    return (1.0 - a) * p0 + a * p1


@dataclass
class GridSample:
    track_id: int
    tick: int
    position: np.ndarray  # (3,) m
    velocity: np.ndarray  # (3,) m/s, backward difference
    covariance: np.ndarray | None
    visible: bool


class GridResampler:
    """Remembers each track's previous grid position to form backward differences."""

    def __init__(self) -> None:
        self._last: dict[int, tuple[int, np.ndarray]] = {}

    def sample(
        self,
        tick: int,
        t_tick: float,
        tracks: Sequence[tuple[int, list[tuple[float, np.ndarray]], np.ndarray, np.ndarray | None, bool]],
    ) -> list[GridSample]:
        """tracks: (id, history of (t, position), filter velocity, covariance, visible) -> grid samples."""
        out = []
        alive = set()
        for tid, history, filter_velocity, cov, visible in tracks:
            p = interpolate_at(history, t_tick)
            if p is None:
                continue
            prev = self._last.get(tid)
            if prev is not None and prev[0] == tick - 1:
                v = (p - prev[1]) / STEP_S
            else:
                v = np.asarray(filter_velocity, dtype=float).copy()
            self._last[tid] = (tick, p)
            alive.add(tid)
            out.append(GridSample(tid, tick, p, v, cov, visible))
        self._last = {k: v for k, v in self._last.items() if k in alive}
        return out
