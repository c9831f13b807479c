"""Background-subtraction person detector: the real ETH hotel frame against its annotations, rendered
upright figures seen by a calibrated camera (foot point, height, splitting, size filter), and the depth
variant on real TUM depth."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from agent.detect.background import BackgroundDetector, BackgroundDetectorConfig, illumination_gain
from agent.detect.base import Detections, PersonSizeLimits
from agent.detect.depth import DepthDetectorConfig, DepthForegroundDetector
from agent.ground_mapping import (
    CameraGroundMapping,
    HomographyMapping,
    camera_to_pixels,
    ground_plane_from_tilt,
    pixels_to_ground_camera,
    read_homography,
)
from shared.errors import ConfigError
from tests.images import read_image

MATCH_RADIUS_M = 1.0  # the match radius on the ground plane
# The README's naive pipeline (thresholded difference, blob centroids) scores 0.44 m (frame 11) and
# 0.46 m (frame 21) median error, nearest blob within 1.5 m.
CENTROID_BASELINE_MEDIAN_M = 0.44


def _match(gt: np.ndarray, det: np.ndarray, radius: float) -> np.ndarray:
    """One-to-one (Hungarian) matching within `radius`; returns the matched distances."""
    if len(det) == 0:
        return np.zeros(0)
    d = np.linalg.norm(gt[:, None, :] - det[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(np.where(d <= radius, d, 1e6))
    dist = d[rows, cols]
    return dist[dist <= radius]


def _segment_distance(a: np.ndarray, b: np.ndarray, det: np.ndarray) -> np.ndarray:
    """(P, D) distance from each detection to each person's annotated path segment a -> b."""
    ab = b - a
    t = ((det[None] - a[:, None]) * ab[:, None]).sum(axis=2) / np.maximum((ab ** 2).sum(axis=1), 1e-12)[:, None]
    closest = a[:, None] + np.clip(t, 0, 1)[..., None] * ab[:, None]
    return np.linalg.norm(closest - det[None], axis=2)


class Hotel:
    def __init__(self, video_dir: Path) -> None:
        d = video_dir / "eth_hotel_frame"
        self.ref = read_image(str(d / "reference.png"))
        self.bg = read_image(str(d / "bg.png"))
        self.mapping = HomographyMapping(read_homography(d / "H.txt", order="rowcol"))
        self.obs = np.loadtxt(d / "obsmat.txt")
        # the walkway: leaves out the tram (top) and the balcony rail (bottom), as the data's README does
        self.roi = np.zeros(self.ref.shape[:2], np.uint8)
        self.roi[110:501] = 1

    def people(self, frame: int) -> np.ndarray:
        rows = self.obs[self.obs[:, 0] == frame]
        return rows[:, [2, 4]]  # pos_x, pos_y: columns 3 and 5

    def both(self) -> tuple[np.ndarray, np.ndarray]:
        """Frame-11 and frame-21 positions of the people annotated in both frames (same order)."""
        f11, f21 = self.obs[self.obs[:, 0] == 11], self.obs[self.obs[:, 0] == 21]
        ids = np.intersect1d(f11[:, 1], f21[:, 1])
        a = np.array([f11[f11[:, 1] == i][0, [2, 4]] for i in ids])
        b = np.array([f21[f21[:, 1] == i][0, [2, 4]] for i in ids])
        return a, b


@pytest.fixture(scope="module")
def hotel(video_dir: Path) -> Hotel:
    return Hotel(video_dir)


def _image_detector(hotel: Hotel, anchor: str) -> BackgroundDetector:
    # ETH's H.txt and annotations refer to the HEAD point in the image (see test_eth_annotations_mark_heads)
    cfg = BackgroundDetectorConfig(method="image", threshold=50.0, low_threshold=40.0, anchor=anchor)  # type: ignore[arg-type]
    return BackgroundDetector(cfg, hotel.mapping, background=hotel.bg, roi=hotel.roi)


def test_finds_the_annotated_people_in_the_real_hotel_frame(hotel: Hotel) -> None:
    det = _image_detector(hotel, "head").detect(hotel.ref)
    assert det.frame == "ground" and det.positions.shape[1] == 3
    assert np.all(det.positions[:, 2] == 0) and np.all((det.confidence > 0) & (det.confidence <= 1))
    report = []
    for frame in (11, 21):
        gt = hotel.people(frame)
        dist = _match(gt, det.positions[:, :2], MATCH_RADIUS_M)
        report.append(f"frame {frame}: {len(dist)}/{len(gt)} within {MATCH_RADIUS_M} m, "
                      f"median {np.median(dist):.3f} m")
        assert len(dist) / len(gt) >= 0.9
        assert np.median(dist) < CENTROID_BASELINE_MEDIAN_M - 0.04
    # the frame lies between annotations 11 and 21: distance to each person's path between them
    a, b = hotel.both()
    seg = _segment_distance(a, b, det.positions[:, :2])
    rows, cols = linear_sum_assignment(np.where(seg <= MATCH_RADIUS_M, seg, 1e6))
    on_path = seg[rows, cols][seg[rows, cols] <= MATCH_RADIUS_M]
    report.append(f"path 11-21: {len(on_path)}/{len(a)}, median {np.median(on_path):.3f} m")
    print("; ".join(report))
    assert len(on_path) == len(a)
    assert np.median(on_path) <= 0.20


def test_eth_annotations_mark_heads(hotel: Hotel) -> None:
    """The ETH homography/annotations refer to the head point: the head anchor beats foot and centroid."""
    medians = {}
    for anchor in ("head", "centroid", "foot"):
        det = _image_detector(hotel, anchor).detect(hotel.ref)
        medians[anchor] = float(np.median(_match(hotel.people(21), det.positions[:, :2], MATCH_RADIUS_M)))
    print({k: round(v, 3) for k, v in medians.items()})
    assert medians["head"] < medians["centroid"] < medians["foot"]


def test_mog2_learns_the_hotel_background(hotel: Hotel) -> None:
    """MOG2 taught by 30 noisy copies of the empty scene finds the people of the real frame."""
    cfg = BackgroundDetectorConfig(method="mog2", history=50, anchor="head")
    det = BackgroundDetector(cfg, hotel.mapping, roi=hotel.roi)
    rng = np.random.default_rng(0)
    for _ in range(30):
        noisy = hotel.bg.astype(np.int16) + rng.normal(0, 2, hotel.bg.shape).astype(np.int16)
        assert len(det.detect(np.clip(noisy, 0, 255).astype(np.uint8))) == 0
    found = det.detect(hotel.ref)
    d11 = _match(hotel.people(11), found.positions[:, :2], MATCH_RADIUS_M)
    d21 = _match(hotel.people(21), found.positions[:, :2], MATCH_RADIUS_M)
    print(f"mog2: frame 11 {len(d11)}/10 median {np.median(d11):.3f} m; "
          f"frame 21 {len(d21)}/6 median {np.median(d21):.3f} m")
    assert len(d11) >= 8 and len(d21) >= 5
    assert np.median(d21) < CENTROID_BASELINE_MEDIAN_M


def test_illumination_gain_follows_a_lighting_change(hotel: Hotel) -> None:
    darker = (hotel.bg.astype(np.float32) * 0.7).astype(np.uint8)
    gain = illumination_gain(darker, hotel.bg, 16, 5)
    assert float(np.median(gain)) == pytest.approx(0.7, abs=0.03)
    cfg = BackgroundDetectorConfig(method="image")
    # a 30 % darker empty scene: no people with compensation, a flood of foreground without
    assert len(BackgroundDetector(cfg, hotel.mapping, hotel.bg, roi=hotel.roi).detect(darker)) == 0
    raw, _ = BackgroundDetector(BackgroundDetectorConfig(method="image", illumination_cell_px=0), hotel.mapping,
                                hotel.bg, roi=hotel.roi).foreground(darker)
    assert np.count_nonzero(raw) > 0.2 * np.count_nonzero(hotel.roi)


# ----------------------------------------------------------------------------------------------------------
# Rendered upright figures, calibrated camera: the foot point and the size filter in metres

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
PLANE = ground_plane_from_tilt(3.0, pitch_deg=30.0)


def _draw_box(image: np.ndarray, foot: np.ndarray, height: float, width: float, depth: float,
              colour: tuple[int, int, int]) -> None:
    """Render an upright box standing on the ground at `foot` (camera frame) as a filled silhouette."""
    up = PLANE.up
    across = np.cross(up, foot)
    across /= np.linalg.norm(across)
    along = np.cross(across, up)
    corners = [foot + sx * 0.5 * width * across + sz * 0.5 * depth * along + h * up
               for sx in (-1, 1) for sz in (-1, 1) for h in (0.0, height)]
    px = camera_to_pixels(np.array(corners), K)
    cv2.fillConvexPoly(image, cv2.convexHull(np.round(px).astype(np.int32)), colour)


def _ground(u: float, v: float) -> np.ndarray:
    return pixels_to_ground_camera(np.array([[u, v]]), K, None, PLANE)[0]


@pytest.fixture(scope="module")
def scene_bg(video_dir: Path) -> np.ndarray:
    """A real background (the hotel pavement) seen by the 640x480 calibrated camera of these tests."""
    bg = read_image(str(video_dir / "eth_hotel_frame" / "bg.png"))
    return cv2.resize(bg[150:450, 100:500], (640, 480))


def _camera_detector(scene_bg: np.ndarray) -> BackgroundDetector:
    return BackgroundDetector(BackgroundDetectorConfig(method="image", illumination_cell_px=0),
                              CameraGroundMapping(K, None, PLANE), background=scene_bg)


def test_foot_point_and_height_of_a_rendered_person(scene_bg: np.ndarray) -> None:
    img = scene_bg.copy()
    foot = _ground(250.0, 380.0)
    _draw_box(img, foot, height=1.75, width=0.5, depth=0.2, colour=(20, 200, 240))
    _draw_box(img, _ground(450.0, 330.0), height=0.35, width=0.35, depth=0.35, colour=(240, 60, 20))  # a bag
    det = _camera_detector(scene_bg).detect(img)
    assert len(det) == 1 and det.frame == "camera"
    # the foot point is the front bottom edge, 0.1 m in front of the box centre
    assert np.linalg.norm(det.positions[0] - foot) < 0.15
    assert det.height_m[0] == pytest.approx(1.75, abs=0.12)
    assert det.width_m[0] == pytest.approx(0.5, abs=0.12)


def test_side_by_side_pair_is_split(scene_bg: np.ndarray) -> None:
    img = scene_bg.copy()
    left = _ground(300.0, 400.0)
    across = np.cross(PLANE.up, left)
    across /= np.linalg.norm(across)
    for offset, colour in ((-0.27, (20, 200, 240)), (0.27, (30, 220, 60))):
        _draw_box(img, left + offset * across, height=1.7, width=0.5, depth=0.2, colour=colour)
    det = _camera_detector(scene_bg).detect(img)
    assert len(det) == 2
    got = det.positions[np.argsort(det.positions @ across)]
    for p, offset in zip(got, (-0.27, 0.27), strict=True):
        assert np.linalg.norm(p - (left + offset * across)) < 0.2


def test_config_errors() -> None:
    with pytest.raises(ConfigError, match="'method'"):
        BackgroundDetectorConfig(method="sift")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="low_threshold"):
        BackgroundDetectorConfig(threshold=20, low_threshold=30)
    with pytest.raises(ConfigError, match="min_height_m < max_height_m"):
        PersonSizeLimits(min_height_m=2.0, max_height_m=1.0)
    with pytest.raises(ConfigError, match="needs a background image"):
        BackgroundDetector(BackgroundDetectorConfig(method="image"), HomographyMapping(np.eye(3)))


# ----------------------------------------------------------------------------------------------------------
# Depth foreground on real TUM depth

TUM_K = np.array([[517.3, 0.0, 318.6], [0.0, 516.5, 255.3], [0.0, 0.0, 1.0]])


def _tum_depth(multiview_dir: Path, name: str) -> np.ndarray:
    raw = read_image(str(multiview_dir / "tum_fr1_xyz" / "depth" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
    d = raw.astype(np.float32) / 5000.0
    d[raw == 0] = np.nan
    return d


def _insert_slab(depth: np.ndarray, centre: np.ndarray, height: float, width: float) -> np.ndarray:
    """A flat upright figure (constant z) z-tested into a depth image, as a depth camera would see it."""
    x0, y0, z = centre
    top = camera_to_pixels(np.array([[x0 - width / 2, y0 - height / 2, z]]), TUM_K)[0]
    bot = camera_to_pixels(np.array([[x0 + width / 2, y0 + height / 2, z]]), TUM_K)[0]
    out = depth.copy()
    u0, v0 = np.ceil(top).astype(int)
    u1, v1 = np.floor(bot).astype(int)
    region = out[v0:v1 + 1, u0:u1 + 1]
    nearer = ~(region <= z)  # NaN (no return) or farther: the figure is in front
    region[nearer] = z
    return out


def test_depth_detector_on_real_depth(multiview_dir: Path) -> None:
    """Real Kinect depth of a desk: nothing found between two real frames; a figure z-tested into the
    scene is found at its 3-D place with its size. The scene is a desk at about 1 m, so the figure and
    the size limits are desk-scale (0.6 m tall at 0.8 m): the same code with person limits serves a room."""
    bg = _tum_depth(multiview_dir, "1305031102.160407")
    later = _tum_depth(multiview_dir, "1305031102.262886")  # 0.1 s later, camera moved 3.7 cm
    people = DepthForegroundDetector(DepthDetectorConfig(), TUM_K, ground_plane_from_tilt(1.0))
    people.set_background(bg)
    assert len(people.detect(later)) == 0  # sensor noise and a small camera motion are no people
    limits = PersonSizeLimits(min_height_m=0.4, max_height_m=0.8, min_width_m=0.15, max_width_m=0.5)
    det = DepthForegroundDetector(DepthDetectorConfig(size=limits), TUM_K, ground_plane_from_tilt(1.0))
    det.set_background(bg)
    assert len(det.detect(bg)) == 0
    centre = np.array([0.05, 0.0, 0.8])
    found = det.detect(_insert_slab(bg, centre, height=0.6, width=0.25))
    assert len(found) == 1 and found.frame == "camera"
    np.testing.assert_allclose(found.positions[0], centre, atol=0.02)
    assert found.height_m[0] == pytest.approx(0.6, abs=0.04)
    assert found.width_m[0] == pytest.approx(0.25, abs=0.04)
    assert len(det.detect(_insert_slab(bg, centre, height=0.2, width=0.15))) == 0  # too short
    assert len(det.detect(_insert_slab(bg, centre, height=0.6, width=0.8))) == 0  # too wide


def test_detections_empty() -> None:
    e = Detections.empty("ground")
    assert len(e) == 0 and e.positions.shape == (0, 3)
