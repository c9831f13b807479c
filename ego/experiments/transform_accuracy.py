"""Q1: how well camera 1's track, brought into camera 2's (the ego's) frame, matches camera 2's own view.

For every pedestrian both cameras track, at every tick both have it: e = T(track_1) - track_2 in the ego
ground plane (x right, y = the level frame's forward z), with T the recovered pose and, separately, the true
pose (which leaves only detection and tracking error). Also each against the ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ego.experiments.sim_recording import SimRun
from ego.experiments.tracks import PedTrack, pedestrian_tracks, to_ego_ground, truth_ground
from shared.geometry import camera_cov_to_ground, camera_to_ground, rotate_covariances_into_reference


def error_stats(err: np.ndarray) -> dict[str, float]:
    """Summary of (N, 2) x/y errors (m): mean and max of |x|, |y| and the distance, share within 1 m."""
    err = np.asarray(err, dtype=float).reshape(-1, 2)
    if len(err) == 0:
        return {"n": 0}
    d = np.linalg.norm(err, axis=1)
    a = np.abs(err)
    return {
        "n": int(len(err)),
        "mean_abs_x_m": float(a[:, 0].mean()), "mean_abs_y_m": float(a[:, 1].mean()),
        "max_abs_x_m": float(a[:, 0].max()), "max_abs_y_m": float(a[:, 1].max()),
        "mean_m": float(d.mean()), "max_m": float(d.max()), "within_1m": float(np.mean(d <= 1.0)),
    }


@dataclass
class PedComparison:
    """One pedestrian in one placement, on the ticks both cameras track it (T,): ground positions (T, 2) m,
    ego frame: camera 1 through the recovered pose, through the true pose, camera 2's own, the truth; the
    step index since the pedestrian appeared; the predicted covariance (T, 2, 2) m^2 of the true-pose
    difference from the two trackers' own covariances."""

    pid: int
    ticks: np.ndarray
    steps: np.ndarray
    other_recovered: np.ndarray | None
    other_true: np.ndarray
    own: np.ndarray
    truth: np.ndarray
    other_in_own_frame: np.ndarray  # camera 1's track in camera 1's own ground frame (for the figure)
    diff_cov: np.ndarray


def compare_placement(
    run: SimRun, ego: str, other: str, recovered: tuple[np.ndarray, np.ndarray] | None, pitch_down_deg: float = 0.0,
    pitch_other_deg: float = 0.0,
) -> list[PedComparison]:
    """Per pedestrian, camera `other`'s track in the ego's frame (recovered and true pose) beside the ego's."""
    R_true, t_true = run.camera(ego).poses[other]
    tracks_o: dict[int, PedTrack] = pedestrian_tracks(run.camera(other))
    tracks_e: dict[int, PedTrack] = pedestrian_tracks(run.camera(ego))
    truth = truth_ground(run.camera(ego), pitch_down_deg)
    out = []
    for pid in sorted(set(tracks_o) & set(tracks_e)):
        o, e = tracks_o[pid], tracks_e[pid]
        ticks = np.array(sorted(set(o.ticks.tolist()) & set(e.ticks.tolist())), dtype=int)
        if len(ticks) == 0:
            continue
        io, ie = o.at(ticks), e.at(ticks)
        steps = np.array([int(round(run.camera(ego).truth[int(k)][pid].since_appear_s / 0.4)) for k in ticks])
        cov_o = camera_cov_to_ground(rotate_covariances_into_reference(R_true, o.cov[io]), pitch_down_deg)
        cov_e = camera_cov_to_ground(e.cov[ie], pitch_down_deg)
        out.append(PedComparison(
            pid, ticks, steps,
            None if recovered is None else to_ego_ground(recovered[0], recovered[1], o.p[io], pitch_down_deg),
            to_ego_ground(R_true, t_true, o.p[io], pitch_down_deg),
            camera_to_ground(e.p[ie], pitch_down_deg),
            np.array([truth[int(k)][pid] for k in ticks]),
            camera_to_ground(o.p[io], pitch_other_deg),
            cov_o + cov_e,
        ))
    return out


def summarize_placement(peds: list[PedComparison]) -> dict[str, object]:
    """Error statistics of a placement over all its pedestrians' steps (see module docstring)."""
    if not peds:
        return {"pedestrians": 0}

    def cat(f: str) -> np.ndarray:
        return np.concatenate([getattr(p, f) for p in peds])

    own, truth, true_pose = cat("own"), cat("truth"), cat("other_true")
    cov = cat("diff_cov")
    diff = true_pose - own
    d2 = np.einsum("ni,nij,nj->n", diff, np.linalg.inv(cov), diff)
    out: dict[str, object] = {
        "pedestrians": len(peds),
        "true_pose_vs_own": error_stats(diff),
        "own_vs_truth": error_stats(own - truth),
        "true_pose_vs_truth": error_stats(true_pose - truth),
        # what the two trackers' covariances predict for the true-pose difference (detection + tracking only)
        "noise_model_rms_m": float(np.sqrt(np.mean(np.trace(cov, axis1=1, axis2=2)))),
        "true_pose_within_2sigma": float(np.mean(d2 <= 4.0)),
    }
    if peds[0].other_recovered is not None:
        rec = cat("other_recovered")
        out["recovered_vs_own"] = error_stats(rec - own)
        out["recovered_vs_truth"] = error_stats(rec - truth)
    return out


def error_by_step(peds: list[PedComparison], field: str = "other_recovered", max_step: int = 30) -> np.ndarray:
    """(max_step,) mean distance (m) between `field` and the ego's own track by step since appearance (NaN
    where no pedestrian has that step)."""
    sums, counts = np.zeros(max_step), np.zeros(max_step)
    for p in peds:
        a = getattr(p, field)
        if a is None:
            continue
        d = np.linalg.norm(a - p.own, axis=1)
        ok = p.steps < max_step
        np.add.at(sums, p.steps[ok], d[ok])
        np.add.at(counts, p.steps[ok], 1)
    with np.errstate(invalid="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
