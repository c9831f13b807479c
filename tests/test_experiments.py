"""`coop experiments --quick` end to end (real `coop simulate` subprocesses, MCAP files, the EgoPipeline and the
shipped forecaster), and `coop simulate` itself."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from ego.experiments.sim_recording import load_sim_run
from ego.training.metrics import NOMINAL_2SIGMA
from shared.recording import read_records

pytestmark = pytest.mark.slow


def coop(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "shared.cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def quick(eth_ucy_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("experiments")
    proc = coop("experiments", "--quick", "--out", str(out), "--eth-ucy", str(eth_ucy_dir), "--seed", "1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, json.loads((out / "results.json").read_text())


def test_report_json_csv_and_figures_are_written(quick: tuple[Path, dict[str, Any]]) -> None:
    out, r = quick
    report = (out / "report.md").read_text()
    summary = report.split("## Setup")[0]
    for part in ("Q1", "Q2", "Q3", "Q4", "Q5"):
        assert f"**{part}" in summary
    assert "0.23" in summary  # compared with the paper
    for name in ("q1_transform", "q1_steps", "q2_per_step", "q3_ade", "q3_coverage", "q4_occlusion", "q5_cooperation"):
        lines = (out / f"{name}.csv").read_text().splitlines()
        assert len(lines) >= 2, name
    figures = re.findall(r"\(figures/([^)]+\.png)\)", report)
    assert len(figures) >= 10
    for f in figures:
        assert (out / "figures" / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f
    assert r["config"]["quick"] is True and r["runtime"]["total_s"] > 0
    # the recordings are real coop simulate output, readable on the ego side
    run = load_sim_run(r["recordings"]["occlusion-partial"])
    assert set(run.cameras) == {"cam1", "cam2"} and run.camera("cam2").features


def test_q1_transformed_tracks(quick: tuple[Path, dict[str, Any]]) -> None:
    placements = quick[1]["q1_q2_q3"]["placements"]
    assert len(placements) == 2
    for p in placements:
        assert p["pose"]["status"] == "ok", p["pose"]
        assert p["pose"]["rotation_error_deg"] < 1.0
        assert p["pedestrians"] == 5
        # true pose: only detection and tracking error remain. The trackers' own covariances predict its RMS;
        # by Jensen the mean distance is at most that RMS if those covariances are honest.
        assert p["true_pose_vs_own"]["mean_m"] <= p["noise_model_rms_m"]
        assert p["recovered_vs_own"]["within_1m"] >= 0.95  # the paper's claim
        assert p["recovered_vs_own"]["mean_m"] < 0.3


def test_q2_kl_and_entropy(quick: tuple[Path, dict[str, Any]]) -> None:
    q2 = quick[1]["q1_q2_q3"]["q2"]
    assert q2["pairs"] >= 20
    assert q2["kl_identical_inputs_max"] < 1e-9  # identical inputs, identical Gaussians
    assert all(k >= -1e-9 for k in q2["kl_mean"])
    h = q2["entropy_mean"]
    assert all(b > a for a, b in zip(h, h[1:]))  # uncertainty grows with the horizon
    assert len(q2["kl_mean"]) == 12
    # the forecast jump of the own-view forecasts, with the default (Kalman-smoothed) observed windows
    jump = q2["jump"]
    assert q2["window"] == "kalman" and jump["pairs"] >= 20 and len(jump["horizons"]) == 12
    far = jump["horizons"][-1]["jump_m"]
    assert 0 < far["median"] <= far["p90"] <= far["max"]
    assert "**Forecast jump** (observed window: kalman)" in (quick[0] / "report.md").read_text()


def test_q3_noise_and_propagation(quick: tuple[Path, dict[str, Any]]) -> None:
    q = quick[1]["q1_q2_q3"]
    for sweep in q["q3_ade"]:
        assert sweep["ade_mean_m"][-1] > 2 * sweep["ade_mean_m"][0], sweep["kind"]
    rot = next(c for c in q["q3_coverage"] if c["kind"] == "rotation")
    assert rot["levels"][0] == 0.0
    # at the largest rotation noise, propagating the pose uncertainty keeps coverage nearer nominal
    assert abs(rot["cov2_with"][-1] - NOMINAL_2SIGMA) < abs(rot["cov2_without"][-1] - NOMINAL_2SIGMA)
    assert rot["state_cov2_with"][-1] > rot["state_cov2_without"][-1] + 0.3
    assert rot["cov2_without"][-1] < rot["cov2_without"][0]  # without it, noise costs coverage


def test_q4_occlusion_scenarios(quick: tuple[Path, dict[str, Any]]) -> None:
    for name, res in quick[1]["q4"].items():
        coop_, alone = res["cooperative"], res["ego_alone"]
        assert coop_["forecast_at_instant"] == coop_["pedestrians"] == 5, name
        # the ego cannot have 8 consecutive own samples 3.2 s after the pedestrian appears in either case
        assert alone["forecast_at_instant"] == 0, name
        assert alone["first_forecast_T_s_mean"] > coop_["first_forecast_T_s_mean"]
        assert 0.0 < coop_["at_instant"]["in_2sigma"] <= 1.0


def test_q5_cooperation_forecasts_what_others_track(quick: tuple[Path, dict[str, Any]]) -> None:
    lay = quick[1]["q5"]["layouts"][0]
    a, c = lay["ego_alone"]["hidden_tracked_by_other"], lay["cooperative"]["hidden_tracked_by_other"]
    assert a["samples"] == c["samples"] > 0
    assert c["share_with_forecast"] >= 0.8
    assert c["share_with_forecast"] > a["share_with_forecast"]


def test_pose_from_pedestrians_section(quick: tuple[Path, dict[str, Any]]) -> None:
    out, r = quick
    worlds = r["tracks_pose"]["worlds"]
    assert [w["name"] for w in worlds] == ["opposite", "corner"]
    assert [round(w["true_rotation_deg"]) for w in worlds] == [180, 90]
    for w in worlds:
        steady = [x for x in w["runs"] if not x["turn_deg"]]
        turned = [x for x in w["runs"] if x["turn_deg"]]
        assert len(steady) == 1 and {x["turn_deg"] for x in turned} == {5.0, 10.0}
        for x in w["runs"]:
            assert x["first_accept_s"] is not None, (w["name"], x["turn_deg"])
            assert x["false_alarms_before_turn"] == 0  # false_alarm_rate 1e-4 per tick over ~100 ticks
        for x in turned:
            assert x["time_to_notice_s"] is not None and x["time_to_reaccept_s"] is not None, (w["name"], x["turn_deg"])
            assert x["reference_flagged_s"] is not None  # the pre-turn pose, given as the reference, is flagged
            assert x["reaccepted_nees"] <= 22.46  # the new pose within chi-square(6) at 99.9 % of the new truth
            assert x["b_tracks_at_turn"] is not None  # B really turned in the recording (its own), not offline
        # each turn is its own recording: B's tracks follow the turn, so 5 and 10 degrees see different tracks
        assert len({(x["tracks_per_tick_b"], x["max_tracks_b"], x["time_to_notice_s"]) for x in turned}) == len(turned)
    report = (out / "report.md").read_text()
    assert "**Pose from pedestrians**" in report.split("## Setup")[0] and "(figures/tracks_pose.png)" in report
    assert len((out / "tracks_pose.csv").read_text().splitlines()) == 1 + sum(len(w["runs"]) for w in worlds)


def test_simulate_is_repeatable_and_writes_every_channel(tmp_path: Path) -> None:
    runs = []
    for i in range(2):
        out = tmp_path / f"r{i}.mcap"
        proc = coop("simulate", "--duration", "4", "--seed", "3", "--out", str(out), "--occlusion", "cam2:0:2")
        assert proc.returncode == 0, proc.stderr
        runs.append([(r.topic, r.log_time_ns, re.sub(rb'"sent_at":[0-9.e+-]+', b"", r.data)) for r in read_records(out)])
    assert runs[0] == runs[1]
    topics = {t for t, _, _ in runs[0]}
    assert topics == {f"coop/demo/{c}/{leaf}" for c in ("cam1", "cam2") for leaf in ("tracks", "features", "truth")}
    run = load_sim_run(tmp_path / "r0.mcap")
    # the occlusion window: cam2 sees nobody in the first 2 s of each walker (present from t = 0)
    early = [p for k, peds in run.camera("cam2").truth.items() if k * 0.4 < 2.0 for p in peds.values()]
    assert early and not any(p.visible for p in early)
    assert all(not b.tracks for k, b in run.camera("cam2").batches.items() if k * 0.4 < 2.0)


def test_cli_errors_name_the_problem(tmp_path: Path) -> None:
    proc = coop("simulate", "--out", str(tmp_path / "x.mcap"), "--occlusion", "cam2-1-3")
    assert proc.returncode == 2 and "CAMERA:START:END" in proc.stderr
    proc = coop("simulate", "--out", str(tmp_path / "x.mcap"), "--occlusion", "cam9:0:1")
    assert proc.returncode == 2 and "cam9" in proc.stderr
    proc = coop("experiments", "--out", str(tmp_path / "e"), "--eth-ucy", str(tmp_path / "nowhere"))
    assert proc.returncode == 2 and "--eth-ucy" in proc.stderr
