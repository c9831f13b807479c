"""Bad input: every decoder of outside input raises only its typed error, on generated and mutated input.

Property-based (hypothesis) cases per decoder, a short run of `coop fuzz` (the benchmark runs >= 100k cases),
the pose registry's state file, and the strictness of the one wire codec: on the same mutated inputs it
accepts exactly what the message's JSON Schema (checked by the `jsonschema` package) and the checks a schema
cannot state accept, with the same content, and it writes exactly the bytes the wire format prescribes.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.config import load_agent_config
from ego.config import load_ego_config
from ego.pose_registry import STATE_SCHEMA, PoseRegistry
from shared import wire
from shared.errors import ConfigError, MessageError
from shared.fuzz import Target, case_input, config_reason, feature_seeds, fuzz, message_seeds
from shared.wire import (
    Forecast,
    ForecastBatch,
    Header,
    Health,
    PoseEstimate,
    SimTruth,
    Track,
    TrackBatch,
    decode,
    decode_features,
    encode,
    encode_features,
)
from tests.test_features import DECODE_REASONS as FEATURE_REASONS
from tests.test_messages import WIRE_REASONS

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
TYPES = {"TrackBatch": TrackBatch, "ForecastBatch": ForecastBatch, "PoseEstimate": PoseEstimate, "Health": Health,
         "SimTruth": SimTruth}
SEEDS = message_seeds()

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=80),
    st.sampled_from([0, -1, 2**31, 2**53 + 1, 1e4, 1e4 + 1e-6, -100.0001, 1e308, "cam1", "coop.TrackBatch"]),
)
json_values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=12), st.dictionaries(st.text(max_size=12), inner, max_size=6)), max_leaves=40)


def _set_path(obj: Any, path: list[int], value: Any) -> Any:
    """Replace the node reached by following `path` (indices taken modulo each container's size)."""
    if not path or not isinstance(obj, (dict, list)) or not obj:
        return value
    if isinstance(obj, dict):
        key = sorted(obj)[path[0] % len(obj)]
        obj[key] = _set_path(obj[key], path[1:], value)
    else:
        i = path[0] % len(obj)
        obj[i] = _set_path(obj[i], path[1:], value)
    return obj


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, allow_nan=True, separators=(",", ":")).encode()


@pytest.mark.parametrize("name", sorted(TYPES))
@FAST
@given(data=st.binary(max_size=600))
def test_decode_arbitrary_bytes(name: str, data: bytes) -> None:
    with pytest.raises(MessageError):
        decode(data, TYPES[name])


@pytest.mark.parametrize("name", sorted(TYPES))
@FAST
@given(which=st.integers(0, 10), path=st.lists(st.integers(0, 1000), min_size=1, max_size=6), value=json_values)
def test_decode_mutated_message(name: str, which: int, path: list[int], value: Any) -> None:
    """A valid message with one node replaced by anything: decoded or refused with a MessageError."""
    seeds = SEEDS[name]
    obj = _set_path(json.loads(seeds[which % len(seeds)]), path, value)
    try:
        data = _dumps(obj)
    except (ValueError, RecursionError):
        return
    senders = {"cam1", "cam2"} if name == "TrackBatch" else None
    try:
        msg = decode(data, TYPES[name], senders)
    except MessageError as exc:
        assert exc.reason in WIRE_REASONS, exc
        return
    again = encode(msg)  # what is accepted is valid through and through
    assert encode(decode(again, TYPES[name], senders)) == again


@FAST
@given(which=st.integers(0, 10), cuts=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=6),
       trunc=st.integers(0, 10**6))
def test_decode_features_mutated(which: int, cuts: list[tuple[int, int]], trunc: int) -> None:
    seeds = feature_seeds()
    b = bytearray(seeds[which % len(seeds)])
    for pos, val in cuts:
        b[pos % len(b)] = val
    if trunc % 3 == 0:
        b = b[: trunc % (len(b) + 1)]
    try:
        f = decode_features(bytes(b))
    except MessageError as exc:
        assert exc.reason in FEATURE_REASONS, exc
        return
    assert encode_features(f) == bytes(b)


EGO_FIELDS = ["site", "name", "camera", "agents", "poses", "bus", "clock", "forecaster", "fusion", "recording",
              "pose_recovery", "max_wait_s", "state_dir", "budget", "ground_pitch_down_deg", "poses_from_scenario"]
SECTIONS = {"bus": ["mode", "listen", "connect", "lease_ms", "tls_root_ca", "tls_certificate", "tls_private_key"],
            "budget": ["enabled", "tick_budget_ms", "min_samples", "min_tracks"],
            "forecaster": ["kind", "model", "n_samples", "threads", "seed"],
            "recording": ["enabled", "dir", "rotate_mb", "flush_s", "chunk_kb"], "source": ["kind", "path", "fps"]}


@st.composite
def config_mappings(draw: st.DrawFn) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in draw(st.lists(st.sampled_from([*EGO_FIELDS, "camera", "source", "tracker", "bogus"]), max_size=5)):
        if key in SECTIONS and draw(st.booleans()):
            out[key] = {k: draw(json_values) for k in draw(st.lists(st.sampled_from(SECTIONS[key]), max_size=3))}
        else:
            out[key] = draw(json_values)
    return out


@pytest.mark.parametrize("kind", ["ego", "agent"])
@FAST
@given(mapping=config_mappings(), raw=st.binary(max_size=200), as_raw=st.booleans())
def test_config_loading_refuses_only_with_config_errors(kind: str, mapping: dict[str, Any], raw: bytes,
                                                        as_raw: bool) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"{kind}.yaml"
        if as_raw:
            path.write_bytes(raw)
        else:
            try:
                path.write_text(yaml.safe_dump(mapping))
            except (yaml.YAMLError, ValueError, RecursionError):
                return
        try:
            (load_ego_config if kind == "ego" else load_agent_config)(path)
        except ConfigError as exc:
            assert str(path) in str(exc)  # the message names the file


@pytest.mark.parametrize("text", ["\xff\xfe bad", "a: " + "9" * 5000, "[" * 30000, "site: \"a\\0b\""])
def test_config_loading_found_by_the_fuzzer(tmp_path: Path, text: str) -> None:
    """Inputs `coop fuzz` found escaping as UnicodeDecodeError, ValueError, RecursionError, ValueError."""
    path = tmp_path / "ego.yaml"
    path.write_bytes(text.encode("latin-1") if text.startswith("\xff") else text.encode())
    with pytest.raises(ConfigError):
        load_ego_config(path)


def _registry_state(poses: Any) -> dict[str, Any]:
    return {"schema": STATE_SCHEMA, "ego_camera": "cam2", "poses": poses}


pose_fields = st.fixed_dictionaries({}, optional={
    "R": st.one_of(json_values, st.just([1, 0, 0, 0, 1, 0, 0, 0, 1]), st.just([0, -1, 0, 1, 0, 0, 0, 0, 1])),
    "t": st.one_of(json_values, st.lists(st.floats(allow_nan=True), min_size=3, max_size=3)),
    "rot_std_deg": scalars, "trans_std_m": scalars, "inliers": scalars, "residual": scalars,
    "estimated_at": scalars, "via": scalars, "source": scalars})


@FAST
@given(poses=st.one_of(json_values, st.dictionaries(st.sampled_from(["cam1", "cam3", "bad/name", ""]), pose_fields,
                                                    max_size=3)),
       wrap=st.booleans(), raw=st.binary(max_size=100), as_raw=st.booleans())
def test_pose_registry_state_file(poses: Any, wrap: bool, raw: bytes, as_raw: bool) -> None:
    """A state file the ego reads at start: loaded, or refused with a ConfigError; what loads is publishable."""
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "pose_registry-ego1.json"
        if as_raw:
            path.write_bytes(raw)
        else:
            try:
                path.write_text(json.dumps(_registry_state(poses) if wrap else poses, allow_nan=True))
            except (ValueError, RecursionError):
                return
        reg = PoseRegistry("cam2", path)
        try:
            reg.load()
        except ConfigError as exc:
            assert str(path) in str(exc)
            return
        for m in reg.to_messages("ego1", 0, 1):
            decode(encode(m), PoseEstimate)  # every pose it took can go on the wire


def test_pose_registry_state_found_by_the_fuzz_test(tmp_path: Path) -> None:
    path = tmp_path / "reg.json"
    ident = [1, 0, 0, 0, 1, 0, 0, 0, 1]
    for poses in ("abc", 5, {"cam1": {"R": ident, "t": [0, 0, 0], "inliers": 1e400}},
                  {"cam1": {"R": ident, "t": [0, 0, 1e300]}}, {"cam1": {"R": ident, "t": [0, 0, 0], "residual": -1}}):
        path.write_text(json.dumps(_registry_state(poses)))
        with pytest.raises(ConfigError):
            PoseRegistry("cam2", path).load()
    path.write_text("[" * 100_000)
    with pytest.raises(ConfigError, match="not readable JSON"):
        PoseRegistry("cam2", path).load()


def test_coop_fuzz_short_run_finds_nothing(tmp_path: Path) -> None:
    totals = fuzz(1050, seed=11, time_limit=2.0, findings=tmp_path)
    assert totals.cases == 1050
    assert not totals.escapes, totals.escapes[:3]
    assert not totals.hangs
    assert len(totals.reasons) == len(wire.REGISTRY) + 2 == 8  # every message, the two configs
    for name, counts in totals.reasons.items():  # every target both accepts and refuses some inputs
        assert counts.get("ok", 0) > 0 and sum(counts.values()) - counts.get("ok", 0) > 0, (name, counts)


def _targets_with_a_hang(workdir: Path) -> list[Target]:
    """One target whose input b"hang" never returns, one that raises a foreign error on b"boom"."""
    def run(data: bytes) -> str:
        if data == b"hang":
            while True:
                time.sleep(0.05)
        if data == b"boom":
            raise KeyError("not a typed error")
        return "ok" if data == b"good" else "refused"

    def generate(rng: Any) -> bytes:
        return rng.choice([b"good", b"bad"] * 20 + [b"hang", b"boom"])

    return [Target("toy", generate, run)]


def test_coop_fuzz_survives_a_hang_and_reports_escapes(tmp_path: Path) -> None:
    totals = fuzz(120, seed=5, time_limit=0.5, findings=tmp_path, make_targets=_targets_with_a_hang)
    assert totals.cases == 120  # every case accounted for, the hung ones included
    assert totals.hangs and all(case_input(_targets_with_a_hang(tmp_path), 5, i)[1] == b"hang"
                                for i, _ in totals.hangs)
    assert totals.reasons["toy"]["HUNG"] == len(totals.hangs)
    assert totals.escapes and all(typ == "KeyError" for _, _, typ, _ in totals.escapes)
    assert sum(totals.reasons["toy"].values()) == 120
    assert any(p.name.startswith("hang-") for p in tmp_path.iterdir())


def test_config_reasons() -> None:
    path = Path("/etc/coop/ego.yaml")
    assert config_reason(f"{path}: fusion.gate_m: expected a value >= 0.05, got -1", path) == "field:fusion"
    assert config_reason(f"{path}: agents[2]: expected a string", path) == "field:agents"
    assert config_reason(f"{path}: not valid YAML: nested too deeply", path) == "yaml"
    assert config_reason(f"{path}: unknown field 'x' (allowed: a)", path) == "unknown_field"


# --- the one codec is strict: it accepts what the wire's definition accepts, and writes its bytes ---
# The project's integers are written without a fraction (3, not 3.0): JSON Schema cannot say so.
_TYPES = jsonschema.Draft202012Validator.TYPE_CHECKER.redefine(
    "integer", lambda _, x: isinstance(x, int) and not isinstance(x, bool))
Validator = jsonschema.validators.extend(jsonschema.Draft202012Validator, type_checker=_TYPES)


def _no_constants(name: str) -> Any:
    raise ValueError(name)


def _psd(c: np.ndarray) -> bool:
    return bool(np.allclose(c, c.T, atol=1e-6) and np.linalg.eigvalsh((c + c.T) / 2).min() >= -1e-6)


def _outcome_reference(data: bytes) -> Any:
    """A TrackBatch by the definition: JSON without NaN, valid against the schema stored in recordings, from a
    known sender, with unique track ids and symmetric positive semi-definite covariances; its content."""
    try:
        d = json.loads(data, parse_constant=_no_constants)
    except (ValueError, RecursionError):
        return "refused"
    if not Validator(wire.TRACK_BATCH.schema).is_valid(d) or d["sender"] not in {"cam1", "cam2"}:
        return "refused"
    ids = [t["id"] for t in d["tracks"]]
    if len(set(ids)) < len(ids) or any(t["cov"] is not None and not _psd(np.reshape(t["cov"], (3, 3)))
                                       for t in d["tracks"]):
        return "refused"
    return (Header(d["sender"], d["seq"], d["tick"], float(d["sent_at"])), d["frame"],
            [(t["id"], [float(x) for x in t["p"]], [float(x) for x in t["v"]],
              None if t["cov"] is None else np.reshape(np.array(t["cov"], float), (3, 3)).tolist(), t["visible"])
             for t in d["tracks"]])


def _outcome_codec(data: bytes, reasons: list[str] | None = None) -> Any:
    try:
        b = decode(data, TrackBatch, {"cam1", "cam2"})
    except MessageError as exc:
        if reasons is not None:
            reasons.append(exc.reason)
        return "refused"
    return (b.header, b.frame, [(t.id, t.p.tolist(), t.v.tolist(), None if t.cov is None else t.cov.tolist(),
                                 t.visible) for t in b.tracks])


track_numbers = st.one_of(st.floats(-2e4, 2e4), st.integers(-20000, 20000), scalars)


@settings(max_examples=100, deadline=None)
@given(which=st.integers(0, 10), path=st.lists(st.integers(0, 1000), min_size=1, max_size=5),
       value=st.one_of(track_numbers, json_values), mutate=st.booleans())
def test_track_batch_decoding_is_the_definition(which: int, path: list[int], value: Any, mutate: bool) -> None:
    seeds = SEEDS["TrackBatch"]
    obj = json.loads(seeds[which % len(seeds)])
    if mutate:
        obj = _set_path(obj, path, value)
    try:
        data = _dumps(obj)
    except (ValueError, RecursionError):
        return
    assert _outcome_codec(data) == _outcome_reference(data)


@settings(max_examples=100, deadline=None)
@given(cov=st.lists(st.floats(-2.0, 2.0), min_size=9, max_size=9), p=st.lists(st.floats(-1.2e4, 1.2e4), min_size=3,
                                                                             max_size=3))
def test_track_batch_decoding_on_covariances_and_bounds(cov: list[float], p: list[float]) -> None:
    """Near the PSD and range limits, where a vectorised check could disagree with the per-track one."""
    c = np.array(cov).reshape(3, 3)
    for m in (c, (c + c.T) / 2, c @ c.T, c @ c.T - 1e-6 * np.eye(3)):
        obj = json.loads(SEEDS["TrackBatch"][1])
        obj["tracks"][0]["cov"] = [round(float(x), 6) for x in m.reshape(9)]
        obj["tracks"][0]["p"] = [round(x, 6) for x in p]
        data = _dumps(obj)
        reasons: list[str] = []
        assert _outcome_codec(data, reasons) == _outcome_reference(data)
        assert reasons in ([], ["out_of_range"])  # a bound or a covariance: both out of range


def _r(x: float) -> float:
    return round(float(x), 6)


def _bytes_reference(batch: ForecastBatch) -> Any:
    """The ForecastBatch as the wire format prescribes it: fields in this order, floats rounded to 1e-6,
    compact json.dumps; refused (ValueError) if its schema refuses it."""
    d = {"schema": "coop.ForecastBatch", "version": 1, "sender": batch.header.sender, "seq": batch.header.seq,
         "tick": batch.header.tick, "sent_at": batch.header.sent_at, "frame": "ego_ground", "model": batch.model,
         "inputs": [{"agent": a, "seq": int(s)} for a, s in batch.inputs],
         "forecasts": [{"gid": int(f.gid), "sources": list(f.sources), "ego_sees": bool(f.ego_sees),
                        "obs_tick": int(f.obs_tick), "age_s": _r(f.age_s), "state": [_r(x) for x in f.state],
                        "means": [[_r(x), _r(y)] for x, y in f.means],
                        "covs": [[_r(c[0, 0]), _r(c[0, 1]), _r(c[1, 1])] for c in f.covs]} for f in batch.forecasts]}
    try:
        data = json.dumps(d, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:
        return ValueError
    return data if Validator(wire.FORECAST_BATCH.schema).is_valid(d) else ValueError


@settings(max_examples=60, deadline=None)
@given(n=st.integers(0, 40), scale=st.sampled_from([1.0, 100.0, 9000.0, 2e4]), age=st.floats(0, 10),
       bad=st.sampled_from([None, "nan", "inf", "age"]), tiny=st.booleans())
def test_forecast_encoding_is_the_wire_format(n: int, scale: float, age: float, bad: str | None, tiny: bool) -> None:
    rng = np.random.default_rng(n)
    unit = 1e-5 if tiny else 1.0  # numbers Python writes in exponent form, msgspec does not
    fs = [Forecast(i, ["cam1"], bool(i % 2), 10, age, rng.normal(size=4) * scale * unit,
                   rng.normal(size=(12, 2)) * scale * unit, np.tile(np.eye(2) * scale * unit, (12, 1, 1)))
          for i in range(n)]
    if bad and fs:
        if bad == "age":
            fs[-1].age_s = -1.0
        else:
            fs[-1].means[3, 1] = math.nan if bad == "nan" else math.inf
    batch = ForecastBatch(Header("ego1", 1, 10, 1.6e9), fs, "lstm", [("cam1", 3)])
    try:
        got: Any = encode(batch)
    except ValueError:
        got = ValueError
    assert got == _bytes_reference(batch)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(0, 30), scale=st.sampled_from([1e-6, 1e-5, 1.0, 300.0, 1.2e4]), cov=st.booleans())
def test_track_encoding_round_trips(n: int, scale: float, cov: bool) -> None:
    """What the encoder writes, the decoder takes back unchanged, or the encoder refuses what it would refuse."""
    rng = np.random.default_rng(n)
    tracks = [Track(i, rng.normal(size=3) * scale, np.clip(rng.normal(size=3) * scale, -100, 100),
                    np.eye(3) * scale if cov and i % 2 else None, bool(i % 3)) for i in range(n)]
    batch = TrackBatch(Header("cam1", 5, 7, 1.7e9), tracks)
    try:
        data = encode(batch)
    except ValueError:
        assert n and scale > 1e4  # positions beyond 1e4 m
        return
    assert _outcome_reference(data) == _outcome_codec(data) != "refused"
    assert encode(decode(data, TrackBatch)) == data
