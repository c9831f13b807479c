"""Q5: the value of cooperation: the ego alone against the ego with the other cameras, over crowds.

Every (tick, pedestrian) of a layout's run is classed by the truth flags: visible to the ego; hidden from
the ego while inside its field of view and range (occluded by a wall); hidden from the ego but visible to
another camera; hidden from the ego while another camera has tracked it on each of the last 8 ticks (the
most a forecaster that needs 8 observed steps can cover). For each mode (the EgoPipeline fed the ego's batches only, or every camera with a recovered
pose), the share of each class that has a forecast at all (the ego alone keeps forecasting a pedestrian it
lost for up to `max_age_s` from its stale samples), and the forecasts' errors against the truth: ADE/FDE over
the 12 steps after the forecast's last observation, the error of its position estimate for *now* (the fused
state if fresh, else the forecast step that falls on this tick), and 1/2-sigma coverage.
"""

from __future__ import annotations

import numpy as np

from ego.experiments.ego_runs import ForecastRecord, match_forecasts
from ego.experiments.sim_recording import SimRun
from ego.experiments.tracks import pedestrian_tracks, truth_future
from ego.forecast.metrics import mahalanobis_sq
from shared.timegrid import OBS_STEPS, PRED_STEPS

CLASSES = ("ego_sees", "occluded_in_ego_view", "hidden_seen_by_other", "hidden_tracked_by_other", "hidden_from_ego")


def classes(run: SimRun, ego: str) -> dict[tuple[int, int], set[str]]:
    """(tick, truth id) -> the classes it belongs to (see module); only pedestrians some camera sees or the
    ego has in view. 'hidden_tracked_by_other': hidden from the ego while another camera has tracked it on
    each of the last 8 ticks, i.e. what a forecaster needing 8 observed steps can forecast at best."""
    out: dict[tuple[int, int], set[str]] = {}
    others = [c for c in run.cameras if c != ego]
    tracked = {o: {pid: set(tr.ticks.tolist()) for pid, tr in pedestrian_tracks(run.camera(o)).items()} for o in others}
    for tick, peds in run.camera(ego).truth.items():
        for pid, p in peds.items():
            other_sees = any(
                (q := run.cameras[o].truth.get(tick, {}).get(pid)) is not None and q.visible for o in others
            )
            if not (p.visible or p.in_view or other_sees):
                continue
            c = set()
            if p.visible:
                c.add("ego_sees")
            else:
                c.add("hidden_from_ego")
                if p.in_view:
                    c.add("occluded_in_ego_view")
                if other_sees:
                    c.add("hidden_seen_by_other")
                if any(all(tick - j in tracked[o].get(pid, ()) for j in range(OBS_STEPS)) for o in others):
                    c.add("hidden_tracked_by_other")
            out[(tick, pid)] = c
    return out


def evaluate_mode(records: list[ForecastRecord], truth: dict[int, dict[int, np.ndarray]],
                  cls: dict[tuple[int, int], set[str]]) -> dict[str, object]:
    """Forecast availability per class and error/coverage per class for one mode."""
    matched = match_forecasts(records, truth)
    out: dict[str, object] = {}
    for name in CLASSES:
        keys = [k for k, c in cls.items() if name in c]
        have = [k for k in keys if k in matched]
        rows = []
        now_err = []
        ages = []
        for key in have:
            rec = matched[key]
            tick, pid = key
            age = rec.age_ticks
            ages.append(age * 0.4)
            now = np.asarray(rec.forecast.state[:2]) if age == 0 else (
                np.asarray(rec.forecast.means[age - 1]) if age <= PRED_STEPS else None)
            if now is not None:
                now_err.append(float(np.linalg.norm(now - truth[tick][pid])))
            fut = truth_future(truth, pid, rec.forecast.obs_tick, PRED_STEPS)
            if fut is not None:
                rows.append((rec, fut))
        entry: dict[str, object] = {
            "samples": len(keys), "with_forecast": len(have),
            "share_with_forecast": float(len(have) / len(keys)) if keys else None,
            "mean_age_s": float(np.mean(ages)) if ages else None,
            "now_error_m": float(np.mean(now_err)) if now_err else None,
        }
        if rows:
            M = np.array([r.forecast.means for r, _ in rows])
            C = np.array([r.forecast.covs for r, _ in rows])
            T = np.array([t for _, t in rows])
            err = np.linalg.norm(M - T, axis=-1)
            d2 = mahalanobis_sq(M, C, T)
            entry.update(scored=len(rows), ade_m=float(err.mean()), fde_m=float(err[:, -1].mean()),
                         ade_median_m=float(np.median(err.mean(axis=1))),
                         cov1=float(np.mean(d2 <= 1.0)), cov2=float(np.mean(d2 <= 4.0)))
        out[name] = entry
    return out


def paired(alone: list[ForecastRecord], coop: list[ForecastRecord], truth: dict[int, dict[int, np.ndarray]],
           cls: dict[tuple[int, int], set[str]]) -> dict[str, object]:
    """ADE of both modes on the (tick, pedestrian) both forecast, split by whether the ego sees it."""
    ma, mc = match_forecasts(alone, truth), match_forecasts(coop, truth)
    out: dict[str, object] = {}
    for name in ("ego_sees", "hidden_from_ego"):
        a_err, c_err = [], []
        for key in sorted(set(ma) & set(mc)):
            if name not in cls.get(key, set()):
                continue
            fa = truth_future(truth, key[1], ma[key].forecast.obs_tick, PRED_STEPS)
            fc = truth_future(truth, key[1], mc[key].forecast.obs_tick, PRED_STEPS)
            if fa is None or fc is None:
                continue
            a_err.append(float(np.linalg.norm(ma[key].forecast.means - fa, axis=-1).mean()))
            c_err.append(float(np.linalg.norm(mc[key].forecast.means - fc, axis=-1).mean()))
        out[name] = {"n": len(a_err), "ade_alone_m": float(np.mean(a_err)) if a_err else None,
                     "ade_coop_m": float(np.mean(c_err)) if c_err else None,
                     "ade_alone_median_m": float(np.median(a_err)) if a_err else None,
                     "ade_coop_median_m": float(np.median(c_err)) if c_err else None}
    return out
