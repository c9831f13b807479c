"""The pose from co-observed pedestrians over time: `PoseMonitor`, a state machine over
`ego.pose.track_estimator.TrackPoseEstimator` for one camera pair.

searching -> ok (a pose accepted) -> changed (the accepted pose no longer fits) -> the old evidence is forgotten
and the pose re-estimated -> ok again. Three tests while ok, each at a third of `false_alarm_rate`, so that a
steady pose is declared changed with probability at most `false_alarm_rate` per tick:

* short: the associated pairs' joint chi-square under the accepted pose over `monitor_ticks` (a bump of every
  pair); the pose's own error is one draw shared by all of them (`joint_statistic`);
* accumulating: the same over `accumulate_ticks` (a small shift of every pair, within one tick's noise, adds up);
* fresh: when fewer than `min_associations` associated pairs are in view at a tick (a camera that turned drops
  all its tracks, its tracker starts new ones under new ids, and the first two tests have nothing left to test;
  people leaving the view do the same), a full estimate on the co-observations since then alone (independent
  of the accepted pose's evidence), once a period; if the estimator accepts it and it is further from the
  accepted pose than chance allows (chi-square of their difference under their summed covariances, 6 or 3
  degrees of freedom), the pose changed. While ok, the periodic refinement from the accepted pose associates
  new ids that fit it, so a steady crowd with id changes keeps its test populated.

Covariance convention as in the estimator: (6, 6) of (rotation vector rad, translation m), R <- exp([w]x) R.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ego.pose.chi2 import chi2_isf_cached, chi2_quantile_cached
from ego.pose.track_estimator import (
    TrackPose,
    TrackPoseConfig,
    TrackPoseEstimator,
    TrackSnapshot,
    log_so3,
    rotate_cov,
    skew,
    whiten,
)

TESTS = 3  # short, accumulating, fresh: each at false_alarm_rate / TESTS


def pair_chi2(pose: tuple[np.ndarray, np.ndarray], a: TrackSnapshot, b: TrackSnapshot,
              pairs: tuple[tuple[int, int], ...], planar: bool, pose_cov: np.ndarray | None = None
              ) -> dict[tuple[int, int], float]:
    """(id_a, id_b) -> r^T S^-1 r of each associated pair present in both snapshots under pose (R, t),
    r = q - R p - t, S = R Ca R^T + Cb (+ the pose's own covariance mapped through the fit when given);
    d = 2 (planar, X and Y) or 3 degrees of freedom each."""
    present, m, _ = pair_terms(pose, a, b, pairs, planar, pose_cov)
    return {pr: float(v) for pr, v in zip(present, m)}


def pair_terms(pose: tuple[np.ndarray, np.ndarray], a: TrackSnapshot, b: TrackSnapshot,
               pairs: tuple[tuple[int, int], ...], planar: bool, pose_cov: np.ndarray | None = None
               ) -> tuple[list[tuple[int, int]], np.ndarray, PairTerms]:
    """(the pairs present, their `pair_chi2` values (n,), their terms of the joint test over a window
    (`PairTerms`, `joint_statistic`))."""
    R, t = pose
    d = 2 if planar else 3
    none = PairTerms(np.zeros(0), None, None)
    if not pairs or not len(a.ids) or not len(b.ids):
        return [], np.zeros(0), none
    pr = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    na, ok_a = _rows(a.ids, pr[:, 0])
    nb, ok_b = _rows(b.ids, pr[:, 1])
    ok = np.nonzero(ok_a & ok_b)[0]
    if not len(ok):
        return [], np.zeros(0), none
    present = [pairs[i] for i in ok.tolist()]
    na, nb = na[ok], nb[ok]
    p, q = a.positions[na], b.positions[nb]
    Rp = p @ R.T
    S0 = rotate_cov(R, a.covariances[na]) + b.covariances[nb]
    r = q - Rp - t
    terms = PairTerms(np.sum(whiten(S0[:, :d, :d], r[:, :d]) ** 2, 1), None, None)  # r^T S^-1 r = |L^-1 r|^2
    if pose_cov is None:
        return present, terms.noise, terms
    # J P J^T for J = [skew(Rp), -I]: the rotation block through the cross products, in closed form
    W, X, D = pose_cov[:3, :3], pose_cov[:3, 3:], pose_cov[3:, 3:]
    K = skew(Rp)
    KX = K @ X
    S = S0 + K @ W @ np.swapaxes(K, 1, 2) - KX - np.swapaxes(KX, 1, 2) + D
    J = np.concatenate([K, np.broadcast_to(-np.eye(3), K.shape)], 2)[:, :d]  # (n, d, 6)
    SiJr = np.linalg.solve(S0[:, :d, :d], np.concatenate([J, r[:, :d, None]], 2))  # S^-1 [J r]
    terms = PairTerms(terms.noise, np.einsum("nik,ni->nk", J, SiJr[:, :, 6]),
                      np.einsum("nik,nil->nkl", J, SiJr[:, :, :6]))
    return present, np.sum(whiten(S[:, :d, :d], r[:, :d]) ** 2, 1), terms


def _rows(ids: np.ndarray, wanted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row of each `wanted` id in `ids` (unique), whether it is there)."""
    order = np.argsort(ids, kind="stable")
    pos = np.clip(np.searchsorted(ids, wanted, sorter=order), 0, len(ids) - 1)
    rows = order[pos]
    return rows, ids[rows] == wanted


class PairTerms(NamedTuple):
    """Per pair of one tick, for the joint test over a window (`joint_statistic`): noise, r^T S^-1 r with S
    the two tracks' covariances only (n,); jr, J^T S^-1 r (n, 6) and jj, J^T S^-1 J (n, 6, 6) for J the
    residual's derivative by the pose (rotation vector, translation), None when no pose covariance is given."""

    noise: np.ndarray
    jr: np.ndarray | None
    jj: np.ndarray | None


@dataclass
class _TickStats:
    """One tick of a change test's window: which pairs (indices into the monitor's pair numbering), their
    r^T S^-1 r with the pose's covariance in S (`values`, each pair on its own), and their terms of the joint
    test (`terms`)."""

    tick: int
    pairs: np.ndarray
    values: np.ndarray
    terms: PairTerms

    def keep(self, mask: np.ndarray) -> None:
        """Keep only the pairs where `mask` is True."""
        t = self.terms
        self.pairs, self.values = self.pairs[mask], self.values[mask]
        self.terms = PairTerms(t.noise[mask], None if t.jr is None else t.jr[mask], None if t.jj is None else t.jj[mask])


def joint_statistic(noise: float, jr: np.ndarray, jj: np.ndarray, pose_cov: np.ndarray) -> float:
    """r^T (S + J P J^T)^-1 r over all the terms of a window at once, S block-diagonal (the tracks' noise of
    each pair and tick, independent) and P the pose's covariance, one error shared by every term:
    noise - b^T (P^-1 + A)^-1 b (Woodbury) with noise = sum r_i^T S_i^-1 r_i, b = sum J_i^T S_i^-1 r_i (6,),
    A = sum J_i^T S_i^-1 J_i (6, 6), written P (I + A P)^-1 so that P need not be invertible (a planar pose's).
    Chi-square with as many degrees of freedom as the terms' dimensions if the covariances are right. Summing
    each term's own r_i^T (S_i + J_i P J_i^T)^-1 r_i instead counts the shared pose error once per term: its
    tail is far heavier than that chi-square's when the pose's uncertainty is a fair share of the residuals'
    (right after a pose is accepted), and a steady camera is declared moved. Not below 0."""
    if not (np.all(np.isfinite(pose_cov)) and np.all(np.isfinite(jj)) and np.all(np.isfinite(jr))):
        return noise
    try:
        shared = float(jr @ (pose_cov @ np.linalg.solve(np.eye(6) + jj @ pose_cov, jr)))
    except np.linalg.LinAlgError:
        return noise
    return max(noise - shared, 0.0) if math.isfinite(shared) else noise


def pose_distance(new: TrackPose, old: TrackPose, planar: bool) -> tuple[float, int]:
    """(m, dof): m = dv^T (C_new + C_old)^-1 dv for dv = (log(R_new R_old^T), t_new - t_old), chi-square with
    dof = 3 (planar: w_z, t_x, t_y) or 6 if both are estimates of the same pose; m = inf if it cannot be
    computed."""
    assert new.R is not None and old.R is not None and new.t is not None and old.t is not None
    assert new.covariance is not None and old.covariance is not None
    dv = np.concatenate([log_so3(new.R @ old.R.T), new.t - old.t])
    idx = [2, 3, 4] if planar else list(range(6))
    C = (new.covariance + old.covariance)[np.ix_(idx, idx)]
    try:
        m = float(dv[idx] @ np.linalg.solve(C, dv[idx]))
    except np.linalg.LinAlgError:
        return math.inf, len(idx)
    return (m if math.isfinite(m) else math.inf), len(idx)


@dataclass(frozen=True, eq=False)
class MonitorStatus:
    """The monitor after one step.

    state: "searching" (no pose yet) | "ok" (`pose` fits the recent co-observations) | "changed" (the accepted
    pose no longer fits: camera bumped? withhold B's data until "ok" again). pose: the accepted from-tracks pose
    (None while searching and after "changed"). accepted_now: a new pose was accepted at this step (from
    searching or changed). reference_agrees: does the `reference` pose given to step() fit the recent
    co-observations? None: no reference or too little evidence. detail: one sentence. refined_now: the accepted
    pose was replaced by a sharper estimate consistent with it. statistic, threshold: the short change test's
    (correlation-corrected) chi-square over the window and its alarm level (NaN when not tested).
    changed_now: the change was noticed at this step.
    """

    state: str
    pose: TrackPose | None
    accepted_now: bool
    reference_agrees: bool | None
    detail: str
    refined_now: bool = False
    statistic: float = math.nan
    threshold: float = math.nan
    changed_now: bool = False


class PoseMonitor:
    """One camera pair over time: accumulate, accept, watch, notice a change, re-estimate (a state machine over
    TrackPoseEstimator; the tests in the module's docstring). Deterministic for the same inputs; bounded work per
    step (the full estimates only every `estimate_every_ticks`).

    The windowed tests: X = r^T S^-1 r of all the associated pairs' residuals under the accepted pose over the
    window at once, S the tracks' covariances plus the pose's error, one error shared by every pair and tick
    (`joint_statistic`), divided by the fit's chi-square scale and multiplied by (1 - rho) / (1 + rho)
    for the residuals' lag-1 correlation, against the chi-square quantile of 1 - false_alarm_rate / 3 at as many
    (equally corrected) degrees of freedom. A bumped camera moves every pair, a track that coasts off its person
    or switches pedestrian moves one or two: so at most half of the pairs, those that fit worst, are left
    out, each kept tick's value is capped at the gate quantile, and a left-out pair that fails on its own is
    dropped from the associations (both only lower the false-alarm rate) while the kept pairs fit at least as
    well as on average. While ok, every `estimate_every_ticks` the pose is refined from itself
    (`estimate(prior=...)`) and replaced if the refinement is within the gate of it (only while both windowed
    statistics are at most their degrees of freedom: a refinement must not follow a drifting camera). After a
    change the estimator forgets everything before the change tick (the start of the trailing run of ticks
    that fail on their own, or of the thinned run for the fresh test, else the current tick) and searches
    again from the next step. `reference` (an ORB pose, say) is tested the same way on the associations' last
    `monitor_ticks` ticks (they are kept after a change)."""

    def __init__(self, config: TrackPoseConfig | None = None, planar: bool = False) -> None:
        self.config = config or TrackPoseConfig()
        self.planar = bool(planar)
        self.estimator = TrackPoseEstimator(self.config, self.planar)
        self.state = "searching"
        self.pose: TrackPose | None = None
        self.last_estimate: TrackPose | None = None
        self._pairs: tuple[tuple[int, int], ...] = ()
        self._window: deque[_TickStats] = deque()
        self._numbers: dict[tuple[int, int], int] = {}  # pair -> its index in the window's entries
        self._last_estimate_tick: int | None = None
        self._thin_since: int | None = None  # first tick of the current run with too few associated pairs in view
        self.estimates = 0  # full estimates run so far

    @property
    def alpha(self) -> float:
        """The false-alarm probability per tick of each of the TESTS change tests."""
        return self.config.false_alarm_rate / TESTS

    def _due(self, tick: int) -> bool:
        return self._last_estimate_tick is None or tick - self._last_estimate_tick >= self.config.estimate_every_ticks \
            or tick < self._last_estimate_tick

    def _estimate(self, tick: int, prior: tuple[np.ndarray, np.ndarray] | None = None,
                  since: int | None = None) -> TrackPose:
        self._last_estimate_tick = tick
        self.estimates += 1
        self.last_estimate = self.estimator.estimate(prior, since)
        return self.last_estimate

    def _entry(self, tick: int, present: list[tuple[int, int]], values: np.ndarray, terms: PairTerms) -> _TickStats:
        if len(self._numbers) > 4 * len(self._pairs) + 64:  # ids come and go: number only the pairs in the window
            live = np.unique(np.concatenate([e.pairs for e in self._window])) if self._window else np.zeros(0, np.int64)
            remap = np.full(len(self._numbers), -1, dtype=np.int64)
            remap[live] = np.arange(len(live))
            for e in self._window:
                e.pairs = remap[e.pairs]
            self._numbers = {pr: int(remap[k]) for pr, k in self._numbers.items() if remap[k] >= 0}
        idx = np.array([self._numbers.setdefault(pr, len(self._numbers)) for pr in present], dtype=np.int64)
        return _TickStats(tick, idx, values, terms)

    def _test(self, window: list[_TickStats], scale: float, rho: float, pose_cov: np.ndarray | None = None
              ) -> tuple[float, float, float, list[int]]:
        """(statistic, threshold, degrees of freedom, the left-out pairs (numbers) that fail on their own) of a
        change test over `window`: the pairs with the largest mean statistic (each on its own, `values`), at
        most half of them, are left out; the kept ones are tested jointly (`joint_statistic`, with the pose's
        shared error when `pose_cov` is given), each kept term's noise part capped at the gate_probability
        quantile of its d degrees of freedom (both only lower the statistic)."""
        d = 2 if self.planar else 3
        if not window:
            return math.nan, math.nan, math.nan, []
        idx = np.concatenate([e.pairs for e in window])
        vals = np.concatenate([e.values for e in window])
        if not len(idx):
            return math.nan, math.nan, math.nan, []
        n = int(idx.max()) + 1
        count = np.bincount(idx, minlength=n)
        total = np.bincount(idx, vals, minlength=n)
        seen = np.nonzero(count)[0]
        mean = total[seen] / count[seen]
        order = seen[np.lexsort((seen, -mean))]  # worst first, ties by number (deterministic)
        s = max(scale, 1.0)
        dof_shrink = (1 - rho) / (1 + rho)
        shrink = dof_shrink / s
        out_n = len(order) // 2  # two pairs, one failing: a switched track as likely as a move (the fresh test decides)
        # (a quantile exceeds its degrees of freedom: only pairs above theirs can fail)
        worst = order[:out_n]
        worst = worst[total[worst] * shrink > np.maximum(d * count[worst] * dof_shrink, 1.0)]
        failing = [int(pr) for pr in worst
                   if total[pr] * shrink > chi2_isf_cached(self.alpha, max(d * int(count[pr]) * dof_shrink, 1.0))]
        kept = order[out_n:]
        if len(kept) < 2:
            return math.nan, math.nan, math.nan, failing
        cap = chi2_quantile_cached(self.config.gate_probability, d) * s
        in_kept = np.zeros(n, dtype=bool)
        in_kept[kept] = True
        mask = in_kept[idx]
        noise = float(np.minimum(np.concatenate([e.terms.noise for e in window]), cap)[mask].sum())
        terms = [e.terms for e in window if len(e.pairs)]
        if pose_cov is not None and all(t.jr is not None and t.jj is not None for t in terms):
            jr = np.concatenate([t.jr for t in terms])[mask].sum(0)  # type: ignore[misc]
            jj = np.concatenate([t.jj for t in terms])[mask].sum(0)  # type: ignore[misc]
            noise = joint_statistic(noise, jr, jj, pose_cov / s)  # the tracks' S scaled by s: P / s against it
        x = noise * shrink
        dof = max(d * float(count[kept].sum()) * dof_shrink, 1.0)
        return x, chi2_isf_cached(self.alpha, dof), dof, failing

    def _reference(self, reference: tuple[np.ndarray, np.ndarray] | None) -> bool | None:
        if reference is None or not self._pairs:
            return None
        try:
            R, t = np.asarray(reference[0], dtype=float), np.asarray(reference[1], dtype=float).reshape(3)
            if R.shape != (3, 3) or not (np.isfinite(R).all() and np.isfinite(t).all()):
                return None
        except (TypeError, ValueError, IndexError):
            return None
        est = self.estimator
        window = []
        for k in est.ticks()[-self.config.monitor_ticks:]:
            snap = est.snapshot(k)
            if snap is not None:
                window.append(self._entry(k, *pair_terms((R, t), snap[0], snap[1], self._pairs, self.planar)))
        scale = self.pose.scale if self.pose else (self.last_estimate.scale if self.last_estimate else 1.0)
        rho = self.pose.correlation if self.pose else (self.last_estimate.correlation if self.last_estimate else 0.0)
        x, thr, _, _ = self._test(window, scale, rho)
        if not math.isfinite(x):
            return None
        return bool(x <= thr)

    def _change(self, at: int, detail: str) -> str:
        """Into "changed": forget the evidence before tick `at`, search afresh from the next step."""
        self.state, self.pose = "changed", None
        self.estimator.forget_before(at)
        self._window.clear()
        self._numbers.clear()
        self._thin_since = None
        self._last_estimate_tick = None
        return f"{detail}; evidence before tick {at} forgotten"

    def step(self, tick: int, a: TrackSnapshot, b: TrackSnapshot,
             reference: tuple[np.ndarray, np.ndarray] | None = None) -> MonitorStatus:
        """Add the tick's co-observations and advance the state machine (class docstring)."""
        est = self.estimator
        est.add(tick, a, b)
        try:
            tick = int(tick)
        except (TypeError, ValueError, OverflowError):
            return MonitorStatus(self.state, self.pose, False, None, f"tick {tick!r} is not an integer: ignored")
        snap = est.snapshot(tick)
        accepted = refined = changed = False
        stat = thr = math.nan
        quiet = True
        detail = ""
        cfg = self.config
        if self.state == "ok" and self.pose is not None and snap is not None:
            assert self.pose.R is not None and self.pose.t is not None
            present, values, terms = pair_terms((self.pose.R, self.pose.t), snap[0], snap[1], self._pairs,
                                                 self.planar, self.pose.covariance)
            self._window.append(self._entry(tick, present, values, terms))
            while self._window and self._window[0].tick <= tick - cfg.accumulate_ticks:
                self._window.popleft()
            if len(present) >= cfg.min_associations:
                self._thin_since = None
            elif self._thin_since is None:
                self._thin_since = tick
            short = [e for e in self._window if e.tick > tick - cfg.monitor_ticks]
            P = self.pose.covariance
            stat, thr, dof, failing = self._test(short, self.pose.scale, self.pose.correlation, P)
            lstat, lthr, ldof, _ = self._test(list(self._window), self.pose.scale, self.pose.correlation, P)
            quiet = (not math.isfinite(stat) or stat <= dof) and (not math.isfinite(lstat) or lstat <= ldof)
            if math.isfinite(stat) and stat > thr:
                detail = self._change(self._change_tick(cfg.monitor_ticks), f"the accepted pose no longer fits: "
                                      f"chi-square {stat:.1f} over the last {cfg.monitor_ticks} ticks against {thr:.1f}")
                changed = True
            elif math.isfinite(lstat) and lstat > lthr:
                detail = self._change(self._change_tick(cfg.accumulate_ticks), f"the accepted pose no longer fits: "
                                      f"chi-square {lstat:.1f} over the last {cfg.accumulate_ticks} ticks against {lthr:.1f}")
                changed = True
            elif failing and quiet:  # a track that switched pedestrian (or coasts off its person), not a moved camera
                gone = {pr for pr, k in self._numbers.items() if k in set(failing)}
                self._pairs = tuple(p for p in self._pairs if p not in gone)
                for e in self._window:
                    e.keep(~np.isin(e.pairs, failing))
                detail = f"associations {sorted(gone)} no longer fit on their own: dropped"
        if self.state in ("searching", "changed"):
            if self._due(tick) and not changed:
                p = self._estimate(tick)
                if p.ok:
                    self.state, self.pose, self._pairs, accepted = "ok", p, p.pairs, True
                    self._window.clear()
                    self._numbers.clear()
                    self._thin_since = None
                    detail = f"accepted: {p.detail}"
                elif not detail:
                    detail = f"{p.status} ({p.reason}): {p.detail}"
            elif not detail:
                detail = "searching" if self.state == "searching" else "changed: re-estimating"
        elif self.state == "ok" and self._due(tick) and self.pose is not None:
            if self._thin_since is not None:
                detail = self._fresh_test(tick) or detail
                changed = self.state == "changed"
            if not changed and quiet and self.pose is not None:
                assert self.pose.R is not None and self.pose.t is not None
                p = self._estimate(tick, (self.pose.R, self.pose.t))  # refinement from the accepted pose
                if p.ok and self._consistent(p, self.pose):
                    self.pose, self._pairs, refined = p, p.pairs, True
                    detail = detail or f"refined: {p.detail}"
        if not detail:
            detail = "the accepted pose fits the recent co-observations" if self.state == "ok" else self.state
        return MonitorStatus(self.state, self.pose, accepted, self._reference(reference), detail, refined, stat, thr,
                             changed)

    def _fresh_test(self, tick: int) -> str:
        """The fresh test (module docstring) while too few associated pairs are in view: "" or the change's
        detail (the state is then "changed")."""
        assert self.pose is not None and self._thin_since is not None
        since = self._thin_since
        fresh = self._estimate(tick, since=since)
        if not fresh.ok:
            return ""
        m, dof = pose_distance(fresh, self.pose, self.planar)
        level = chi2_isf_cached(self.alpha, dof)
        if m <= level:
            return ""
        return self._change(since, f"the accepted pose no longer fits: a new estimate from the co-observations since "
                            f"tick {since} ({fresh.associations} pedestrians) differs from it by chi-square {m:.1f} "
                            f"against {level:.1f}")

    def _change_tick(self, window_ticks: int) -> int:
        """The first tick after the change: the start of the trailing run of ticks whose own statistic fails
        the gate (gate_probability), within the last `window_ticks`, else the current tick (evidence before it is
        forgotten)."""
        d = 2 if self.planar else 3
        entries = list(self._window)[-window_ticks:]
        change = entries[-1].tick if entries else 0
        for e in reversed(entries):
            if len(e.values) and float(e.values.sum()) > chi2_quantile_cached(self.config.gate_probability, d * len(e.values)):
                change = e.tick
            else:
                break
        return int(change)

    def _consistent(self, new: TrackPose, old: TrackPose) -> bool:
        """Whether `new` is within the chi-square gate (gate_probability, 6 or 3 dof) of `old` under their summed
        covariances: a refinement, not a different pose."""
        m, dof = pose_distance(new, old, self.planar)
        return m <= chi2_quantile_cached(self.config.gate_probability, dof)
