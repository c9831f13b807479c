"""The front-end on real footage, PETS 2009 S2.L1 View_001 (the shared data's development half, read in place
through the data path): the plain pipeline's scores on it, `coop track-eval --baseline`, and a coop-agent
playing it as a real camera beside a simulated agent, its ground-frame tracks reaching a real coop-ego."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml

from agent.config import load_agent_config
from agent.ground_mapping import camera_from_ground_homography, read_homography
from agent.track_eval import KEYS, evaluate_plain
from shared import keys
from shared.bus import open_session
from shared.cli import main as coop
from shared.config import BusConfig
from shared.geometry import euler_to_matrix
from shared.recording import read_records
from shared.wire import ForecastBatch, TrackBatch, decode
from tests.daemons import ROOT, Site, query_health, wait_until


def _inputs(pets: Path) -> tuple[Path, Path, Path]:
    return pets / "frames", pets / "calibration" / "H_image_to_ground.txt", pets / "gt" / "gt.txt"


def test_plain_pipeline_on_the_first_150_frames(pets_dir: Path) -> None:
    """The data README's plain pipeline on frames 1-150 (its MOG2 learns the square while 4-6 people are in
    it). Counts are deterministic for one OpenCV build; these are opencv-python-headless's of pyproject.toml
    (on all 400 frames: MOTA 0.609, IDF1 0.407, precision 0.893, recall 0.719, 0.226 / 0.522 m)."""
    frames, h, gt = _inputs(pets_dir)
    r = evaluate_plain(frames, h, gt, fps=7.0, max_frames=150)
    s = r.scores
    assert r.method == "plain" and r.frames == 150 and s["frames"] == 150 and list(s)[:7] == list(KEYS)
    assert s["gt_objects"] == 873  # the truth of frames 1-150 only: --frames limits it too
    assert (s["matches"], s["false_positives"], s["misses"], s["id_switches"]) == (507, 110, 366, 29), s
    assert s["mota"] == pytest.approx(0.4215, abs=5e-4) and s["idf1"] == pytest.approx(0.4738, abs=5e-4)
    assert s["precision"] == pytest.approx(0.8217, abs=5e-4) and s["recall"] == pytest.approx(0.5808, abs=5e-4)
    assert s["ground_err_median_m"] == pytest.approx(0.2473, abs=5e-4)
    assert s["ground_err_p90_m"] == pytest.approx(0.6356, abs=5e-4)
    assert s["fps"] is not None and s["fps"] > 0


def test_track_eval_baseline_json_on_a_slice(pets_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`--baseline --json` prints {"product": ..., "baseline": ...}, each with the keys of the plain --json,
    both on the same first 20 frames; without --baseline the JSON is the product's object alone."""
    frames, h, gt = _inputs(pets_dir)
    args = ["track-eval", str(frames), "--homography", str(h), "--gt", str(gt), "--fps", "7", "--frames", "20"]
    assert coop([*args, "--baseline", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["product", "baseline"]
    for row in out.values():
        assert list(row)[:7] == list(KEYS) and row["frames"] == 20 and row["fps"] > 0
    assert out["product"]["gt_objects"] == out["baseline"]["gt_objects"]
    plain = evaluate_plain(frames, h, gt, fps=7.0, max_frames=20).scores
    assert {k: v for k, v in out["baseline"].items() if k != "fps"} == {k: v for k, v in plain.items() if k != "fps"}
    assert coop([*args, "--json"]) == 0
    alone = json.loads(capsys.readouterr().out)
    assert list(alone)[:7] == list(KEYS) and alone["frames"] == 20
    assert {k: v for k, v in alone.items() if k != "fps"} == {k: v for k, v in out["product"].items() if k != "fps"}
    assert coop([*args, "--baseline"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[1].split()[:5] == ["pipeline", "MOTA", "IDF1", "prec", "recall"]
    assert table[2].lstrip().startswith("product") and table[3].lstrip().startswith("baseline")


def test_the_camera_recovered_from_the_homography_is_the_calibrated_one(pets_dir: Path) -> None:
    """From the image -> ground homography alone (square pixels, centred principal point), the camera centre
    comes out where the PETS Tsai calibration puts it: C = -R^T T = (-28.94, -19.53, 7.07) m."""
    h = read_homography(_inputs(pets_dir)[1])
    p = camera_from_ground_homography(h, 768, 576)
    centre = np.linalg.svd(p)[2][-1]
    centre = centre[:3] / centre[3]
    assert np.linalg.norm(centre - [-28.94, -19.53, 7.07]) < 1.0 and abs(centre[2] - 7.07) < 0.1, centre


def test_the_product_beats_the_plain_pipeline_on_the_first_100_frames(pets_dir: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """`--baseline --stages` on frames 1-100, while the background is learned with 4-6 people in the square:
    the product is better than the plain pipeline on every score, and each stage shows where it gains:
    person boxes place people nearer the truth and report fewer false ones than the raw blobs, tracking
    gives identities, coasting adds recall at some precision."""
    frames, h, gt = _inputs(pets_dir)
    assert coop(["track-eval", str(frames), "--homography", str(h), "--gt", str(gt), "--fps", "7",
                 "--frames", "100", "--baseline", "--stages", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["product", "blobs", "detections", "tracked", "coasting", "baseline"]
    product, plain = out["product"], out["baseline"]
    for key in ("mota", "idf1", "precision", "recall"):
        assert product[key] > plain[key], (key, product, plain)
    for key in ("ground_err_median_m", "ground_err_p90_m"):
        assert product[key] < plain[key], (key, product, plain)
    assert {k: v for k, v in out["tracked"].items() if k != "fps"} == {k: v for k, v in product.items() if k != "fps"}
    blobs, people = out["blobs"], out["detections"]
    assert people["precision"] > blobs["precision"] + 0.1 and people["recall"] > blobs["recall"]
    assert people["ground_err_median_m"] < blobs["ground_err_median_m"] - 0.03
    assert out["tracked"]["idf1"] > 0.8 > people["idf1"]
    assert out["coasting"]["recall"] > out["tracked"]["recall"] and out["coasting"]["precision"] < out["tracked"]["precision"]


# ----------------------------------------------------------------------------------------------------------
# The footage as a real camera of a site

SLICE = 70  # frames: 10 s at 7 fps
# the pose of the PETS ground frame relative to the ego camera (cam1 of the demo), X_ground = R X_ego + t:
# the ego's level ground (x right, z forward) meets the square's (X, Y) 30 m behind it, far from the demo's
# walkers, so the two sites' people never associate
PETS_RPY_DEG = [-90.0, 0.0, 0.0]
PETS_T = [0.0, -30.0, 0.0]


def _pets_agent_config(pets: Path, tmp: Path) -> Path:
    """configs/agent-pets.yaml, on a folder of symlinks to its first SLICE frames (not copies)."""
    shipped = ROOT / "configs" / "agent-pets.yaml"
    agent = load_agent_config(shipped)
    # the shipped config finds the shared data from where it sits
    assert Path(agent.source.path or "") == pets / "frames" and agent.source.frame == "ground"
    assert agent.source.kind == "images" and agent.source.fps == 7 and agent.camera == "pets"
    frames = tmp / "frames"
    frames.mkdir()
    for src in sorted((pets / "frames").glob("frame_*.jpg"))[:SLICE]:
        (frames / src.name).symlink_to(src)
    data = yaml.safe_load(shipped.read_text())
    data["source"]["path"] = str(frames)
    data["source"]["homography"] = agent.source.homography
    cfg = tmp / "agent-pets.yaml"
    cfg.write_text(yaml.safe_dump(data))
    return cfg


def _ego_config(tmp: Path) -> Path:
    cfg = tmp / "ego.yaml"
    cfg.write_text(yaml.safe_dump({
        "site": "demo", "name": "ego1", "camera": "cam1", "agents": ["cam1", "pets"],
        "poses": {"pets": {"rpy_deg": PETS_RPY_DEG, "t": PETS_T}},
        "pose_recovery": {"enabled": False},
        "forecaster": {"kind": "constant_velocity"},
        "recording": {"dir": str(tmp / "rec")},
    }))
    return cfg


@pytest.mark.slow
def test_a_pets_agent_beside_a_simulated_one_reaches_the_ego(pets_dir: Path, tmp_path: Path,
                                                             free_port: Callable[[], int]) -> None:
    """coop-ego on the demo's cam1, the simulated cam1 agent and a coop-agent playing 10 s of PETS (source
    kind images, homography, frame ground) on real time: the ego records the PETS agent's ground-frame
    TrackBatches with people in them, places them by its configured pose, and forecasts them."""
    agent_cfg = _pets_agent_config(pets_dir, tmp_path)
    site = Site(free_port(), tmp_path, speed=1.0)
    try:
        site.start_ego("--config", str(_ego_config(tmp_path)))
        site.start_agent("cam1")
        site.start_agent("pets", "--config", str(agent_cfg))
        with open_session(BusConfig(connect=[site.endpoint])) as s:
            wait_until(lambda: "end of the recording" in site.log("pets"), 40.0, "the PETS slice played")
            health = wait_until(lambda: query_health(s), 5.0, "the ego's health")
    finally:
        codes = site.stop()
    assert codes == {"ego": 0, "cam1": 0, "pets": 0}, {k: site.log(k)[-2000:] for k in codes}
    assert f"end of the recording after {SLICE} frames" in site.log("pets")
    # the ego knew where to put the PETS agent's tracks and heard from it until the end
    assert not [k for k in health.counters if k.endswith("_pets")], health.counters
    assert health.staleness_s["pets"] < 1.0 and health.counters["tracks_accepted"] > 0, health

    (path,) = site.recordings()
    batches: dict[str, list[TrackBatch]] = {}
    forecasts: list[ForecastBatch] = []
    for rec in read_records(path):
        if rec.topic.endswith("/tracks"):
            b = decode(rec.data, TrackBatch)
            batches.setdefault(b.header.sender, []).append(b)
        elif rec.topic == keys.forecasts("demo", "ego1"):
            forecasts.append(decode(rec.data, ForecastBatch))
    assert set(batches) == {"cam1", "pets"}
    pets = batches["pets"]
    # 10 s of footage on the 0.4 s grid, and people in it: on the square's ground, metres
    assert len(pets) >= 20 and all(b.frame == "ground" for b in pets)
    assert {b.frame for b in batches["cam1"]} == {"camera"}
    with_people = [b for b in pets if b.tracks]
    assert len(with_people) >= 10 and sum(len(b.tracks) for b in pets) >= 30
    p = np.array([tr.p for b in pets for tr in b.tracks])
    assert np.all(p[:, 2] == 0.0)
    assert np.all((p[:, 0] > -20) & (p[:, 0] < 10) & (p[:, 1] > -20) & (p[:, 1] < 10)), p
    # the ego forecast them, at X_ego = R^T (X_ground - t) of the positions it received
    R, t = euler_to_matrix(PETS_RPY_DEG), np.array(PETS_T)
    by_tick = {b.header.tick: b for b in pets}
    errors = []
    for fb in forecasts:
        for f in fb.forecasts:
            if "pets" not in f.sources or f.age_s > 0:
                continue
            assert f.sources == ["pets"] and not f.ego_sees, f
            got = np.array([tr.p for tr in by_tick[f.obs_tick].tracks])
            ego = (got - t) @ R  # rows R^T (p - t): the ego camera frame
            errors.append(float(np.linalg.norm(ego[:, [0, 2]] - f.state[:2], axis=1).min()))
    assert len(errors) >= 5, f"only {len(errors)} forecasts of the PETS people"
    assert max(errors) < 0.05, errors  # one camera's track: its fused state is that camera's position
    assert any("cam1" in f.sources for fb in forecasts for f in fb.forecasts)
