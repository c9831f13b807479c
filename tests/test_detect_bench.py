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


BENCH_DETECTORS = ["naive: diff>50, blob centroids", "naive: MOG2 default, blob centroids", "image scale 1",
                   "image scale 0.5", "mog2 scale 1", "mog2 scale 0.5", "knn scale 0.5"]


def test_bench_detect_command_runs(video_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Two sizes (tiny): every detector timed at each, its speed stated against the naive baseline of the
    same size, and the detectors that need no learning find the moving people of the generated frames."""
    assert main(["bench-detect", "--data", str(video_dir), "--sizes", "192x144,256x192", "--frames", "3",
                 "--warmup", "2", "--sequence", "4", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for size in ("192x144", "256x192"):
        rows = [r for r in out["results"] if r["size"] == size]
        assert [r["detector"] for r in rows] == BENCH_DETECTORS
        for r in rows:
            assert r["fps"] > 0 and r["fps"] == pytest.approx(1e3 / r["ms"])
            assert r["vs_naive"] == pytest.approx(r["fps"] / rows[0]["fps"]), (size, r)
        found = {r["detector"]: r["detections_per_frame"] for r in rows}
        # the reference frame holds 10 people (fewer separate blobs at these sizes: 4-11 per frame measured)
        for name in ("naive: diff>50, blob centroids", "image scale 1", "image scale 0.5"):
            assert 3 <= found[name] <= 15, (size, found)
    assert len(out["results"]) == 2 * len(BENCH_DETECTORS)
