"""Poses from co-observed pedestrians in a real coop-ego with real simulated agents on loopback (3x clock):
configs/square_scenario.yaml, two cameras 90 degrees apart on two sides of an empty square, nothing shared but
the walkers (pose recovery from features stays on and is refused: no common background).

(a) the ego places `east` from the tracks (registry source `tracks`) within 3 of its stated sigmas of the
    scenario's truth, forecasts with east's pedestrians, persists the pose and loads it on restart (`stored`);
    a stored pose off by 6 degrees is found disagreeing and replaced;
(b) east turned 10 degrees mid-run: noticed, its tracks withheld (and the health status says so), a new pose
    accepted close to the new truth; the replay of that run's recording is byte-identical to live;
(c) a configured pose off by 6 degrees is kept (configured poses are never replaced) and flagged disagreeing.

Each prints its figures (sim seconds: ticks x 0.4 s)."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from ego.pose.metrics import rotation_error_deg
from shared import keys
from shared.bus import open_session
from shared.config import BusConfig
from shared.geometry import euler_to_matrix, matrix_to_euler
from shared.recording import read_records
from shared.scenario import load_scenario, relative_pose
from shared.timegrid import STEP_S
from shared.wire import ForecastBatch, Health, PoseEstimate, TrackBatch, decode
from tests.daemons import Site, health_when, replay_forecasts

ROOT = Path(__file__).resolve().parents[1]
SQUARE = ROOT / "configs" / "square_scenario.yaml"
EGO = ROOT / "configs" / "ego-square.yaml"
SPEED = 3.0


def start(site: Site, scenario: Path, *ego: str) -> None:
    site.record_dir.mkdir(parents=True, exist_ok=True)
    site.start_ego("--config", str(ego[0]) if ego else str(EGO), *ego[1:])
    for cam in ("south", "east"):
        site.start_agent(cam, "--scenario", str(scenario))


def records(site: Site) -> list[tuple[str, bytes]]:
    (rec,) = site.recordings()
    return [(r.topic, r.data) for r in read_records(rec)]


def poses_of(recs: list[tuple[str, bytes]], camera: str = "east") -> list[PoseEstimate]:
    return [p for p in (decode(d, PoseEstimate) for t, d in recs if t == keys.poses("demo", "ego1")) if p.camera == camera]


def first_batch_tick(recs: list[tuple[str, bytes]], camera: str = "east") -> int:
    return min(decode(d, TrackBatch).header.tick for t, d in recs if t == keys.tracks("demo", camera))


def errors(p: PoseEstimate, R: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    return rotation_error_deg(p.R, R), float(np.linalg.norm(p.t - t))


def within_3_sigma(p: PoseEstimate, R: np.ndarray, t: np.ndarray) -> bool:
    rot, trans = errors(p, R, t)
    return rot <= 3 * p.rot_std_deg and trans <= 3 * p.trans_std_m


def east_in_forecasts(recs: list[tuple[str, bytes]], after_tick: int = 0) -> int:
    return sum("east" in f.sources for t, d in recs if t == keys.forecasts("demo", "ego1")
               for f in decode(d, ForecastBatch).forecasts if f.obs_tick > after_tick)


def off_by(R: np.ndarray, yaw_deg: float) -> np.ndarray:
    """R followed by a turn of `yaw_deg` about the camera's vertical (its y axis)."""
    return euler_to_matrix([0.0, yaw_deg, 0.0]) @ R


@pytest.mark.slow
def test_a_camera_without_shared_background_is_placed_by_the_pedestrians(free_port: Callable[[], int],
                                                                         tmp_path: Path) -> None:
    sc = load_scenario(SQUARE)
    R_true, t_true = relative_pose(sc.camera("south"), sc.camera("east"))
    site = Site(free_port(), tmp_path / "run1", speed=SPEED)
    start(site, SQUARE)
    with open_session(BusConfig(connect=[site.endpoint])) as s:
        placed = health_when(s, lambda h: h.counters.get("pose_tracks_accepted_east", 0) >= 1, 60.0)
        assert placed is not None and placed.counters.get("pose_tracks_accepted_east", 0) >= 1, placed
        h = health_when(s, lambda h: h.header.tick > placed.header.tick + 25, 30.0)  # 10 s more with east placed
    codes = site.stop()
    assert codes["ego"] == 0, site.log("ego")[-3000:]
    assert h is not None and h.counters.get("pose_tracks_accepted_east", 0) >= 1, h
    assert not any(k.startswith("pose_accepted_east") for k in h.counters), h  # features gave no pose
    recs = records(site)
    mine = [p for p in poses_of(recs) if p.source == "tracks"]
    assert mine, "no tracks pose published"
    first, last = mine[0], mine[-1]
    print(f"\n(a) first tracks pose {(first.header.tick - first_batch_tick(recs)) * STEP_S:.1f} s after east's first "
          f"batch: error {errors(first, R_true, t_true)[0]:.3f} deg / {errors(first, R_true, t_true)[1]:.3f} m, sigma "
          f"{first.rot_std_deg:.3f} deg / {first.trans_std_m:.3f} m; last: error {errors(last, R_true, t_true)[0]:.3f} "
          f"deg / {errors(last, R_true, t_true)[1]:.3f} m, sigma {last.rot_std_deg:.3f} deg / {last.trans_std_m:.3f} m")
    assert within_3_sigma(first, R_true, t_true) and within_3_sigma(last, R_true, t_true)
    assert first.rot_std_deg <= 1.0 and first.trans_std_m <= 0.15  # the estimator's acceptance bounds
    assert east_in_forecasts(recs, first.header.tick) > 0  # forecasts use east's pedestrians
    state = site.record_dir / "state" / "pose_registry-ego1.json"
    saved = json.loads(state.read_text())["poses"]["east"]
    assert saved["source"] == "tracks"
    np.testing.assert_allclose(np.reshape(saved["R"], (3, 3)), last.R, atol=1e-9)

    # restart on the same state, the stored pose turned 6 degrees: loaded as stored, found wrong, replaced
    wrong = off_by(np.reshape(saved["R"], (3, 3)), 6.0)
    state.write_text(json.dumps({**json.loads(state.read_text()),
                                 "poses": {"east": {**saved, "R": wrong.reshape(9).tolist()}}}))
    site2 = Site(free_port(), tmp_path / "run2", speed=SPEED)
    start(site2, SQUARE, str(EGO), "--state-dir", str(state.parent))
    with open_session(BusConfig(connect=[site2.endpoint])) as s:
        h2 = health_when(s, lambda h: h.counters.get("pose_tracks_replaced_east", 0) >= 1, 60.0)
    assert site2.stop()["ego"] == 0, site2.log("ego")[-3000:]
    assert h2 is not None and h2.counters.get("pose_tracks_disagree_east", 0) >= 1, h2
    recs2 = records(site2)
    seen = poses_of(recs2)
    assert seen[0].source == "stored"
    np.testing.assert_allclose(seen[0].R, wrong, atol=1e-9)  # the state file's pose, loaded
    new = [p for p in seen if p.source == "tracks"]
    assert new and within_3_sigma(new[-1], R_true, t_true), new[-1:]
    print(f"(a) restart: stored pose 6 deg off replaced {(new[0].header.tick - first_batch_tick(recs2)) * STEP_S:.1f} s "
          f"after east's first batch; error {errors(new[-1], R_true, t_true)[0]:.3f} deg")


TURN_AT_S = 45.0


@pytest.mark.slow
def test_a_turned_camera_is_noticed_withheld_and_placed_again_and_replay_matches(free_port: Callable[[], int],
                                                                                tmp_path: Path) -> None:
    tmp_path.joinpath("run").mkdir()
    scenario = tmp_path / "run" / "scenario.yaml"
    scenario.write_text(SQUARE.read_text().replace(
        "    yaw_deg: 180.0\n", f"    yaw_deg: 180.0\n    turn: {{at_s: {TURN_AT_S}, yaw_deg: 10.0}}\n"))
    sc = load_scenario(scenario)
    R_old, t_old = relative_pose(sc.camera("south"), sc.camera("east"))
    R_new, t_new = relative_pose(sc.camera("south"), sc.camera("east").at(TURN_AT_S))
    site = Site(free_port(), tmp_path / "run", speed=SPEED)
    start(site, scenario)
    with open_session(BusConfig(connect=[site.endpoint])) as s:
        back = health_when(s, lambda h: h.counters.get("pose_tracks_accepted_east", 0) >= 2
                           and "withheld" not in h.status, 90.0)
        after = health_when(s, lambda h: back is not None and h.header.tick > back.header.tick + 10, 20.0)
    codes = site.stop()
    assert codes["ego"] == 0, site.log("ego")[-3000:]
    recs = records(site)
    # the ego publishes its health at once when a camera is withheld (or used again), besides every 5th tick
    healths = [decode(d, Health) for t, d in recs if t == keys.health("demo", "ego1")]
    assert any("pose changed, tracks withheld: east" in h.status for h in healths), {h.status for h in healths}
    assert back is not None and back.counters.get("pose_tracks_accepted_east", 0) >= 2, back
    assert back.counters.get("pose_tracks_changed_east") == 1 and back.counters.get("tracks_withheld_east", 0) > 0
    assert after is not None
    epoch_tick = site.epoch / STEP_S
    tracks = [p for p in poses_of(recs) if p.source == "tracks"]
    changed_at = int(re.search(r"tick (\d+): pose of east no longer fits", site.log("ego")).group(1))  # type: ignore[union-attr]
    assert changed_at - epoch_tick >= TURN_AT_S / STEP_S  # noticed after the turn, not before
    before = [p for p in tracks if p.header.tick - epoch_tick < TURN_AT_S / STEP_S]
    again = [p for p in tracks if p.header.tick > changed_at]
    assert before and within_3_sigma(before[-1], R_old, t_old), before[-1:]
    assert again and within_3_sigma(again[-1], R_new, t_new), again[-1:]
    assert errors(again[-1], R_old, t_old)[0] > 5.0  # not the old pose back
    noticed = min(h.header.tick for h in healths if "pose changed, tracks withheld: east" in h.status)
    print(f"\n(b) turn at {TURN_AT_S} s: noticed at {(changed_at - epoch_tick) * STEP_S:.1f} s (in the published health "
          f"at {(noticed - epoch_tick) * STEP_S:.1f} s), new pose at {(again[0].header.tick - epoch_tick) * STEP_S:.1f} s; "
          f"error vs new truth {errors(again[0], R_new, t_new)[0]:.3f} deg / {errors(again[0], R_new, t_new)[1]:.3f} m "
          f"(sigma {again[0].rot_std_deg:.3f} / {again[0].trans_std_m:.3f}), last {errors(again[-1], R_new, t_new)[0]:.3f} "
          f"deg; tracks withheld in {back.counters['tracks_withheld_east']} ticks")
    # no forecast of the withheld ticks is built on east's observations
    withheld_ticks = set(range(changed_at, again[0].header.tick))
    assert withheld_ticks
    used = [f for t, d in recs if t == keys.forecasts("demo", "ego1") for f in decode(d, ForecastBatch).forecasts
            if f.obs_tick in withheld_ticks and "east" in f.sources]
    assert not used, used[:3]
    assert east_in_forecasts(recs, again[0].header.tick) > 0
    # (d) the replay of the recording reproduces every live forecast byte for byte (but sent_at)
    (recording,) = site.recordings()
    live, replayed = replay_forecasts(recording, tmp_path / "replayed.mcap", 120, "--config", str(EGO))
    assert len(live) > 100 and len(replayed) == len(live)
    diff = [i for i, (a, b) in enumerate(zip(live, replayed)) if a != b]
    assert not diff, f"{len(diff)} of {len(live)} ticks differ, the first at {diff[0]}"


@pytest.mark.slow
def test_a_configured_pose_off_by_degrees_is_flagged(free_port: Callable[[], int], tmp_path: Path) -> None:
    sc = load_scenario(SQUARE)
    R_true, t_true = relative_pose(sc.camera("south"), sc.camera("east"))
    rpy = matrix_to_euler(off_by(R_true, 6.0))
    tmp_path.joinpath("run").mkdir()
    ego = tmp_path / "run" / "ego.yaml"
    ego.write_text(EGO.read_text() + f"poses: {{east: {{rpy_deg: {list(map(float, rpy))}, t: {list(map(float, t_true))}}}}}\n")
    site = Site(free_port(), tmp_path / "run", speed=SPEED)
    start(site, SQUARE, str(ego))
    with open_session(BusConfig(connect=[site.endpoint])) as s:
        h = health_when(s, lambda h: "pose disagrees with co-observed pedestrians: east" in h.status, 60.0)
    assert site.stop()["ego"] == 0, site.log("ego")[-3000:]
    assert h is not None and "pose disagrees with co-observed pedestrians: east" in h.status, h
    assert h.counters.get("pose_tracks_disagree_east", 0) >= 1 and not h.counters.get("pose_tracks_replaced_east")
    recs = records(site)
    assert {p.source for p in poses_of(recs)} == {"configured"}  # never replaced
    print(f"\n(c) configured pose 6 deg off flagged {(h.header.tick - first_batch_tick(recs)) * STEP_S:.1f} s after "
          "east's first batch")
