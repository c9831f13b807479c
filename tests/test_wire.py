"""The wire package: the bytes are those of the codec it replaced, the schemas are valid JSON Schema 2020-12 that
real messages pass, one registry ties names, types, leaves and limits together, and the decoder refuses what
the old one refused, for the same reasons.

The old codec's output is pinned in tests/fixtures/*-356e7cd.* (written at commit 356e7cd by
tests/fixtures/make_wire_fixtures.py).
"""

from __future__ import annotations

import hashlib
import json
import math
import random
import struct
from pathlib import Path
from typing import Any

import jsonschema
import msgspec
import numpy as np
import pytest

from agent.sim.simulate import simulate
from shared import keys, wire
from shared.config import DEMO_SCENARIO
from shared.errors import MessageError
from shared.fuzz import message_seeds, mutate_json
from shared.recording import Recorder, channel_schemas, read_records
from shared.scenario import load_scenario
from shared.wire.codec import python_floats, round6
from tests import wire_golden

FIXTURES = Path(__file__).resolve().parent / "fixtures"
GOLDEN = [json.loads(line) for line in (FIXTURES / "wire-golden-356e7cd.jsonl").read_text().splitlines()]
JSON_SPECS = [s for s in wire.REGISTRY if s.schema is not None]


def golden_row(name: str) -> dict[str, Any]:
    return next(r for r in GOLDEN if r["name"] == name)


@pytest.mark.parametrize("name, msg", wire_golden.messages(wire_golden.namespace(wire)),
                         ids=[n for n, _ in wire_golden.messages(wire_golden.namespace(wire))])
def test_encode_writes_the_old_encoders_bytes(name: str, msg: Any) -> None:
    row = golden_row(name)
    if row.get("refused"):
        with pytest.raises(ValueError):
            wire.encode(msg)
        return
    assert wire.encode(msg).decode() == row["bytes"]


# an integer sent_at is read as the float it stands for (as it always was), so that one re-encodes as 3.0
@pytest.mark.parametrize("row", [r for r in GOLDEN if "bytes" in r and r["name"] != "tracks-int-stamp"],
                         ids=lambda r: r["name"])
def test_decoded_messages_encode_to_the_same_bytes(row: dict[str, Any]) -> None:
    data = row["bytes"].encode()
    msg = wire.decode(data, getattr(wire, row["type"]))
    assert wire.encode(msg) == data


def test_the_simulator_writes_the_old_truth_and_track_bytes() -> None:
    """`coop simulate` builds SimTruth through shared.wire now: the same bytes as the JSON it wrote by hand."""
    n = {"truth": 0, "tracks": 0}
    for _, key, data in simulate(load_scenario(DEMO_SCENARIO), 4.0, seed=3):
        leaf = keys.leaf_of(key)
        if leaf in n and n[leaf] < 3 and (leaf != "tracks" or b'"tracks":[]' not in data):
            n[leaf] += 1
            old = golden_row(f"simulate-{leaf}-{n[leaf]}")["bytes"].encode()
            if leaf == "tracks":  # sent_at is the wall clock of the run
                data, old = (json.dumps(dict(json.loads(x), sent_at=0)).encode() for x in (data, old))
            assert data == old, leaf
    assert n == {"truth": 3, "tracks": 3}


def test_float_layout_is_pythons_repr() -> None:
    rng = random.Random(1)
    values: list[float] = []
    while len(values) < 200_000:
        k = rng.randrange(4)
        if k == 0:
            x = struct.unpack("<d", rng.getrandbits(64).to_bytes(8, "little"))[0]
        elif k == 1:
            x = rng.uniform(-1, 1) * 10.0 ** rng.randrange(-12, 20)
        elif k == 2:
            x = round(rng.uniform(-1, 1) * 10.0 ** rng.randrange(-7, 12), 6)
        else:
            x = float(rng.randrange(-10**6, 10**6)) * 10.0 ** rng.randrange(-8, 18)
        if math.isfinite(x):
            values.append(x)
    values += [0.0, -0.0, 1e-5, 5e-6, 1e-4, 1e16, 1e15, 5e-324, 1.7976931348623157e308, 2.0**53]
    expected = ("[" + ",".join(repr(x) for x in values) + "]").encode()
    assert python_floats(msgspec.json.encode(values)) == expected
    assert python_floats(msgspec.json.encode({"a": 1.5e-5, "b": [[1e-7]]})) == b'{"a":1.5e-05,"b":[[1e-07]]}'


def test_round6_is_pythons_round() -> None:
    rng = np.random.default_rng(2)
    parts = [rng.normal(size=100_000) * 10.0 ** rng.integers(-8, 5, 100_000),
             (rng.integers(-10**9, 10**9, 50_000) + 0.5) / 1e6,  # ties and near-ties at the 7th decimal
             np.nextafter((rng.integers(-10**9, 10**9, 50_000) + 0.5) / 1e6, np.inf),
             np.array([0.0, -0.0, 1e300, -1e300, 2.0**60, 0.0078125, -4e-7, np.nan, np.inf])]
    a = np.concatenate(parts)
    got = round6(a).tolist()
    want = [round(float(x), 6) for x in a]
    assert [repr(x) for x in got] == [repr(x) for x in want]  # repr: -0.0 and nan compared too
    assert round6(np.zeros((2, 3))).shape == (2, 3)


def test_schemas_are_valid_2020_12_and_real_messages_pass_them() -> None:
    for spec in JSON_SPECS:
        assert spec.schema is not None
        assert spec.schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        assert spec.schema["title"] == spec.name
        jsonschema.Draft202012Validator.check_schema(spec.schema)
    validated = 0
    for row in GOLDEN:
        if "bytes" in row:
            spec = wire.spec_of(getattr(wire, row["type"]))
            assert spec.schema is not None
            jsonschema.Draft202012Validator(spec.schema).validate(json.loads(row["bytes"]))
            validated += 1
    assert validated >= 15
    with pytest.raises(jsonschema.ValidationError):  # and they are not empty promises
        bad = json.loads(golden_row("tracks-20")["bytes"])
        bad["tracks"][0]["v"][0] = 500.0
        jsonschema.Draft202012Validator(wire.TRACK_BATCH.schema).validate(bad)  # type: ignore[arg-type]


def test_recorded_channels_carry_the_registrys_schemas(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, "w")
    topics = {}
    for row in GOLDEN:
        if "bytes" in row:
            spec = wire.spec_of(getattr(wire, row["type"]))
            topic = (keys.agent_key("s", "cam1", spec.leaf) if spec.publisher == "agent"
                     else keys.ego_key("s", "ego1", spec.leaf))
            topics[topic] = spec
            rec.write(topic, row["bytes"].encode())
    rec.write(keys.features("s", "cam1"), b"CPFT")
    rec.close()
    assert rec.path is not None
    schemas = channel_schemas(rec.path)
    assert schemas[keys.features("s", "cam1")] == ("", "", "coop.features")
    for topic, spec in topics.items():
        assert schemas[topic] == (spec.name, "jsonschema", "json")
    from mcap.reader import make_reader

    with open(rec.path, "rb") as f:
        stored = {s.name: json.loads(s.data) for s in make_reader(f).get_summary().schemas.values()}  # type: ignore[union-attr]
    for name, schema in stored.items():
        assert schema == wire.BY_NAME[name].schema
        jsonschema.Draft202012Validator.check_schema(schema)
    assert len(list(read_records(rec.path))) == sum(1 for r in GOLDEN if "bytes" in r) + 1


def test_one_registry() -> None:
    names = {s.name for s in wire.REGISTRY}
    assert names == {"coop.TrackBatch", "coop.ForecastBatch", "coop.PoseEstimate", "coop.Health", "coop.features",
                     "coop.SimTruth"}
    assert {s.leaf for s in wire.REGISTRY} == {"tracks", "forecasts", "poses", "health", "features", "truth"}
    assert set(wire.published_by("ego")) == {"forecasts", "poses", "health"}
    for spec in wire.REGISTRY:
        assert wire.spec_of(spec.type) is spec and wire.BY_LEAF[spec.leaf] is spec and wire.BY_NAME[spec.name] is spec
    assert wire.TRACK_BATCH.max_bytes == 256 * 1024 and wire.FORECAST_BATCH.max_bytes == 8 * 1024 * 1024
    assert wire.TRACK_BATCH.schema["properties"]["tracks"]["maxItems"] == wire.MAX_TRACKS  # type: ignore[index]


def test_a_site_of_4096_pedestrians_fits_one_forecast_batch_and_one_more_is_refused() -> None:
    from shared.wire.forecasts import MAX_REGIONS, RegionState

    rng = np.random.default_rng(2)
    a = rng.uniform(0.05, 0.3, (12, 2, 2))
    covs = a @ np.swapaxes(a, 1, 2) + 0.01 * np.eye(2)
    radii = rng.uniform(0.5, 4.0, (12, MAX_REGIONS))
    regions = RegionState((0.39, 0.86, 0.9, 0.95), True, 10**9, rng.uniform(0.5, 2.0, (12, MAX_REGIONS)))

    def batch(n: int) -> wire.ForecastBatch:
        fs = [wire.Forecast(10**9 + g, ["cam001", "cam002"], bool(g % 2), 4_400_000_000, 0.4,
                            rng.uniform(-999, 999, 4), rng.uniform(-999, 999, (12, 2)), covs, radii)
              for g in range(n)]
        return wire.ForecastBatch(wire.Header("ego1", 1, 4_400_000_000, 1.76e9), fs, "lstm@20",
                                  [(f"cam{i:03d}", 10**9) for i in range(200)], regions)

    full = wire.encode(batch(wire.MAX_FORECASTS))  # the largest numbers the wire rounds to 1e-6, every region
    assert len(full) <= wire.FORECAST_BATCH.max_bytes
    assert len(wire.decode(full, wire.ForecastBatch).forecasts) == wire.MAX_FORECASTS
    with pytest.raises(ValueError, match="ForecastBatch"):
        wire.encode(batch(wire.MAX_FORECASTS + 1))


def test_keys_parse() -> None:
    assert keys.parse(keys.tracks("demo", "cam1")) == keys.Key("demo", "agent", "cam1", "tracks")
    assert keys.parse(keys.truth("demo", "cam1")) == keys.Key("demo", "agent", "cam1", "truth")
    assert keys.parse(keys.health("demo", "ego1")) == keys.Key("demo", "ego", "ego1", "health")
    assert keys.parse(keys.poses("demo", "e")) == keys.Key("demo", "ego", "e", "poses")
    for key in ("coop/demo/ego/x", "coop/demo/cam1", "coop/demo/a/b/c", "other/demo/cam1/tracks", "", "coop"):
        assert keys.parse(key) is None, key
    assert keys.agent_of("coop/demo/cam1/tracks") == "cam1" and keys.agent_of("coop/demo/ego/e1/health") is None
    with pytest.raises(ValueError):
        keys.check_name("agent", "cam1\n")  # the wire refuses it too


def test_names_on_the_wire_are_whole_strings() -> None:
    d = json.loads(golden_row("tracks-empty")["bytes"])
    for sender in ("cam1\n", "\ncam1", "", "x" * 65, "cam 1", "é"):
        with pytest.raises(MessageError) as e:
            wire.decode(json.dumps(dict(d, sender=sender)).encode(), wire.TrackBatch)
        assert e.value.reason == "invalid", sender


def test_reasons_for_numbers_beyond_the_float_range() -> None:
    """1e400 is infinity to JSON readers (non-finite where a number belongs, a wrong type for an integer); a
    400-digit integer is out of any range."""
    base = golden_row("tracks-20")["bytes"]
    d = json.loads(base)
    text = json.dumps(d, separators=(",", ":"))
    p0 = json.dumps(d["tracks"][0]["p"][0])
    cases = {text.replace(p0, "1e400", 1): "non_finite", text.replace(p0, "-1e400", 1): "non_finite",
             text.replace(p0, "1" + "0" * 400, 1): "out_of_range", text.replace('"seq":41', '"seq":1e400'): "invalid",
             text.replace('"seq":41', '"seq":' + "9" * 400): "out_of_range"}
    health = json.loads(golden_row("health")["bytes"])
    health["staleness_s"]["cam9"] = 1.0
    h = json.dumps(health, separators=(",", ":"))
    cases[h.replace('"cam9":1.0', '"cam9":1e999')] = "non_finite"
    cases[h.replace('"ticks":10', '"ticks":1e999')] = "invalid"
    for data, reason in cases.items():
        kind = wire.Health if data.startswith('{"schema":"coop.Health"') else wire.TrackBatch
        with pytest.raises(MessageError) as e:
            wire.decode(data.encode(), kind)
        assert e.value.reason == reason, data[:120]


def _has_duplicate_keys(data: bytes) -> bool:
    found = False

    def pairs(items: list[tuple[str, Any]]) -> dict[str, Any]:
        nonlocal found
        found = found or len({k for k, _ in items}) < len(items)
        return dict(items)

    try:
        json.loads(data, object_pairs_hook=pairs)
    except (ValueError, RecursionError):
        return False
    return found


def test_the_decoder_refuses_what_the_old_one_refused_for_the_same_reasons() -> None:
    """4000 mutations per message (the fuzz engine's), against the outcomes of the old decoder at 356e7cd:
    the same outcome (accepted, or refused for the same reason) but for two kinds of input the old decoder
    read differently, which are refused now: an object with a repeated key whose earlier value is wrong (the
    old reader kept the last), and `"version": true` (to Python, True == 1)."""
    fixture = json.loads((FIXTURES / "wire-reasons-356e7cd.json").read_text())
    codes = fixture["codes"]
    seeds = message_seeds()
    splices = [s for name in ("TrackBatch", "ForecastBatch", "PoseEstimate", "Health") for s in seeds[name]]
    for target in fixture["targets"]:
        name = target["message"]
        spec = wire.spec_of(getattr(wire, name))
        senders = {"cam1", "cam2", "ego1"} if name == "TrackBatch" else None
        digest = hashlib.sha256()
        differ = 0
        for i, old in enumerate(target["outcomes"]):
            rng = random.Random(1_000_003 * 17 + i)
            try:
                data = mutate_json(rng, rng.choice(seeds[name]), splices)
            except RecursionError:
                data = b""
            digest.update(hashlib.sha256(data).digest())
            try:
                spec.decode(data, senders)
                new = "ok"
            except MessageError as exc:
                new = exc.reason
            if codes[new] != old:
                assert new != "ok", (name, i, old, data[:200])
                assert _has_duplicate_keys(data) or json.loads(data).get("version") is True, (name, i, old, new,
                                                                                               data[:200])
                differ += 1
        assert digest.hexdigest() == target["inputs_sha256"], f"{name}: the mutators no longer make the same inputs"
        assert differ <= 10, (name, differ)


def test_strings_that_look_like_numbers_are_left_alone() -> None:
    """The float layout is mended on number tokens only: names and free text that read like numbers stay."""
    for sender in ("1e-5", "2e16", "0-0", "-1e-7"):
        data = wire.encode(wire.TrackBatch(wire.Header(sender, 1, 2, 1e-5), []))
        assert json.loads(data)["sender"] == sender and b'"sent_at":1e-05' in data
    for model in ("1e-5", "a]1e5]", "0.00001}", "x 1e-7 y", "v1:1e-5,[0.00001]"):
        fb = wire.ForecastBatch(wire.Header("ego1", 1, 2, 3.0), [], model)
        data = wire.encode(fb)
        assert json.loads(data)["model"] == model
        assert data == json.dumps({"schema": "coop.ForecastBatch", "version": 1, "sender": "ego1", "seq": 1, "tick": 2,
                                   "sent_at": 3.0, "frame": "ego_ground", "model": model, "inputs": [],
                                   "forecasts": []}, separators=(",", ":")).encode()
