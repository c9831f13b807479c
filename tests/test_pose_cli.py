"""`coop pose`, `coop pose-eval` and `coop bench-pose` on the real multiview data, through the coop CLI."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from ego.pose.datasets import load_pairs, parse_intrinsics
from ego.pose.evaluation import pose_auc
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


def _numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?(?:e-?\d+)?", text)]


def _fields(out: str) -> dict[str, str]:
    """The text report of `coop pose` as label -> rest of the line (the R rows joined into one)."""
    fields: dict[str, str] = {}
    label = ""
    for line in out.splitlines():
        head, rest = line[:14].strip(), line[14:]
        label = head or label
        fields[label] = (fields[label] + " " + rest) if not head else rest
    return fields


def test_pose_text_with_inline_intrinsics(multiview_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The text report says what --json says, figure for figure (to its printed digits)."""
    d = multiview_dir / "tum_fr1_xyz"
    argv = ["pose", str(d / "rgb/1305031102.175304.png"), str(d / "rgb/1305031102.311267.png"),
            "--intrinsics", "517.3,516.5,318.6,255.3", "--dist", "0.2624,-0.9531,-0.0054,0.0026,1.1633",
            "--depth-a", str(d / "depth/1305031102.160407.png"), "--depth-scale", "5000"]
    rc, out, _ = _run(capsys, *argv)
    assert rc == 0
    rc, js, _ = _run(capsys, *argv, "--json")
    assert rc == 0
    j = json.loads(js)
    f = _fields(out)
    assert f["method"] == "pnp (chosen by auto)" and j["method"] == "pnp"
    assert f["status"] == "ok" == j["status"]
    np.testing.assert_allclose(np.reshape(_numbers(f["R"]), (3, 3)), j["R"], atol=1e-6)
    assert f["t"].endswith(" m") and np.allclose(_numbers(f["t"]), j["t"], atol=1e-6)
    np.testing.assert_allclose(_numbers(f["rpy_deg"])[:3], j["rpy_deg"], atol=1e-3)
    np.testing.assert_allclose(_numbers(f["body rpy"])[:3], j["body_rpy_deg"], atol=1e-3)
    assert _numbers(f["features"]) == [j["features_a"], j["features_b"], j["matches"], j["inliers"]]
    residual, parallax = _numbers(f["residual"])
    assert residual == pytest.approx(j["residual_px"], abs=1e-3)
    assert parallax == pytest.approx(j["parallax_deg"], abs=1e-2)
    rot, trans_cm, direction = _numbers(f["uncertainty"])[:3]
    assert rot == pytest.approx(j["rotation_sigma_deg"], abs=1e-3)
    assert trans_cm == pytest.approx(100 * j["translation_sigma_m"], abs=1e-2)
    assert direction == pytest.approx(j["translation_dir_sigma_deg"], abs=1e-2)
    total, ea, eb, est = _numbers(f["time"])[:4]  # the total is the sum of its parts (each run times its own)
    assert total == pytest.approx(ea + eb + est, abs=0.2) and min(ea, eb, est) > 0
    # and it is the right pose (TUM ground truth)
    T = next(p.T_ba for p in load_pairs(d) if p.name.endswith("175304->1305031102.311267"))
    assert rotation_error_deg(np.array(j["R"]), T[:3, :3]) < 0.7 and np.linalg.norm(np.array(j["t"]) - T[:3, 3]) < 0.01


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
    """The text table: a row per pair and method, errors exactly where a pose was accepted, and a summary
    that counts and takes the medians of those rows."""
    rc, out, _ = _run(
        capsys, "pose-eval", str(multiview_dir / "icl_nuim_living_room"), "--methods", "auto,pnp"
    )
    assert rc == 0
    lines = out.splitlines()
    assert lines[0].split()[:4] == ["pair", "gt", "rot", "gt"] and "R err" in lines[0] and "t err" in lines[0]
    row = re.compile(r"^(?P<pair>.*?)\s+(?P<rot>[\d.]+)\s+(?P<base>[\d.]+)\s+(?P<method>auto(?::\w+)?|pnp)\s+"
                     r"(?P<status>ok|refused)\s+(?P<match>\d+)\s+(?P<inl>\d+)\s+(?P<rerr>[\d.]+|-)\s+"
                     r"(?P<dir>[\d.]+|-)\s+(?P<terr>[\d.]+|-)\s+(?P<ms>[\d.]+)\s*(?P<reason>\w*)$")
    rows = [m.groupdict() for m in map(row.match, lines[2:]) if m]
    assert len(rows) == 20  # 10 pairs x 2 methods
    for r in rows:
        accepted = r["status"] == "ok"
        assert (r["rerr"] != "-") == accepted and (r["terr"] != "-") == accepted, r
        assert bool(r["reason"]) != accepted and int(r["inl"]) <= int(r["match"]), r
    i = next(k for k, ln in enumerate(lines) if ln.startswith("summary over 10 pairs (errors of accepted poses"))
    end = next(k for k in range(i + 3, len(lines) + 1) if k == len(lines) or not lines[k].strip())
    summary = {ln.split()[0]: ln.split()[1:] for ln in lines[i + 3:end]}
    assert set(summary) == {"auto", "pnp"}
    for method, cells in summary.items():
        mine = [r for r in rows if r["method"].split(":")[0] == method]
        ok = [r for r in mine if r["status"] == "ok"]
        assert [int(cells[0]), int(cells[1])] == [len(ok), len(mine) - len(ok)], (method, cells)
        errs = [float(r["rerr"]) for r in ok]
        assert float(cells[2]) == pytest.approx(float(np.median(errs)), abs=0.006)
        assert float(cells[3]) == pytest.approx(max(errs), abs=0.006)
        assert int(cells[7]) == sum(e > 5.0 for e in errs)  # every accepted pose here is metric
        # AUC@5 / @10 of max(R err, t dir) of these rows, refusals as failures
        dirs = [float(r["dir"]) for r in ok]
        pose_errors = [max(e, d) for e, d in zip(errs, dirs, strict=True)] + [math.inf] * (len(mine) - len(ok))
        assert [float(cells[8]), float(cells[9])] == pytest.approx(pose_auc(pose_errors), abs=0.002)
    # the pair the README names: ICL 1->3, accepted at 0.58 deg / 1.4 cm
    r13 = next(r for r in rows if r["pair"] == "icl_nuim_living_room 1->3")
    assert r13["method"] == "auto:rigid3d" and r13["status"] == "ok"
    assert float(r13["rerr"]) < 1.0 and float(r13["terr"]) < 3.0


def test_bench_pose_prints_stages_beside_the_paper(
    multiview_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Each method's own stages timed, the others '-'; the estimate, pair total and ratios add up; both
    methods place the (easy) default pair."""
    rc, out, _ = _run(capsys, "bench-pose", "--repeat", "2")
    assert rc == 0
    cells = {ln[:16].strip(): ln[16:].split() for ln in out.splitlines()[2:] if ln[:16].strip()}
    assert out.splitlines()[1].split() == ["stage", "auto:rigid3d", "paper"]
    own = {"auto": ["match", "undistort", "ransac", "refine", "covariance"],
           "paper": ["match", "undistort", "essential", "recover_pose", "scale"]}
    for col, method in enumerate(("auto", "paper")):
        for stage in ("match", "undistort", "ransac", "refine", "covariance", "essential", "recover_pose", "scale"):
            value = cells[stage][col]
            assert (value != "-") == (stage in own[method]), (method, stage, value)
            assert value == "-" or float(value) > 0
    ex = float(cells["extract (1 img)"][0])
    ta, tp = float(cells["estimate"][0]), float(cells["estimate"][1])
    assert float(cells["estimate"][-1]) == pytest.approx(ta / tp, abs=0.011)
    total_a, total_p = float(cells["pair total"][0]), float(cells["pair total"][1])
    assert total_a == pytest.approx(ta + 2 * ex, abs=0.02) and total_p == pytest.approx(tp + 2 * ex, abs=0.02)
    assert float(cells["pair total"][-1]) == pytest.approx(total_a / total_p, abs=0.011)
    outcomes = [ln.split() for ln in out.splitlines() if ln.startswith("  ")]
    assert [o[:3] for o in outcomes] == [["auto", "rigid3d", "ok"], ["paper", "paper", "ok"]]
    for o in outcomes:
        assert o[3] == "matches" and o[5] == "inliers" and 0 < int(o[6]) <= int(o[4])


def test_pose_eval_prints_the_simulated_accuracy_beside_the_paper(
    multiview_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--simulated N adds the accuracy table: each group of simulated pairs, the default and the paper's
    pipeline, N pairs each, the accepted never more than N and the refusals' AUC never above the candidates'."""
    rc, out, _ = _run(capsys, "pose-eval", str(multiview_dir), "--methods", "auto", "--simulated", "2")
    assert rc == 0
    lines = out.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("accuracy on the simulated pairs"))
    assert lines[start + 1].split() == ["pairs", "method", "n", "ok", "wrong", "med", "R", "med", "dir", "AUC@5",
                                        "AUC@10", "cand.@5"]  # fmt: skip
    groups = [ln[:15].strip() for ln in lines[start + 2 : start + 10]]
    methods = [ln[15:].split()[0] for ln in lines[start + 2 : start + 10]]
    assert groups == ["rgbd", "rgbd", "one_depth", "one_depth", "no_depth", "no_depth", "no_depth short", "no_depth short"]
    assert methods == ["auto", "paper"] * 4
    for ln in lines[start + 2 : start + 10]:
        cells = ln[15:].split()
        n, ok, wrong = int(cells[1]), int(cells[2]), int(cells[3])
        assert n == 2 and 0 <= wrong <= ok <= n
        assert float(cells[6]) <= float(cells[8]) + 1e-9  # refusals only lose


def test_bench_pose_floor_times_opencv_alone_beside_the_pipeline(
    multiview_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--floor adds OpenCV's ORB and the two matchers alone, and the floors are the sums it says they are."""
    rc, out, _ = _run(capsys, "bench-pose", "--repeat", "2", "--floor", "--n-features", "700")
    assert rc == 0
    floor = [ln for ln in out.splitlines() if ln.startswith("floor")]
    assert len(floor) == 2, out
    m = re.fullmatch(r"floor \(OpenCV alone, same runs\): ORB 700 on one image ([\d.]+) ms; kNN \(k = 2\) of "
                     r"700 x 700 descriptors: FLANN-LSH ([\d.]+) ms \(index built\), brute force ([\d.]+) ms",
                     floor[0])  # fmt: skip
    assert m, floor[0]
    orb, flann, bf = (float(g) for g in m.groups())
    assert min(orb, flann, bf) > 0
    m2 = re.fullmatch(r"floor of the estimate \(fastest matcher alone\) ([\d.]+) ms, goal 10 ms; of the pair "
                      r"\(2 ORB \+ fastest matcher\) ([\d.]+) ms, goal 30 ms", floor[1])  # fmt: skip
    assert m2, floor[1]
    assert float(m2[1]) == pytest.approx(min(flann, bf), abs=0.006)
    assert float(m2[2]) == pytest.approx(2 * orb + min(flann, bf), abs=0.02)


@pytest.mark.parametrize("size", [(1, 1), (1, 40), (3, 3)])
def test_pose_on_a_tiny_image_is_bad_input(tmp_path: Path, size: tuple[int, int],
                                           capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 15 item 15: a 1x1 image raised a cv2.error from ORB's pyramid (exit 1, the "refused" code)."""
    import cv2

    h, w = size
    img = tmp_path / "tiny.png"
    cv2.imwrite(str(img), np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8))
    rc, out, err = _run(capsys, "pose", str(img), str(img), "--intrinsics", f"500,500,{w / 2},{h / 2}")
    assert rc == 2 and out == ""
    assert err.strip() == (f"error: bad_image: image is {w}x{h} pixels: ORB's 8-level pyramid (scale 1.2) "
                           "needs at least 4 on each side")


def test_feature_extraction_never_raises_opencv_errors_on_small_images() -> None:
    """Every side from 1 to 39 px with pyramids of 1 to 16 levels: features, or a typed error (bad_image, or
    intrinsics that do not fit so small an image)."""
    import cv2

    from shared.errors import MessageError
    from shared.features import extract_features
    from shared.wire import Intrinsics

    refused = 0
    for h in range(1, 40):
        for w in (1, 2, 3, 4, 5, 64):
            for levels, scale in ((1, 1.2), (8, 1.2), (16, 1.2), (8, 2.0)):
                try:
                    extract_features(np.zeros((h, w), np.uint8), Intrinsics(500, 500, w / 2, h / 2),
                                     n_levels=levels, scale_factor=scale)
                except cv2.error as exc:
                    raise AssertionError(f"{w}x{h}, {levels} levels of {scale}: {exc}") from None
                except MessageError:
                    refused += 1
    assert 0 < refused < 39 * 6 * 4
