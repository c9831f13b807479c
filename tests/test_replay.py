"""Replay reproduces a recording made before the wire package (tests/fixtures/pre-wire.mcap: a 45 s `coop demo`
run of the code at commit 356e7cd, LSTM forecaster, cam1's pose recovered from features during the run): the
replayed ForecastBatches are the recorded ones byte for byte, but for their `sent_at` (the wall clock), up to
the tick where today's fusion keeps two passing walkers apart and the recorded one swapped them (replayed with
the observed windows of then, `--window backward_difference`). And the
comparison itself (`ego.replay.forecasts_equal`, `unstamped`) tells apart batches that differ in any field."""

from __future__ import annotations

import copy
import json
import threading
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import zenoh

from ego.replay import forecasts_equal, unstamped
from shared import keys
from shared.bus import open_session, reliable_publisher
from shared.config import BusConfig
from shared.recording import channel_schemas, read_records
from shared.wire import Forecast, ForecastBatch, Header, TrackBatch, decode, encode
from tests.daemons import Site, health_when, replay_forecasts, wait_until

RECORDING = Path(__file__).resolve().parent / "fixtures" / "pre-wire.mcap"


def _batch() -> ForecastBatch:
    """Two forecasts of the size the demo gives (means 2-9 m, covariances 0.01-1 m^2), as a live ego sends."""
    rng = np.random.default_rng(7)
    fs = []
    for gid in (3, 8):
        a = rng.uniform(0.05, 0.3, (12, 2, 2))
        covs = a @ np.swapaxes(a, 1, 2) + 0.01 * np.eye(2)
        fs.append(Forecast(gid, ["cam1", "cam2"], gid == 3, 1_000, 0.4, rng.uniform(2, 9, 4),
                           rng.uniform(2, 9, (12, 2)), covs))
    return ForecastBatch(Header("ego1", 41, 1_001, 1.7e9), fs, "lstm@50", [("cam1", 40), ("cam2", 39)])


def _scaled_means(b: ForecastBatch) -> None:
    b.forecasts[0].means = b.forecasts[0].means * (1 + 5e-6)


CHANGES: dict[str, Callable[[ForecastBatch], None]] = {
    "means x (1 + 5e-6)": _scaled_means,
    "one covariance": lambda b: b.forecasts[1].covs.__setitem__((11, 0, 0), b.forecasts[1].covs[11, 0, 0] + 1e-5),
    "state": lambda b: b.forecasts[0].state.__setitem__(2, b.forecasts[0].state[2] + 1e-5),
    "age_s": lambda b: setattr(b.forecasts[1], "age_s", 0.8),
    "obs_tick": lambda b: setattr(b.forecasts[0], "obs_tick", 999),
    "gid": lambda b: setattr(b.forecasts[1], "gid", 9),
    "sources": lambda b: setattr(b.forecasts[0], "sources", ["cam2"]),
    "ego_sees": lambda b: setattr(b.forecasts[1], "ego_sees", True),
    "model": lambda b: setattr(b, "model", "lstm@10"),
    "inputs": lambda b: setattr(b, "inputs", [("cam1", 40)]),
    "input seq": lambda b: setattr(b, "inputs", [("cam1", 40), ("cam2", 38)]),
    "forecast order": lambda b: b.forecasts.reverse(),
    "one forecast fewer": lambda b: b.forecasts.pop(),
    "header seq": lambda b: setattr(b, "header", replace(b.header, seq=42)),
    "header tick": lambda b: setattr(b, "header", replace(b.header, tick=1_002)),
}


@pytest.mark.parametrize("change", sorted(CHANGES))
def test_batches_that_differ_in_any_field_compare_unequal(change: str) -> None:
    live = _batch()
    other = copy.deepcopy(live)
    CHANGES[change](other)
    assert encode(other) != encode(live)  # the change is visible on the wire (floats are rounded to 1e-6)
    assert not forecasts_equal(live, other) and not forecasts_equal(other, live)
    assert unstamped(encode(live)) != unstamped(encode(other))


def test_only_sent_at_is_ignored() -> None:
    live = _batch()
    later = copy.deepcopy(live)
    later.header = replace(live.header, sent_at=live.header.sent_at + 0.123)
    assert forecasts_equal(live, later) and forecasts_equal(live, decode(encode(later), ForecastBatch))
    assert unstamped(encode(live)) == unstamped(encode(later)) != encode(live)
    # the tolerance the old comparison allowed (np.allclose, rtol 1e-5) would have passed the means change
    scaled = copy.deepcopy(live)
    _scaled_means(scaled)
    assert np.allclose(scaled.forecasts[0].means, live.forecasts[0].means)
    with pytest.raises(ValueError):
        unstamped(b'{"schema":"coop.ForecastBatch"}')


# The LSTM's float results depend on the CPU's vector instructions (oneDNN and ATen pick their kernels by
# what the CPU offers): replayed on another CPU than the one that recorded, a number may differ in the wire's
# last digits (on an AVX2-only AMD EPYC against this recording: 358 of 8362 numbers of the first 55 ticks, by
# at most 3e-6). Replay on the recording's own machine is byte for byte (the live -> replay tests here).
OTHER_CPU_TOLERANCE = 1e-5


def float_distance(a: object, b: object) -> float:
    """The largest |x - y| over the floats of two JSON documents of the same structure, whose other values
    (keys, strings, integers, booleans, lengths) are all equal; infinity if they are not."""
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return float("inf")
        return max((float_distance(a[k], b[k]) for k in a), default=0.0)
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return float("inf")
        return max((float_distance(x, y) for x, y in zip(a, b)), default=0.0)
    if isinstance(a, float) and isinstance(b, float):
        return abs(a - b)
    return 0.0 if type(a) is type(b) and a == b else float("inf")


def test_float_distance_tells_structure_from_last_digits() -> None:
    assert float_distance({"a": [1.0, 2, "x"]}, {"a": [1.000001, 2, "x"]}) == pytest.approx(1e-6)
    assert float_distance({"a": [1.0, 2]}, {"a": [1.0, 3]}) == float("inf")
    assert float_distance({"a": [1.0]}, {"a": [1.0, 1.0]}) == float("inf")
    assert float_distance({"a": 1.0}, {"b": 1.0}) == float("inf")
    assert float_distance({"a": True}, {"a": 1}) == float("inf")


@pytest.mark.slow
def test_replay_reproduces_a_recording_made_before_the_wire_package(tmp_path: Path) -> None:
    out = tmp_path / "replayed.mcap"
    live, replayed = replay_forecasts(RECORDING, out, 300, "--window", "backward_difference")  # as recorded
    topic = keys.forecasts("demo", "ego1")
    assert len(live) > 60 and sum(b'"gid"' in x for x in live) > 30  # ticks with forecasts in them
    # Since this recording was made, fusion breaks a link whose camera contradicts another camera's visible
    # observation (ego/fusion.py). Here two walkers pass close by: at the 56th tick the recording's gid 1
    # jumps 2.5 m onto gid 2's walker, as cam1's stale link carried it; the replay's gid 1 walks on. Until
    # then the replay is the recording: byte for byte on the recording's CPU, to the wire's last digits on
    # another (OTHER_CPU_TOLERANCE); after it, every track of the replay moves by at most 1 m a tick
    # (2.5 m/s), and the recording's did not.
    distance = [float_distance(json.loads(a), json.loads(b)) for a, b in zip(live, replayed)]
    first = next(i for i, d in enumerate(distance) if d > OTHER_CPU_TOLERANCE)
    exact = sum(a == b for a, b in zip(live[:first], replayed[:first]))
    print(f"first {first} ticks: {exact} byte for byte, the others within {max(distance[:first]):.1e}")
    assert first == 55 and len(replayed) == len(live)

    def largest_step(batches: list[bytes]) -> float:
        last: dict[int, np.ndarray] = {}
        steps = [0.0]
        for b in batches[first - 1:]:
            for f in decode(b, ForecastBatch).forecasts:
                if f.gid in last:
                    steps.append(float(np.linalg.norm(f.state[:2] - last[f.gid])))
                last[f.gid] = f.state[:2]
        return max(steps)

    assert largest_step(replayed) < 1.0 < 2.0 < largest_step(live)
    assert channel_schemas(out)[topic][:2] == ("coop.ForecastBatch", "jsonschema")
    poses = [x for x in read_records(RECORDING) if x.topic == keys.poses("demo", "ego1")]
    assert any(b'"source":"estimated"' in x.data for x in poses)  # the replay applied a recovered pose


INJECTED = 8  # hostile batches: cam1's current seq, an old tick, its pedestrians moved


@pytest.mark.slow
def test_replay_matches_live_byte_for_byte_after_hostile_batches(free_port: Callable[[], int], tmp_path: Path) -> None:
    """A process that sees cam1's batches publishes, right after each of INJECTED of them, a valid batch with
    the same seq, a tick 3 older and every pedestrian 2 m away. The live ego counts each `late` and uses the
    real one; it records the hostile ones apart (`keys.unused`), and the replay of its recording gives the
    live forecasts byte for byte (but for sent_at). Before, replay took the last batch of each (agent, seq):
    the hostile one."""
    site = Site(free_port(), tmp_path, speed=2.0)
    inject_endpoint = f"tcp/127.0.0.1:{free_port()}"
    site.start_ego("--forecaster", "constant_velocity")
    injected: list[tuple[int, int]] = []  # (seq, tick) of the real batches copied
    lock = threading.Lock()
    with open_session(BusConfig(listen=[inject_endpoint], connect=[site.endpoint])) as s:
        pub = reliable_publisher(s, keys.tracks("demo", "cam1"))

        def on_tracks(sample: zenoh.Sample) -> None:
            b = decode(sample.payload.to_bytes(), TrackBatch)
            with lock:
                if len(injected) >= INJECTED or not b.tracks or b.header.tick < first_tick:
                    return
                injected.append((b.header.seq, b.header.tick))
            tracks = [replace(t, p=t.p + 2.0) for t in b.tracks]
            pub.put(encode(TrackBatch(replace(b.header, tick=b.header.tick - 3), tracks, b.frame)))

        first_tick = 1 << 40
        forecasts: list[ForecastBatch] = []
        sub = s.declare_subscriber(keys.tracks("demo", "cam1"), on_tracks)
        fsub = s.declare_subscriber(keys.forecasts("demo", "ego1"),
                                    lambda sample: forecasts.append(decode(sample.payload.to_bytes(), ForecastBatch)))
        try:
            for cam in ("cam1", "cam2"):
                site.start_agent(cam, "--connect", site.endpoint, "--connect", inject_endpoint)
            # once the ego forecasts from cam1's tracks (its pose is known), copy cam1's next batches
            wait_until(lambda: any("cam1" in f.sources for fb in forecasts for f in fb.forecasts), 60.0,
                       "a forecast from cam1's tracks")
            first_tick = 0
            wait_until(lambda: len(injected) >= INJECTED, 20.0, "cam1's batches to copy")
            health = health_when(s, lambda h: h.counters.get("late", 0) >= INJECTED, 10.0)
            assert health is not None and health.counters.get("late", 0) >= INJECTED, health
        finally:
            sub.undeclare()
            fsub.undeclare()
            codes = site.stop()
    assert codes["ego"] == 0, site.log("ego")
    (recording,) = site.recordings()
    recs = list(read_records(recording))
    live_batches = [decode(r.data, ForecastBatch) for r in recs if r.topic == keys.forecasts("demo", "ego1")]
    used = {(a, seq) for fb in live_batches for a, seq in fb.inputs}
    assert {("cam1", seq) for seq, _ in injected} <= used  # the real batches were used live
    live, replayed = replay_forecasts(recording, tmp_path / "replayed.mcap", 120, "--forecaster", "constant_velocity")
    assert len(live) > 20 and len(replayed) == len(live)
    diff = [i for i, (a, b) in enumerate(zip(live, replayed)) if a != b]
    assert not diff, f"{len(diff)} of {len(live)} ticks differ, the first at {diff[0]}"
    unused = [decode(r.data, TrackBatch) for r in recs if r.topic == keys.unused(keys.tracks("demo", "cam1"))]
    assert {(b.header.seq, b.header.tick + 3) for b in unused} >= set(injected)  # recorded, marked unused


def test_coop_ego_model_names_the_forecaster_file(tmp_path: Path) -> None:
    from ego.daemon import build_config, parse_args
    from ego.forecast.registry import MODELS_DIR
    from shared.errors import ConfigError

    fast = MODELS_DIR / "fast" / "default.pt"
    assert build_config(parse_args(["--model", str(fast)])).forecaster.model == str(fast.resolve())
    with pytest.raises(ConfigError, match="--model .*no such file"):
        build_config(parse_args(["--model", str(tmp_path / "missing.pt")]))
    with pytest.raises(ConfigError, match="takes no model file"):
        build_config(parse_args(["--forecaster", "constant_velocity", "--model", str(fast)]))


@pytest.mark.slow
def test_a_recording_replays_through_another_model_file(tmp_path: Path) -> None:
    """`coop-ego --replay --model`: the same ticks and tracks through the fast model; its forecasts differ."""
    from ego.forecast.registry import MODELS_DIR

    live, replayed = replay_forecasts(RECORDING, tmp_path / "fast.mcap", 300, "--window", "backward_difference",
                                      "--model", str(MODELS_DIR / "fast" / "default.pt"))
    a, b = json.loads(live[20]), json.loads(replayed[20])
    assert len(replayed) == len(live) and a["tick"] == b["tick"] and a["forecasts"]
    assert [f["gid"] for f in a["forecasts"]] == [f["gid"] for f in b["forecasts"]]
    assert [f["state"] for f in a["forecasts"]] == [f["state"] for f in b["forecasts"]]  # the same fused tracks
    assert float_distance(a, b) > 1e-3  # other means and covariances
