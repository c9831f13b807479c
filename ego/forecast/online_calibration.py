"""Online self-calibration of forecast regions: adaptive conformal inference on the radius (Gibbs & Candès
2021, ACI, in its radius-scale form).

Every published forecast is later checked by the truth: the fused position of the same track 1..12 ticks
after its last observation. For horizon step k and target coverage c (miss rate a = 1 - c), the published
radius is base[k, c] * exp(s[k, c]), and each check at step k moves the log scale by

    s <- s + gamma * (err - a),   err = 1 if the truth fell outside the radius that was published, else 0,

so the scale grows after misses and shrinks slowly after hits; its long-run miss rate is a within
(2 * bound + gamma) / (gamma * checks) whatever the data do (s is kept in [-bound, bound], ln-units). The
checks of one tick are applied as one sum, then clipped. The state is a function of the checks, in the order
they come: no clock and no randomness, so a replay that feeds the same ticks gets the same radii.

`PendingForecasts` keeps what was published until its truths have come (bounded; forgets tracks that end);
`OnlineCalibration` is the state and its bookkeeping (running coverage per step and target). Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ego.forecast.regions import mahalanobis_sq
from shared.timegrid import PRED_STEPS

MAX_PENDING = 12 * 1024  # forecasts waiting for their truth: 12 ticks of a full ForecastBatch


def aci_update(log_scale: np.ndarray, steps: np.ndarray, misses: np.ndarray, alpha: np.ndarray, gamma: float,
               bound: float) -> np.ndarray:
    """The new log scales (K, C) after checks: `steps` (M,) horizon indices 0..K-1, `misses` (M, C) bool
    (truth outside the published radius), `alpha` (C,) target miss rates; `gamma` the step size, `bound` the
    limit of |log scale|. The checks' sum is added, then clipped."""
    out = np.array(log_scale, np.float64, copy=True)
    if len(steps):
        delta = gamma * (np.asarray(misses, np.float64) - np.asarray(alpha, np.float64)[None])
        np.add.at(out, np.asarray(steps, np.intp), delta)
    return np.clip(out, -bound, bound)


@dataclass
class _Pending:
    means: np.ndarray  # (12, 2) m
    covs: np.ndarray  # (12, 2, 2) m^2
    radii: np.ndarray  # (12, C) the radii published with it


@dataclass
class PendingForecasts:
    """Published forecasts by (gid, obs_tick) until the truth of their last step has come; at most `limit`
    (the oldest obs_tick goes first beyond it)."""

    limit: int = MAX_PENDING
    items: dict[tuple[int, int], _Pending] = field(default_factory=dict)

    def add(self, gid: int, obs_tick: int, means: np.ndarray, covs: np.ndarray, radii: np.ndarray) -> None:
        """Keeps one forecast (a later one of the same (gid, obs_tick) replaces it)."""
        self.items[(gid, obs_tick)] = _Pending(np.asarray(means, np.float64), np.asarray(covs, np.float64),
                                               np.asarray(radii, np.float64))
        if len(self.items) > self.limit:
            for key in sorted(self.items, key=lambda k: (k[1], k[0]))[: len(self.items) - self.limit]:
                del self.items[key]

    def check(self, tick: int, truths: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """The checks the truths of `tick` (gid -> position (2,) m, same frame as the forecasts) make: horizon
        indices (M,) and misses (M, C), in (gid, obs_tick) order. Drops forecasts whose last step is at or
        before `tick`."""
        keys, steps = [], []
        for key in sorted(self.items):
            k = tick - key[1] - 1
            if 0 <= k < PRED_STEPS and key[0] in truths:
                keys.append(key)
                steps.append(k)
        misses = np.zeros((0, 0), bool)
        if keys:
            at = [(self.items[key], k) for key, k in zip(keys, steps)]
            d2 = mahalanobis_sq(np.array([p.means[k] for p, k in at]), np.array([p.covs[k] for p, k in at]),
                                np.array([truths[key[0]] for key in keys], np.float64))
            misses = d2[:, None] > np.array([p.radii[k] for p, k in at]) ** 2
        for key in [k for k in self.items if k[1] + PRED_STEPS <= tick]:
            del self.items[key]
        return np.array(steps, np.intp), misses

    def forget(self, alive: set[int]) -> None:
        """Drops the forecasts of tracks not in `alive` (ended: their truth will never come)."""
        for key in [k for k in self.items if k[0] not in alive]:
            del self.items[key]


class OnlineCalibration:
    """ACI state of the published regions. `base_radii` (12, C): the offline radii for `targets` (C,)
    coverages (fractions); `gamma` step size per check; `bound` limit of |log scale| (ln units: 2.3 lets the
    radius grow or shrink tenfold)."""

    def __init__(self, base_radii: np.ndarray, targets: tuple[float, ...], gamma: float = 0.005,
                 bound: float = 2.3, adapt: bool = True, limit: int = MAX_PENDING) -> None:
        base = np.asarray(base_radii, np.float64)
        if base.shape != (PRED_STEPS, len(targets)):
            raise ValueError(f"base_radii: expected shape ({PRED_STEPS}, {len(targets)}), got {base.shape}")
        self.base = base
        self.targets = tuple(targets)
        self.alpha = 1.0 - np.asarray(targets, np.float64)
        self.gamma = float(gamma)
        self.bound = float(bound)
        self.adapt = adapt  # False: the checks are counted, the radii stay the offline ones
        self.log_scale = np.zeros_like(base)
        self.checks = np.zeros(PRED_STEPS, np.int64)  # per step
        self.hits = np.zeros_like(base, dtype=np.int64)  # per step and target: truths inside
        self.updates = 0  # checks applied so far: names the state a forecast was published with
        self.pending = PendingForecasts(limit)

    def scales(self) -> np.ndarray:
        """(12, C) factors applied to the base radii now."""
        return np.exp(self.log_scale)

    def radii(self) -> np.ndarray:
        """(12, C) radii published now."""
        return self.base * self.scales()

    def observe(self, tick: int, truths: dict[int, np.ndarray], alive: set[int] | None = None) -> int:
        """Checks the pending forecasts against the truths of `tick` (gid -> position (2,) m), updates the
        state, forgets tracks not in `alive` (None: none forgotten); returns the number of checks."""
        steps, misses = self.pending.check(tick, truths)
        if len(steps):
            np.add.at(self.checks, steps, 1)
            np.add.at(self.hits, steps, (~misses).astype(np.int64))
            if self.adapt:
                self.log_scale = aci_update(self.log_scale, steps, misses, self.alpha, self.gamma, self.bound)
            self.updates += len(steps)
        if alive is not None:
            self.pending.forget(alive)
        return len(steps)

    def publish(self, gid: int, obs_tick: int, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
        """Keeps a forecast for checking and returns the radii (12, C) published with it."""
        r = self.radii()
        self.pending.add(gid, obs_tick, means, covs, r)
        return r

    def coverage(self) -> np.ndarray:
        """(12, C) running share of checked truths inside the published regions (NaN where none was checked)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.checks[:, None] > 0, self.hits / np.maximum(self.checks[:, None], 1), np.nan)
