"""Q4: the paper's occlusion scenarios through the real EgoPipeline, cooperative and ego alone.

Intermittent: the ego sees each pedestrian, loses it from T = 1 s to 3 s after it appeared, sees it again;
camera 1 sees it throughout. Partial: the ego does not see it before T = 1 s. (Both are occlusion windows
of `coop simulate`.) The forecast instant of the paper-style table and figures is T = 3.2 s, the first tick
with 8 samples after the tracker's start-up; every other tick with a forecast and a 12-step truth is
summarised too, and the first time each mode forecasts a pedestrian at all.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ego.experiments.ego_runs import ForecastRecord, match_forecasts
from ego.experiments.sim_recording import SimRun
from ego.experiments.tracks import pedestrian_tracks, truth_future
from ego.forecast.metrics import mahalanobis_sq
from shared.geometry import camera_to_ground
from shared.timegrid import PRED_STEPS

INSTANT_STEPS = 8  # T = 3.2 s after the pedestrian appears


@dataclass
class Example:
    """A forecast at the paper's instant for one pedestrian, for the figure: truth (T, 2) over its whole life,
    the ego's own visible samples up to the instant (K, 2), the forecast record (None: no forecast)."""

    pid: int
    truth: np.ndarray
    own_seen: np.ndarray
    coop: ForecastRecord | None
    alone: ForecastRecord | None


def appear_ticks(run: SimRun, ego: str) -> dict[int, int]:
    """Truth id -> the grid tick at which it appeared (since_appear_s = 0)."""
    out: dict[int, int] = {}
    for tick in sorted(run.camera(ego).truth):
        for pid, p in run.camera(ego).truth[tick].items():
            if pid not in out:
                out[pid] = tick - int(round(p.since_appear_s / 0.4))
    return out


def scores(records: list[tuple[ForecastRecord, np.ndarray]]) -> dict[str, float]:
    """ADE/FDE (m) and the share of steps (and of final steps) whose truth is inside the 1/2-sigma ellipses."""
    if not records:
        return {"n": 0}
    M = np.array([r.forecast.means for r, _ in records])
    C = np.array([r.forecast.covs for r, _ in records])
    T = np.array([t for _, t in records])
    err = np.linalg.norm(M - T, axis=-1)
    d2 = mahalanobis_sq(M, C, T)
    return {"n": len(records), "ade_m": float(err.mean()), "fde_m": float(err[:, -1].mean()),
            "ade_median_m": float(np.median(err.mean(axis=1))),
            "in_1sigma": float(np.mean(d2 <= 1.0)), "in_2sigma": float(np.mean(d2 <= 4.0)),
            "final_in_1sigma": float(np.mean(d2[:, -1] <= 1.0)), "final_in_2sigma": float(np.mean(d2[:, -1] <= 4.0))}


def evaluate(run: SimRun, ego: str, coop: list[ForecastRecord], alone: list[ForecastRecord],
             truth: dict[int, dict[int, np.ndarray]], pitch_down_deg: float = 0.0) -> tuple[dict[str, Any], list[Example]]:
    """Table rows for both modes at the instant and over all ticks, first-forecast times, and examples."""
    appear = appear_ticks(run, ego)
    mc, ma = match_forecasts(coop, truth), match_forecasts(alone, truth)
    own = pedestrian_tracks(run.camera(ego))
    result: dict[str, Any] = {}
    examples = []
    for mode, matched in (("cooperative", mc), ("ego_alone", ma)):
        at_instant, every = [], []
        first: list[float] = []
        for pid, t0 in sorted(appear.items()):
            mine = sorted(k for k in matched if k[1] == pid)
            if mine:
                first.append((mine[0][0] - t0) * 0.4)
            for key in mine:
                rec = matched[key]
                fut = truth_future(truth, pid, rec.forecast.obs_tick, PRED_STEPS)
                if fut is None:
                    continue
                every.append((rec, fut))
                if key[0] == t0 + INSTANT_STEPS:
                    at_instant.append((rec, fut))
        n_peds = len(appear)
        result[mode] = {
            "at_instant": scores(at_instant), "all_ticks": scores(every),
            "pedestrians": n_peds, "forecast_at_instant": len(at_instant),
            "first_forecast_T_s_mean": float(np.mean(first)) if first else None,
            "never_forecast": n_peds - len(first),
        }
    for pid, t0 in sorted(appear.items()):
        ticks = sorted(k for k in truth if pid in truth[k])
        tr = np.array([truth[k][pid] for k in ticks])
        inst = t0 + INSTANT_STEPS
        o = own.get(pid)
        seen = np.zeros((0, 2))
        if o is not None:
            keep = (o.ticks <= inst) & o.visible
            if keep.any():
                seen = camera_to_ground(o.p[keep], pitch_down_deg)
        examples.append(Example(pid, tr, seen, mc.get((inst, pid)), ma.get((inst, pid))))
    return result, examples
