"""The pose estimators as pure functions: conventions, Jacobians, and recovery of known poses from
synthetic correspondences (exact truth, controlled noise, outliers, degenerate cases)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ego.pose import base as pe
from ego.pose.base import (
    DEGENERATE,
    NO_DEPTH,
    NO_OVERLAP,
    TOO_FEW_INLIERS,
    UNCERTAIN_ROTATION,
    UNCERTAIN_TRANSLATION,
    PoseConfig,
    body_rpy_deg,
    match_descriptors,
    rotation_from_body_rpy_deg,
    undistort_keypoints,
)
from ego.pose.estimate import METHODS, estimate_pose
from ego.pose.metrics import rotation_error_deg, translation_direction_error_deg
from shared.geometry import euler_to_matrix, matrix_to_euler
from shared.wire import Features, Intrinsics

K = Intrinsics(500.0, 500.0, 320.0, 240.0)
KD = Intrinsics(520.0, 518.0, 318.0, 250.0, (0.25, -0.9, -0.005, 0.003, 1.1))  # Kinect-like distortion


def _project(K: Intrinsics, X: np.ndarray) -> np.ndarray:
    px, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K.matrix, np.asarray(K.dist) if K.dist else None)
    return px.reshape(-1, 2)


def synthetic_pair(
    R: np.ndarray,
    t: np.ndarray,
    *,
    n: int = 400,
    noise_px: float = 0.5,
    outliers: float = 0.2,
    depth_a: bool = True,
    depth_b: bool = True,
    depth_noise: float = 0.005,
    planar: bool = False,
    depth_range: tuple[float, float] = (2.5, 7.0),
    K_a: Intrinsics = K,
    K_b: Intrinsics = K,
    seed: int = 0,
) -> tuple[Features, Features]:
    """Features of two cameras seeing the same random 3-D points; X_B = R X_A + t.

    Matched points share a random descriptor; a fraction `outliers` of B's keypoints is shuffled among
    themselves (wrong correspondences with valid descriptors). Depth is z-depth with relative noise; the
    points lie at `depth_range` (m) from A, or on a wall 4 m ahead (`planar`)."""
    rng = np.random.default_rng(seed)
    m = 4 * n
    if planar:  # a wall 4 m ahead
        XA = np.column_stack((rng.uniform(-3, 3, m), rng.uniform(-2, 2, m), np.full(m, 4.0)))
    else:
        XA = np.column_stack((rng.uniform(-3, 3, m), rng.uniform(-2, 2, m), rng.uniform(*depth_range, m)))
    XB = XA @ R.T + t
    ua, ub = _project(K_a, XA), _project(K_b, XB)
    inside = (
        (XB[:, 2] > 0.5)
        & np.all((ua >= 5) & (ua <= [635, 475]), axis=1)
        & np.all((ub >= 5) & (ub <= [635, 475]), axis=1)
    )
    idx = np.nonzero(inside)[0][:n]
    assert len(idx) == n, "scene does not overlap enough for the requested n"
    XA, XB, ua, ub = XA[idx], XB[idx], ua[idx], ub[idx]
    ua = ua + rng.normal(0, noise_px, ua.shape)
    ub = ub + rng.normal(0, noise_px, ub.shape)
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    wrong = rng.choice(n, int(outliers * n), replace=False)
    perm = ub.copy()
    perm[wrong] = ub[rng.permutation(wrong)]

    def feats(kp: np.ndarray, z: np.ndarray, has: bool, k: Intrinsics) -> Features:
        d = (z * (1 + rng.normal(0, depth_noise, n))).astype(np.float32) if has else None
        return Features(kp.astype(np.float32), np.zeros(n, np.uint8), desc.copy(), d, k, (640, 480))

    return feats(ua, XA[:, 2], depth_a, K_a), feats(perm, XB[:, 2], depth_b, K_b)


R_TRUE = rotation_from_body_rpy_deg((2.0, -3.0, 15.0))  # B turned 15 deg left, slightly pitched and rolled
T_TRUE = np.array([0.6, -0.05, 0.15])


# -------------------------------------------------------------------------------------------------
# Conventions


def test_euler_conventions() -> None:
    # Project convention: rpy of R itself, R = Rz(yaw) Ry(pitch) Rx(roll).
    R = euler_to_matrix([10.0, -20.0, 30.0])
    assert np.allclose(matrix_to_euler(R), [10.0, -20.0, 30.0])
    # Body reading: camera B panned 15 deg to the left of A (about the vertical) is yaw +15.
    pan_left = np.radians(15.0)
    # B's axes in A's frame: B's optical axis turned towards A's -x (left).
    R_ab = np.array(
        [[math.cos(pan_left), 0, -math.sin(pan_left)], [0, 1, 0], [math.sin(pan_left), 0, math.cos(pan_left)]]
    )  # columns: B's x, y, z axes expressed in A
    assert R_ab[0, 2] < 0  # B looks towards A's left
    R = R_ab.T  # X_B = R X_A
    assert np.allclose(body_rpy_deg(R), [0.0, 0.0, 15.0], atol=1e-9)
    assert np.allclose(body_rpy_deg(rotation_from_body_rpy_deg((2.0, -3.0, 15.0))), [2.0, -3.0, 15.0])


def test_error_metrics() -> None:
    R = euler_to_matrix([0.0, 0.0, 7.0])
    assert rotation_error_deg(R, np.eye(3)) == pytest.approx(7.0)
    assert translation_direction_error_deg(np.array([1.0, 0, 0]), np.array([1.0, 1.0, 0])) == pytest.approx(
        45.0
    )
    assert math.isnan(translation_direction_error_deg(np.zeros(3), np.ones(3)))


def test_analytic_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(1)
    X = rng.normal([0, 0, 3], [1, 1, 0.5], (40, 3))
    R, t = pe.so3_exp(rng.normal(size=3) * 0.3), rng.normal(size=3) * 0.3
    u = pe.project(X @ R.T + t) + rng.normal(0, 0.01, (40, 2))
    w = rng.uniform(100, 500, 40)
    XB = X @ R.T + t + rng.normal(0, 0.02, X.shape)
    ua = pe.project(X) + 0.01
    models = (pe.PnPModel(X, u, w), pe.SymmetricModel(X, ua, w, XB, u, w * 0.7), pe.SampsonModel(ua, u, w, w * 0.6))
    for model in models:
        if model.unit_t:
            t = t / np.linalg.norm(t)
        r = model.residual(R, t)
        analytic = model.jacobian(R, t, r)
        numeric = pe.ResidualModel.jacobian(model, R, t, r)
        assert np.max(np.abs(analytic - numeric)) < 1e-5 * np.max(np.abs(analytic))


def test_undistortion_inverts_projection() -> None:
    rng = np.random.default_rng(2)
    X = np.column_stack((rng.uniform(-1.5, 1.5, 200), rng.uniform(-1.1, 1.1, 200), np.full(200, 2.0)))
    px = _project(KD, X)
    keep = np.all((px > 0) & (px < [640, 480]), axis=1)
    n = undistort_keypoints(px[keep], KD)
    assert np.max(np.abs(n - X[keep, :2] / 2.0)) * KD.fx < 1e-3  # < 0.001 px, even at the corners


def test_matching_is_one_to_one_and_ratio_tested() -> None:
    rng = np.random.default_rng(4)
    a = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    b = np.concatenate((a[:40], rng.integers(0, 256, (30, 32), dtype=np.uint8)))
    m = match_descriptors(a, b)
    assert np.array_equal(m, np.column_stack((np.arange(40), np.arange(40))))
    dup = np.concatenate((a[:10], a[:10]))
    # Two equally near B descriptors: ambiguous, the ratio test rejects every A descriptor.
    assert len(match_descriptors(a[:10], dup)) == 0
    # Two A descriptors on one B descriptor: one-to-one keeps one of them.
    m = match_descriptors(dup, a[:10])
    assert len(m) == 10 and sorted(m[:, 1]) == list(range(10))
    assert len(match_descriptors(dup, a[:10], one_to_one=False)) == 20
    flann = match_descriptors(a, b, matcher="flann")
    assert len(flann) >= 20 and np.all(flann[:, 0] == flann[:, 1])  # approximate: finds most


# -------------------------------------------------------------------------------------------------
# Known poses from synthetic correspondences


@pytest.mark.parametrize("method", ["auto", "rigid3d", "pnp"])
def test_metric_methods_recover_a_known_pose(method: str) -> None:
    a, b = synthetic_pair(R_TRUE, T_TRUE)
    r = estimate_pose(a, b, method)
    assert r.ok, r.detail
    assert r.method == ("rigid3d" if method == "auto" else method)
    assert r.scale_known
    assert r.R is not None and r.t is not None
    assert rotation_error_deg(r.R, R_TRUE) < 0.1
    assert np.linalg.norm(r.t - T_TRUE) < 0.01
    assert 300 <= r.inliers <= 330  # ~320 true correspondences of 400, a few shuffled ones land close by
    # The calibrated sigma is of the right size: the actual error is within a few sigma.
    assert rotation_error_deg(r.R, R_TRUE) < 5 * r.rotation_sigma_deg
    assert 0.1 < r.residual_px < 1.5  # 0.5 px noise per coordinate


def test_pnp_with_depth_only_in_b_inverts_correctly() -> None:
    a, b = synthetic_pair(R_TRUE, T_TRUE, depth_a=False, depth_b=True, K_a=KD)
    r = estimate_pose(a, b)
    assert r.ok and r.method == "pnp", r.detail
    assert r.R is not None and r.t is not None
    assert rotation_error_deg(r.R, R_TRUE) < 0.1
    assert np.linalg.norm(r.t - T_TRUE) < 0.01


def test_essential_recovers_direction_and_scale() -> None:
    a, b = synthetic_pair(R_TRUE, T_TRUE, depth_a=False, depth_b=False, K_a=KD, K_b=K)
    r = estimate_pose(a, b)
    assert r.ok and r.method == "essential", r.detail
    assert r.R is not None and r.t is not None and not r.scale_known
    assert rotation_error_deg(r.R, R_TRUE) < 0.2
    assert translation_direction_error_deg(r.t, T_TRUE) < 1.0
    assert np.linalg.norm(r.t) == pytest.approx(1.0)
    # With depth on one side, --method essential gets the metric scale from it.
    a, b = synthetic_pair(R_TRUE, T_TRUE, depth_a=True, depth_b=False)
    r = estimate_pose(a, b, "essential")
    assert r.ok and r.scale_known and r.t is not None, r.detail
    assert np.linalg.norm(r.t - T_TRUE) < 0.03


def test_paper_pipeline_recovers_an_easy_pose() -> None:
    a, b = synthetic_pair(R_TRUE, T_TRUE, depth_b=False)
    r = estimate_pose(a, b, "paper")
    assert r.ok and r.method == "paper"
    assert r.R is not None and r.t is not None and r.scale_known
    assert rotation_error_deg(r.R, R_TRUE) < 0.5
    assert np.linalg.norm(r.t - T_TRUE) < 0.1 * np.linalg.norm(T_TRUE)


# -------------------------------------------------------------------------------------------------
# Refusals


def test_pure_rotation_is_refused_by_the_essential_method_but_not_by_pnp() -> None:
    a, b = synthetic_pair(R_TRUE, np.array([0.002, 0.0, 0.0]), depth_a=False, depth_b=False)
    r = estimate_pose(a, b)
    assert r.method == "essential" and r.status == "refused"
    assert r.reason == DEGENERATE
    assert r.R is None and r.t is None and r.rpy_deg is None
    # With depth the rotation and the 2 mm translation are fine.
    a, b = synthetic_pair(R_TRUE, np.array([0.002, 0.0, 0.0]), depth_b=False)
    r = estimate_pose(a, b)
    assert r.ok and r.method == "pnp" and r.R is not None and r.t is not None
    assert rotation_error_deg(r.R, R_TRUE) < 0.1 and np.linalg.norm(r.t - [0.002, 0, 0]) < 0.01


def test_planar_scene_is_refused_by_the_essential_method() -> None:
    a, b = synthetic_pair(R_TRUE, T_TRUE, planar=True, depth_a=False, depth_b=False)
    r = estimate_pose(a, b)
    assert r.method == "essential" and r.status == "refused" and r.reason == DEGENERATE
    a, b = synthetic_pair(R_TRUE, T_TRUE, planar=True)
    assert estimate_pose(a, b).ok  # a wall is no problem with depth


def test_unrelated_views_are_refused() -> None:
    a, _ = synthetic_pair(R_TRUE, T_TRUE, seed=1)
    _, b = synthetic_pair(R_TRUE, T_TRUE, seed=2)  # other descriptors: no true matches
    for method in ("auto", "rigid3d", "pnp", "essential"):
        r = estimate_pose(a, b, method)
        assert r.status == "refused" and r.reason == NO_OVERLAP, method


def test_mostly_wrong_matches_are_refused() -> None:
    # 90 % of 200 correspondences shuffled: the 20 true ones do not reach the required evidence.
    a, b = synthetic_pair(R_TRUE, T_TRUE, n=200, outliers=0.9)
    exact = PoseConfig(matcher="bf")  # every true match found (FLANN's approximate search loses some)
    accepted = []
    for method in ("rigid3d", "pnp", "essential"):
        r = estimate_pose(a, b, method, exact)
        if r.ok:  # if accepted, it must be right
            assert r.R is not None and rotation_error_deg(r.R, R_TRUE) < 1.0, method
            accepted.append(method)
    assert accepted == ["pnp"]  # (so the check above runs: pnp finds 22 inliers, the others refuse)
    a, b = synthetic_pair(R_TRUE, T_TRUE, n=200, outliers=0.97)
    for method in ("rigid3d", "pnp", "essential"):
        assert estimate_pose(a, b, method, exact).status == "refused", method


def test_metric_methods_need_depth() -> None:
    a, b = synthetic_pair(R_TRUE, T_TRUE, depth_a=False, depth_b=False)
    assert estimate_pose(a, b, "rigid3d").reason == NO_DEPTH
    assert estimate_pose(a, b, "pnp").reason == NO_DEPTH


@pytest.mark.parametrize("method", ["pnp", "rigid3d"])
def test_uncertainty_stays_honest_when_keypoints_are_noisier_than_modelled(method: str) -> None:
    # 3 px noise where the model says 1 px: the gate widens with the measured noise, and the residual
    # scale the covariance uses grows with it and the actual error stays within a few sigma (not 5-10 sigma, as it would if
    # the gate kept only the luckiest points).
    for seed in range(4):
        a, b = synthetic_pair(R_TRUE, T_TRUE, n=100, noise_px=3.0, depth_b=method == "rigid3d", seed=seed)
        r = estimate_pose(a, b, method)
        assert r.ok and r.R is not None and r.t is not None, r.detail
        assert r.rotation_sigma_deg > 0.2  # vs ~0.07 deg for 1 px noise
        assert rotation_error_deg(r.R, R_TRUE) < 4 * r.rotation_sigma_deg
        assert np.linalg.norm(r.t - T_TRUE) < 4 * r.translation_sigma_m


def test_far_too_noisy_keypoints_are_refused() -> None:
    for seed in range(3):
        a, b = synthetic_pair(R_TRUE, T_TRUE, n=60, noise_px=8.0, depth_b=False, seed=seed)
        r = estimate_pose(a, b, "pnp")
        assert r.status == "refused", (r.rotation_sigma_deg, r.translation_sigma_m)


@pytest.mark.parametrize("method", ["rigid3d", "pnp", "essential"])
def test_too_few_agreeing_matches_are_refused_as_too_few_inliers(method: str) -> None:
    # 60 correspondences, 80 % of them shuffled: about 12 true ones, under the floor of 15 inliers
    a, b = synthetic_pair(R_TRUE, T_TRUE, n=60, outliers=0.8, depth_a=method != "essential",
                          depth_b=method == "rigid3d")
    r = estimate_pose(a, b, method)
    assert r.method == method and r.status == "refused" and r.reason == TOO_FEW_INLIERS, (r.reason, r.detail)
    need = int(r.detail.rsplit("need ", 1)[1])
    assert r.inliers < need and need >= PoseConfig().min_inliers and r.R is None


def test_noisy_keypoints_without_depth_are_refused_as_uncertain_rotation() -> None:
    # essential only (no depth), keypoints 4 px noisy where the model says 1 px: enough inliers and parallax,
    # but the measured noise (2.3-4.3 times the model's) spreads the rotation over sigma 1.4-1.6 deg, so that
    # its 99.9 % bound passes the 5 deg of a wrong pose (or, as noisy, another pose 2 deg away fits as well:
    # degenerate); with 1 px noise the same scenes give sigma ~0.4 deg and are accepted
    cfg = PoseConfig()
    reasons = []
    for seed in range(4):
        a, b = synthetic_pair(R_TRUE, T_TRUE, n=100, noise_px=4.0, depth_a=False, depth_b=False, seed=seed)
        r = estimate_pose(a, b, "essential")
        assert r.status == "refused" and r.reason in (UNCERTAIN_ROTATION, DEGENERATE), (seed, r.reason, r.detail)
        reasons.append(r.reason)
        assert r.noise_sigma > 2.0 and r.rotation_sigma_deg > cfg.max_rotation_error_deg / 5
        assert r.R is None and r.candidate_R is not None and r.covariance is not None
        if seed < 2:
            a, b = synthetic_pair(R_TRUE, T_TRUE, n=100, noise_px=1.0, depth_a=False, depth_b=False, seed=seed)
            calm = estimate_pose(a, b, "essential")
            assert calm.ok and calm.rotation_sigma_deg < r.rotation_sigma_deg / 2, (calm.reason, calm.detail)
    assert reasons.count(UNCERTAIN_ROTATION) >= 2, reasons


@pytest.mark.parametrize("method", ["rigid3d", "pnp"])
def test_a_distant_scene_is_refused_as_uncertain_translation(method: str) -> None:
    # every point 25-40 m away, 1 px noise: the rotation is well determined (sigma 0.35 deg), the metric
    # translation is not (sigma 0.17-0.20 m against the 0.05 m limit)
    cfg = PoseConfig()
    for seed in range(2):
        a, b = synthetic_pair(R_TRUE, T_TRUE, n=100, noise_px=1.0, depth_range=(25.0, 40.0),
                              depth_b=method == "rigid3d", seed=seed)
        r = estimate_pose(a, b, method)
        assert r.status == "refused" and r.reason == UNCERTAIN_TRANSLATION, (seed, r.reason, r.detail)
        assert r.rotation_sigma_deg < cfg.max_rotation_error_deg / 10
        assert r.translation_sigma_m > 2 * cfg.max_translation_sigma_m and r.t is None


def test_bad_arguments_raise() -> None:
    a, b = synthetic_pair(R_TRUE, T_TRUE, n=50)
    with pytest.raises(ValueError):
        estimate_pose(a, b, "magic")
    with pytest.raises(ValueError):
        estimate_pose(a, b, "essential", PoseConfig(essential_estimator="lmeds"))


def test_result_json_is_plain() -> None:
    import json

    a, b = synthetic_pair(R_TRUE, T_TRUE, n=100)
    d = estimate_pose(a, b).to_dict()
    again = json.loads(json.dumps(d, allow_nan=False))
    assert again["status"] == "ok" and len(again["R"]) == 3 and len(again["t"]) == 3
    for key in ("reason", "scale_known", "rpy_deg", "matches", "inliers", "method", "time_ms"):
        assert key in again


# -------------------------------------------------------------------------------------------------
# Valid but hostile features (what a broken or malicious agent could send) never crash the estimator


def _hostile_features(data: st.DataObject, n: int, with_depth: bool) -> Features:
    pool = data.draw(st.integers(1, 6))  # few distinct values: duplicates, collinear, coincident points
    xs = data.draw(st.lists(st.floats(0, 640), min_size=pool, max_size=pool))
    ys = data.draw(st.lists(st.floats(0, 480), min_size=pool, max_size=pool))
    pick = data.draw(st.lists(st.integers(0, pool - 1), min_size=n, max_size=n))
    kp = np.array([[xs[i], ys[i]] for i in pick], np.float32).reshape(n, 2)
    desc_pool = data.draw(st.integers(1, max(1, n)))
    seed = data.draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    desc = rng.integers(0, 256, (desc_pool, 32), dtype=np.uint8)[rng.integers(0, desc_pool, n)]
    depth = None
    if with_depth:
        depth = np.array(
            data.draw(st.lists(st.sampled_from([0.0, 1e-6, 0.5, 2.0, 999.0]), min_size=n, max_size=n)),
            np.float32,
        )
    dist = data.draw(st.sampled_from([(), (0.3, -1.0, 0.01, 0.01, 2.0)]))
    return Features(
        kp,
        rng.integers(0, 8, n).astype(np.uint8),
        desc,
        depth,
        Intrinsics(500.0, 500.0, 320.0, 240.0, dist),
        (640, 480),
    )


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_hostile_features_are_refused_or_answered_never_raise(data: st.DataObject) -> None:
    n = data.draw(st.integers(0, 80))
    a = _hostile_features(data, n, data.draw(st.booleans()))
    b = _hostile_features(data, data.draw(st.integers(0, 80)), data.draw(st.booleans()))
    for method in METHODS:
        r = estimate_pose(a, b, method)
        assert r.status in ("ok", "refused")
        if r.ok:
            assert r.R is not None and r.t is not None
            assert np.all(np.isfinite(r.R)) and np.all(np.isfinite(r.t))
            assert np.allclose(r.R @ r.R.T, np.eye(3), atol=1e-6)


def test_the_batched_geometry_of_the_direction_profile_equals_the_one_pose_forms() -> None:
    """`_profile` and its scores run k poses at once: rotations, their log map, two-ray depths and Sampson
    residuals agree with the one-pose functions they stand for."""
    from ego.pose.base import SampsonModel, rotation_vector, so3_exp
    from ego.pose.essential import _rotation_vectors, _so3_exp_rows, _two_ray_depths, _two_ray_depths_of

    rng = np.random.default_rng(3)
    W = rng.normal(0.0, 0.6, (7, 3))
    W[0] = 0.0  # the identity
    Rs = _so3_exp_rows(W)
    ts = rng.normal(size=(7, 3))
    ts /= np.linalg.norm(ts, axis=1)[:, None]
    ua, ub = rng.normal(0.0, 0.3, (20, 2)), rng.normal(0.0, 0.3, (20, 2))
    xa, xb = np.column_stack((ua, np.ones(20))), np.column_stack((ub, np.ones(20)))
    model = SampsonModel(ua, ub, np.full(20, 500.0), np.full(20, 400.0))
    la, lb = _two_ray_depths_of(xa, xb, Rs, ts)
    res = model.residuals_of(Rs, ts)
    for k in range(7):
        assert np.allclose(Rs[k], so3_exp(W[k]), atol=1e-12)
        assert np.allclose(_rotation_vectors(Rs[k : k + 1])[0], rotation_vector(Rs[k]), atol=1e-9)
        one_a, one_b = _two_ray_depths(xa, xb, Rs[k], ts[k])
        assert np.allclose(la[k], one_a) and np.allclose(lb[k], one_b)
        assert np.allclose(res[k], model.residual(Rs[k], ts[k])[:, 0])
