"""Rendered footage: the fast compositor equals the reference ray-caster, its ground truth matches the
labels it renders, the ground homography is the camera's, and `coop render-footage` writes footage the
real sources read."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agent.ground_mapping import apply_homography
from agent.sim.footage import SceneRenderer, ground_homography, gt_rows
from agent.sim.render import render
from agent.sim.simulator import pedestrian_positions, project
from agent.sources import ImageFolderSource, TumRgbdSource
from agent.track_eval import read_mot_gt
from shared.cli import main as coop
from shared.config import DEMO_SCENARIO
from shared.scenario import Scenario, load_scenario, world_to_camera


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario(DEMO_SCENARIO)


@pytest.mark.parametrize("camera, t", [("cam1", 3.0), ("cam1", 11.0), ("cam2", 5.0)])
def test_compositor_equals_the_reference_renderer(scenario: Scenario, camera: str, t: float) -> None:
    """Static scene once + pedestrians in their boxes gives the very pixels of the full ray-cast (cam2 at
    t = 5 s has people hidden behind the wall: their z-test against the scene must match too)."""
    cam = scenario.camera(camera)
    people = pedestrian_positions(scenario, t)
    image, depth, labels = render(scenario, cam, people, noise_seed=None)
    frame = SceneRenderer(scenario, cam, image_noise=0.0, depth_noise=False, range_limit=False).render(people)
    assert np.array_equal(frame.labels, labels)
    assert np.array_equal(frame.depth, depth)
    assert np.array_equal(frame.image, image)
    assert (labels >= 0).sum() > 1000  # people are in view: the comparison is not of empty scenes


def test_noise_is_per_frame_and_repeatable(scenario: Scenario) -> None:
    cam = scenario.camera("cam1")
    people = pedestrian_positions(scenario, 4.0)
    a = SceneRenderer(scenario, cam, seed=3).render(people, 7)
    b = SceneRenderer(scenario, cam, seed=3).render(people, 7)
    c = SceneRenderer(scenario, cam, seed=3).render(people, 8)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.depth, b.depth)
    diff = a.image.astype(int) - c.image.astype(int)
    assert 1.5 < diff.std() / np.sqrt(2) < 2.5  # sigma 2 grey levels, fresh each frame
    # depth noise follows sigma = a + b z^2, and the range limit leaves no return beyond max_range_m
    far = (a.depth > 8) & (c.depth > 8)
    z = a.depth[far]
    rel = (a.depth[far] - c.depth[far]) / np.sqrt(2) / (cam.depth_noise_a + cam.depth_noise_b * z * z)
    assert 0.8 < rel.std() < 1.2
    assert a.depth.max() <= cam.max_range_m and (a.depth == 0).sum() > 1000


def test_gt_rows_match_the_rendered_labels(scenario: Scenario) -> None:
    cam = scenario.camera("cam2")  # the wall hides people from cam2: visible, partly and wholly hidden ones
    r = SceneRenderer(scenario, cam)
    seen_hidden = seen_visible = 0
    for n, t in enumerate(np.arange(0.0, 30.0, 1.0)):
        people = pedestrian_positions(scenario, float(t))
        frame = r.render(people, n)
        _, _, ref_labels = render(scenario, cam, people, noise_seed=None) if n % 10 == 0 else (None, None, frame.labels)
        assert np.array_equal(ref_labels, frame.labels)
        rows = {int(row[1]): row for row in gt_rows(n + 1, frame)}
        for pid, xy in people.items():
            mask = frame.labels == pid
            if not mask.any():
                assert pid not in rows  # wholly hidden or out of view: no row
                seen_hidden += 1
                continue
            row = rows[pid]
            ys, xs = np.nonzero(mask)
            assert row[0] == n + 1
            assert row[2:6] == (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
            np.testing.assert_allclose(row[7:10], [xy[0], xy[1], 0.0])
            view = next(p for p in frame.people if p.pid == pid)
            assert view.visible_px == mask.sum() <= view.full_px
            assert row[6] == (1.0 if view.visibility >= 0.3 and view.visible_px >= 40 else 0.0)
            seen_visible += 1
    assert seen_hidden > 5 and seen_visible > 20


def test_ground_homography_maps_pixels_to_the_world_ground(scenario: Scenario) -> None:
    for name in ("cam1", "cam2"):
        cam = scenario.camera(name)
        h = ground_homography(cam)
        ground = np.array([[6.0, -2.0, 0.0], [9.5, 1.0, 0.0], [12.0, 3.0, 0.0]])
        px = project(cam, world_to_camera(cam, ground))
        np.testing.assert_allclose(apply_homography(h, px), ground[:, :2], atol=1e-6)


def test_render_footage_command_writes_what_the_sources_read(scenario: Scenario, tmp_path: Path) -> None:
    out = tmp_path / "cam1"
    assert coop(["render-footage", "--camera", "cam1", "--duration", "1.5", "--start", "2.0", "--out", str(out),
                 "--video"]) == 0
    info = json.loads((out / "info.json").read_text())
    assert info["frames"] == 15 and info["fps"] == 10 and info["homography"]["order"] == "uv"
    tum = list(TumRgbdSource(out, depth_scale=info["depth_scale"]))
    folder = list(ImageFolderSource(out / "rgb"))
    assert len(tum) == len(folder) == 15
    np.testing.assert_allclose([f.t for f in tum], 2.0 + np.arange(15) / 10.0, atol=1e-6)
    assert all(f.depth is not None and f.depth.dtype == np.float32 for f in tum)
    # the written frames are the renderer's (PNG is lossless; depth to the millimetre)
    cam = scenario.camera("cam1")
    frame = SceneRenderer(scenario, cam, seed=0).render(pedestrian_positions(scenario, 2.3), 3)
    assert np.array_equal(folder[3].image, frame.image)
    d = tum[3].depth
    assert d is not None
    valid = frame.depth > 0
    assert np.all(np.isnan(d[~valid])) and np.abs(d[valid] - frame.depth[valid]).max() <= 0.0006
    gt = read_mot_gt(out / "gt.txt")
    expect = np.array(gt_rows(4, frame))
    np.testing.assert_allclose(gt[gt[:, 0] == 4], expect, atol=1e-4)
    assert set(np.unique(gt[:, 0]).astype(int)) <= set(range(1, 16))
    np.testing.assert_allclose(np.loadtxt(out / "H.txt"), ground_homography(cam), rtol=1e-8)
    np.testing.assert_allclose(np.loadtxt(out / "K.txt"), cam.intrinsics.matrix(), atol=1e-6)
    assert (out / "video.avi").stat().st_size > 10_000 and (out / "background.png").is_file()
