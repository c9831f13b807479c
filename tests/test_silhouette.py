"""The silhouette detector on cases with known answers: the camera a ground homography implies, person boxes
explaining merged and split blobs, a person who stops (held) and one who stands like a statue (released),
and the tracker telling two people apart by what they wear."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from agent.config import TrackerConfig
from agent.detect.silhouette import (
    SilhouetteConfig,
    SilhouetteDetector,
    appearance,
    fit_people,
    foot_in_box,
    person_grid,
)
from agent.ground_mapping import apply_homography, camera_from_ground_homography, project
from agent.tracker import Tracker
from shared.errors import ConfigError

W, H = 640, 480


def _camera(f: float = 700.0, height_m: float = 6.0, pitch_deg: float = 35.0) -> tuple[np.ndarray, np.ndarray]:
    """A camera `height_m` above the ground (Z up) at the origin, looking along +Y pitched down: its (3, 4)
    projection matrix and its ground homography (u, v, 1) -> (X, Y, W)."""
    p = np.radians(pitch_deg)
    # camera axes in the world: x right = +X, z forward = (0, cos p, -sin p), y down = z x x
    z = np.array([0.0, np.cos(p), -np.sin(p)])
    x = np.array([1.0, 0.0, 0.0])
    y = np.cross(z, x)
    r = np.stack([x, y, z])
    c = np.array([0.0, 0.0, height_m])
    k = np.array([[f, 0.0, (W - 1) / 2.0], [0.0, f, (H - 1) / 2.0], [0.0, 0.0, 1.0]])
    proj = k @ np.c_[r, -r @ c]
    return proj, np.linalg.inv(proj[:, [0, 1, 3]])


def test_the_camera_a_ground_homography_implies() -> None:
    proj, h = _camera()
    got = camera_from_ground_homography(h, W, H)
    world = np.array([[x, y, zz] for x in (-3.0, 0.0, 4.0) for y in (6.0, 10.0, 18.0) for zz in (0.0, 0.9, 1.75)])
    np.testing.assert_allclose(project(got, world), project(proj, world), atol=0.05)
    # ground points go exactly through the homography's inverse
    px = project(got, np.c_[world[:, :2], np.zeros(len(world))])
    np.testing.assert_allclose(apply_homography(h, px), world[:, :2], atol=1e-9)
    # another focal length and tilt are recovered as well; an affine map (no perspective) is no camera
    proj2, h2 = _camera(f=1200.0, height_m=9.0, pitch_deg=20.0)
    np.testing.assert_allclose(project(camera_from_ground_homography(h2, W, H), world),
                               project(proj2, world), atol=0.05)
    with pytest.raises(ConfigError, match="no camera"):
        camera_from_ground_homography(np.array([[0.02, 0.0, -6.0], [0.0, -0.03, 20.0], [0.0, 0.0, 1.0]]), W, H)


def _grid(h: np.ndarray, scale: float = 0.5):  # type: ignore[no-untyped-def]
    return person_grid(h, W, H, scale=scale, step_px=1, person_height_m=1.75, person_width_m=0.45,
                       max_m_per_px=1.0)


def _paint(mask: np.ndarray, proj: np.ndarray, xy: tuple[float, float], scale: float, width_m: float = 0.4,
           height_m: float = 1.7) -> None:
    """A person-shaped block (the box of a width_m x height_m person) at ground point xy into a 0/1 mask."""
    foot = project(proj, np.array([[xy[0], xy[1], 0.0]]))[0]
    head = project(proj, np.array([[xy[0], xy[1], height_m]]))[0]
    side = project(proj, np.array([[xy[0] + width_m / 2, xy[1], 0.0]]))[0]
    half = (side[0] - foot[0]) * scale
    u = 0.5 * (foot[0] + head[0]) * scale
    mask[int(round(head[1] * scale)):int(round(foot[1] * scale)) + 1,
         int(round(u - half)):int(round(u + half)) + 1] = 1


def _found(mask: np.ndarray, h: np.ndarray, grid) -> np.ndarray:  # type: ignore[no-untyped-def]
    feet = []
    for k, _ in fit_people(mask, grid, 0.4, 10):
        foot = foot_in_box(mask, grid.boxes[k], grid.scale)
        feet.append(grid.foot_px[k] if foot is None else foot)
    return apply_homography(h, np.array(feet).reshape(-1, 2))


def test_person_boxes_explain_merged_and_split_blobs() -> None:
    proj, h = _camera()
    grid = _grid(h)
    rows, cols = grid.shape
    # two people side by side, 0.55 m apart: one blob, two people
    pair = np.zeros((rows, cols), np.uint8)
    _paint(pair, proj, (0.0, 10.0), 0.5)
    _paint(pair, proj, (0.55, 10.0), 0.5)
    got = _found(pair, h, grid)
    assert len(got) == 2
    err = np.linalg.norm(np.sort(got[:, 0])[:, None] - np.array([0.0, 0.55])[:, None], axis=1)
    assert np.all(err < 0.12) and np.all(np.abs(got[:, 1] - 10.0) < 0.25), got
    # one person behind a sign: a band across the middle is missing, two blobs, one person
    split = np.zeros((rows, cols), np.uint8)
    _paint(split, proj, (-2.0, 12.0), 0.5)
    ys = np.nonzero(split.any(axis=1))[0]
    split[ys[len(ys) // 3]:ys[len(ys) // 2], :] = 0
    got = _found(split, h, grid)
    assert len(got) == 1 and np.linalg.norm(got[0] - [-2.0, 12.0]) < 0.2, got
    # nothing person-sized: a speck and a thin line
    junk = np.zeros((rows, cols), np.uint8)
    junk[100:103, 100:103] = 1
    junk[50, :] = 1
    assert len(_found(junk, h, grid)) == 0


def test_a_too_coarse_ground_resolution_is_not_reported() -> None:
    proj, h = _camera()
    fine = person_grid(h, W, H, scale=0.5, step_px=2, person_height_m=1.75, person_width_m=0.45, max_m_per_px=1.0)
    coarse = person_grid(h, W, H, scale=0.5, step_px=2, person_height_m=1.75, person_width_m=0.45,
                         max_m_per_px=0.05)
    far = apply_homography(h, fine.foot_px)[:, 1]
    # the far rows (one pixel spans more than 5 cm of ground) are the ones left out
    assert coarse.usable.sum() < fine.usable.sum()
    assert far[~coarse.usable].min() > far[coarse.usable].max() - 1.0


def _scene(rng: np.random.Generator) -> np.ndarray:
    """A textured background: smooth blobs of colour plus sensor noise added per frame by `_frame`."""
    base = rng.integers(60, 200, size=(H // 16, W // 16, 3)).astype(np.uint8)
    return cv2.resize(base, (W, H), interpolation=cv2.INTER_LINEAR)


def _frame(bg: np.ndarray, proj: np.ndarray, people: list[tuple[float, float, bool]],
           rng: np.random.Generator) -> np.ndarray:
    """bg with a person (red coat, blue trousers) at each (X, Y, stirring): a stirring person's arms move
    (a band of their box changes from frame to frame), a statue's do not."""
    img = bg.astype(np.int16) + rng.integers(-3, 4, size=bg.shape)
    for x, y, stirring in people:
        m = np.zeros((H, W), np.uint8)
        _paint(m, proj, (x, y), 1.0)
        ys, xs = np.nonzero(m)
        mid = (ys.min() + ys.max()) // 2
        img[ys[ys < mid], xs[ys < mid]] = (40, 40, 170)
        img[ys[ys >= mid], xs[ys >= mid]] = (150, 60, 20)
        if stirring:
            band = (ys > ys.min() + 0.3 * (ys.max() - ys.min())) & (ys < mid)
            img[ys[band], xs[band]] = rng.integers(0, 120, size=(int(band.sum()), 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def _run(detector: SilhouetteDetector, frames: list[np.ndarray], fps: float) -> list[np.ndarray]:
    return [detector.detect(f, i / fps).positions[:, :2] for i, f in enumerate(frames)]


@pytest.mark.parametrize("stirring", [True, False])
def test_a_person_who_stops_is_held_while_they_stir(stirring: bool) -> None:
    """A walker crosses 3 m in 3 s and then stands for 8 s. Moving a little (arms), they stay detected: their
    box's background is held. As a statue (nothing in the box changes) they are released to MOG2, which
    learns them into its background. Without holding (moved_m out of reach) MOG2 absorbs even the stirring
    one: the check can fail."""
    rng = np.random.default_rng(3)
    proj, h = _camera()
    bg = _scene(rng)
    fps = 10.0
    path = [(-1.5 + 3.0 * min(i / 30.0, 1.0), 10.0, stirring or i < 30) for i in range(110)]
    frames = [bg.copy() for _ in range(10)] + [_frame(bg, proj, [p], rng) for p in path]

    def last_seconds(moved_m: float) -> list[int]:
        det = SilhouetteDetector(SilhouetteConfig(moved_m=moved_m), h)
        counts = [len(d) for d in _run(det, frames, fps)]
        return counts[-20:]  # the last 2 s, 6 s after the walker stopped

    held = last_seconds(1.0)
    unheld = last_seconds(100.0)
    assert all(c == 0 for c in unheld), unheld
    if stirring:
        assert all(c == 1 for c in held), held
    else:
        assert all(c == 0 for c in held), held


def test_walking_people_are_placed_where_they_stand() -> None:
    rng = np.random.default_rng(5)
    proj, h = _camera()
    bg = _scene(rng)
    det = SilhouetteDetector(SilhouetteConfig(), h)
    for i in range(60):  # the camera has watched the empty scene for 6 s
        det.detect(bg, i / 10.0)
    errors = []
    for i in range(30):
        truth = [(-2.0 + 0.1 * i, 9.0), (2.5, 14.0 - 0.1 * i)]
        d = det.detect(_frame(bg, proj, [(x, y, True) for x, y in truth], rng), 6.0 + i / 10.0)
        if i >= 3:
            assert len(d) == 2
            got = d.positions[:, :2]
            errors += [float(np.min(np.linalg.norm(got - t, axis=1))) for t in truth]
            assert d.appearance.shape == (2, 6)
    assert np.median(errors) < 0.15 and max(errors) < 0.4, errors


def test_appearance_describes_coat_and_trousers() -> None:
    bgr = np.zeros((40, 20, 3), np.uint8)
    bgr[:20] = (40, 40, 170)  # red coat
    bgr[20:] = (150, 60, 20)  # blue trousers
    mask = np.ones((40, 20), np.uint8)
    mask[:, :5] = 0
    bgr[:, :5] = 255  # background left of the person: not part of the description
    want = np.r_[cv2.cvtColor(bgr[:1, 10:11], cv2.COLOR_BGR2LAB)[0, 0], cv2.cvtColor(bgr[39:, 10:11], cv2.COLOR_BGR2LAB)[0, 0]]
    np.testing.assert_allclose(appearance(bgr, mask, np.array([[0, 0, 20, 40]])), [want])


def test_the_tracker_tells_people_apart_by_what_they_wear() -> None:
    """Two walkers meet head-on and turn back where they met. By position alone, constant velocity carries
    each track through the meeting onto the other person; with appearance each track stays on its person."""
    red, blue = np.array([60.0, 170, 150, 50, 128, 128]), np.array([60.0, 128, 90, 50, 128, 128])

    def tracks_per_colour(weight: float) -> set[tuple[int, ...]]:
        trk = Tracker(TrackerConfig(accel_std=1.0, appearance_weight=weight))
        seen: dict[int, set[int]] = {}
        for i in range(40):
            t = i / 7.0
            x = abs(1.5 - 0.1 * i)  # 1.5 m from the meeting point, walks to it and back
            pos = np.array([[-x - 0.05, 0.0, 0.0], [x + 0.05, 0.0, 0.0]])
            covs = np.broadcast_to(0.15**2 * np.eye(3), (2, 3, 3))
            trk.update(t, pos, covs, np.stack([red, blue]))
            for tr in trk.tracks:
                if tr.updated:
                    j = int(np.argmin(np.linalg.norm(pos - tr.position, axis=1)))
                    seen.setdefault(tr.id, set()).add(j)
        return {tuple(sorted(v)) for v in seen.values()}

    assert tracks_per_colour(1.0) == {(0,), (1,)}
    assert tracks_per_colour(0.0) != {(0,), (1,)}
