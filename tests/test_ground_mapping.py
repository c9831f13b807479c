"""Ground mapping: the ETH (row, col) homography trap on the real hotel frame, camera-over-ground geometry,
and depth back-projection on real TUM depth."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from agent.ground_mapping import (
    CameraGroundMapping,
    GroundPlane,
    HomographyMapping,
    apply_homography,
    backproject_depth,
    backproject_depth_image,
    bird_eye,
    camera_to_pixels,
    ground_plane_from_tilt,
    height_above_plane,
    homography_jacobian,
    homography_uv_from_rowcol,
    pixels_to_ground_camera,
    read_homography,
)
from shared.errors import ConfigError
from tests.images import read_image

TUM_K = np.array([[517.3, 0.0, 318.6], [0.0, 516.5, 255.3], [0.0, 0.0, 1.0]])
TUM_DIST = np.array([0.2624, -0.9531, -0.0054, 0.0026, 1.1633])


def _hotel(video_dir: Path) -> Path:
    return video_dir / "eth_hotel_frame"


def _foreground_at(diff: np.ndarray, pixels: np.ndarray, radius: int = 6) -> np.ndarray:
    """Largest image/background difference within `radius` of each pixel (0 outside the image)."""
    out = np.zeros(len(pixels))
    h, w = diff.shape
    for i, (u, v) in enumerate(np.round(pixels).astype(int)):
        if 0 <= u < w and 0 <= v < h:
            out[i] = diff[max(0, v - radius):v + radius + 1, max(0, u - radius):u + radius + 1].max()
    return out


def test_eth_homography_takes_row_col(video_dir: Path) -> None:
    """Projected into the real frame, the annotated people land on foreground only in the (row, col) reading."""
    d = _hotel(video_dir)
    ref, bg = read_image(str(d / "reference.png")), read_image(str(d / "bg.png"))
    diff = cv2.absdiff(cv2.GaussianBlur(ref, (5, 5), 0), cv2.GaussianBlur(bg, (5, 5), 0)).max(axis=2)
    obs = np.loadtxt(d / "obsmat.txt")
    ground = obs[obs[:, 0] == 21][:, [2, 4]]  # columns 3 and 5: pos_x, pos_y
    right = read_homography(d / "H.txt", order="rowcol")
    wrong = read_homography(d / "H.txt", order="uv")
    on_person_right = _foreground_at(diff, apply_homography(np.linalg.inv(right), ground)) > 40
    on_person_wrong = _foreground_at(diff, apply_homography(np.linalg.inv(wrong), ground)) > 40
    assert on_person_right.mean() == 1.0, on_person_right
    assert on_person_wrong.sum() <= 2, on_person_wrong  # 2 of 6 fall on the changed balcony rail


def test_rowcol_conversion_swaps_the_pixel_order() -> None:
    rng = np.random.default_rng(1)
    h_rc = rng.normal(size=(3, 3)) + np.eye(3) * 3
    h_uv = homography_uv_from_rowcol(h_rc)
    uv = rng.uniform(0, 500, size=(20, 2))
    np.testing.assert_allclose(apply_homography(h_uv, uv), apply_homography(h_rc, uv[:, ::-1]), rtol=1e-12)


def test_homography_round_trip_jacobian_and_horizon() -> None:
    h = np.array([[0.02, 0.001, -3.0], [0.0005, 0.03, -5.0], [1e-5, 2e-4, 0.5]])
    rng = np.random.default_rng(2)
    px = rng.uniform(0, 700, size=(50, 2))
    back = apply_homography(np.linalg.inv(h), apply_homography(h, px))
    np.testing.assert_allclose(back, px, atol=1e-8)
    jac = homography_jacobian(h, px)
    eps = 1e-4
    for k in range(2):
        step = np.zeros(2)
        step[k] = eps
        numeric = (apply_homography(h, px + step) - apply_homography(h, px - step)) / (2 * eps)
        np.testing.assert_allclose(jac[:, :, k], numeric, rtol=1e-5, atol=1e-10)
    # a pixel on the line W = 0 (the plane's horizon) has no position
    u = 100.0
    v_horizon = -(h[2, 0] * u + h[2, 2]) / h[2, 1]
    assert np.all(np.isnan(apply_homography(h, np.array([[u, v_horizon]]))))


def test_homography_mapping_measures_width_and_area() -> None:
    m = HomographyMapping(np.diag([0.01, 0.01, 1.0]))  # 1 cm per pixel
    foot = np.array([[100.0, 200.0]])
    height, width = m.person_size(foot, foot - [0, 50], np.array([50.0]))
    assert np.isnan(height[0])
    assert width[0] == pytest.approx(0.5)
    assert m.pixel_area_m2(foot)[0] == pytest.approx(1e-4)
    np.testing.assert_allclose(m.to_position(foot), [[1.0, 2.0, 0.0]])
    assert m.frame == "ground"
    tilted = HomographyMapping(np.eye(3), down_vp=(100.0, 1000.0))
    np.testing.assert_allclose(tilted.down_direction(np.array([[100.0, 0.0]])), [[0.0, 1.0]])


def test_read_homography_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        read_homography(tmp_path / "missing.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2\n3 4\n")
    with pytest.raises(ConfigError, match="3x3"):
        read_homography(bad)
    singular = tmp_path / "singular.txt"
    singular.write_text("1 2 3\n2 4 6\n0 0 1\n")
    with pytest.raises(ConfigError, match="singular"):
        read_homography(singular)


def test_level_camera_ray_meets_the_floor() -> None:
    plane = ground_plane_from_tilt(1.5)
    np.testing.assert_allclose(plane.up, [0.0, -1.0, 0.0], atol=1e-12)
    k = TUM_K
    # a point on the floor 5 m ahead, 1 m to the right: pixel by the pinhole model
    p = np.array([1.0, 1.5, 5.0])
    uv = np.array([[k[0, 0] * p[0] / p[2] + k[0, 2], k[1, 1] * p[1] / p[2] + k[1, 2]]])
    np.testing.assert_allclose(pixels_to_ground_camera(uv, k, None, plane), [p], atol=1e-9)
    # at and above the horizon there is no ground
    assert np.all(np.isnan(pixels_to_ground_camera(np.array([[300.0, 255.3], [300.0, 100.0]]), k, None, plane)))


def test_tilt_conventions() -> None:
    np.testing.assert_allclose(ground_plane_from_tilt(2.0, pitch_deg=90).up, [0, 0, -1], atol=1e-12)
    # rolled by +90 degrees (camera x turned towards its y), world up is the camera's -x
    np.testing.assert_allclose(ground_plane_from_tilt(2.0, roll_deg=90).up, [-1, 0, 0], atol=1e-12)
    with pytest.raises(ConfigError, match="height_m"):
        GroundPlane(up=np.array([0.0, -1.0, 0.0]), height_m=0.0)


def test_distorted_round_trip_on_a_tilted_camera() -> None:
    """Ground points -> distorted pixels (projectPoints) -> back to the ground, with TUM's real distortion."""
    plane = ground_plane_from_tilt(3.0, pitch_deg=25.0, roll_deg=4.0)
    rng = np.random.default_rng(3)
    # random pixels in the lower image, their ground points, then back through the distortion
    px = np.c_[rng.uniform(40, 600, 40), rng.uniform(300, 470, 40)]
    ground = pixels_to_ground_camera(px, TUM_K, TUM_DIST, plane)
    assert np.all(np.isfinite(ground))
    np.testing.assert_allclose(height_above_plane(ground, plane), 0.0, atol=1e-9)
    np.testing.assert_allclose(camera_to_pixels(ground, TUM_K, TUM_DIST), px, atol=0.02)
    # bird's-eye coordinates keep distances on the ground
    be = bird_eye(ground, plane)
    np.testing.assert_allclose(np.linalg.norm(be[1:] - be[:-1], axis=1),
                               np.linalg.norm(ground[1:] - ground[:-1], axis=1), rtol=1e-9)


def test_camera_mapping_measures_a_standing_person() -> None:
    plane = ground_plane_from_tilt(3.0, pitch_deg=30.0)
    m = CameraGroundMapping(k=TUM_K, dist=None, plane=plane)
    foot_3d = pixels_to_ground_camera(np.array([[400.0, 400.0]]), TUM_K, None, plane)[0]
    head_3d = foot_3d + 1.75 * plane.up
    foot_px, head_px = camera_to_pixels(np.stack([foot_3d, head_3d]), TUM_K)
    width_px = 0.5 * TUM_K[0, 0] / foot_3d[2]
    height, width = m.person_size(foot_px[None], head_px[None], np.array([width_px]))
    assert height[0] == pytest.approx(1.75, abs=1e-6)
    assert width[0] == pytest.approx(0.5, rel=1e-9)
    down = m.down_direction(foot_px[None])[0]
    expected = (foot_px - head_px) / np.linalg.norm(foot_px - head_px)
    assert float(down @ expected) > 0.999
    np.testing.assert_allclose(m.to_position(foot_px[None])[0], foot_3d, atol=1e-9)
    assert m.frame == "camera"


def test_backprojection_of_real_tum_depth(multiview_dir: Path) -> None:
    d = multiview_dir / "tum_fr1_xyz"
    raw = read_image(str(d / "depth" / "1305031102.160407.png"), cv2.IMREAD_UNCHANGED)
    depth = raw.astype(np.float32) / 5000.0
    depth[raw == 0] = np.nan
    pts, px = backproject_depth_image(depth, TUM_K)
    assert len(pts) == int(np.count_nonzero(raw))
    np.testing.assert_allclose(pts[:, 2], raw[raw > 0] / 5000.0, rtol=1e-6)
    np.testing.assert_allclose(camera_to_pixels(pts[::997], TUM_K), px[::997], atol=1e-6)
    # with the lens distortion: a sample of pixels goes out and comes back
    sample = px[::4999]
    back = camera_to_pixels(backproject_depth(sample, depth[sample[:, 1].astype(int), sample[:, 0].astype(int)],
                                              TUM_K, TUM_DIST), TUM_K, TUM_DIST)
    np.testing.assert_allclose(back, sample, atol=0.02)
    # a desk scene: metres, mostly between half a metre and four
    assert 0.5 < float(np.median(pts[:, 2])) < 4.0
