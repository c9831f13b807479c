"""Frame sources on real files: a video written from the real ETH frames, the TUM image folder, the
(partial) TUM RGB-D layout."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from agent.sources import (
    Frame,
    ImageFolderSource,
    TumRgbdSource,
    VideoSource,
    associate_nearest,
    parse_capture_spec,
    read_tum_list,
    timestamp_from_name,
)
from shared.errors import ConfigError
from tests.images import read_image


def _hotel_frames(video_dir: Path) -> list[np.ndarray]:
    d = video_dir / "eth_hotel_frame"
    return [read_image(str(d / "bg.png")), read_image(str(d / "reference.png"))]


@pytest.fixture
def hotel_video(video_dir: Path, tmp_path: Path) -> tuple[Path, list[np.ndarray]]:
    """A 6-frame MJPG video at 12.5 fps written from the real hotel frames, alternating bg / reference."""
    frames = _hotel_frames(video_dir)
    path = tmp_path / "hotel.avi"
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 12.5, (w, h))
    assert writer.isOpened()
    written = [frames[i % 2] for i in range(6)]
    for f in written:
        writer.write(f)
    writer.release()
    return path, written


def test_video_file_timestamps_from_the_container(hotel_video: tuple[Path, list[np.ndarray]]) -> None:
    path, written = hotel_video
    with VideoSource(str(path)) as src:
        assert src.mode == "container"
        frames = list(src)
    assert len(frames) == 6
    np.testing.assert_allclose([f.t for f in frames], np.arange(6) * 0.08, atol=1e-6)
    for f, w in zip(frames, written, strict=True):
        assert f.image.dtype == np.uint8 and f.image.shape == w.shape and f.depth is None
        # MJPG is lossy, but the frame read back is the frame written (bg and reference differ by far more)
        assert float(np.mean(cv2.absdiff(f.image, w))) < 4.0


def test_video_file_timestamps_from_a_configured_rate(hotel_video: tuple[Path, list[np.ndarray]]) -> None:
    path, _ = hotel_video
    with VideoSource(str(path), timestamps="fps", fps=25.0, start_time=100.0) as src:
        times = [f.t for f in src]
    np.testing.assert_allclose(times, 100.0 + np.arange(6) / 25.0)
    with VideoSource(str(path), timestamps="container", start_time=5.0) as src:
        assert next(iter(src)).t == pytest.approx(5.0)


def test_video_source_errors(tmp_path: Path) -> None:
    assert parse_capture_spec("0") == 0 and parse_capture_spec(" 2 ") == 2
    assert parse_capture_spec("rtsp://127.0.0.1/cam") == "rtsp://127.0.0.1/cam"
    with pytest.raises(ConfigError, match="no such file"):
        VideoSource(str(tmp_path / "missing.avi"))
    not_video = tmp_path / "not_video.avi"
    not_video.write_text("this is not a video")
    with pytest.raises(ConfigError, match="could not open"):
        VideoSource(str(not_video))
    with pytest.raises(ConfigError, match="fps must be > 0"):
        VideoSource(str(not_video), fps=-1.0)


def test_image_folder_timestamps_from_names(multiview_dir: Path) -> None:
    folder = multiview_dir / "tum_fr1_xyz" / "rgb"
    listed = read_tum_list(multiview_dir / "tum_fr1_xyz" / "rgb.txt")
    src = ImageFolderSource(folder)
    frames = list(src)
    assert len(frames) == len(listed) == 4
    np.testing.assert_allclose([f.t for f in frames], [t for t, _ in listed], rtol=0, atol=1e-6)
    assert all(f.image.shape == (480, 640, 3) and f.image.dtype == np.uint8 for f in frames)
    assert timestamp_from_name("1305031102.175304.png") == pytest.approx(1305031102.175304)
    assert timestamp_from_name("reference.png") is None


def test_image_folder_with_a_frame_rate(video_dir: Path, tmp_path: Path) -> None:
    for i, img in enumerate(_hotel_frames(video_dir)):
        cv2.imwrite(str(tmp_path / f"frame_{i:03d}.png"), img)
    with pytest.raises(ConfigError, match="frame rate is needed"):
        ImageFolderSource(tmp_path)
    with pytest.raises(ConfigError, match="numeric file names"):
        ImageFolderSource(tmp_path, timestamps="names")
    frames = list(ImageFolderSource(tmp_path, fps=2.5, start_time=10.0))
    assert [f.t for f in frames] == pytest.approx([10.0, 10.4])
    assert np.array_equal(frames[1].image, _hotel_frames(video_dir)[1])  # PNG is lossless
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConfigError, match="no images"):
        ImageFolderSource(empty, fps=1.0)


def test_tum_rgbd_partial_layout(multiview_dir: Path) -> None:
    """4 colour frames, 2 depth frames: depth goes to the two colour frames the dataset associates."""
    folder = multiview_dir / "tum_fr1_xyz"
    src = TumRgbdSource(folder, depth_scale=5000.0)
    frames: list[Frame] = list(src)
    assert len(frames) == 4
    np.testing.assert_allclose([f.t for f in frames], [t for t, _ in read_tum_list(folder / "rgb.txt")])
    with_depth = {round(f.t, 6) for f in frames if f.depth is not None}
    # the dataset's own associations.txt says which colour frame goes with which depth frame
    assoc = [line.split() for line in (folder / "associations.txt").read_text().splitlines()
             if line.strip() and not line.startswith("#")]
    assert with_depth == {round(float(a[0]), 6) for a in assoc}
    for f, a in zip([f for f in frames if f.depth is not None], assoc, strict=True):
        raw = read_image(str(folder / a[3]), cv2.IMREAD_UNCHANGED)
        assert f.depth is not None and f.depth.dtype == np.float32 and f.depth.shape == f.image.shape[:2]
        assert np.array_equal(np.isnan(f.depth), raw == 0)
        np.testing.assert_allclose(f.depth[raw > 0], raw[raw > 0] / 5000.0, rtol=1e-6)
        assert 0.5 < float(np.nanmedian(f.depth)) < 4.0  # a desk seen from a hand-held Kinect
    assert len(TumRgbdSource(folder, require_depth=True)) == 2
    # a loose tolerance still gives each depth frame to one colour frame only
    loose = list(TumRgbdSource(folder, max_dt=0.1))
    assert sum(f.depth is not None for f in loose) == 2


def test_tum_rgbd_errors(multiview_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no rgb.txt"):
        TumRgbdSource(tmp_path)
    folder = tmp_path / "tum"
    shutil.copytree(multiview_dir / "tum_fr1_xyz", folder)
    (folder / "depth" / "1305031102.262886.png").unlink()
    with pytest.raises(ConfigError, match="1305031102.262886.png' is missing"):
        TumRgbdSource(folder)
    (folder / "depth.txt").unlink()
    colour_only = list(TumRgbdSource(folder))
    assert len(colour_only) == 4 and all(f.depth is None for f in colour_only)
    (folder / "rgb.txt").write_text("# comment\nnot-a-time rgb/x.png\n")
    with pytest.raises(ConfigError, match="rgb.txt:2"):
        TumRgbdSource(folder)
    with pytest.raises(ConfigError, match="depth_scale"):
        TumRgbdSource(folder, depth_scale=0.0)


def test_associate_nearest_is_one_to_one() -> None:
    a = np.array([0.0, 0.03, 0.10, 0.5])
    b = np.array([0.01, 0.09])
    assert associate_nearest(a, b, 0.02) == [0, None, 1, None]
    # with a loose tolerance 0.0 and 0.03 both want b[0]; the nearer one (0.0) gets it
    assert associate_nearest(a, b, 0.05) == [0, None, 1, None]
    assert associate_nearest(a, np.array([]), 1.0) == [None] * 4
