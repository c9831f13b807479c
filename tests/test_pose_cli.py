"""`coop pose`, `coop pose-eval` and `coop bench-pose` on the real multiview data, through the coop CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ego.pose.datasets import load_pairs, parse_intrinsics
from ego.pose.metrics import rotation_error_deg
from shared.cli import main
from shared.errors import ConfigError

JSON_KEYS = {
    "status",
    "reason",
    "R",
    "t",
    "scale_known",
    "rpy_deg",
    "matches",
    "inliers",
    "method",
    "time_ms",
}


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_pose_json_on_the_tum_rgbd_pair(multiview_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = multiview_dir / "tum_fr1_xyz"
    rc, out, _ = _run(
        capsys, "pose", str(d / "rgb/1305031102.175304.png"), str(d / "rgb/1305031102.275326.png"),
        "--intrinsics", str(d / "camera.txt"), "--depth-a", str(d / "depth/1305031102.160407.png"),
        "--depth-b", str(d / "depth/1305031102.262886.png"), "--json",
    )  # fmt: skip
    assert rc == 0
    j = json.loads(out)
    assert JSON_KEYS <= set(j)
    assert j["status"] == "ok" and j["reason"] == "" and j["method"] == "rigid3d" and j["scale_known"]
    R, t = np.array(j["R"]), np.array(j["t"])
    T = next(p.T_ba for p in load_pairs(d) if p.name.endswith("175304->1305031102.275326"))
    assert rotation_error_deg(R, T[:3, :3]) < 0.7 and np.linalg.norm(t - T[:3, 3]) < 0.01
    assert j["matches"] > 500 and 0 < j["inliers"] <= j["matches"] and j["time_ms"] > 0
    assert len(j["rpy_deg"]) == 3 and len(j["extract_ms"]) == 2


def test_pose_text_with_inline_intrinsics(multiview_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = multiview_dir / "tum_fr1_xyz"
    rc, out, _ = _run(
        capsys, "pose", str(d / "rgb/1305031102.175304.png"), str(d / "rgb/1305031102.311267.png"),
        "--intrinsics", "517.3,516.5,318.6,255.3", "--dist", "0.2624,-0.9531,-0.0054,0.0026,1.1633",
        "--depth-a", str(d / "depth/1305031102.160407.png"), "--depth-scale", "5000",
    )  # fmt: skip
    assert rc == 0
    assert "method        pnp (chosen by auto)" in out and "status        ok" in out
    for word in ("R  ", "t  ", "rpy_deg", "matches", "inliers", "residual", "uncertainty", "time"):
        assert word in out


def test_pose_refuses_a_scannet_pair(multiview_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = multiview_dir / "scannet_pairs"
    spec = load_pairs(d)[0]
    k = spec.camera_a.intrinsics
    rc, out, _ = _run(
        capsys, "pose", str(spec.rgb_a), str(spec.rgb_b), "--intrinsics", f"{k.fx},{k.fy},{k.cx},{k.cy}", "--json"
    )  # fmt: skip
    assert rc == 1
    j = json.loads(out)
    assert j["status"] == "refused" and j["reason"] and j["R"] is None and j["t"] is None


def test_pose_user_errors_name_the_problem(
    multiview_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = multiview_dir / "tum_fr1_xyz"
    a, b = str(d / "rgb/1305031102.175304.png"), str(d / "rgb/1305031102.311267.png")
    rc, _, err = _run(capsys, "pose", a, b, "--intrinsics", "517,516,318")
    assert rc == 2 and "fx,fy,cx,cy" in err
    rc, _, err = _run(capsys, "pose", a, str(tmp_path / "missing.png"), "--intrinsics", "517,516,318,255")
    assert rc == 2 and "missing.png" in err
    rc, _, err = _run(
        capsys,
        "pose",
        a,
        b,
        "--intrinsics",
        "517,516,318,255",
        "--depth-a",
        str(d / "depth/1305031102.160407.png"),
    )
    assert rc == 2 and "--depth-scale" in err
    bad = tmp_path / "cam.txt"
    bad.write_text("fx 500\nfy 500\ncx 320\n")
    rc, _, err = _run(capsys, "pose", a, b, "--intrinsics", str(bad))
    assert rc == 2 and "cy" in err and str(bad) in err


def test_intrinsics_files(multiview_dir: Path, tmp_path: Path) -> None:
    cam = parse_intrinsics(str(multiview_dir / "tum_fr1_xyz" / "camera.txt"))
    assert cam.intrinsics.fx == 517.3 and len(cam.intrinsics.dist) == 5
    assert cam.size == (640, 480) and cam.depth_scale == 5000
    y = tmp_path / "cam.yaml"
    y.write_text("fx: 500\nfy: 501\ncx: 320\ncy: 240\ndist: [0.1, 0, 0, 0]\ndepth_scale: 1000\n")
    cam = parse_intrinsics(str(y))
    assert (
        cam.intrinsics.fy == 501 and cam.intrinsics.dist == (0.1, 0.0, 0.0, 0.0) and cam.depth_scale == 1000
    )
    y.write_text("fx: 500\nfy: -1\ncx: 320\ncy: 240\n")
    with pytest.raises(ConfigError, match="fx, fy must be > 0"):
        parse_intrinsics(str(y))
    with pytest.raises(ConfigError, match="dist"):
        parse_intrinsics("500,500,320,240", "0.1,x")


def test_pose_eval_on_all_folders(multiview_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _run(capsys, "pose-eval", str(multiview_dir), "--methods", "auto,essential,paper", "--json")
    assert rc == 0
    j = json.loads(out)
    assert len(j["pairs"]) == 19 * 3
    s = j["summary"]
    assert s["auto"]["accepted"] == 6 and s["auto"]["wrong_accepted"] == 0
    assert s["auto"]["median_rot_err_deg"] <= 0.5 and s["auto"]["max_t_err_m"] <= 0.03
    assert s["essential"]["wrong_accepted"] == 0
    # The paper's pipeline has no reliability check: it accepts poses that are far off.
    assert s["paper"]["wrong_accepted"] >= 1
    row = next(r for r in j["pairs"] if r["pair"] == "icl_nuim_living_room 1->3" and r["method"] == "auto")
    assert row["used_method"] == "rigid3d" and row["status"] == "ok" and row["rot_err_deg"] < 1.0


def test_pose_eval_text_on_one_folder(multiview_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _run(
        capsys, "pose-eval", str(multiview_dir / "icl_nuim_living_room"), "--methods", "auto,pnp"
    )
    assert rc == 0
    assert "summary over 10 pairs" in out
    assert "R err" in out and "t err" in out and "refused" in out


def test_bench_pose_prints_stages_beside_the_paper(
    multiview_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, out, _ = _run(capsys, "bench-pose", "--repeat", "2")
    assert rc == 0
    for word in ("extract", "match", "ransac", "essential", "recover_pose", "estimate", "ratio", "paper"):
        assert word in out
