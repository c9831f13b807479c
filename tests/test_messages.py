import json

import numpy as np
import pytest

from shared.errors import MessageError
from shared.wire import (
    Forecast,
    ForecastBatch,
    Header,
    Health,
    PoseEstimate,
    Track,
    TrackBatch,
    decode,
    encode,
)


def track_batch(n: int = 2) -> TrackBatch:
    tracks = [Track(i, np.array([1.0 * i, 0.5, 5.0]), np.array([0.1, 0.0, -0.2]), 0.01 * np.eye(3), i % 2 == 0)
              for i in range(n)]
    return TrackBatch(Header("cam1", 3, 4_000_000_000, 1.7e9), tracks)


def as_dict(msg: object) -> dict:
    return json.loads(encode(msg))  # type: ignore[arg-type]


def bad(d: dict) -> bytes:
    return json.dumps(d).encode()


def test_round_trip_every_type() -> None:
    tb = track_batch()
    assert encode(decode(encode(tb), TrackBatch, {"cam1"})) == encode(tb)
    covs = np.stack([np.diag([0.1 * k, 0.05 * k]) for k in range(1, 13)])
    fb = ForecastBatch(Header("ego1", 0, 10, 1.0), [Forecast(7, ["cam1"], False, 9, 0.4, np.zeros(4), np.ones((12, 2)), covs)],
                       "constant_velocity", [("cam1", 3)])
    assert encode(decode(encode(fb), ForecastBatch)) == encode(fb)
    pe = PoseEstimate(Header("ego1", 0, 10, 1.0), "cam1", "cam2", np.eye(3), np.array([0.1, 0, 0]), "estimated")
    assert encode(decode(encode(pe), PoseEstimate)) == encode(pe)
    h = Health(Header("ego1", 0, 10, 1.0), {"ticks": 3}, {"cam1": 0.2}, {"forecast_ms": 1.5})
    assert encode(decode(encode(h), Health)) == encode(h)


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda d: d.__setitem__("seq", "3"), "invalid"),  # wrong type
        (lambda d: d.pop("tick"), "invalid"),  # missing field
        (lambda d: d["tracks"][0].__setitem__("p", [1.0, 2.0]), "invalid"),  # wrong length
        (lambda d: d["tracks"][0].__setitem__("v", [500.0, 0.0, 0.0]), "out_of_range"),  # faster than anyone walks
        (lambda d: d["tracks"][0].__setitem__("p", [1e9, 0.0, 0.0]), "out_of_range"),
        (lambda d: d.__setitem__("version", 2), "version"),
        (lambda d: d.__setitem__("schema", "coop.Other"), "wrong_schema"),
        (lambda d: d.__setitem__("extra", 1), "invalid"),
        (lambda d: d.__setitem__("sender", "cam 1; rm -rf"), "invalid"),
        (lambda d: d["tracks"][0].__setitem__("cov", [1, 0, 0, 0, -1, 0, 0, 0, 1]), "out_of_range"),  # not PSD
        (lambda d: d["tracks"].append(dict(d["tracks"][0])), "invalid"),  # duplicate id
        (lambda d: d["tracks"][0].__setitem__("visible", 1), "invalid"),  # int is not a boolean
    ],
)
def test_validation_errors(mutate, reason) -> None:  # type: ignore[no-untyped-def]
    d = as_dict(track_batch())
    mutate(d)
    with pytest.raises(MessageError) as e:
        decode(bad(d), TrackBatch, {"cam1"})
    assert e.value.reason == reason


def test_non_finite_rejected() -> None:
    text = encode(track_batch()).decode().replace('"p":[0.0', '"p":[NaN', 1)
    with pytest.raises(MessageError) as e:
        decode(text.encode(), TrackBatch)
    assert e.value.reason == "non_finite"
    text = encode(track_batch()).decode().replace('"p":[0.0', '"p":[Infinity', 1)
    with pytest.raises(MessageError):
        decode(text.encode(), TrackBatch)


def test_oversized_and_malformed_and_unknown_sender() -> None:
    with pytest.raises(MessageError) as e:
        decode(b"{" + b" " * 300_000 + b"}", TrackBatch)
    assert e.value.reason == "too_large"
    for junk in (b"", b"\xff\xfe", b"[1,2]", b'{"a":', b"null", b"[" * 100_000):
        with pytest.raises(MessageError) as e:
            decode(junk, TrackBatch)
        assert e.value.reason in ("malformed", "too_large")
    with pytest.raises(MessageError) as e:
        decode(encode(track_batch()), TrackBatch, {"cam2"})
    assert e.value.reason == "unknown_sender"


def test_too_many_tracks() -> None:
    d = as_dict(track_batch(1))
    d["tracks"] = [dict(d["tracks"][0], id=i) for i in range(600)]
    with pytest.raises(MessageError) as e:
        decode(bad(d), TrackBatch)
    assert e.value.reason == "too_large"


def test_pose_must_be_a_rotation() -> None:
    d = as_dict(PoseEstimate(Header("ego1", 0, 1, 1.0), "cam1", "cam2", np.eye(3), np.zeros(3), "estimated"))
    d["R"] = [1, 0, 0, 0, 1, 0, 0, 0, -1]  # a reflection
    with pytest.raises(MessageError) as e:
        decode(bad(d), PoseEstimate)
    assert e.value.reason == "out_of_range"


def test_encode_refuses_invalid_message() -> None:
    tb = track_batch()
    tb.tracks[0].p = np.array([np.nan, 0, 0])
    with pytest.raises(ValueError):
        encode(tb)


# The refusal reasons of the JSON messages, as the README's "On the wire" lists them
WIRE_REASONS = {"too_large", "malformed", "non_finite", "wrong_schema", "version", "invalid", "out_of_range",
                "unknown_sender", "sender_mismatch"}


def test_fuzz_decoder_accepts_only_valid_messages_and_refuses_with_a_listed_reason() -> None:
    """Random byte mutations of a valid payload (any byte to any value, or a digit to another digit, which
    mostly gives valid messages): each is refused with one of the listed reasons, or accepted as a message
    that is valid through and through (it encodes, and its bytes decode to the same message)."""
    rng = np.random.default_rng(0)
    base = encode(track_batch(3))
    digits = np.flatnonzero(np.isin(np.frombuffer(base, np.uint8), np.frombuffer(b"0123456789", np.uint8)))
    reasons: dict[str, int] = {}
    accepted = 0
    for _ in range(3000):
        b = bytearray(base)
        for _ in range(rng.integers(1, 6)):
            if rng.random() < 0.5:
                b[rng.integers(len(b))] = rng.integers(256)
            else:
                b[rng.choice(digits)] = ord("0") + rng.integers(10)
        try:
            msg = decode(bytes(b), TrackBatch)
        except MessageError as exc:
            assert exc.reason in WIRE_REASONS, (exc.reason, bytes(b))
            reasons[exc.reason] = reasons.get(exc.reason, 0) + 1
            continue
        accepted += 1
        again = encode(msg)
        assert encode(decode(again, TrackBatch)) == again, bytes(b)
        assert json.loads(again) == json.loads(bytes(b)), bytes(b)  # nothing read differently from what was sent
    # the mutations reach both sides of the decoder and five of its checks (this seed: 360 accepted, 2640
    # refused: malformed, out_of_range, invalid, wrong_schema, version)
    assert accepted >= 100 and sum(reasons.values()) >= 1000, (accepted, reasons)
    assert {"malformed", "out_of_range", "invalid", "wrong_schema", "version"} <= set(reasons), reasons
