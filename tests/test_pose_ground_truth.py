"""The ground truth's own uncertainty (`ego.pose.ground_truth`) and the calibration per data set of
`coop pose-eval`: a timed trajectory read back, its relative poses, the timing sigma against its closed form,
and the command's tables on the TUM folder."""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ego.pose.datasets import load_pairs
from ego.pose.ground_truth import read_trajectory, relative_pose, timing_sigma
from shared.cli import main
from shared.errors import ConfigError


def test_relative_poses_of_the_tum_trajectory_are_those_of_pairs_txt(multiview_dir: Path) -> None:
    pairs = load_pairs(multiview_dir / "tum_fr1_xyz")
    assert pairs and all(p.trajectory is not None and p.stamps is not None for p in pairs)
    traj = read_trajectory(multiview_dir / "tum_fr1_xyz" / "groundtruth.txt")
    for p in pairs:
        assert p.stamps is not None and p.dataset == "tum_fr1_xyz"
        assert np.allclose(relative_pose(traj, *p.stamps), p.T_ba, atol=1e-6), p.name
    # the other folders have no timed trajectory
    assert all(p.trajectory is None for p in load_pairs(multiview_dir / "icl_nuim_living_room"))


def _write_trajectory(path: Path, w_deg_s: float, v_m_s: float) -> None:
    """A camera turning about its z axis at w_deg_s and moving along world x at v_m_s, 100 Hz, 2 s."""
    lines = ["# test", "timestamp tx ty tz qx qy qz qw"]
    for k in range(201):
        t = 10.0 + 0.01 * k
        q = Rotation.from_euler("z", w_deg_s * (t - 10.0), degrees=True).as_quat()
        lines.append(f"{t:.4f} {v_m_s * (t - 10.0):.9f} 0 0 {q[0]:.12f} {q[1]:.12f} {q[2]:.12f} {q[3]:.12f}")
    path.write_text("\n".join(lines) + "\n")


def test_timing_sigma_is_speed_times_the_time_error(tmp_path: Path) -> None:
    # Constant rotation rate about a fixed axis: the relative rotation moves by w per second of either stamp,
    # so for independent errors of s in each: sqrt(2) w s. The translation (in camera b) by the velocity
    # for frame a, and by velocity and rotation for frame b.
    path = tmp_path / "gt.txt"
    _write_trajectory(path, 30.0, 0.4)
    traj = read_trajectory(path)
    ts = timing_sigma(traj, 10.5, 10.6, 0.01)
    assert ts.rot_deg == pytest.approx(math.sqrt(2) * 30.0 * 0.01, rel=1e-3)
    assert ts.angular_speed_deg_s == pytest.approx((30.0, 30.0), rel=1e-3)
    assert ts.linear_speed_m_s == pytest.approx((0.4, 0.4), rel=1e-3)
    # d t_ba / d t_a = R_b^T v; d t_ba / d t_b = -R_b^T v - w x t_ba (t_ba = R_b^T (p_a - p_b), 4 cm here)
    T = relative_pose(traj, 10.5, 10.6)
    w = np.radians([0.0, 0.0, 30.0])
    Rb = Rotation.from_euler("z", 30.0 * 0.6, degrees=True).as_matrix()
    da = Rb.T @ np.array([0.4, 0.0, 0.0])
    db = -da - np.cross(w, T[:3, 3])
    assert ts.trans_m == pytest.approx(0.01 * math.sqrt(da @ da + db @ db), rel=1e-3)
    # a shift of the clock leaves the relative rotation of a constant turn rate as it is, not the translation
    # (the world velocity is seen from a camera that has turned further)
    shifted = relative_pose(traj, 10.5, 10.6, 0.05)
    assert np.allclose(shifted[:3, :3], T[:3, :3], atol=1e-9) and not np.allclose(shifted[:3, 3], T[:3, 3], atol=1e-4)


def test_bad_trajectories_name_the_file_and_line(tmp_path: Path) -> None:
    p = tmp_path / "gt.txt"
    p.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n")
    with pytest.raises(ConfigError, match=r"gt.txt:2: expected 8"):
        read_trajectory(p)
    p.write_text("2.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n")
    with pytest.raises(ConfigError, match="increase"):
        read_trajectory(p)
    p.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n")
    with pytest.raises(ConfigError, match="outside"):
        relative_pose(read_trajectory(p), 1.5, 2.5)


def test_pose_eval_calibrates_per_data_set_and_shows_the_ground_truths_timing(
    multiview_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["pose-eval", str(multiview_dir / "tum_fr1_xyz"), "--methods", "auto,pnp", "--json",
               "--gt-time-sigma-ms", "10"])  # fmt: skip
    out = capsys.readouterr().out
    assert rc == 0
    j = json.loads(out)
    by = j["calibration"]["by_dataset"]
    assert set(by) == {"tum_fr1_xyz"} and by["tum_fr1_xyz"]["pnp"]["rot"]["n"] == j["calibration"]["pairs"]["pnp"]["rot"]["n"]
    g = j["ground_truth"]
    assert g["time_sigma_ms"] == 10
    n = sum(t["rot"]["n"] for t in j["calibration"]["pairs"].values())
    assert len(g["timing"]) == n > 0
    for d in g["timing"]:
        assert 0 < d["gt_rot_sigma_deg"] < 2 and d["rot_sigma_deg"] > 0 and 0 < d["gt_t_sigma_m"] < 0.05
    # the scan at shift 0 scores the estimates against the pairs' own truth (pairs.txt: 9 decimals)
    zero = next(s for s in g["shift_scan"] if s["shift_s"] == 0)
    assert zero["n"] == n
    assert zero["median_rot_err_deg"] == pytest.approx(statistics.median(d["rot_err_deg"] for d in g["timing"]), abs=1e-4)
    assert len({round(s["median_rot_err_deg"], 6) for s in g["shift_scan"]}) > 1  # the truth moves with the shift
