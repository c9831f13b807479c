"""Tracking on rendered footage: identities through a crossing and a short occlusion, `coop track-eval`
against the footage's known truth, and the scoring itself on cases with known answers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from agent.config import SourceConfig, TrackerConfig
from agent.detect.background import BackgroundSettings, WithoutAreaLimit
from agent.ground_mapping import HomographyMapping, ground_plane_from_tilt
from agent.image_source import ImageDetector
from agent.sim.footage import SceneRenderer, gt_rows, write_footage
from agent.sim.simulator import pedestrian_positions
from agent.sim.sources import SIM_SURFACE_TO_CENTRE_M, simulated_background_depth
from agent.source_factory import build_image_detector
from agent.sources import Frame, ImageFolderSource
from agent.track_eval import FrameTracks, from_frame, read_mot_gt, score_tracks, track_frames
from agent.tracker import Tracker
from shared.cli import main as coop
from shared.config import DEMO_SCENARIO
from shared.errors import ConfigError
from shared.scenario import Scenario, SimCamera, Walker, camera_rotation, load_scenario

# ----------------------------------------------------------------------------------------------------------
# Scoring on cases with known answers


def _gt(rows: list[tuple[int, int, float, float, int]]) -> np.ndarray:
    """Rows (frame, id, X, Y, conf) as MOT 3-D ground truth."""
    return np.array([[f, i, 0, 0, 10, 10, c, x, y, 0] for f, i, x, y, c in rows], dtype=float)


def test_scores_of_known_cases() -> None:
    gt = _gt([(f, 1, 0.0, 0.0, 1) for f in range(1, 11)] + [(f, 2, 5.0, 0.0, 1) for f in range(1, 11)]
             + [(f, 3, 9.0, 9.0, 0) for f in range(1, 11)])
    perfect = [FrameTracks(f, np.array([7, 8, 9]), np.array([[0.1, 0.0], [5.0, 0.2], [9.2, 9.0]]))
               for f in range(1, 11)]
    s = score_tracks(gt, perfect)
    # the track on the ignored person (conf 0) is neither a hit nor a false positive
    assert (s.mota, s.idf1, s.precision, s.recall, s.false_positives) == (1.0, 1.0, 1.0, 1.0, 0)
    np.testing.assert_allclose(np.sort(np.unique(np.round(s.ground_errors_m, 6))), [0.1, 0.2])
    # one identity swap halfway, one false track in every frame, person 2 missed in 3 frames
    bad = []
    for f in range(1, 11):
        ids = np.array([7, 8]) if f <= 5 else np.array([8, 7])
        xy = np.array([[0.0, 0.0], [5.0, 0.0]])
        if f in (2, 3, 4):
            ids, xy = ids[:1], xy[:1]
        bad.append(FrameTracks(f, np.r_[ids, 99], np.r_[xy, [[2.5, 0.0]]]))
    s = score_tracks(gt, bad)
    assert s.misses == 3 and s.false_positives == 10 and s.id_switches == 2 and s.gt_objects == 20
    assert s.mota == pytest.approx(1 - (3 + 10 + 2) / 20)
    assert s.recall == pytest.approx(17 / 20) and s.precision == pytest.approx(17 / 27)
    # 1 m radius: a track 1.2 m off is a miss plus a false positive
    far = [FrameTracks(f, np.array([7]), np.array([[1.2, 0.0]])) for f in range(1, 11)]
    s = score_tracks(gt[gt[:, 1] == 1], far)
    assert s.recall == 0.0 and s.false_positives == 10 and len(s.ground_errors_m) == 0


def test_starting_later_renumbers_the_truth() -> None:
    """--start N: the first processed frame is frame 1 of the truth; frames before it are gone."""
    gt = _gt([(f, 1, float(f), 0.0, 1) for f in range(1, 11)])
    later = from_frame(gt, 4)
    assert later[:, 0].tolist() == list(range(1, 7)) and later[0, 7] == 5.0
    assert len(from_frame(gt, 0)) == 10 and len(from_frame(gt, 10)) == 0
    with pytest.raises(ConfigError, match="--start"):
        from_frame(gt, -1)


def test_ground_truth_file_errors(tmp_path: Path) -> None:
    p = tmp_path / "gt.txt"
    for text, expect in [("1,1,0,0,1,1,1,2.0\n", "gt.txt:1: expected 10 columns"),
                         ("0,1,0,0,1,1,1,2.0,3.0,0\n", "frame must be an integer >= 1"),
                         ("1,1,0,0,1,1,1,2.0,3.0,0\n1,a,0,0,1,1,1,2,3,0\n", "gt.txt:2: expected numbers"),
                         ("# nothing\n", "no ground-truth rows")]:
        p.write_text(text)
        with pytest.raises(ConfigError, match=expect):
            read_mot_gt(p)
    with pytest.raises(ConfigError, match="cannot read"):
        read_mot_gt(tmp_path / "missing.txt")


# ----------------------------------------------------------------------------------------------------------
# Identities through a rendered crossing and a short occlusion


def _crossing_scenario() -> Scenario:
    """One level camera at the origin looking along +X. A walks across at 6 m, B the other way at 9 m:
    their bearings meet at about t = 3.5 s with A in front (a crossing in the image, in which A hides B).
    A 0.4 m pillar at 5 m hides A at about 2.3 s and B at about 5.3 s, each for about half a second."""
    cam = SimCamera("cam1", (0.0, 0.0, 1.5), yaw_deg=0.0, max_range_m=14.0)
    other = SimCamera("cam2", (0.0, 6.0, 1.5), yaw_deg=-40.0)
    a = Walker([(6.3, 3.5), (6.0, 3.5), (6.0, -3.5), (6.3, -3.5)], speed=1.0)
    b = Walker([(9.3, -3.5), (9.0, -3.5), (9.0, 3.5), (9.3, 3.5)], speed=1.0)
    return Scenario(site="cross", cameras=[cam, other], walls=[(5.0, 0.8, 5.0, 1.2)], wall_height_m=2.5,
                    walkers=[a, b])


def _ids_per_person(tracks: list[FrameTracks], gt: np.ndarray, radius: float = 0.5) -> dict[int, list[int]]:
    """For every ground-truth id, the track ids matched to it frame by frame (Hungarian, within radius)."""
    out: dict[int, list[int]] = {}
    for ft in tracks:
        rows = gt[(gt[:, 0] == ft.frame) & (gt[:, 6] > 0)]
        if len(rows) == 0 or len(ft.ids) == 0:
            continue
        d = np.linalg.norm(rows[:, None, 7:9] - ft.xy[None], axis=2)
        for r, c in zip(*linear_sum_assignment(np.where(d <= radius, d, 1e6)), strict=True):
            if d[r, c] <= radius:
                out.setdefault(int(rows[r, 1]), []).append(int(ft.ids[c]))
    return out


def test_identities_survive_a_crossing_and_a_short_occlusion() -> None:
    """The depth detector separates A and B until A covers B, the tracker coasts B through the crossing
    and the pillar. (The colour detector is not asked to: while the two overlap in the image their blobs
    merge, and the merged foot point lies between them; on the demo footage that costs identities, see
    test_track_eval_on_rendered_footage's IDF1.)"""
    sc = _crossing_scenario()
    cam = sc.camera("cam1")
    renderer = SceneRenderer(sc, cam, seed=5)
    times = np.arange(0.0, 8.0, 0.1)
    frames, gt = [], []
    for n, t in enumerate(times):
        rendered = renderer.render(pedestrian_positions(sc, float(t)), n)
        frames.append(Frame(float(t), rendered.image, rendered.depth))
        gt.extend(gt_rows(n + 1, rendered))
    gt_a = np.array(gt)
    # the footage really has the events: B hidden (no row, or conf 0) twice, at the crossing behind A and
    # behind the pillar, A once behind the pillar; each time for less than the tracker's 1 s of coasting
    for pid, spans in ((0, 1), (1, 2)):
        seen = np.array([np.any((gt_a[:, 0] == n + 1) & (gt_a[:, 1] == pid) & (gt_a[:, 6] > 0))
                         for n in range(len(times))])
        edges = np.flatnonzero(np.diff(seen.astype(int)))
        runs = [(int(a), int(b)) for a, b in zip(edges[::2] + 1, edges[1::2] + 1, strict=False)]
        assert seen[0] and seen[-1] and len(runs) == spans, (pid, runs)
        assert all(2 <= b - a <= 9 for a, b in runs), (pid, runs)
    k = cam.intrinsics.matrix()
    plane = ground_plane_from_tilt(cam.position[2])
    det = build_image_detector(SourceConfig(kind="simulated_images"), k=k, plane=plane, mapping=None,
                               background_depth=simulated_background_depth(renderer.background_depth),
                               default_surface_to_centre_m=SIM_SURFACE_TO_CENTRE_M)
    ids = _ids_per_person(_world_tracks(frames, det, cam), gt_a)
    assert set(ids) == {0, 1}
    for pid, seq in ids.items():
        assert len(seq) >= 50, (pid, len(seq))
        assert len(set(seq)) == 1, (pid, seq)  # one identity from its birth to the end
    assert set(ids[0]) != set(ids[1])


def _world_tracks(frames: list[Frame], det: ImageDetector, cam: SimCamera) -> list[FrameTracks]:
    """The tracker's visible tracks per frame on the world ground (the detector's camera-frame tracks mapped
    there)."""
    assert det.frame == "camera"
    trk = Tracker(TrackerConfig())
    r, c = camera_rotation(cam), np.asarray(cam.position, dtype=float)
    out = []
    for n, frame in enumerate(frames, start=1):
        d = det.detect(frame)
        shown = [tr for tr in trk.update(frame.t, d.positions, d.covs) if tr.updated]
        world = np.array([c + r @ tr.position for tr in shown]).reshape(-1, 3)
        out.append(FrameTracks(n, np.array([tr.id for tr in shown], dtype=np.int64), world[:, :2]))
    return out


# ----------------------------------------------------------------------------------------------------------
# coop track-eval on rendered footage of the demo scenario


@pytest.fixture(scope="module")
def demo_footage(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "cam1"
    write_footage(load_scenario(DEMO_SCENARIO), "cam1", 20.0, out)
    return out


def test_track_eval_on_rendered_footage(demo_footage: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Expected on 20 s of cam1 (3 walkers, 10 fps, empty-scene background given): the foot point through
    the homography is unbiased on the rendered cylinders, so matched tracks sit within about 0.1 m; misses
    are the tracker's 3-frame birth and the frames where two walkers pass each other at similar bearings
    and merge into one blob (they do so several times in cam1's view), which also costs identities: MOTA
    and recall stay high, IDF1 lower. A shifted ground truth and a pipeline without the homography's
    truth would fail these bounds (checked below)."""
    f = demo_footage
    code = coop(["track-eval", str(f / "rgb"), "--homography", str(f / "H.txt"), "--gt", str(f / "gt.txt"),
                 "--background", str(f / "background.png"), "--threshold", "25", "--low-threshold", "15", "--json"])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out)[:7] == ["mota", "idf1", "precision", "recall", "ground_err_median_m", "ground_err_p90_m", "fps"]
    assert out["frames"] == 200 and out["fps"] > 0
    assert out["precision"] >= 0.9 and out["recall"] >= 0.85
    assert out["mota"] >= 0.75 and out["idf1"] >= 0.45
    assert out["ground_err_median_m"] <= 0.12 and out["ground_err_p90_m"] <= 0.45


def test_track_eval_scores_react_to_wrong_truth(demo_footage: Path) -> None:
    """The same tracks against a ground truth moved 1.5 m (beyond the 1 m radius) score nothing, and
    against one whose identities swap halfway lose identity but not detection."""
    f = demo_footage
    gt = read_mot_gt(f / "gt.txt")
    det = build_image_detector(
        SourceConfig(kind="images", path=str(f / "rgb"), homography=str(f / "H.txt"), frame="ground",
                     detector=BackgroundSettings(method="image", background=str(f / "background.png"),
                                                 threshold=25.0, low_threshold=15.0)),
        k=None, plane=ground_plane_from_tilt(1.0),
        mapping=WithoutAreaLimit(HomographyMapping(np.loadtxt(f / "H.txt"))))
    tracks = track_frames(ImageFolderSource(f / "rgb"), det, TrackerConfig())[0].tracked
    good = score_tracks(gt, tracks)
    shifted = gt.copy()
    shifted[:, 7] += 1.5
    moved = score_tracks(shifted, tracks)
    assert good.recall >= 0.85 and moved.recall < 0.1 and moved.mota < 0.0
    swapped = gt.copy()
    late = gt[:, 0] > 100
    for a, b in ((0, 1), (1, 0)):  # walkers 0 and 1 exchange their ids from frame 101 on
        swapped[late & (gt[:, 1] == a), 1] = b
    s = score_tracks(swapped, tracks)
    assert s.recall == pytest.approx(good.recall) and s.id_switches >= good.id_switches + 1
    assert s.idf1 < good.idf1 - 0.1


@pytest.mark.parametrize("matrix", [np.zeros((3, 3)), np.diag([1.0, 1.0, 1e-11]),
                                    np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [1.0, 1.0, 1.0]])],
                         ids=["zero", "near-singular", "rank-2"])
def test_track_eval_refuses_a_singular_homography(demo_footage: Path, tmp_path: Path, matrix: np.ndarray,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 15 item 21: a singular homography ran and reported MOTA 0 (the zero matrix passed the old
    determinant test, a 1e-11-conditioned one too); it maps the image onto a line or a point: exit 2."""
    f = demo_footage
    h = tmp_path / "H.txt"
    np.savetxt(h, matrix)
    code = coop(["track-eval", str(f / "rgb"), "--homography", str(h), "--gt", str(f / "gt.txt"),
                 "--background", str(f / "background.png"), "--frames", "5", "--json"])
    captured = capsys.readouterr()
    assert code == 2 and captured.out == ""
    assert captured.err.strip() == f"coop track-eval: {h}: homography is singular (it maps the image onto a line or a point, not a plane)"
