"""Image-pipeline sources of coop-agent: the simulator's rendered frames through the detectors against the
simulator's truth, real recordings (written footage as an image folder, a TUM folder, a video) played on
the agent's clock, the covariance models, the config's validation, and the daemon on the image pipeline."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agent.config import AgentConfig, SourceConfig, load_agent_config
from agent.detect.background import BackgroundSettings
from agent.detect.registry import AutoSettings
from agent.ground_mapping import HomographyMapping, homography_jacobian, read_homography
from agent.image_source import RecordedImageSource, depth_covariances, mapped_covariances, merge_close
from agent.sim.footage import write_footage
from agent.sim.simulator import detection_covariance, pedestrian_positions, truth_in_camera
from agent.sim.sources import SimulatedImageSource
from agent.source_factory import build_source
from agent.track_eval import read_mot_gt
from shared.config_loader import read_yaml
from shared.errors import ConfigError
from shared.paths import PROJECT_ROOT
from shared.scenario import Scenario, load_scenario

IMAGES_CONFIG = PROJECT_ROOT / "configs" / "agent-cam1-images.yaml"


def _horizontal(d: np.ndarray) -> np.ndarray:
    """Distance in a level camera's ground plane (x, z) of (..., 3) camera-frame differences."""
    return np.linalg.norm(np.asarray(d)[..., [0, 2]], axis=-1)


def _score_sim(src: SimulatedImageSource, times: np.ndarray, min_px: int) -> dict[str, np.ndarray | int]:
    """Detections of each frame against the truth of the people seen well (>= min_px visible pixels)."""
    errors, vertical, missed, seen, false = [], [], 0, 0, 0
    for t in times:
        pos, covs = src.detections(float(t))
        assert pos.shape[1:] == (3,) and covs.shape == (len(pos), 3, 3)
        assert np.all(np.linalg.eigvalsh(covs) > 0)
        truth = truth_in_camera(src.scenario, src.cam, float(t), src.eth)
        ids = list(truth)
        tr = np.array([truth[i] for i in ids]).reshape(-1, 3)
        for p in pos:  # a detection with nobody within 1 m is false
            false += int(len(tr) == 0 or _horizontal(tr - p).min() > 1.0)
        assert src.renderer is not None
        frame = src.last_frame
        assert frame is not None
        for view in src.renderer.render(pedestrian_positions(src.scenario, float(t), src.eth), 0).people:
            if view.visible_px < min_px or view.visibility < 0.5:
                continue
            seen += 1
            truth_p = truth[view.pid]
            if len(pos) == 0 or _horizontal(pos - truth_p).min() > 0.5:
                missed += 1
                continue
            j = int(np.argmin(_horizontal(pos - truth_p)))
            errors.append(_horizontal(pos[j] - truth_p))
            vertical.append(pos[j][1] - truth_p[1])
    return {"errors": np.array(errors), "vertical": np.array(vertical), "missed": missed, "seen": seen,
            "false": false}


def test_simulated_images_detections_match_the_simulator_truth() -> None:
    """The shipped images config (depth detector on rendered RGB-D): every well-seen person is found at
    its place. Expected: depth noise at 5-12 m is 5-23 mm and the body's median is moved from the
    cylinder's surface to its axis, so the horizontal error is a few centimetres; the point's height is
    the visible body's middle, about 0.9 m, against the simulator's 1.0 m tracked point."""
    cfg = load_agent_config(IMAGES_CONFIG)
    src = build_source(cfg)
    assert isinstance(src, SimulatedImageSource) and src.frame == "camera" and src.fps == 10
    s = _score_sim(src, np.arange(0.0, 15.0, 0.1), min_px=300)
    err = s["errors"]
    assert isinstance(err, np.ndarray) and isinstance(s["seen"], int)
    assert s["seen"] > 300
    assert s["missed"] <= 0.05 * s["seen"]
    assert s["false"] <= 3
    assert np.median(err) < 0.06 and np.percentile(err, 90) < 0.15
    v = s["vertical"]
    assert isinstance(v, np.ndarray)
    assert 0.0 < np.median(v) < 0.3  # camera y points down: the visible middle is lower than 1.0 m
    assert len(src.features("cam1", 0.0).keypoints) > 200


def test_simulated_images_with_the_colour_detector() -> None:
    """The colour variant: background difference, foot point through the calibrated camera over the
    ground (its height and pitch from the scenario): camera-frame points on the ground (y = +1.5 m)."""
    cfg = load_agent_config(IMAGES_CONFIG)
    det = BackgroundSettings(method="image", threshold=25.0, low_threshold=15.0)
    src = build_source(replace(cfg, source=replace(cfg.source, detector=det)))
    assert isinstance(src, SimulatedImageSource) and src.frame == "camera"
    s = _score_sim(src, np.arange(2.0, 12.0, 0.2), min_px=600)
    err, v = s["errors"], s["vertical"]
    assert isinstance(err, np.ndarray) and isinstance(v, np.ndarray) and isinstance(s["seen"], int)
    assert s["missed"] <= 0.1 * s["seen"] and np.median(err) < 0.15
    # camera 1.5 m up: the ground is at y = +1.5, the simulator's tracked point (1.0 m up) at y = +0.5
    np.testing.assert_allclose(np.median(v), 1.0, atol=0.05)


# ----------------------------------------------------------------------------------------------------------
# Recordings: written footage read back through the real sources


@pytest.fixture(scope="module")
def footage(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("footage") / "cam1"
    write_footage(load_scenario(PROJECT_ROOT / "configs" / "demo_scenario.yaml"), "cam1", 3.0, out, start_s=4.0,
                  video=True)
    return out


def _agent(src: SourceConfig) -> AgentConfig:
    return AgentConfig(source=src)


def _play(src: RecordedImageSource, t0: float, n: int, dt: float) -> list[tuple[np.ndarray, np.ndarray]]:
    return [src.detections(t0 + i * dt) for i in range(n)]


def _gt_xy(footage: Path, frame: int) -> np.ndarray:
    gt = read_mot_gt(footage / "gt.txt")
    rows = gt[(gt[:, 0] == frame) & (gt[:, 6] > 0)]
    return rows[:, 7:9]


def test_image_folder_with_homography_publishes_the_ground_frame(footage: Path) -> None:
    det = BackgroundSettings(method="image", background=str(footage / "background.png"),
                             threshold=25.0, low_threshold=15.0)
    src = build_source(_agent(SourceConfig(kind="images", path=str(footage / "rgb"),
                                           homography=str(footage / "H.txt"), detector=det)))
    assert isinstance(src, RecordedImageSource) and src.frame == "ground"
    assert src.fps == pytest.approx(10.0)
    out = _play(src, 1000.0, 30, 0.1)  # agent clock at 1000 s: the recording is re-based onto it
    assert src.frames_read == 30 and src.frames_skipped == 0 and src.finished
    errs = []
    for n, (pos, covs) in enumerate(out, start=1):
        assert np.all(pos[:, 2] == 0) and np.all(np.linalg.eigvalsh(covs) > 0)
        for xy in _gt_xy(footage, n):
            if len(pos):
                errs.append(np.linalg.norm(pos[:, :2] - xy, axis=1).min())
    errs_a = np.array(errs)
    assert len(errs_a) >= 60 and np.mean(errs_a < 0.5) > 0.85 and np.median(errs_a) < 0.15
    assert src.detections(1003.0) == (pytest.approx(np.zeros((0, 3))), pytest.approx(np.zeros((0, 3, 3))))


def test_tum_folder_through_the_depth_detector(footage: Path) -> None:
    """The footage's TUM layout with depth (1000 per metre): the depth detector learns the background from
    the frames (people move away from where they stood) and publishes camera-frame 3-D points. The facade
    behind the walkway lies beyond the sensor's 14 m: no background return behind the upper bodies, so
    depth where the background has none counts as foreground. Expected: from frame 15 on, 2-3 of the 3
    walkers per frame (one still stands on pixels of its first-frame position), none misplaced."""
    k = np.loadtxt(footage / "K.txt")
    src = build_source(_agent(SourceConfig(kind="tum_rgbd", path=str(footage), depth_scale=1000.0,
                                           intrinsics=(k[0, 0], k[1, 1], k[0, 2], k[1, 2]),
                                           detector=AutoSettings(depth_where_no_background=True))))
    assert isinstance(src, RecordedImageSource) and src.frame == "camera"
    scenario = load_scenario(PROJECT_ROOT / "configs" / "demo_scenario.yaml")
    cam = scenario.camera("cam1")
    hits = 0
    late = 0
    for n, (pos, _) in enumerate(_play(src, 50.0, 30, 0.1)):
        if n < 15 or len(pos) == 0:  # the first frames teach the background where people stood
            continue
        truth = np.array(list(truth_in_camera(scenario, cam, 4.0 + n / 10.0).values()))
        d = _horizontal(pos[:, None, :] - truth[None, :, :]).min(axis=1)
        hits += int(np.sum(d < 0.3))
        late += int(np.sum(d >= 1.0))
    assert hits >= 28 and late <= 2


def test_video_playback_skips_frames_it_cannot_keep_up_with(footage: Path) -> None:
    det = BackgroundSettings(method="mog2")
    src = build_source(_agent(SourceConfig(kind="video", path=str(footage / "video.avi"),
                                           homography=str(footage / "H.txt"), detector=det)))
    assert isinstance(src, RecordedImageSource) and src.frame == "ground" and src.fps == pytest.approx(10.0)
    _play(src, 0.0, 10, 0.2)  # asked at 5 Hz: every other frame is skipped
    assert src.frames_skipped >= 8 and src.frames_read >= 19
    looping = build_source(_agent(SourceConfig(kind="images", path=str(footage / "rgb"), loop=True,
                                               homography=str(footage / "H.txt"), detector=det)))
    assert isinstance(looping, RecordedImageSource)
    shown = []
    for i in range(45):  # 30 frames, then again from the start
        looping.detections(i * 0.1)
        assert looping.last_frame is not None
        shown.append(looping.last_frame.t)
    np.testing.assert_allclose(shown, 4.0 + (np.arange(45) % 30) / 10.0, atol=1e-6)
    assert not looping.finished


# ----------------------------------------------------------------------------------------------------------
# Covariances and merging


def test_depth_covariance_is_the_simulators_noise_model_plus_the_body_term(scenario: Scenario) -> None:
    cam = scenario.camera("cam1")
    pts = np.array([[0.5, 0.2, 4.0], [-2.0, 0.5, 9.0], [3.0, -0.4, 12.0]])
    got = depth_covariances(pts, cam.intrinsics.matrix(), cam.pixel_noise, cam.depth_noise_a, cam.depth_noise_b,
                            0.1)
    for p, c in zip(pts, got, strict=True):
        np.testing.assert_allclose(c, detection_covariance(cam, p) + 0.01 * np.eye(3), rtol=1e-9, atol=1e-12)


def test_mapped_covariance_follows_the_homography_jacobian(footage: Path) -> None:
    h = read_homography(footage / "H.txt")
    px = np.array([[320.0, 300.0], [100.0, 260.0], [600.0, 400.0]])
    got = mapped_covariances(HomographyMapping(h), px, 2.0, 0.1)
    jac = homography_jacobian(h, px)
    for c, j in zip(got, jac, strict=True):
        np.testing.assert_allclose(c[:2, :2], 4.0 * j @ j.T + 0.01 * np.eye(2), rtol=5e-3)  # central differences
        assert c[2, 2] == pytest.approx(0.01)
    # farther (higher in the image) is more uncertain along the viewing direction
    assert np.trace(got[1]) > np.trace(got[2])


def test_merge_close() -> None:
    pos = np.array([[5.0, 1.0, 0.0], [5.2, 1.0, 0.0], [6.0, 1.0, 0.0]])
    covs = np.stack([np.eye(3) * v for v in (0.1, 0.2, 0.3)])
    merged, mc, leaders = merge_close(pos, covs, np.array([0.75, 0.25, 1.0]), 0.4)
    assert len(merged) == 2
    np.testing.assert_allclose(merged[0], [6.0, 1.0, 0.0])
    np.testing.assert_allclose(merged[1], [5.05, 1.0, 0.0])  # confidence-weighted
    np.testing.assert_allclose(mc[1], covs[0])
    assert leaders.tolist() == [2, 0]  # each merged detection names its most confident part
    # camera frame: heights differ (a torso and a leg) but the horizontal distance is what counts
    up = np.array([0.0, -1.0, 0.0])
    cam = np.array([[0.0, -0.2, 6.0], [0.1, 0.6, 6.1]])
    assert len(merge_close(cam, covs[:2], np.ones(2), 0.4, up)[0]) == 1
    assert len(merge_close(cam, covs[:2], np.ones(2), 0.1, up)[0]) == 2


# ----------------------------------------------------------------------------------------------------------
# Configuration


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario(PROJECT_ROOT / "configs" / "demo_scenario.yaml")


def test_shipped_images_config_and_relative_paths(tmp_path: Path) -> None:
    cfg = load_agent_config(IMAGES_CONFIG)
    assert cfg.source.kind == "simulated_images" and cfg.source.published_frame == "camera"
    assert Path(cfg.source.scenario).is_file()
    assert set(read_yaml(IMAGES_CONFIG)["source"]) <= {f for f in SourceConfig.__dataclass_fields__}
    (tmp_path / "site").mkdir()
    p = tmp_path / "site" / "agent.yaml"
    p.write_text("source:\n  kind: images\n  path: ../frames\n  fps: 15\n  homography: H.txt\n"
                 "  detector: {method: image, background: bg.png}\n")
    src = load_agent_config(p).source
    assert src.path == str((tmp_path / "frames").resolve())
    assert src.homography == str((tmp_path / "site" / "H.txt").resolve())
    assert src.detector.background == str((tmp_path / "site" / "bg.png").resolve())
    assert src.published_frame == "ground"
    p.write_text("source: {kind: video, path: '0', fps: 30, homography: H.txt}\n")
    assert load_agent_config(p).source.path == "0"  # a device index stays one


@pytest.mark.parametrize("source, expect", [
    ("{kind: video}", "source: field 'path': kind 'video' needs"),
    ("{kind: images, path: f, fps: 10}", "no way to place people in metres"),
    ("{kind: images, path: f, fps: 10, homography: H.txt, frame: camera}", "field 'frame': 'camera' needs depth"),
    ("{kind: images, path: f, frame: ground}", "field 'frame': 'ground' needs a 'homography'"),
    ("{kind: images, path: f, homography: H.txt, detector: {kind: depth}}", "'depth' needs a source with depth"),
    ("{kind: tum_rgbd, path: f}", "field 'intrinsics'"),
    ("{kind: images, path: f, homography: H.txt, detector: {method: image}}", "field 'detector.background'"),
    ("{kind: images, path: f, homography: H.txt, detector: {kind: dnn}}", "source.detector: field 'model'"),
    ("{kind: images, path: f, homography: H.txt, detector: {blur: 3}}", "source.detector: unknown field 'blur'"),
    ("{kind: images, path: f, homography: H.txt, timestamps: container}", "field 'timestamps'"),
    ("{kind: webcam}", "source.kind: expected one of"),
    ("{kind: simulated_images, frame: ground, detector: {kind: depth}}", "'ground' positions come from a homography"),
    ("{kind: images, path: f, homography: H.txt, detector: {min_width_m: 2, max_width_m: 1}}", "'min_width_m'"),
])
def test_source_config_errors_name_file_field_and_expectation(tmp_path: Path, source: str, expect: str) -> None:
    p = tmp_path / "agent.yaml"
    p.write_text(f"source: {source}\n")
    with pytest.raises(ConfigError) as e:
        load_agent_config(p)
    assert str(p) in str(e.value) and expect in str(e.value)


def test_missing_recording_is_a_config_error(tmp_path: Path) -> None:
    for kind in ("images", "tum_rgbd", "video"):
        src = SourceConfig(kind=kind, path=str(tmp_path / "nothing"), homography=str(tmp_path / "H.txt"),  # type: ignore[arg-type]
                           intrinsics=(500.0, 500.0, 320.0, 240.0), fps=10.0)
        with pytest.raises(ConfigError):
            build_source(_agent(src))


# ----------------------------------------------------------------------------------------------------------
# The daemon on the image pipeline


@pytest.mark.slow
def test_agent_daemon_runs_the_image_pipeline(free_port: Callable[[], int], tmp_path: Path) -> None:
    """coop-agent with the images config: TrackBatches arrive on the bus with the people where the
    simulator has them (camera frame, at the grid tick's time)."""
    import subprocess
    import sys

    from shared import keys
    from shared.bus import open_session
    from shared.config import BusConfig
    from shared.timegrid import time_of
    from shared.wire import TrackBatch, decode

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    epoch = time.time()
    batches: list[TrackBatch] = []
    with open_session(BusConfig(listen=[endpoint])) as session:
        sub = session.declare_subscriber(keys.tracks("demo", "cam1"),
                                         lambda s: batches.append(decode(s.payload.to_bytes(), TrackBatch)))
        log = (tmp_path / "agent.log").open("wb")
        proc = subprocess.Popen([sys.executable, "-m", "agent.daemon", "--config", str(IMAGES_CONFIG),
                                 "--connect", endpoint, "--clock-epoch", repr(epoch), "--duration", "9"],
                                cwd=PROJECT_ROOT, stdout=log, stderr=subprocess.STDOUT)
        try:
            assert proc.wait(timeout=60) == 0, (tmp_path / "agent.log").read_text()
        finally:
            if proc.poll() is None:
                proc.kill()
        sub.undeclare()
    scenario = load_scenario(PROJECT_ROOT / "configs" / "demo_scenario.yaml")
    cam = scenario.camera("cam1")
    assert len(batches) >= 12
    close = far = 0
    for b in batches:
        truth = np.array(list(truth_in_camera(scenario, cam, time_of(b.header.tick) - epoch).values()))
        for tr in b.tracks:
            if tr.visible:
                d = _horizontal(truth - tr.p).min()
                close += int(d < 0.4)
                far += int(d > 1.0)
    assert close >= 20 and far <= 2, (close, far)
