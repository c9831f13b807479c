"""Image pixels to metric positions: ground-plane homography, calibrated camera over a ground plane, depth.

Pixel coordinates are (u, v) = (column, row) throughout, in the full-resolution image.

Three mappings, all pure functions of arrays:

* **Homography** `H_uv`: (u, v, 1) -> (X, Y, W) on a plane, divide by W. Positions are in that plane's own
  metric frame (the "ground frame"). Trap: ETH/UCY ship `H.txt` that takes **(row, col, 1)**; convert it
  with `homography_uv_from_rowcol` (or `read_homography(path, order="rowcol")`).
* **Camera over a ground plane**: intrinsics K, distortion, and the plane in the camera frame (unit normal
  pointing *up* and the camera's height above it). A pixel's ray meets the plane at a 3-D point in the
  **camera frame** (OpenCV: x right, y down, z forward).
* **Depth**: a pixel and its z-depth back-project to a 3-D point in the camera frame.

`HomographyMapping` and `CameraGroundMapping` wrap the first two behind one small interface
(`GroundMapping`) that the detectors use: anchor pixel -> position, the image direction of "down" (towards
the feet), and person width/height in metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import cv2
import numpy as np

from shared.errors import ConfigError

PositionFrame = Literal["ground", "camera"]

# (row, col, 1) <-> (u, v, 1): swapping the first two homogeneous coordinates.
SWAP_ROW_COL = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------------------------------
# Homography


def homography_uv_from_rowcol(h_rowcol: np.ndarray) -> np.ndarray:
    """A homography that takes (row, col, 1) (the ETH/UCY `H.txt` convention) -> one that takes (u, v, 1)."""
    h = np.asarray(h_rowcol, dtype=np.float64)
    if h.shape != (3, 3):
        raise ValueError(f"homography must be 3x3, got {h.shape}")
    return h @ SWAP_ROW_COL


MIN_SINGULAR_RATIO = 1e-9  # real ground homographies sit near 1e-4 (the demo's 6e-4, ETH's 3e-4)


def homography_is_singular(h: np.ndarray) -> bool:
    """Whether the 3x3 `h` is singular at double precision: its smallest singular value is below
    MIN_SINGULAR_RATIO of its largest (scale-free; the zero matrix too)."""
    s = np.linalg.svd(h, compute_uv=False)
    return not bool(s[-1] > MIN_SINGULAR_RATIO * s[0])


def read_homography(path: str | Path, order: Literal["uv", "rowcol"] = "uv") -> np.ndarray:
    """Read a 3x3 image -> plane homography from a whitespace text file; returns it as taking (u, v, 1).

    order: which pixel order the file's matrix takes; "rowcol" for ETH/UCY `H.txt` files.
    Raises ConfigError if the file is missing, not 3x3, non-finite or singular.
    """
    p = Path(path)
    try:
        h = np.loadtxt(p, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise ConfigError(f"{p}: cannot read a 3x3 homography ({e})") from e
    if h.shape != (3, 3) or not np.all(np.isfinite(h)):
        raise ConfigError(f"{p}: expected a finite 3x3 homography matrix, got shape {h.shape}")
    if homography_is_singular(h):
        raise ConfigError(f"{p}: homography is singular (it maps the image onto a line or a point, not a plane)")
    if order == "rowcol":
        return homography_uv_from_rowcol(h)
    if order != "uv":
        raise ConfigError(f"{p}: homography order must be 'uv' or 'rowcol', got {order!r}")
    return h


def apply_homography(h: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 3x3 homography to (N, 2) points; returns (N, 2). Points whose W is ~0 come out NaN."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    hom = pts @ h[:, :2].T + h[:, 2]
    w = hom[:, 2:3]
    # a W near zero is the plane's horizon: the pixel has no finite position on the plane
    scale = np.abs(hom[:, :2]).max(axis=1, keepdims=True) + 1.0
    bad = np.abs(w) < 1e-12 * scale
    out = hom[:, :2] / np.where(bad, 1.0, w)
    out[bad[:, 0]] = np.nan
    return out


def homography_jacobian(h: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """d(plane X, Y)/d(u, v) of the mapping at (N, 2) pixels; returns (N, 2, 2) in metres per pixel."""
    pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    hom = pts @ h[:, :2].T + h[:, 2]
    w = hom[:, 2]
    xy = hom[:, :2] / w[:, None]
    # quotient rule: d(n_i / w)/dp_j = (h_ij - xy_i * h_2j) / w
    jac = (h[None, :2, :2] - xy[:, :, None] * h[None, 2:3, :2]) / w[:, None, None]
    return jac



def camera_from_ground_homography(h_uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """(3, 4) projection matrix world (X, Y, Z, 1) -> pixel (u, v, w) of a camera known only by its ground
    homography `h_uv` ((u, v, 1) -> (X, Y, W), metres; Z up, ground Z = 0), for a `width` x `height` image.

    A plane homography fixes the camera up to its focal length when the pixels are square and the principal
    point is the image centre (Zhang's two constraints on the plane's axes: orthogonal and of equal length,
    least squares over both for the one unknown 1/f^2). Ground points project exactly through h_uv's
    inverse; the third column (height) follows from the recovered rotation, signed so that the camera is
    above the ground. Raises ConfigError when no such camera fits (e.g. an affine homography)."""
    g = np.linalg.inv(np.asarray(h_uv, dtype=np.float64))
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    # sign: the ground seen at the bottom centre is in front of the camera (w > 0)
    seen = apply_homography(h_uv, np.array([[cx, height - 1.0]]))[0]
    if (g @ np.r_[seen, 1.0])[2] < 0:
        g = -g
    a = np.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy], [0.0, 0.0, 1.0]]) @ g
    a1, a2 = a[:, 0], a[:, 1]
    # with K = diag(f, f, 1):  (a1x a2x + a1y a2y) / f^2 + a1z a2z = 0  and  |r1|^2 = |r2|^2
    coef = np.array([a1[0] * a2[0] + a1[1] * a2[1], a1[0] ** 2 + a1[1] ** 2 - a2[0] ** 2 - a2[1] ** 2])
    rhs = -np.array([a1[2] * a2[2], a1[2] ** 2 - a2[2] ** 2])
    inv_f2 = float(coef @ rhs / (coef @ coef)) if float(coef @ coef) > 0 else -1.0
    if not (np.isfinite(inv_f2) and inv_f2 > 0):
        raise ConfigError("homography: no camera with square pixels and a centred principal point fits it "
                          "(is it the ground-plane homography of a perspective camera?)")
    f = 1.0 / np.sqrt(inv_f2)
    k = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    m = np.linalg.solve(k, g)
    s = 2.0 / (np.linalg.norm(m[:, 0]) + np.linalg.norm(m[:, 1]))  # g = K [r1 r2 t] / s
    r3 = np.cross(m[:, 0], m[:, 1])
    p = np.c_[g[:, 0], g[:, 1], k @ (r3 / np.linalg.norm(r3)) / s, g[:, 2]]
    # the camera is above the ground: a point lifted 1 m above the ground seen at the bottom centre rises
    lo, hi = p @ np.r_[seen, 0.0, 1.0], p @ np.r_[seen, 1.0, 1.0]
    if hi[1] / hi[2] > lo[1] / lo[2]:
        p[:, 2] = -p[:, 2]
    return p


def project(p: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of (N, 3) world points through a (3, 4) projection matrix (NaN behind the camera)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    q = np.c_[pts, np.ones(len(pts))] @ np.asarray(p, dtype=np.float64).T
    w = q[:, 2:3]
    return np.where(w > 1e-12, q[:, :2] / np.where(np.abs(w) > 1e-12, w, 1.0), np.nan)

# ----------------------------------------------------------------------------------------------------------
# Calibrated camera over a ground plane


@dataclass(frozen=True)
class GroundPlane:
    """The ground plane in the camera frame: points X with `up · X = -height_m`.

    up: (3,) unit vector pointing up (away from the ground), camera frame. A level camera has up = (0, -1, 0).
    height_m: the camera centre's height above the plane, metres (> 0).
    """

    up: np.ndarray
    height_m: float

    def __post_init__(self) -> None:
        up = np.asarray(self.up, dtype=np.float64).reshape(3)
        n = float(np.linalg.norm(up))
        if not np.isfinite(n) or n < 1e-9:
            raise ConfigError(f"ground plane: 'up' must be a non-zero finite 3-vector, got {self.up}")
        if not (np.isfinite(self.height_m) and self.height_m > 0):
            raise ConfigError(f"ground plane: 'height_m' must be > 0 metres, got {self.height_m}")
        object.__setattr__(self, "up", up / n)


def ground_plane_from_tilt(height_m: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> GroundPlane:
    """The ground plane of a camera `height_m` above the ground, pitched down by `pitch_deg` (0 = level
    optical axis, 90 = looking straight down) and rolled by `roll_deg` about its optical axis (positive =
    clockwise as seen in the image)."""
    p, r = np.radians(pitch_deg), np.radians(roll_deg)
    # level camera: up = -y. Pitching the camera down by p tips world-up towards -z in the camera frame.
    up = np.array([0.0, -np.cos(p), -np.sin(p)])
    # a roll of r about the optical axis rotates the camera-frame coordinates of up by -r about z
    c, s = np.cos(-r), np.sin(-r)
    up = np.array([c * up[0] - s * up[1], s * up[0] + c * up[1], up[2]])
    return GroundPlane(up=up, height_m=float(height_m))


def pixel_rays(pixels: np.ndarray, k: np.ndarray, dist: np.ndarray | None = None) -> np.ndarray:
    """(N, 2) distorted pixels -> (N, 3) ray directions (x, y, 1) in the camera frame (undistorted)."""
    pts = np.ascontiguousarray(np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2))
    if len(pts) == 0:
        return np.zeros((0, 3))
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    norm = cv2.undistortPoints(pts, np.asarray(k, dtype=np.float64), d).reshape(-1, 2)
    return np.c_[norm, np.ones(len(norm))]


def pixels_to_ground_camera(
    pixels: np.ndarray, k: np.ndarray, dist: np.ndarray | None, plane: GroundPlane
) -> np.ndarray:
    """Intersect the rays of (N, 2) pixels with the ground plane; returns (N, 3) camera-frame metres.

    Rows whose ray is parallel to the plane or meets it behind the camera (at or above the horizon) are NaN.
    """
    rays = pixel_rays(pixels, k, dist)
    denom = rays @ plane.up
    # along the ray X = s * ray: up·X = -h  ->  s = -h / (up·ray); s must be positive (in front)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -plane.height_m / denom
    ok = np.isfinite(s) & (s > 0) & (np.abs(denom) > 1e-9)
    out = rays * np.where(ok, s, np.nan)[:, None]
    return out


def camera_to_pixels(points: np.ndarray, k: np.ndarray, dist: np.ndarray | None = None) -> np.ndarray:
    """Project (N, 3) camera-frame points to (N, 2) distorted pixels (points must have z > 0)."""
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    if len(pts) == 0:
        return np.zeros((0, 2))
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), np.asarray(k, dtype=np.float64), d)
    return uv.reshape(-1, 2)


def height_above_plane(points: np.ndarray, plane: GroundPlane) -> np.ndarray:
    """Signed height (metres) of (N, 3) camera-frame points above the ground plane."""
    return np.asarray(points, dtype=np.float64).reshape(-1, 3) @ plane.up + plane.height_m


def ground_axes(plane: GroundPlane) -> np.ndarray:
    """(2, 3) orthonormal in-plane axes (rows) for bird's-eye coordinates: the first is the camera's x axis
    made horizontal, the second its optical axis made horizontal (for a level camera: x and z)."""
    up = plane.up
    a = np.array([1.0, 0.0, 0.0]) - up[0] * up
    if np.linalg.norm(a) < 1e-6:  # camera x axis vertical: fall back to the optical axis
        a = np.array([0.0, 0.0, 1.0]) - up[2] * up
    a /= np.linalg.norm(a)
    b = np.cross(a, up)  # x cross up = forward for a level OpenCV camera (x right, up = -y)
    return np.stack([a, b])


def bird_eye(points: np.ndarray, plane: GroundPlane) -> np.ndarray:
    """(N, 3) camera-frame points -> (N, 2) coordinates on the ground plane along `ground_axes(plane)`."""
    return np.asarray(points, dtype=np.float64).reshape(-1, 3) @ ground_axes(plane).T


# ----------------------------------------------------------------------------------------------------------
# Depth


def backproject_depth(
    pixels: np.ndarray, depth_m: np.ndarray, k: np.ndarray, dist: np.ndarray | None = None
) -> np.ndarray:
    """(N, 2) pixels with (N,) z-depth in metres -> (N, 3) camera-frame points. NaN depth gives NaN rows."""
    rays = pixel_rays(pixels, k, dist)
    return rays * np.asarray(depth_m, dtype=np.float64).reshape(-1, 1)


def backproject_depth_image(
    depth_m: np.ndarray, k: np.ndarray, mask: np.ndarray | None = None, dist: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project the valid pixels of an (H, W) z-depth image (metres; NaN or <= 0 invalid), optionally
    only where `mask` is non-zero. Returns ((N, 3) camera-frame points, (N, 2) their (u, v) pixels)."""
    d = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    if mask is not None:
        valid &= np.asarray(mask) != 0
    v, u = np.nonzero(valid)
    pix = np.c_[u, v].astype(np.float64)
    if dist is None:
        # no distortion: the inverse of K is exact and much faster than undistortPoints
        kk = np.asarray(k, dtype=np.float64)
        z = d[v, u]
        x = (pix[:, 0] - kk[0, 2] - kk[0, 1] * (pix[:, 1] - kk[1, 2]) / kk[1, 1]) / kk[0, 0]
        y = (pix[:, 1] - kk[1, 2]) / kk[1, 1]
        return np.c_[x * z, y * z, z], pix
    return backproject_depth(pix, d[v, u], k, dist), pix


# ----------------------------------------------------------------------------------------------------------
# The interface the detectors use


class GroundMapping(Protocol):
    """What a detector needs to turn a blob into a metric position and a size."""

    @property
    def frame(self) -> PositionFrame:
        """The frame positions come out in: "ground" (the homography's plane) or "camera" (3-D)."""
        ...

    def to_position(self, pixels: np.ndarray) -> np.ndarray:
        """(N, 2) anchor pixels -> (N, 3) positions in `frame` (NaN rows where the pixel has none)."""
        ...

    def down_direction(self, pixels: np.ndarray) -> np.ndarray:
        """(N, 2) unit image vectors at the pixels pointing from a person's head towards the feet."""
        ...

    def person_size(
        self, foot: np.ndarray, head: np.ndarray, width_px: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Foot and head pixels (N, 2) and the blob's width across the vertical (N,) pixels ->
        (height_m (N,), width_m (N,)); height is NaN where the mapping cannot measure it."""
        ...

    def pixel_area_m2(self, pixels: np.ndarray) -> np.ndarray:
        """(N,) ground area of one pixel at each pixel, square metres; NaN where the mapping measures a
        person's height instead (the blob area then sets no limit)."""
        ...


@dataclass(frozen=True)
class HomographyMapping:
    """Positions on the plane of an image -> plane homography, published in the "ground" frame.

    h_uv: (3, 3) taking (u, v, 1) -> (X, Y, W), metres. A homography cannot measure height, so only the
    width across the vertical and the pixel area are metric. "Down" in the image is +v (row increasing),
    unless `down_vp` gives the image point where vertical lines meet below the camera (the nadir's
    vanishing point, (u, v) pixels), for steep or tilted views.
    """

    h_uv: np.ndarray
    down_vp: tuple[float, float] | None = None

    @property
    def frame(self) -> PositionFrame:
        return "ground"

    def to_position(self, pixels: np.ndarray) -> np.ndarray:
        xy = apply_homography(self.h_uv, pixels)
        return np.c_[xy, np.zeros(len(xy))]

    def down_direction(self, pixels: np.ndarray) -> np.ndarray:
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        if self.down_vp is None:
            return np.tile([0.0, 1.0], (len(pts), 1))
        d = np.asarray(self.down_vp, dtype=np.float64) - pts
        n = np.linalg.norm(d, axis=1, keepdims=True)
        return np.where(n > 1e-9, d / np.maximum(n, 1e-9), [0.0, 1.0])

    def person_size(
        self, foot: np.ndarray, head: np.ndarray, width_px: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        foot = np.asarray(foot, dtype=np.float64).reshape(-1, 2)
        down = self.down_direction(foot)
        across = np.c_[-down[:, 1], down[:, 0]]
        jac = homography_jacobian(self.h_uv, foot)
        # metres per pixel along the image direction perpendicular to the vertical, at the foot
        scale = np.linalg.norm(np.einsum("nij,nj->ni", jac, across), axis=1)
        return np.full(len(foot), np.nan), np.asarray(width_px, dtype=np.float64) * scale

    def pixel_area_m2(self, pixels: np.ndarray) -> np.ndarray:
        return np.abs(np.linalg.det(homography_jacobian(self.h_uv, pixels)))


@dataclass(frozen=True)
class CameraGroundMapping:
    """Positions where pixel rays meet the ground plane, published as 3-D points in the "camera" frame.

    k: (3, 3) intrinsics; dist: distortion coefficients (OpenCV order k1 k2 p1 p2 [k3 ...]) or None;
    plane: the ground in the camera frame.
    """

    k: np.ndarray
    dist: np.ndarray | None
    plane: GroundPlane

    @property
    def frame(self) -> PositionFrame:
        return "camera"

    def to_position(self, pixels: np.ndarray) -> np.ndarray:
        return pixels_to_ground_camera(pixels, self.k, self.dist, self.plane)

    def down_direction(self, pixels: np.ndarray) -> np.ndarray:
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        ground = self.to_position(pts)
        # where the point 0.5 m above each ground point projects: the image vertical runs from there down
        above = ground + 0.5 * self.plane.up
        out = np.tile([0.0, 1.0], (len(pts), 1))
        ok = np.all(np.isfinite(ground), axis=1) & (above[:, 2] > 1e-6)
        if np.any(ok):
            d = pts[ok] - camera_to_pixels(above[ok], self.k, self.dist)
            n = np.linalg.norm(d, axis=1, keepdims=True)
            out[ok] = np.where(n > 1e-9, d / np.maximum(n, 1e-9), [0.0, 1.0])
        return out

    def person_size(
        self, foot: np.ndarray, head: np.ndarray, width_px: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        foot = np.asarray(foot, dtype=np.float64).reshape(-1, 2)
        ground = self.to_position(foot)
        ray = pixel_rays(head, self.k, self.dist)
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        up = self.plane.up
        # height: the point of the vertical line G + s*up closest to the head ray (least squares in s, t)
        a = np.stack([np.tile(up, (len(ray), 1)), -ray], axis=2)  # (N, 3, 2)
        b = -ground
        height = np.full(len(foot), np.nan)
        for i in range(len(foot)):
            if np.all(np.isfinite(ground[i])):
                sol, *_ = np.linalg.lstsq(a[i], b[i], rcond=None)
                height[i] = sol[0]
        # width: pixels times metres per pixel at the foot's distance along the optical axis (the width
        # is measured across an upright figure, so mostly along image rows: fx)
        width = np.asarray(width_px, dtype=np.float64) * ground[:, 2] / float(self.k[0, 0])
        return height, width

    def pixel_area_m2(self, pixels: np.ndarray) -> np.ndarray:
        # NaN: an upright person's pixels do not lie on the ground, and this mapping measures height instead
        return np.full(len(np.asarray(pixels).reshape(-1, 2)), np.nan)
