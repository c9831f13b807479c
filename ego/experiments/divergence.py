"""Q2: per future step, how far the forecast from camera 1's transformed track (q) is from the forecast
from the ego's own view (p): KL(p || q), the Shannon entropy H(p) and KL / H, plus ADE/FDE of both.

Both forecasts come out of the real EgoPipeline: one fed only the ego camera's batches, one fed only camera
1's batches with the recovered pose in its registry. Pairs are (tick, pedestrian) where both pipelines
forecast the pedestrian from a sample of this very tick (age 0) and the truth of the 12 future ticks exists.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ego.experiments.ego_runs import ForecastRecord, match_forecasts
from ego.forecast.base import Forecaster
from ego.forecast.metrics import ade_fde, coverage
from shared.geometry import gaussian_entropy, gaussian_kl
from shared.timegrid import OBS_STEPS, PRED_STEPS, STEP_S


@dataclass
class ForecastPairs:
    """N paired forecasts, ego ground frame: means (N, 12, 2) m, covs (N, 12, 2, 2) m^2 of p (own view) and
    q (transformed), truth (N, 12, 2), inputs hist_p / hist_q (N, 8, 4), the truth's own last 8 states
    hist_truth (N, 8, 4) (backward-difference velocities), tick and pedestrian id (N,)."""

    mu_p: np.ndarray
    cov_p: np.ndarray
    mu_q: np.ndarray
    cov_q: np.ndarray
    truth: np.ndarray
    hist_p: np.ndarray
    hist_q: np.ndarray
    hist_truth: np.ndarray
    tick: np.ndarray
    pid: np.ndarray

    def __len__(self) -> int:
        return int(len(self.tick))

    @staticmethod
    def concat(parts: list[ForecastPairs]) -> ForecastPairs:
        parts = [p for p in parts if len(p)]
        if not parts:
            return empty_pairs()
        return ForecastPairs(*(np.concatenate([getattr(p, f) for p in parts]) for f in ForecastPairs.__dataclass_fields__))


def empty_pairs() -> ForecastPairs:
    z = np.zeros
    return ForecastPairs(z((0, PRED_STEPS, 2)), z((0, PRED_STEPS, 2, 2)), z((0, PRED_STEPS, 2)), z((0, PRED_STEPS, 2, 2)),
                         z((0, PRED_STEPS, 2)), z((0, 8, 4)), z((0, 8, 4)), z((0, 8, 4)), z(0, int), z(0, int))


def pair_forecasts(own: list[ForecastRecord], transformed: list[ForecastRecord],
                   truth: dict[int, dict[int, np.ndarray]]) -> ForecastPairs:
    """Pairs of age-0 forecasts of one pedestrian at one tick from the two pipelines, with 12 future truths."""
    mp, mq = match_forecasts(own, truth), match_forecasts(transformed, truth)
    rows = []
    for key in sorted(set(mp) & set(mq)):
        p, q = mp[key], mq[key]
        if p.age_ticks or q.age_ticks:
            continue
        tick, pid = key
        fut = [truth.get(tick + k, {}).get(pid) for k in range(1, PRED_STEPS + 1)]
        past = [truth.get(tick - k, {}).get(pid) for k in range(OBS_STEPS, -1, -1)]  # 9 positions: 8 velocities
        if any(f is None for f in fut) or any(x is None for x in past):
            continue
        xy = np.array(past)
        hist_truth = np.concatenate([xy[1:], np.diff(xy, axis=0) / STEP_S], axis=1)
        rows.append((p, q, np.array(fut), tick, pid, hist_truth))
    if not rows:
        return empty_pairs()
    return ForecastPairs(
        np.array([r[0].forecast.means for r in rows]), np.array([r[0].forecast.covs for r in rows]),
        np.array([r[1].forecast.means for r in rows]), np.array([r[1].forecast.covs for r in rows]),
        np.array([r[2] for r in rows]), np.array([r[0].history for r in rows]), np.array([r[1].history for r in rows]),
        np.array([r[5] for r in rows]), np.array([r[3] for r in rows], dtype=int), np.array([r[4] for r in rows], dtype=int),
    )


def kl_entropy(mu_p: np.ndarray, cov_p: np.ndarray, mu_q: np.ndarray, cov_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """KL(p || q) (N, 12) and H(p) (N, 12) in nats, per pair and future step."""
    return gaussian_kl(mu_p, cov_p, mu_q, cov_q), gaussian_entropy(cov_p)


def summarize(pairs: ForecastPairs, forecaster: Forecaster, seed: int) -> dict[str, object]:
    """Per-step KL, H and KL/H (mean and median over pairs), ADE/FDE of p and q against the truth, and two
    controls: KL of identical inputs (the same histories forecast twice with one seed: must be 0) and the
    Monte Carlo floor (the same histories with another dropout seed: 0 for a deterministic forecaster).
    Beside them, the same forecaster fed the truth's own histories at the same instants: what noise-free
    tracking would give (ADE/FDE and coverage), which separates the forecaster from its inputs."""
    if len(pairs) == 0:
        return {"pairs": 0}
    kl, H = kl_entropy(pairs.mu_p, pairs.cov_p, pairs.mu_q, pairs.cov_q)
    m1, c1 = forecaster.forecast(pairs.hist_p.astype(np.float32), seed=seed)
    m2, c2 = forecaster.forecast(pairs.hist_p.astype(np.float32), seed=seed)
    m3, c3 = forecaster.forecast(pairs.hist_p.astype(np.float32), seed=seed + 1)
    kl_same = gaussian_kl(m1, c1, m2, c2)
    kl_floor = gaussian_kl(m1, c1, m3, c3)
    ade_p, fde_p = ade_fde(pairs.mu_p, pairs.truth)
    ade_q, fde_q = ade_fde(pairs.mu_q, pairs.truth)
    mt, ct = forecaster.forecast(pairs.hist_truth.astype(np.float32), seed=seed)
    ade_t, fde_t = ade_fde(mt, pairs.truth)
    cov_p, cov_q, cov_t = (coverage(m, c, pairs.truth) for m, c in ((pairs.mu_p, pairs.cov_p), (pairs.mu_q, pairs.cov_q), (mt, ct)))
    ratio = kl / H
    return {
        "pairs": len(pairs),
        "pedestrians": int(len(set(pairs.pid.tolist()))),
        "kl_mean": kl.mean(axis=0).tolist(), "kl_median": np.median(kl, axis=0).tolist(),
        "entropy_mean": H.mean(axis=0).tolist(),
        "kl_over_h_mean": ratio.mean(axis=0).tolist(), "kl_over_h_median": np.median(ratio, axis=0).tolist(),
        # mean KL over the mean entropy: well defined even where a single H is near 0 or negative
        "kl_mean_over_h_mean": (kl.mean(axis=0) / H.mean(axis=0)).tolist(),
        "entropy_negative_share": float(np.mean(H < 0)),
        "ade_p_m": ade_p, "fde_p_m": fde_p, "ade_q_m": ade_q, "fde_q_m": fde_q,
        "coverage_p": list(cov_p), "coverage_q": list(cov_q),
        "ade_truth_input_m": ade_t, "fde_truth_input_m": fde_t, "coverage_truth_input": list(cov_t),
        "mean_gap_m": float(np.linalg.norm(pairs.mu_p - pairs.mu_q, axis=-1).mean()),
        "kl_identical_inputs_max": float(np.abs(kl_same).max()),
        "kl_mc_floor_mean": float(kl_floor.mean()),
    }
