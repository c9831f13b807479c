"""ORB feature extraction on real frames and the features wire codec under valid and hostile input."""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.errors import MessageError
from shared.features import extract_features, orb_detector, sample_depth
from shared.wire.features import (
    HEADER_BYTES,
    MAX_KEYPOINTS,
    MAX_MESSAGE_BYTES,
    Features,
    Intrinsics,
    decode_features,
    encode_features,
)

TUM = Intrinsics(517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633))


@pytest.fixture(scope="module")
def tum_frame(multiview_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    d = multiview_dir / "tum_fr1_xyz"
    img = cv2.imread(str(d / "rgb/1305031102.175304.png"), cv2.IMREAD_COLOR)
    raw = cv2.imread(str(d / "depth/1305031102.160407.png"), cv2.IMREAD_UNCHANGED)
    assert img is not None and raw is not None
    return img, raw.astype(np.float32) / 5000


@pytest.fixture(scope="module")
def tum_features(tum_frame: tuple[np.ndarray, np.ndarray]) -> Features:
    img, depth = tum_frame
    return extract_features(img, TUM, depth, n_features=1500, sender="cam-1", seq=7, stamp=1305031102.4)


def test_extraction_on_a_real_frame(tum_features: Features, tum_frame: tuple[np.ndarray, np.ndarray]) -> None:
    f = tum_features
    assert len(f) == 1500  # the textured TUM desk fills the cap
    assert f.keypoints.dtype == np.float32 and f.descriptors.shape == (1500, 32)
    assert f.image_size == (640, 480)
    assert f.octaves.max() >= 4  # the pyramid is used
    assert f.depth is not None and f.has_depth
    valid = f.depth > 0
    # Most keypoints get a depth, but not all: occlusion edges and holes are rejected.
    assert 0.5 < valid.mean() < 0.95
    # Every accepted depth agrees with the raw pixel under the keypoint within the 5 % spread rule.
    _, depth = tum_frame
    xi = np.rint(f.keypoints[valid, 0]).astype(int)
    yi = np.rint(f.keypoints[valid, 1]).astype(int)
    assert np.all(np.abs(depth[yi, xi] - f.depth[valid]) <= 0.05 * f.depth[valid] + 1e-6)
    assert 0.3 < float(np.median(f.depth[valid])) < 3.0  # a desk scene, metres


def test_the_detector_bench_pose_floor_times_is_the_one_extraction_runs(
    tum_features: Features, tum_frame: tuple[np.ndarray, np.ndarray]
) -> None:
    """`orb_detector()` with its defaults gives exactly the keypoints and descriptors of `extract_features`."""
    kps, desc = orb_detector().detectAndCompute(cv2.cvtColor(tum_frame[0], cv2.COLOR_BGR2GRAY), None)
    assert np.array_equal(desc, tum_features.descriptors)
    assert np.array_equal(np.asarray(cv2.KeyPoint.convert(kps), np.float32), tum_features.keypoints)


def test_sample_depth_rejects_edges_and_holes() -> None:
    depth = np.full((20, 20), 2.0, np.float32)
    depth[:, 10:] = 4.0  # an occluding edge between x = 9 and x = 10
    depth[15, 3] = 0.0  # a hole
    kps = np.array([[5, 5], [9.4, 5], [10.0, 5], [14, 5], [3, 15], [0, 0], [19.6, 5]], np.float32)
    d = sample_depth(depth, kps)
    assert d.tolist() == [2.0, 0.0, 0.0, 4.0, 0.0, 0.0, 0.0]


def test_round_trip_is_exact(tum_features: Features) -> None:
    data = encode_features(tum_features)
    assert len(data) == HEADER_BYTES + 5 + 5 * 8 + 1500 * (8 + 1 + 32 + 4)  # compact: ~66 kB, no padding
    g = decode_features(data)
    f = tum_features
    assert np.array_equal(g.keypoints, f.keypoints)
    assert np.array_equal(g.octaves, f.octaves)
    assert np.array_equal(g.descriptors, f.descriptors)
    assert g.depth is not None and f.depth is not None and np.array_equal(g.depth, f.depth)
    assert g.intrinsics == f.intrinsics and g.image_size == f.image_size
    assert (g.sender, g.seq, g.stamp, g.scale_factor) == ("cam-1", 7, 1305031102.4, 1.2)
    assert encode_features(g) == data


def test_round_trip_without_depth_and_empty() -> None:
    k = Intrinsics(500.0, 500.0, 320.0, 240.0)
    empty = Features(
        np.zeros((0, 2), np.float32), np.zeros(0, np.uint8), np.zeros((0, 32), np.uint8), None, k, (640, 480)
    )
    g = decode_features(encode_features(empty))
    assert len(g) == 0 and g.depth is None and g.intrinsics.dist == ()
    assert decode_features(bytearray(encode_features(empty))).image_size == (640, 480)
    assert len(decode_features(memoryview(encode_features(empty)))) == 0


def _valid_message(n: int = 50, depth: bool = True) -> bytes:
    rng = np.random.default_rng(3)
    f = Features(
        keypoints=(rng.random((n, 2)) * [640, 480]).astype(np.float32),
        octaves=rng.integers(0, 8, n).astype(np.uint8),
        descriptors=rng.integers(0, 256, (n, 32)).astype(np.uint8),
        depth=(rng.random(n) * 5).astype(np.float32) if depth else None,
        intrinsics=Intrinsics(500.0, 500.0, 320.0, 240.0, (0.1, -0.2, 0.0, 0.0, 0.05)),
        image_size=(640, 480),
        sender="agent_2",
        seq=3,
        stamp=10.0,
    )
    return encode_features(f)


def _reason(data: object) -> str:
    with pytest.raises(MessageError) as e:
        decode_features(data)  # type: ignore[arg-type]
    return e.value.reason


def _patch(data: bytes, offset: int, fmt: str, value: object) -> bytes:
    b = bytearray(data)
    struct.pack_into(fmt, b, offset, value)
    return bytes(b)


def test_malformed_messages_raise_message_error_with_reason() -> None:
    good = _valid_message()
    assert _reason(good[:10]) == "truncated"
    assert _reason(good[:-1]) == "truncated"
    assert _reason(good + b"\0") == "bad_length"
    assert _reason(b"XXXX" + good[4:]) == "bad_magic"
    assert _reason(_patch(good, 4, "<H", 2)) == "bad_version"
    assert _reason(_patch(good, 6, "<H", 0x8001)) == "bad_header"  # unknown flag
    assert _reason(_patch(good, 12, "<H", 64)) == "bad_header"  # descriptor length
    assert _reason(_patch(good, 14, "<H", 3)) == "bad_header"  # 3 distortion terms
    assert _reason(_patch(good, 8, "<I", MAX_KEYPOINTS + 1)) == "too_large"
    assert _reason(_patch(good, 8, "<I", 0xFFFFFFFF)) == "too_large"  # no huge allocation attempted
    assert _reason(_patch(good, 8, "<I", 49)) == "bad_length"  # count disagrees with the length
    assert _reason(_patch(good, 48, "<d", float("nan"))) == "non_finite"  # fx
    assert _reason(_patch(good, 48, "<d", -500.0)) == "out_of_range"
    assert _reason(_patch(good, 64, "<d", 1e9)) == "out_of_range"  # cx far off the image
    assert _reason(_patch(good, 18, "<H", 0)) == "out_of_range"  # width 0
    assert _reason(_patch(good, 40, "<d", 1.0)) == "out_of_range"  # scale factor
    assert _reason(_patch(good, 32, "<d", float("inf"))) == "out_of_range"  # stamp
    assert _reason("not bytes") == "bad_type"
    assert _reason(b"\0" * (MAX_MESSAGE_BYTES + 1)) == "too_large"


def test_hostile_values_in_the_arrays() -> None:
    good = _valid_message()
    kp_off = HEADER_BYTES + len("agent_2") + 5 * 8
    depth_off = kp_off + 50 * (8 + 1 + 32)
    assert _reason(_patch(good, kp_off, "<f", float("nan"))) == "non_finite"
    assert _reason(_patch(good, kp_off, "<f", 1e7)) == "out_of_range"  # keypoint off the image
    assert _reason(_patch(good, depth_off, "<f", float("inf"))) == "non_finite"
    assert _reason(_patch(good, depth_off, "<f", -1.0)) == "out_of_range"
    assert _reason(_patch(good, kp_off + 50 * 8, "<B", 200)) == "out_of_range"  # octave
    b = bytearray(good)
    b[HEADER_BYTES] = 0xFF  # sender not UTF-8
    assert _reason(bytes(b)) == "bad_sender"
    b = bytearray(good)
    b[HEADER_BYTES : HEADER_BYTES + 3] = b"a/*"  # not key-expression safe
    assert _reason(bytes(b)) == "bad_sender"


def test_encode_validates_too() -> None:
    k = Intrinsics(500.0, 500.0, 320.0, 240.0)
    with pytest.raises(MessageError):
        Features(np.zeros((3, 2)), np.zeros(3, np.uint8), np.zeros((3, 32), np.uint8), None, k, (640, 480))
    with pytest.raises(MessageError):
        Features(
            np.zeros((3, 2), np.float32),
            np.zeros(3, np.uint8),
            np.zeros((2, 32), np.uint8),
            None,
            k,
            (640, 480),
        )
    with pytest.raises(MessageError):
        Intrinsics(500.0, 500.0, 320.0, 240.0, (0.1, 0.2, 0.3))
    with pytest.raises(MessageError):
        Intrinsics(float("nan"), 500.0, 320.0, 240.0)


# What decoding refuses bytes from the bus with (shared/wire/features.py; the ego counts them by name)
DECODE_REASONS = {"bad_type", "too_large", "truncated", "bad_magic", "bad_version", "bad_header", "bad_sender",
                  "bad_length", "non_finite", "out_of_range"}
_GOOD = _valid_message(n=20)


def _decoded_or_reason(data: bytes) -> str:
    """'ok' if `data` decodes (and then it must be exactly what re-encodes to `data`), else the reason,
    which must be one of DECODE_REASONS."""
    try:
        f = decode_features(data)
    except MessageError as exc:
        assert exc.reason in DECODE_REASONS, exc
        return exc.reason
    assert encode_features(f) == data  # whatever is accepted is fully valid
    return "ok"


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(max_size=400), st.binary(max_size=400).map(lambda tail: _GOOD[:HEADER_BYTES] + tail)))
def test_random_bytes_are_refused_with_a_named_reason(data: bytes) -> None:
    """Random bytes, alone or after a valid header: refused for a listed reason (never accepted: a header
    that passes fixes the length, which a random tail does not meet)."""
    assert _decoded_or_reason(data) != "ok"


@settings(max_examples=400, deadline=None)
@given(
    st.lists(st.tuples(st.integers(0, len(_GOOD) - 1), st.integers(0, 255)), min_size=1, max_size=8),
    st.one_of(st.none(), st.integers(0, len(_GOOD) - 1)),
)
def test_mutated_messages_are_refused_with_a_named_reason_or_fully_valid(edits: list[tuple[int, int]],
                                                                         cut: int | None) -> None:
    """Bytes edited, and half the time cut short (cut None: whole)."""
    b = bytearray(_GOOD)
    for i, v in edits:
        b[i] = v
    outcome = _decoded_or_reason(bytes(b[:cut]))  # what is accepted re-encodes to exactly these bytes
    if cut is not None:
        assert outcome != "ok"  # the header's counts fix the length: a cut message is never accepted


def test_single_byte_edits_reach_both_outcomes() -> None:
    """The edits above are not all refused: a flipped byte of the seq or of a keypoint gives a valid message,
    one of each header field its own reason (a fixed sample, so both sides of the decoder are seen)."""
    expected = {0: "bad_magic", 4: "bad_version", 6: "bad_header", 8: "truncated", 12: "bad_header",
                16: "bad_sender", 20: "out_of_range", 24: "ok", HEADER_BYTES + 20: "ok",
                len(_GOOD) - 1: "out_of_range"}  # 8: more keypoints than bytes; the last: a depth's sign
    outcomes = {}
    for offset in expected:
        b = bytearray(_GOOD)
        b[offset] ^= 0xFF
        outcomes[offset] = _decoded_or_reason(bytes(b))
    assert outcomes == expected
