"""The plumbing of poses from co-observed pedestrians (ego/track_pose.py): snapshots of batches, the
registry decisions on an accepted pose, the config section, the health status, the wire's `tracks` source, a
simulated camera turn, and the pipeline feeding its monitors with real batches of a scene seen by two
cameras (no bus: the real-process tests are tests/test_pose_from_tracks_live.py)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agent.sim.sources import SimulatedSource
from ego.bench.track_pose import synthetic_batches
from ego.config import EgoConfig, load_ego_config
from ego.health import health_status
from ego.pose.from_tracks import TrackPose
from ego.pose_registry import PoseEntry, PoseRegistry, registry_from_config, rotation_angle_deg
from ego.track_pose import (
    TrackPoses,
    TrackPoseTick,
    chained_entry,
    disagree,
    entry_of,
    snapshot_of,
    snapshots_of,
)
from shared.errors import ConfigError
from shared.geometry import euler_to_matrix
from shared.scenario import load_scenario, relative_pose, world_to_camera
from shared.wire import Header, PoseEstimate, Track, TrackBatch, decode, encode

ROOT = Path(__file__).resolve().parents[1]
SQUARE = ROOT / "configs" / "square_scenario.yaml"


def batch(sender: str, tick: int, tracks: list[Track], frame: str = "camera") -> TrackBatch:
    return TrackBatch(Header(sender, tick, tick, 0.0), tracks, frame)


def test_snapshot_holds_the_visible_tracks_with_a_default_covariance() -> None:
    cov = np.diag([0.01, 0.02, 0.03])
    b = batch("east", 5, [Track(7, np.array([1.0, 2.0, 3.0]), np.zeros(3), cov, True),
                          Track(9, np.array([4.0, 5.0, 6.0]), np.zeros(3), None, True),
                          Track(11, np.array([7.0, 8.0, 9.0]), np.zeros(3), cov, False)])
    s = snapshot_of(b, 0.3)
    assert s.ids.tolist() == [7, 9] and s.ids.dtype == np.int64
    np.testing.assert_array_equal(s.positions, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(s.covariances[0], cov)
    np.testing.assert_allclose(s.covariances[1], 0.09 * np.eye(3))
    assert len(snapshot_of(batch("east", 5, []), 0.3).ids) == 0



def same_snapshot(a: object, b: object) -> bool:
    """Two TrackSnapshots equal array for array: values to the bit, dtypes and shapes."""
    return all(x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
               for x, y in ((a.ids, b.ids), (a.positions, b.positions), (a.covariances, b.covariances))) \
        and a.clean == b.clean  # type: ignore[attr-defined]


def test_all_cameras_snapshot_at_once_as_each_alone() -> None:
    # snapshots_of sanitizes a tick's cameras in one pass: the same arrays as snapshot_of camera by camera,
    # including repeated ids, non-finite rows, covariances below the floor (that camera's all floored), a
    # camera without visible tracks, one whose tracks are all unusable, and batches off the wire
    rng = np.random.default_rng(3)

    def tracks(n: int, start: int = 0) -> list[Track]:
        return [Track(start + j, rng.normal(size=3) * 5, rng.normal(size=3), np.diag(rng.uniform(0.01, 0.1, 3))
                      if j % 3 else None, bool(j % 5)) for j in range(n)]

    site = {f"cam{k}": batch(f"cam{k}", 5, tracks(20, 100 * k)) for k in range(12)}
    site["cam3"].tracks[4] = Track(site["cam3"].tracks[1].id, np.ones(3), np.zeros(3), None, True)  # repeated id
    site["cam4"].tracks[2].p[1] = np.nan
    site["cam4"].tracks[6].cov = np.full((3, 3), np.inf)
    site["cam5"].tracks[3].cov = np.zeros((3, 3))  # below the floor
    site["cam6"] = batch("cam6", 5, [Track(1, np.ones(3), np.zeros(3), None, False)])  # none visible
    site["cam7"] = batch("cam7", 5, [Track(1, np.array([np.nan, 0.0, 1.0]), np.zeros(3), None, True)])
    site["cam8"] = batch("cam8", 5, [])
    site["cam9"].tracks[1].cov = np.array([[0.1, 0.02, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]])  # not symmetric
    wire = {c: decode(encode(b), TrackBatch) for c, b in site.items() if c not in ("cam3", "cam4", "cam7", "cam9")}
    for batches in (site, wire):
        together = snapshots_of(batches, 0.3)
        assert sorted(together) == sorted(batches)
        for cam, b in batches.items():
            assert same_snapshot(together[cam], snapshot_of(b, 0.3)), cam
    assert len(snapshots_of(site, 0.3)["cam3"].ids) == 15 and len(snapshots_of(site, 0.3)["cam7"].ids) == 0
    # an id beyond what the one pass takes (2^53: sanitized reads ids as floats) sends every camera through
    # snapshot_of: the same result
    site["cam2"].tracks[0] = Track(2**60 + 1, np.ones(3), np.zeros(3), None, True)
    together = snapshots_of(site, 0.3)
    assert all(same_snapshot(together[c], snapshot_of(b, 0.3)) for c, b in site.items())

def ok_pose(yaw_deg: float, t: tuple[float, float, float], sigma_deg: float = 0.5) -> TrackPose:
    return TrackPose("ok", "", "test", euler_to_matrix([0.0, yaw_deg, 0.0]), np.array(t), np.eye(6) * 1e-4,
                     sigma_deg, 0.05, 4, 60, 0.1)


def test_accepted_pose_goes_where_the_precedence_says() -> None:
    """No pose: placed. Stored and agreeing: kept. Stored and disagreeing: replaced. Estimated: kept, but
    replaced after a noticed change. Configured: never replaced."""
    tp = TrackPoses(EgoConfig().pose_from_tracks, "cam2", ["cam1", "cam2"])
    reg = PoseRegistry("cam2")
    new = entry_of(ok_pose(30.0, (1.5, 0.0, 0.4)), 100)
    assert new.source == "tracks" and new.estimated_at == pytest.approx(40.0) and new.inliers == 4
    out = TrackPoseTick()
    tp.accept(100, "cam1", new, reg, out)
    assert reg.get("cam1") is new and out.placed == ["cam1"]
    near = PoseEntry(euler_to_matrix([0.0, 30.3, 0.0]), np.array([1.5, 0.0, 0.42]), "stored", 0.2, 0.05)
    far = PoseEntry(euler_to_matrix([0.0, 36.0, 0.0]), np.array([1.5, 0.0, 0.4]), "stored", 0.2, 0.05)
    assert not disagree(near, new) and disagree(far, new)
    for stored, kept in ((near, True), (far, False)):
        reg.set("cam1", stored, persist=False)
        tp.accept(101, "cam1", new, reg, TrackPoseTick())
        assert (reg.get("cam1") is stored) == kept
    est = replace(far, source="estimated")
    reg.set("cam1", est, persist=False)
    tp.accept(102, "cam1", new, reg, TrackPoseTick())
    assert reg.get("cam1") is est
    tp.changed.add("cam1")
    tp.accept(103, "cam1", new, reg, TrackPoseTick())
    assert reg.get("cam1") is new and "cam1" not in tp.changed and "cam1" in tp.replaced_after_change
    conf = replace(far, source="configured")
    reg.set("cam1", conf, persist=False)
    tp.changed.add("cam1")
    tp.accept(104, "cam1", new, reg, TrackPoseTick())
    assert reg.get("cam1") is conf and "cam1" in tp.changed  # withheld until the configured pose fits again
    assert tp.counters["pose_tracks_replaced_cam1"] == 2 and tp.counters["pose_tracks_verified_cam1"] == 1
    assert tp.counters["pose_tracks_disagree_cam1"] == 1  # the stored pose, found disagreeing
    assert tp.status_parts() == ["pose changed, tracks withheld: cam1"]


def test_chained_pose_composes_and_adds_the_uncertainties() -> None:
    sc = load_scenario(SQUARE)
    south, east = sc.camera("south"), sc.camera("east")
    third = replace(east, name="north", position=(0.0, 6.0, 1.5), yaw_deg=-90.0)
    R_se, t_se = relative_pose(south, east)
    R_en, t_en = relative_pose(east, third)
    inner = PoseEntry(R_se, t_se, "tracks", 0.3, 0.04)
    outer = PoseEntry(R_en, t_en, "tracks", 0.4, 0.03)
    c = chained_entry(outer, inner, "east")
    R_sn, t_sn = relative_pose(south, third)
    assert rotation_angle_deg(c.R @ R_sn.T) < 1e-9 and np.linalg.norm(c.t - t_sn) < 1e-9
    assert c.via == "east" and c.rot_std_deg == pytest.approx(0.5)
    swing = np.linalg.norm(t_en) * math.radians(0.3)
    assert c.trans_std_m == pytest.approx(math.sqrt(0.04**2 + 0.03**2 + swing**2))


def test_health_status_names_withheld_and_disagreeing_cameras() -> None:
    tp = TrackPoses(EgoConfig().pose_from_tracks, "cam2", ["cam1", "cam2"])
    tp.changed.add("cam3")
    tp.disagreeing |= {"cam1", "cam3"}
    status = health_status([], "", [], poses=tp.status_parts())
    assert status == "pose changed, tracks withheld: cam3; pose disagrees with co-observed pedestrians: cam1"
    assert health_status([], "", []) == "ok"


@pytest.mark.parametrize("text, expect", [
    ("pose_from_tracks: {enabled: maybe}", "pose_from_tracks.enabled: expected true or false"),
    ("pose_from_tracks: {default_std_m: 0}", "pose_from_tracks.default_std_m: expected a value >= 0.001, got 0"),
    ("pose_from_tracks: {max_chain_pairs: -1}", "pose_from_tracks.max_chain_pairs: expected a value >= 0, got -1"),
    ("pose_from_tracks: {windows: 3}", "unknown field 'windows'"),
])
def test_config_errors_name_file_field_and_expectation(tmp_path: Path, text: str, expect: str) -> None:
    p = tmp_path / "ego.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_ego_config(p)
    assert str(p) in str(e.value) and expect in str(e.value)


def test_square_configs_load() -> None:
    cfg = load_ego_config(ROOT / "configs" / "ego-square.yaml")
    assert cfg.camera == "south" and cfg.pose_from_tracks.enabled and EgoConfig().pose_from_tracks.enabled
    assert {c.name for c in load_scenario(SQUARE).cameras} == {"south", "east"}


def test_a_tracks_pose_goes_on_the_wire_and_replay_registries_write_no_state(tmp_path: Path) -> None:
    m = PoseEstimate(Header("ego1", 0, 5, 1.0), "cam1", "cam2", euler_to_matrix([0, 30, 0]), np.ones(3), "tracks",
                     True, 0.4, 0.05, 4, 0.1, 2.0)
    assert decode(encode(m), PoseEstimate).source == "tracks"
    cfg = replace(EgoConfig(), state_dir=str(tmp_path))
    reg = registry_from_config(cfg)  # as replay makes it
    reg.set("cam1", PoseEntry(np.eye(3), np.ones(3), "tracks"))
    assert not list(tmp_path.iterdir())
    live = registry_from_config(cfg, load_state=True)
    live.set("cam1", PoseEntry(np.eye(3), np.ones(3), "tracks"))
    assert (tmp_path / "pose_registry-ego1.json").is_file()


def square_with_turn(tmp_path: Path, turn: str) -> Path:
    text = SQUARE.read_text().replace("    yaw_deg: 180.0\n", f"    yaw_deg: 180.0\n    turn: {turn}\n")
    p = tmp_path / "scenario.yaml"
    p.write_text(text)
    return p


def test_a_turned_camera_sees_the_walkers_from_its_new_pose(tmp_path: Path) -> None:
    sc = load_scenario(square_with_turn(tmp_path, "{at_s: 5.0, yaw_deg: 10.0}"))
    cam = sc.camera("east")
    assert cam.turn is not None and cam.at(4.9) is cam and cam.at(5.0).yaw_deg == 190.0 and cam.at(5.0).turn is None
    quiet = replace(cam, miss_prob=0.0, false_positive_rate=0.0, pixel_noise=0.0, depth_noise_a=0.0, depth_noise_b=0.0)
    sc = replace(sc, cameras=[sc.camera("south"), quiet])
    src = SimulatedSource(sc, "east", seed=1, epoch=1000.0)
    from agent.sim.simulator import pedestrian_positions

    for ts, turned in ((4.0, False), (6.0, True)):
        got, _ = src.detections(1000.0 + ts)
        world = np.array([[*xy, sc.target_height_m] for xy in pedestrian_positions(sc, ts).values()])
        truth = world_to_camera(quiet.at(ts), world)
        other = world_to_camera(quiet.at(0.0 if turned else 10.0), world)
        assert len(got) > 0
        d = np.linalg.norm(got[:, None] - truth[None], axis=2).min(axis=1)
        d_other = np.linalg.norm(got[:, None] - other[None], axis=2).min(axis=1)
        assert d.max() < 1e-6 < 0.1 < d_other.min()


@pytest.mark.parametrize("turn, expect", [
    ("{at_s: -1, yaw_deg: 10}", "turn.at_s: expected a value >= 0.0, got -1"),
    ("{at_s: 5, yaw_deg: 200}", "turn.yaw_deg: expected a value <= 180.0, got 200"),
    ("{at_s: 5, pitch_down_deg: 95}", "turn.pitch_down_deg: expected a value <= 89.0, got 95"),
    ("{at_s: 5, roll: 3}", "unknown field 'roll'"),
])
def test_turn_errors_name_file_and_field(tmp_path: Path, turn: str, expect: str) -> None:
    p = square_with_turn(tmp_path, turn)
    with pytest.raises(ConfigError) as e:
        load_scenario(p)
    assert str(p) in str(e.value) and expect in str(e.value), str(e.value)


def test_a_camera_that_shares_no_pedestrian_with_the_ego_is_chained_through_one_that_does() -> None:
    """cam002 sees none of the ego's (cam000) pedestrians, cam001 sees them all: cam001 is placed directly,
    cam002 through cam001, both near the truth; the chain pair is dropped once cam002 has its pose."""
    names, ticks, truth = synthetic_batches(3, 12, 120, seed=3, seen={0: range(6), 2: range(6, 12)})
    cfg = replace(EgoConfig(), camera=names[0], agents=names)
    tp = TrackPoses(cfg.pose_from_tracks, names[0], names)
    reg = PoseRegistry(names[0])
    for batches in ticks:
        tp.step(batches[names[0]].header.tick, batches, reg)
    direct, chained = reg.get("cam001"), reg.get("cam002")
    assert direct is not None and chained is not None, dict(tp.counters)
    assert (direct.source, direct.via, chained.source, chained.via) == ("tracks", "", "tracks", "cam001")
    for e, (R, t) in ((direct, truth[1]), (chained, truth[2])):
        assert rotation_angle_deg(e.R @ R.T) <= 3 * e.rot_std_deg and np.linalg.norm(e.t - t) <= 3 * e.trans_std_m
    assert chained.rot_std_deg > direct.rot_std_deg  # the chain adds cam001's uncertainty
    assert set(tp.monitors) == {("cam000", "cam001"), ("cam000", "cam002")}
