"""Relative pose on the real pairs of ../shared/data/multiview against their ground truth.

Bounds per pair are what the default method achieves today with a small margin (the ground truth itself
is good to about 0.5 deg: TUM's motion capture is interpolated to the RGB times and its depth frames are
15 ms off the RGB ones; ICL's poses reproject ORB matches ~5 px off). Pairs without a reliable answer must
be refused, and nothing may be accepted with more than 5 deg of rotation error.
"""

from __future__ import annotations

import statistics
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ego.pose.base import PoseResult
from ego.pose.datasets import PairSpec, load_pairs, pair_features
from ego.pose.estimate import estimate_pose
from ego.pose.metrics import rotation_error_deg
from shared.wire import Features

# pair -> (method auto chooses, max rotation error deg, max metric translation error m); None = refused
EXPECTED: dict[str, tuple[str, float, float] | None] = {
    "tum_fr1_xyz 1305031102.175304->1305031102.211214": ("pnp", 0.6, 0.012),
    "tum_fr1_xyz 1305031102.175304->1305031102.275326": ("rigid3d", 0.7, 0.010),
    "tum_fr1_xyz 1305031102.175304->1305031102.311267": ("pnp", 0.5, 0.010),
    "tum_fr1_xyz 1305031102.211214->1305031102.275326": ("pnp", 0.4, 0.010),
    "tum_fr1_xyz 1305031102.211214->1305031102.311267": None,  # no depth, 3.6 cm baseline: E is degenerate
    "tum_fr1_xyz 1305031102.275326->1305031102.311267": ("pnp", 0.4, 0.010),
    "icl_nuim_living_room 1->3": ("rigid3d", 0.8, 0.020),
    # the other nine ICL pairs (13-91 deg apart, textureless walls) and the three ScanNet pairs: refused
}


@pytest.fixture(scope="module")
def pairs(multiview_dir: Path) -> list[tuple[PairSpec, Features, Features]]:
    out = []
    for spec in load_pairs(multiview_dir):
        fa, fb, _, _ = pair_features(spec)
        out.append((spec, fa, fb))
    return out


@pytest.fixture(scope="module")
def auto_results(pairs: list[tuple[PairSpec, Features, Features]]) -> dict[str, tuple[PairSpec, PoseResult]]:
    return {spec.name: (spec, estimate_pose(fa, fb)) for spec, fa, fb in pairs}


def test_all_pairs_are_there(pairs: list[tuple[PairSpec, Features, Features]]) -> None:
    names = [spec.name for spec, _, _ in pairs]
    assert len(names) == 19 and set(EXPECTED) <= set(names)
    assert sum(n.startswith("scannet_pairs") for n in names) == 3


def test_default_method_per_pair(auto_results: dict[str, tuple[PairSpec, PoseResult]]) -> None:
    for name, (spec, r) in auto_results.items():
        expected = EXPECTED.get(name)
        if expected is None:
            assert r.status == "refused" and r.R is None and r.reason, (name, r.method, r.detail)
            continue
        method, max_rot, max_t = expected
        assert r.ok, (name, r.reason, r.detail)
        assert r.method == method and r.scale_known, name
        assert r.R is not None and r.t is not None
        assert rotation_error_deg(r.R, spec.T_ba[:3, :3]) <= max_rot, name
        assert np.linalg.norm(r.t - spec.T_ba[:3, 3]) <= max_t, name
        assert np.allclose(r.R @ r.R.T, np.eye(3), atol=1e-9)


def test_targets_of_the_issue(auto_results: dict[str, tuple[PairSpec, PoseResult]]) -> None:
    rot, trans = [], []
    for spec, r in auto_results.values():
        if r.ok:
            assert r.R is not None and r.t is not None
            rot.append(rotation_error_deg(r.R, spec.T_ba[:3, :3]))
            trans.append(float(np.linalg.norm(r.t - spec.T_ba[:3, 3])))
    assert len(rot) == 6
    assert statistics.median(rot) <= 0.5  # median rotation error <= 0.5 deg where depth is available
    assert max(trans) <= 0.03  # metric translation error <= 3 cm
    assert max(rot) <= 5.0  # no accepted pose beyond 5 deg


def test_wide_baseline_scannet_pairs_are_refused_by_every_method(
    pairs: list[tuple[PairSpec, Features, Features]],
) -> None:
    for spec, fa, fb in pairs:
        if spec.name.startswith("scannet_pairs"):
            for method in ("auto", "rigid3d", "pnp", "essential"):
                r = estimate_pose(fa, fb, method)
                assert r.status == "refused", (spec.name, method)


def test_no_method_accepts_a_wrong_pose(pairs: list[tuple[PairSpec, Features, Features]]) -> None:
    for spec, fa, fb in pairs:
        for method in ("rigid3d", "pnp", "essential"):
            r = estimate_pose(fa, fb, method)
            if r.ok:
                assert r.R is not None
                assert rotation_error_deg(r.R, spec.T_ba[:3, :3]) < 1.0, (spec.name, method)


def test_without_depth_the_ambiguous_icl_pair_is_refused(
    pairs: list[tuple[PairSpec, Features, Features]],
) -> None:
    # Without depth only the essential matrix is left, and on this near-planar pair two minima 4.7 deg
    # apart fit the matches equally well: re-estimating on resampled inliers finds both, so it is refused.
    spec, fa, fb = next(p for p in pairs if p[0].name == "icl_nuim_living_room 1->3")
    r = estimate_pose(replace(fa, depth=None), replace(fb, depth=None))
    assert r.method == "essential" and r.status == "refused", r.detail
    assert r.candidate_R is not None
    assert rotation_error_deg(r.candidate_R, spec.T_ba[:3, :3]) > 2.0  # what would have been accepted
