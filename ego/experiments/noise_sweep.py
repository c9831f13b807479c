"""Q3: robustness to pose noise, and what propagating the pose uncertainty buys.

For each relative noise level s, `draws` noisy poses per placement around the recovered one (noise model in
`pose_noise`); camera 1's tracks are transformed with each and scored against the truth (ADE of the
transformed trajectory). Then the forecasts made from the noisy-pose tracks: their 1-sigma/2-sigma coverage
of the truth with the forecaster's covariance alone ("without") and with the pose uncertainty the registry
would report propagated to first order ("with"), and the same for the transformed states themselves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ego.experiments.pose_noise import (
    draw_poses,
    forecast_pose_covariance,
    ground_jacobian,
    ground_of,
    noise_sigmas,
    pose_from_params,
    propagated,
)
from ego.forecast.base import Forecaster
from ego.forecast.metrics import ade_fde, coverage, mahalanobis_sq
from shared.geometry import (
    camera_cov_to_ground,
    camera_to_ground,
    level_from_camera,
    rotate_covariances_into_reference,
)
from shared.timegrid import OBS_STEPS, STEP_S


@dataclass
class NoiseCase:
    """One placement: the nominal pose theta (6,) (rpy deg, t m) and the registry's own 1-sigma of it; camera
    1's tracks as (C-frame points (T, 3), covariances (T, 3, 3), truth (T, 2) ego ground); and forecast
    instants as (C-frame positions (8, 3), C-frame velocity of the first (3,), truth future (12, 2))."""

    name: str
    theta: np.ndarray
    rot_sigma_deg: float
    trans_sigma_m: float
    tracks: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    instants: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    pitch_down_deg: float = 0.0

    def registry_cov(self, sigmas: np.ndarray) -> np.ndarray:
        """(6, 6) covariance of theta the registry reports: the injected noise plus its own estimate's."""
        own = np.array([self.rot_sigma_deg] * 3 + [self.trans_sigma_m] * 3)
        own = np.where(np.isfinite(own), own, 0.0)
        return np.diag(np.asarray(sigmas) ** 2 + own**2)


def history_states(theta: np.ndarray, X_c: np.ndarray, v0_c: np.ndarray, pitch_down_deg: float = 0.0) -> np.ndarray:
    """(8, 4) {x, y, u, v} ego ground from camera-1 positions (8, 3) through theta; velocities are backward
    differences of the transformed positions (the first: the track's own velocity, rotated), as fusion does."""
    pos = ground_of(theta, X_c, pitch_down_deg)
    R, _ = pose_from_params(theta)
    v = np.empty_like(pos)
    v[0] = camera_to_ground((np.asarray(v0_c, dtype=float) @ R)[None], pitch_down_deg)[0]
    v[1:] = np.diff(pos, axis=0) / STEP_S
    return np.concatenate([pos, v], axis=1)


def track_height(theta: np.ndarray, X_c: np.ndarray, pitch_down_deg: float = 0.0) -> float:
    """Mean level-frame y (m, down) of camera-1 points in the ego frame: where forecasts are lifted back."""
    R, t = pose_from_params(theta)
    level = ((np.asarray(X_c, dtype=float) - t) @ R) @ level_from_camera(pitch_down_deg).T
    return float(level[:, 1].mean())


def trajectory_ade(case: NoiseCase, thetas: np.ndarray) -> np.ndarray:
    """(D,) ADE (m) of camera 1's transformed tracks against the truth, one per pose theta (D, 6), averaged
    over every sample of every pedestrian."""
    out = []
    for theta in thetas:
        errs = [np.linalg.norm(ground_of(theta, X, case.pitch_down_deg) - truth, axis=1) for X, _, truth in case.tracks]
        out.append(float(np.concatenate(errs).mean()) if errs else np.nan)
    return np.array(out)


def ade_sweep(cases: list[NoiseCase], levels: list[float], kind: str, draws: int, seed: int) -> dict[str, object]:
    """ADE of the transformed trajectories per noise level: mean and std over `draws` draws (each draw: one
    noisy pose per placement, ADE averaged over all placements' samples), and per placement."""
    rng = np.random.default_rng([seed, 1 if kind == "rotation" else 2])
    mean: list[float] = []
    std: list[float] = []
    per_case: dict[str, list[list[float]]] = {c.name: [] for c in cases}
    for s in levels:
        per_draw = np.zeros(draws)
        weights = 0
        for c in cases:
            thetas = draw_poses(c.theta, noise_sigmas(c.theta, s, kind), draws, rng)
            ade = trajectory_ade(c, thetas)
            n = sum(len(t[2]) for t in c.tracks)
            per_draw += ade * n
            weights += n
            per_case[c.name].append([float(ade.mean()), float(ade.std())])
        per_draw /= max(weights, 1)
        mean.append(float(per_draw.mean()))
        std.append(float(per_draw.std()))
    return {"levels": list(levels), "kind": kind, "draws": draws, "ade_mean_m": mean, "ade_std_m": std,
            "per_placement": per_case}


def example_draws(case: NoiseCase, track_index: int, levels: list[float], kind: str, draws: int, seed: int
                  ) -> dict[float, np.ndarray]:
    """level -> (draws, T, 2) one pedestrian's transformed trajectory under each noisy pose (for figures)."""
    rng = np.random.default_rng([seed, 3])
    X = case.tracks[track_index][0]
    out = {}
    for s in levels:
        thetas = draw_poses(case.theta, noise_sigmas(case.theta, s, kind), draws, rng)
        out[s] = np.array([ground_of(th, X, case.pitch_down_deg) for th in thetas])
    return out


def coverage_sweep(cases: list[NoiseCase], levels: list[float], kind: str, draws: int, forecaster: Forecaster,
                   seed: int) -> dict[str, object]:
    """Per noise level: forecast ADE and 1/2-sigma coverage without and with pose-uncertainty propagation,
    and the 2-sigma coverage of the transformed states (same two ways). Each draw forecasts every instant of
    every placement through one noisy pose per placement, in one forecaster call."""
    rng = np.random.default_rng([seed, 4 if kind == "rotation" else 5])
    res: dict[str, list[float]] = {k: [] for k in (
        "ade_m", "fde_m", "cov1_without", "cov2_without", "cov1_with", "cov2_with",
        "state_cov2_without", "state_cov2_with", "added_std_final_m")}
    for s in levels:
        means_all, covs_all, covs_prop_all, truth_all = [], [], [], []
        d2_without, d2_with = [], []
        added = []
        for d in range(draws):
            hist, truths, heights, owners = [], [], [], []
            thetas = {c.name: draw_poses(c.theta, noise_sigmas(c.theta, s, kind), 1, rng)[0] for c in cases}
            for ci, c in enumerate(cases):
                th = thetas[c.name]
                for X, v0, fut in c.instants:
                    hist.append(history_states(th, X, v0, c.pitch_down_deg))
                    truths.append(fut)
                    heights.append(track_height(th, X, c.pitch_down_deg))
                    owners.append(ci)
                # transformed states against the truth, without and with the pose covariance
                S = c.registry_cov(noise_sigmas(c.theta, s, kind))
                R, _ = pose_from_params(th)
                for X, cov_c, truth in c.tracks:
                    g = ground_of(th, X, c.pitch_down_deg)
                    cov = camera_cov_to_ground(rotate_covariances_into_reference(R, cov_c), c.pitch_down_deg)
                    cov_p = propagated(cov, ground_jacobian(th, X, c.pitch_down_deg), S)
                    d2_without.append(mahalanobis_sq(g[None], cov[None], truth[None])[0])
                    d2_with.append(mahalanobis_sq(g[None], cov_p[None], truth[None])[0])
            if not hist:
                continue
            m, cv = forecaster.forecast(np.array(hist, dtype=np.float32), seed=seed + 1000 * d)
            add = np.empty_like(cv)
            for ci, c in enumerate(cases):
                idx = [i for i, o in enumerate(owners) if o == ci]
                if idx:
                    S = c.registry_cov(noise_sigmas(c.theta, s, kind))
                    add[idx] = forecast_pose_covariance(thetas[c.name], m[idx], np.array(heights)[idx], S, c.pitch_down_deg)
            means_all.append(m)
            covs_all.append(cv)
            covs_prop_all.append(cv + add)
            truth_all.append(np.array(truths))
            added.append(np.sqrt(np.trace(add[:, -1], axis1=1, axis2=2)))
        if not means_all:
            continue
        M, C, CP, T = (np.concatenate(x) for x in (means_all, covs_all, covs_prop_all, truth_all))
        ade, fde = ade_fde(M, T)
        c1, c2 = coverage(M, C, T)
        p1, p2 = coverage(M, CP, T)
        dw, dp = np.concatenate(d2_without), np.concatenate(d2_with)
        for k, v in (("ade_m", ade), ("fde_m", fde), ("cov1_without", c1), ("cov2_without", c2), ("cov1_with", p1),
                     ("cov2_with", p2), ("state_cov2_without", float(np.mean(dw <= 4.0))),
                     ("state_cov2_with", float(np.mean(dp <= 4.0))),
                     ("added_std_final_m", float(np.concatenate(added).mean()))):
            res[k].append(float(v))
    n_inst = sum(len(c.instants) for c in cases)
    return {"levels": list(levels), "kind": kind, "draws": draws, "instants": n_inst, **res}


def instants_from_track(X_c: np.ndarray, V_c: np.ndarray, ticks: np.ndarray, at_ticks: list[int]) -> list[int]:
    """Indices i into a track such that its 8 samples ending at tick at_ticks[j] are consecutive: the end index."""
    index = {int(k): i for i, k in enumerate(ticks)}
    out = []
    for k in at_ticks:
        if all(int(k) - j in index for j in range(OBS_STEPS)):
            out.append(index[int(k)])
    return out
