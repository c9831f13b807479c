"""The pose covariance is calibrated: its parts checked against Monte Carlo, and the errors of every method
on simulated pairs of known keypoint and depth noise (many seeds) against the sigmas it reports."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ego.pose.base import PoseConfig
from ego.pose.calibration import calibration_table
from ego.pose.covariance import (
    chi2_quantile,
    error_bound,
    point_noise,
    pose_covariance,
    rigid_noise,
    truncation_factor,
)
from ego.pose.evaluation import (
    SHORT_BASELINE_M,
    pose_auc,
    simulated_accuracy,
    simulated_calibration,
    simulated_runs,
)


@pytest.mark.parametrize("dof", [1, 2, 3])
def test_truncation_factor_matches_monte_carlo(dof: int) -> None:
    z = np.random.default_rng(0).normal(size=(400_000, dof))
    r2 = np.sum(z * z, 1)
    for g in (1.5, 2.5, 3.5):
        inside = r2 < g * g
        assert float(truncation_factor(g, dof)) == pytest.approx(float(np.mean(r2[inside])) / dof, rel=0.01)


def test_covariance_of_a_gated_fit_matches_monte_carlo() -> None:
    # Location model: estimate mu from 200 unit-variance samples by least squares on the points within a
    # 1.5-sigma gate of the estimate, iterated. The naive s^2 (J^T J)^-1 of the gated points is 1.8 times
    # too small in sigma; the corrected covariance must match the spread of the estimates.
    rng = np.random.default_rng(1)
    n, gate = 200, 1.5
    est, predicted, naive = [], [], []
    for _ in range(300):
        x = rng.normal(0.0, 2.0, n)  # noise twice the model's: s must be estimated, not floored
        mu = float(np.median(x))
        for _ in range(12):
            inl = np.abs(x - mu) < gate * 2.0
            mu = float(np.mean(x[inl]))
        inl = np.abs(x - mu) < gate * 2.0
        r = (x[inl] - mu)[:, None]
        fit = pose_covariance(np.ones((int(inl.sum()), 1, 1)), r, np.full(int(inl.sum()), gate * 2.0))
        assert fit is not None
        est.append(mu)
        predicted.append(fit[0][0, 0])
        naive.append(float(np.mean(r**2)) / len(r))
    assert float(np.mean(predicted)) == pytest.approx(float(np.var(est)), rel=0.15)
    assert float(np.var(est)) > 2.5 * float(np.mean(naive))


def test_rigid_noise_matches_monte_carlo() -> None:
    rng = np.random.default_rng(2)
    R = np.array([[0.98, 0.0, 0.2], [0.0, 1.0, 0.0], [-0.2, 0.0, 0.98]])
    R, _ = np.linalg.qr(R)
    ua, ub, za, zb = np.array([[0.1, -0.05]]), np.array([[-0.2, 0.1]]), np.array([3.0]), np.array([2.5])
    na, nb, sa, sb = np.array([0.002]), np.array([0.003]), np.array([0.02]), np.array([0.015])
    cov = rigid_noise(point_noise(ua, za, na, sa), point_noise(ub, zb, nb, sb), R)[0]
    k = 200_000

    def points(u: np.ndarray, z: np.ndarray, nk: np.ndarray, sz: np.ndarray) -> np.ndarray:
        uu = u + rng.normal(0, nk[0], (k, 2))
        zz = z[0] + rng.normal(0, sz[0], k)
        return np.column_stack((uu * zz[:, None], zz))

    r = points(ua, za, na, sa) @ R.T - points(ub, zb, nb, sb)
    assert np.allclose(np.cov(r.T), cov, rtol=0.03, atol=1e-3 * float(np.max(cov)))


def test_error_bound_is_the_confidence_quantile() -> None:
    # 1-D: the bound is the two-sided quantile; k-D isotropic: sqrt of the chi2_k quantile
    assert error_bound(np.array([[4.0]]), 0.95) == pytest.approx(2.0 * 1.959964, rel=1e-4)
    assert error_bound(np.eye(3), 0.999) == pytest.approx(math.sqrt(chi2_quantile(0.999, 3)))
    assert error_bound(np.diag([1.0, 0.01]), 0.9) == pytest.approx(math.sqrt(chi2_quantile(0.9, 2)))


def test_pose_auc_standard_definition() -> None:
    # errors 1 and 3 deg, two refusals: the cumulative curve (0,0) (1,.25) (3,.5) then flat at .5 to 5
    assert pose_auc([1.0, 3.0, math.inf, math.nan], (5.0,)) == pytest.approx([(0.125 + 0.75 + 1.0) / 5])
    assert pose_auc([0.0] * 3, (5.0, 10.0)) == pytest.approx([1.0, 1.0])
    assert pose_auc([math.inf] * 2, (5.0,)) == [0.0]


def test_sigmas_on_simulated_pairs_cover_the_errors_as_the_model_says() -> None:
    # 40 pairs of each kind (RGB-D -> rigid3d, depth in A -> pnp, none -> essential) with exactly the modelled
    # noise; every reported sigma, pooled over the methods: 68 +- 10 % of the errors within 1 sigma, at least
    # 93 % within 2 (the RMS sigma of a 2- or 3-D error covers 61-68 % and 95-99 %), the NEES near 1, and no
    # accepted pose wrong.
    cfg = PoseConfig()
    by, counts = simulated_calibration(simulated_runs(40, cfg, seed=500, short=False), cfg)
    assert set(by) == {"rigid3d", "pnp", "essential"}
    assert counts["pairs"] == 120 and counts["accepted"] >= 100 and counts["wrong"] == 0
    pooled = calibration_table([e for errs in by.values() for e in errs])
    for key in ("rot", "dir", "t"):
        within = pooled[key]["within"]
        assert 0.58 <= within[0] <= 0.78, (key, within)
        assert within[1] >= 0.93, (key, within)
    assert 0.7 <= pooled["nees"]["mean"] <= 1.4, pooled["nees"]
    for method, errs in by.items():  # and no method far off on its own
        table = calibration_table(errs)
        assert table["rot"]["within"][1] >= 0.85, (method, table["rot"])


def test_simulated_accuracy_scores_each_group_and_method_from_its_runs() -> None:
    """The table beside the calibration (`coop pose-eval --simulated N`): per group and method, counts, the
    median errors of the accepted and both AUCs, recomputed here from the runs and the metrics."""
    from ego.pose.metrics import rotation_error_deg, translation_direction_error_deg

    cfg = PoseConfig()
    runs = simulated_runs(3, cfg, seed=70, methods=("auto", "paper"))
    assert [r.group for r in runs] == ["rgbd", "one_depth", "no_depth"] * 3 + ["no_depth short"] * 3
    for r in runs[-3:]:  # the short ones: their baseline within SHORT_BASELINE_M
        centre = -r.pair.R.T @ r.pair.t
        assert SHORT_BASELINE_M[0] <= float(np.linalg.norm(centre)) <= SHORT_BASELINE_M[1]
    table = simulated_accuracy(runs, cfg)
    assert list(table) == ["rgbd", "one_depth", "no_depth", "no_depth short"]

    def err(R: np.ndarray | None, t: np.ndarray | None, p: object) -> float:
        if R is None or t is None:
            return math.inf
        return max(rotation_error_deg(R, p.R), translation_direction_error_deg(t, p.t))  # type: ignore[attr-defined]

    for group, per in table.items():
        assert list(per) == ["auto", "paper"]
        for method, a in per.items():
            mine = [(r.pair, r.results[method]) for r in runs if r.group == group]
            ok = [(p, res) for p, res in mine if res.ok]
            assert (a["pairs"], a["accepted"]) == (3, len(ok))
            rot = [rotation_error_deg(res.R, p.R) for p, res in ok]
            assert a["median_rot_err_deg"] == (pytest.approx(float(np.median(rot))) if rot else None)
            assert [a["auc5"], a["auc10"]] == pytest.approx(pose_auc([err(res.R, res.t, p) for p, res in mine]))
            cand = [err(res.candidate_R, res.candidate_t, p) for p, res in mine]
            assert a["candidate_auc5"] == pytest.approx(pose_auc(cand, (5.0,))[0])
            assert a["candidate_auc5"] >= a["auc5"] - 1e-12  # a refusal only loses
    assert table["rgbd"]["auto"]["accepted"] == 3 and table["rgbd"]["auto"]["wrong_accepted"] == 0


def test_short_depthless_baselines_are_accepted_only_where_the_matches_fix_the_direction() -> None:
    """The essential matrix at 2-10 cm (the median parallax of its inliers below 20 keypoint-noise units,
    which a fixed check used to refuse outright): some pairs accepted, none wrong; at 0.5-2 cm every pair is
    refused by the profile of the cost over the direction of t, which is flat there (the linear covariance
    alone would report a direction sigma of a few degrees for errors of up to 170)."""
    from ego.pose.estimate import estimate_pose
    from ego.pose.metrics import rotation_error_deg, translation_direction_error_deg
    from ego.pose.simulated import simulated_pairs

    cfg = PoseConfig()
    accepted = 0
    for p in simulated_pairs(30, 0, cfg, ("no_depth",), baseline=(0.02, 0.1)):
        r = estimate_pose(p.a, p.b, "auto", cfg)
        assert r.method == "essential"
        if r.ok:
            assert r.R is not None and r.t is not None
            accepted += 1
            assert rotation_error_deg(r.R, p.R) <= cfg.max_rotation_error_deg, p.name
            assert translation_direction_error_deg(r.t, p.t) <= cfg.max_direction_error_deg, p.name
    assert accepted >= 3, accepted  # 4 of these 30; the parallax check accepted none
    for p in simulated_pairs(10, 0, cfg, ("no_depth",), baseline=(0.005, 0.02)):
        r = estimate_pose(p.a, p.b, "auto", cfg)
        assert not r.ok and r.detail.startswith("the direction of t is not determined"), (p.name, r.detail)
