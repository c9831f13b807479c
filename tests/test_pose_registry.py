"""The pose registry: recovery from rendered views, chaining, persistence, and bad replies over the real bus."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import zenoh

from agent.sim.render import render
from ego.config import PoseRecoveryConfig
from ego.pose.metrics import rotation_error_deg
from ego.pose_recovery import recover_pose
from ego.pose_registry import PoseEntry, PoseRegistry, same_place
from shared.bus import open_session
from shared.config import DEMO_SCENARIO, BusConfig
from shared.errors import ConfigError
from shared.features import extract_features
from shared.geometry import euler_to_matrix
from shared.recording import read_records
from shared.scenario import Scenario, SimCamera, load_scenario, relative_pose
from shared.wire import Features, Intrinsics, PoseEstimate, decode
from tests.daemons import Site, health_when, wait_until


def features_of(sc: Scenario, cam: SimCamera) -> Features:
    img, depth, _ = render(sc, cam)
    k = cam.intrinsics
    return extract_features(img, Intrinsics(k.fx, k.fy, k.cx, k.cy), depth)


@pytest.fixture(scope="module")
def three_cameras() -> tuple[Scenario, dict[str, Features]]:
    """The demo scene plus cam3, which shares a view with cam1 but not with the ego camera cam2."""
    sc = load_scenario(DEMO_SCENARIO)
    sc = replace(sc, cameras=[*sc.cameras, SimCamera("cam3", (0.0, -4.0, 1.5), yaw_deg=40.0)])
    return sc, {c.name: features_of(sc, c) for c in sc.cameras}


def test_recovered_pose_matches_the_scenario(three_cameras: tuple[Scenario, dict[str, Features]]) -> None:
    sc, feats = three_cameras
    reg = PoseRegistry("cam2")
    o = recover_pose(reg, "cam1", feats, PoseRecoveryConfig())
    assert o.accepted and o.entry is not None and o.entry.source == "estimated"
    R, t = relative_pose(sc.camera("cam2"), sc.camera("cam1"))
    assert rotation_error_deg(o.entry.R, R) < 0.5
    assert np.linalg.norm(o.entry.t - t) < 0.05


def test_camera_without_shared_view_is_chained(three_cameras: tuple[Scenario, dict[str, Features]]) -> None:
    sc, feats = three_cameras
    reg = PoseRegistry("cam2")
    cfg = PoseRecoveryConfig()
    assert not recover_pose(reg, "cam3", feats, cfg).accepted  # nothing known yet to chain through
    o1 = recover_pose(reg, "cam1", feats, cfg)
    assert o1.entry is not None
    reg.set("cam1", o1.entry, persist=False)
    o3 = recover_pose(reg, "cam3", feats, cfg)
    assert o3.accepted and o3.entry is not None and o3.entry.source == "chained" and o3.entry.via == "cam1"
    R, t = relative_pose(sc.camera("cam2"), sc.camera("cam3"))
    assert rotation_error_deg(o3.entry.R, R) < 1.0
    assert np.linalg.norm(o3.entry.t - t) < 0.1


def test_the_ego_cameras_own_features_relabelled_are_refused_as_suspect(
        three_cameras: tuple[Scenario, dict[str, Features]]) -> None:
    """Pose poisoning: an impostor serves the ego camera's features as cam1's. The estimate would be perfect
    (1349 inliers, residual ~1e-14 px, identity): refused, directly and as a link of a chain."""
    _, feats = three_cameras
    cfg = PoseRecoveryConfig()
    ego = feats["cam2"]
    relabelled = replace(ego, sender="cam1")
    o = recover_pose(PoseRegistry("cam2"), "cam1", {"cam2": ego, "cam1": relabelled}, cfg)
    assert not o.accepted and o.entry is None and o.reason == "suspect_identical_features"
    # one descriptor changed: no longer identical, but the estimate matches to 1e-14 px
    desc = ego.descriptors.copy()
    desc[0] ^= 0xFF
    o = recover_pose(PoseRegistry("cam2"), "cam1", {"cam2": ego, "cam1": replace(ego, descriptors=desc)}, cfg)
    assert not o.accepted and o.reason == "suspect_zero_residual", o.reason
    # cam3 cannot be chained through a known cam1 with cam1's own view relabelled as cam3's
    reg = PoseRegistry("cam2")
    first = recover_pose(reg, "cam1", feats, cfg)
    assert first.entry is not None and first.accepted  # the real pair still passes
    reg.set("cam1", first.entry, persist=False)
    o = recover_pose(reg, "cam3", {"cam2": ego, "cam1": feats["cam1"], "cam3": replace(feats["cam1"], sender="cam3")}, cfg)
    assert not o.accepted and o.entry is None and o.reason == "suspect_same_place"  # cam1's place, cam1's view


def test_a_pose_at_the_ego_cameras_own_place_is_suspect() -> None:
    assert same_place(np.eye(3), np.zeros(3)) and same_place(euler_to_matrix([0.0, 0.05, 0.0]), np.full(3, 0.004))
    assert not same_place(np.eye(3), np.array([0.02, 0.0, 0.0]))  # 2 cm apart: two cameras
    assert not same_place(euler_to_matrix([0.0, 0.0, 0.5]), np.zeros(3))  # same centre, turned: a rig


def test_a_stored_pose_at_the_ego_cameras_place_is_not_loaded(tmp_path: Path) -> None:
    # the state file an impostor's identity pose left behind: the next run estimates cam1 again
    path = tmp_path / "reg.json"
    first = PoseRegistry("cam2", path)
    first.set("cam1", PoseEntry(np.eye(3), np.zeros(3), "estimated", 0.0, 0.0, 1349))
    first.set("cam3", PoseEntry(np.eye(3), np.array([1.0, 0.0, 0.0]), "estimated"))
    assert set(json.loads(path.read_text())["poses"]) == {"cam1", "cam3"}
    again = PoseRegistry("cam2", path)
    assert again.load() == 1 and again.get("cam1") is None and again.get("cam3") is not None


def test_state_file_round_trip_and_configured_wins(tmp_path: Path) -> None:
    path = tmp_path / "reg.json"
    reg = PoseRegistry("cam2", path)
    R = euler_to_matrix([1.0, 2.0, 30.0])
    reg.set("cam1", PoseEntry(R, np.array([1.0, 0.0, 0.5]), "estimated", 0.1, 0.01, 40, 0.8, 123.0))
    assert path.exists() and not path.with_suffix(".json.tmp").exists()
    again = PoseRegistry("cam2", path)
    assert again.load() == 1
    e = again.get("cam1")
    assert e is not None and e.source == "stored" and e.inliers == 40
    np.testing.assert_array_equal(e.R, R)  # JSON keeps full float precision
    # a configured pose is never replaced by an estimate
    again.set("cam1", PoseEntry(np.eye(3), np.zeros(3), "configured"), persist=False)
    assert not again.set("cam1", PoseEntry(R, np.zeros(3), "estimated"))
    assert again.get("cam1").source == "configured"  # type: ignore[union-attr]


@pytest.mark.parametrize(
    "content, match",
    [
        ("{not json", "not readable JSON"),
        ('{"schema": "other"}', "expected a coop.pose_registry/1"),
        ('{"schema": "coop.pose_registry/1", "ego_camera": "cam9", "poses": {}}', "ego camera 'cam9'"),
        ('{"schema": "coop.pose_registry/1", "ego_camera": "cam2", "poses": {"cam1": {"R": [2,0,0,0,1,0,0,0,1], "t": [0,0,0]}}}',
         "poses.cam1: not a rigid transform"),
    ],
)
def test_damaged_state_file_is_a_clear_error(tmp_path: Path, content: str, match: str) -> None:
    path = tmp_path / "reg.json"
    path.write_text(content)
    with pytest.raises(ConfigError, match=match):
        PoseRegistry("cam2", path).load()


def poses_in(path: Path) -> list[PoseEstimate]:
    return [decode(r.data, PoseEstimate) for r in read_records(path) if r.topic.endswith("/poses")]


@pytest.mark.slow
def test_ego_recovers_then_restarts_from_its_state_file(free_port: Callable[[], int], tmp_path: Path) -> None:
    sc = load_scenario(DEMO_SCENARIO)
    R_true, t_true = relative_pose(sc.camera("cam2"), sc.camera("cam1"))
    site = Site(free_port(), tmp_path / "run1", speed=2.0)
    (tmp_path / "run1").mkdir()
    site.record_dir.joinpath("state").mkdir()
    site.start_ego()
    site.start_agent("cam1")
    site.start_agent("cam2")
    with open_session(BusConfig(connect=[site.endpoint])) as s:  # (the pose is published before it is counted)
        h = health_when(s, lambda h: h.counters.get("pose_accepted_cam1", 0) >= 1, 60.0)
    assert site.stop()["ego"] == 0
    assert h is not None and h.counters.get("pose_accepted_cam1") == 1, h
    (rec,) = site.recordings()
    est = [p for p in poses_in(rec) if p.camera == "cam1"]
    assert est and est[-1].source == "estimated"
    assert rotation_error_deg(est[-1].R, R_true) < 0.5 and np.linalg.norm(est[-1].t - t_true) < 0.05
    state = site.record_dir / "state"
    # second run: same state dir, and cam1 is not even running: the pose comes from the file
    site2 = Site(free_port(), tmp_path / "run2", speed=2.0)
    (tmp_path / "run2").mkdir()
    site2.start_ego("--state-dir", str(state))
    site2.start_agent("cam2")
    with open_session(BusConfig(connect=[site2.endpoint])) as s:  # the poses go out at the first tick
        h = health_when(s, lambda h: h.counters.get("ticks", 0) >= 2 and "cam2" in h.staleness_s, 30.0)
    assert site2.stop()["ego"] == 0
    assert h is not None and not [k for k in h.counters if k.startswith("pose_")], h
    (rec2,) = site2.recordings()
    stored = [p for p in poses_in(rec2) if p.camera == "cam1"]
    assert stored and stored[0].source == "stored"
    np.testing.assert_allclose(stored[0].R, est[-1].R, atol=1e-9)
    assert json.loads((state / "pose_registry-ego1.json").read_text())["poses"]["cam1"]["source"] == "estimated"


@pytest.mark.slow
def test_malformed_features_reply_is_refused_without_harm(free_port: Callable[[], int], tmp_path: Path) -> None:
    site = Site(free_port(), tmp_path, speed=2.0)
    site.start_ego()
    try:
        with open_session(BusConfig(connect=[site.endpoint])) as s:
            # a fake cam1: alive, but its features are garbage
            key = "coop/demo/cam1/features"
            q = s.declare_queryable(key, lambda query: query.reply(key, b"\x00garbage" * 10))
            tok = s.liveliness().declare_token("coop/demo/cam1/alive")
            site.start_agent("cam2")
            h = health_when(s, lambda h: any(k.startswith("pose_refused_features_") for k in h.counters), 30.0)
            assert site.procs["ego"].poll() is None, site.log("ego")
            tok.undeclare()
            q.undeclare()
        assert h is not None
        refused = {k: v for k, v in h.counters.items() if k.startswith("pose_refused_features_")}
        assert refused and not any(k.startswith("pose_accepted") for k in h.counters), h.counters
    finally:
        assert site.stop()["ego"] == 0


@pytest.mark.slow
def test_impostor_with_the_ego_cameras_features_poisons_no_pose(free_port: Callable[[], int], tmp_path: Path) -> None:
    """The attack of issue 15 on real processes: the ego's state file holds a wrong pose of cam1 (20 deg off);
    an impostor declares cam1's token and serves the ego camera's (cam2's) features relabelled as cam1's.
    The ego refuses the impostor's estimate as suspect and keeps using nothing it gave; when the real cam1
    joins, the stored pose is checked against what cam1 shows, found wrong and replaced."""
    from shared.wire import decode_features, encode_features

    sc = load_scenario(DEMO_SCENARIO)
    R_true, t_true = relative_pose(sc.camera("cam2"), sc.camera("cam1"))
    state = tmp_path / "state"
    PoseRegistry("cam2", state / "pose_registry-ego1.json").set(
        "cam1", PoseEntry(euler_to_matrix([0.0, 20.0, 0.0]) @ R_true, t_true, "estimated", 0.1, 0.01, 40))
    site = Site(free_port(), tmp_path, speed=2.0)
    site.start_ego("--state-dir", str(state))
    cam2_ep = f"tcp/127.0.0.1:{free_port()}"  # peers do not forward for each other: the impostor dials cam2 too
    site.start_agent("cam2", "--listen", cam2_ep)
    try:
        with open_session(BusConfig(connect=[site.endpoint, cam2_ep])) as s:
            ego_view = wait_until(lambda: [r.ok.payload.to_bytes() for r in s.get("coop/demo/cam2/features",
                                                                                  timeout=2.0) if r.ok], 30.0,
                                  "cam2's features")
            forged = encode_features(replace(decode_features(ego_view[0]), sender="cam1"))
            key = "coop/demo/cam1/features"
            q = s.declare_queryable(key, lambda query: query.reply(key, forged))
            tok = s.liveliness().declare_token("coop/demo/cam1/alive")
            h = health_when(s, lambda h: h.counters.get("pose_check_refused_suspect_identical_features", 0) >= 1, 30.0)
            assert h is not None and h.counters.get("pose_check_refused_suspect_identical_features", 0) >= 1, h
            assert not [k for k in h.counters if k.startswith(("pose_accepted", "pose_stored_replaced"))], h.counters
            tok.undeclare()
            q.undeclare()
            site.start_agent("cam1")
            h = health_when(s, lambda h: h.counters.get("pose_stored_replaced_cam1", 0) >= 1, 60.0)
            assert h is not None and h.counters.get("pose_stored_replaced_cam1") == 1, (h, site.log("ego")[-2000:])
            poses = [decode(r.ok.payload.to_bytes(), PoseEstimate) for r in s.get(
                "coop/demo/ego/ego1/poses", timeout=2.0, consolidation=zenoh.ConsolidationMode.NONE) if r.ok]
    finally:
        assert site.stop()["ego"] == 0
    (cam1,) = [p for p in poses if p.camera == "cam1"]
    print(f"\nimpostor: {h.counters.get('pose_check_refused_suspect_identical_features')} estimates refused as "
          f"suspect; the real cam1's pose {rotation_error_deg(cam1.R, R_true):.2f} deg and "
          f"{np.linalg.norm(cam1.t - t_true) * 1e3:.0f} mm from the truth, {cam1.inliers} inliers")
    assert cam1.source == "estimated" and rotation_error_deg(cam1.R, R_true) < 0.5, cam1
    assert np.linalg.norm(cam1.t - t_true) < 0.05
    assert re.search(r"stored pose of cam1 disagrees with what it shows now \((19|20|21)\.\d deg", site.log("ego"))
