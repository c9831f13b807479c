"""Image pairs with ground truth from files: intrinsics, images, depth PNGs and pair lists.

What `coop pose`, `coop pose-eval` and `coop bench-pose` read: camera files (`key value` lines or YAML/JSON),
colour images, 16-bit depth PNGs, and folders of pairs in the layout of ../shared/data/multiview
(`pairs.txt` + `camera.txt`) or SuperGlue's (`pairs_with_gt.txt` + `images/`). Errors a user can cause raise
ConfigError naming the file, the line and what was expected.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ego.pose.feature_kinds import DEFAULT_N_FEATURES, FloatFeatures, extract_kind
from shared.errors import ConfigError, MessageError
from shared.wire import Features, Intrinsics

__all__ = ["DEFAULT_N_FEATURES"]  # re-exported: the count the tools extract by default


@dataclass(frozen=True)
class Camera:
    """Intrinsics of a camera plus, when its file says so, image size and depth units per metre."""

    intrinsics: Intrinsics
    size: tuple[int, int] | None = None
    depth_scale: float | None = None


def parse_intrinsics(text: str, dist: str | None = None) -> Camera:
    """Intrinsics from `fx,fy,cx,cy` (pixels) or from a file.

    The file is either `key value...` lines (`fx 517.3`, `dist k1 k2 p1 p2 k3`, `width`, `height`,
    `depth_scale`; `#` starts a comment), as in ../shared/data/multiview/*/camera.txt, or a YAML/JSON
    mapping with the same keys. `dist` (`k1,k2,p1,p2[,k3...]`) overrides the file's distortion.
    """
    parts = text.split(",")
    if len(parts) == 4 and not Path(text).is_file():
        try:
            fx, fy, cx, cy = (float(p) for p in parts)
        except ValueError:
            raise ConfigError(f"--intrinsics {text!r}: expected fx,fy,cx,cy as numbers or a file") from None
        values: dict[str, Any] = {"fx": fx, "fy": fy, "cx": cx, "cy": cy}
        source = "--intrinsics"
    else:
        path = Path(text)
        if not path.is_file():
            raise ConfigError(f"--intrinsics {text!r}: not a file and not fx,fy,cx,cy")
        values = _read_camera_file(path)
        source = str(path)
    if dist is not None:
        try:
            values["dist"] = [float(d) for d in dist.split(",") if d.strip()]
        except ValueError:
            raise ConfigError(f"--dist {dist!r}: expected comma-separated numbers k1,k2,p1,p2[,k3]") from None
    for key in ("fx", "fy", "cx", "cy"):
        if key not in values:
            raise ConfigError(f"{source}: field '{key}' is missing (need fx, fy, cx, cy in pixels)")
    try:
        intr = Intrinsics(
            float(values["fx"]), float(values["fy"]), float(values["cx"]), float(values["cy"]),
            tuple(float(d) for d in values.get("dist", ())),
        )  # fmt: skip
        size = (
            (int(values["width"]), int(values["height"]))
            if "width" in values and "height" in values
            else None
        )
        scale = float(values["depth_scale"]) if "depth_scale" in values else None
    except (TypeError, ValueError, MessageError) as e:
        raise ConfigError(f"{source}: bad intrinsics: {e}") from None
    if scale is not None and not (math.isfinite(scale) and scale > 0):
        raise ConfigError(f"{source}: field 'depth_scale' must be > 0 (depth units per metre), got {scale}")
    return Camera(intr, size, scale)


def _read_camera_file(path: Path) -> dict[str, Any]:
    text = path.read_text(encoding="utf-8", errors="replace")
    if path.suffix.lower() in (".yaml", ".yml", ".json"):
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: not valid YAML/JSON: {e}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping with fx, fy, cx, cy")
        return dict(data)
    values: dict[str, Any] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        key, rest = words[0], words[1:]
        try:
            nums = [float(w) for w in rest]
        except ValueError:
            raise ConfigError(
                f"{path}:{lineno}: field '{key}' must be followed by numbers, got {rest}"
            ) from None
        if key == "dist":
            values["dist"] = nums
        elif len(nums) == 1:
            values[key] = nums[0]
        else:
            raise ConfigError(f"{path}:{lineno}: field '{key}' must have one number, got {len(nums)}")
    return values


def read_image(path: Path) -> np.ndarray:
    """A colour or grey image as uint8 (H, W[, 3]); ConfigError naming the file if it cannot be read."""
    if not path.is_file():
        raise ConfigError(f"{path}: image file not found")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ConfigError(f"{path}: not an image OpenCV can read")
    return img


def read_depth(path: Path, depth_scale: float) -> np.ndarray:
    """Depth image in metres (H, W) float32 from a 16-bit PNG of `depth_scale` units per metre (0 = none)."""
    if not path.is_file():
        raise ConfigError(f"{path}: depth file not found")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ConfigError(f"{path}: not an image OpenCV can read")
    if raw.ndim != 2 or raw.dtype not in (np.uint16, np.float32):
        raise ConfigError(
            f"{path}: depth must be a single-channel 16-bit (or float) image, got {raw.dtype} {raw.shape}"
        )
    return (raw.astype(np.float32) / np.float32(depth_scale)).astype(np.float32)


@dataclass(frozen=True)
class PairSpec:
    """One image pair with ground truth: T_ba (4, 4) maps camera-A points to camera B (X_B = T_ba X_A).

    dataset: the folder the pair came from; trajectory, stamps: the timed ground-truth trajectory the
    pair's T_ba was read from (`ego.pose.ground_truth`) and the two frames' timestamps (s), when the
    folder has one (TUM's groundtruth.txt, frames named by their timestamps), else None."""

    name: str
    rgb_a: Path
    rgb_b: Path
    depth_a: Path | None
    depth_b: Path | None
    camera_a: Camera
    camera_b: Camera
    T_ba: np.ndarray
    dataset: str = ""
    trajectory: Path | None = None
    stamps: tuple[float, float] | None = None


def load_pairs(directory: Path) -> list[PairSpec]:
    """Every pair of a folder in the layout of ../shared/data/multiview.

    A folder with `pairs.txt` (+ `camera.txt`): `rgb_i rgb_j depth_i|- depth_j|- rot_deg baseline_m T_ji[16]`.
    A folder with `pairs_with_gt.txt` (SuperGlue format, images under `images/`): `name0 name1 rot0 rot1
    K0[9] K1[9] T_0to1[16]`. A folder with neither: the union over its sub-folders, sorted by name.
    """
    if not directory.is_dir():
        raise ConfigError(f"{directory}: not a directory")
    if (directory / "pairs.txt").is_file():
        return _load_multiview(directory)
    if (directory / "pairs_with_gt.txt").is_file():
        return _load_superglue(directory)
    pairs: list[PairSpec] = []
    for sub in sorted(p for p in directory.iterdir() if p.is_dir()):
        if (sub / "pairs.txt").is_file() or (sub / "pairs_with_gt.txt").is_file():
            pairs.extend(load_pairs(sub))
    if not pairs:
        raise ConfigError(f"{directory}: no pairs.txt or pairs_with_gt.txt here or in its sub-folders")
    return pairs


def _rows(path: Path) -> list[tuple[int, list[str]]]:
    return [
        (i, line.split())
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
        if line.strip() and not line.lstrip().startswith("#")
    ]


def _transform(path: Path, lineno: int, words: list[str]) -> np.ndarray:
    try:
        T = np.array([float(w) for w in words], np.float64).reshape(4, 4)
    except ValueError:
        raise ConfigError(f"{path}:{lineno}: the 16 numbers of the 4x4 pose must be numbers") from None
    if not np.all(np.isfinite(T)):
        raise ConfigError(f"{path}:{lineno}: the pose has non-finite numbers")
    return T


def _load_multiview(directory: Path) -> list[PairSpec]:
    camera_file = directory / "camera.txt"
    if not camera_file.is_file():
        raise ConfigError(f"{camera_file}: missing (intrinsics of the images listed in pairs.txt)")
    cam = parse_intrinsics(str(camera_file))
    path = directory / "pairs.txt"
    trajectory = directory / "groundtruth.txt"
    out = []
    for lineno, w in _rows(path):
        if len(w) != 22:
            raise ConfigError(
                f"{path}:{lineno}: expected 22 columns (rgb_i rgb_j depth_i depth_j rot baseline T[16]), got {len(w)}"
            )
        out.append(
            PairSpec(
                name=f"{directory.name} {Path(w[0]).stem}->{Path(w[1]).stem}",
                rgb_a=directory / w[0],
                rgb_b=directory / w[1],
                depth_a=None if w[2] == "-" else directory / w[2],
                depth_b=None if w[3] == "-" else directory / w[3],
                camera_a=cam,
                camera_b=cam,
                T_ba=_transform(path, lineno, w[6:22]),
                dataset=directory.name,
                trajectory=trajectory if trajectory.is_file() else None,
                stamps=_stamps(w[0], w[1]) if trajectory.is_file() else None,
            )
        )
    return out


def _stamps(rgb_a: str, rgb_b: str) -> tuple[float, float] | None:
    """The timestamps (s) of two frames named by them (TUM: rgb/1305031102.175304.png), else None."""
    try:
        ta, tb = float(Path(rgb_a).stem), float(Path(rgb_b).stem)
    except ValueError:
        return None
    return (ta, tb) if math.isfinite(ta) and math.isfinite(tb) else None


def _load_superglue(directory: Path) -> list[PairSpec]:
    path = directory / "pairs_with_gt.txt"
    out = []
    for lineno, w in _rows(path):
        if len(w) != 38:
            raise ConfigError(
                f"{path}:{lineno}: expected 38 columns (name0 name1 rot0 rot1 K0[9] K1[9] T[16]), got {len(w)}"
            )
        try:
            k0, k1 = (np.array([float(x) for x in w[i : i + 9]]).reshape(3, 3) for i in (4, 13))
            cams = [Camera(Intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2])) for k in (k0, k1)]
        except (ValueError, MessageError) as e:
            raise ConfigError(f"{path}:{lineno}: bad intrinsics: {e}") from None
        out.append(
            PairSpec(
                name=f"{directory.name} {Path(w[0]).stem}->{Path(w[1]).stem}",
                rgb_a=directory / "images" / w[0],
                rgb_b=directory / "images" / w[1],
                depth_a=None,
                depth_b=None,
                camera_a=cams[0],
                camera_b=cams[1],
                T_ba=_transform(path, lineno, w[22:38]),
                dataset=directory.name,
            )
        )
    return out


def pair_features(
    spec: PairSpec, n_features: int = DEFAULT_N_FEATURES, depth_scale: float | None = None, kind: str = "orb"
) -> tuple[Features | FloatFeatures, Features | FloatFeatures, float, float]:
    """Features of `kind` (`ego.pose.feature_kinds.FEATURE_KINDS`, default the agents' ORB) of both images of
    a pair and the time (ms) each extraction took."""
    feats, times = [], []
    for rgb, depth, cam in (
        (spec.rgb_a, spec.depth_a, spec.camera_a),
        (spec.rgb_b, spec.depth_b, spec.camera_b),
    ):
        img = read_image(rgb)
        scale = depth_scale or cam.depth_scale
        if depth is not None and scale is None:
            raise ConfigError(f"{depth}: no depth_scale in the camera file and none given")
        d = read_depth(depth, scale) if depth is not None and scale is not None else None
        t0 = time.perf_counter()
        feats.append(extract_kind(kind, img, cam.intrinsics, d, n_features))
        times.append(1e3 * (time.perf_counter() - t0))
    return feats[0], feats[1], times[0], times[1]
