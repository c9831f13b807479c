"""The Foxglove scene channels (ego/scene/): geometry, colours, the stream, the ego's recorder hook, export."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from ego.bench.scene import synthetic_tick
from ego.config import EgoConfig, EgoRecordingConfig, ForecasterConfig, load_ego_config
from ego.daemon import EgoDaemon
from ego.scene.build import (
    FORECASTS_TOPIC,
    FUSED_TOPIC,
    HIDDEN,
    ROOT_FRAME,
    TF_TOPIC,
    VISIBLE,
    SceneSettings,
    SceneStream,
    build_scene,
    ellipses,
    is_scene_topic,
    quaternion,
    tracks_topic,
)
from ego.scene.export import export_scene
from ego.scene.picture import _rotation, frames_to_root
from ego.scene.schemas import schema_bytes
from shared import keys
from shared.errors import CoopError
from shared.geometry import camera_to_ground, euler_to_matrix, into_reference
from shared.paths import PROJECT_ROOT
from shared.recording import Recorder, channel_schemas, read_records
from shared.wire import Forecast, ForecastBatch, Header, PoseEstimate, Track, TrackBatch, encode

STAMP = 1_760_000_000_123_456_789
R1 = euler_to_matrix([0.0, 30.0, 0.0])  # cam1 turned 30 degrees about its vertical (y) axis
T1 = np.array([3.0, 0.0, 1.0])


def poses() -> dict[str, PoseEstimate]:
    return {"cam2": PoseEstimate(Header("ego1", 0, 1, 0.0), "cam2", "cam2", np.eye(3), np.zeros(3), "configured"),
            "cam1": PoseEstimate(Header("ego1", 1, 1, 0.0), "cam1", "cam2", R1, T1, "estimated")}


def one_track(agent: str, seq: int, p: list[float], tid: int = 1) -> TrackBatch:
    return TrackBatch(Header(agent, seq, 10, 0.0), [Track(tid, np.array(p), np.array([0.5, 0.0, 0.2]), None, True)])


def forecast(gid: int, ego_sees: bool, covs: np.ndarray | None = None) -> Forecast:
    means = np.array([[0.1 * k, 5.0 + 0.4 * k] for k in range(1, 13)])
    c = np.tile(np.diag([0.04, 0.01]), (12, 1, 1)) if covs is None else covs
    return Forecast(gid, ["cam1"], ego_sees, 10, 0.0, np.array([0.0, 5.0, 0.25, 1.0]), means, c)


def decoded(msgs: list) -> dict[str, dict]:
    return {m.topic: json.loads(m.data) for m in msgs}


def entity(scene: dict[str, dict], topic: str, eid: str) -> dict:
    return next(e for e in scene[topic]["entities"] if e["id"] == eid)


def to_root_point(T: np.ndarray, p: list[float]) -> np.ndarray:
    return (T @ np.array([*p, 1.0]))[:3]


def test_ellipse_axes_and_angle_come_from_the_eigen_decomposition() -> None:
    a = np.radians(30.0)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    C = R @ np.diag([4.0, 1.0]) @ R.T
    for k in (1.0, 2.0):
        major, minor, angle = ellipses(C[None], k)
        assert major[0] == pytest.approx(2 * k * 2.0) and minor[0] == pytest.approx(2 * k * 1.0)
        assert np.degrees(angle[0]) % 180.0 == pytest.approx(30.0)


def test_quaternion_round_trips_rotations() -> None:
    rng = np.random.default_rng(3)
    cases = [np.eye(3), np.diag([1.0, -1.0, -1.0]), euler_to_matrix([0.0, 0.0, 180.0])]
    cases += [euler_to_matrix(rng.uniform(-180, 180, 3)) for _ in range(20)]
    for R in cases:
        q = quaternion(R)
        assert np.linalg.norm(q) == pytest.approx(1.0)
        assert np.allclose(_rotation(dict(zip("xyzw", q))), R, atol=1e-9)


@pytest.mark.parametrize("pitch", [0.0, 12.0])
def test_tracks_sit_where_the_transforms_put_their_camera(pitch: float) -> None:
    """Each agent's track is drawn in ego_ground where /tf carries its camera-frame position, for the other
    camera (through its pose) and for the ego's own (through the ground pitch)."""
    p1, p2 = [0.5, 0.4, 6.0], [-1.0, 0.3, 4.0]
    fb = ForecastBatch(Header("ego1", 0, 10, 0.0), [], "cv", [("cam1", 3), ("cam2", 4)])
    msgs = build_scene(STAMP, fb, [one_track("cam1", 3, p1), one_track("cam2", 4, p2)], poses(), "cam2",
                       SceneSettings(ground_pitch_down_deg=pitch))
    scene = decoded(msgs)
    to_root = frames_to_root(scene[TF_TOPIC])
    for cam, p in (("cam1", p1), ("cam2", p2)):
        sphere = entity(scene, tracks_topic(cam), f"{cam}/1")["spheres"][0]["pose"]["position"]
        X = to_root_point(to_root[cam], p)
        assert (sphere["x"], sphere["y"]) == pytest.approx((X[0], X[1]), abs=3e-3)
    # and both agree with the fusion's transform into the ego ground frame
    g = camera_to_ground(into_reference(R1, T1, np.array([p1])), pitch)[0]
    sphere = entity(scene, tracks_topic("cam1"), "cam1/1")["spheres"][0]["pose"]["position"]
    assert (sphere["x"], sphere["y"]) == pytest.approx(tuple(g), abs=1e-3)
    # a camera's origin is where its pose puts it: cam1's centre is X_ego = -R^T t
    c1 = to_root_point(to_root["cam1"], [0.0, 0.0, 0.0])
    expected = camera_to_ground((-R1.T @ T1)[None], pitch)[0]
    assert (c1[0], c1[1]) == pytest.approx(tuple(expected), abs=2e-3)


def test_forecast_ellipses_are_the_1_and_2_sigma_contours() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(0, 0.4, (12, 2, 2))
    covs = a @ np.swapaxes(a, 1, 2) + 0.01 * np.eye(2)
    f = forecast(7, False, covs)
    scene = decoded(build_scene(STAMP, ForecastBatch(Header("ego1", 0, 10, 0.0), [f], "cv", []), [], poses(),
                                "cam2", SceneSettings()))
    e = entity(scene, FORECASTS_TOPIC, "forecast/7")
    path, outlines = e["lines"][0], e["lines"][1:]
    assert np.allclose([(p["x"], p["y"]) for p in path["points"][1:]], f.means, atol=1e-3)
    assert len(e["cylinders"]) == len(outlines) == 12
    for step, (disc, loop) in enumerate(zip(e["cylinders"], outlines)):
        vals = np.linalg.eigvalsh(covs[step])
        assert disc["size"]["x"] == pytest.approx(2 * np.sqrt(vals[1]), abs=2e-3)
        assert disc["size"]["y"] == pytest.approx(2 * np.sqrt(vals[0]), abs=2e-3)
        for shape in (disc, loop):
            centre = shape["pose"]["position"]
            assert (centre["x"], centre["y"]) == pytest.approx(tuple(f.means[step]), abs=1e-3)
        # every point of the outline, placed by its pose, is at Mahalanobis distance 2 from the mean
        R = _rotation(loop["pose"]["orientation"])
        inv = np.linalg.inv(covs[step])
        for pt in loop["points"]:
            d = (R @ [pt["x"], pt["y"], 0.0])[:2]
            assert float(d @ inv @ d) == pytest.approx(4.0, rel=0.02, abs=0.02)


def test_seen_and_hidden_pedestrians_have_their_colours() -> None:
    fb = ForecastBatch(Header("ego1", 0, 10, 0.0), [forecast(1, True), forecast(2, False)], "cv", [])
    scene = decoded(build_scene(STAMP, fb, [], poses(), "cam2", SceneSettings()))
    for gid, rgb in ((1, VISIBLE), (2, HIDDEN)):
        for topic, eid, part in ((FUSED_TOPIC, f"fused/{gid}", "spheres"), (FORECASTS_TOPIC, f"forecast/{gid}", "lines")):
            c = entity(scene, topic, eid)[part][0]["color"]
            assert (c["r"], c["g"], c["b"]) == rgb
    assert VISIBLE != HIDDEN


def test_every_update_replaces_what_its_topic_showed_and_is_stamped() -> None:
    fb = ForecastBatch(Header("ego1", 0, 10, 0.0), [forecast(1, True)], "cv", [("cam1", 3)])
    msgs = build_scene(STAMP, fb, [one_track("cam1", 3, [0.0, 0.0, 5.0])], poses(), "cam2", SceneSettings())
    assert [m.topic for m in msgs] == [TF_TOPIC, "/scene/cameras", tracks_topic("cam1"), tracks_topic("cam2"),
                                       FUSED_TOPIC, FORECASTS_TOPIC]
    stamp = {"sec": STAMP // 10**9, "nsec": STAMP % 10**9}
    for m in msgs:
        assert m.log_time_ns == STAMP
        d = json.loads(m.data)
        if m.topic == TF_TOPIC:
            assert m.schema.name == "foxglove.FrameTransforms"
            assert [(t["parent_frame_id"], t["child_frame_id"]) for t in d["transforms"]] == [
                (ROOT_FRAME, "cam2"), ("cam2", "cam1")]
            assert all(t["timestamp"] == stamp for t in d["transforms"])
        else:
            assert m.schema.name == "foxglove.SceneUpdate"
            assert d["deletions"] == [{"timestamp": stamp, "type": 1, "id": ""}]
            assert all(e["timestamp"] == stamp for e in d["entities"])
    assert json.loads(msgs[3].data)["entities"] == []  # cam2 sent nothing this tick: its old tracks go


def test_the_stream_draws_exactly_the_batches_a_tick_used() -> None:
    site, ego = "s", "ego1"
    stream = SceneStream(site, ego, SceneSettings())
    fb0 = ForecastBatch(Header(ego, 0, 9, 0.0), [forecast(1, False)], "cv", [])
    first = stream.feed(keys.forecasts(site, ego), encode(fb0), 1)
    assert [m.topic for m in first] == [FUSED_TOPIC, FORECASTS_TOPIC]  # no pose yet: no frames, no cameras
    for p in poses().values():
        assert stream.feed(keys.poses(site, ego), encode(p), 2) == []
    stream.feed(keys.tracks(site, "cam1"), encode(one_track("cam1", 5, [0.0, 0.0, 5.0], tid=50)), 3)
    stream.feed(keys.tracks(site, "cam1"), encode(one_track("cam1", 6, [1.0, 0.0, 5.0], tid=60)), 4)
    stream.feed(keys.tracks("other", "cam1"), encode(one_track("cam1", 7, [1.0, 0.0, 5.0], tid=70)), 4)
    fb = ForecastBatch(Header(ego, 1, 10, 0.0), [], "cv", [("cam1", 5)])
    scene = decoded(stream.feed(keys.forecasts(site, ego), encode(fb), 5))
    assert [e["id"] for e in scene[tracks_topic("cam1")]["entities"]] == ["cam1/50"]
    # a restarted agent counts from 0 again: the tick's batch is the latest of that seq
    stream.feed(keys.tracks(site, "cam1"), encode(one_track("cam1", 5, [2.0, 0.0, 5.0], tid=55)), 5)
    scene = decoded(stream.feed(keys.forecasts(site, ego), encode(fb), 6))
    assert [e["id"] for e in scene[tracks_topic("cam1")]["entities"]] == ["cam1/55"]
    assert stream.feed(keys.forecasts(site, ego), b'{"schema": "coop.ForecastBatch"', 6) == []
    assert stream.skipped == 1


def synthetic_recording(path: Path, ticks: int = 8, chunk_bytes: int = 256 * 1024) -> Path:
    """A recording as an ego writes it: poses, both agents' batches and the ForecastBatch of each tick."""
    rec = Recorder(path.parent, prefix=path.stem, fsync=False, chunk_bytes=chunk_bytes)
    t = 1_760_000_000_000_000_000
    for p in poses().values():
        rec.write(keys.poses("demo", "ego1"), encode(p), t)
    for k in range(ticks):
        fb, batches, _ = synthetic_tick(3, seed=k)
        for b in batches:
            t += 1_000_000
            rec.write(keys.tracks("demo", b.header.sender), encode(replace(b, header=replace(b.header, seq=k))), t)
        fb = replace(fb, header=replace(fb.header, seq=k), inputs=[("cam1", k), ("cam2", k)])
        t += 1_000_000
        rec.write(keys.forecasts("demo", "ego1"), encode(fb), t)
    rec.close()
    assert rec.path is not None
    rec.path.replace(path)
    return path


def scene_records(path: Path) -> list[tuple[str, int, bytes]]:
    return [(r.topic, r.log_time_ns, r.data) for r in read_records(path) if is_scene_topic(r.topic)]


def test_the_egos_recorder_hook_writes_what_export_scene_builds(tmp_path: Path) -> None:
    """EgoDaemon.record (the live hook, recording.scene on) and export-scene on the same messages write the
    same scene channels, byte for byte; with the switch off, none."""
    source = synthetic_recording(tmp_path / "in.mcap")
    for scene in (True, False):
        out = tmp_path / f"live-{scene}"
        cfg = EgoConfig(forecaster=ForecasterConfig(kind="constant_velocity"), state_dir=str(tmp_path / "state"),
                        recording=EgoRecordingConfig(dir=str(out), scene=scene))
        daemon = EgoDaemon(cfg)
        for r in read_records(source):
            daemon.record(r.topic, r.data, r.log_time_ns)
        assert daemon.recorder is not None
        daemon.recorder.close()
        live = daemon.recorder.path
        assert live is not None
        if scene:
            exported = export_scene(live, tmp_path / "exported.mcap", SceneSettings())
            assert exported.scene == 8 * 6 and exported.copied == 2 + 8 * 3 and not exported.truncated
            assert scene_records(live) == scene_records(tmp_path / "exported.mcap")
            assert len(scene_records(live)) == 48
            assert channel_schemas(live)["/scene/forecast_paths"] == ("foxglove.SceneUpdate", "jsonschema", "json")
            with open(live, "rb") as f:
                stored = {s.name: s.data for s in make_reader(f).get_summary().schemas.values()}  # type: ignore[union-attr]
            assert stored["foxglove.SceneUpdate"] == schema_bytes("SceneUpdate")
            assert stored["foxglove.FrameTransforms"] == schema_bytes("FrameTransforms")
        else:
            assert scene_records(live) == [] and len(list(read_records(live))) == 2 + 8 * 3


def test_export_copies_the_coop_messages_and_rebuilds_the_scene(tmp_path: Path) -> None:
    source = synthetic_recording(tmp_path / "in.mcap")
    first = export_scene(source, tmp_path / "a.mcap", SceneSettings())
    # exporting the exported file drops its scene channels and builds them again: the same file
    export_scene(tmp_path / "a.mcap", tmp_path / "b.mcap", SceneSettings())
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()
    coop = [(r.topic, r.log_time_ns, r.publish_time_ns, r.data) for r in read_records(source)]
    assert [(r.topic, r.log_time_ns, r.publish_time_ns, r.data) for r in read_records(tmp_path / "a.mcap")
            if not is_scene_topic(r.topic)] == coop
    only = export_scene(source, tmp_path / "only.mcap", SceneSettings(), scene_only=True)
    assert only.copied == 0 and only.scene == first.scene
    assert scene_records(tmp_path / "only.mcap") == scene_records(tmp_path / "a.mcap")
    assert all(is_scene_topic(r.topic) for r in read_records(tmp_path / "only.mcap"))


def test_export_reads_a_torn_recording_up_to_its_last_intact_chunk(tmp_path: Path) -> None:
    source = synthetic_recording(tmp_path / "in.mcap", ticks=40, chunk_bytes=4096)
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(source.read_bytes()[: source.stat().st_size // 2])
    s = export_scene(torn, tmp_path / "out.mcap", SceneSettings())
    assert s.truncated and 0 < s.scene < 40 * 6


def test_export_refuses_what_it_cannot_draw(tmp_path: Path) -> None:
    source = synthetic_recording(tmp_path / "in.mcap")
    with pytest.raises(CoopError, match="must not be the input"):
        export_scene(source, source, SceneSettings())
    rec = Recorder(tmp_path, prefix="tracks-only", fsync=False)
    rec.write(keys.tracks("demo", "cam1"), encode(one_track("cam1", 0, [0.0, 0.0, 5.0])))
    rec.close()
    assert rec.path is not None
    with pytest.raises(CoopError, match=f"{rec.path}: no ForecastBatch"):
        export_scene(rec.path, tmp_path / "out.mcap", SceneSettings())
    with pytest.raises(CoopError, match="cannot read"):
        export_scene(tmp_path / "missing.mcap", tmp_path / "out.mcap", SceneSettings())


def test_the_switch_is_off_by_default_and_on_in_the_demo_config(tmp_path: Path) -> None:
    assert EgoConfig().recording.scene is False
    demo = load_ego_config(PROJECT_ROOT / "configs" / "ego.yaml")
    assert demo.recording.scene is True and demo.recording.frustum.range_m == 14.0


@pytest.mark.parametrize("text, expect", [
    ("recording: {scene: yes please}", "recording.scene: expected true or false, got 'yes please'"),
    ("recording: {frustum: {hfov_deg: 500}}", "recording.frustum.hfov_deg: expected a value <= 179.0, got 500"),
    ("recording: {frustum: {range: 3}}", "recording.frustum: unknown field 'range'"),
])
def test_scene_config_errors_name_file_field_and_expectation(tmp_path: Path, text: str, expect: str) -> None:
    p = tmp_path / "ego.yaml"
    p.write_text(text)
    with pytest.raises(CoopError) as e:
        load_ego_config(p)
    assert str(e.value).startswith(f"{p}: ") and expect in str(e.value)


def test_the_bench_times_the_scene_the_ego_writes() -> None:
    """coop bench-scene's JSON figures are of exactly the bytes build_scene gives for its tick."""
    from ego.bench.scene import bench_tick

    fb, batches, ps = synthetic_tick(3)
    written = build_scene(1_760_000_000_000_000_000, fb, batches, ps, "cam2", SceneSettings())
    r = bench_tick(3, 1, None)
    assert r["json_bytes"] == sum(len(m.data) for m in written)
    assert all(r[k] > 0 for k in ("build_ms", "msgspec_ms", "stdlib_json_ms")) and "sdk_build_ms" not in r


class BrokenStream(SceneStream):
    """A scene stream with a fault in it (the scene code has a bug): what the ego must survive."""

    def feed(self, topic: str, data: bytes, log_time_ns: int) -> list:
        raise ZeroDivisionError("a bug in the scene")


def test_a_fault_in_the_scene_is_counted_and_the_message_still_recorded(tmp_path: Path) -> None:
    cfg = EgoConfig(forecaster=ForecasterConfig(kind="constant_velocity"), state_dir=str(tmp_path / "state"),
                    recording=EgoRecordingConfig(dir=str(tmp_path / "rec"), scene=True))
    daemon = EgoDaemon(cfg)
    daemon.scene = BrokenStream(cfg.site, cfg.name, SceneSettings())
    data = encode(one_track("cam1", 0, [0.0, 0.0, 5.0]))
    daemon.record(keys.tracks(cfg.site, "cam1"), data, 123)
    assert daemon.counters["scene_failed"] == 1
    assert daemon.recorder is not None
    daemon.recorder.close()
    assert daemon.recorder.path is not None
    assert [(r.topic, r.log_time_ns, r.data) for r in read_records(daemon.recorder.path)] == [
        (keys.tracks(cfg.site, "cam1"), 123, data)]
