"""A ForecastBatch is validated on its arrays, not by decoding its bytes again (shared/wire/forecasts.py): for
every batch, valid or not, `encode_forecast_batch` must refuse exactly what the receiver's decoder refuses
(the check it replaced: encoding without the checks, then msgspec's decode) and otherwise give the same bytes."""

from __future__ import annotations

import copy
import json
from collections.abc import Callable

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.wire.codec import encode_json
from shared.wire.forecasts import (
    _DECODER,
    NAME,
    Forecast,
    ForecastBatch,
    RegionState,
    _wire,
    encode_forecast_batch,
)
from shared.wire.header import Header


def base(n: int = 3, regions: bool = True) -> ForecastBatch:
    rng = np.random.default_rng(n)
    covs = np.tile(np.array([[0.5, 0.1], [0.1, 0.7]]), (12, 1, 1))
    fs = [Forecast(i, ["cam1", "cam_2"], bool(i % 2), 40, 0.4, rng.normal(size=4), rng.normal(size=(12, 2)), covs,
                   np.full((12, 2), 2.0) if regions else None) for i in range(n)]
    state = RegionState((0.9, 0.95), True, 7, np.ones((12, 2))) if regions else None
    return ForecastBatch(Header("ego1", 4, 41, 1.7e9), fs, "lstm", [("cam1", 3), ("cam_2", 5)], state)


def outcome(encode: Callable[[ForecastBatch], bytes], batch: ForecastBatch) -> bytes | str:
    try:
        return encode(batch)
    except (ValueError, TypeError, OverflowError) as exc:
        return type(exc).__name__


def by_decoding(batch: ForecastBatch) -> bytes:
    """The validation shipped before: the unchecked struct written, then decoded by the receiver's decoder."""
    return encode_json(_wire(batch, check=False), (batch.model,), _DECODER, NAME)


def same_verdict(batch: ForecastBatch) -> bytes | str:
    a, b = outcome(encode_forecast_batch, batch), outcome(by_decoding, batch)
    assert a == b
    return a


def put(path: str, value: object) -> Callable[[ForecastBatch], None]:
    """A change of one field: 'f.means[1,0]' (forecast 1's means[1][0]... written as attr then index)."""
    def change(b: ForecastBatch) -> None:
        head, _, rest = path.partition(".")
        if head == "h":
            setattr(b.header, rest, value)
        elif head == "b":
            setattr(b, rest, value)
        elif head == "r":
            assert b.regions is not None
            name, _, index = rest.partition("[")
            if index:
                arr = np.array(getattr(b.regions, name), dtype=float)
                arr[tuple(int(i) for i in index.rstrip("]").split(","))] = value  # type: ignore[call-overload]
                setattr(b.regions, name, arr)
            else:
                setattr(b.regions, name, value)
        else:
            name, _, index = rest.partition("[")
            f = b.forecasts[1]
            if index:
                arr = np.array(getattr(f, name), dtype=float)
                arr[tuple(int(i) for i in index.rstrip("]").split(","))] = value  # type: ignore[call-overload]
                setattr(f, name, arr)
            else:
                setattr(f, name, value)
    return change


CHANGES = {
    "valid": lambda b: None,
    "position at the bound": put("f.means[3,0]", 1.0e4),
    "position rounding onto the bound": put("f.means[3,0]", 1.0e4 + 4e-7),
    "position beyond": put("f.means[3,0]", 1.0e4 + 1e-5),
    "position NaN": put("f.state[2]", float("nan")),
    "position infinite": put("f.means[0,1]", -float("inf")),
    "covariance beyond": put("f.covs[5,0,1]", 2.0e6),
    "age negative": put("f.age_s", -1e-6),
    "age rounding to -0": put("f.age_s", -4e-7),
    "age beyond": put("f.age_s", 1.0e6 + 1),
    "gid negative": put("f.gid", -1),
    "gid at the bound": put("f.gid", 2**31),
    "gid beyond": put("f.gid", 2**31 + 1),
    "gid a float": put("f.gid", 3.0),
    "gid numpy": put("f.gid", np.int64(5)),
    "obs_tick beyond": put("f.obs_tick", 2**40 + 1),
    "ego_sees a number": put("f.ego_sees", 2),
    "source with a space": put("f.sources", ["cam 1"]),
    "source with a newline": put("f.sources", ["cam1\n"]),
    "source empty": put("f.sources", [""]),
    "source too long": put("f.sources", ["a" * 65]),
    "65 sources": put("f.sources", ["x"] * 65),
    "no sources": put("f.sources", []),
    "source a number": put("f.sources", [3]),
    "sender with a space": put("h.sender", "ego 1"),
    "seq negative": put("h.seq", -1),
    "seq beyond": put("h.seq", 2**53 + 1),
    "seq a float": put("h.seq", 3.0),
    "seq a bool": put("h.seq", True),
    "seq numpy": put("h.seq", np.int64(7)),
    "tick beyond": put("h.tick", 2**40 + 1),
    "sent_at negative": put("h.sent_at", -1.0),
    "sent_at beyond": put("h.sent_at", 1.0e11 + 1),
    "sent_at NaN": put("h.sent_at", float("nan")),
    "sent_at an int": put("h.sent_at", 5),
    "sent_at a bool": put("h.sent_at", True),
    "model too long": put("b.model", "x" * 65),
    "model of 64": put("b.model", "x" * 64),
    "model unicode": put("b.model", "lstm@ünï"),
    "input with a space": put("b.inputs", [("cam 1", 3)]),
    "input seq negative": put("b.inputs", [("cam1", -1)]),
    "1025 inputs": put("b.inputs", [("cam1", i) for i in range(1025)]),
    "coverage 0": put("r.coverages", (0.0,)),
    "coverage 1": put("r.coverages", (0.9, 1.0)),
    "five coverages": put("r.coverages", (0.5, 0.6, 0.7, 0.8, 0.9)),
    "scale beyond": put("r.scales[4,1]", 1.0e4 + 1),
    "scale NaN": put("r.scales[0,0]", float("nan")),
    "updates negative": put("r.updates", -1),
    "radius negative": put("f.radii[2,1]", -1e-3),
    "radius NaN": put("f.radii[11,0]", float("nan")),
}


@pytest.mark.parametrize("change", list(CHANGES))
def test_refuses_exactly_what_the_decoder_refuses(change: str) -> None:
    batch = base()
    CHANGES[change](batch)
    verdict = same_verdict(batch)
    assert (change == "valid") <= isinstance(verdict, bytes)


def test_a_batch_without_regions_and_one_too_many_forecasts() -> None:
    assert isinstance(same_verdict(base(regions=False)), bytes)
    assert isinstance(same_verdict(base(0)), bytes)
    big = base(4097, regions=False)
    assert same_verdict(big) == "ValueError"


EDGES = st.sampled_from([0.0, -0.0, 1e-7, 4e-7, 5e-7, 1.0e4, -1.0e4, 1.0e4 + 4e-7, 1.0e4 + 6e-7, 1.0e6, 1.0e6 + 1,
                         float("nan"), float("inf"), -float("inf"), 1e300, 0.1, 2.5])
VALUE = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64), EDGES)


@settings(max_examples=300, deadline=None)
@given(field=st.sampled_from(["state", "means", "covs", "radii", "age_s"]), index=st.integers(0, 23), value=VALUE,
       forecast=st.integers(0, 2))
def test_any_float_anywhere_gets_the_decoders_verdict(field: str, index: int, value: float, forecast: int) -> None:
    batch = copy.deepcopy(base())
    f = batch.forecasts[forecast]
    if field == "age_s":
        f.age_s = value
    else:
        arr = np.array(getattr(f, field), dtype=float)
        arr.reshape(-1)[index % arr.size] = value
        setattr(f, field, arr)
    same_verdict(batch)


def test_bench_wire_prints_the_large_batch_side_by_side(capsys: pytest.CaptureFixture[str]) -> None:
    from shared.cli import main as coop

    assert coop(["bench-wire", "--calls", "3", "--rounds", "1", "--large", "20", "--heap-objects", "1000"]) == 0
    out = capsys.readouterr().out
    assert "collector paused (shipped)" in out and "collector running" in out
    assert out.count("fields checked on the arrays (shipped)") == 2 and "ForecastBatch of 80 forecasts" in out
    assert out.count("bytes decoded again (before)") == 2


def test_small_floats_in_every_field_are_written_as_json_dumps_writes_them() -> None:
    # msgspec writes floats below 1e-4 unlike repr ("0.00005", "3e-6"); the ForecastBatch lays them out
    # itself (shared.wire.codec.laid_out_as_repr) instead of fixing the bytes afterwards
    rng = np.random.default_rng(5)
    batch = base(6)
    small = np.array([1e-6, -1e-6, 3e-6, 9.9e-5, -5e-5, 1.5e-5, 4.4e-5, 1e-4, 2.5e-6, 0.0, -0.0, 7e-7])
    for f in batch.forecasts:
        f.state = rng.choice(small, 4)
        f.means = rng.choice(small, (12, 2))
        d = rng.choice(small[small > 0], (12, 2))
        f.covs = np.stack([np.stack([d[:, 0], np.full(12, 1e-6)], -1), np.stack([np.full(12, 1e-6), d[:, 1]], -1)], 1)
        f.radii = np.abs(rng.choice(small, (12, 2)))
        f.age_s = 5e-5
    assert batch.regions is not None
    batch.regions.scales = np.abs(rng.choice(small, (12, 2)))
    batch.regions.coverages = (5e-5, 0.9)
    batch.header.sent_at = 3e-6
    data = encode_forecast_batch(batch)
    assert data == by_decoding(batch)
    assert data == json.dumps(msgspec.to_builtins(_wire(batch, check=False)), separators=(",", ":")).encode()
    assert b"e-06" in data and b"e-05" in data and b"0.0000" not in data
