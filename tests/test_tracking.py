import numpy as np
import pytest

from agent.config import TrackerConfig
from agent.pipeline import AgentPipeline
from agent.resample import GridResampler, interpolate_at
from agent.sim.simulator import detect, detection_covariance, truth_in_camera, visible, walker_position
from agent.tracker import Tracker
from shared.config import DEMO_SCENARIO
from shared.scenario import Walker, load_scenario
from shared.timegrid import STEP_S


def test_backward_difference_velocity_has_no_look_ahead() -> None:
    r = GridResampler()
    out = []
    for k, x in enumerate([0.0, 0.4, 1.2, 2.4]):  # accelerating along x
        hist = [(k * STEP_S, np.array([x, 0, 0]))]
        out += r.sample(k, k * STEP_S, [(1, hist, np.array([9.0, 0, 0]), None, True)])
    assert out[0].velocity[0] == 9.0  # first sample: the filter's velocity
    np.testing.assert_allclose([s.velocity[0] for s in out[1:]], [1.0, 2.0, 3.0])  # (p_k - p_{k-1}) / 0.4


def test_interpolation_between_frames() -> None:
    hist = [(1.0, np.array([0.0, 0, 0])), (1.1, np.array([1.0, 0, 0]))]
    np.testing.assert_allclose(interpolate_at(hist, 1.05), [0.5, 0, 0])
    assert interpolate_at(hist, 0.5) is None


def test_tracker_follows_a_crossing_with_identities() -> None:
    """Two people walking towards each other and crossing: identities survive the crossing."""
    trk = Tracker(TrackerConfig())
    rng = np.random.default_rng(0)
    ids_seen: dict[int, set[int]] = {0: set(), 1: set()}
    for f in range(60):
        t = f * 0.1
        truth = np.array([[-3 + 1.2 * t, 0.0, 6.0], [3 - 1.2 * t, 0.0, 6.3]])
        dets = truth + rng.normal(0, 0.05, truth.shape)
        tracks = trk.update(t, dets)
        for tr in tracks:
            who = int(np.argmin(np.linalg.norm(truth - tr.position, axis=1)))
            if f > 5:
                ids_seen[who].add(tr.id)
    assert len(ids_seen[0]) == 1 and len(ids_seen[1]) == 1 and ids_seen[0] != ids_seen[1]


def test_track_coasts_then_dies() -> None:
    cfg = TrackerConfig(max_coast_s=0.5)
    trk = Tracker(cfg)
    for f in range(10):
        trk.update(f * 0.1, np.array([[f * 0.1, 0.0, 5.0]]))
    assert len(trk.update(1.0, np.zeros((0, 3)))) == 1  # coasting
    for f in range(11, 20):
        out = trk.update(f * 0.1, np.zeros((0, 3)))
    assert out == []


def test_walker_loop_is_continuous_and_at_speed() -> None:
    w = Walker([(0.0, 0.0), (10.0, 0.0), (10.0, 2.0), (0.0, 2.0)], speed=1.3)
    ts = np.arange(0, 60, 0.1)
    pts = np.array([walker_position(w, t) for t in ts])
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert steps.max() <= 1.3 * 0.1 + 1e-9
    assert np.median(steps) == pytest.approx(0.13, rel=1e-3)


def test_demo_occlusion_layout() -> None:
    """The demo scenario does what it promises: the ego (cam2) never sees walker 2; cam1 sees it most of the
    time (the wall also hides the west end of its loop from cam1, about 15 % of the time)."""
    sc = load_scenario(DEMO_SCENARIO)
    cam1, cam2 = sc.camera("cam1"), sc.camera("cam2")
    seen1 = seen2 = 0
    for t in np.arange(0, 60, 0.4):
        xy = walker_position(sc.walkers[2], t)
        p = np.array([xy[0], xy[1], sc.target_height_m])
        seen1 += visible(sc, cam1, p)
        seen2 += visible(sc, cam2, p)
    assert seen2 == 0 and seen1 > 0.8 * len(np.arange(0, 60, 0.4))


def test_agent_pipeline_on_simulated_camera_matches_truth() -> None:
    sc = load_scenario(DEMO_SCENARIO)
    cam = sc.camera("cam1")
    pipe = AgentPipeline("cam1", TrackerConfig(), 0.8, 1)
    rng = np.random.default_rng(5)
    errors = []
    for f in range(300):
        t = f * 0.1
        d = detect(sc, cam, t, rng)
        covs = np.array([detection_covariance(cam, p) for p in d.positions]).reshape(-1, 3, 3)
        for b in pipe.add_frame(t, d.positions, covs):
            assert b.header.tick == pipe.next_tick - 1
            truth = truth_in_camera(sc, cam, b.header.tick * STEP_S)
            for tr in b.tracks:
                if tr.visible:
                    errors.append(min(np.linalg.norm(tr.p - x) for x in truth.values()))
    errors_arr = np.array(errors)
    # depth noise at 10 m is 0.16 m (1 sigma); the filter averages it down
    assert np.median(errors_arr) < 0.12 and np.percentile(errors_arr, 95) < 0.35


def test_pipeline_labels_its_frame() -> None:
    pipe = AgentPipeline("cam1", TrackerConfig(min_hits=1), 0.8, 1, frame="ground")
    batches = []
    for f in range(10):
        batches += pipe.add_frame(f * 0.1, np.array([[1.0 + 0.1 * f, 2.0, 0.0]]))
    assert batches and all(b.frame == "ground" for b in batches)
