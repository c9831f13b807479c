"""`coop pose`, `coop pose-eval`, `coop bench-pose`: relative pose from two images, on a folder of pairs, timed.

Thin shells around `shared.features.extract_features` and `ego.pose_estimation.estimate_pose`: they read
images, depth PNGs, intrinsics and ground truth from files, and print. The three subcommands share this
module; `add_arguments` tells them apart by the parser's name (`coop pose-eval` -> pose-eval).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ego.pose_estimation import (
    DEFAULT_METHOD,
    MATCHERS,
    METHODS,
    PoseConfig,
    PoseResult,
    body_rpy_deg,
    estimate_pose,
    rotation_error_deg,
    translation_direction_error_deg,
)
from shared.errors import ConfigError, CoopError, MessageError
from shared.features import extract_features
from shared.paths import default_data_dir
from shared.wire import Features, Intrinsics

DEFAULT_N_FEATURES = 1500


# --------------------------------------------------------------------------------------------------
# Files: intrinsics, images, depth, pair lists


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
    """One image pair with ground truth: T_ba (4, 4) maps camera-A points to camera B (X_B = T_ba X_A)."""

    name: str
    rgb_a: Path
    rgb_b: Path
    depth_a: Path | None
    depth_b: Path | None
    camera_a: Camera
    camera_b: Camera
    T_ba: np.ndarray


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
            )
        )
    return out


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
            )
        )
    return out


def pair_features(
    spec: PairSpec, n_features: int = DEFAULT_N_FEATURES, depth_scale: float | None = None
) -> tuple[Features, Features, float, float]:
    """Features of both images of a pair and the time (ms) each extraction took."""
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
        feats.append(extract_features(img, cam.intrinsics, d, n_features=n_features))
        times.append(1e3 * (time.perf_counter() - t0))
    return feats[0], feats[1], times[0], times[1]


# --------------------------------------------------------------------------------------------------
# coop pose


def _add_pose_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("image_a", type=Path, help="image of camera A (the reference; t maps A to B)")
    p.add_argument("image_b", type=Path, help="image of camera B")
    p.add_argument(
        "--intrinsics", required=True, help="camera A (and B unless --intrinsics-b): fx,fy,cx,cy or a file"
    )
    p.add_argument("--intrinsics-b", help="camera B's intrinsics when they differ: fx,fy,cx,cy or a file")
    p.add_argument(
        "--dist",
        help="distortion k1,k2,p1,p2[,k3] of camera A (and of B when B shares --intrinsics), overriding the file",
    )
    p.add_argument("--dist-b", help="distortion of camera B")
    p.add_argument("--depth-a", type=Path, help="depth PNG registered to image A")
    p.add_argument("--depth-b", type=Path, help="depth PNG registered to image B")
    p.add_argument(
        "--depth-scale",
        type=float,
        help="depth units per metre (5000 for TUM PNGs, 1000 for millimetres); default: the intrinsics file's",
    )
    p.add_argument(
        "--method", choices=METHODS, default=DEFAULT_METHOD, help="estimator (default %(default)s)"
    )
    _add_estimator_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def _add_estimator_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--matcher", choices=MATCHERS, default="bf", help="bf (brute-force Hamming) or flann (LSH)"
    )
    p.add_argument(
        "--n-features",
        type=int,
        default=DEFAULT_N_FEATURES,
        help="ORB features per image (default %(default)s)",
    )


def _run_pose(args: argparse.Namespace) -> int:
    cam_a = parse_intrinsics(args.intrinsics, args.dist)
    cam_b = parse_intrinsics(args.intrinsics_b, args.dist_b) if args.intrinsics_b else (
        parse_intrinsics(args.intrinsics, args.dist_b) if args.dist_b else cam_a
    )  # fmt: skip
    spec = PairSpec("cli", args.image_a, args.image_b, args.depth_a, args.depth_b, cam_a, cam_b, np.eye(4))
    if args.depth_scale is not None and not (math.isfinite(args.depth_scale) and args.depth_scale > 0):
        raise ConfigError(f"--depth-scale must be > 0 depth units per metre, got {args.depth_scale}")
    for depth, cam, opt in ((args.depth_a, cam_a, "--depth-a"), (args.depth_b, cam_b, "--depth-b")):
        if depth is not None and args.depth_scale is None and cam.depth_scale is None:
            raise ConfigError(f"{opt} given but no --depth-scale (depth units per metre: 5000 TUM, 1000 mm)")
    if args.n_features < 10 or args.n_features > 10_000:
        raise ConfigError(f"--n-features must be in 10..10000, got {args.n_features}")
    fa, fb, ta, tb = pair_features(spec, args.n_features, args.depth_scale)
    result = estimate_pose(fa, fb, args.method, PoseConfig(matcher=args.matcher))
    total = ta + tb + result.time_ms
    if args.json:
        d = result.to_dict()
        d.update(method=result.method, requested_method=args.method, time_ms=round(total, 3))
        d["extract_ms"] = [round(ta, 3), round(tb, 3)]
        d["estimate_ms"] = round(result.time_ms, 3)
        print(json.dumps(d))
    else:
        print(_format_result(result, args.method, ta, tb))
    return 0 if result.ok else 1


def _format_result(r: PoseResult, requested: str, ta: float, tb: float) -> str:
    chosen = r.method if r.method == requested else f"{r.method} (chosen by {requested})"
    lines = [
        f"method        {chosen}",
        f"status        {r.status}" + (f": {r.reason}: {r.detail}" if r.reason else ""),
    ]
    if r.R is not None and r.t is not None and r.rpy_deg is not None:
        np.set_printoptions(precision=6, suppress=True)
        lines += [f"R             {row}" if i == 0 else f"              {row}" for i, row in enumerate(r.R)]
        unit = "m" if r.scale_known else "(unit direction, scale unknown)"
        lines.append(f"t             {r.t} {unit}")
        roll, pitch, yaw = r.rpy_deg
        lines.append(
            f"rpy_deg       roll {roll:.3f}  pitch {pitch:.3f}  yaw {yaw:.3f}  (R = Rz Ry Rx, camera axes, as in the config)"
        )
        roll, pitch, yaw = body_rpy_deg(r.R)
        lines.append(
            f"body rpy      roll {roll:.3f}  pitch {pitch:.3f}  yaw {yaw:.3f}  (B relative to A: x forward, y left, z up)"
        )
    lines.append(f"features      {r.features_a} / {r.features_b}   matches {r.matches}   inliers {r.inliers}")
    if math.isfinite(r.residual_px):
        lines.append(f"residual      {r.residual_px:.3f} px RMS   parallax {r.parallax_deg:.2f} deg")
    if math.isfinite(r.rotation_sigma_deg):
        trans = f"{100 * r.translation_sigma_m:.2f} cm" if math.isfinite(r.translation_sigma_m) else "n/a"
        lines.append(
            f"uncertainty   rotation {r.rotation_sigma_deg:.3f} deg   translation {trans}   direction {r.translation_dir_sigma_deg:.2f} deg (1 sigma)"
        )
    stages = "  ".join(f"{k} {v:.1f}" for k, v in r.stage_ms.items())
    lines.append(
        f"time          {ta + tb + r.time_ms:.1f} ms = extract {ta:.1f} + {tb:.1f} + estimate {r.time_ms:.1f} ({stages})"
    )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# coop pose-eval


def _add_eval_arguments(p: argparse.ArgumentParser) -> None:
    default = default_data_dir("multiview")
    p.add_argument(
        "directory", type=Path, nargs="?", default=default,
        help=f"folder with pairs.txt (or pairs_with_gt.txt), or a folder of such folders (default {default})",
    )  # fmt: skip
    p.add_argument(
        "--methods", default=",".join(METHODS), help="comma-separated methods to compare (default all)"
    )
    _add_estimator_arguments(p)
    p.add_argument(
        "--max-rotation-error",
        type=float,
        default=5.0,
        help="an accepted pose beyond this (deg) is counted as wrong",
    )
    p.add_argument(
        "--json", action="store_true", help="print one JSON object (per-pair rows and the summary)"
    )


@dataclass
class EvalRow:
    pair: str
    method: str
    result: PoseResult
    gt_rot_deg: float
    gt_baseline_m: float
    rot_err_deg: float
    dir_err_deg: float
    t_err_m: float
    time_ms: float  # extraction of both images + estimation


def evaluate_pairs(
    pairs: list[PairSpec], methods: list[str], config: PoseConfig, n_features: int = DEFAULT_N_FEATURES
) -> list[EvalRow]:
    """Run every method on every pair (features extracted once per pair) and score against the truth."""
    rows = []
    for spec in pairs:
        fa, fb, ta, tb = pair_features(spec, n_features)
        R_gt, t_gt = spec.T_ba[:3, :3], spec.T_ba[:3, 3]
        gt_rot = rotation_error_deg(np.eye(3), R_gt)
        for method in methods:
            r = estimate_pose(fa, fb, method, config)
            rot = dire = terr = math.nan
            if r.R is not None and r.t is not None:
                rot = rotation_error_deg(r.R, R_gt)
                dire = translation_direction_error_deg(r.t, t_gt)
                terr = float(np.linalg.norm(r.t - t_gt)) if r.scale_known else math.nan
            rows.append(
                EvalRow(
                    spec.name,
                    method,
                    r,
                    gt_rot,
                    float(np.linalg.norm(t_gt)),
                    rot,
                    dire,
                    terr,
                    ta + tb + r.time_ms,
                )
            )
    return rows


def summarize(rows: list[EvalRow], max_rotation_error: float = 5.0) -> dict[str, dict[str, Any]]:
    """Per method: pairs, accepted, refused, median/max rotation error, median/max metric translation error
    of the accepted poses, accepted poses beyond `max_rotation_error`, median time."""
    out: dict[str, dict[str, Any]] = {}
    for method in dict.fromkeys(r.method for r in rows):
        mine = [r for r in rows if r.method == method]
        ok = [r for r in mine if r.result.ok]
        rot = [r.rot_err_deg for r in ok]
        terr = [r.t_err_m for r in ok if math.isfinite(r.t_err_m)]
        dire = [r.dir_err_deg for r in ok if math.isfinite(r.dir_err_deg)]
        out[method] = {
            "pairs": len(mine),
            "accepted": len(ok),
            "refused": len(mine) - len(ok),
            "median_rot_err_deg": statistics.median(rot) if rot else None,
            "max_rot_err_deg": max(rot) if rot else None,
            "median_dir_err_deg": statistics.median(dire) if dire else None,
            "median_t_err_m": statistics.median(terr) if terr else None,
            "max_t_err_m": max(terr) if terr else None,
            "wrong_accepted": sum(1 for x in rot if x > max_rotation_error),
            "median_time_ms": statistics.median(r.time_ms for r in mine),
        }
    return out


def _fmt(x: float | None, scale: float = 1.0, digits: int = 2) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x * scale:.{digits}f}"


def _run_eval(args: argparse.Namespace) -> int:
    if args.directory is None:
        raise ConfigError("no DIR given and ../shared/data/multiview not found")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise ConfigError(f"--methods: unknown {bad}, choose from {METHODS}")
    pairs = load_pairs(args.directory)
    rows = evaluate_pairs(pairs, methods, PoseConfig(matcher=args.matcher), args.n_features)
    summary = summarize(rows, args.max_rotation_error)
    if args.json:
        print(json.dumps({"pairs": [_row_dict(r) for r in rows], "summary": summary}))
        return 0
    w = max(len(r.pair) for r in rows)
    head = f"{'pair':{w}s} {'gt rot':>7s} {'gt |t|':>7s}  {'method':15s} {'status':8s} {'match':>5s} {'inl':>4s} {'R err':>6s} {'t dir':>6s} {'t err':>7s} {'ms':>6s}  reason"
    print(head)
    print(
        f"{'':{w}s} {'deg':>7s} {'m':>7s}  {'':15s} {'':8s} {'':>5s} {'':>4s} {'deg':>6s} {'deg':>6s} {'cm':>7s}"
    )
    last = ""
    for r in rows:
        name = r.pair if r.pair != last else ""
        last = r.pair
        used = r.result.method if r.result.method == r.method else f"{r.method}:{r.result.method}"
        print(
            f"{name:{w}s} {r.gt_rot_deg:7.2f} {r.gt_baseline_m:7.3f}  {used:15s} {r.result.status:8s} {r.result.matches:5d} {r.result.inliers:4d} "
            f"{_fmt(r.rot_err_deg):>6s} {_fmt(r.dir_err_deg, digits=1):>6s} {_fmt(r.t_err_m, 100):>7s} {r.time_ms:6.1f}  {r.result.reason}"
        )
    print()
    print(
        f"summary over {len(pairs)} pairs (errors of accepted poses; 'wrong' = accepted with rotation error > {args.max_rotation_error} deg)"
    )
    print(
        f"{'method':10s} {'ok':>3s} {'refused':>7s} {'med R':>6s} {'max R':>6s} {'med dir':>7s} {'med t':>6s} {'max t':>6s} {'wrong':>5s} {'med ms':>7s}"
    )
    print(
        f"{'':10s} {'':>3s} {'':>7s} {'deg':>6s} {'deg':>6s} {'deg':>7s} {'cm':>6s} {'cm':>6s} {'':>5s} {'':>7s}"
    )
    for m, s in summary.items():
        print(
            f"{m:10s} {s['accepted']:3d} {s['refused']:7d} {_fmt(s['median_rot_err_deg']):>6s} {_fmt(s['max_rot_err_deg']):>6s} "
            f"{_fmt(s['median_dir_err_deg'], digits=1):>7s} {_fmt(s['median_t_err_m'], 100):>6s} {_fmt(s['max_t_err_m'], 100):>6s} "
            f"{s['wrong_accepted']:5d} {s['median_time_ms']:7.1f}"
        )
    return 0


def _row_dict(r: EvalRow) -> dict[str, Any]:
    def num(x: float) -> float | None:
        return None if not math.isfinite(x) else round(x, 6)

    return {
        "pair": r.pair,
        "method": r.method,
        "used_method": r.result.method,
        "status": r.result.status,
        "reason": r.result.reason,
        "matches": r.result.matches,
        "inliers": r.result.inliers,
        "gt_rot_deg": num(r.gt_rot_deg),
        "gt_baseline_m": num(r.gt_baseline_m),
        "rot_err_deg": num(r.rot_err_deg),
        "dir_err_deg": num(r.dir_err_deg),
        "t_err_m": num(r.t_err_m),
        "rotation_sigma_deg": num(r.result.rotation_sigma_deg),
        "translation_sigma_m": num(r.result.translation_sigma_m),
        "time_ms": round(r.time_ms, 3),
    }


# --------------------------------------------------------------------------------------------------
# coop bench-pose


def _add_bench_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--pair", nargs=5, metavar=("CAMERA", "RGB_A", "RGB_B", "DEPTH_A", "DEPTH_B"),
        help="camera file, two images and two depth PNGs ('-' for none); default: the TUM fr1/xyz RGB-D pair "
        "175304/275326 of ../shared/data/multiview",
    )  # fmt: skip
    p.add_argument(
        "--repeat", type=int, default=30, help="timed runs per method (median reported, default %(default)s)"
    )
    p.add_argument(
        "--method",
        choices=[m for m in METHODS if m != "paper"],
        default=DEFAULT_METHOD,
        help="the method set beside the paper's",
    )
    _add_estimator_arguments(p)


def _default_bench_pair() -> list[str]:
    root = default_data_dir("multiview")
    if root is None:
        raise ConfigError("no --pair given and ../shared/data/multiview not found")
    d = root / "tum_fr1_xyz"
    return [str(d / "camera.txt"), str(d / "rgb/1305031102.175304.png"), str(d / "rgb/1305031102.275326.png"),
            str(d / "depth/1305031102.160407.png"), str(d / "depth/1305031102.262886.png")]  # fmt: skip


def _run_bench(args: argparse.Namespace) -> int:
    cam_file, rgb_a, rgb_b, dep_a, dep_b = args.pair or _default_bench_pair()
    if args.repeat < 1:
        raise ConfigError(f"--repeat must be >= 1, got {args.repeat}")
    cam = parse_intrinsics(cam_file)
    spec = PairSpec(
        "bench", Path(rgb_a), Path(rgb_b), None if dep_a == "-" else Path(dep_a), None if dep_b == "-" else Path(dep_b),
        cam, cam, np.eye(4),
    )  # fmt: skip
    imgs = [read_image(spec.rgb_a), read_image(spec.rgb_b)]
    scale = cam.depth_scale
    depths = [
        read_depth(p, scale) if p is not None and scale is not None else None
        for p in (spec.depth_a, spec.depth_b)
    ]
    h, w = imgs[0].shape[:2]
    n = args.n_features

    def extract(i: int) -> Features:
        return extract_features(imgs[i], cam.intrinsics, depths[i], n_features=n)

    cfg = PoseConfig(matcher=args.matcher)
    fa, fb = extract(0), extract(1)
    methods = [args.method, "paper"]
    extract_ms: list[float] = []
    stage_ms: dict[str, dict[str, list[float]]] = {m: {} for m in methods}
    totals: dict[str, list[float]] = {m: [] for m in methods}
    last: dict[str, PoseResult] = {}
    for _ in range(args.repeat):  # interleaved, so load changes hit both methods alike
        t0 = time.perf_counter()
        extract(0)
        extract_ms.append(1e3 * (time.perf_counter() - t0))
        for m in methods:
            r = estimate_pose(fa, fb, m, cfg)
            last[m] = r
            totals[m].append(r.time_ms)
            for k, v in r.stage_ms.items():
                stage_ms[m].setdefault(k, []).append(v)
    med = statistics.median
    print(f"bench-pose: {w}x{h} pair {Path(rgb_a).name} -> {Path(rgb_b).name}, ORB {n} features, {args.repeat} runs, "
          f"median ms (cv2 threads {cv2.getNumThreads()}, load {os.getloadavg()[0]:.2f})")  # fmt: skip
    chosen = last[args.method].method
    label = chosen if chosen == args.method else f"{args.method}:{chosen}"
    print(f"{'stage':16s} {label:>14s} {'paper':>10s}")
    ex = med(extract_ms)
    print(
        f"{'extract (1 img)':16s} {ex:14.2f} {ex:10.2f}   ORB + depth sampling, once per image (on the agent)"
    )
    stages = list(dict.fromkeys([*stage_ms[args.method], *stage_ms["paper"]]))
    for s in stages:
        a = stage_ms[args.method].get(s)
        b = stage_ms["paper"].get(s)
        print(f"{s:16s} {_fmt(med(a) if a else None):>14s} {_fmt(med(b) if b else None):>10s}")
    ta, tp = med(totals[args.method]), med(totals["paper"])
    print(f"{'estimate':16s} {ta:14.2f} {tp:10.2f}   features -> pose; ratio {label}/paper = {ta / tp:.2f}")
    print(
        f"{'pair total':16s} {ta + 2 * ex:14.2f} {tp + 2 * ex:10.2f}   2 extractions + estimate; ratio = {(ta + 2 * ex) / (tp + 2 * ex):.2f}"
    )
    # Absolute times move several-fold with the load of this shared machine; ORB on 2000 features is the
    # figure ANCHORS.md quotes for an idle machine of this class, printed for orientation only.
    orb_ref = med(_time_orb_reference(imgs[0], args.repeat))
    print(
        f"orientation: ORB 2000 features {orb_ref:.2f} ms in this run (ANCHORS.md: about {_ANCHOR_ORB_2000_MS:.0f} ms)"
    )
    ps = stage_ms["paper"]
    to_e = med([sum(v) for v in zip(ps["match"], ps["undistort"], ps["essential"], strict=True)])
    print(f"paper: matching to essential matrix {to_e:.2f} ms (the paper reports 87 ms on its machine)")
    for m in methods:
        r = last[m]
        print(f"  {m:10s} {r.method:9s} {r.status:8s} matches {r.matches} inliers {r.inliers} {r.reason}")
    return 0


_ANCHOR_ORB_2000_MS = 9.0


def _time_orb_reference(image: np.ndarray, repeat: int) -> list[float]:
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    orb = cv2.ORB.create(nfeatures=2000)
    times = []
    for _ in range(max(repeat, 3)):
        t0 = time.perf_counter()
        orb.detectAndCompute(grey, None)
        times.append(1e3 * (time.perf_counter() - t0))
    return times


# --------------------------------------------------------------------------------------------------
# Dispatch

_COMMANDS = {
    "pose": (_add_pose_arguments, _run_pose),
    "pose-eval": (_add_eval_arguments, _run_eval),
    "bench-pose": (_add_bench_arguments, _run_bench),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of whichever of pose / pose-eval / bench-pose `parser` is (by its prog's last word)."""
    name = parser.prog.split()[-1]
    if name not in _COMMANDS:
        raise ValueError(f"ego.pose_cli serves {tuple(_COMMANDS)}, not {name!r}")
    _COMMANDS[name][0](parser)
    parser.set_defaults(pose_command=name)


def run(args: argparse.Namespace) -> int:
    """Exit status: 0 done (pose: accepted), 1 pose refused, 2 bad input (message on stderr)."""
    try:
        return _COMMANDS[args.pose_command][1](args)
    except CoopError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
