"""Every method on every pair of a data set, scored against the ground truth, and the calibration of the
reported uncertainty on those pairs and on simulated ones (`coop pose-eval`'s numbers)."""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ego.pose.base import (
    AnyFeatures,
    PoseConfig,
    PoseResult,
    SampsonModel,
    match_descriptors,
    prepare_matches,
)
from ego.pose.calibration import NormalizedError, calibration_table, normalized_error
from ego.pose.datasets import DEFAULT_N_FEATURES, PairSpec, pair_features
from ego.pose.estimate import estimate_pose
from ego.pose.ground_truth import Trajectory, read_trajectory, relative_pose, timing_sigma
from ego.pose.metrics import rotation_error_deg, translation_direction_error_deg
from ego.pose.simulated import SimulatedPair, simulated_pairs


@dataclass
class EvalRow:
    """One method on one pair: its result, the truth's rotation angle (deg) and baseline (m), and the errors of
    the estimate: rotation (deg), direction of t (deg), metric t (m; NaN when refused or the scale is unknown)."""

    pair: str
    method: str
    result: PoseResult
    gt_rot_deg: float
    gt_baseline_m: float
    rot_err_deg: float
    dir_err_deg: float
    t_err_m: float
    time_ms: float  # extraction of both images + estimation
    kind: str = "orb"  # the features (`ego.pose.feature_kinds`)
    extract_ms: float = math.nan  # extraction of both images
    gt_matches: tuple[int, int] = (0, 0)  # (matches, of them false against the truth): `false_matches`


# A match whose Sampson distance from the true epipolar geometry exceeds this (pixels) is false: far beyond the
# keypoint noise of any pyramid level the estimators trust, and far beyond the ground truth's own error.
FALSE_MATCH_PX = 10.0


def false_matches(
    a: AnyFeatures, b: AnyFeatures, T_ba: np.ndarray, config: PoseConfig, paper: bool = False
) -> tuple[int, int]:
    """(matches, false ones) of the matcher the estimators use (`config`'s, or the paper's: brute force, all
    matches), a match being false when its Sampson distance (pixels, the two images' mean focal length) from
    the true epipolar geometry T_ba (4, 4) exceeds FALSE_MATCH_PX. A lower bound: a false match that lies
    along its epipolar line passes."""
    mt = match_descriptors(
        a.descriptors, b.descriptors, config.ratio, "bf" if paper else config.matcher,
        one_to_one=not paper and config.one_to_one, seed=config.seed,
    )  # fmt: skip
    if len(mt) == 0:
        return 0, 0
    t = T_ba[:3, 3]
    nt = float(np.linalg.norm(t))
    if nt < 1e-9:
        return len(mt), 0
    m = prepare_matches(a, b, mt, config)
    d = SampsonModel(m.ua, m.ub, np.ones(len(mt))).residual(T_ba[:3, :3], t / nt)[:, 0]
    return len(mt), int(np.sum(np.abs(d) * 0.5 * (m.fa + m.fb) > FALSE_MATCH_PX))


def evaluate_pairs(
    pairs: list[PairSpec], methods: list[str], config: PoseConfig, n_features: int = DEFAULT_N_FEATURES,
    kind: str = "orb",
) -> list[EvalRow]:  # fmt: skip
    """Run every method on every pair (features of `kind` extracted once per pair) and score against the
    truth; each row also counts the false matches of its method's matcher (`false_matches`)."""
    rows = []
    for spec in pairs:
        fa, fb, ta, tb = pair_features(spec, n_features, kind=kind)
        R_gt, t_gt = spec.T_ba[:3, :3], spec.T_ba[:3, 3]
        counts = {p: false_matches(fa, fb, spec.T_ba, config, p) for p in (False, True)}
        gt_rot = rotation_error_deg(np.eye(3), R_gt)
        for method in methods:
            r = estimate_pose(fa, fb, method, config)
            rot = dire = terr = math.nan
            if r.R is not None and r.t is not None:
                rot = rotation_error_deg(r.R, R_gt)
                dire = translation_direction_error_deg(r.t, t_gt)
                terr = float(np.linalg.norm(r.t - t_gt)) if r.scale_known else math.nan
            rows.append(
                EvalRow(
                    spec.name,
                    method,
                    r,
                    gt_rot,
                    float(np.linalg.norm(t_gt)),
                    rot,
                    dire,
                    terr,
                    ta + tb + r.time_ms,
                    kind,
                    ta + tb,
                    counts[method == "paper"],
                )
            )
    return rows


def pose_auc(errors: list[float], thresholds: tuple[float, ...] = (5.0, 10.0)) -> list[float]:
    """Area under the cumulative error curve up to each threshold, over the threshold (SuperGlue's
    definition): errors (deg) of every pair, inf (or NaN) for a refusal, which so counts as a failure."""
    e = np.sort(np.where(np.isfinite(errors), errors, np.inf))
    n = len(e)
    if n == 0:
        return [math.nan for _ in thresholds]
    recall = np.r_[0.0, (np.arange(n) + 1) / n]
    e = np.r_[0.0, e]
    out = []
    for t in thresholds:
        last = int(np.searchsorted(e, t))
        r = np.r_[recall[:last], recall[last - 1]]
        x = np.r_[e[:last], t]
        out.append(float(np.trapezoid(r, x=x) / t))
    return out


def pose_error_deg(r: EvalRow) -> float:
    """The pose error of AUC@k: max(rotation error, direction error of t), deg; inf when refused."""
    if not r.result.ok or not math.isfinite(r.rot_err_deg):
        return math.inf
    return max(r.rot_err_deg, r.dir_err_deg if math.isfinite(r.dir_err_deg) else math.inf)


def is_wrong(r: EvalRow, max_rotation_error: float = 5.0, max_direction_error: float = 30.0) -> bool:
    """An accepted pose beyond `max_rotation_error` (deg), or, without metric scale, beyond
    `max_direction_error` (deg) in the direction of t (a metric pose is judged by its t error, shown)."""
    if not r.result.ok:
        return False
    if r.rot_err_deg > max_rotation_error:
        return True
    return not r.result.scale_known and r.dir_err_deg > max_direction_error


def summarize(
    rows: list[EvalRow], max_rotation_error: float = 5.0, max_direction_error: float = 30.0
) -> dict[str, dict[str, Any]]:
    """Per method: pairs, accepted, refused, median/max rotation error, median/max metric translation error
    of the accepted poses, accepted poses that are wrong (`is_wrong`), AUC@5 and @10 deg (`pose_auc` of
    `pose_error_deg`, refusals as failures), median time (in all, of extracting the two images, of the
    estimate), and the matches of its matcher over all pairs with how many are false (`false_matches`)."""
    out: dict[str, dict[str, Any]] = {}
    for method in dict.fromkeys(r.method for r in rows):
        mine = [r for r in rows if r.method == method]
        ok = [r for r in mine if r.result.ok]
        rot = [r.rot_err_deg for r in ok]
        terr = [r.t_err_m for r in ok if math.isfinite(r.t_err_m)]
        dire = [r.dir_err_deg for r in ok if math.isfinite(r.dir_err_deg)]
        auc5, auc10 = pose_auc([pose_error_deg(r) for r in mine])
        out[method] = {
            "pairs": len(mine),
            "accepted": len(ok),
            "refused": len(mine) - len(ok),
            "median_rot_err_deg": statistics.median(rot) if rot else None,
            "max_rot_err_deg": max(rot) if rot else None,
            "median_dir_err_deg": statistics.median(dire) if dire else None,
            "median_t_err_m": statistics.median(terr) if terr else None,
            "max_t_err_m": max(terr) if terr else None,
            "wrong_accepted": sum(1 for r in ok if is_wrong(r, max_rotation_error, max_direction_error)),
            "auc5": auc5,
            "auc10": auc10,
            "median_time_ms": statistics.median(r.time_ms for r in mine),
            "median_extract_ms": statistics.median(r.extract_ms for r in mine),
            "median_estimate_ms": statistics.median(r.time_ms - r.extract_ms for r in mine),
            "matches": sum(r.gt_matches[0] for r in mine),
            "false_matches": sum(r.gt_matches[1] for r in mine),
        }
    return out


def calibration_errors(rows: list[EvalRow], pairs: list[PairSpec]) -> list[NormalizedError]:
    """`normalized_error` of every row whose result has a covariance (accepted or not), each pair and method
    used once ("auto" and the method it chose give the same estimate)."""
    truth = {p.name: p.T_ba for p in pairs}
    out = []
    seen: set[tuple[str, str]] = set()
    for r in rows:
        if (r.pair, r.result.method) in seen:
            continue
        seen.add((r.pair, r.result.method))
        T = truth[r.pair]
        e = normalized_error(r.pair, r.result, T[:3, :3], T[:3, 3])
        if e is not None:
            out.append(e)
    return out


def calibration_by_dataset(
    errors: list[NormalizedError], pairs: list[PairSpec]
) -> dict[str, dict[str, dict[str, Any]]]:
    """`calibration_table` per data set (the folder of each pair) and per method: {dataset: {method: table}}."""
    where = {p.name: p.dataset for p in pairs}
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for ds in dict.fromkeys(where[e.name] for e in errors):
        mine = [e for e in errors if where[e.name] == ds]
        out[ds] = {m: calibration_table([e for e in mine if e.method == m]) for m in dict.fromkeys(e.method for e in mine)}
    return out


def _trajectories(pairs: list[PairSpec]) -> dict[str, tuple[PairSpec, Trajectory]]:
    """The pairs with a timed ground-truth trajectory, by name, each with its trajectory (read once per file)."""
    read: dict[Path, Trajectory] = {}
    out = {}
    for p in pairs:
        if p.trajectory is None or p.stamps is None:
            continue
        if p.trajectory not in read:
            read[p.trajectory] = read_trajectory(p.trajectory)
        out[p.name] = (p, read[p.trajectory])
    return out


def ground_truth_timing(
    errors: list[NormalizedError], pairs: list[PairSpec], sigma_s: float
) -> list[dict[str, Any]]:
    """For each estimate in `errors` on a pair with a timed trajectory: its rotation error and sigma (deg),
    metric t error (m) and sigma, beside the uncertainty of the ground truth itself when each frame's stamp
    is off by an independent error of sigma_s (s) (`ego.pose.ground_truth.timing_sigma`), and the camera's
    speeds at the two frames. A diagnostic: it is not part of the reported sigma."""
    timed = _trajectories(pairs)
    out = []
    for e in errors:
        if e.name not in timed:
            continue
        spec, traj = timed[e.name]
        assert spec.stamps is not None
        ts = timing_sigma(traj, spec.stamps[0], spec.stamps[1], sigma_s)
        out.append({
            "pair": e.name, "dataset": spec.dataset, "method": e.method,
            "rot_err_deg": e.rot_err_deg, "rot_sigma_deg": e.rot_err_deg / e.rot_z if e.rot_z > 0 else math.nan,
            "t_err_m": e.t_err_m, "t_sigma_m": e.t_err_m / e.t_z if e.t_z > 0 else math.nan,
            "gt_rot_sigma_deg": ts.rot_deg, "gt_t_sigma_m": ts.trans_m,
            "angular_speed_deg_s": list(ts.angular_speed_deg_s), "linear_speed_m_s": list(ts.linear_speed_m_s),
        })  # fmt: skip
    return out


def time_shift_scan(
    rows: list[EvalRow], pairs: list[PairSpec], shifts_s: list[float]
) -> list[dict[str, Any]]:
    """The errors of the estimates with a covariance (as `calibration_errors`) on pairs with a timed
    trajectory, against the ground truth read at each frame's stamp + shift (s), for each shift: count,
    median rotation error (deg), median rotation error / sigma, median metric t error (m). A diagnostic of
    a clock offset between the camera and the ground truth; nothing uses its minimum."""
    timed = _trajectories(pairs)
    if not timed:
        return []
    mine = [r for r in rows if r.pair in timed]
    out = []
    for shift in shifts_s:
        moved = [
            PairSpec(p.name, p.rgb_a, p.rgb_b, p.depth_a, p.depth_b, p.camera_a, p.camera_b,
                     relative_pose(traj, p.stamps[0], p.stamps[1], shift), p.dataset)  # fmt: skip
            for p, traj in timed.values()
            if p.stamps is not None
        ]
        errs = calibration_errors(mine, moved)
        rot = [e.rot_err_deg for e in errs]
        z = [e.rot_z for e in errs]
        terr = [e.t_err_m for e in errs if math.isfinite(e.t_err_m)]
        out.append({
            "shift_s": shift, "n": len(errs),
            "median_rot_err_deg": statistics.median(rot) if rot else math.nan,
            "median_rot_z": statistics.median(z) if z else math.nan,
            "median_t_err_m": statistics.median(terr) if terr else math.nan,
        })  # fmt: skip
    return out


@dataclass
class SimulatedRun:
    """Each method's result on one simulated pair; `group` names the set of pairs it belongs to."""

    pair: SimulatedPair
    results: dict[str, PoseResult]
    group: str


# The simulated pairs of `coop pose-eval --simulated N`: each kind with `simulated_pair`'s default baselines
# (0.1-1 m), and the depth-less kind again at short ones, where the direction of t is hardest.
SHORT_BASELINE_M = (0.02, 0.1)


def simulated_runs(
    count: int, config: PoseConfig, seed: int = 0, methods: tuple[str, ...] = ("auto",), short: bool = True
) -> list[SimulatedRun]:
    """`methods` on `count` simulated pairs of each kind (RGB-D, depth on one side, no depth; seeds seed,
    seed + 1, ...; group = the kind), then (with `short`) on `count` depth-less pairs with baselines of
    SHORT_BASELINE_M (other seeds; group 'no_depth short')."""
    pairs = [(p, p.kind) for p in simulated_pairs(count, seed, config)]
    if short:
        more = simulated_pairs(count, seed + 1_000_000, config, ("no_depth",), baseline=SHORT_BASELINE_M)
        pairs += [(p, "no_depth short") for p in more]
    return [SimulatedRun(p, {m: estimate_pose(p.a, p.b, m, config) for m in methods}, g) for p, g in pairs]


def simulated_calibration(
    runs: list[SimulatedRun], config: PoseConfig
) -> tuple[dict[str, list[NormalizedError]], dict[str, int]]:
    """The default method ("auto") on the runs of `simulated_runs` whose group is their kind (RGB-D, depth
    on one side, no depth; `ego.pose.simulated`): normalized errors per method used, and how many were
    accepted / refused / accepted but wrong (rotation > 5 deg, or direction > 30 deg without metric scale)."""
    by: dict[str, list[NormalizedError]] = {}
    counts = {"pairs": 0, "accepted": 0, "wrong": 0}
    for run in runs:
        if run.group != run.pair.kind:
            continue
        p, r = run.pair, run.results["auto"]
        counts["pairs"] += 1
        e = normalized_error(p.name, r, p.R, p.t)
        if r.ok:
            counts["accepted"] += 1
            counts["wrong"] += int(_simulated_wrong(r, p, config))
        if e is not None:
            by.setdefault(r.method, []).append(e)
    return by, counts


def _simulated_errors(R: np.ndarray | None, t: np.ndarray | None, p: SimulatedPair) -> tuple[float, float]:
    """Rotation and direction-of-t errors (deg) of an estimate against the pair's truth; inf without one."""
    rot = rotation_error_deg(R, p.R) if R is not None else math.inf
    dire = translation_direction_error_deg(t, p.t) if t is not None else math.inf
    return rot, dire


def _simulated_wrong(r: PoseResult, p: SimulatedPair, config: PoseConfig) -> bool:
    rot, dire = _simulated_errors(r.R, r.t, p)
    return rot > config.max_rotation_error_deg or (not r.scale_known and dire > config.max_direction_error_deg)


def simulated_accuracy(runs: list[SimulatedRun], config: PoseConfig) -> dict[str, dict[str, dict[str, Any]]]:
    """Per group of `simulated_runs` and method: pairs, accepted, accepted but wrong, median rotation and
    direction errors of the accepted (deg), AUC@5 and @10 of max(rotation, direction) error with refusals
    as failures (`pose_auc`, as on the real pairs), and the same AUC@5 over every estimate the method
    computed, refused or not (`candidate_R`, `candidate_t`): how good the estimates are before the rule
    that accepts them."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for group in dict.fromkeys(r.group for r in runs):
        mine = [r for r in runs if r.group == group]
        out[group] = {}
        for method in mine[0].results:
            res = [(r.pair, r.results[method]) for r in mine]
            ok = [(p, r) for p, r in res if r.ok]
            errs = [_simulated_errors(r.R, r.t, p) for p, r in ok]
            pose = [max(_simulated_errors(r.R, r.t, p)) if r.ok else math.inf for p, r in res]
            cand = [max(_simulated_errors(r.candidate_R, r.candidate_t, p)) for p, r in res]
            auc5, auc10 = pose_auc(pose)
            out[group][method] = {
                "pairs": len(res),
                "accepted": len(ok),
                "wrong_accepted": sum(_simulated_wrong(r, p, config) for p, r in ok),
                "median_rot_err_deg": statistics.median(e[0] for e in errs) if errs else None,
                "median_dir_err_deg": statistics.median(e[1] for e in errs) if errs else None,
                "auc5": auc5,
                "auc10": auc10,
                "candidate_auc5": pose_auc(cand, (5.0,))[0],
            }
    return out


def row_dict(r: EvalRow) -> dict[str, Any]:
    """One row as JSON-ready numbers (NaN becomes None), as `coop pose-eval --json` prints it."""

    def num(x: float) -> float | None:
        return None if not math.isfinite(x) else round(x, 6)

    return {
        "pair": r.pair,
        "method": r.method,
        "used_method": r.result.method,
        "status": r.result.status,
        "reason": r.result.reason,
        "matches": r.result.matches,
        "inliers": r.result.inliers,
        "gt_rot_deg": num(r.gt_rot_deg),
        "gt_baseline_m": num(r.gt_baseline_m),
        "rot_err_deg": num(r.rot_err_deg),
        "dir_err_deg": num(r.dir_err_deg),
        "t_err_m": num(r.t_err_m),
        "rotation_sigma_deg": num(r.result.rotation_sigma_deg),
        "translation_sigma_m": num(r.result.translation_sigma_m),
        "translation_dir_sigma_deg": num(r.result.translation_dir_sigma_deg),
        "pose_err_deg": num(pose_error_deg(r)),
        "time_ms": round(r.time_ms, 3),
        "features": r.kind,
        "extract_ms": num(r.extract_ms),
        "gt_matches": r.gt_matches[0],
        "gt_false_matches": r.gt_matches[1],
    }
