"""`coop bench-pose --simulated SEED`: the depth-less simulated pair, timed through the covariance step and
its rival-minimum search, beside the paper's pipeline."""

from __future__ import annotations

import pytest

from shared.cli import main


def test_bench_pose_times_a_simulated_depthless_pair(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["bench-pose", "--simulated", "0", "--repeat", "1"])
    out = capsys.readouterr().out
    assert rc == 0
    lines = out.splitlines()
    assert lines[0].startswith("bench-pose: simulated depth-less pair, seed 0") and lines[1].split() == ["stage", "auto:essential", "paper"]
    cells = {ln[:16].strip(): ln[16:].split() for ln in lines[2:] if ln[:16].strip()}
    assert "extract (1 img)" not in cells and "pair total" not in cells  # no images
    for stage in ("ransac", "refine", "checks", "covariance"):  # the essential path to its end
        assert float(cells[stage][0]) > 0 and cells[stage][1] == "-", stage
    ta, tp = float(cells["estimate"][0]), float(cells["estimate"][1])
    assert float(cells["estimate"][-1]) == pytest.approx(ta / tp, abs=0.011)
    outcomes = [ln.split() for ln in lines if ln.startswith("  ")]
    assert outcomes[0][:3] == ["auto", "essential", "ok"]


def test_bench_pose_takes_a_pair_or_a_simulation_not_both(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench-pose", "--simulated", "0", "--pair", "c", "a", "b", "-", "-"]) == 2
    assert "not both" in capsys.readouterr().err


def test_bench_pose_floor_needs_images(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench-pose", "--simulated", "0", "--floor"]) == 2
    assert "--floor times OpenCV on images" in capsys.readouterr().err
