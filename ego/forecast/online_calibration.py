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

import numpy as np

from ego.forecast.regions import mahalanobis_sq
from shared.timegrid import PRED_STEPS
from shared.wire import MAX_FORECASTS

MAX_PENDING = PRED_STEPS * MAX_FORECASTS  # forecasts waiting for their truth: 12 ticks of a full ForecastBatch
FREE_ROW = np.iinfo(np.int64).max  # `newest` of a row that holds no track: never the oldest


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


class PendingForecasts:
    """Published forecasts by (gid, obs_tick) until the truth of their last step has come: per track a ring
    of 12 slots (obs_tick mod 12), in arrays, so a tick's checks are a few vectorised operations; at most
    `limit` forecasts (limit // 12 tracks; beyond it, the track whose newest forecast is oldest goes, the
    smaller gid of equals: found from per-row arrays, as a site with more tracks than rows evicts on most adds)."""

    def __init__(self, limit: int = MAX_PENDING, coverages: int = 2) -> None:
        self.max_rows = max(1, limit // PRED_STEPS)
        self.rows: dict[int, int] = {}  # gid -> row
        self.free: list[int] = []
        self._alloc(0, coverages)

    def _alloc(self, n: int, c: int) -> None:
        self.obs = np.full((n, PRED_STEPS), -1, np.int64)  # obs_tick per slot, -1: empty
        self.newest = np.full(n, FREE_ROW, np.int64)  # per row its newest obs_tick; FREE_ROW: no track
        self.gid = np.zeros(n, np.int64)  # per row its track
        self.means = np.zeros((n, PRED_STEPS, PRED_STEPS, 2))
        self.covs = np.zeros((n, PRED_STEPS, PRED_STEPS, 2, 2))
        self.radii = np.zeros((n, PRED_STEPS, PRED_STEPS, c))

    def _grow(self) -> None:
        old = (self.obs, self.newest, self.gid, self.means, self.covs, self.radii)
        n = len(self.obs)
        size = min(max(8, 2 * n), self.max_rows)
        self._alloc(size, self.radii.shape[-1])
        for new, a in zip((self.obs, self.newest, self.gid, self.means, self.covs, self.radii), old):
            new[:n] = a
        self.free = list(range(size - 1, n - 1, -1)) + self.free

    def keys(self) -> list[tuple[int, int]]:
        """(gid, obs_tick) of every forecast kept, sorted."""
        return sorted((g, int(t)) for g, r in self.rows.items() for t in self.obs[r] if t >= 0)

    def add(self, gid: int, obs_tick: int, means: np.ndarray, covs: np.ndarray, radii: np.ndarray) -> None:
        """Keeps one forecast: means (12, 2) m, covs (12, 2, 2) m^2, the radii (12, C) published with it (a
        later one of the same (gid, obs_tick) replaces it)."""
        if obs_tick < 0:
            raise ValueError(f"obs_tick {obs_tick}: expected a tick >= 0")
        row = self.rows.get(gid)
        if row is None:
            if not self.free and len(self.obs) < self.max_rows:
                self._grow()
            if not self.free:  # full: the track whose newest forecast is the oldest goes
                oldest = np.flatnonzero(self.newest == self.newest.min())
                self._drop(int(self.gid[oldest].min()))
            row = self.free.pop()
            self.rows[gid] = row
            self.gid[row] = gid
        slot = obs_tick % PRED_STEPS
        self.obs[row, slot] = obs_tick
        self.newest[row] = self.obs[row].max()  # an older forecast may overwrite the newest's slot
        self.means[row, slot] = means
        self.covs[row, slot] = covs
        self.radii[row, slot] = radii

    def add_many(self, gids: list[int], obs_ticks: list[int], means: np.ndarray, covs: np.ndarray,
                 radii: np.ndarray) -> None:
        """`add` of each forecast in turn, with the same result: means (P, 12, 2), covs (P, 12, 2, 2), radii
        (12, C), the same for all. A tick's forecasts (distinct gids) are kept in a few array operations when
        the rows they need are free or can be grown; otherwise (evictions, a gid twice) one by one."""
        new = [g for g in gids if g not in self.rows]
        plain = len(set(gids)) == len(gids) and min(obs_ticks, default=0) >= 0  # distinct gids, valid ticks
        while plain and len(new) > len(self.free) and len(self.obs) < self.max_rows:
            self._grow()  # as `add` grows, and the rows are taken in the same order
        if not plain or len(new) > len(self.free):
            for i, (g, t) in enumerate(zip(gids, obs_ticks, strict=True)):
                self.add(g, t, means[i], covs[i], radii)
            return
        for g in new:
            row = self.free.pop()
            self.rows[g] = row
            self.gid[row] = g
        rows = np.array([self.rows[g] for g in gids], np.intp)
        ticks = np.array(obs_ticks, np.int64)
        slots = ticks % PRED_STEPS
        self.obs[rows, slots] = ticks
        self.newest[rows] = self.obs[rows].max(axis=1)
        self.means[rows, slots] = means
        self.covs[rows, slots] = covs
        self.radii[rows, slots] = radii

    def _drop(self, gid: int) -> None:
        row = self.rows.pop(gid)
        self.obs[row] = -1
        self.newest[row] = FREE_ROW
        self.free.append(row)

    def check(self, tick: int, truths: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """The checks the truths of `tick` (gid -> position (2,) m, same frame as the forecasts) make: horizon
        indices (M,) and misses (M, C), in (gid, slot) order. Drops forecasts whose last step is at or before
        `tick`, and tracks left without any."""
        gids = sorted(g for g in truths if g in self.rows)
        steps = np.zeros(0, np.intp)
        misses = np.zeros((0, self.radii.shape[-1]), bool)
        if gids:
            rows = np.array([self.rows[g] for g in gids], np.intp)
            obs = self.obs[rows]
            k = tick - obs - 1
            ok = (obs >= 0) & (k >= 0) & (k < PRED_STEPS)
            i, slot = np.nonzero(ok)
            if len(i):
                r, kk = rows[i], k[i, slot]
                truth = np.array([truths[g] for g in gids], np.float64)[i]
                d2 = mahalanobis_sq(self.means[r, slot, kk], self.covs[r, slot, kk], truth)
                steps = kk.astype(np.intp)
                misses = d2[:, None] > self.radii[r, slot, kk] ** 2
        used = self.obs >= 0
        self.obs[used & (self.obs + PRED_STEPS <= tick)] = -1
        held = self.newest != FREE_ROW
        self.newest[held] = self.obs[held].max(axis=1)  # -1 for a row left without any: dropped below
        for emptied in np.flatnonzero(self.newest == -1).tolist():
            self._drop(int(self.gid[emptied]))
        return steps, misses

    def forget(self, alive: set[int]) -> None:
        """Drops the forecasts of tracks not in `alive` (ended: their truth will never come)."""
        for g in [g for g in self.rows if g not in alive]:
            self._drop(g)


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
        self.pending = PendingForecasts(limit, len(self.targets))
        self._radii = self.base.copy()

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
            # counts: bincount adds the same integers as np.add.at would, far faster
            self.checks += np.bincount(steps, minlength=PRED_STEPS)
            self.hits += np.stack([np.bincount(steps[~misses[:, j]], minlength=PRED_STEPS)
                                   for j in range(misses.shape[1])], axis=1)
            if self.adapt:
                self.log_scale = aci_update(self.log_scale, steps, misses, self.alpha, self.gamma, self.bound)
                self._radii = self.base * np.exp(self.log_scale)
            self.updates += len(steps)
        if alive is not None:
            self.pending.forget(alive)
        return len(steps)

    def publish(self, gid: int, obs_tick: int, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
        """Keeps a forecast for checking and returns the radii (12, C) published with it."""
        self.pending.add(gid, obs_tick, means, covs, self._radii)
        return self._radii.copy()

    def publish_many(self, gids: list[int], obs_ticks: list[int], means: np.ndarray, covs: np.ndarray) -> np.ndarray:
        """`publish` of each forecast in turn (means (P, 12, 2), covs (P, 12, 2, 2)): the radii (P, 12, C)."""
        self.pending.add_many(gids, obs_ticks, means, covs, self._radii)
        return np.repeat(self._radii[None], len(gids), axis=0)

    def coverage(self) -> np.ndarray:
        """(12, C) running share of checked truths inside the published regions (NaN where none was checked)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.checks[:, None] > 0, self.hits / np.maximum(self.checks[:, None], 1), np.nan)
