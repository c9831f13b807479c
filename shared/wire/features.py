"""ORB features of one camera image and their compact binary wire message.

An agent extracts features from its camera (keypoints, ORB descriptors, z-depth at the keypoints when it
has a depth sensor, its intrinsics and image size) and serves them on its `features` queryable; the ego
matches two such sets to recover the relative pose of the cameras (`ego.pose_estimation`).

Frames and units: keypoints are pixel coordinates (x right, y down) of the *raw* image, i.e. still
distorted when the intrinsics carry distortion; depth is z-depth in metres along the camera's optical
axis (OpenCV camera frame), 0 where unknown.

Wire format (version 1, little-endian, no pickle), a fixed header followed by variable blocks:

    offset  size  field
    0       4     magic b"CPFT"
    4       2     version (u16) = 1
    6       2     flags (u16): bit 0 = depth block present; other bits must be 0
    8       4     n, number of keypoints (u32), <= MAX_KEYPOINTS
    12      2     descriptor length in bytes (u16) = 32 (ORB)
    14      2     number of distortion coefficients (u16): 0, 4, 5, 8, 12 or 14 (OpenCV order)
    16      2     sender length in bytes (u16), <= MAX_SENDER_BYTES
    18      2     image width (u16), 1..MAX_IMAGE_SIDE
    20      2     image height (u16), 1..MAX_IMAGE_SIDE
    22      2     reserved (u16) = 0
    24      8     seq (u64)
    32      8     stamp (f64), seconds since the epoch
    40      8     ORB pyramid scale factor (f64), in (1, 4]
    48      32    fx, fy, cx, cy (4 x f64), pixels
    80      ...   sender (UTF-8, [A-Za-z0-9_.-]*), distortion (f64 each),
                  keypoints (n x 2 f32, pixels), octaves (n x u8), descriptors (n x 32 u8),
                  depth (n x f32, metres, 0 = unknown) when flag bit 0 is set

The length must match the header exactly and may not exceed `MAX_MESSAGE_BYTES`; every number is
checked (finite, in range) before anything is built. Every failure raises `MessageError(reason, detail)`
with a stable `reason` key usable as a drop counter.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Set as AbstractSet
from dataclasses import dataclass

import numpy as np

from shared.errors import MessageError
from shared.wire.header import check_sender
from shared.wire.spec import MessageSpec

SCHEMA = "coop.features"
VERSION = 1
MAGIC = b"CPFT"
DESCRIPTOR_BYTES = 32  # ORB
MAX_KEYPOINTS = 10_000
MAX_SENDER_BYTES = 64
MAX_IMAGE_SIDE = 8192
MAX_DEPTH_M = 1000.0
# A border of this many pixels around the image is tolerated for keypoints (sub-pixel positions at the edge).
KEYPOINT_MARGIN_PX = 2.0
VALID_DIST_COUNTS = (0, 4, 5, 8, 12, 14)
MAX_ABS_DISTORTION = 1e4
FLAG_DEPTH = 0x1

_HEADER = struct.Struct("<4sHHIHHHHHHQdd4d")
HEADER_BYTES = _HEADER.size  # 80
_PER_KEYPOINT_BYTES = 8 + 1 + DESCRIPTOR_BYTES + 4
# Largest legal message: header, longest sender, 14 distortion terms, MAX_KEYPOINTS with depth (~450 kB).
MAX_MESSAGE_BYTES = HEADER_BYTES + MAX_SENDER_BYTES + 14 * 8 + MAX_KEYPOINTS * _PER_KEYPOINT_BYTES
_SENDER_RE = re.compile(r"[A-Za-z0-9_.\-]*")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels with optional OpenCV distortion (k1 k2 p1 p2 [k3 [k4 k5 k6 ...]])."""

    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy, *self.dist)
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
            raise MessageError("non_finite", f"intrinsics must be finite numbers, got {values}")
        if not (self.fx > 0 and self.fy > 0):
            raise MessageError(
                "out_of_range", f"intrinsics fx, fy must be > 0 pixels, got {self.fx}, {self.fy}"
            )
        if len(self.dist) not in VALID_DIST_COUNTS:
            raise MessageError(
                "bad_shape",
                f"intrinsics dist must have one of {VALID_DIST_COUNTS} terms, got {len(self.dist)}",
            )

    @property
    def matrix(self) -> np.ndarray:
        """K, (3, 3) float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(d != 0.0 for d in self.dist)

    @property
    def focal(self) -> float:
        """Geometric mean focal length in pixels: converts normalized-plane errors to pixels."""
        return math.sqrt(self.fx * self.fy)


@dataclass(frozen=True, eq=False)
class Features:
    """ORB features of one image.

    keypoints:   (N, 2) float32, pixels in the raw (distorted) image, x right, y down
    octaves:     (N,) uint8, ORB pyramid level of each keypoint (its localisation noise grows as
                 scale_factor ** octave)
    descriptors: (N, 32) uint8, ORB
    depth:       (N,) float32 z-depth in metres at each keypoint, 0 = unknown; None = camera has no depth
    intrinsics:  of the camera that took the image
    image_size:  (width, height) pixels
    scale_factor: ORB pyramid scale factor
    sender, seq, stamp: who sent it, its sequence number, seconds since the epoch (0 when offline)
    """

    keypoints: np.ndarray
    octaves: np.ndarray
    descriptors: np.ndarray
    depth: np.ndarray | None
    intrinsics: Intrinsics
    image_size: tuple[int, int]
    scale_factor: float = 1.2
    sender: str = ""
    seq: int = 0
    stamp: float = 0.0

    def __post_init__(self) -> None:
        validate_features(self)

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    @property
    def has_depth(self) -> bool:
        return self.depth is not None and bool(np.any(self.depth > 0))


def validate_features(f: Features) -> None:
    """Raise MessageError unless every field of `f` has the documented shape, dtype and range."""
    if not isinstance(f.intrinsics, Intrinsics):
        raise MessageError("bad_type", f"intrinsics must be Intrinsics, got {type(f.intrinsics).__name__}")
    if (
        not isinstance(f.image_size, tuple)
        or len(f.image_size) != 2
        or not all(isinstance(s, int) and 1 <= s <= MAX_IMAGE_SIDE for s in f.image_size)
    ):
        raise MessageError(
            "out_of_range", f"image_size must be (width, height) in 1..{MAX_IMAGE_SIDE}, got {f.image_size}"
        )
    w, h = f.image_size
    k = f.intrinsics
    # A principal point off the image or a focal length beyond 100 image widths is no real camera.
    if not (0 <= k.cx <= w and 0 <= k.cy <= h and k.fx <= 100 * w and k.fy <= 100 * h):
        raise MessageError("out_of_range", f"intrinsics {k.fx, k.fy, k.cx, k.cy} do not fit a {w}x{h} image")
    if any(abs(d) > MAX_ABS_DISTORTION for d in k.dist):
        raise MessageError(
            "out_of_range", f"distortion terms must be within +-{MAX_ABS_DISTORTION}, got {k.dist}"
        )
    for name, arr, dtype in (
        ("keypoints", f.keypoints, np.float32),
        ("octaves", f.octaves, np.uint8),
        ("descriptors", f.descriptors, np.uint8),
    ):
        if not isinstance(arr, np.ndarray) or arr.dtype != dtype:
            raise MessageError("bad_type", f"{name} must be a numpy array of {np.dtype(dtype).name}")
    n = f.keypoints.shape[0] if f.keypoints.ndim == 2 else -1
    if f.keypoints.shape != (n, 2) or n > MAX_KEYPOINTS:
        raise MessageError(
            "bad_shape", f"keypoints must be (N, 2) with N <= {MAX_KEYPOINTS}, got {f.keypoints.shape}"
        )
    if f.octaves.shape != (n,):
        raise MessageError("bad_shape", f"octaves must be ({n},), got {f.octaves.shape}")
    if f.descriptors.shape != (n, DESCRIPTOR_BYTES):
        raise MessageError(
            "bad_shape", f"descriptors must be ({n}, {DESCRIPTOR_BYTES}), got {f.descriptors.shape}"
        )
    if not np.all(np.isfinite(f.keypoints)):
        raise MessageError("non_finite", "keypoints contain NaN or infinity")
    m = KEYPOINT_MARGIN_PX
    if n and (
        f.keypoints[:, 0].min() < -m
        or f.keypoints[:, 0].max() > w + m
        or f.keypoints[:, 1].min() < -m
        or f.keypoints[:, 1].max() > h + m
    ):
        raise MessageError("out_of_range", f"keypoints must lie inside the {w}x{h} image")
    if n and int(f.octaves.max()) > 31:
        raise MessageError("out_of_range", f"octaves must be <= 31, got {int(f.octaves.max())}")
    if f.depth is not None:
        if not isinstance(f.depth, np.ndarray) or f.depth.dtype != np.float32 or f.depth.shape != (n,):
            raise MessageError("bad_shape", f"depth must be a float32 array of shape ({n},) or None")
        if not np.all(np.isfinite(f.depth)):
            raise MessageError("non_finite", "depth contains NaN or infinity (use 0 for unknown)")
        if n and (f.depth.min() < 0 or f.depth.max() > MAX_DEPTH_M):
            raise MessageError("out_of_range", f"depth must be 0 (unknown) or in (0, {MAX_DEPTH_M}] metres")
    if not (
        isinstance(f.scale_factor, int | float)
        and math.isfinite(f.scale_factor)
        and 1.0 < f.scale_factor <= 4.0
    ):
        raise MessageError("out_of_range", f"scale_factor must be in (1, 4], got {f.scale_factor}")
    if (
        not isinstance(f.sender, str)
        or len(f.sender.encode("utf-8")) > MAX_SENDER_BYTES
        or not _SENDER_RE.fullmatch(f.sender)
    ):
        raise MessageError(
            "bad_sender", f"sender must match [A-Za-z0-9_.-]{{0,{MAX_SENDER_BYTES}}}, got {f.sender!r}"
        )
    if not isinstance(f.seq, int) or not 0 <= f.seq < 2**64:
        raise MessageError("out_of_range", f"seq must be an unsigned 64-bit integer, got {f.seq!r}")
    if not (isinstance(f.stamp, int | float) and math.isfinite(f.stamp) and f.stamp >= 0):
        raise MessageError("out_of_range", f"stamp must be finite seconds >= 0, got {f.stamp!r}")


def encode_features(f: Features) -> bytes:
    """The version-1 wire message of `f` (see the module docstring)."""
    validate_features(f)
    sender = f.sender.encode("utf-8")
    n = len(f)
    k = f.intrinsics
    header = _HEADER.pack(
        MAGIC, VERSION, FLAG_DEPTH if f.depth is not None else 0, n, DESCRIPTOR_BYTES, len(k.dist),
        len(sender), f.image_size[0], f.image_size[1], 0, f.seq, float(f.stamp), float(f.scale_factor),
        k.fx, k.fy, k.cx, k.cy,
    )  # fmt: skip
    parts = [
        header,
        sender,
        np.asarray(k.dist, "<f8").tobytes(),
        np.ascontiguousarray(f.keypoints, "<f4").tobytes(),
        f.octaves.tobytes(),
        np.ascontiguousarray(f.descriptors).tobytes(),
    ]
    if f.depth is not None:
        parts.append(np.ascontiguousarray(f.depth, "<f4").tobytes())
    data = b"".join(parts)
    if len(data) > MAX_MESSAGE_BYTES:  # cannot happen for a valid Features; kept as the explicit limit
        raise MessageError("too_large", f"features message is {len(data)} bytes > {MAX_MESSAGE_BYTES}")
    return data


def decode_features(data: bytes | bytearray | memoryview, max_bytes: int = MAX_MESSAGE_BYTES) -> Features:
    """Parse and validate a wire message; raises MessageError (never anything else) if it is not valid."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise MessageError("bad_type", f"features message must be bytes, got {type(data).__name__}")
    buf = bytes(data[: max_bytes + 1]) if len(data) > max_bytes else bytes(data)
    if len(buf) > max_bytes:
        raise MessageError("too_large", f"features message is {len(data)} bytes > limit {max_bytes}")
    if len(buf) < HEADER_BYTES:
        raise MessageError("truncated", f"features message is {len(buf)} bytes, header needs {HEADER_BYTES}")
    (magic, version, flags, n, desc_len, n_dist, sender_len, width, height, reserved, seq, stamp, scale,
     fx, fy, cx, cy) = _HEADER.unpack_from(buf, 0)  # fmt: skip
    if magic != MAGIC:
        raise MessageError("bad_magic", f"features message starts with {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise MessageError("bad_version", f"features message version {version}, this build reads {VERSION}")
    if flags & ~FLAG_DEPTH or reserved != 0:
        raise MessageError("bad_header", f"unknown flags 0x{flags:04x} or reserved field {reserved} != 0")
    if desc_len != DESCRIPTOR_BYTES:
        raise MessageError("bad_header", f"descriptor length {desc_len}, expected {DESCRIPTOR_BYTES} (ORB)")
    if n > MAX_KEYPOINTS:
        raise MessageError("too_large", f"{n} keypoints > limit {MAX_KEYPOINTS}")
    if n_dist not in VALID_DIST_COUNTS:
        raise MessageError("bad_header", f"{n_dist} distortion terms, expected one of {VALID_DIST_COUNTS}")
    if sender_len > MAX_SENDER_BYTES:
        raise MessageError("bad_sender", f"sender of {sender_len} bytes > {MAX_SENDER_BYTES}")
    has_depth = bool(flags & FLAG_DEPTH)
    expected = (
        HEADER_BYTES + sender_len + 8 * n_dist + n * (8 + 1 + DESCRIPTOR_BYTES + (4 if has_depth else 0))
    )
    if len(buf) < expected:
        raise MessageError("truncated", f"features message is {len(buf)} bytes, header announces {expected}")
    if len(buf) > expected:
        raise MessageError("bad_length", f"features message is {len(buf)} bytes, header announces {expected}")
    off = HEADER_BYTES
    try:
        sender = buf[off : off + sender_len].decode("utf-8")
    except UnicodeDecodeError as e:
        raise MessageError("bad_sender", f"sender is not UTF-8: {e}") from None
    off += sender_len
    dist = np.frombuffer(buf, "<f8", n_dist, off)
    off += 8 * n_dist
    keypoints = np.frombuffer(buf, "<f4", 2 * n, off).reshape(n, 2).astype(np.float32)
    off += 8 * n
    octaves = np.frombuffer(buf, np.uint8, n, off).copy()
    off += n
    descriptors = np.frombuffer(buf, np.uint8, n * DESCRIPTOR_BYTES, off).reshape(n, DESCRIPTOR_BYTES).copy()
    off += n * DESCRIPTOR_BYTES
    depth = np.frombuffer(buf, "<f4", n, off).astype(np.float32) if has_depth else None
    intrinsics = Intrinsics(float(fx), float(fy), float(cx), float(cy), tuple(float(d) for d in dist))
    return Features(
        keypoints=keypoints,
        octaves=octaves,
        descriptors=descriptors,
        depth=depth,
        intrinsics=intrinsics,
        image_size=(int(width), int(height)),
        scale_factor=float(scale),
        sender=sender,
        seq=int(seq),
        stamp=float(stamp),
    )


def _decode(data: bytes, known_senders: AbstractSet[str] | None = None) -> Features:
    f = decode_features(data)
    check_sender(f.sender, known_senders)
    return f


SPEC: MessageSpec[Features] = MessageSpec(SCHEMA, "features", "agent", Features, MAX_MESSAGE_BYTES, SCHEMA, None,
                                          encode_features, _decode)
