"""How much a pedestrian's forecast moves from one tick to the next, beside how much the pedestrian moves.

A forecast of global track `gid` made from its state at `obs_tick` t has means for ticks t + 1 ... t + 12
(horizons +0.4 ... +4.8 s). Two forecasts of the same gid from consecutive observation ticks t and t + 1 are
compared in two alignments:

- `jump`, same horizon: |mean_{t+1}(+k) - mean_t(+k)|, k = 1 ... 12. The two means are for instants 0.4 s
  apart, so a pedestrian walking steadily at speed s moves each of them by s * 0.4 s: the `motion` (the fused
  position's own displacement |state_{t+1} - state_t|) is what it should be compared with. This is the
  figure of issue 10 ("the +4.8 s mean moves a median 1.95 m from one tick to the next").
- `revision`, same instant: the forecast for tick t + k made at t against the one made at t + 1, k = 1 ...
  12: |mean_{t+1}(+(k - 1)) - mean_t(+k)|, where for k = 1 the later "forecast" is the fused position at
  t + 1 itself. Zero for a forecaster whose forecasts never change their mind.

Only a gid's first forecast from each obs_tick is used (a track the ego keeps forecasting while it is not
seen again has the same obs_tick in several batches), so one pair is one step of fresh observations. Pure
function of decoded ForecastBatches; units are metres.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from shared.timegrid import PRED_STEPS, STEP_S
from shared.wire import Forecast, ForecastBatch


@dataclass(frozen=True)
class JumpStats:
    """Per-horizon statistics over `pairs` consecutive forecast pairs: `jump` and `revision` (PRED_STEPS, 3)
    m with columns median, p90, max, row k - 1 for horizon +k * 0.4 s; `motion` (3,) m the same of the fused
    position's displacement per tick. Empty (pairs 0) gives NaN."""

    pairs: int
    jump: np.ndarray
    revision: np.ndarray
    motion: np.ndarray

    def as_dict(self) -> dict[str, object]:
        """JSON-ready: per horizon (s) the median/p90/max of jump and revision (m, 3 decimals)."""
        def row(a: np.ndarray) -> dict[str, float | None]:
            return {n: (None if not np.isfinite(x) else round(float(x), 3)) for n, x in zip(("median", "p90", "max"), a)}
        return {
            "pairs": self.pairs,
            "motion_m": row(self.motion),
            "horizons": [
                {"horizon_s": round((k + 1) * STEP_S, 1), "jump_m": row(self.jump[k]), "revision_m": row(self.revision[k])}
                for k in range(PRED_STEPS)
            ],
        }


def _stats(x: np.ndarray) -> np.ndarray:
    """median, p90, max along axis 0 of (N, ...) -> (..., 3); NaN when N = 0."""
    if len(x) == 0:
        return np.full(x.shape[1:] + (3,), np.nan)
    return np.stack([np.median(x, axis=0), np.percentile(x, 90, axis=0), x.max(axis=0)], axis=-1)


def consecutive_pairs(forecasts: Iterable[tuple[str, int, Forecast]]
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The forecast pairs of the module docstring from (sender, tick of its batch, forecast) items:
    (means_t, means_t1) (N, 12, 2) m and (state_t, state_t1) (N, 2) m fused positions, for every (sender, gid)
    forecast from obs_tick t and from t + 1. Items may come in any order; each (sender, gid, obs_tick) counts
    once, from its batch with the lowest tick."""
    first: dict[tuple[str, int, int], tuple[int, np.ndarray, np.ndarray]] = {}
    for sender, tick, f in forecasts:
        key = (sender, int(f.gid), int(f.obs_tick))
        if key not in first or tick < first[key][0]:
            first[key] = (tick, np.asarray(f.means, float), np.asarray(f.state, float)[:2])
    m0, m1, s0, s1 = [], [], [], []
    for (sender, gid, t), (_, means, state) in first.items():
        nxt = first.get((sender, gid, t + 1))
        if nxt is None:
            continue
        m0.append(means)
        m1.append(nxt[1])
        s0.append(state)
        s1.append(nxt[2])
    if not m0:
        return np.zeros((0, PRED_STEPS, 2)), np.zeros((0, PRED_STEPS, 2)), np.zeros((0, 2)), np.zeros((0, 2))
    return np.array(m0), np.array(m1), np.array(s0), np.array(s1)


def pair_displacements(means_t: np.ndarray, means_t1: np.ndarray, state_t: np.ndarray, state_t1: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For N pairs: jump (N, 12), revision (N, 12) and motion (N,) in m, as the module docstring defines them.
    means_* (N, 12, 2) m, state_* (N, 2) m."""
    jump = np.linalg.norm(means_t1 - means_t, axis=-1)
    later = np.concatenate([state_t1[:, None, :], means_t1[:, :-1]], axis=1)  # t+1's estimate of ticks t+1 ... t+12
    revision = np.linalg.norm(later - means_t, axis=-1)
    motion = np.linalg.norm(state_t1 - state_t, axis=-1)
    return jump, revision, motion


def jump_stats(forecasts: Iterable[tuple[str, int, Forecast]]) -> JumpStats:
    """Jump, revision and motion statistics of (sender, batch tick, forecast) items (see consecutive_pairs)."""
    m0, m1, s0, s1 = consecutive_pairs(forecasts)
    jump, revision, motion = pair_displacements(m0, m1, s0, s1)
    return JumpStats(len(m0), _stats(jump), _stats(revision), _stats(motion))


def forecast_jump(batches: Iterable[ForecastBatch]) -> JumpStats:
    """Jump, revision and motion statistics (JumpStats) of a recording's ForecastBatches."""
    return jump_stats((b.header.sender, b.header.tick, f) for b in batches for f in b.forecasts)
