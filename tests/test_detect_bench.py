"""`coop bench-detect`: its naive baseline is the data README's pipeline, and the command runs (tiny)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from agent.detect.bench import moving_people_frames
from agent.detect.naive import naive_centroids
from agent.ground_mapping import read_homography
from shared.cli import main


def test_naive_baseline_reproduces_the_readme_figures(video_dir: Path) -> None:
    """README: every annotated person has a blob within 1.5 m; median 0.44 m (frame 11), 0.46 m (21)."""
    d = video_dir / "eth_hotel_frame"
    ref, bg = cv2.imread(str(d / "reference.png")), cv2.imread(str(d / "bg.png"))
    assert ref is not None and bg is not None
    centroids = naive_centroids(ref, cv2.GaussianBlur(bg, (5, 5), 0), read_homography(d / "H.txt", "rowcol"),
                                row_range=(110, 500))
    obs = np.loadtxt(d / "obsmat.txt")
    for frame, expected in ((11, 0.44), (21, 0.46)):
        gt = obs[obs[:, 0] == frame][:, [2, 4]]
        nearest = np.linalg.norm(gt[:, None] - centroids[None], axis=2).min(axis=1)
        assert np.all(nearest < 1.5)
        assert np.median(nearest) == pytest.approx(expected, abs=0.01)


def test_moving_people_frames_move(video_dir: Path) -> None:
    d = video_dir / "eth_hotel_frame"
    ref, bg = cv2.imread(str(d / "reference.png")), cv2.imread(str(d / "bg.png"))
    assert ref is not None and bg is not None
    frames = moving_people_frames(ref, bg, 3, step_px=5)
    assert len(frames) == 3 and frames[0].shape == ref.shape
    assert float(np.mean(cv2.absdiff(frames[0], ref))) < float(np.mean(cv2.absdiff(frames[2], ref)))


def test_bench_detect_command_runs(video_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench-detect", "--data", str(video_dir), "--sizes", "192x144", "--frames", "3",
                 "--warmup", "2", "--sequence", "4", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    names = [r["detector"] for r in out["results"]]
    assert names[0].startswith("naive") and any(n.startswith("mog2") for n in names)
    assert all(r["fps"] > 0 and r["size"] == "192x144" for r in out["results"])
    assert out["results"][0]["vs_naive"] == pytest.approx(1.0)
