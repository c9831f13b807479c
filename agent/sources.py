"""Frame sources for a camera agent: OpenCV VideoCapture, a folder of images, a TUM-layout RGB-D folder.

Every source is an iterable of `Frame`s in time order; each frame carries a timestamp in seconds taken
from the container (video files), the file names (image folders named by time, TUM lists), the wall
clock (live devices and streams), or a configured frame rate. Sources that hold a device are context
managers.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from shared.errors import ConfigError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm")
# a file stem that is a plain number: seconds, as TUM and many recorders name frames ("1305031102.175304")
_NUMERIC_STEM = re.compile(r"^[+-]?\d+(\.\d+)?$")


@dataclass(frozen=True)
class Frame:
    """One camera frame.

    t: seconds (epoch seconds for live sources and TUM; since the start of the recording, plus the
    configured start time, for files); image: (H, W, 3) BGR uint8; depth: (H, W) float32 z-depth in metres
    registered to the image, NaN where there is no measurement, or None for colour-only sources.
    """

    t: float
    image: np.ndarray
    depth: np.ndarray | None = None


# ----------------------------------------------------------------------------------------------------------
# VideoCapture: device index, file, stream URL

VideoTimestamps = Literal["auto", "container", "fps", "wallclock"]


def parse_capture_spec(spec: str | int) -> str | int:
    """A device index given as text ("0") becomes an int; file paths and URLs stay text."""
    if isinstance(spec, int):
        return spec
    s = spec.strip()
    return int(s) if s.isdigit() else s


class VideoSource:
    """Frames from any OpenCV `VideoCapture` source: a device index, a video file or a stream URL.

    timestamps: "container" (the frame's presentation time in the file), "fps" (frame index / fps),
      "wallclock" (time.time() when the frame was read: for live devices and streams), or "auto":
      wallclock for device indices and URLs, container for files.
    fps: the frame rate for "fps" (if None, the container's nominal rate).
    start_time: seconds added to container and fps timestamps (e.g. the recording's epoch start).
    Raises ConfigError if the source cannot be opened or the timestamp mode cannot work.
    """

    def __init__(
        self,
        spec: str | int,
        *,
        timestamps: VideoTimestamps = "auto",
        fps: float | None = None,
        start_time: float = 0.0,
    ) -> None:
        self.spec = parse_capture_spec(spec)
        live = isinstance(self.spec, int) or "://" in str(self.spec)
        if isinstance(self.spec, str) and not live and not Path(self.spec).is_file():
            raise ConfigError(f"video source '{self.spec}': no such file (expected a device index, a video "
                              "file or a stream URL)")
        if timestamps not in ("auto", "container", "fps", "wallclock"):
            raise ConfigError(f"video source '{self.spec}': timestamps must be auto, container, fps or "
                              f"wallclock, got {timestamps!r}")
        if fps is not None and not (np.isfinite(fps) and fps > 0):
            raise ConfigError(f"video source '{self.spec}': fps must be > 0, got {fps}")
        self._cap = cv2.VideoCapture(self.spec)
        if not self._cap.isOpened():
            raise ConfigError(f"video source '{self.spec}': OpenCV could not open it")
        self.mode: VideoTimestamps = ("wallclock" if live else "container") if timestamps == "auto" else timestamps
        nominal = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = fps if fps is not None else (nominal if nominal > 0 else None)
        if self.mode == "fps" and self.fps is None:
            raise ConfigError(f"video source '{self.spec}': timestamps 'fps' needs a frame rate (the "
                              "container states none): set fps")
        self.start_time = float(start_time)

    def __enter__(self) -> VideoSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._cap.release()

    def __iter__(self) -> Iterator[Frame]:
        index = 0
        last_t = -np.inf
        while True:
            ok, image = self._cap.read()
            if not ok or image is None:
                return
            if self.mode == "wallclock":
                t = time.time()
            elif self.mode == "fps":
                assert self.fps is not None
                t = self.start_time + index / self.fps
            else:
                # POS_MSEC after read() is the presentation time of the frame just decoded
                t = self.start_time + float(self._cap.get(cv2.CAP_PROP_POS_MSEC)) / 1000.0
                if t <= last_t and self.fps is not None:  # a container without usable times
                    t = last_t + 1.0 / self.fps
            if image.ndim == 2:
                image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
            last_t = t
            index += 1
            yield Frame(t=t, image=image)


# ----------------------------------------------------------------------------------------------------------
# Folder of images

FolderTimestamps = Literal["auto", "names", "fps"]


def timestamp_from_name(path: str | Path) -> float | None:
    """Seconds from a file name whose stem is a number ("1305031102.175304.png"), else None."""
    stem = Path(path).stem
    return float(stem) if _NUMERIC_STEM.match(stem) else None


def _read_colour(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ConfigError(f"{path}: not a readable image")
    return image


class ImageFolderSource:
    """Frames from the images of a folder, in time order.

    timestamps: "names" (each stem is the time in seconds), "fps" (sorted by name; index / fps), or
      "auto": names if every stem is a number, else fps. start_time is added to fps timestamps.
    pattern: a glob for the images (default: every file with an image suffix).
    Raises ConfigError if the folder has no images or the timestamp mode cannot work.
    """

    def __init__(
        self,
        folder: str | Path,
        *,
        timestamps: FolderTimestamps = "auto",
        fps: float | None = None,
        pattern: str | None = None,
        start_time: float = 0.0,
    ) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise ConfigError(f"image folder '{self.folder}': not a folder")
        files = sorted(self.folder.glob(pattern)) if pattern else sorted(
            p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        files = [p for p in files if p.is_file()]
        if not files:
            raise ConfigError(f"image folder '{self.folder}': no images (pattern {pattern or 'image suffixes'})")
        if timestamps not in ("auto", "names", "fps"):
            raise ConfigError(f"image folder '{self.folder}': timestamps must be auto, names or fps, "
                              f"got {timestamps!r}")
        if fps is not None and not (np.isfinite(fps) and fps > 0):
            raise ConfigError(f"image folder '{self.folder}': fps must be > 0, got {fps}")
        named = [timestamp_from_name(p) for p in files]
        if timestamps == "auto":
            timestamps = "names" if all(t is not None for t in named) else "fps"
        if timestamps == "names":
            bad = [p.name for p, t in zip(files, named, strict=True) if t is None]
            if bad:
                raise ConfigError(f"image folder '{self.folder}': timestamps 'names' needs numeric file "
                                  f"names (seconds), but e.g. '{bad[0]}' is not")
            seconds = np.array([t if t is not None else np.nan for t in named], dtype=np.float64)
            order = np.argsort(seconds, kind="stable")
            self.files = [files[i] for i in order]
            self.times = [float(seconds[i]) for i in order]
        else:
            if fps is None:
                raise ConfigError(f"image folder '{self.folder}': file names are not timestamps, so a "
                                  "frame rate is needed: set fps")
            self.files = files
            self.times = [float(start_time) + i / fps for i in range(len(files))]

    def __len__(self) -> int:
        return len(self.files)

    def __iter__(self) -> Iterator[Frame]:
        for path, t in zip(self.files, self.times, strict=True):
            yield Frame(t=t, image=_read_colour(path))


# ----------------------------------------------------------------------------------------------------------
# TUM RGB-D layout: rgb/, depth/, rgb.txt, depth.txt


def read_tum_list(path: str | Path) -> list[tuple[float, str]]:
    """A TUM `rgb.txt` / `depth.txt`: lines "timestamp filename", '#' comments. Returns [(t, relpath)]."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"{p}: cannot read ({e})") from e
    out: list[tuple[float, str]] = []
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        try:
            out.append((float(parts[0]), parts[1]))
        except (ValueError, IndexError) as e:
            raise ConfigError(f"{p}:{n}: expected 'timestamp filename', got {line!r}") from e
    return out


def associate_nearest(t_a: np.ndarray, t_b: np.ndarray, max_dt: float) -> list[int | None]:
    """For each time in t_a, the index of a time in t_b within max_dt seconds, or None.

    Pairs are taken closest first and each t_b is used at most once (as TUM's associate.py does), so two
    colour frames never share one depth frame.
    """
    a, b = np.asarray(t_a, dtype=np.float64), np.asarray(t_b, dtype=np.float64)
    out: list[int | None] = [None] * len(a)
    if len(a) == 0 or len(b) == 0:
        return out
    diff = np.abs(a[:, None] - b[None, :])
    ia, ib = np.nonzero(diff <= max_dt)
    used_a: set[int] = set()
    used_b: set[int] = set()
    for k in np.argsort(diff[ia, ib], kind="stable"):
        i, j = int(ia[k]), int(ib[k])
        if i not in used_a and j not in used_b:
            out[i] = j
            used_a.add(i)
            used_b.add(j)
    return out


def depth_from_png(raw: np.ndarray, depth_scale: float) -> np.ndarray:
    """(H, W) uint16 depth PNG values -> float32 metres (value / depth_scale), 0 -> NaN."""
    d = raw.astype(np.float32) / np.float32(depth_scale)
    d[raw == 0] = np.nan
    return d


class TumRgbdSource:
    """Frames of a TUM RGB-D folder: `rgb.txt` and `depth.txt` list timestamped files under the folder.

    Each colour frame gets the depth frame nearest in time within `max_dt` seconds (one depth frame per
    colour frame at most); colour frames without one come with depth None, or are skipped when
    `require_depth`. A folder without `depth.txt` gives colour only. depth_scale: PNG value per metre
    (5000 for TUM). The frame time is the colour timestamp (epoch seconds).
    Raises ConfigError for a missing `rgb.txt`, a listed file that is missing, or a bad depth_scale.
    """

    def __init__(
        self,
        folder: str | Path,
        *,
        depth_scale: float = 5000.0,
        max_dt: float = 0.02,
        require_depth: bool = False,
    ) -> None:
        self.folder = Path(folder)
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise ConfigError(f"TUM folder '{self.folder}': depth_scale must be > 0, got {depth_scale}")
        if not (self.folder / "rgb.txt").is_file():
            raise ConfigError(f"TUM folder '{self.folder}': no rgb.txt (expected the TUM RGB-D layout: rgb/, "
                              "depth/, rgb.txt, depth.txt)")
        rgb = sorted(read_tum_list(self.folder / "rgb.txt"))
        depth_list = self.folder / "depth.txt"
        depth = sorted(read_tum_list(depth_list)) if depth_list.is_file() else []
        for _, rel in rgb + depth:
            if not (self.folder / rel).is_file():
                raise ConfigError(f"TUM folder '{self.folder}': listed file '{rel}' is missing")
        match = associate_nearest(np.array([t for t, _ in rgb]), np.array([t for t, _ in depth]), max_dt)
        self.depth_scale = float(depth_scale)
        self.entries: list[tuple[float, Path, Path | None]] = []
        for (t, rel), j in zip(rgb, match, strict=True):
            if j is None and require_depth:
                continue
            self.entries.append((t, self.folder / rel, None if j is None else self.folder / depth[j][1]))

    def __len__(self) -> int:
        return len(self.entries)

    def __iter__(self) -> Iterator[Frame]:
        for t, rgb_path, depth_path in self.entries:
            image = _read_colour(rgb_path)
            depth = None
            if depth_path is not None:
                raw = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
                if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
                    raise ConfigError(f"{depth_path}: expected a 16-bit single-channel depth PNG")
                if raw.shape != image.shape[:2]:
                    raise ConfigError(f"{depth_path}: depth {raw.shape} does not match colour {image.shape[:2]}")
                depth = depth_from_png(raw, self.depth_scale)
            yield Frame(t=t, image=image, depth=depth)
