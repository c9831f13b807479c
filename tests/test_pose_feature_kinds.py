"""Other feature kinds for the evaluation (`ego.pose.feature_kinds`): SIFT's float descriptors through the
estimators, L2 matching, the pyramid level of a SIFT keypoint, and the false-match count against the truth."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from ego.pose.base import PoseConfig, match_descriptors
from ego.pose.datasets import load_pairs, pair_features
from ego.pose.estimate import estimate_pose
from ego.pose.evaluation import false_matches
from ego.pose.feature_kinds import FloatFeatures, extract_kind, sift_level
from ego.pose.metrics import rotation_error_deg
from shared.cli import main
from shared.errors import MessageError
from shared.wire import Intrinsics


@pytest.mark.parametrize("matcher", ["bf", "flann"])
def test_float_descriptors_match_by_l2(matcher: str) -> None:
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 100, (300, 128)).astype(np.float32)
    perm = rng.permutation(300)
    b = (a[perm] + rng.normal(0, 1.0, a.shape)).astype(np.float32)  # b[i] is a[perm[i]]
    m = match_descriptors(a, b, 0.7, matcher)
    assert len(m) >= 290
    assert np.all(perm[m[:, 1]] == m[:, 0])
    with pytest.raises(ValueError, match="descriptors differ"):
        match_descriptors(a, np.zeros((10, 32), np.uint8))


def test_sift_levels_follow_the_keypoint_size() -> None:
    assert list(sift_level(np.array([1.8, 3.2, 6.4, 12.8, 4.0]))) == [0, 0, 3, 6, 1]


def test_float_features_are_validated() -> None:
    k = Intrinsics(500.0, 500.0, 320.0, 240.0)
    kp = np.array([[10.0, 10.0], [20.0, 30.0]], np.float32)
    lv = np.zeros(2, np.uint8)
    FloatFeatures(kp, lv, np.ones((2, 128), np.float32), None, k, (640, 480))
    with pytest.raises(MessageError, match="NaN"):
        FloatFeatures(kp, lv, np.full((2, 128), np.nan, np.float32), None, k, (640, 480))
    with pytest.raises(MessageError, match="rows"):
        FloatFeatures(kp, lv, np.ones((3, 128), np.float32), None, k, (640, 480))
    with pytest.raises(MessageError, match="inside"):  # the wire's checks of the other fields
        FloatFeatures(kp * 100, lv, np.ones((2, 128), np.float32), None, k, (640, 480))
    with pytest.raises(ValueError, match="kind"):
        extract_kind("surf", np.zeros((48, 64), np.uint8), k)


def test_sift_through_the_estimators_on_the_tum_rgbd_pair(multiview_dir: Path) -> None:
    cv2.setNumThreads(1)
    spec = next(p for p in load_pairs(multiview_dir / "tum_fr1_xyz") if p.depth_a and p.depth_b)
    fa, fb, _, _ = pair_features(spec, kind="sift")
    assert isinstance(fa, FloatFeatures) and fa.descriptors.shape[1] == 128 and fa.has_depth
    R_gt = spec.T_ba[:3, :3]
    for method in ("auto", "essential", "paper"):
        r = estimate_pose(fa, fb, method)
        assert r.matches > 200, method
        if r.ok:
            assert r.R is not None and rotation_error_deg(r.R, R_gt) < 1.5, method
    assert estimate_pose(fa, fb, "auto").ok


def test_false_matches_count_what_the_truth_rejects(multiview_dir: Path) -> None:
    spec = next(p for p in load_pairs(multiview_dir / "tum_fr1_xyz") if p.depth_a and p.depth_b)
    fa, fb, _, _ = pair_features(spec)
    cfg = PoseConfig()
    n, bad = false_matches(fa, fb, spec.T_ba, cfg)
    assert n > 300 and bad < 0.1 * n
    wrong = spec.T_ba.copy()  # the truth turned by 5 deg about y (45 px): most matches are off its epipolar lines
    wrong[:3, :3] = cv2.Rodrigues(np.radians([0.0, 5.0, 0.0]))[0] @ wrong[:3, :3]
    n2, bad2 = false_matches(fa, fb, wrong, cfg)
    assert n2 == n and bad2 > 3 * bad + 50


def test_pose_eval_rejects_an_unknown_feature_kind(multiview_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["pose-eval", str(multiview_dir / "tum_fr1_xyz"), "--features", "orb,surf"]) == 2
    assert "surf" in capsys.readouterr().err


@pytest.mark.parametrize("kind, most", [("orb500", 500), ("orb1000", 1000)])
def test_fewer_orb_keypoints_still_place_the_tum_rgbd_pair(multiview_dir: Path, kind: str, most: int) -> None:
    """The kinds `coop pose-eval` measured the estimate's speed against (README "Fewer features"): at most that
    many keypoints, and the RGB-D pair still accepted within 1 degree."""
    cv2.setNumThreads(1)
    spec = next(p for p in load_pairs(multiview_dir / "tum_fr1_xyz") if p.depth_a and p.depth_b)
    fa, fb, _, _ = pair_features(spec, kind=kind)
    assert most * 0.9 <= len(fa) <= most and most * 0.9 <= len(fb) <= most
    r = estimate_pose(fa, fb, "auto")
    assert r.ok and r.R is not None and rotation_error_deg(r.R, spec.T_ba[:3, :3]) < 1.0
